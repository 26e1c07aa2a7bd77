"""Gymnasium adapter: `ReachVectorEnv`, a `gymnasium.vector.VectorEnv` over `ReachEnv`.

Numpy in and out, float32 `Box` spaces, same-step auto-reset (the terminal observation is in
`info["final_obs"]` where `info["_final_obs"]` is True), so Gymnasium-based RL libraries can
train on the batched kinematic environment.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from kin_train.env import EnvConfig, ReachEnv
from kin_train.model import KinematicModel
from kin_train.observation import obs_dim, obs_slices
from robot import DEFAULT_ROBOT, RobotModel, load_robot

#: Bounds of world-frame positions in the observation (m): generous boxes around the robot.
POSITION_LOW, POSITION_HIGH = (-1.0, -1.0, -0.5), (1.0, 1.0, 1.5)


def observation_space(robot: RobotModel) -> gym.spaces.Box:
    s = obs_slices(robot.n)
    low = np.zeros(obs_dim(robot.n), dtype=np.float32)
    high = np.ones(obs_dim(robot.n), dtype=np.float32)
    low[s["q"]] = robot.lower
    high[s["q"]] = robot.upper
    for key in ("hand_left", "hand_right", "goal_left", "goal_right", "spine_top"):
        low[s[key]], high[s[key]] = POSITION_LOW, POSITION_HIGH
    return gym.spaces.Box(low, high, dtype=np.float32)


class ReachVectorEnv(gym.vector.VectorEnv):
    """`num_envs` reach environments as one Gymnasium vector env (CPU, float32)."""

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 16, config: EnvConfig | None = None, seed: int = 0,
                 robot: RobotModel | str = DEFAULT_ROBOT):
        cfg = config or EnvConfig()
        cfg = EnvConfig(**{**cfg.__dict__, "num_envs": num_envs, "auto_reset": True})
        self._cfg = cfg
        self.robot = load_robot(robot)
        self._env = ReachEnv(cfg, torch.Generator().manual_seed(seed),
                             model=KinematicModel(self.robot))
        self.num_envs = num_envs
        self.single_observation_space = observation_space(self.robot)
        self.single_action_space = gym.spaces.Box(-1.0, 1.0, (self.robot.n,), dtype=np.float32)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._env.generator.manual_seed(seed)
            self._env._refill_pool()
        obs = self._env.reset()
        return obs.numpy().astype(np.float32), {}

    def step(self, actions):
        actions = np.asarray(actions, dtype=np.float32)
        if actions.shape != (self.num_envs, self.robot.n):
            raise ValueError(f"actions must have shape ({self.num_envs}, {self.robot.n}), "
                             f"got {actions.shape}")
        with torch.no_grad():
            obs, reward, terminated, truncated, info = self._env.step(torch.from_numpy(actions))
        done = (terminated | truncated).numpy()
        infos = {
            "final_obs": info["final_obs"].numpy().astype(np.float32),
            "_final_obs": done,
            "dist": info["dist"].numpy(),
            "reached": info["reached"].numpy(),
            "collided": info["collided"].numpy(),
            "unstable": info["unstable"].numpy(),
        }
        return (obs.numpy().astype(np.float32), reward.numpy().astype(np.float32),
                terminated.numpy(), truncated.numpy(), infos)
