"""Analytic policy gradient (APG) through short differentiable rollouts of the kinematic model.

The whole step — integration, FK, CoM/ZMP margin, box penetration depth — is differentiable, so
the actor is trained by backpropagating a smooth surrogate of the task through `horizon` steps
of N environments at once (truncated backpropagation through time; the state carries over
between windows). The surrogate per step and environment is

    mean_i sqrt(d_i^2 + eps^2)                          reach, both hands
    + w_l * mean_i log(1 + d_i / scale)                 precision (optional)
    + w_s * relu(min_margin + buffer_s - margin)        stability hinge (ZMP margin, m)
    + w_c * sum_pairs relu(depth + buffer_c)            self-collision hinge (SAT depth, m)
    + w_d * relu(min_margin + buffer_d - margin_dyn)    dynamic stability hinge (optional)
    + w_a * mean(a^2)                                   smoothness

`margin_dyn` is the support-polygon margin of the ZMP with its momentum terms along the
rollout (kin_train.dynamics; each episode starts at rest). The quasi-static ZMP the env judges
ignores them; under full dynamics (dyn_test) the robot's centre of pressure does not, so this
term teaches the policy to change its velocities gently enough that the real CoP stays inside.

Stability and self-collision stay hard constraints at evaluation: they are judged by the env's
flags, as in the paper's reward; the hinges ask for a little clearance beyond them.
"""

from __future__ import annotations

import copy
import math

import torch

from kin_train.config import TrainConfig, to_dict
from kin_train.dynamics import MomentumZMP
from kin_train.env import ReachEnv
from kin_train.episodes import EpisodeTracker
from kin_train.model import KinematicModel
from kin_train.networks import ActorSpec, build_actor
from kin_train.observation import OBS_SLICES
from kin_train.policy import policy_payload
from kin_train.sampling import observation_statistics


