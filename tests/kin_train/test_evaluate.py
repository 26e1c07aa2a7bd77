"""Evaluation: metrics on constructed cases, path judging, results round trip, CLIs (good and
bad inputs), make eval's skipping of missing policies."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import robot
from kin_train import evaluate, evaluate_all
from kin_train.goals import generate_goal_set, save_goal_file
from kin_train.metrics import PathStates, compute_metrics, evaluate_path, per_pair_arrays
from kin_train.networks import ActorSpec, build_actor
from kin_train.policy import CheckpointError, policy_payload, save_policy
from kin_train.rollout import InputError

R27 = robot.load_robot("humanoid27")


@pytest.fixture(autouse=True)
def _keep_torch_threads():
    """The CLIs set torch's thread count (--threads); restore it for the other tests."""
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _states(dist, margin, collided):
    dist = torch.tensor(dist, dtype=torch.float64)
    margin = torch.tensor(margin, dtype=torch.float64)
    n = dist.shape[1]
    return PathStates(dist, margin, torch.tensor(collided), margin < 0.01,
                      torch.zeros(n, 13, dtype=torch.float64), torch.zeros(n, 2, 3,
                                                                           dtype=torch.float64))


def test_metrics_on_constructed_cases():
    # 4 pairs, 3 steps (T = 2), dist[t][pair] = (left, right) in m. Pair 0: clean, ends at
    # 5 mm / 0.5 mm (success at 1 cm and 2 cm, not 1 mm). Pair 1: ends at 0.2 / 0.3 mm but
    # collides at step 1. Pair 2: clean, ends at 15 mm / 3 mm (2 cm only). Pair 3: ends at
    # 0.1 / 0.1 mm but unstable at the end (margin 5 mm).
    dist = [[[0.3, 0.3], [0.2, 0.2], [0.1, 0.1], [0.1, 0.1]],
            [[0.009, 0.0004], [0.05, 0.01], [0.02, 0.004], [0.001, 0.001]],
            [[0.005, 0.0005], [0.0002, 0.0003], [0.015, 0.003], [0.0001, 0.0001]]]
    margin = [[0.05, 0.05, 0.05, 0.05], [0.04, 0.02, 0.03, 0.02], [0.03, 0.02, 0.012, 0.005]]
    collided = [[False] * 4, [False, True, False, False], [False] * 4]
    states = _states(dist, margin, collided)
    m = compute_metrics(states, solve_time_s=2.0, iterations=np.array([2, 2, 1, 2]))
    assert m["success_rate_1cm"] == pytest.approx(0.25)
    assert m["success_rate"] == m["success_rate_1cm"]
    assert m["success_rate_2cm"] == pytest.approx(0.5)
    assert m["success_rate_1mm"] == 0.0
    assert m["reached_rate"] == pytest.approx(0.75)
    left = np.array([5.0, 0.2, 15.0, 0.1])
    assert m["error_mm"]["left"]["mean"] == pytest.approx(left.mean())
    assert m["error_mm"]["left"]["median"] == pytest.approx(np.median(left))
    assert m["error_mm"]["left"]["p95"] == pytest.approx(np.percentile(left, 95))
    assert m["error_mm"]["right"]["max"] == pytest.approx(3.0)
    assert m["violation_path"] == {"any": 0.5, "unstable": 0.25, "collision": 0.25}
    assert m["violation_end"] == {"any": 0.25, "unstable": 0.25, "collision": 0.0}
    assert m["min_margin_mm"] == pytest.approx(5.0)
    # Steps to reach (both hands within 1 cm): pairs 0 and 3 at step 1, pair 1 at step 2.
    assert m["steps_to_reach"]["reached_fraction"] == pytest.approx(0.75)
    assert m["steps_to_reach"]["median"] == pytest.approx(1.0)
    assert m["steps_to_reach"]["mean"] == pytest.approx(4 / 3)
    assert m["time_per_pair_ms"] == pytest.approx(500.0) and m["timing"] == "batched"
    assert m["iterations"]["mean"] == pytest.approx(1.75)
    arrays = per_pair_arrays(states)
    assert arrays["success"].tolist() == [True, False, False, False]
    assert arrays["steps_to_reach"].tolist() == [1, 2, -1, 1]
    seq = compute_metrics(states, 2.0, time_per_pair_s=np.array([0.001, 0.002, 0.003, 0.006]))
    assert seq["timing"] == "sequential" and seq["time_per_pair_ms"] == pytest.approx(3.0)


