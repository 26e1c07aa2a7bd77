"""The public batched-rollout API: validation and whole trajectories."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import robot
from kin_train.model import KinematicModel
from kin_train.rollout import InputError, rollout

R27 = robot.load_robot("humanoid27")


def _pairs(n=3):
    q = np.tile(R27.q_standing, (n, 1))
    goals = np.zeros((n, 2, 3))
    goals[:, 0] = (0.1, 0.15, 0.5)
    goals[:, 1] = (0.1, -0.15, 0.5)
    return q, goals


def zero_policy(obs):
    return torch.zeros(obs.shape[0], 13, dtype=obs.dtype)


@pytest.mark.parametrize("mutate, message", [
    (lambda q, g: (q[:, :12], g), "shape"),
    (lambda q, g: (q, g[:, :1]), "shape"),
    (lambda q, g: (q.astype(np.int64), g), "floating"),
    (lambda q, g: (np.where(np.arange(13) == 2, np.nan, q), g), "NaN"),
    (lambda q, g: (q, g + np.inf), "NaN or inf"),
    (lambda q, g: (q + np.eye(13)[0] * 5.0, g), "outside its limits"),
    (lambda q, g: (q[:2], g), "rows"),
])
def test_bad_inputs_raise_clear_errors(mutate, message):
    q, g = _pairs()
    q, g = mutate(q, g)
    with pytest.raises(InputError, match=message):
        rollout(zero_policy, q, g, steps=2)


def test_whole_trajectories_and_zero_policy_stands_still(model64):
    q, g = _pairs()
    traj = rollout(zero_policy, q, g, steps=5, model=model64)
    assert traj.q.shape == (6, 3, 13) and traj.hands.shape == (6, 3, 2, 3)
    assert traj.reward.shape == (5, 3) and traj.dist.shape == (6, 3, 2)
    torch.testing.assert_close(traj.q[-1], traj.q[0])
    expected = (model64(torch.as_tensor(q)).hands - torch.as_tensor(g)).norm(dim=-1)
    torch.testing.assert_close(traj.dist[-1], expected)
    assert not traj.violation.any()


def test_until_still_ends_once_no_row_moves_and_keeps_the_path(model64):
    """A row that stops (one pair) ends the rollout; one moving row keeps it going; the path
    kept is the full path's beginning."""
    q, g = _pairs(2)

    def stops_after_3():
        calls = [0]

        def policy(obs):
            calls[0] += 1
            a = torch.zeros(obs.shape[0], 13, dtype=obs.dtype)
            a[0, 0] = 0.5 if calls[0] <= 3 else 0.0
            return a
        return policy

    full = rollout(stops_after_3(), q, g, steps=10, model=model64)
    early = rollout(stops_after_3(), q, g, steps=10, model=model64, until_still=True)
    assert full.q.shape[0] == 11 and early.q.shape[0] == 5  # 3 moving steps, 1 still one
    torch.testing.assert_close(early.q, full.q[:5], rtol=0, atol=0)
    moving = rollout(lambda obs: torch.full((obs.shape[0], 13), 0.01, dtype=obs.dtype), q, g,
                     steps=6, model=model64, until_still=True)
    assert moving.q.shape[0] == 7


def test_until_within_also_ends_on_rows_at_their_goals(model64):
    """A row that keeps creeping within 1 cm of its goals counts as done with
    `until_within=0.01`, not without, and is parked where it first is within (its path then
    stands still); the rollout ends when the other row stops, whose path is unchanged."""
    q, g = _pairs(2)
    g[0] = model64(torch.as_tensor(q[:1])).hands[0].numpy()  # row 0 starts at its goals

    def policy_factory():
        calls = [0]

        def policy(obs):
            calls[0] += 1
            a = torch.zeros(obs.shape[0], 13, dtype=obs.dtype)
            a[0] = 0.001  # creeps on, never still
            a[1, 0] = 0.5 if calls[0] <= 3 else 0.0
            return a
        return policy

    full = rollout(policy_factory(), q, g, steps=10, model=model64, until_still=True)
    within = rollout(policy_factory(), q, g, steps=10, model=model64, until_still=True,
                     until_within=0.01)
    assert full.q.shape[0] == 11 and within.q.shape[0] == 5
    torch.testing.assert_close(within.q[:, 1], full.q[:5, 1], rtol=0, atol=0)
    torch.testing.assert_close(within.q[:2, 0], full.q[:2, 0], rtol=0, atol=0)
    assert (within.q[1:, 0] == within.q[1, 0]).all()  # parked after its first step
    assert not torch.equal(full.q[2, 0], full.q[1, 0])  # where it would have crept on
    assert (full.dist[:, 0] < 0.01).all()  # row 0 stays within the bound throughout
    tight = rollout(policy_factory(), q, g, steps=10, model=model64, until_still=True,
                    until_within=1e-9)
    assert tight.q.shape[0] == 11  # row 0 leaves a bound it cannot hold: no early end
    with pytest.raises(InputError, match="until_still"):
        rollout(policy_factory(), q, g, steps=10, model=model64, until_within=0.01)


