"""The transfer-test CLI, its metrics and the renderer fallback."""

from __future__ import annotations

import json
import subprocess
import sys

import mujoco
import numpy as np
import pytest

import robot
from dyn_test import transfer
from dyn_test.metrics import summarise, table
from kin_train.goals import DEFAULT_EVAL_SEED, generate_goal_set, save_goal_file

R27 = robot.load_robot("humanoid27")


@pytest.fixture(scope="module")
def goal_file(tmp_path_factory, model64):
    path = tmp_path_factory.mktemp("goals") / "goals.npz"
    save_goal_file(path, generate_goal_set(model64, 3, 11))
    return path


def _run(argv, capsys):
    rc = transfer.main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


def test_cli_writes_json_npz_snapshots_and_video(goal_file, tmp_path, capsys):
    prefix = tmp_path / "out" / "t"
    rc, out, err = _run(["--goals", goal_file, "--out", prefix, "--scripted", "jacobian",
                         "--episodes", 2, "--steps", 12, "--snapshots", 1, "--video",
                         "--renderer", "matplotlib", "--quiet"], capsys)
    assert rc == 0, err
    summary = json.loads((prefix.parent / "t.json").read_text())
    for key in ("dynamic_success_rate", "kinematic_success_rate", "falls", "transfer_ratio",
                "dynamic", "kinematic", "per_pair", "timing", "settings", "policy"):
        assert key in summary
    assert summary["pairs"] == 2 and len(summary["per_pair"]) == 2
    pair = summary["per_pair"][0]
    assert {"success", "final_error_mm", "fell", "min_cop_margin_m", "max_foot_slip_mm",
            "collision_pairs"} <= set(pair["dynamic"])
    assert {"success", "final_error_mm", "min_zmp_margin_m"} <= set(pair["kinematic"])
    assert summary["settings"]["substeps"] * summary["settings"]["physics_timestep_s"] == \
        pytest.approx(0.05)
    assert summary["timing"]["physics_steps"] == 2 * 12 * 25
    with np.load(prefix.parent / "t.npz") as f:
        assert f["q_final"].shape == (2, 13) and f["hands_final"].shape == (2, 2, 3)
        assert f["success"].shape == (2,) and f["cop_margin"].shape == (2, 13)
    assert (prefix.parent / "t_snapshot_000.png").stat().st_size > 1000
    assert any(p.name.startswith("t_episode_000") for p in prefix.parent.iterdir())
    assert "kinematic" in out and "dynamic" in out and "success rate" in out


def test_cli_generates_a_missing_goal_file_when_asked(tmp_path, capsys):
    goals = tmp_path / "new_goals.npz"
    rc, _, err = _run(["--goals", goals, "--generate-goals", "--out", tmp_path / "o",
                       "--scripted", "zero", "--episodes", 2, "--steps", 2, "--snapshots", 0,
                       "--quiet"], capsys)
    assert rc == 0, err
    with np.load(goals) as f:
        assert f["q_start"].shape == (2, 13)
        assert int(f["seed"]) == transfer.TRANSFER_GOAL_SEED != DEFAULT_EVAL_SEED


@pytest.mark.parametrize("case", ["missing", "malformed", "missing_keys", "bad_checkpoint",
                                  "bad_episodes"])
def test_cli_bad_inputs_give_a_clear_error_and_exit_2(case, goal_file, tmp_path, capsys):
    goals, extra = goal_file, ["--scripted", "zero"]
    if case == "missing":
        goals = tmp_path / "nope.npz"
    elif case == "malformed":
        goals = tmp_path / "bad.npz"
        goals.write_bytes(b"not a zip file")
    elif case == "missing_keys":
        goals = tmp_path / "keys.npz"
        np.savez(goals, q_start=np.zeros((2, 13)))
    elif case == "bad_checkpoint":
        bad = tmp_path / "bad.pt"
        bad.write_bytes(b"garbage")
        extra = ["--checkpoint", bad]
    else:
        extra = ["--scripted", "zero", "--episodes", 0]
    rc, _, err = _run(["--goals", goals, "--out", tmp_path / "o", "--quiet", *extra], capsys)
    assert rc == 2
    assert err.startswith("error: ") and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_module_entry_point_reports_errors_without_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "dyn_test.transfer", "--goals",
                           str(tmp_path / "missing.npz"), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "not found" in proc.stderr and "Traceback" not in proc.stderr


