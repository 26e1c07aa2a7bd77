"""Replay buffer for the DDPG family, with hindsight goal relabelling ('future' strategy).

Transitions of a vectorised env are written one env step at a time (N rows), so the same
environment k steps later sits k*N rows further on; an episode id per row tells whether it is
still the same episode.
"""

from __future__ import annotations

import torch

from kin_train.env import EnvConfig, reward_terms
from kin_train.observation import obs_slices


class ReplayBuffer:
    """Fixed-capacity ring buffer of (obs, action, reward, next_obs, terminal)."""

    def __init__(self, capacity: int, num_envs: int, obs_dim: int, act_dim: int,
                 device: torch.device | str = "cpu"):
        if capacity < num_envs:
            raise ValueError(f"buffer_size {capacity} must be at least num_envs {num_envs}")
        self.capacity = capacity - capacity % num_envs  # whole env steps
        self.num_envs = num_envs
        z = dict(device=device)
        self.obs = torch.zeros(self.capacity, obs_dim, **z)
        self.action = torch.zeros(self.capacity, act_dim, **z)
        self.reward = torch.zeros(self.capacity, **z)
        self.next_obs = torch.zeros(self.capacity, obs_dim, **z)
        self.terminal = torch.zeros(self.capacity, dtype=torch.bool, **z)
        self.episode = torch.zeros(self.capacity, dtype=torch.long, **z)
        self.ptr = 0
        self.size = 0
        s = obs_slices(act_dim)
        self._goals = slice(s["goal_left"].start, s["goal_right"].stop)
        self._hands = slice(s["hand_left"].start, s["hand_right"].stop)
        self._flags = (s["collided"], s["unstable"])

    def add(self, obs, action, reward, next_obs, terminal, episode_id) -> None:
        """Add one vectorised step: every argument has N rows."""
        n = obs.shape[0]
        sl = slice(self.ptr, self.ptr + n)
        self.obs[sl], self.action[sl], self.reward[sl] = obs, action, reward
        self.next_obs[sl], self.terminal[sl], self.episode[sl] = next_obs, terminal, episode_id
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, batch: int, generator: torch.Generator, her_ratio: float = 0.0,
               her_horizon: int = 20, env_cfg: EnvConfig | None = None,
               kappa: float | None = None):
        """A minibatch (obs, action, reward, next_obs, terminal); a fraction `her_ratio` of it
        has its goals replaced by the hands reached up to `her_horizon` steps later in the same
        episode (reward recomputed with the env's Eq. 8-9 and its resolved `kappa`, the env's
        `env.kappa`)."""
        dev = self.obs.device
        idx = torch.randint(self.size, (batch,), generator=generator, device=dev)
        obs, action = self.obs[idx].clone(), self.action[idx]
        reward, next_obs = self.reward[idx].clone(), self.next_obs[idx].clone()
        terminal = self.terminal[idx]
        if her_ratio > 0:
            relabel = torch.rand(batch, generator=generator, device=dev) < her_ratio
            k = torch.randint(0, her_horizon, (batch,), generator=generator, device=dev)
            future = (idx + k * self.num_envs) % self.capacity
            age = (self.ptr - 1 - idx) % self.capacity  # rows written after idx
            ok = (k * self.num_envs <= age) & (self.episode[future] == self.episode[idx])
            future = torch.where(ok, future, idx)
            G, H = self._goals, self._hands
            goals = self.next_obs[future][:, H]
            obs[:, G] = torch.where(relabel[:, None], goals, obs[:, G])
            next_obs[:, G] = torch.where(relabel[:, None], goals, next_obs[:, G])
            hands = next_obs[:, H].reshape(-1, 2, 3)
            dist = (hands - next_obs[:, G].reshape(-1, 2, 3)).norm(dim=-1)
            violation = (next_obs[:, self._flags[0]] > 0.5).squeeze(-1) | \
                (next_obs[:, self._flags[1]] > 0.5).squeeze(-1)
            new_reward = sum(reward_terms(dist, violation, env_cfg or EnvConfig(), kappa).values())
            reward = torch.where(relabel, new_reward, reward)
        return obs, action, reward, next_obs, terminal

    def state_dict(self) -> dict:
        n = self.size
        return {k: getattr(self, k)[:n].clone() if n < self.capacity else getattr(self, k)
                for k in ("obs", "action", "reward", "next_obs", "terminal", "episode")} | {
            "ptr": self.ptr, "size": self.size, "capacity": self.capacity}

    def load_state_dict(self, sd: dict) -> None:
        if sd["capacity"] != self.capacity:
            raise ValueError(f"replay capacity {sd['capacity']} != configured {self.capacity}")
        n = sd["size"]
        for k in ("obs", "action", "reward", "next_obs", "terminal", "episode"):
            getattr(self, k)[:n] = sd[k][:n]
        self.ptr, self.size = sd["ptr"], sd["size"]
