"""Faults and bad inputs end in one clear line, never run code from a file, never report a
broken path as clean and lose nothing (docs/reliability.md lists the trials)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from kin_train.policy import CheckpointError, default_policy_path, load_policy

REPO = Path(__file__).resolve().parents[2]


class _Payload:
    """Unpickling this calls os.system, which creates the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _plant(path: Path, marker: Path, nested: bool = False) -> Path:
    payload = {"format": "humanoid-multi-ik/policy/v1", "actor_spec": _Payload(marker)}
    torch.save({"policy": payload} if nested else payload, path)
    return path


def _shipped_payload() -> dict:
    return torch.load(default_policy_path(), map_location="cpu", weights_only=True)


def test_shipped_policy_loads_with_weights_only():
    payload = _shipped_payload()
    assert isinstance(payload["actor_state"], dict)
    policy = load_policy(default_policy_path())
    for k, v in policy.actor.state_dict().items():
        assert torch.equal(v, payload["actor_state"][k]), k


@pytest.mark.parametrize("nested", [False, True])  # a policy file, a training checkpoint
def test_a_planted_payload_never_runs(tmp_path, nested):
    marker = tmp_path / "ran"
    path = _plant(tmp_path / "evil.pt", marker, nested)
    with pytest.raises(CheckpointError, match=r"refused: loading it would call `posix.system`"):
        load_policy(path)
    assert not marker.exists()


