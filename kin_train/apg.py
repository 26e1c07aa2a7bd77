"""Analytic policy gradient (APG) through short differentiable rollouts of the kinematic model.

The whole step — integration, FK, CoM/ZMP margin, box penetration depth — is differentiable, so
the actor is trained by backpropagating a smooth surrogate of the task through `horizon` steps
of N environments at once (truncated backpropagation through time; the state carries over
between windows). The surrogate per step and environment is

    mean_i sqrt(d_i^2 + eps^2)                          reach, both hands
    + w_l * mean_i log(1 + d_i / scale)                 precision (optional)
    + w_s * H(margin - min_margin, buffer_s)            stability hinge (ZMP margin, m)
    + w_c * sum_pairs H(-depth, buffer_c)               self-collision hinge (SAT depth, m)
    + w_d * H(margin_dyn - min_margin, buffer_d)        dynamic stability (optional)
    + w_a * mean(a^2)                                   smoothness
    + w_v * mean((a - a_prev)^2)                        acceleration (optional)
    + w_t * sum_j (a_j - a*_j)^2                        teacher (stalled episodes, optional)

H(x, b) = relu(b - x) is a hinge on the clearance x beyond a hard limit.
`margin_dyn` is the support-polygon margin of the ZMP with its momentum terms along the
rollout (kin_train.dynamics; each episode starts at rest). The quasi-static ZMP the env judges
ignores them; under full dynamics (dyn_test) the robot's centre of pressure does not, so this
term teaches the policy to change its velocities gently enough that the real CoP stays inside.

The teacher (`Teacher`) addresses what the truncated gradient teaches poorly: far misses where
the arms would have to go around each other or the torso. An episode still 2 cm from a goal
after 30 steps gets a goal configuration q*, joined to where it is by a straight joint-space
segment that is valid at every control step (the evaluation's fallback machinery,
kin_train.deploy.fallback), and a* is the action along that segment until the episode ends.

Stability and self-collision stay hard constraints at evaluation: they are judged by the env's
flags, as in the paper's reward; the hinges ask for a little clearance beyond them.
"""

from __future__ import annotations

import copy
import math

import torch

