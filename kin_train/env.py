"""The batched multi-goal reach environment (paper §3.2, §4): N standing robots at once.

The robot's n controlled joints (the upper body) move; every other joint holds the standing
pose (double support). Actions are joint velocities in [-1, 1] scaled by each joint's velocity
limit; the next configuration is q + v * dt clipped to the joint limits, dt the robot's control
period. Everything stays on the env's device: `step` has no
Python loop over environments and no host round-trip.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from kin_train.aot import load_step
from kin_train.dynamics import MomentumZMP
from kin_train.fk import float_rows_apply
from kin_train.model import KinematicModel, KinematicState
from kin_train.observation import build_observation, obs_dim
from kin_train.sampling import sample_valid
from robot import RobotModel

#: The discount at which a violation must never pay (`derived_kappa`): DDPG's 0.99, the
#: DDPG-family trainers' default (`DDPGConfig.gamma`) and most libraries'.
DISCOUNT = 0.99


@dataclass
class EnvConfig:
    """Reward (paper Eq. 8-9), limits and episode settings of the reach environment."""

    num_envs: int = 256
    """Number of environments stepped at once (N)."""
    episode_length: int = 150
    """Steps per episode before time-out (paper: 150)."""
    alpha: float = 10.0
    """Eq. 8: per-hand reward -alpha * dist_i (dist in m) when stable and collision-free."""
    kappa: float | None = None
    """Eq. 8: per-hand reward -kappa when unstable or in self-collision. None (default):
    derived from alpha, the robot's arm reach and the episode length so that violating never
    pays (`derived_kappa`, 406 for humanoid27); a number overrides it."""
    lam: float = 1.0
    """Eq. 9: bonus +lambda for hand i within tolerance of its goal."""
    beta: float = 10.0
    """Eq. 9: r_i = beta for both hands when both are within tolerance."""
    tolerance: float = 0.01
    """Reach tolerance in m (default 1 cm)."""
    min_margin: float = 0.01
    """Minimum ZMP stability margin in m: below it the robot counts as unstable."""
    zmp: str = "static"
    """Which ZMP judges stability (the observation's flag, the violation, termination):
    'static', the quasi-static ZMP (the CoM's ground projection: paper Eq. 10 with zero
    momentum rates), or 'momentum', Eq. 10 with the rates of the linear and angular momentum
    over each control period (kin_train.dynamics.MomentumZMP; every episode starts at rest,
    where both agree). `info['margin']` is the judged margin."""
    terminate_on_violation: bool = True
    """End the episode on instability or self-collision (paper: yes)."""
    auto_reset: bool = True
    """Reset finished environments inside `step` (the terminal observation goes to info)."""
    pool_size: int = 32768
    """Valid configurations pre-sampled for resets (starts and goals are drawn independently).
    0: no pool, for an environment that is only put in states (`ReachEnv.set_state`) and
    stepped, as a rollout's is; its `reset` raises."""
    pool_refresh_steps: int = 2000
    """Steps between fresh draws of the reset pool, so that training sees new goals."""
    desync_start: bool = False
    """Start the first episodes at random step counts in [0, episode_length), so that the N
    environments are not all in the same phase of their episodes (steadier batches)."""

    def __post_init__(self) -> None:
        checks = {
            "num_envs": self.num_envs >= 1, "episode_length": self.episode_length >= 1,
            "tolerance": self.tolerance > 0, "pool_size": self.pool_size >= 0,
            "alpha": self.alpha >= 0, "kappa": self.kappa is None or self.kappa >= 0,
            "pool_refresh_steps": self.pool_refresh_steps >= 1,
            "zmp": self.zmp in ("static", "momentum"),
        }
        bad = [k for k, ok in checks.items() if not ok]
        if bad:
            details = ", ".join(f"{k}={getattr(self, k)!r}" for k in bad)
            raise ValueError(f"EnvConfig: invalid {details}")
        if self.pool_size == 0 and (self.auto_reset or self.desync_start):
            raise ValueError("EnvConfig: pool_size=0 (no reset pool) needs auto_reset=False "
                             "and desync_start=False")


def derived_kappa(cfg: EnvConfig, robot: RobotModel) -> float:
    """The violation penalty kappa of Eq. 8 that makes ending an episode by a violation never
    pay: kappa = alpha d (1 - gamma^T) / (1 - gamma), "a large negative reward" (paper §3.2.2).

    Derivation. A violation at the first step ends the episode (terminate_on_violation) with
    the return G_die = -2 kappa (both hands). Standing still for the whole episode of
    T = episode_length steps with both hands at distance d from their goals returns, discounted
    with gamma = DISCOUNT, G_still = sum_{t<T} gamma^t (-2 alpha d) = -2 alpha d (1 - gamma^T)
    / (1 - gamma). G_die <= G_still for every distance up to d iff kappa >= alpha d
    (1 - gamma^T) / (1 - gamma). d is the hands' largest plausible distance from their goals,
    the robot's arm reach bound `robot.arm_reach` (m; 0.52 for humanoid27, where sampled pairs
    start at a median 0.35 m per hand). With alpha = 10, T = 150 and gamma = 0.99, kappa =
    77.9 alpha d: 406 for humanoid27, 400 for poppy_humanoid, 802 for unitree_g1.
    The bound is on discounted returns: undiscounted, standing still for 150 steps at the
    median distance (-1038 for humanoid27) costs more than violating at once (-812); a policy
    that moves towards the goals does better than both."""
    T = cfg.episode_length
    return float(cfg.alpha * robot.arm_reach * (1.0 - DISCOUNT**T) / (1.0 - DISCOUNT))


def resolve_kappa(cfg: EnvConfig, robot: RobotModel) -> float:
    """`cfg.kappa` when it is a number, else `derived_kappa(cfg, robot)`."""
    return float(cfg.kappa) if cfg.kappa is not None else derived_kappa(cfg, robot)


def reward_terms(
    dist: torch.Tensor, violation: torch.Tensor, cfg: EnvConfig, kappa: float | None = None
) -> dict[str, torch.Tensor]:
    """Named reward terms `(N,)` of Eq. 8-9 for per-hand distances `dist (N, 2)` (m) and the
    per-env violation flag (unstable or colliding). Their sum is the reward. `kappa` is the
    resolved violation penalty (`ReachEnv.kappa`, `resolve_kappa`); None takes `cfg.kappa`,
    which must then be a number. Both hands within tolerance give 2 beta only in a stable,
    collision-free step (the evaluation's success), so that a violating step never earns the
    success reward, hindsight-relabelled or not: there it is -2 kappa + 2 lambda."""
    if kappa is None:
        if cfg.kappa is None:
            raise ValueError("reward_terms: EnvConfig.kappa is None (derived from the robot): "
                             "pass kappa=resolve_kappa(cfg, robot) or the env's `env.kappa`")
        kappa = cfg.kappa
    reached = dist < cfg.tolerance
    both = reached.all(dim=-1) & ~violation  # never together with a violation
    zero = dist.new_zeros(())
    return {
        "reach": torch.where(violation | both, zero, (-cfg.alpha * dist).sum(-1)),
        "violation": torch.where(violation, zero - 2.0 * kappa, zero),
        "hand_bonus": torch.where(both, zero, cfg.lam * reached.sum(-1).to(dist.dtype)),
        "success": both.to(dist.dtype) * (2.0 * cfg.beta),
    }


class ReachEnv:
    """N reach environments of `model`'s robot, on its device and in its dtype.

    State: q (N, n), goals (N, 2, 3), step counter t (N,). See `reset` and `step`. `kappa` is
    the violation penalty in use (`resolve_kappa` of the config and the model's robot).
    """

    def __init__(
        self,
        config: EnvConfig | None = None,
        generator: torch.Generator | None = None,
        model: KinematicModel | None = None,
        compile: bool = False,
    ):
        if not isinstance(model, KinematicModel):
            raise TypeError("ReachEnv needs model=KinematicModel(robot, device, dtype)")
        self.cfg = config or EnvConfig()
        self.model = model
        self.kappa = resolve_kappa(self.cfg, model.robot)
        self.dt = model.robot.control_dt
        # EnvConfig.zmp == 'momentum': stability judged by the momentum ZMP (paper Eq. 10)
        self.momentum = MomentumZMP(model, self.dt) if self.cfg.zmp == "momentum" else None
        # torch.compile the whole pure transition (model, reward, observation) when asked,
        # or when the given model was built compiled.
        compile = compile or self.model.compiled
        self._transition = torch.compile(self._transition_tensors, dynamic=False) if compile \
            else self._transition_tensors
        self.device, self.dtype = self.model.device, self.model.dtype
        self.num_envs = self.cfg.num_envs
        self.act_dim = model.n_joints
        # one environment: its ahead-of-time compiled step when one was built for it
        # (kin_train.aot), for inputs that need no gradient
        self._aot = None if compile or self.num_envs != 1 else load_step(self)
        self.generator = generator or torch.Generator(self.device).manual_seed(0)
        n = self.num_envs
        self.obs_dim = obs_dim(self.act_dim)
        self._steps_since_pool = 0
        self._pool_q = self._pool_hands = self._pool_spine = None
        if self.cfg.pool_size:
            self._refill_pool()
        tensor = dict(dtype=self.dtype, device=self.device)
        self.q = torch.zeros(n, self.act_dim, **tensor)
        self.goals = torch.zeros(n, 2, 3, **tensor)
        self.t = torch.zeros(n, dtype=torch.long, device=self.device)
        self.episode_return = torch.zeros(n, **tensor)
        self.obs = torch.zeros(n, self.obs_dim, **tensor)
        self.state: KinematicState | None = None
        if self.cfg.pool_size:
            self.reset()
        if self.cfg.desync_start:
            self.t = torch.randint(self.cfg.episode_length, (n,), generator=self.generator,
                                   device=self.device)

    # --- resets ---------------------------------------------------------------------------
    def _refill_pool(self) -> None:
        self._pool_q, self._pool_hands, self._pool_spine = sample_valid(
            self.model, self.cfg.pool_size, self.generator, self.cfg.min_margin)
        self._steps_since_pool = 0

    def _draw(self, mask: torch.Tensor) -> None:
        """Overwrite the masked environments with a fresh start and goal pair from the pool."""
        n, p = self.num_envs, self.cfg.pool_size
        i_start = torch.randint(p, (n,), generator=self.generator, device=self.device)
        i_goal = torch.randint(p, (n,), generator=self.generator, device=self.device)
        if float_rows_apply(self.q) and not bool(mask.any()):
            return  # nothing to overwrite (the draws above keep the random stream as it was)
        m1, m2 = mask[:, None], mask[:, None, None]
        self.q = torch.where(m1, self._pool_q[i_start], self.q)
        self.goals = torch.where(m2, self._pool_hands[i_goal], self.goals)
        zero = torch.zeros((), dtype=self.dtype, device=self.device)
        fresh_obs = build_observation(self._pool_q[i_start], self._pool_hands[i_start], self.goals,
                                      zero.expand(n), zero.expand(n), self._pool_spine[i_start])
        self.obs = torch.where(m1, fresh_obs, self.obs)
        self.t = torch.where(mask, 0, self.t)
        self.episode_return = torch.where(mask, 0.0, self.episode_return)
        if self.momentum is not None:  # a new episode starts at rest
            self.momentum.restart(self.q, mask)

    def reset(self, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Reset the environments where `mask (N,)` is True (all when None); others are left
        untouched. Returns the observation (N, n + 17)."""
        if not self.cfg.pool_size:
            raise ValueError("ReachEnv.reset: this environment has no reset pool "
                             "(EnvConfig.pool_size=0); put it in a state with set_state")
        if mask is None:
            mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        self._draw(mask.to(self.device))
        return self.obs

    def set_state(self, q: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
        """Put all N environments at configurations `q (N, n)` with goals `(N, 2, 3)`, t = 0.
        Returns the observation."""
        self.q = q.to(self.device, self.dtype).clone()
        self.goals = goals.to(self.device, self.dtype).clone()
        self.t.zero_()
        self.episode_return.zero_()
        # one environment without gradient: through its compiled step (a tenth of the eager
        # model's time at one row)
        self.state = self.model_state(self.q) if self._takes_package(self.q, self.goals) \
            else self.model(self.q)
        if self.momentum is not None:  # at rest: the momentum ZMP is the quasi-static one
            self.momentum.restart(self.q)
        unstable = self.state.margin < self.cfg.min_margin
        self.obs = build_observation(self.q, self.state.hands, self.goals, self.state.collided,
                                     unstable, self.state.spine_top)
        return self.obs

    def state_dict(self) -> dict:
        """The env's mutable state (for resumable checkpoints)."""
        return {"q": self.q, "goals": self.goals, "t": self.t, "obs": self.obs,
                "episode_return": self.episode_return,
                "pool": (self._pool_q, self._pool_hands, self._pool_spine),
                "steps_since_pool": self._steps_since_pool,
                "momentum": self.momentum.state_dict() if self.momentum is not None else None}

    def load_state_dict(self, sd: dict) -> None:
        self.q, self.goals, self.t, self.obs = sd["q"], sd["goals"], sd["t"], sd["obs"]
        self.episode_return = sd["episode_return"]
        self._pool_q, self._pool_hands, self._pool_spine = sd["pool"]
        self._steps_since_pool = sd["steps_since_pool"]
        if self.momentum is not None:
            if sd.get("momentum") is None:
                raise ValueError("env state without the momentum ZMP's (EnvConfig.zmp is "
                                 "'momentum')")
            self.momentum.load_state_dict(sd["momentum"])

    def detach_(self) -> None:
        """Cut the autograd graph at the current state (truncated backpropagation)."""
        self.q, self.goals, self.obs = self.q.detach(), self.goals.detach(), self.obs.detach()
        self.episode_return = self.episode_return.detach()

    def replace_rows(self, rows: torch.Tensor, q: torch.Tensor, state: KinematicState,
                     reward: torch.Tensor) -> torch.Tensor:
        """Overwrite the configurations of `rows (R,)` after a step with `q (R, n)` and their
        model `state` (e.g. a safety shield's shortened steps): q, state, observation and the
        episode return follow. `reward (N,)` is the step's reward; returns it with the rows'
        rewards recomputed at their new configurations. Only without auto-reset (as in
        `kin_train.rollout`): with it, `step` has already started new episodes in finished
        rows, and the step's done flags and info stay those of the unreplaced step."""
        cfg = self.cfg
        if cfg.auto_reset:
            raise RuntimeError("ReachEnv.replace_rows needs EnvConfig(auto_reset=False)")
        if self.momentum is not None:
            raise RuntimeError("ReachEnv.replace_rows judges with the quasi-static ZMP, not "
                               "with EnvConfig(zmp='momentum')")
        goals = self.goals[rows]
        dist = (state.hands - goals).norm(dim=-1)
        unstable = state.margin < cfg.min_margin
        new_reward = sum(reward_terms(dist, state.collided | unstable, cfg, self.kappa).values())
        self.q = self.q.index_copy(0, rows, q)
        self.state = self.state.index_copy(rows, state)
        obs = build_observation(q, state.hands, goals, state.collided, unstable, state.spine_top)
        self.obs = self.obs.index_copy(0, rows, obs)
        self.episode_return = self.episode_return.index_add(0, rows, new_reward - reward[rows])
        return reward.index_copy(0, rows, new_reward)

    def _takes_package(self, *inputs: torch.Tensor) -> bool:
        """Whether a computation from `inputs` runs the compiled step: there is one, and no
        gradient is wanted through them."""
        return self._aot is not None and not (
            torch.is_grad_enabled() and any(x.requires_grad for x in inputs))

    @property
    def has_compiled_step(self) -> bool:
        """Whether steps without gradient run the ahead-of-time compiled step (kin_train.aot)."""
        return self._aot is not None

    def model_state(self, q: torch.Tensor) -> KinematicState:
        """The kinematic model at `q (N, n)` (within the joint limits), without gradient: for
        one environment through its compiled step when it has one (a zero action from q,
        tenfold faster than the eager model at one row), else the model's eager path."""
        with torch.no_grad():
            if self._aot is None or q.shape[0] != 1:
                return self.model.eager(q)
            zero = torch.zeros_like(q)
            return self._aot(q, zero, self.goals, self.t, self.episode_return)[1]

    # --- stepping -------------------------------------------------------------------------
    def integrate(self, q: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """q + v * dt with v = clip(action, -1, 1) * velocity limit, clipped to joint limits."""
        v = action.clamp(-1.0, 1.0) * self.model.velocity_limit
        return torch.minimum(torch.maximum(q + v * self.dt, self.model.lower), self.model.upper)

    def _transition_tensors(self, q: torch.Tensor, action: torch.Tensor, goals: torch.Tensor,
                            momentum: tuple | None = None):
        """The pure part of a step (integration, model, reward, observation): no state, no
        randomness, so it compiles as one graph. `momentum`: the momentum ZMP's state of the
        last configuration (EnvConfig.zmp 'momentum'), whose margin then judges stability;
        its next state is returned last (None otherwise)."""
        cfg = self.cfg
        q = self.integrate(q, action)
        state = KinematicState(*self.model._forward_tensors(q))
        margin, next_momentum = state.margin, None
        if momentum is not None:
            _, margin, *next_momentum = self.momentum._step_tensors(q, *momentum)
        dist = (state.hands - goals).norm(dim=-1)
        collided = state.collided
        unstable = margin < cfg.min_margin
        terms = reward_terms(dist, collided | unstable, cfg, self.kappa)
        reward = sum(terms.values())
        obs = build_observation(q, state.hands, goals, collided, unstable, state.spine_top)
        return q, state, dist, collided, unstable, terms, reward, obs, margin, next_momentum

    def _ends(self, t: torch.Tensor, collided: torch.Tensor, unstable: torch.Tensor):
        """`terminated` and `truncated (N,)` after a step, from the counters `t (N,)` after it."""
        cfg = self.cfg
        terminated = (collided | unstable) if cfg.terminate_on_violation \
            else torch.zeros_like(collided)
        return terminated, (t >= cfg.episode_length) & ~terminated

    def step(self, action: torch.Tensor):
        """Advance all N environments by one control period.

        action (N, n) in [-1, 1]. Returns obs (N, n + 17), reward (N,), terminated (N,) bool
        (self-collision or instability), truncated (N,) bool (time limit) and info: reward
        terms, `dist (N, 2)`, `reached (N, 2)`, `collided`, `unstable`, `margin`, and with
        auto-reset `final_obs (N, n + 17)` (the pre-reset observation; valid where done),
        `episode_return`, `episode_length`.
        """
        cfg = self.cfg
        mz = self.momentum
        momentum = (mz.p1, mz.R1, mz.c1, mz.L1, mz.Pz1) if mz is not None else None
        action = action.to(self.dtype)
        if self._takes_package(self.q, action, self.goals):
            return self.advance(self._aot(self.q, action, self.goals, self.t,
                                          self.episode_return))
        q, state, dist, collided, unstable, terms, reward, obs, margin, next_momentum = \
            self._transition(self.q, action, self.goals, momentum)
        if mz is not None:
            mz.p1, mz.R1, mz.c1, mz.L1, mz.Pz1 = next_momentum
        t, ret, reached = self.t + 1, self.episode_return + reward, dist < cfg.tolerance
        return self.advance((q, state, dist, collided, unstable, terms, reward, obs, margin, t,
                             ret, reached, *self._ends(t, collided, unstable)))

    def advance(self, transition: tuple):
        """Take `transition`, a step computed from the current state, as this step: (q,
        state, dist, collided, unstable, terms, reward, obs, margin, t, episode_return,
        reached, terminated, truncated), what `step` computes (or a compiled step of
        kin_train.aot). Returns what `step` returns."""
        cfg = self.cfg
        (q, state, dist, collided, unstable, terms, reward, obs, margin, t, ret, reached,
         terminated, truncated) = transition
        self.q, self.state, self.t, self.episode_return = q, state, t, ret
        info = {**terms, "dist": dist, "reached": reached, "collided": collided,
                "unstable": unstable, "margin": margin}
        self.obs = obs
        if cfg.auto_reset:
            done = terminated | truncated
            info.update(final_obs=obs, episode_return=self.episode_return,
                        episode_length=self.t)
            self._steps_since_pool += 1
            if self._steps_since_pool >= cfg.pool_refresh_steps:
                self._refill_pool()
            self._draw(done)
        return self.obs, reward, terminated, truncated, info