def test_evaluate_path_holds_stopped_rows(model64):
    g = torch.Generator().manual_seed(1)
    q = torch.stack([model64.lower + (model64.upper - model64.lower)
                     * torch.rand(13, generator=g, dtype=torch.float64) for _ in range(8)])
    path = torch.stack([q[0:2], q[2:4], q[4:6], q[6:8]])  # (4, 2, 13)
    path[2:, 0] = path[1, 0]  # row 0 stopped after 1 iteration
    goals = torch.zeros(2, 2, 3, dtype=torch.float64)
    full = evaluate_path(model64, path, goals)
    short = evaluate_path(model64, path, goals, iterations=torch.tensor([1, 3]))
    for name in ("dist", "margin", "collided", "unstable", "hands_final"):
        torch.testing.assert_close(getattr(short, name), getattr(full, name))
    s = model64(path.reshape(-1, 13))
    torch.testing.assert_close(full.margin, s.margin.reshape(4, 2))


@pytest.fixture(scope="module")
def goal_file(tmp_path_factory, model64):
    path = tmp_path_factory.mktemp("goals") / "goals.npz"
    save_goal_file(path, generate_goal_set(model64, 6, 3))
    return path


@pytest.fixture(scope="module")
def tiny_policy(tmp_path_factory):
    path = tmp_path_factory.mktemp("policy") / "policy.pt"
    spec = ActorSpec(kind="mlp", hidden=(32, 32))
    torch.manual_seed(0)
    save_policy(path, build_actor(spec, R27), spec, {"note": "untrained, for tests"}, R27)
    return path


def test_policy_cli_writes_results_that_round_trip(tmp_path, goal_file, tiny_policy, capsys):
    out = tmp_path / "res" / "policy"
    rc = evaluate.main(["--goals", str(goal_file), "--out", str(out), "--checkpoint",
                        str(tiny_policy), "--steps", "4", "--limit", "5"])
    assert rc == 0
    assert "| policy |" in capsys.readouterr().out
    summary, arrays = evaluate.load_evaluation(out)
    assert summary["solver"] == "policy" and summary["metrics"]["n_pairs"] == 5
    assert arrays["q_final"].shape == (5, 13) and arrays["hands_final"].shape == (5, 2, 3)
    assert arrays["violation"].shape == (5, 5) and arrays["success"].dtype == bool
    # The arrays are consistent with the metrics and with the kinematic model.
    assert summary["metrics"]["success_rate"] == pytest.approx(arrays["success"].mean())
    from kin_train.model import KinematicModel

    s = KinematicModel(R27, dtype=torch.float64)(torch.as_tensor(arrays["q_final"]))
    np.testing.assert_allclose(arrays["hands_final"], s.hands.numpy(), atol=1e-12)
    ev = evaluate.Evaluation("x", summary["metrics"], arrays, {"a": 1})
    evaluate.save_evaluation(tmp_path / "copy", ev)
    again, arrays2 = evaluate.load_evaluation(tmp_path / "copy")
    assert again["metrics"] == summary["metrics"] and again["info"] == {"a": 1}
    for k, v in arrays.items():
        np.testing.assert_array_equal(arrays2[k], v)


def test_paper_actor_policies_evaluate_in_float32(tmp_path, goal_file):
    """bfloat16 matmuls apply to the MLP actor only: asked for them, a paper-actor policy (the
    `paper` preset's) still evaluates, in float32, and the info says so."""
    path = tmp_path / "paper.pt"
    spec = ActorSpec(kind="paper", hidden=(32, 16))
    save_policy(path, build_actor(spec, R27), spec, {}, R27)
    out = tmp_path / "res" / "paper"
    rc = evaluate.main(["--goals", str(goal_file), "--out", str(out), "--checkpoint", str(path),
                        "--steps", "2", "--limit", "3", "--no-compile",
                        "--policy-matmul", "bfloat16"])
    assert rc == 0
    summary, _ = evaluate.load_evaluation(out)
    assert summary["info"]["policy_matmul"] == "float32"


