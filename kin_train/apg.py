"""Analytic policy gradient (APG) through short differentiable rollouts of the kinematic model.

The whole step — integration, FK, CoM/ZMP margin, box penetration depth — is differentiable, so
the actor is trained by backpropagating a smooth surrogate of the task through `horizon` steps
of N environments at once (truncated backpropagation through time; the state carries over
between windows). The surrogate per step and environment is

    mean_i sqrt(d_i^2 + eps^2)                          reach, both hands
    + w_l * mean_i log(1 + d_i / scale)                 precision (optional)
    + w_s * H(margin - min_margin, buffer_s)            stability hinge (ZMP margin, m)
    + w_c * sum_pairs H(-depth, buffer_c)               self-collision hinge (SAT depth, m)
    + w_d * H(margin_dyn - min_margin - c dip, buffer_d)  dynamic stability (optional)
    + w_a * mean(a^2)                                   smoothness
    + w_v * mean((a - a_prev)^2)                        acceleration (optional)
    + w_j * sum_j relu(buffer_j - room_j)               joint-limit hinge (optional, rad)
    + w_t * sum_j (a_j - a*_j)^2                        teacher (stalled episodes, optional)
    + w_h * sum_j (a_j - clip(k h_j))^2                 hint teacher (stalled, optional)

H(x, b) = relu(b - x) is a hinge on the clearance x beyond a hard limit (`_hinge`: with
`zmp_outer_fraction`, `collision_outer_fraction`, `dynamic_outer_fraction` < 1 its slope is
steep only near the limit).
`margin_dyn` is the support-polygon margin of the ZMP with its momentum terms along the
rollout (kin_train.dynamics; each episode starts at rest), dip = relu(margin - margin_dyn) how
much its momentum terms take off the quasi-static margin, and c = `dynamic_dip_gain`. The
quasi-static ZMP the env judges ignores them; under full dynamics (dyn_test) the robot's
centre of pressure does not, so this term teaches the policy to change its velocities gently
enough that the real CoP stays inside.

The teacher (`Teacher`) addresses what the truncated gradient teaches poorly: far misses where
the arms would have to go around each other or the torso. An episode still 2 cm from a goal
after 30 steps gets a goal configuration q*, joined to where it is by a straight joint-space
segment that is valid at every control step (the evaluation's fallback machinery,
kin_train.fallback), and a* is the action along that segment until the episode ends. With
`teacher_dls_steps`, a stalled episode whose gated DLS step clip(k h) would finish the reach
(checked by following it, without gradient, for that many steps) gets that step as a* instead:
the gated actor then learns to open its gate where the kinematic step finishes, rather than
to copy a segment with its network.

Stability and self-collision stay hard constraints at evaluation: they are judged by the env's
flags, as in the paper's reward; the hinges ask for a little clearance beyond them.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import torch

from kin_train.config import TrainConfig, to_dict
from kin_train.dynamics import MomentumZMP
from kin_train.env import ReachEnv
from kin_train.episodes import EpisodeTracker
from kin_train.fallback import NEIGHBOURS, ConfigurationPool, connect
from kin_train.model import KinematicModel
from kin_train.networks import ActorSpec, DLSFeatures, build_actor, compiled_actor
from kin_train.observation import build_observation, split_observation
from kin_train.policy import policy_payload
from kin_train.sampling import observation_statistics
from robot import load_robot


class APGTrainer:
    """APG on a `ReachEnv` of `cfg.env.num_envs` environments."""

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        a = cfg.apg
        for name in ("zmp_outer_fraction", "collision_outer_fraction", "dynamic_outer_fraction"):
            f = getattr(a, name)
            if f is not None and not 0.0 < f <= 1.0:
                raise ValueError(f"APGConfig: {name} must be in (0, 1], got {f}")
        self.dynamic_fraction = (a.zmp_outer_fraction if a.dynamic_outer_fraction is None
                                 else a.dynamic_outer_fraction)
        device = torch.device(cfg.device)
        self.generator = torch.Generator(device).manual_seed(cfg.seed)
        # Dropout draws from torch's global generator: seed it from the run, save it in
        # checkpoints (everything else uses self.generator).
        torch.manual_seed(cfg.seed)
        self.robot = load_robot(cfg.robot)
        self.model = KinematicModel(self.robot, device=device, dtype=torch.float32,
                                    compile=a.compile)
        self.env = ReachEnv(cfg.env, self.generator, model=self.model)
        self.spec = ActorSpec(kind="mlp", hidden=tuple(a.hidden), reach_features=a.reach_features,
                              dls_features=a.dls_features, dls_residual=a.dls_residual,
                              dls_limits=a.dls_limits, dls_gate=a.dls_gate,
                              dls_gate_gain=a.dls_gate_gain, dls_gate_null=a.dls_gate_null,
                              dls_gate_clip=a.dls_gate_clip, collision_repel=a.collision_repel)
        self.actor = build_actor(self.spec, self.robot).to(device)
        self.actor.repel_enabled = a.repel_in_training  # the average below copies the switch
        # The compiled actor (its DLS features hold a whole FK + Jacobian) shares the eager
        # module's parameters; checkpoints and the shipped policy use the eager module.
        self._act = compiled_actor(self.actor) if a.compile else self.actor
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
        self.teacher: Teacher | None = None
        # The hint teachers' target (`gated_step`): the limit-aware DLS step, whatever the
        # actor's own input, through the gate's gain and clip (the step an open gate takes).
        self.hint = DLSFeatures(self.robot, limits=True).to(device) \
            if (a.w_hint > 0 or (a.w_teacher > 0 and a.teacher_dls_steps > 0)) else None
        self.hint_gain = a.dls_gate_gain if a.dls_gate else 1.0
        self.hint_clip = a.dls_gate_clip if a.dls_gate else 1.0
        if a.w_teacher > 0:
            self.teacher = Teacher(cfg, self.env.num_envs, device,
                                   self.gated_step if self.hint is not None else None)
        # The previous step's action per environment (zero at an episode's start: at rest),
        # for the acceleration term; carried across windows like the env state.
        self.prev_action = torch.zeros(self.env.num_envs, self.env.act_dim, device=device) \
            if a.w_accel > 0 else None
        # Momentum ZMP along the rollouts, only for the dynamic stability hinge (its compile
        # and its extra model pass per step are not paid when the hinge is off).
        self.zmp: MomentumZMP | None = None
        if a.w_dynamic > 0:
            self.zmp = MomentumZMP(self.model, self.robot.control_dt, compile=a.compile)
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
        terms = {"reach": 0.0, "stability": 0.0, "collision": 0.0, "dynamic": 0.0, "action": 0.0,
                 "accel": 0.0, "limit": 0.0, "teacher": 0.0, "hint": 0.0}
        records: list[dict] = []
        if self.teacher is not None and self.updates % a.teacher_every == 0:
            self.teacher.assign(env)
        for _ in range(a.horizon):
            action = self._act(obs)
            q_before = env.q.detach()  # the teacher's a* is taken where the step starts
            obs_before = obs.detach()
            hint = self._hint_loss(obs, action)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated | truncated
            st = env.state
            reach = torch.sqrt(info["dist"] ** 2 + a.reach_eps**2).mean(-1)
            if a.w_log_reach > 0:
                reach = reach + a.w_log_reach * torch.log1p(info["dist"] / a.log_reach_scale).mean(-1)
            min_margin = self.cfg.env.min_margin
            stab = self._hinge(st.margin - min_margin, a.stability_buffer, a.zmp_outer_fraction)
            coll = self._hinge(-st.pair_depth, a.collision_buffer,
                               a.collision_outer_fraction).sum(-1)
            act = (action**2).mean(-1)
            step_loss = reach + a.w_stability * stab + a.w_collision * coll + a.w_action * act
            accel = torch.zeros_like(reach)
            if self.prev_action is not None:
                accel = ((action - self.prev_action) ** 2).mean(-1)
                step_loss = step_loss + a.w_accel * accel
                self.prev_action = torch.where(done.unsqueeze(-1), torch.zeros_like(action), action)
            lim = torch.zeros_like(reach)
            if a.w_limit > 0:
                q_after = info["final_obs"][:, :env.act_dim]  # pre-reset, like info["dist"]
                room = torch.minimum(q_after - self.model.lower, self.model.upper - q_after)
                lim = torch.relu(a.limit_buffer - room).sum(-1)
                step_loss = step_loss + a.w_limit * lim
            teach = torch.zeros_like(reach)
            if self.teacher is not None:
                teach = self.teacher.loss(action, q_before, obs_before)
                step_loss = step_loss + a.w_teacher * teach
                self.teacher.active &= ~done
            step_loss = step_loss + a.w_hint * hint
            dyn = torch.zeros_like(reach)
            if self.zmp is not None:
                _, margin_dyn = self.zmp.step(info["final_obs"][:, :env.act_dim])  # pre-reset
                self.zmp.restart(env.q, done)
                # with dynamic_dip_gain c the clearance grows with the momentum terms' dip
                dip = torch.relu(info["margin"] - margin_dyn)  # static margin: pre-reset too
                dyn = self._hinge(margin_dyn - min_margin - a.dynamic_dip_gain * dip,
                                  a.dynamic_buffer, self.dynamic_fraction)
                step_loss = step_loss + a.w_dynamic * dyn
            total = total + step_loss.mean()
            for k, v in (("reach", reach), ("stability", stab), ("collision", coll),
                         ("dynamic", dyn), ("action", act), ("accel", accel), ("limit", lim),
                         ("teacher", teach),
                         ("hint", hint)):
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
        if self.prev_action is not None:
            self.prev_action = self.prev_action.detach()
        self.updates += 1
        self.env_steps += a.horizon * env.num_envs
        return records, {"loss": float(loss.detach()), "grad_norm": float(grad_norm),
                         "lr": self._lr(), **terms}

    def _hinge(self, clearance: torch.Tensor, buffer: float, fraction: float) -> torch.Tensor:
        """A constraint hinge on the `clearance` (m, any shape) beyond a hard limit:
        f relu(buffer - x) + (1 - f) relu(min(inner, buffer) - x), f = `fraction` (the
        hinge's `zmp_outer_fraction`, `collision_outer_fraction` or, for the momentum hinge,
        `dynamic_fraction`), inner = `hinge_inner`.
        With f = 1 (the presets) it is relu(buffer - x); with f < 1 the full slope acts only
        within `inner` of the limit and the fraction f of it out to the buffer, gentle enough
        that a goal reached only in the clearance zone still pulls."""
        outer = torch.relu(buffer - clearance)
        if fraction == 1.0:
            return outer
        inner = torch.relu(min(self.cfg.apg.hinge_inner, buffer) - clearance)
        return fraction * outer + (1.0 - fraction) * inner

    @torch.no_grad()
    def gated_step(self, obs: torch.Tensor) -> torch.Tensor:
        """clip(k h, -c, c) `(N, n)` at observations `obs (N, n + 17)`: h the limit-aware DLS
        step, k and c the gated actor's `dls_gate_gain` and `dls_gate_clip` (1 without the
        gate), i.e. the step its open gate takes. No gradient: a teacher's target."""
        return (self.hint_gain * self.hint(obs)).clamp(-self.hint_clip, self.hint_clip)

    def _hint_loss(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Hint teacher `(N,)`: sum_j (a_j - a*_j)^2 with a* = `gated_step(obs)` on the stalled
        environments (at least `teacher_after` steps in, a hand outside the tolerance, no
        segment teacher), zero elsewhere and when `w_hint` is 0. `obs (N, n + 17)` is where the
        step starts."""
        if self.cfg.apg.w_hint == 0:
            return torch.zeros(action.shape[0], device=action.device)
        env = self.env
        with torch.no_grad():
            dist = _goal_distance(obs, env.goals)
            stalled = (env.t >= self.cfg.apg.teacher_after) & (dist > self.cfg.env.tolerance)
            if self.teacher is not None:
                stalled &= ~self.teacher.active
        return ((action - self.gated_step(obs)) ** 2).sum(-1) * stalled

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
            "teacher": self.teacher.state_dict() if self.teacher is not None else None,
            "prev_action": self.prev_action,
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
        if self.teacher is not None and sd.get("teacher") is not None:
            self.teacher.load_state_dict(sd["teacher"])
        if self.prev_action is not None and sd.get("prev_action") is not None:
            self.prev_action = sd["prev_action"].to(self.prev_action)

    def actors(self) -> dict[str, torch.nn.Module]:
        """The weights a validation judges: the live actor and, if kept, its average."""
        return {"live": self.actor} | ({"ema": self.ema} if self.ema is not None else {})

    def policy(self, weights: str = "live") -> dict:
        return policy_payload(self.actors()[weights], self.spec, to_dict(self.cfg), self.robot)


def _goal_distance(obs: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """The farther hand's distance (m) to its goal `(N,)`, from observations `(N, n + 17)` and
    goals `(N, 2, 3)`."""
    o = split_observation(obs)
    hands = torch.stack([o["hand_left"], o["hand_right"]], dim=1)
    return (goals - hands).norm(dim=-1).amax(-1)


class Teacher:
    """Goal configurations for stalled episodes, and the action that heads for them.

    `assign` gives every environment at least `teacher_after` steps into its episode, more than
    `teacher_dist` from a goal and without a teacher, a goal configuration q* joined to its
    configuration by a valid straight joint-space segment (the evaluation's fallback,
    `kin_train.fallback.connect`, on an eager float32 model and its own pool). `loss` is
    sum_j (a_j - a*_j)^2 per environment `(N,)`, zero where there is no teacher, with a* the
    step towards q* along the segment at the velocity limits: d = (q* - q) / (v dt), scaled
    down as a whole to |d|_inf <= 1, so that the motion stays on the checked segment.

    With `teacher_dls_steps` > 0, the stalled environments (here: outside the env's tolerance)
    are first checked by following a = clip(k h, -c, c) for that many steps from where they are,
    the gated actor's open step (`gated_step`, see `APGTrainer.gated_step`); those whose path is
    valid at every step and ends with both hands within the tolerance get that step as a* (`dls`
    rows) until their episode ends, the others go on to the segment check. At most
    `DLS_CHECK_ROWS` rows, drawn at random, are checked per call: early in training nearly every
    environment is stalled, and the check costs `teacher_dls_steps` model calls on the rows it
    takes."""

    DLS_CHECK_ROWS = 128

    def __init__(self, cfg: TrainConfig, n: int, device: torch.device,
                 gated_step: Callable[[torch.Tensor], torch.Tensor] | None = None):
        self.cfg = cfg
        self.model = KinematicModel(load_robot(cfg.robot), device=device, dtype=torch.float32,
                                    compile=False)
        self.pool = ConfigurationPool(self.model, cfg.apg.teacher_pool, seed=cfg.seed + 7919,
                                      min_margin=cfg.env.min_margin)
        if cfg.apg.teacher_dls_steps > 0 and gated_step is None:
            raise ValueError("Teacher: teacher_dls_steps needs the gated DLS step")
        self.gated_step = gated_step
        self.q_star = torch.zeros(n, self.model.n_joints, device=device)
        self.active = torch.zeros(n, dtype=torch.bool, device=device)
        self.dls = torch.zeros(n, dtype=torch.bool, device=device)  # a* is the gated DLS step
        self.step = self.model.velocity_limit * self.model.robot.control_dt
        self.assigned = 0
        self.assigned_dls = 0

    @torch.no_grad()
    def assign(self, env: ReachEnv) -> None:
        """Teachers for the stalled environments of `env` that have none."""
        a = self.cfg.apg
        dist = _goal_distance(env.obs, env.goals)  # from the observation: before any step too
        stalled = (env.t >= a.teacher_after) & ~self.active
        if a.teacher_dls_steps > 0:
            rows = (stalled & (dist > self.cfg.env.tolerance)).nonzero().squeeze(1)
            if rows.numel() > self.DLS_CHECK_ROWS:  # global RNG: saved in checkpoints
                rows = rows[torch.randperm(rows.numel(), device=rows.device)[:self.DLS_CHECK_ROWS]]
            if rows.numel() > 0:
                finishes = self.dls_finishes(env, rows)
                self.dls[rows[finishes]] = True
                self.active[rows[finishes]] = True
                self.assigned_dls += int(finishes.sum())
                stalled &= ~self.active
        rows = (stalled & (dist > a.teacher_dist)).nonzero().squeeze(1)
        if rows.numel() == 0:
            return
        q = env.q[rows].detach().to("cpu", torch.float64)
        goals = env.goals[rows].detach().to("cpu", torch.float64)
        seeds = self.pool.nearest(goals, NEIGHBOURS[0]).to(torch.float64)
        ok = torch.ones(rows.numel(), dtype=torch.bool)
        seg, _ = connect(self.model, q, ok, q, goals, seeds, tol=1e-3,
                         min_margin=self.cfg.env.min_margin, eps=1e-5)
        found = seg.found.to(rows.device)
        self.q_star[rows[found]] = seg.q_to[seg.found].to(self.q_star)
        self.active[rows[found]] = True
        self.dls[rows[found]] = False
        self.assigned += int(found.sum())

    @torch.no_grad()
    def dls_finishes(self, env: ReachEnv, rows: torch.Tensor) -> torch.Tensor:
        """Whether following clip(k h, -c, c) for `teacher_dls_steps` steps from the current
        configurations of `rows (R,)` of `env` (its clamped integration) is valid at every step
        and ends with both hands within the tolerance `(R,)` bool."""
        min_margin = self.cfg.env.min_margin
        q = env.q[rows].detach().float()
        goals = env.goals[rows].detach().float()
        s = self.model(q)
        ok = torch.ones(rows.numel(), dtype=torch.bool, device=q.device)
        for _ in range(self.cfg.apg.teacher_dls_steps):
            obs = build_observation(q, s.hands, goals, s.collided, s.margin < min_margin,
                                    s.spine_top)
            q = env.integrate(q, self.gated_step(obs))
            s = self.model(q)
            ok &= s.valid(min_margin)
        return ok & ((s.hands - goals).norm(dim=-1).amax(-1) < self.cfg.env.tolerance)

    def target(self, q: torch.Tensor, obs: torch.Tensor | None = None) -> torch.Tensor:
        """a* `(N, n)` at configurations `q (N, n)` (observations `obs (N, n + 17)` for the `dls`
        rows): towards q* along the straight segment, at the velocity limits (the step that
        lands on q* when it is within one), or on the `dls` rows the gated DLS step."""
        d = (self.q_star - q) / self.step
        a_star = d / d.abs().amax(-1, keepdim=True).clamp_min(1.0)
        rows = (self.dls & self.active).nonzero().squeeze(1)
        if rows.numel() > 0:
            if obs is None:
                raise ValueError("Teacher.target: the DLS rows need the observations")
            step = self.gated_step(obs[rows].detach())
            a_star = a_star.index_copy(0, rows, step.to(a_star.dtype))
        return a_star

    def loss(self, action: torch.Tensor, q: torch.Tensor,
             obs: torch.Tensor | None = None) -> torch.Tensor:
        """sum_j (a_j - a*_j)^2 `(N,)`, zero where there is no teacher."""
        return ((action - self.target(q, obs)) ** 2).sum(-1) * self.active.clone()  # in place

    def state_dict(self) -> dict:
        return {"q_star": self.q_star, "active": self.active, "dls": self.dls,
                "assigned": self.assigned, "assigned_dls": self.assigned_dls}

    def load_state_dict(self, sd: dict) -> None:
        self.q_star.copy_(sd["q_star"])
        self.active.copy_(sd["active"])
        if "dls" in sd:  # checkpoints from before the DLS teacher have none
            self.dls.copy_(sd["dls"])
        self.assigned = sd["assigned"]
        self.assigned_dls = sd.get("assigned_dls", 0)
