"""The safety shield: valid paths from valid starts, untouched valid steps, largest safe step."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import robot
from dyn_test.scripted import JointTargetPolicy
from kin_train.deploy.shield import SafetyShield, ShieldConfig
from kin_train.env import EnvConfig, ReachEnv, reward_terms
from kin_train.metrics import evaluate_path
from kin_train.observation import build_observation
from kin_train.rollout import rollout
from tests.poses import COLLIDE, GOALS, pose

R27 = robot.load_robot("humanoid27")

#: a deep forward lean (ZMP past the toes)
LEAN = pose(abs_y=0.9, bust_y=0.7, l_shoulder_y=-1.6, r_shoulder_y=-1.6)
STILL = R27.q_standing


def _run(model, shield: bool | ShieldConfig, steps: int = 60):
    q = np.stack([R27.q_standing] * 3)
    targets = torch.as_tensor(np.stack([COLLIDE, LEAN, STILL]))

    def policy(obs):  # each row drives towards its own target
        acts = [JointTargetPolicy(R27, t, speed=0.5)(obs[i:i + 1]) for i, t in enumerate(targets)]
        return torch.cat(acts)

    return rollout(policy, q, np.stack([GOALS] * 3), steps=steps, model=model,
                   dtype=model.dtype, shield=shield)


@pytest.mark.parametrize("dtype", ["float64", "float32"])
def test_shield_keeps_a_colliding_and_a_toppling_motion_valid(request, model64, dtype):
    """In float64 and in float32 (the evaluation's rollout dtype), judged in float64."""
    model = request.getfixturevalue(f"model{dtype[-2:]}")
    free = _run(model, shield=False)
    assert free.collided[:, 0].any() and free.unstable[:, 1].any()  # the motions do violate
    safe = _run(model, shield=True)
    # judged independently on the whole path: no step unstable or colliding
    states = evaluate_path(model64, safe.q.double(), safe.goals.double())
    assert not (states.collided | states.unstable).any()
    assert not safe.violation.any()
    assert safe.shielded[:, 0].any() and safe.shielded[:, 1].any()
    assert not safe.shielded[:, 2].any() and not safe.held[2]
    # the shield only touches invalid steps: up to the first shortened one, paths are equal
    for row in (0, 1):
        first = int(safe.shielded[:, row].nonzero()[0, 0])
        torch.testing.assert_close(safe.q[:first + 1, row], free.q[:first + 1, row],
                                   rtol=0, atol=0)
        assert not torch.equal(safe.q[first + 1, row], free.q[first + 1, row])
    torch.testing.assert_close(safe.q[:, 2], free.q[:, 2], rtol=0, atol=0)
    # the colliding row still moves until it is close to contact, it does not freeze at once
    assert (safe.q[-1, 0] - safe.q[0, 0]).abs().max() > 0.3


def test_projection_slides_along_the_constraint(model64):
    """With `project`, an invalid step is first projected onto the linearised constraints: the
    colliding and the toppling motions stay valid, are held less, and get at least as close
    to their targets as when the shield only shortens."""
    plain = _run(model64, shield=True)
    slide = _run(model64, shield=ShieldConfig(project=True))
    states = evaluate_path(model64, slide.q, slide.goals)
    assert not (states.collided | states.unstable).any()
    assert slide.held.sum() <= plain.held.sum() and slide.shielded[:, :2].any()
    targets = torch.as_tensor(np.stack([COLLIDE, LEAN]))
    gap_plain = (plain.q[-1, :2] - targets).norm(dim=-1)
    gap_slide = (slide.q[-1, :2] - targets).norm(dim=-1)
    assert (gap_slide <= gap_plain + 1e-9).all() and (gap_slide < gap_plain - 0.05).any()


def test_project_finds_the_closest_feasible_step(model64):
    """ConstrainedIK.project against its definition on a case with a known answer: far from
    every constraint the projection of a small step is the step itself; pushed past a joint
    limit it is clipped there."""
    from kin_train.ik.constrained import ConstrainedIK

    ik = ConstrainedIK(model64)
    q = torch.as_tensor(STILL)[None]
    s = model64(q)
    small = torch.full((1, 13), 1e-3, dtype=torch.float64)
    torch.testing.assert_close(ik.project(q, small, s.margin, s.pair_depth), small)
    far = torch.zeros(1, 13, dtype=torch.float64)
    far[0, 0] = 10.0  # way past the first joint's upper limit
    out = ik.project(q, far, s.margin, s.pair_depth)
    assert out[0, 0] <= model64.upper[0] - q[0, 0] + 1e-12
    bound = torch.full((13,), 0.01, dtype=torch.float64)
    assert ik.project(q, far, s.margin, s.pair_depth, bound).abs().max() <= 0.01 + 1e-12


def test_correct_takes_the_largest_valid_fraction(model64):
    """Against a row-by-row search over the fractions on the same model."""
    cfg = ShieldConfig(fractions=(0.75, 0.5, 0.25, 0.1, 0.0))
    shield = SafetyShield(model64, cfg)
    gen = torch.Generator().manual_seed(3)
    q_prev = torch.as_tensor(np.stack([STILL] * 6))
    direction = torch.as_tensor(np.stack([COLLIDE, LEAN] * 3)) - q_prev
    scale = torch.rand(6, 1, generator=gen, dtype=torch.float64) * 1.5 + 0.3
    q_next = q_prev + scale * direction
    rows, q, state, stayed = shield.correct(q_prev, q_next, model64(q_next))
    bad = (~shield.valid(model64(q_next))).nonzero().squeeze(1)
    assert torch.equal(rows.sort().values, bad) and bad.numel() >= 3
    for k, r in enumerate(rows.tolist()):
        expected = 0.0
        for f in cfg.fractions:
            if shield.valid(model64(q_prev[r:r + 1] + f * (q_next[r:r + 1] - q_prev[r:r + 1])))[0]:
                expected = f
                break
        torch.testing.assert_close(q[k], q_prev[r] + expected * (q_next[r] - q_prev[r]))
        torch.testing.assert_close(state.margin[k], model64(q[k:k + 1]).margin[0])
        assert bool(stayed[r]) == (expected == 0.0)
    assert not stayed[~torch.isin(torch.arange(6), bad)].any()
    valid = ~torch.isin(torch.arange(6), bad)  # steps that stay valid: nothing to shorten
    assert shield.correct(q_prev[valid], q_next[valid], model64(q_next[valid])) is None


def test_replace_rows_matches_a_fresh_state(model64):
    cfg = EnvConfig(num_envs=4, auto_reset=False, pool_size=8)
    env = ReachEnv(cfg, torch.Generator().manual_seed(0), model=model64)
    q = torch.as_tensor(np.stack([STILL, COLLIDE, LEAN, STILL]))
    goals = torch.as_tensor(np.stack([GOALS] * 4))
    env.set_state(q, goals)
    obs, reward, *_ = env.step(torch.full((4, 13), 0.3, dtype=torch.float64))
    rows = torch.tensor([2, 0])
    q_new = q[rows]
    new = env.replace_rows(rows, q_new, model64(q_new), reward)
    s = model64(q_new)
    unstable = s.margin < cfg.min_margin
    expected_obs = build_observation(q_new, s.hands, goals[rows], s.collided, unstable, s.spine_top)
    torch.testing.assert_close(env.obs[rows], expected_obs)
    torch.testing.assert_close(env.q[rows], q_new)
    torch.testing.assert_close(env.state.margin[rows], s.margin)
    dist = (s.hands - goals[rows]).norm(dim=-1)
    expected_r = sum(reward_terms(dist, s.collided | unstable, cfg, env.kappa).values())
    torch.testing.assert_close(new[rows], expected_r)
    torch.testing.assert_close(new[[1, 3]], reward[[1, 3]])
    torch.testing.assert_close(env.episode_return, new)


@pytest.mark.parametrize("kwargs", [dict(fractions=(0.5, 0.25)), dict(fractions=(0.25, 0.5, 0.0)),
                                    dict(fractions=()), dict(fractions=(1.5, 0.0)),
                                    dict(eps=-1e-5), dict(eps=float("nan"))])
def test_bad_settings_are_rejected(kwargs):
    with pytest.raises(ValueError, match="ShieldConfig"):
        ShieldConfig(**kwargs)


def test_bad_bucket_and_replace_rows_with_auto_reset_are_rejected(model64):
    with pytest.raises(ValueError, match="bucket"):
        SafetyShield(model64, bucket=0)
    env = ReachEnv(EnvConfig(num_envs=2, pool_size=8), torch.Generator().manual_seed(0),
                   model=model64)
    q = env.q[:1]
    with pytest.raises(RuntimeError, match="auto_reset"):
        env.replace_rows(torch.tensor([0]), q, model64(q), torch.zeros(2, dtype=torch.float64))


def test_padded_evaluation_equals_the_eager_model(model64):
    """With a compiled model the shield pads its rows to whole buckets; the padded path (taken
    here on a copy flagged compiled, without paying for a compilation) returns exactly the
    model's states of the rows asked for."""
    import copy

    from kin_train.model import KinematicState

    flagged = copy.copy(model64)
    flagged.compiled = True
    shield = SafetyShield(flagged, bucket=8)
    gen = torch.Generator().manual_seed(1)
    lo, hi = model64.lower, model64.upper
    q = lo + (hi - lo) * torch.rand(19, 13, generator=gen, dtype=torch.float64)
    got, expected = shield._evaluate(q), model64.eager(q)
    for name in KinematicState.__dataclass_fields__:
        torch.testing.assert_close(getattr(got, name), getattr(expected, name), rtol=0, atol=0)
