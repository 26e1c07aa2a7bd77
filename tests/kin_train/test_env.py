"""The batched reach environment: reward cases of Eq. 8-9, resets, determinism, batching."""

from __future__ import annotations

import pytest
import torch

import robot
from kin_train.env import EnvConfig, ReachEnv, reward_terms
from kin_train.observation import obs_slices, split_observation

R27 = robot.load_robot("humanoid27")

CFG = EnvConfig(alpha=2.0, kappa=7.0, lam=0.5, beta=3.0, tolerance=0.01)


def _reward(d_left, d_right, violation):
    dist = torch.tensor([[d_left, d_right]], dtype=torch.float64)
    terms = reward_terms(dist, torch.tensor([violation]), CFG)
    return sum(terms.values()).item(), {k: v.item() for k, v in terms.items()}


def test_reward_far_from_both_goals():
    r, terms = _reward(0.2, 0.3, False)
    assert r == pytest.approx(-2.0 * 0.2 - 2.0 * 0.3)
    assert terms["reach"] == pytest.approx(r) and terms["success"] == 0


def test_reward_one_hand_in_tolerance():
    r, _ = _reward(0.005, 0.3, False)
    assert r == pytest.approx((-2.0 * 0.005 + 0.5) + (-2.0 * 0.3))


def test_reward_both_hands_in_tolerance():
    r, terms = _reward(0.005, 0.009, False)
    assert r == pytest.approx(3.0 + 3.0)
    assert terms["success"] == pytest.approx(6.0) and terms["reach"] == 0


def test_reward_unstable_or_colliding():
    r, terms = _reward(0.2, 0.3, True)
    assert r == pytest.approx(-7.0 - 7.0)
    assert terms["violation"] == pytest.approx(-14.0)
    r, _ = _reward(0.005, 0.3, True)  # a hand in tolerance still earns lambda
    assert r == pytest.approx(-7.0 + 0.5 - 7.0)


@pytest.fixture()
def env(model64):
    return ReachEnv(EnvConfig(num_envs=16, pool_size=512), torch.Generator().manual_seed(0),
                    model=model64)


def test_observation_layout(env):
    obs = env.reset()
    assert obs.shape == (16, 30)
    parts = split_observation(obs)
    torch.testing.assert_close(parts["q"], env.q)
    torch.testing.assert_close(parts["goal_left"], env.goals[:, 0])
    state = env.model(env.q)
    torch.testing.assert_close(parts["hand_right"], state.hands[:, 1])
    torch.testing.assert_close(parts["spine_top"], state.spine_top)
    assert (parts["collided"] == 0).all() and (parts["unstable"] == 0).all()
    assert sum(s.stop - s.start for s in obs_slices(13).values()) == 30


def test_step_integrates_and_clips(env):
    env.reset()
    q0 = env.q.clone()
    action = torch.zeros(16, 13, dtype=torch.float64)
    action[:, 0] = 0.5
    action[:, 5] = 5.0  # clipped to 1
    env.step(action)
    vel = torch.tensor(R27.velocity)
    expected = q0.clone()
    expected[:, 0] += 0.5 * vel[0] * env.dt
    expected[:, 5] += 1.0 * vel[5] * env.dt
    expected = torch.minimum(torch.maximum(expected, env.model.lower), env.model.upper)
    done = ~torch.isclose(env.t.double(), torch.ones(16, dtype=torch.float64))
    torch.testing.assert_close(env.q[~done], expected[~done])
    for _ in range(200):  # pushing one way forever ends at the joint limit, never past it
        env.step(torch.ones(16, 13, dtype=torch.float64))
        assert ((env.q >= env.model.lower) & (env.q <= env.model.upper)).all()


def test_termination_vs_truncation(model64):
    env = ReachEnv(EnvConfig(num_envs=4, episode_length=5, pool_size=256, auto_reset=False),
                   torch.Generator().manual_seed(0), model=model64)
    env.reset()
    zero = torch.zeros(4, 13, dtype=torch.float64)
    for k in range(5):
        _, _, term, trunc, _ = env.step(zero)
        assert not term.any()
        assert trunc.all() == (k == 4)
    # Drive the left forearm into the torso: swing the arm across the body.
    env.set_state(torch.tensor(R27.q_standing).expand(4, -1), env.goals)
    push = zero.clone()
    push[:, R27.controlled.index("l_shoulder_x")] = -1.0
    push[:, R27.controlled.index("l_elbow_y")] = -1.0
    push[:, R27.controlled.index("l_shoulder_y")] = -1.0
    hit = False
    for _ in range(40):
        _, r, term, trunc, info = env.step(push)
        if term.any():
            hit = True
            assert (term == info["collided"] | info["unstable"]).all()
            assert not (term & trunc).any()
            break
    assert hit


