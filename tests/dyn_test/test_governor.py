"""The controller's ZMP governor: untouched slow motions, the largest safe fraction, and a
fast lean that it keeps from toppling the robot under MuJoCo dynamics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import robot
from dyn_test.env import DynConfig, make_environment
from dyn_test.episode import run_episode
from dyn_test.governor import GovernorConfig, ZMPGovernor
from dyn_test.scripted import JointTargetPolicy
from kin_train.dynamics import MomentumZMP
from tests.poses import GOALS, pose

R27 = robot.load_robot("humanoid27")

LEAN = pose(abs_y=0.9, bust_y=0.7, l_shoulder_y=-1.6, r_shoulder_y=-1.6)  # ZMP past the toes


def _path(target: np.ndarray, steps: int, speed: float) -> np.ndarray:
    """Configurations from standing towards `target`, each joint at most `speed` rad/step."""
    q = [R27.q_standing.copy()]
    for _ in range(steps):
        q.append(q[-1] + np.clip(target - q[-1], -speed, speed))
    return np.array(q)


def test_a_slow_motion_passes_unchanged_and_margins_match_momentum_zmp(model64):
    path = _path(pose(l_shoulder_y=-0.8, r_shoulder_y=-0.5), 20, 0.004)
    gov = ZMPGovernor(R27)
    gov.reset(path[0])
    ref = MomentumZMP(model64, R27.control_dt)
    ref.restart(torch.as_tensor(path[:1]))
    for a, b in zip(path, path[1:]):
        q, f, margin = gov(a, b)
        assert f == 1.0
        np.testing.assert_allclose(q, b, rtol=0, atol=1e-15)
        np.testing.assert_allclose(margin, float(ref.step(torch.as_tensor(b[None]))[1][0]),
                                   atol=1e-12)
    assert gov.slowed == 0


def test_a_fast_lean_takes_the_largest_fraction_that_keeps_the_margin(model64):
    """Each period against a search of the same fractions with a MomentumZMP copy."""
    cfg = GovernorConfig(buffer=0.003)
    gov = ZMPGovernor(R27, cfg)
    path = _path(LEAN, 40, 0.06)
    gov.reset(path[0])
    q_cmd = path[0]
    taken = []
    for b in path[1:]:
        state = [x.clone() for x in (gov.zmp.p1, gov.zmp.R1, gov.zmp.c1, gov.zmp.L1, gov.zmp.Pz1)]
        margins = []
        for f in cfg.fractions:
            cand = torch.as_tensor(q_cmd + f * (b - q_cmd))[None]
            margins.append(float(gov.zmp._step(cand, *state)[1][0]))
        margins = np.array(margins)
        expected = int(np.argmax(margins))
        for thr in (gov.min_margin + cfg.buffer, gov.min_margin):
            if (margins >= thr).any():
                expected = int(np.argmax(margins >= thr))
                break
        q_new, f, m = gov(q_cmd, b)
        assert f == cfg.fractions[expected]
        assert m == pytest.approx(margins[expected], abs=1e-12)
        taken.append(f)
        q_cmd = q_new
    assert gov.slowed > 0 and min(taken) < 1.0  # the lean is fast enough to be slowed


def test_a_call_before_reset_is_a_clear_error():
    with pytest.raises(RuntimeError, match="reset"):
        ZMPGovernor(R27)(R27.q_standing, R27.q_standing)


@pytest.mark.parametrize("kwargs", [dict(buffer=-0.001), dict(buffer=float("nan")),
                                    dict(fractions=(0.5, 0.25)),
                                    dict(fractions=(1.0, 0.5, 0.75)), dict(fractions=())])
def test_bad_settings_are_rejected(kwargs):
    with pytest.raises(ValueError, match="GovernorConfig"):
        GovernorConfig(**kwargs)


def test_governor_keeps_a_toppling_fast_lean_standing(kin_pairs):
    """A fast torso lean towards a posture that is statically stable (margin ~5 cm) topples
    the robot under MuJoCo at full speed; the same command through the governor does not."""
    target = pose(abs_y=0.3, bust_y=0.3)
    policy = JointTargetPolicy(R27, target, speed=1.0, gain=1.0)
    fell = {}
    for governed in (False, True):
        cfg = DynConfig(zmp_governor=GovernorConfig() if governed else None)
        env, task = make_environment(R27, cfg, seed=0, pairs=kin_pairs)
        r = run_episode(env, task, policy, R27.q_standing, GOALS, steps=40)
        assert not r.diverged
        fell[governed] = r.fell
        if governed:
            assert task.governor.slowed > 0
    assert fell == {False: True, True: False}


def test_compiled_governor_equals_the_eager_one():
    """The transfer CLI runs the governor compiled: same fractions and margins as eager."""
    path = _path(LEAN, 12, 0.06)
    results = []
    for compiled in (False, True):
        gov = ZMPGovernor(R27, compile=compiled)
        gov.reset(path[0])
        q_cmd, out = path[0], []
        for b in path[1:]:
            q_cmd, f, m = gov(q_cmd, b)
            out.append((f, m))
        results.append(out)
    assert [f for f, _ in results[0]] == [f for f, _ in results[1]]
    np.testing.assert_allclose([m for _, m in results[0]], [m for _, m in results[1]],
                               rtol=0, atol=1e-9)
