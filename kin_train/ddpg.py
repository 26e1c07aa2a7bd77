"""DDPG (paper §3.2, Algorithm 1), vectorised over environments, with TD3-style switches.

Algorithm 1 per env step: act with the actor plus Gaussian exploration noise, store the
transition, sample a minibatch, update the critic on Eq. 3-4 and the actor on Eq. 5-6, update
the targets (Eq. 7 soft updates when `tau > 0`, else the paper's hard copies every 1000 /
1100 updates). Time-outs bootstrap (y = r + gamma Q'), terminations (instability,
self-collision) do not.

Modes: acting and target computation use eval mode (batch-norm running statistics, no
dropout) — the greedy policy must be deterministic and the TD target should not carry dropout
noise. The critic trains in train mode; during the actor update the critic is in eval mode
so the actor follows the critic's mean estimate, not a dropout sample.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from kin_train.config import TrainConfig, to_dict
from kin_train.env import ReachEnv
from kin_train.episodes import EpisodeTracker
from kin_train.model import KinematicModel
from kin_train.networks import ActorSpec, MLPCritic, PaperCritic, build_actor
from kin_train.policy import policy_payload
from kin_train.replay import ReplayBuffer
from kin_train.sampling import observation_statistics
from robot import load_robot


def make_critic(kind: str, hidden: tuple[int, ...], n_joints: int) -> nn.Module:
    if kind == "paper":
        return PaperCritic(n_joints, tuple(hidden))
    if kind == "mlp":
        return MLPCritic(n_joints, tuple(hidden))
    raise ValueError(f"unknown critic kind {kind!r} (expected 'paper' or 'mlp')")


def _optimizer(name: str, params, lr: float) -> torch.optim.Optimizer:
    if name == "rmsprop":
        return torch.optim.RMSprop(params, lr=lr)
    if name == "rmsprop_tf":
        from kin_train.tf_rmsprop import TFRMSprop

        return TFRMSprop(params, lr=lr)
    if name == "adam":
        return torch.optim.Adam(params, lr=lr)
    raise ValueError(f"unknown optimizer {name!r} (expected 'rmsprop', 'rmsprop_tf' or 'adam')")


class DDPGTrainer:
    """DDPG-family trainer on a `ReachEnv` of `cfg.env.num_envs` environments."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        d = cfg.ddpg
        device = torch.device(cfg.device)
        self.generator = torch.Generator(device).manual_seed(cfg.seed)
        # Dropout draws from torch's global generator: seed it from the run, save it in
        # checkpoints (everything else uses self.generator).
        torch.manual_seed(cfg.seed)
        self.robot = load_robot(cfg.robot)
        self.model = KinematicModel(self.robot, device=device, dtype=torch.float32)
        self.env = ReachEnv(cfg.env, self.generator, model=self.model)
        self.spec = ActorSpec(kind=d.actor, hidden=tuple(d.actor_hidden))
        self.actor = build_actor(self.spec, self.robot).to(device)
        n_critics = 2 if d.twin_critics else 1
        self.critics = nn.ModuleList(make_critic(d.critic, d.critic_hidden, self.robot.n)
                                     for _ in range(n_critics)).to(device)
        if d.obs_norm:
            mean, std = observation_statistics(self.model, self.generator, cfg.env.min_margin)
            for net in (self.actor, *self.critics):
                net.normalizer.set(mean, std)
        self.actor_target = copy.deepcopy(self.actor).eval()
        self.critic_targets = copy.deepcopy(self.critics).eval()
        for p in (*self.actor_target.parameters(), *self.critic_targets.parameters()):
            p.requires_grad_(False)
        # Call-side wrappers (compiled or not); state dicts stay on the plain modules.
        wrap = (lambda m: torch.compile(m, dynamic=False)) if d.compile else (lambda m: m)
        self._actor = wrap(self.actor)
        self._actor_target = wrap(self.actor_target)
        self._critics = [wrap(c) for c in self.critics]
        self._critic_targets = [wrap(c) for c in self.critic_targets]
        self.actor_opt = _optimizer(d.optimizer, self.actor.parameters(), d.actor_lr)
        self.critic_opt = _optimizer(d.optimizer, self.critics.parameters(), d.critic_lr)
        self.buffer = ReplayBuffer(d.buffer_size, cfg.env.num_envs, self.env.obs_dim,
                                   self.env.act_dim, device)
        self.episode_id = torch.arange(cfg.env.num_envs, device=device)
        self.next_episode_id = cfg.env.num_envs
        self.updates = 0
        self.env_steps = 0
        self.tracker = EpisodeTracker()
        self.progress = 0.0
        self._update_credit = 0.0

    @property
    def noise_std(self) -> float:
        d = self.cfg.ddpg
        return max(d.noise_std * d.noise_decay ** self.tracker.episodes, d.noise_min)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, explore: bool = True) -> torch.Tensor:
        self.actor.eval()
        a = self.actor(obs)
        if explore:
            a = a + self.noise_std * torch.randn(a.shape, generator=self.generator,
                                                 device=a.device)
        return a.clamp(-1.0, 1.0)

    def update(self) -> dict[str, float]:
        """One minibatch update of the critic(s) and, every `policy_delay`, of the actor."""
        d, cfg = self.cfg.ddpg, self.cfg
        obs, action, reward, next_obs, terminal = self.buffer.sample(
            d.batch_size, self.generator, d.her_ratio, d.her_horizon, cfg.env, self.env.kappa)
        with torch.no_grad():
            next_a = self._actor_target(next_obs)
            if d.target_noise > 0:
                noise = (d.target_noise * torch.randn(next_a.shape, generator=self.generator,
                                                      device=next_a.device))
                next_a = (next_a + noise.clamp(-d.target_noise_clip, d.target_noise_clip)
                          ).clamp(-1.0, 1.0)
            q_next = torch.stack([c(next_obs, next_a) for c in self._critic_targets]).min(0).values
            y = reward + d.gamma * (~terminal).to(reward.dtype) * q_next
        self.critics.train()
        q = [c(obs, action) for c in self._critics]
        critic_loss = sum(((qi - y) ** 2).mean() for qi in q)
        if d.critic_l2 > 0:
            critic_loss = critic_loss + d.critic_l2 * sum(c.l2_penalty() for c in self.critics)
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()
        self.updates += 1
        stats = {"critic_loss": float(critic_loss.detach()), "q_mean": float(q[0].detach().mean()),
                 "target_mean": float(y.mean()), "q_next_mean": float(q_next.mean()),
                 "terminal_frac": float(terminal.float().mean())}
        if self.updates % d.policy_delay == 0:
            self.actor.train()
            self.critics.eval()
            for p in self.critics.parameters():
                p.requires_grad_(False)
            mu = self._actor(obs)
            actor_loss = -self._critics[0](obs, mu).mean()
            # share of the actor's action components at the tanh's ends (|a| > 0.99)
            stats["action_saturation"] = float((mu.detach().abs() > 0.99).float().mean())
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            for p in self.critics.parameters():
                p.requires_grad_(True)
            stats["actor_loss"] = float(actor_loss.detach())
            if d.tau > 0:
                self._soft_update()
        if d.tau == 0:
            if self.updates % d.actor_target_every == 0:
                self.actor_target.load_state_dict(self.actor.state_dict())
            if self.updates % d.critic_target_every == 0:
                self.critic_targets.load_state_dict(self.critics.state_dict())
        return stats

    @torch.no_grad()
    def _soft_update(self) -> None:
        tau = self.cfg.ddpg.tau
        for net, target in ((self.actor, self.actor_target), (self.critics, self.critic_targets)):
            for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                tp.lerp_(p, tau)
            for b, tb in zip(net.buffers(), target.buffers(), strict=True):
                tb.copy_(b)

    def iterate(self) -> tuple[list[dict], dict[str, float]]:
        """One vectorised env step (Algorithm 1 lines 6-8), then the updates it pays for."""
        env, d = self.env, self.cfg.ddpg
        obs = env.obs
        action = self.act(obs)
        next_obs, reward, terminated, truncated, info = env.step(action)
        final = info.get("final_obs", next_obs)
        self.buffer.add(obs, action, reward, final, terminated, self.episode_id)
        done = terminated | truncated
        new_ids = self.next_episode_id + torch.cumsum(done.long(), 0) - 1
        self.episode_id = torch.where(done, new_ids, self.episode_id)
        self.next_episode_id += int(done.sum())
        self.env_steps += env.num_envs
        records = self.tracker.collect(info, terminated, truncated)
        stats: dict[str, float] = {}
        if self.buffer.size >= max(d.warmup_steps, d.batch_size):
            self._update_credit += d.updates_per_step
            while self._update_credit >= 1.0:
                stats = self.update()
                self._update_credit -= 1.0
        if stats:
            stats["noise_std"] = self.noise_std
        return records, stats

    # --- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "critics": self.critics.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_targets": self.critic_targets.state_dict(),
            "actor_opt": self.actor_opt.state_dict(), "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates, "env_steps": self.env_steps,
            "episodes": self.tracker.episodes, "progress": self.progress,
            "update_credit": self._update_credit,
            "episode_id": self.episode_id, "next_episode_id": self.next_episode_id,
            "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
            "replay": self.buffer.state_dict(),
            "env": self.env.state_dict(),
        }

    def load_state_dict(self, sd: dict) -> None:
        self.actor.load_state_dict(sd["actor"])
        self.critics.load_state_dict(sd["critics"])
        self.actor_target.load_state_dict(sd["actor_target"])
        self.critic_targets.load_state_dict(sd["critic_targets"])
        self.actor_opt.load_state_dict(sd["actor_opt"])
        self.critic_opt.load_state_dict(sd["critic_opt"])
        self.updates, self.env_steps = sd["updates"], sd["env_steps"]
        self.tracker.episodes, self.progress = sd["episodes"], sd["progress"]
        self._update_credit = sd["update_credit"]
        self.episode_id, self.next_episode_id = sd["episode_id"], sd["next_episode_id"]
        self.generator.set_state(sd["generator"])
        torch.set_rng_state(sd["torch_rng"])
        self.buffer.load_state_dict(sd["replay"])
        self.env.load_state_dict(sd["env"])

    def actors(self) -> dict[str, torch.nn.Module]:
        """The weights a validation judges."""
        return {"live": self.actor}

    def policy(self, weights: str = "live") -> dict:
        return policy_payload(self.actors()[weights], self.spec, to_dict(self.cfg), self.robot)