def test_hybrid_solves_what_an_untrained_policy_leaves(tmp_path, goal_file, tiny_policy):
    """The hybrid row on an untrained policy: the fallback re-plans the rows left over 1 mm
    and every path stays valid; the row's time includes the fallback's."""
    out = tmp_path / "res" / "hybrid"
    rc = evaluate.main(["--goals", str(goal_file), "--out", str(out), "--checkpoint",
                        str(tiny_policy), "--solver", "hybrid", "--steps", "3", "--limit", "6",
                        "--no-compile"])
    assert rc == 0
    summary, arrays = evaluate.load_evaluation(out)
    fb = summary["info"]["fallback"]
    assert fb["rows"] == int((~arrays["success_1mm"]).sum()) + fb["replaced"]
    assert fb["replaced"] >= 1 and fb["pool_setup_s"] > 0
    assert summary["metrics"]["violation_path"]["any"] == 0.0
    assert arrays["success_1mm"].sum() >= fb["replaced"]


def test_solver_cli_and_refine_near_goal(tmp_path, goal_file):
    rc = evaluate.main(["--goals", str(goal_file), "--out", str(tmp_path / "c"), "--solver",
                        "refine-near-goal"])
    assert rc == 0
    summary, arrays = evaluate.load_evaluation(tmp_path / "c")
    assert summary["metrics"]["violation_path"]["any"] == 0.0
    assert arrays["success_1cm"].all()


@pytest.fixture(scope="module")
def small_set(model64):
    return generate_goal_set(model64, 3, 1)


def _bad_goal_file(tmp_path, good, name, **override):
    data = dict(good)
    data.update(override)
    path = tmp_path / f"{name}.npz"
    np.savez(path, **data)
    return path


@pytest.mark.parametrize("case, expect", [
    ("shape", "shape"), ("dtype", "floating point"), ("nan", "NaN or inf"),
    ("inf", "NaN or inf"), ("limits", "outside its limits"), ("missing", "not found"),
])
def test_cli_rejects_bad_goal_files(tmp_path, capsys, small_set, case, expect):
    q, g = small_set["q_start"].copy(), small_set["goals"].copy()
    override = {
        "shape": {"goals": g.reshape(3, 6)},
        "dtype": {"q_start": (q * 0).astype(np.int64)},
        "nan": {"goals": np.where(np.arange(18).reshape(3, 2, 3) == 4, np.nan, g)},
        "inf": {"q_start": np.where(np.arange(39).reshape(3, 13) == 7, np.inf, q)},
        "limits": {"q_start": q + np.eye(3, 13) * 10.0},
    }.get(case)
    path = tmp_path / "nope.npz" if case == "missing" else _bad_goal_file(
        tmp_path, small_set, case, **override)
    out = tmp_path / "out"
    rc = evaluate.main(["--goals", str(path), "--out", str(out), "--solver", "dls"])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and expect in err
    assert "Traceback" not in err
    assert not list(tmp_path.glob("out*"))


@pytest.mark.parametrize("what", ["robot", "layout", "corrupt", "missing"])
def test_cli_rejects_bad_checkpoints(tmp_path, goal_file, tiny_policy, capsys, what):
    path = tmp_path / "ckpt.pt"
    spec = ActorSpec(kind="mlp", hidden=(32, 32))
    payload = policy_payload(build_actor(spec, R27), spec, {}, R27)
    if what == "robot":
        payload["robot_hash"] = "0" * 64
        torch.save(payload, path)
    elif what == "layout":
        payload["obs_layout_version"] = 99
        torch.save(payload, path)
    elif what == "corrupt":
        path.write_bytes(tiny_policy.read_bytes()[:100])
    rc = evaluate.main(["--goals", str(goal_file), "--out", str(tmp_path / "o"),
                        "--checkpoint", str(path)])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ")
    expect = {"robot": "another robot", "layout": "observation layout", "corrupt": "corrupt",
              "missing": "not found"}[what]
    assert expect in err
    assert not list(tmp_path.glob("o.*"))


def test_cli_exits_nonzero_without_traceback_in_a_process(tmp_path, small_set):
    path = _bad_goal_file(tmp_path, small_set, "nan", goals=np.full((3, 2, 3), np.nan))
    proc = subprocess.run([sys.executable, "-m", "kin_train.evaluate", "--goals", str(path),
                           "--out", str(tmp_path / "x"), "--solver", "dls"],
                          capture_output=True, text=True, cwd=Path(robot.__file__).parents[1])
    assert proc.returncode == 2
    assert "NaN or inf" in proc.stderr and "Traceback" not in proc.stderr