def test_cli_runs_a_policy_checkpoint(goal_file, tmp_path, capsys):
    import torch

    from kin_train.networks import ActorSpec, build_actor
    from kin_train.policy import save_policy

    torch.manual_seed(0)
    spec = ActorSpec(kind="mlp", hidden=(16,))
    path = tmp_path / "policy.pt"
    save_policy(path, build_actor(spec, R27), spec, {}, R27)
    rc, out, err = _run(["--goals", goal_file, "--out", tmp_path / "p", "--checkpoint", path,
                         "--episodes", 1, "--steps", 5, "--snapshots", 0, "--quiet"], capsys)
    assert rc == 0, err
    summary = json.loads((tmp_path / "p.json").read_text())
    assert summary["policy"] == f"checkpoint:{path}"


def _rec(success, fell=False, unstable=False, collided=False, err=(1.0, 2.0)):
    return {"success": success, "failure": "" if success else "fell" if fell else "x",
            "final_error_mm": list(err), "fell": fell, "diverged": False,
            "unstable_any": unstable, "collided_any": collided, "min_cop_margin_m": 0.02,
            "min_zmp_margin_m": 0.03, "max_foot_slip_mm": 0.1, "unchecked_overlap_steps": 0,
            "steps_to_reach": 10}


def test_summary_rates_and_ratio():
    dyn = [_rec(True), _rec(False, fell=True), _rec(True), _rec(False, unstable=True)]
    kin = [_rec(True), _rec(True), _rec(True), _rec(False)]
    s = summarise(dyn, kin)
    assert s["dynamic_success_rate"] == 0.5 and s["kinematic_success_rate"] == 0.75
    assert s["transfer_ratio"] == pytest.approx(0.5 / 0.75)
    assert s["falls"] == 1 and s["kinematic_only"] == 1 and s["both_succeeded"] == 2
    assert s["dynamic"]["final_error_mm"]["left"]["mean"] == pytest.approx(1.0)
    assert s["dynamic"]["unstable_fraction"] == 0.25
    assert "transfer ratio" in table(s)
    assert "governor" not in s["dynamic"]
    for r, (slowed, short) in zip(dyn, [(0, 0), (5, 1), (2, 0), (0, 0)], strict=True):
        r.update(governor_slowed_steps=slowed, governor_short_steps=short)
    g = summarise(dyn, kin)["dynamic"]["governor"]
    assert g == {"episodes_slowed": 2, "slowed_steps": 7, "max_slowed_steps": 5,
                 "short_steps": 1}
    assert "episodes slowed by the governor" in table(summarise(dyn, kin))


def test_renderer_falls_back_to_matplotlib_without_gl(scene_model, monkeypatch):
    from dyn_test import render

    def no_gl(*args, **kwargs):
        raise RuntimeError("no OpenGL here")

    monkeypatch.setattr(mujoco, "Renderer", no_gl)
    r = render.FrameRenderer(scene_model, width=160, height=120)
    assert r.backend == "matplotlib"
    data = mujoco.MjData(scene_model)
    mujoco.mj_resetDataKeyframe(scene_model, data, 0)
    frame = r.render(data.qpos, np.zeros((2, 3)))
    assert frame.shape == (120, 160, 3) and frame.dtype == np.uint8
    assert frame.std() > 0  # something was drawn


def test_action_scale_wraps_the_policy_and_rejects_bad_values(tmp_path):
    import torch

    from dyn_test.transfer import ScaledPolicy, main

    scaled = ScaledPolicy(lambda obs: torch.ones(obs.shape[0], 13), 0.25)
    assert torch.equal(scaled(torch.zeros(2, 30)), torch.full((2, 13), 0.25))
    code = main(["--goals", str(tmp_path / "g.npz"), "--out", str(tmp_path / "o"),
                 "--scripted", "zero", "--generate-goals", "--episodes", "1",
                 "--action-scale", "1.5", "--quiet"])
    assert code == 2