class APGTrainer:
    """APG on a `ReachEnv` of `cfg.env.num_envs` environments."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        a = cfg.apg
        device = torch.device(cfg.device)
        self.generator = torch.Generator(device).manual_seed(cfg.seed)
        # Dropout draws from torch's global generator: seed it from the run, save it in
        # checkpoints (everything else uses self.generator).
        torch.manual_seed(cfg.seed)
        self.model = KinematicModel(device=device, dtype=torch.float32, compile=a.compile)
        self.env = ReachEnv(cfg.env, self.generator, model=self.model)
        self.spec = ActorSpec(kind="mlp", hidden=tuple(a.hidden), reach_features=a.reach_features,
                              dls_features=a.dls_features, dls_residual=a.dls_residual)
        self.actor = build_actor(self.spec).to(device)
        # The compiled actor (its DLS features hold a whole FK + Jacobian) shares the eager
        # module's parameters; checkpoints and the shipped policy use the eager module.
        self._act = torch.compile(self.actor, dynamic=False) if a.compile else self.actor
        mean, std = observation_statistics(self.model, self.generator, cfg.env.min_margin)
        self.actor.normalizer.set(mean, std)
        self.opt = torch.optim.Adam(self.actor.parameters(), lr=a.lr)
        # Polyak average of the weights: the live actor's validation success swings by tens
        # of points within 50-100 updates; the average over ~1/(1-d) updates damps that.
        # Parameters only: the MLP actor's buffers (the normaliser) are fixed before the copy.
        self.ema = copy.deepcopy(self.actor).requires_grad_(False) if a.ema_decay > 0 else None
        self.updates = 0
        self.env_steps = 0
        self.tracker = EpisodeTracker()
        self.progress = 0.0  # fraction of the run done, set by the loop (drives the lr schedule)
        # Momentum ZMP along the rollouts, only for the dynamic stability hinge (its compile
        # and its extra model pass per step are not paid when the hinge is off).
        self.zmp: MomentumZMP | None = None
        if a.w_dynamic > 0:
            self.zmp = MomentumZMP(self.model, cfg.env.dt, compile=a.compile)
            self.zmp.restart(self.env.q)

    def _lr(self) -> float:
        a = self.cfg.apg
        return a.lr_final + 0.5 * (a.lr - a.lr_final) * (1 + math.cos(math.pi * min(self.progress, 1.0)))

    def iterate(self) -> tuple[list[dict], dict[str, float]]:
        """One update: roll `horizon` steps with gradients, backpropagate, step Adam."""
        a, env = self.cfg.apg, self.env
        for group in self.opt.param_groups:
            group["lr"] = self._lr()
        obs = env.obs
        total = torch.zeros((), device=env.device)
        terms = {"reach": 0.0, "stability": 0.0, "collision": 0.0, "dynamic": 0.0, "action": 0.0}
        records: list[dict] = []
        for _ in range(a.horizon):
            action = self._act(obs)
            obs, _, terminated, truncated, info = env.step(action)
            st = env.state
            reach = torch.sqrt(info["dist"] ** 2 + a.reach_eps**2).mean(-1)
            if a.w_log_reach > 0:
                reach = reach + a.w_log_reach * torch.log1p(info["dist"] / a.log_reach_scale).mean(-1)
            stab = torch.relu(self.cfg.env.min_margin + a.stability_buffer - st.margin)
            coll = torch.relu(st.pair_depth + a.collision_buffer).sum(-1)
            act = (action**2).mean(-1)
            step_loss = reach + a.w_stability * stab + a.w_collision * coll + a.w_action * act
            dyn = torch.zeros_like(reach)
            if self.zmp is not None:
                _, margin_dyn = self.zmp.step(info["final_obs"][:, OBS_SLICES["q"]])  # pre-reset
                self.zmp.restart(env.q, terminated | truncated)
                dyn = torch.relu(self.cfg.env.min_margin + a.dynamic_buffer - margin_dyn)
                step_loss = step_loss + a.w_dynamic * dyn
            total = total + step_loss.mean()
            for k, v in (("reach", reach), ("stability", stab), ("collision", coll),
                         ("dynamic", dyn), ("action", act)):
                terms[k] += float(v.detach().mean()) / a.horizon
            records += self.tracker.collect(info, terminated, truncated)
        loss = total / a.horizon
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.actor.parameters(), a.grad_clip)
        self.opt.step()
        if self.ema is not None:
            with torch.no_grad():
                torch._foreach_lerp_(list(self.ema.parameters()), list(self.actor.parameters()),
                                     1.0 - a.ema_decay)
        env.detach_()
        if self.zmp is not None:
            self.zmp.detach_()
        self.updates += 1
        self.env_steps += a.horizon * env.num_envs
        return records, {"loss": float(loss.detach()), "grad_norm": float(grad_norm),
                         "lr": self._lr(), **terms}

    # --- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "actor": self.actor.state_dict(), "opt": self.opt.state_dict(),
            "updates": self.updates, "env_steps": self.env_steps,
            "episodes": self.tracker.episodes, "progress": self.progress,
            "generator": self.generator.get_state(), "torch_rng": torch.get_rng_state(),
            "env": self.env.state_dict(),
            "zmp": self.zmp.state_dict() if self.zmp is not None else None,
            "ema": self.ema.state_dict() if self.ema is not None else None,
        }

    def load_state_dict(self, sd: dict) -> None:
        self.actor.load_state_dict(sd["actor"])
        self.opt.load_state_dict(sd["opt"])
        self.updates, self.env_steps = sd["updates"], sd["env_steps"]
        self.tracker.episodes, self.progress = sd["episodes"], sd["progress"]
        self.generator.set_state(sd["generator"])
        torch.set_rng_state(sd["torch_rng"])
        self.env.load_state_dict(sd["env"])
        if self.zmp is not None:
            if sd.get("zmp") is not None:
                self.zmp.load_state_dict(sd["zmp"])
            else:  # a checkpoint made without the hinge: its envs restart at rest
                self.zmp.restart(self.env.q)
        if self.ema is not None:
            self.ema.load_state_dict(sd["ema"] if sd.get("ema") is not None else sd["actor"])

    def actors(self) -> dict[str, torch.nn.Module]:
        """The weights a validation judges: the live actor and, if kept, its average."""
        return {"live": self.actor} | ({"ema": self.ema} if self.ema is not None else {})

    def policy(self, weights: str = "live") -> dict:
        return policy_payload(self.actors()[weights], self.spec, to_dict(self.cfg))