def test_checkpoint_path_policy(tmp_path, model64):
    from kin_train.networks import ActorSpec, build_actor
    from kin_train.policy import save_policy

    spec = ActorSpec(kind="mlp", hidden=(16,), reach_features=True, dls_features=True)
    save_policy(tmp_path / "p.pt", build_actor(spec, R27), spec, {}, R27)
    q, g = _pairs(2)
    traj = rollout(str(tmp_path / "p.pt"), q, g, steps=3, model=model64, dtype=torch.float64)
    assert traj.q.shape == (4, 2, 13)


def test_bfloat16_matmuls_change_only_the_mlp_layers(tmp_path):
    """Policy.set_matmul_dtype runs the MLP layers in bfloat16: actions stay within bfloat16
    rounding of the float32 ones (but are not bitwise equal), the weights, inputs and features
    stay float32, and None restores the float32 actions exactly."""
    from kin_train.networks import ActorSpec, build_actor
    from kin_train.policy import load_policy, save_policy

    spec = ActorSpec(kind="mlp", hidden=(64, 64), reach_features=True, dls_features=True)
    torch.manual_seed(1)
    actor = build_actor(spec, R27)
    torch.nn.init.normal_(actor.net[-1].weight, std=0.1)  # actions well away from zero
    save_policy(tmp_path / "p.pt", actor, spec, {}, R27)
    policy = load_policy(tmp_path / "p.pt").to("cpu", torch.float32)
    q, g = _pairs(4)
    q = q + np.random.default_rng(0).normal(0, 0.05, q.shape)
    from kin_train.env import EnvConfig, ReachEnv

    env = ReachEnv(EnvConfig(num_envs=4, pool_size=64, auto_reset=False),
                   model=KinematicModel(R27))
    obs = env.set_state(torch.as_tensor(q), torch.as_tensor(g))
    a32 = policy(obs)
    policy.set_matmul_dtype(torch.bfloat16)
    seen = {}
    solve = policy.actor.dls.solve  # the actor calls the features' solve, not their forward

    def recording_solve(obs):
        out = solve(obs)
        seen["dls"] = out[0].dtype
        return out

    policy.actor.dls.solve = recording_solve
    policy.actor.net[0].register_forward_hook(lambda m, i, o: seen.__setitem__("layer", o.dtype))
    a16 = policy(obs)
    assert seen == {"dls": torch.float32, "layer": torch.bfloat16}  # autocast on the MLP only
    assert policy.actor.net[0].weight.dtype == torch.float32
    assert a16.dtype == torch.float32
    assert not torch.equal(a16, a32)
    torch.testing.assert_close(a16, a32, atol=0.03, rtol=0.0)
    policy.set_matmul_dtype(None)
    torch.testing.assert_close(policy(obs), a32, atol=0.0, rtol=0.0)


def test_matmul_dtype_needs_the_mlp_actor(tmp_path):
    from kin_train.networks import ActorSpec, build_actor
    from kin_train.policy import load_policy, save_policy

    spec = ActorSpec(kind="paper")
    save_policy(tmp_path / "p.pt", build_actor(spec, R27), spec, {}, R27)
    with pytest.raises(ValueError, match="MLP actor"):
        load_policy(tmp_path / "p.pt").set_matmul_dtype(torch.bfloat16)


def test_one_pair_rolls_out_as_in_a_large_batch(model64):
    """The shipped policy (DLS features, collision repulsion) on one pair, where the generated
    programs run on floats, follows the path that pair takes inside a batch large enough for
    the tensor programs."""
    from kin_train.fk import FLOAT_ROWS
    from kin_train.goals import generate_goal_set
    from kin_train.policy import default_policy_path

    pairs = generate_goal_set(R27, FLOAT_ROWS + 6, seed=77)
    q, g = pairs["q_start"], pairs["goals"]
    path = default_policy_path(R27)
    batch = rollout(path, q, g, steps=25, model=model64)
    assert (batch.q[-1] - batch.q[0]).abs().amax() > 0.1
    for i in (0, 3, 17):
        one = rollout(path, q[i:i + 1], g[i:i + 1], steps=25, model=model64)
        torch.testing.assert_close(one.q[:, 0], batch.q[:, i], rtol=0, atol=1e-9)
