"""The Gymnasium vector-env adapter."""

from __future__ import annotations

import numpy as np
from gymnasium.utils.passive_env_checker import check_obs
from gymnasium.vector import VectorEnv

from kin_train.env import EnvConfig
from kin_train.gym_env import ReachVectorEnv


def test_random_rollout_respects_spaces():
    env = ReachVectorEnv(num_envs=8, config=EnvConfig(pool_size=256, episode_length=20), seed=1)
    assert isinstance(env, VectorEnv)
    obs, info = env.reset(seed=3)
    check_obs(obs, env.observation_space, "reset")
    env.action_space.seed(0)
    done_seen = False
    for _ in range(30):
        obs, rew, term, trunc, info = env.step(env.action_space.sample())
        check_obs(obs, env.observation_space, "step")
        assert rew.shape == (8,) and rew.dtype == np.float32
        assert term.dtype == bool and trunc.dtype == bool
        for i in range(8):
            assert env.single_observation_space.contains(obs[i])
        if (term | trunc).any():
            done_seen = True
            assert info["_final_obs"][term | trunc].all()
    assert done_seen  # 20-step episodes time out within 30 steps


def test_reset_seed_is_deterministic():
    env = ReachVectorEnv(num_envs=4, config=EnvConfig(pool_size=256))
    a, _ = env.reset(seed=11)
    b, _ = env.reset(seed=11)
    c, _ = env.reset(seed=12)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_bad_action_shape_is_rejected():
    env = ReachVectorEnv(num_envs=2, config=EnvConfig(pool_size=256))
    env.reset()
    try:
        env.step(np.zeros((3, 13)))
    except ValueError as exc:
        assert "shape" in str(exc)
    else:
        raise AssertionError("a wrong action shape must raise")
