"""The actor's collision repulsion: zero away from the boxes, exact gradient, the null space
first, and a path that no longer collides when judged independently."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import robot
from dyn_test.scripted import JointTargetPolicy
from kin_train.avoidance import CollisionRepulsion
from kin_train.metrics import evaluate_path
from kin_train.networks import ActorSpec, MLPActor
from kin_train.rollout import rollout
from tests.poses import COLLIDE, GOALS, PELVIS_CUT_ACTION, PELVIS_CUT_Q, poppy_hip_pairs

R27 = robot.load_robot("humanoid27")


@pytest.fixture(scope="module")
def repel() -> CollisionRepulsion:
    return CollisionRepulsion(R27, clearance=0.01).double()


def _line(n: int = 41) -> torch.Tensor:
    """`(n, 13)` configurations from standing to COLLIDE: clear first, then ever deeper."""
    start = torch.as_tensor(R27.q_standing)[None]
    t = torch.linspace(0.0, 1.0, n, dtype=torch.float64)[:, None]
    return start + t * (torch.as_tensor(COLLIDE)[None] - start)


def test_exactly_zero_where_every_pair_has_its_clearance(repel):
    q = _line()
    action = torch.zeros_like(q)
    clear = repel.screen(q) == 0
    assert clear.sum() >= 10 and (~clear).sum() >= 10  # the line has both kinds
    r = repel.repulsion(q, action)
    assert torch.equal(r[clear], torch.zeros_like(r[clear]))
    assert (r[~clear].norm(dim=1) > 0).all()
    out = repel(q, torch.full_like(q, 0.3))
    assert torch.equal(out[clear], torch.full_like(out[clear], 0.3))


def test_gradient_matches_central_differences(repel):
    q = _line()
    q = q[repel.screen(q) > 0]
    leaf = q.clone().requires_grad_(True)
    s, _ = repel.deficit(leaf)
    (g,) = torch.autograd.grad(s.sum(), leaf)
    eps, eye = 1e-6, torch.eye(13, dtype=torch.float64)
    fd = torch.stack([(repel.screen(q + eps * eye[k]) - repel.screen(q - eps * eye[k])) / (2 * eps)
                      for k in range(13)], dim=1)
    torch.testing.assert_close(g, fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", ["humanoid27", "poppy_humanoid", "unitree_g1"])
def test_a_few_rows_gradient_equals_autograd_through_the_program(name):
    """`_float_rows` (autograd through the SAT only, then each joint's motion of the boxes)
    gives the deficit, the hands' Jacobian and the gradient of autograd through the whole
    tensor program, on rows with a deficit and rows without."""
    from kin_train.model import KinematicModel
    from kin_train.sampling import uniform_configurations

    rob = R27 if name == "humanoid27" else robot.load_robot(name)
    rep = CollisionRepulsion(rob, clearance=0.01).double()
    q = uniform_configurations(KinematicModel(rob, dtype=torch.float64), 200,
                               torch.Generator().manual_seed(3))
    short = rep.screen(q) > 0
    q = torch.cat([q[short][:40], q[~short][:8]])
    assert short.sum() >= 40 and (~short).sum() >= 8
    leaf = q.clone().requires_grad_(True)
    s, J = rep.deficit(leaf)
    (g,) = torch.autograd.grad(s.sum(), leaf)
    s_f, J_f, g_f = rep._float_rows(q)
    torch.testing.assert_close(s_f, s.detach(), rtol=0, atol=1e-12)
    torch.testing.assert_close(J_f, J.detach(), rtol=0, atol=1e-12)
    torch.testing.assert_close(g_f, g, rtol=0, atol=1e-12)
    assert (g[:40].abs().amax(1) > 1e-3).all() and torch.equal(g[40:], torch.zeros_like(g[40:]))


def test_step_removes_most_of_the_deficit_in_the_null_space_first(repel, model64):
    q = _line()
    q = q[repel.screen(q) > 0]
    dq = repel(q, torch.zeros_like(q)) * repel.step_scale.double()  # the composed step alone
    before, after = repel.screen(q), repel.screen(q + dq)
    moved = (model64(q + dq).hands - model64(q).hands).norm(dim=-1).amax(-1)
    shallow = before < 0.02
    assert shallow.sum() >= 4 and (~shallow).sum() >= 4
    # a deficit under 2 cm goes (to under 5 %) in the null space: the hands stay within 1 mm
    assert (after[shallow] < 0.05 * before[shallow]).all() and (moved[shallow] < 1e-3).all()
    # deeper ones take more than one step at the velocity limits, and the hands give way
    assert (after < 0.3 * before).all() and (moved < 0.02).all()
    assert dq.norm(dim=1).max() > 0.2


def test_a_step_beyond_the_velocity_limits_is_shortened_along_its_direction(repel):
    """Regression (a trained policy's rollout, tests/poses.py): where the null space hardly
    helps, the step is many times the velocity limits. Clipped joint by joint it became a
    sign vector, every joint at full speed, that left 90 % of the deficit (that path collided
    and the robot fell under dynamics); the bounded null-space share removes it."""
    q = torch.as_tensor(PELVIS_CUT_Q)[None]
    action = torch.as_tensor(PELVIS_CUT_ACTION)[None]
    before = repel.screen(repel._clamped(q, action))
    out = repel(q, action)
    after = repel.screen(repel._clamped(q, out))
    assert before > 0.01 and after < 0.05 * before
    r = repel.repulsion(q, action)
    assert r.abs().max() <= 1.0 + 1e-12 and (r.abs() > 0.99).sum() <= 2


def test_bucketed_rows_give_the_same_step(repel):
    """The padded path that compiled parts use (here with the eager parts in their place)."""
    q = _line()
    action = torch.full_like(q, -0.2)
    direct = repel.repulsion(q, action)
    bucketed = CollisionRepulsion(R27, clearance=0.01, bucket=3).double()
    bucketed.compiled = True
    bucketed._compiled_parts = (bucketed.screen, bucketed.deficit)
    torch.testing.assert_close(bucketed.repulsion(q, action), direct, rtol=0, atol=1e-12)


def test_repulsion_comes_first_and_the_action_stays_in_bounds(repel):
    q = _line()
    out = repel(q, torch.ones_like(q))  # full speed into the torso
    assert out.abs().max() <= 1.0 + 1e-12
    r = repel.repulsion(q, torch.ones_like(q))
    hit = r.abs().amax(1) > 0
    assert hit.any()
    # the policy keeps the speed the repulsion leaves: 1 - max |r| of its own action
    torch.testing.assert_close(out[hit] - r[hit], (1 - r[hit].abs().amax(1, keepdim=True))
                               * torch.ones_like(r[hit]))


def test_a_motion_into_the_torso_no_longer_collides(model64, repel):
    """Judged independently (float64 model over the whole path): the scripted motion
    collides on its own and does not with the repulsion, yet still moves."""
    policy = JointTargetPolicy(R27, COLLIDE, speed=0.5)
    start, goals = np.stack([R27.q_standing]), GOALS[None]
    runs = {}
    for name, act in (("free", policy), ("repelled", lambda obs: repel(obs[:, :13], policy(obs)))):
        traj = rollout(act, start, goals, steps=60, model=model64, dtype=torch.float64)
        runs[name] = (traj, evaluate_path(model64, traj.q.double(), traj.goals.double()))
    assert runs["free"][1].collided.sum() > 20
    assert not runs["repelled"][1].collided.any()
    traj = runs["repelled"][0]
    assert (traj.q[-1, 0] - traj.q[0, 0]).abs().max() > 0.5


def test_actor_spec_carries_the_clearance_and_rejects_a_negative_one():
    spec = ActorSpec(kind="mlp", hidden=(16,), reach_features=True, dls_gate=True,
                     collision_repel=0.01)
    assert ActorSpec.from_dict(spec.to_dict()) == spec
    actor = MLPActor(spec, R27)
    assert actor.repel is not None and actor.repel.clearance == 0.01
    obs = torch.zeros(4, 30)
    obs[:, :13] = torch.as_tensor(COLLIDE, dtype=torch.float32)
    torch.testing.assert_close(actor(obs), actor.repel(obs[:, :13], actor._policy_action(obs)))
    assert MLPActor(ActorSpec(kind="mlp", hidden=(16,)), R27).repel is None
    with pytest.raises(ValueError, match="collision_repel"):
        MLPActor(ActorSpec(kind="mlp", hidden=(16,), collision_repel=-0.01), R27)


def test_a_close_standing_pair_is_asked_for_half_its_clearance(repel):
    """Every humanoid27 pair keeps the 1 cm clearance (none stands within 2 cm); Poppy's
    hip-abdomen pairs, 11.7 mm apart in every posture, are asked for half that, so that the
    standing pose and small torso motions call for no repulsion."""
    from kin_train.model import KinematicModel

    assert torch.all(repel.pair_clearance == 0.01)
    poppy = robot.load_robot("poppy_humanoid")
    rep = CollisionRepulsion(poppy, clearance=0.01)
    m = KinematicModel(poppy, dtype=torch.float64)
    depth = m(m.standing[None]).pair_depth[0]
    close = poppy_hip_pairs(m.pairs)
    torch.testing.assert_close(rep.pair_clearance[close], -0.5 * depth[close])
    others = torch.ones(len(m.pairs), dtype=torch.bool)
    others[close] = False
    assert torch.all(rep.pair_clearance[others] == 0.01)
    assert float(rep.screen(m.standing[None].float())) == 0.0
    closer = depth.clone()[None]
    closer[0, close] += 0.003  # the hip pairs 3 mm nearer, as a small torso motion brings them
    assert float(rep._deficit(closer)) == 0.0
    assert float(torch.relu(closer + 0.01).sum()) > 0.002  # the uniform clearance's deficit