def test_evaluate_and_resume_refuse_a_planted_payload(tmp_path, capsys):
    from kin_train import evaluate, train
    from kin_train.config import make_config, to_dict

    marker = tmp_path / "ran"
    evil = _plant(tmp_path / "evil.pt", marker)
    goals = tmp_path / "g.npz"
    assert _goals_cli(goals, 3) == 0
    code = evaluate.main(["--goals", str(goals), "--out", str(tmp_path / "ev"),
                          "--checkpoint", str(evil), "--no-compile"])
    err = capsys.readouterr().err
    assert code == 2 and "refused" in err and len(err.strip().splitlines()) == 1
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(to_dict(make_config("paper"))))
    _plant(run / "checkpoint.pt", marker, nested=True)
    code = train.main(["--resume", str(run), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "refused" in err and len(err.strip().splitlines()) == 1
    assert not marker.exists()
    assert not (tmp_path / "ev.npz").exists()


def _goals_cli(path: Path, n: int) -> int:
    from kin_train import goals

    return goals.main(["--n", str(n), "--seed", "3", "--out", str(path)])


def test_policy_without_actor_spec_is_one_line(tmp_path):
    payload = _shipped_payload()
    del payload["actor_spec"]
    torch.save(payload, tmp_path / "p.pt")
    with pytest.raises(CheckpointError, match="has no actor_spec"):
        load_policy(tmp_path / "p.pt")


def test_weights_that_do_not_fit_name_the_first_key_and_shapes(tmp_path):
    payload = _shipped_payload()
    key = next(k for k, v in payload["actor_state"].items() if v.ndim == 2)
    shape = tuple(payload["actor_state"][key].shape)
    payload["actor_state"][key] = torch.zeros(shape[0] + 1, shape[1])
    torch.save(payload, tmp_path / "p.pt")
    with pytest.raises(CheckpointError) as info:
        load_policy(tmp_path / "p.pt")
    text = str(info.value)
    assert f"actor_state.{key} is ({shape[0] + 1}, {shape[1]}) in the file, {shape} here" in text
    assert len(text) < 400 and "\n" not in text


# --- training: counted schedule, resume, disk and permission errors -------------------------
_TINY_APG = ["--preset", "default", "--env.num_envs", "8", "--env.pool_size", "256",
             "--apg.horizon", "2", "--apg.compile", "false", "--apg.hidden", "16",
             "--validate_every", "0", "--quiet"]
_TINY_DDPG = ["--preset", "paper", "--env.num_envs", "4", "--env.episode_length", "10",
              "--env.pool_size", "512", "--ddpg.actor_hidden", "32", "16",
              "--ddpg.critic_hidden", "32", "16", "--ddpg.warmup_steps", "64", "--quiet"]


def _tiny_apg_config(**top):
    from kin_train.config import make_config

    return make_config("default", {"env": {"num_envs": 8, "pool_size": 256},
                                   "apg": {"horizon": 2, "compile": False, "hidden": (16,)},
                                   "validate_every": 0, **top})


def _trainer_state(run: Path) -> dict:
    return torch.load(run / "checkpoint.pt", weights_only=True)["trainer"]


def _assert_same_state(a, b, where=""):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same_state(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_state(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_a_resumed_run_under_a_time_budget_continues_bitwise(tmp_path, monkeypatch):
    """The default preset's kind of run (a 1500-s budget and max_updates): one run straight
    through, one interrupted after its checkpoint at update 3 and resumed. Their final states
    (actor, weight average, Adam, RNGs, envs) are bitwise equal: the learning rate follows the
    updates, not the clock."""
    from kin_train import train as train_mod

    cfg = _tiny_apg_config(max_updates=6, checkpoint_every=3, time_budget_s=1500.0)
    train_mod.train(cfg, tmp_path / "a", quiet=True)

    real_make = train_mod.make_trainer

    def interrupted(cfg):
        trainer = real_make(cfg)
        iterate = trainer.iterate

        def step():
            if trainer.updates == 4:  # the checkpoint holds update 3
                raise KeyboardInterrupt
            return iterate()

        trainer.iterate = step
        return trainer

    monkeypatch.setattr(train_mod, "make_trainer", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(cfg, tmp_path / "b", quiet=True)
    monkeypatch.setattr(train_mod, "make_trainer", real_make)
    assert _trainer_state(tmp_path / "b")["updates"] == 3
    train_mod.train(cfg, tmp_path / "b", resume=True, quiet=True)
    a, b = _trainer_state(tmp_path / "a"), _trainer_state(tmp_path / "b")
    assert a["updates"] == b["updates"] == 6
    _assert_same_state(a, b)


def test_a_decaying_schedule_without_a_counted_horizon_is_refused(tmp_path, capsys):
    from kin_train import train as train_mod

    code = train_mod.main([*_TINY_APG, "--max_updates", "0", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and "--max_updates" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_resume_with_other_network_settings_names_the_first_mismatch(tmp_path, capsys):
    from kin_train import train as train_mod

    run = tmp_path / "run"
    assert train_mod.main([*_TINY_DDPG, "--max_episodes", "4", "--run-dir", str(run)]) == 0
    capsys.readouterr()
    code = train_mod.main(["--resume", str(run), "--ddpg.actor_hidden", "64", "16", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and len(err) < 400, err
    assert "is (32, 30) in the file, (64, 30) here" in err
    code = train_mod.main(["--resume", str(run), "--preset", "default", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "--preset does not go with --resume" in err


def test_a_full_disk_during_training_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    """The second checkpoint write fails with ENOSPC: one line, exit 2, the first checkpoint
    (update 2) intact and no temporary left."""
    import errno

    from kin_train import outputs
    from kin_train import train as train_mod

    real_write = outputs._write_temporary
    writes = []

    def full(path, data):
        if path.name == "checkpoint.pt":
            writes.append(path)
            if len(writes) >= 2:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(path, data)

    monkeypatch.setattr(outputs, "_write_temporary", full)
    run = tmp_path / "run"
    code = train_mod.main([*_TINY_APG, "--max_updates", "6", "--checkpoint_every", "2",
                           "--run-dir", str(run)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "no space left" in err and "checkpoint.pt is intact" in err
    assert _trainer_state(run)["updates"] == 2
    assert not list(run.glob(".*.tmp"))


def test_a_file_size_limit_during_training_keeps_the_last_checkpoint(tmp_path):
    """In a real process under RLIMIT_FSIZE: a resumed run whose next checkpoint (its replay
    buffer has grown) no longer fits the limit ends in one line, exit 2; the checkpoint it
    resumed from is unchanged."""
    import resource
    import subprocess
    import sys

    from kin_train import train as train_mod

    run = tmp_path / "run"
    assert train_mod.main([*_TINY_DDPG, "--max_episodes", "12", "--run-dir", str(run)]) == 0
    before = (run / "checkpoint.pt").read_bytes()
    limit = len(before) + 4096

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    res = subprocess.run([sys.executable, "-m", "kin_train.train", "--resume", str(run),
                          "--max_episodes", "60", "--quiet"], cwd=REPO, capture_output=True,
                         text=True, timeout=300, preexec_fn=limited)
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert "file too large" in res.stderr and "is intact" in res.stderr
    assert (run / "checkpoint.pt").read_bytes() == before
    assert not list(run.glob(".*.tmp"))


def test_stale_temporaries_of_a_killed_write_are_removed_at_start(tmp_path, capsys):
    from kin_train.outputs import prepare_output, temporary_file

    run = tmp_path / "run"
    run.mkdir()
    old = run / ".checkpoint.pt.k3v9_x2q.tmp"  # a writer without the pid in the name
    old.write_bytes(b"partial")
    dead = run / ".checkpoint.pt.999999999.ab12cd34.tmp"  # a process that no longer runs
    dead.write_bytes(b"partial")
    fd, live = temporary_file(run / "policy.pt")  # this process: a write in progress
    os.close(fd)
    keep = run / "notes.tmp"
    keep.write_text("not a temporary of ours")
    prepare_output(run, "--run-dir")
    assert not old.exists() and not dead.exists()
    assert Path(live).exists() and keep.exists()
    assert "removed 2 stale temporary" in capsys.readouterr().err


def test_an_unwritable_run_dir_ends_before_training(tmp_path, capsys):
    from kin_train import train as train_mod

    blocker = tmp_path / "file"
    blocker.write_text("")
    code = train_mod.main([*_TINY_APG, "--max_updates", "2", "--run-dir", str(blocker / "run")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--run-dir" in err, err


def test_ctrl_c_in_training_is_one_line_and_130(tmp_path, monkeypatch, capsys):
    from kin_train import train as train_mod

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "make_trainer", interrupted)
    code = train_mod.main([*_TINY_APG, "--max_updates", "2", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 130 and err.strip() == "interrupted"


# --- evaluation: non-finite paths, goal ranges, files ---------------------------------------
def _strict_json(path: Path) -> dict:
    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def _policy_variant(tmp_path: Path, name: str, change) -> Path:
    payload = _shipped_payload()
    change(payload)
    torch.save(payload, tmp_path / name)
    return tmp_path / name


@pytest.fixture(scope="module")
def goal_file(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("goals") / "g.npz"
    assert _goals_cli(path, 130) == 0
    return path


def test_nan_weights_give_a_violating_failed_path_and_strict_json(tmp_path, goal_file, capsys):
    """A policy with NaN weights: every path is non-finite, so it violates and fails (it was
    reported as 0 % violation), and the JSON holds null where a figure is undefined."""
    from kin_train import evaluate

    def poison(payload):
        key = next(iter(payload["actor_state"]))
        payload["actor_state"][key] = torch.full_like(payload["actor_state"][key], float("nan"))

    bad = _policy_variant(tmp_path, "nan.pt", poison)
    out = tmp_path / "ev"
    assert evaluate.main(["--goals", str(goal_file), "--limit", "4", "--steps", "3",
                          "--no-compile", "--checkpoint", str(bad), "--out", str(out)]) == 0
    summary = _strict_json(out.with_suffix(".json"))
    m = summary["metrics"]
    assert m["success_rate"] == 0.0 and m["clean_rate"] == 0.0
    assert m["violation_path"]["any"] == 1.0 and m["non_finite_path"] == 1.0
    assert m["error_mm"]["left"]["median"] is None
    capsys.readouterr()


def test_path_states_mark_non_finite_steps_as_violations():
    from kin_train.metrics import PathStates, compute_metrics

    T1, n = 4, 3
    dist = torch.full((T1, n, 2), 0.001, dtype=torch.float64)
    margin = torch.full((T1, n), 0.05, dtype=torch.float64)
    dist[2, 1] = float("nan")  # pair 1: NaN hands mid-path
    margin[3, 2] = float("inf")  # pair 2: an infinite margin at the end
    states = PathStates(dist, margin, torch.zeros(T1, n, dtype=torch.bool),
                        margin < 0.01, torch.zeros(n, 13, dtype=torch.float64),
                        torch.zeros(n, 2, 3, dtype=torch.float64))
    assert states.violation.any(0).tolist() == [False, True, True]
    assert states.succeeded(0.01).tolist() == [True, False, False]
    m = compute_metrics(states, 1.0)
    assert m["violation_path"]["any"] == pytest.approx(2 / 3)
    assert m["non_finite_path"] == pytest.approx(2 / 3)


def test_goals_beyond_reach_are_refused_in_one_line(tmp_path, goal_file, capsys):
    import numpy as np

    from kin_train import evaluate

    with np.load(goal_file) as f:
        data = {k: f[k] for k in f.files}
    data["goals"] = data["goals"].copy()
    data["goals"][1, 0] = [1e30, 0.0, 0.5]
    np.savez(tmp_path / "far.npz", **data)
    code = evaluate.main(["--goals", str(tmp_path / "far.npz"), "--no-compile",
                          "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
    assert "goals row 1 (left hand) is 1e+30 m from the world origin, beyond the robot's " \
           "reach" in err


@pytest.mark.parametrize("content", ["garbage", "object"])
def test_a_garbage_goal_file_is_one_line_without_pickle_advice(tmp_path, content, capsys):
    import numpy as np

    from kin_train import evaluate

    path = tmp_path / "g.npz"
    if content == "garbage":
        path.write_bytes(os.urandom(2000))
    else:
        np.savez(path, q_start=np.array([{"a": 1}], dtype=object), goals=np.zeros((1, 2, 3)))
    code = evaluate.main(["--goals", str(path), "--no-compile", "--out", str(tmp_path / "ev")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "allow_pickle" not in err and "pickle.load" not in err
    assert ("not a .npz archive" if content == "garbage" else "object arrays") in err


def _no_solver(*a, **k):
    raise AssertionError("the solver ran before the output was checked")


def test_evaluate_out_that_cannot_be_written_ends_before_the_solver(tmp_path, goal_file,
                                                                    monkeypatch, capsys):
    from kin_train import evaluate, outputs

    monkeypatch.setattr(evaluate, "run_solver", _no_solver)
    blocker = tmp_path / "file"
    blocker.write_text("")
    code = evaluate.main(["--goals", str(goal_file), "--out", str(blocker / "sub" / "ev")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--out" in err, err

    def denied(*a, **k):  # a folder without write permission (root ignores mode bits)
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(outputs.tempfile, "mkstemp", denied)
    (tmp_path / "ro").mkdir()
    code = evaluate.main(["--goals", str(goal_file), "--out", str(tmp_path / "ro" / "ev")])
    err = capsys.readouterr().err
    assert code == 2 and err.strip() == \
        f"error: --out: cannot write into the folder {tmp_path / 'ro'}: Permission denied"


def test_the_evaluation_pair_is_replaced_together(tmp_path, monkeypatch):
    """The .json write fails (a full disk) after the .npz was written: neither file changes."""
    import errno

    import numpy as np

    from kin_train import outputs
    from kin_train.evaluate import Evaluation, save_evaluation

    prefix = tmp_path / "ev"
    save_evaluation(prefix, Evaluation("policy", {"a": 1.0}, {"x": np.zeros(3)}))
    old = {s: prefix.with_name("ev" + s).read_bytes() for s in (".npz", ".json")}
    real = outputs._write_temporary

    def full(path, data):
        if path.suffix == ".json":
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, data)

    monkeypatch.setattr(outputs, "_write_temporary", full)
    with pytest.raises(outputs.OutputError, match=r"ev.json: no space left on the device"):
        save_evaluation(prefix, Evaluation("policy", {"a": 2.0}, {"x": np.ones(3)}))
    assert {s: prefix.with_name("ev" + s).read_bytes() for s in (".npz", ".json")} == old
    assert not list(tmp_path.glob(".*.tmp"))


def test_strict_json_has_no_nan_tokens(tmp_path):
    import numpy as np

    from kin_train.policy import atomic_write_json

    atomic_write_json(tmp_path / "s.json", {"a": float("nan"), "b": [np.float64("inf"), 1.5],
                                             "c": np.array([np.nan, 2.0])})
    assert _strict_json(tmp_path / "s.json") == {"a": None, "b": [None, 1.5], "c": [None, 2.0]}


@pytest.mark.parametrize("solver", ["policy", "policy+shield"])
def test_a_chunked_evaluation_equals_the_whole_one(goal_file, solver):
    """130 pairs in chunks of 64 (64, 64, 2) against one batch: every per-pair flag, count
    and rate the same, positions and errors to float32 rounding (the rollout's kernels see
    another batch: see join_evaluations), and the chunks are counted."""
    import numpy as np

    from kin_train.evaluate import load_pairs, run_solver

    q_start, goals = _pairs(goal_file, load_pairs)
    kw = dict(steps=8, policy_matmul="float32", progress=False)
    whole = run_solver(solver, q_start, goals, chunk=None, **kw)
    parts = run_solver(solver, q_start, goals, chunk=50, **kw)  # rounded up to 64
    assert parts.info["chunks"] == 3 and parts.info["chunk_pairs"] == 64
    assert whole.arrays.keys() == parts.arrays.keys()
    for k, a in whole.arrays.items():
        if a.dtype.kind in "biu":  # flags, steps, iterations: exactly
            assert np.array_equal(a, parts.arrays[k]), k
        else:
            np.testing.assert_allclose(a, parts.arrays[k], rtol=0, atol=1e-5, err_msg=k)
    timing = ("solve_time_s", "time_per_pair_ms")
    for k, v in whole.metrics.items():
        if isinstance(v, dict) and k != "error_mm":
            assert v == parts.metrics[k], k
        elif isinstance(v, float) and k not in timing and "margin" not in k:
            assert v == parts.metrics[k], k
    for hand in ("left", "right"):
        for stat, v in whole.metrics["error_mm"][hand].items():
            assert parts.metrics["error_mm"][hand][stat] == pytest.approx(v, abs=1e-2)


def _pairs(goal_file, load_pairs):
    """load_pairs with or without the robot argument (the API is being extended)."""
    import inspect

    if "robot" in inspect.signature(load_pairs).parameters:
        from robot import DEFAULT_ROBOT, load_robot

        return load_pairs(goal_file, None, load_robot(DEFAULT_ROBOT))
    return load_pairs(goal_file, None)


def test_ctrl_c_in_each_tool_is_one_line_and_130(tmp_path, goal_file, monkeypatch, capsys):
    from kin_train import evaluate, evaluate_all, goals

    def interrupt(*a, **k):
        raise KeyboardInterrupt

    out = tmp_path / "ev"
    for s in (".npz", ".json"):
        out.with_name("ev" + s).write_text("old")
    monkeypatch.setattr(evaluate, "run_solver", interrupt)
    assert evaluate.main(["--goals", str(goal_file), "--out", str(out)]) == 130
    monkeypatch.setattr(evaluate_all, "run_solver", interrupt)
    assert evaluate_all.main(["--goals", str(goal_file), "--solvers", "dls",
                              "--run-dir", str(tmp_path / "all")]) == 130
    monkeypatch.setattr(goals, "generate_goal_set", interrupt)
    assert goals.main(["--n", "3", "--out", str(tmp_path / "g.npz")]) == 130
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 3 and all(line.startswith("interrupted") for line in lines)
    assert all(out.with_name("ev" + s).read_text() == "old" for s in (".npz", ".json"))
    assert not (tmp_path / "g.npz").exists()


@pytest.mark.parametrize("content", ["random", "truncated"])
def test_random_or_truncated_files_are_corrupt_not_code(tmp_path, content):
    data = default_policy_path().read_bytes()
    path = tmp_path / "p.pt"
    path.write_bytes(os.urandom(5000) if content == "random" else data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt") as info:
        load_policy(path)
    assert "would call" not in str(info.value) and len(str(info.value)) < 300