def test_evaluate_all_skips_missing_policy(tmp_path, goal_file, monkeypatch, capsys):
    def no_policy(robot=None):
        raise CheckpointError("no policy: none is shipped")

    monkeypatch.setattr(evaluate_all, "default_policy_path", no_policy)
    run = tmp_path / "run"
    rc = evaluate_all.main(["--run-dir", str(run), "--goals", str(goal_file), "--solvers",
                            "policy,dls,refine-near-goal", "--limit", "4"])
    captured = capsys.readouterr()
    assert rc == 0 and "skipping the policy rows" in captured.err
    md = (run / "results.md").read_text()
    assert "| dls |" in md and "| refine-near-goal |" in md and "| policy |" not in md
    results = json.loads((run / "results.json").read_text())
    assert [r["solver"] for r in results["results"]] == ["dls", "refine-near-goal"]
    assert results["n_pairs"] == 4 and results["notes"]
    assert (run / "dls.npz").is_file() and (run / "refine-near-goal.json").is_file()
    assert (run / "success_vs_tolerance.png").stat().st_size > 0
    assert "success_vs_tolerance.png" in md


def test_success_curve_counts_tolerance_and_path():
    """Pairs with larger hand errors 0.5 mm, 5 mm, 50 mm, and one at 0.1 mm whose path
    violated: 1/4 solved at 1 mm, 2/4 at 1 cm, 3/4 at 10 cm, never the violating one."""
    from kin_train.plots import success_curve

    dist = np.array([[0.0005, 0.0001], [0.002, 0.005], [0.05, 0.01], [0.0001, 0.0001]])
    violated = np.array([False, False, False, True])
    got = success_curve(dist, violated, np.array([1e-4, 1e-3, 1e-2, 0.1]))
    np.testing.assert_allclose(got, [0.0, 0.25, 0.5, 0.75])


def test_evaluate_all_rejects_unknown_solver(capsys):
    with pytest.raises(SystemExit) as exc:
        evaluate_all.main(["--solvers", "dls,magic"])
    assert exc.value.code == 2 and "magic" in capsys.readouterr().err


def test_auto_matmul_follows_the_cpu(monkeypatch):
    from kin_train import solvers

    """`--policy-matmul auto` is bfloat16 only where the CPU multiplies bfloat16 natively
    (emulated bfloat16 made the policy rollout 7x slower on an AVX2-only CPU); explicit
    choices pass through and unknown ones are refused."""
    for bf16, amx, expected in ((True, False, "bfloat16"), (False, True, "bfloat16"),
                                (False, False, "float32")):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=bf16: v,
                            raising=False)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx: v, raising=False)
        assert solvers.resolve_matmul("auto") == expected
        assert solvers.resolve_matmul("bfloat16") == "bfloat16"
        assert solvers.resolve_matmul("float32") == "float32"
    with pytest.raises(InputError, match="float16"):
        solvers.resolve_matmul("float16")


def test_solver_objects_are_reusable_and_a_user_can_register_one(model64, goal_file):
    """A solver built once answers batches and single pairs alike (the same path as a fresh
    one); a registered solver runs through the evaluation like the project's own."""
    import torch

    from kin_train.evaluate import run_solver
    from kin_train.goals import load_goal_file
    from kin_train.ik.common import SolveResult
    from kin_train.solvers import SOLVERS, Solver, make_solver, register

    q_start, goals = load_goal_file(goal_file, model64.robot)
    dls = make_solver("dls", model64)
    batch = dls.solve(q_start, goals)
    for k in range(2):
        one = dls.solve(q_start[k:k + 1], goals[k:k + 1])
        torch.testing.assert_close(one.q_final[0], batch.q_final[k], rtol=0, atol=1e-12)

    @register
    class StandStill(Solver):
        name = "stand-still"
        description = "does nothing"

        def solve(self, q_start, goals):
            q0, _ = self._inputs(q_start, goals)
            return SolveResult(q0[None], torch.zeros(q0.shape[0], dtype=torch.long), 0.0,
                               batched=True)

    try:
        ev = run_solver(make_solver("stand-still", model64), q_start, goals)
        assert ev.solver == "stand-still" and ev.arrays["q_final"].shape == q_start.shape
        np.testing.assert_allclose(ev.arrays["q_final"], q_start)
    finally:
        SOLVERS.pop("stand-still")