from kin_train.collision import pair_clearances
from kin_train.config import TrainConfig, to_dict
from kin_train.deploy.fallback import NEIGHBOURS, ConfigurationPool, connect
from kin_train.dynamics import MomentumZMP
from kin_train.env import ReachEnv
from kin_train.episodes import EpisodeTracker
from kin_train.model import KinematicModel
from kin_train.networks import ActorSpec, build_actor, compiled_actor
from kin_train.observation import split_observation
from kin_train.policy import policy_payload
from kin_train.sampling import observation_statistics
from robot import load_robot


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
        self.robot = load_robot(cfg.robot)
        self.model = KinematicModel(self.robot, device=device, dtype=torch.float32,
                                    compile=a.compile)
        self.env = ReachEnv(cfg.env, self.generator, model=self.model)
        # the collision hinge's clearance per checked pair `(P,)`
        with torch.no_grad():
            standing = self.model(self.model.standing[None]).pair_depth[0]
        self.collision_buffer = pair_clearances(standing, a.collision_buffer)
        self.spec = ActorSpec(kind="mlp", hidden=tuple(a.hidden), reach_features=a.reach_features,
                              dls_features=a.dls_features, dls_limits=a.dls_limits,
                              dls_gate=a.dls_gate, dls_gate_gain=a.dls_gate_gain,
                              collision_repel=a.collision_repel)
        self.actor = build_actor(self.spec, self.robot).to(device)
        # the collision repulsion acts from deployment on: training through it cost a fifth of
        # the updates and did not win (docs/research_log.md); the average below copies this
        self.actor.repel_enabled = False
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
        if a.w_teacher > 0:
            self.teacher = Teacher(cfg, self.env.num_envs, device)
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
        self._window_leaves()
        obs = env.obs
        total = torch.zeros((), device=env.device)
        terms = {"reach": 0.0, "stability": 0.0, "collision": 0.0, "dynamic": 0.0, "action": 0.0,
                 "accel": 0.0, "teacher": 0.0}
        records: list[dict] = []
        if self.teacher is not None and self.updates % a.teacher_every == 0:
            self.teacher.assign(env)
        for _ in range(a.horizon):
            action = self._act(obs)
            q_before = env.q.detach()  # the teacher's a* is taken where the step starts
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated | truncated
            st = env.state
            reach = torch.sqrt(info["dist"] ** 2 + a.reach_eps**2).mean(-1)
            if a.w_log_reach > 0:
                reach = reach + a.w_log_reach * torch.log1p(info["dist"] / a.log_reach_scale).mean(-1)
            min_margin = self.cfg.env.min_margin
            stab = torch.relu(a.stability_buffer - (st.margin - min_margin))
            coll = torch.relu(self.collision_buffer + st.pair_depth).sum(-1)
            act = (action**2).mean(-1)
            step_loss = reach + a.w_stability * stab + a.w_collision * coll + a.w_action * act
            accel = torch.zeros_like(reach)
            if self.prev_action is not None:
                accel = ((action - self.prev_action) ** 2).mean(-1)
                step_loss = step_loss + a.w_accel * accel
                self.prev_action = torch.where(done.unsqueeze(-1), torch.zeros_like(action), action)
            teach = torch.zeros_like(reach)
            if self.teacher is not None:
                teach = self.teacher.loss(action, q_before)
                step_loss = step_loss + a.w_teacher * teach
                self.teacher.active &= ~done
            dyn = torch.zeros_like(reach)
            if self.zmp is not None:
                _, margin_dyn = self.zmp.step(info["final_obs"][:, :env.act_dim])  # pre-reset
                self.zmp.restart(env.q, done)
                dyn = torch.relu(a.dynamic_buffer - (margin_dyn - min_margin))
                step_loss = step_loss + a.w_dynamic * dyn
            total = total + step_loss.mean()
            for k, v in (("reach", reach), ("stability", stab), ("collision", coll),
                         ("dynamic", dyn), ("action", act), ("accel", accel),
                         ("teacher", teach)):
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

    # --- checkpoints ----------------------------------------------------------------------
    def _window_leaves(self) -> None:
        """Start the window's state as leaves that require grad, like the states after its
        first step: the compiled step, actor and momentum ZMP then see one kind of input and
        compile one graph each, not a second one for the window's first step (their gradients
        are computed and dropped; the parameters' are the same)."""
        env = self.env
        env.q = env.q.detach().requires_grad_(True)
        env.obs = env.obs.detach().requires_grad_(True)
        if self.zmp is not None:
            z = self.zmp
            z.p1, z.R1, z.c1, z.L1, z.Pz1 = (x.detach().requires_grad_(True)
                                             for x in (z.p1, z.R1, z.c1, z.L1, z.Pz1))
        if self.prev_action is not None:
            self.prev_action = self.prev_action.detach().requires_grad_(True)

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
    `kin_train.deploy.fallback.connect`, on an eager float32 model and its own pool). `loss` is
    sum_j (a_j - a*_j)^2 per environment `(N,)`, zero where there is no teacher, with a* the
    step towards q* along the segment at the velocity limits: d = (q* - q) / (v dt), scaled
    down as a whole to |d|_inf <= 1, so that the motion stays on the checked segment."""

    def __init__(self, cfg: TrainConfig, n: int, device: torch.device):
        self.cfg = cfg
        self.model = KinematicModel(load_robot(cfg.robot), device=device, dtype=torch.float32,
                                    compile=False)
        self.pool = ConfigurationPool(self.model, cfg.apg.teacher_pool, seed=cfg.seed + 7919,
                                      min_margin=cfg.env.min_margin)
        self.q_star = torch.zeros(n, self.model.n_joints, device=device)
        self.active = torch.zeros(n, dtype=torch.bool, device=device)
        self.step = self.model.velocity_limit * self.model.robot.control_dt
        self.assigned = 0

    @torch.no_grad()
    def assign(self, env: ReachEnv) -> None:
        """Teachers for the stalled environments of `env` that have none."""
        a = self.cfg.apg
        dist = _goal_distance(env.obs, env.goals)  # from the observation: before any step too
        stalled = (env.t >= a.teacher_after) & ~self.active
        rows = (stalled & (dist > a.teacher_dist)).nonzero().squeeze(1)
        if rows.numel() == 0:
            return
        q = env.q[rows].detach().to("cpu", torch.float64)
        goals = env.goals[rows].detach().to("cpu", torch.float64)
        seeds = self.pool.nearest(goals, NEIGHBOURS[0]).to(torch.float64)
        ok = torch.ones(rows.numel(), dtype=torch.bool)
        seg, _, _ = connect(self.model, q, ok, q, goals, seeds, tol=1e-3,
                            min_margin=self.cfg.env.min_margin, eps=1e-5)
        found = seg.found.to(rows.device)
        self.q_star[rows[found]] = seg.q_to[seg.found].to(self.q_star)
        self.active[rows[found]] = True
        self.assigned += int(found.sum())

    def target(self, q: torch.Tensor) -> torch.Tensor:
        """a* `(N, n)` at configurations `q (N, n)`: towards q* along the straight segment, at
        the velocity limits (the step that lands on q* when it is within one)."""
        d = (self.q_star - q) / self.step
        return d / d.abs().amax(-1, keepdim=True).clamp_min(1.0)

    def loss(self, action: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """sum_j (a_j - a*_j)^2 `(N,)`, zero where there is no teacher."""
        return ((action - self.target(q)) ** 2).sum(-1) * self.active.clone()  # in place

    def state_dict(self) -> dict:
        return {"q_star": self.q_star, "active": self.active, "assigned": self.assigned}

    def load_state_dict(self, sd: dict) -> None:
        self.q_star.copy_(sd["q_star"])
        self.active.copy_(sd["active"])
        self.assigned = sd["assigned"]