def test_reset_by_mask_leaves_others(env):
    env.reset()
    q, goals = env.q.clone(), env.goals.clone()
    mask = torch.zeros(16, dtype=torch.bool)
    mask[[1, 5]] = True
    env.reset(mask)
    torch.testing.assert_close(env.q[~mask], q[~mask])
    torch.testing.assert_close(env.goals[~mask], goals[~mask])
    assert not torch.equal(env.q[mask], q[mask])


def test_goals_are_reachable_and_starts_valid(env):
    env.reset()
    s = env.model(env.q)
    assert (s.margin >= env.cfg.min_margin).all() and not s.collided.any()
    # goals are hands of valid configurations in the pool
    pool = env._pool_hands.reshape(-1, 6)
    d = torch.cdist(env.goals.reshape(-1, 6), pool).min(dim=1).values
    assert (d < 1e-6).all()


def _rollout(model, seed, n=8, steps=30):
    env = ReachEnv(EnvConfig(num_envs=n, pool_size=256), torch.Generator().manual_seed(seed),
                   model=model)
    g = torch.Generator().manual_seed(seed + 1)
    out = []
    for _ in range(steps):
        a = torch.rand(n, 13, generator=g, dtype=torch.float64) * 2 - 1
        obs, r, *_ = env.step(a)
        out.append(torch.cat([obs, r[:, None]], 1))
    return torch.stack(out)


def test_same_seed_same_rollout(model64):
    torch.testing.assert_close(_rollout(model64, 3), _rollout(model64, 3), rtol=0, atol=0)
    assert not torch.equal(_rollout(model64, 3), _rollout(model64, 4))


def test_batched_equals_per_environment_loop(model64):
    batch = ReachEnv(EnvConfig(num_envs=6, pool_size=256, auto_reset=False),
                     torch.Generator().manual_seed(9), model=model64)
    batch.reset()
    q0, goals = batch.q.clone(), batch.goals.clone()
    g = torch.Generator().manual_seed(10)
    actions = torch.rand(10, 6, 13, generator=g, dtype=torch.float64) * 2 - 1
    out_batch = [batch.step(a)[:2] for a in actions]
    single = ReachEnv(EnvConfig(num_envs=1, pool_size=256, auto_reset=False),
                      torch.Generator().manual_seed(0), model=model64)
    for i in range(6):
        single.set_state(q0[i:i + 1], goals[i:i + 1])
        for k in range(10):
            obs, r, *_ = single.step(actions[k, i:i + 1])
            torch.testing.assert_close(obs[0], out_batch[k][0][i])
            torch.testing.assert_close(r[0], out_batch[k][1][i])


def test_float32_env(model32):
    env = ReachEnv(EnvConfig(num_envs=8, pool_size=256), torch.Generator().manual_seed(0),
                   model=model32)
    obs, r, *_ = env.step(torch.zeros(8, 13))
    assert obs.dtype == torch.float32 and r.dtype == torch.float32


def test_bad_config_is_rejected():
    with pytest.raises(ValueError, match="num_envs"):
        EnvConfig(num_envs=0)




def test_env_without_a_pool_steps_from_set_state(model64):
    """pool_size=0 (a rollout's env): no reset pool is sampled, `set_state` places it, its
    steps equal those of an env with a pool, and `reset` says why it cannot."""
    with pytest.raises(ValueError, match="auto_reset=False"):
        EnvConfig(num_envs=2, pool_size=0)
    with pytest.raises(ValueError, match="pool_size"):
        EnvConfig(num_envs=2, pool_size=-1)
    pooled = ReachEnv(EnvConfig(num_envs=3, pool_size=64, auto_reset=False),
                      torch.Generator().manual_seed(5), model=model64)
    bare = ReachEnv(EnvConfig(num_envs=3, pool_size=0, auto_reset=False), model=model64)
    assert bare._pool_q is None
    torch.testing.assert_close(bare.set_state(pooled.q, pooled.goals), pooled.obs)
    action = torch.full((3, 13), 0.3, dtype=torch.float64)
    for a, b in zip(bare.step(action)[:2], pooled.step(action)[:2]):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    with pytest.raises(ValueError, match="no reset pool"):
        bare.reset()
