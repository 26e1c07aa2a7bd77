"""Gymnasium environments of the multi-goal reach task, registered on import (docs/gym.md).

    import gymnasium as gym
    import kin_train.gym_env  # registers the ids below

    env = gym.make("HumanoidMultiIK-v0", robot="poppy_humanoid", render_mode="rgb_array")
    obs, info = env.reset(seed=0)                  # or options={"q_start": ..., "goals": ...}
    envs = gym.make_vec("HumanoidMultiIK-v0", num_envs=16, autoreset_mode="NextStep")

Ids (`gym.make` gives `HumanoidMultiIKEnv`, one robot; `gym.make_vec` gives
`HumanoidMultiIKVectorEnv`, N robots stepped as one batch; `vectorization_mode="sync"` wraps
single envs in a `SyncVectorEnv` instead, with the same results):
- `HumanoidMultiIK-v0`: the flat observation of kin_train/observation.py (n + 17 values).
- `HumanoidMultiIKGoal-v0`: a goal-conditioned Dict observation (`observation`: joints, flags
  and spine point; `achieved_goal`: both hands; `desired_goal`: both goals) with
  `compute_reward`, for hindsight relabelling (Stable-Baselines3's HerReplayBuffer).

Both are numpy adapters over the torch-native `ReachEnv` (`auto_reset=False`): the same step,
reward (Eq. 8-9 with the derived kappa) and termination (instability or self-collision:
`terminated`; the episode length: `truncated`). Starts and goals are drawn per environment by
rejection sampling of valid configurations from that environment's own generator, seeded at
`reset(seed=...)` through Gymnasium's seeding, so a vector env reset with seeds `[s0, s1, ...]`
gives what single envs reset with `s0`, `s1`, ... give. No global random state is used.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from kin_train.env import EnvConfig, ReachEnv, reward_terms
from kin_train.model import KinematicModel
from kin_train.observation import build_observation, obs_dim, obs_slices
from kin_train.rollout import validate_inputs
from kin_train.sampling import uniform_configurations
from robot import DEFAULT_ROBOT, RobotModel, load_robot

ENV_ID = "HumanoidMultiIK-v0"
GOAL_ENV_ID = "HumanoidMultiIKGoal-v0"
#: EnvConfig fields the Gymnasium envs take as keyword arguments (reward, episode, limits).
ENV_KWARGS = ("episode_length", "alpha", "kappa", "lam", "beta", "tolerance", "min_margin",
              "terminate_on_violation")
#: Candidate configurations drawn per environment and round when sampling a start or goals.
DRAW_CANDIDATES = 16
_REWARD_TERMS = ("reach", "violation", "hand_bonus", "success")  # info's reward_* keys
RENDER_SIZE = (360, 360)  # px, width x height
_INFO_DTYPES = {"is_success": bool, "collided": bool, "unstable": bool, "margin": float,
                "dist": np.float64, "reward_reach": float, "reward_violation": float,
                "reward_hand_bonus": float, "reward_success": float}


def position_bound(robot: RobotModel) -> float:
    """Half-width (m) of the observation's position boxes around the world origin: no hand,
    spine point or accepted goal (`kin_train.rollout.validate_inputs`) gets further."""
    return 1.05 * max(robot.hand_reach, robot.origin_reach(robot.spine)) + 0.01


def observation_space(robot: RobotModel) -> gym.spaces.Box:
    """The flat observation's Box (float32): joints within their limits, positions within
    `position_bound`, flags in [0, 1]."""
    s = obs_slices(robot.n)
    low = np.zeros(obs_dim(robot.n), dtype=np.float32)
    high = np.ones(obs_dim(robot.n), dtype=np.float32)
    low[s["q"]], high[s["q"]] = robot.lower, robot.upper
    b = position_bound(robot)
    for key in ("hand_left", "hand_right", "goal_left", "goal_right", "spine_top"):
        low[s[key]], high[s[key]] = -b, b
    return gym.spaces.Box(low, high, dtype=np.float32)


def _goal_parts(n: int) -> dict[str, np.ndarray]:
    """Indices into the flat observation of the Dict observation's three parts."""
    s = obs_slices(n)
    keep = [s["q"], s["collided"], s["unstable"], s["spine_top"]]
    return {"observation": np.concatenate([np.arange(x.start, x.stop) for x in keep]),
            "achieved_goal": np.arange(s["hand_left"].start, s["hand_right"].stop),
            "desired_goal": np.arange(s["goal_left"].start, s["goal_right"].stop)}


def goal_observation_space(robot: RobotModel) -> gym.spaces.Dict:
    flat = observation_space(robot)
    return gym.spaces.Dict({k: gym.spaces.Box(flat.low[i], flat.high[i], dtype=np.float32)
                            for k, i in _goal_parts(robot.n).items()})


def _env_config(config: EnvConfig | None, kwargs: dict[str, Any]) -> EnvConfig:
    unknown = sorted(set(kwargs) - set(ENV_KWARGS))
    if unknown:
        raise TypeError(f"HumanoidMultiIK: unknown keyword argument(s) {unknown}; the env takes "
                        f"robot, render_mode, dtype, config and {list(ENV_KWARGS)}")
    base = (config or EnvConfig()).__dict__
    return EnvConfig(**{**base, **kwargs})


def _autoreset_mode(mode: AutoresetMode | str) -> AutoresetMode:
    if isinstance(mode, AutoresetMode):
        return mode
    key = str(mode).lower().replace("_", "")
    for m in AutoresetMode:
        if key in (m.value.lower(), m.name.lower().replace("_", "")):
            return m
    raise ValueError(f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, "
                     f"got {mode!r}")


class _Batch:
    """N robots over one `ReachEnv` without auto-reset, numpy in and out: per-environment
    generators for the draws, resets of chosen rows, the episode's violation memory."""

    def __init__(self, num_envs: int, robot: RobotModel | str, cfg: EnvConfig, dtype):
        if num_envs < 1:
            raise ValueError(f"num_envs must be at least 1, got {num_envs}")
        self.robot = load_robot(robot)
        dtype = getattr(torch, dtype) if isinstance(dtype, str) else dtype
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be float32 or float64, got {dtype}")
        self.model = KinematicModel(self.robot, dtype=dtype)
        # pool_size 1: ReachEnv's own reset pool is not used (starts come from `_draw`)
        self.cfg = EnvConfig(**{**cfg.__dict__, "num_envs": num_envs, "auto_reset": False,
                                "pool_size": 1})
        self.env = ReachEnv(self.cfg, torch.Generator().manual_seed(0), model=self.model)
        self.n, self.num_envs = self.robot.n, num_envs
        self.generators = [torch.Generator() for _ in range(num_envs)]
        self.np_random: list[np.random.Generator | None] = [None] * num_envs
        self.violated = np.zeros(num_envs, dtype=bool)

    def seed(self, i: int, seed: int | None) -> None:
        """Seed environment i as Gymnasium seeds an env (`seeding.np_random`); its torch
        generator is seeded from that stream."""
        self.np_random[i], _ = seeding.np_random(seed)
        self.generators[i].manual_seed(int(self.np_random[i].integers(2**62)))

    def _draw(self, rows: list[int]):
        """A valid start and an independent valid goal pair for each of `rows`, each from its
        own generator: the first valid one of its candidates (rejection sampling)."""
        K = DRAW_CANDIDATES
        start: dict[int, tuple] = {}
        goal: dict[int, torch.Tensor] = {}
        pending = list(rows)
        for _ in range(1000):
            if not pending:
                break
            cand = torch.stack([uniform_configurations(self.model, 2 * K, self.generators[i])
                                for i in pending])
            halves = [(i not in start, i not in goal) for i in pending]
            for i, (s, g) in zip(pending, self._first_valid(cand, halves), strict=True):
                if s is not None:
                    start[i] = s
                if g is not None:
                    goal[i] = g[1]
            pending = [i for i in pending if i not in start or i not in goal]
        else:
            raise RuntimeError("HumanoidMultiIK: could not sample a valid configuration in "
                               f"1000 rounds: is min_margin={self.cfg.min_margin} m too large?")
        return ([start[i][0] for i in rows], [start[i][1] for i in rows],
                [start[i][2] for i in rows], [goal[i] for i in rows])

    def _first_valid(self, cand: torch.Tensor, halves: list[tuple[bool, bool]]) -> list[tuple]:
        """For each row of `cand (R, 2K, n)`, the first valid configuration of its first K
        and of its last K candidates where `halves` asks for them: `(q (n,), hands (2, 3),
        spine (3,))` or None. One environment with a compiled step (kin_train.aot) judges its
        candidates one at a time and stops at the first valid one (the same choice, a tenth
        of the time of one eager call); otherwise all rows are judged as one batch."""
        R, K2, n = cand.shape
        K = K2 // 2
        if R == 1 and self.env.has_compiled_step:
            def first(j: int, lo: int) -> tuple | None:
                for k in range(lo, lo + K):
                    s = self.env.model_state(cand[j, k:k + 1])
                    if bool(s.valid(self.cfg.min_margin)):
                        return cand[j, k], s.hands[0], s.spine_top[0]
                return None
        else:
            with torch.no_grad():
                s = self.model.eager(cand.reshape(-1, n))
            ok = s.valid(self.cfg.min_margin).reshape(R, K2)
            hands, spine = s.hands.reshape(R, K2, 2, 3), s.spine_top.reshape(R, K2, 3)

            def first(j: int, lo: int) -> tuple | None:
                hit = ok[j, lo:lo + K].nonzero()
                if not hit.numel():
                    return None
                k = lo + int(hit[0, 0])
                return cand[j, k], hands[j, k], spine[j, k]
        return [tuple(first(j, lo) if w else None for w, lo in zip(wanted, (0, K), strict=True))
                for j, wanted in enumerate(halves)]

    def check_options(self, options: dict | None, rows: int) -> tuple:
        """`q_start (rows, n)` and `goals (rows, 2, 3)` from reset options (either may be
        None), validated; the starts must be stable and collision-free."""
        options = dict(options or {})
        options.pop("reset_mask", None)
        unknown = sorted(set(options) - {"q_start", "goals"})
        if unknown:
            raise ValueError(f"reset options: unknown key(s) {unknown}; the options are "
                             "'q_start' (joint angles, rad) and 'goals' (both hands' goals, m)"
                             + (" and 'reset_mask' (vector env)" if rows > 1 else ""))
        q, g = options.get("q_start"), options.get("goals")
        if q is None and g is None:
            return None, None, None
        lead = (rows,) if rows > 1 else ()
        checked = []
        for name, x, shape in (("q_start", q, (self.n,)), ("goals", g, (2, 3))):
            if x is None:
                checked.append(None)
                continue
            x = np.asarray(x)
            if x.dtype == object or not np.issubdtype(x.dtype, np.number) \
                    or x.shape != lead + shape:
                raise ValueError(f"reset options: {name} must be a numeric array of shape "
                                 f"{lead + shape}, got {x.shape} {x.dtype}")
            checked.append(x.astype(np.float64).reshape((rows,) + shape))
        q, g = checked
        q_t, g_t = validate_inputs(q if q is not None else np.tile(self.robot.lower, (rows, 1)),
                                   g if g is not None else np.zeros((rows, 2, 3)),
                                   "reset options", self.robot)
        state = None
        if q is not None:
            with torch.no_grad():
                state = self.model.eager(q_t.to(self.model.dtype))
            bad = ~state.valid(self.cfg.min_margin)
            if bad.any():
                r = int(bad.nonzero()[0, 0])
                raise ValueError(
                    f"reset options: q_start{f' row {r}' if rows > 1 else ''} is not a valid "
                    f"start (ZMP margin {1000 * float(state.margin[r]):.1f} mm, at least "
                    f"{1000 * self.cfg.min_margin:.0f} mm needed; self-collision "
                    f"{bool(state.collided[r])}): starts must be stable and collision-free")
        return (q_t.to(self.model.dtype) if q is not None else None,
                g_t.to(self.model.dtype) if g is not None else None, state)

    def reset_rows(self, rows: list[int], q=None, goals=None, state=None) -> None:
        """Start new episodes in `rows`: at `q (R, n)` and `goals (R, 2, 3)` where given (with
        `state`, the model at `q`), else drawn."""
        if not rows:
            return
        e = self.env
        q_d, hands_d, spine_d, goals_d = self._draw(rows) if (q is None or goals is None) \
            else (None,) * 4
        if q is None:
            q, hands, spine = torch.stack(q_d), torch.stack(hands_d), torch.stack(spine_d)
        else:
            hands, spine = state.hands, state.spine_top
        goals = torch.stack(goals_d) if goals is None else goals
        idx = torch.as_tensor(rows)
        zero = torch.zeros(len(rows), dtype=e.dtype)
        e.q = e.q.index_copy(0, idx, q)
        e.goals = e.goals.index_copy(0, idx, goals)
        e.obs = e.obs.index_copy(0, idx, build_observation(q, hands, goals, zero, zero, spine))
        e.t = e.t.index_fill(0, idx, 0)
        e.episode_return = e.episode_return.index_fill(0, idx, 0.0)
        self.violated[rows] = False

    def observations(self) -> np.ndarray:
        return self.env.obs.numpy().astype(np.float32)

    def step(self, actions: np.ndarray):
        """One step of all N: obs (N, n + 17) float32, reward (N,) float64, terminated,
        truncated (N,) bool and the per-environment info arrays (`_INFO_DTYPES`)."""
        with torch.no_grad():
            obs, reward, term, trunc, info = self.env.step(torch.from_numpy(actions))
        # numpy from here: at one environment each torch operation costs more than the
        # arithmetic it does
        collided, unstable = info["collided"].numpy(), info["unstable"].numpy()
        self.violated |= collided | unstable
        reached = info["reached"].numpy()
        infos = {"is_success": reached[:, 0] & reached[:, 1] & ~self.violated,
                 "dist": info["dist"].numpy().astype(np.float64),
                 "collided": collided.copy(), "unstable": unstable.copy(),
                 "margin": info["margin"].numpy().astype(np.float64)}
        for k in _REWARD_TERMS:
            infos[f"reward_{k}"] = info[k].numpy().astype(np.float64)
        return (obs.numpy().astype(np.float32), reward.numpy().astype(np.float64),
                term.numpy().copy(), trunc.numpy().copy(), infos)

    def check_actions(self, actions, shape: tuple[int, ...]) -> np.ndarray:
        a = np.asarray(actions)
        if a.dtype.kind not in "iufc":  # numbers only: no objects, strings or bools
            raise ValueError(f"action must be a numeric array of shape {shape}, got dtype "
                             f"{a.dtype}")
        if a.shape != shape:
            raise ValueError(f"action must have shape {shape} (joint velocities in [-1, 1] "
                             f"for {self.robot.name}'s {self.n} joints), got {a.shape}")
        if not np.isfinite(a.sum()) and not np.isfinite(a).all():  # the sum is the fast test
            where = np.argwhere(~np.isfinite(a))[0].tolist()
            raise ValueError(f"action has NaN or inf (first at index {where}): actions are "
                             "joint velocities in [-1, 1]")
        return a.astype(np.float64 if self.model.dtype == torch.float64 else np.float32)

    def compute_reward(self, achieved: np.ndarray, desired: np.ndarray, violation: np.ndarray):
        """Eq. 8-9 (float64) for hands `achieved (B, 6)`, goals `desired (B, 6)`."""
        a = torch.as_tensor(np.asarray(achieved, dtype=np.float64)).reshape(-1, 2, 3)
        d = torch.as_tensor(np.asarray(desired, dtype=np.float64)).reshape(-1, 2, 3)
        v = torch.as_tensor(np.asarray(violation, dtype=bool)).reshape(-1)
        terms = reward_terms((a - d).norm(dim=-1), v, self.cfg, self.env.kappa)
        return sum(terms.values()).numpy()


class _Renderer:
    """The robot at q with its hands (dots) and goals (stars, left red, right blue), drawn
    with robot.render's matplotlib geometry on an Agg canvas, as an RGB array."""

    def __init__(self, robot: RobotModel):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        self.robot = robot
        w, h = RENDER_SIZE
        self.fig = Figure(figsize=(w / 80, h / 80), dpi=80)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_axes((0, 0, 1, 1), projection="3d")
        poses = robot.link_poses(None)
        pts = np.concatenate([(poses[k][:3, :3] @ b.corners().T).T + poses[k][:3, 3]
                              for k, b in robot.boxes.items()])
        self.height = float(pts[:, 2].max()) * 1.05
        self.half = 0.5 * max(float(np.ptp(pts[:, 0])), float(np.ptp(pts[:, 1])),
                              0.6 * self.height)

    def frame(self, q: np.ndarray, hands: np.ndarray, goals: np.ndarray) -> np.ndarray:
        from robot.render import draw_robot

        ax = self.ax
        ax.cla()
        draw_robot(ax, self.robot, np.asarray(q, dtype=float), alpha=1.0)
        for i, color in enumerate(("tab:red", "tab:blue")):
            ax.scatter(*goals[i], color=color, marker="*", s=120, depthshade=False)
            ax.scatter(*hands[i], color=color, marker="o", s=25, depthshade=False)
            ax.plot(*np.stack([hands[i], goals[i]]).T, color=color, linewidth=0.8, linestyle="--")
        ax.set_xlim(-self.half, self.half)
        ax.set_ylim(-self.half, self.half)
        ax.set_zlim(0.0, self.height)
        ax.set_box_aspect((2 * self.half, 2 * self.half, self.height))
        ax.view_init(elev=15, azim=-60)
        ax.set_axis_off()
        self.canvas.draw()
        return np.asarray(self.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        self.fig.clear()


class _Common:
    """Construction, spaces, observation format and rendering shared by both envs."""

    GOAL_DICT = False  # the goal-conditioned Dict observation

    def _setup(self, num_envs, robot, render_mode, dtype, config, kwargs):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self._batch = _Batch(num_envs, robot, _env_config(config, kwargs), dtype)
        self.robot = self._batch.robot
        self.config = self._batch.cfg
        self.kappa = self._batch.env.kappa
        self.goal_dict = self.GOAL_DICT
        self._parts = _goal_parts(self.robot.n)
        self._renderer: _Renderer | None = None
        self._metadata = {"render_modes": ["rgb_array"],
                          "render_fps": round(1.0 / self.robot.control_dt)}
        space = goal_observation_space(self.robot) if self.goal_dict else \
            observation_space(self.robot)
        return space, gym.spaces.Box(-1.0, 1.0, (self.robot.n,), dtype=np.float32)

    def _format(self, flat: np.ndarray):
        """The observation(s) `flat (..., n + 17)` as the env's observation space has them."""
        if not self.goal_dict:
            return flat
        return {k: flat[..., i].copy() for k, i in self._parts.items()}

    def _frame(self, i: int) -> np.ndarray:
        if self._renderer is None:
            self._renderer = _Renderer(self.robot)
        e = self._batch.env
        s = obs_slices(self.robot.n)
        obs = e.obs[i].numpy()
        hands = np.stack([obs[s["hand_left"]], obs[s["hand_right"]]])
        return self._renderer.frame(e.q[i].numpy(), hands, e.goals[i].numpy())

    def _compute_reward(self, achieved_goal, desired_goal, info):
        """Eq. 8-9 for achieved hands `(..., 6)` and goals `(..., 6)`; the violation (instability
        or self-collision) is the step's, from `info` (a dict, or a sequence of them)."""
        achieved = np.asarray(achieved_goal)
        lead = achieved.shape[:-1]
        count = int(np.prod(lead))  # 1 for a single goal
        infos = [info] if isinstance(info, dict) else list(np.asarray(info, dtype=object).flat)
        if not all("collided" in i and "unstable" in i for i in infos):
            raise ValueError("compute_reward needs the step's info (its 'collided' and "
                             "'unstable' flags); with SB3's HerReplayBuffer pass "
                             "replay_buffer_kwargs=dict(copy_info_dict=True)")
        violation = np.array([bool(i["collided"]) or bool(i["unstable"]) for i in infos])
        if violation.size == 1:
            violation = np.repeat(violation, count)
        if violation.size != count:
            raise ValueError(f"compute_reward: {violation.size} infos for {count} goals")
        r = self._batch.compute_reward(achieved, desired_goal, violation)
        return r.reshape(lead) if lead else float(r[0])


_METADATA = {"render_modes": ["rgb_array"], "render_fps": 20}


class HumanoidMultiIKEnv(_Common, gym.Env):
    """One standing robot reaching two goals with both hands (paper §3.2), a `gymnasium.Env`.

    Keyword arguments: `robot` (a name in robot/configs/ or a config path; default
    humanoid27), `render_mode` (None or 'rgb_array'), `dtype` ('float32' or 'float64' for
    the kinematic model),
    `config` (an EnvConfig) and the EnvConfig fields of `ENV_KWARGS` (episode_length, alpha,
    kappa, lam, beta, tolerance, min_margin, terminate_on_violation).

    Observation: float32 Box (n + 17, kin_train/observation.py). Action: float32
    Box [-1, 1]^n, joint velocities as fractions of their limits (values outside are clipped;
    NaN, inf or a wrong shape raise ValueError). Reward: Eq. 8-9 with `env.kappa` (info's
    `reward_*` terms). `terminated`: unstable or in self-collision; `truncated`: the episode
    length. info: `is_success` (both hands within tolerance and no violation in the
    episode), `dist (2,)` (m), `collided`, `unstable`, `margin` (ZMP margin, m) and the
    reward terms. `reset(seed=..., options={"q_start": (n,), "goals": (2, 3)})`: fixed start
    and/or goals (checked: shapes, finite, joint limits, goals within reach, the start stable
    and collision-free).
    """

    metadata = _METADATA

    def __init__(self, robot: RobotModel | str = DEFAULT_ROBOT, render_mode: str | None = None,
                 dtype: str | torch.dtype = "float32", config: EnvConfig | None = None,
                 **kwargs: Any):
        self.observation_space, self.action_space = self._setup(
            1, robot, render_mode, dtype, config, kwargs)
        self.metadata = self._metadata
        self._done = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        q, goals, state = self._batch.check_options(options, 1)
        if seed is not None or self._batch.np_random[0] is None:
            self._batch.np_random[0] = self.np_random
            self._batch.generators[0].manual_seed(int(self.np_random.integers(2**62)))
        self._batch.reset_rows([0], q, goals, state)
        self._done = False
        return self._format(self._batch.observations()[0]), {}

    def step(self, action):
        if self._done:
            raise RuntimeError("HumanoidMultiIK: the episode has ended (or never started): "
                               "call reset() before step()")
        a = self._batch.check_actions(action, (self.robot.n,))
        obs, reward, term, trunc, infos = self._batch.step(a[None])
        info = {k: (infos[k][0].copy() if k == "dist" else _INFO_DTYPES[k](infos[k][0]))
                for k in _INFO_DTYPES}
        self._done = bool(term[0] or trunc[0])
        obs = self._format(obs[0])
        r = float(reward[0])
        if self.goal_dict:  # the reward of the observed hands and goals, as HER recomputes it
            r = self._compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        return obs, r, bool(term[0]), bool(trunc[0]), info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("HumanoidMultiIK: render() without render_mode='rgb_array'")
            return None
        return self._frame(0)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class HumanoidMultiIKGoalEnv(HumanoidMultiIKEnv):
    """`HumanoidMultiIKEnv` with a goal-conditioned Dict observation: `observation` (joints,
    collision and stability flags, spine point: n + 5), `achieved_goal` (both hands: 6) and
    `desired_goal` (both goals: 6), and `compute_reward(achieved_goal, desired_goal, info)`
    (vectorised over leading dimensions; the violation is the step's, from info). The step's
    reward is `compute_reward` of the observation it returns, so hindsight relabelling
    recomputes it exactly. The violation is not a function of the goals: compute_reward reads
    it from info (SB3's HerReplayBuffer: `copy_info_dict=True`)."""

    GOAL_DICT = True

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Eq. 8-9 for achieved hands and desired goals `(..., 6)` (goal-conditioned API)."""
        return self._compute_reward(achieved_goal, desired_goal, info)


class HumanoidMultiIKVectorEnv(_Common, gym.vector.VectorEnv):
    """`num_envs` robots stepped as one batch, a `gymnasium.vector.VectorEnv` (Gymnasium 1.x).

    Keyword arguments: those of `HumanoidMultiIKEnv` and `autoreset_mode` (an AutoresetMode or
    its name: 'NextStep' (default, Gymnasium's; what the observation wrappers need),
    'SameStep' (`final_obs`/`final_info` with their `_key` masks, as SyncVectorEnv gives) or
    'Disabled' (reset finished envs with `reset(options={"reset_mask": mask})`)).
    `reset(seed=int | list | None, options=...)`: an int s seeds env i with s + i; options
    `q_start (N, n)`, `goals (N, 2, 3)`, `reset_mask (N,)`. info arrays carry `_key` masks.
    Actions (N, n); NaN, inf or a wrong shape raise ValueError.
    """

    metadata = {**_METADATA, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 16, robot: RobotModel | str = DEFAULT_ROBOT,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 render_mode: str | None = None, dtype: str | torch.dtype = "float32",
                 config: EnvConfig | None = None, **kwargs: Any):
        self.single_observation_space, self.single_action_space = self._setup(
            num_envs, robot, render_mode, dtype, config, kwargs)
        self.num_envs = num_envs
        self.autoreset_mode = _autoreset_mode(autoreset_mode)
        self.metadata = {**self._metadata, "autoreset_mode": self.autoreset_mode}
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._done = np.ones(num_envs, dtype=bool)
        self._started = False

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        n = self.num_envs
        if seed is None:
            seeds = [None] * n
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + i for i in range(n)]
        else:
            seeds = list(seed) if isinstance(seed, (list, tuple, np.ndarray)) else []
            if len(seeds) != n or not all(s is None or isinstance(s, (int, np.integer))
                                          for s in seeds):
                raise ValueError(f"reset: seed must be an int, None or a list of {n} ints or "
                                 f"Nones, got {seed!r}")
        mask = np.ones(n, dtype=bool)
        if options is not None and "reset_mask" in options:
            mask = options["reset_mask"]
            if not isinstance(mask, np.ndarray) or mask.dtype != np.bool_ or mask.shape != (n,) \
                    or not mask.any():
                raise ValueError(f"reset options: reset_mask must be a numpy bool array of shape "
                                 f"({n},) with at least one True, got {mask!r}")
        q, goals, state = self._batch.check_options(options, n)
        rows = [int(i) for i in np.flatnonzero(mask)]
        for i in rows:
            if seeds[i] is not None or self._batch.np_random[i] is None:
                self._batch.seed(i, seeds[i])
        if q is not None:
            q, state = q[rows], state.take(torch.as_tensor(rows))
        self._batch.reset_rows(rows, q, goals[rows] if goals is not None else None, state)
        self._done[rows] = False
        self._started = True
        return self._format(self._batch.observations()), {}

    def step(self, actions):
        if not self._started:
            raise RuntimeError("HumanoidMultiIK: call reset() before step()")
        n = self.num_envs
        a = self._batch.check_actions(actions, (n, self.robot.n))
        mode = self.autoreset_mode
        if mode == AutoresetMode.DISABLED and self._done.any():
            raise RuntimeError(
                f"HumanoidMultiIK: envs {np.flatnonzero(self._done).tolist()} have finished "
                "(autoreset_mode Disabled): reset them with reset(options={'reset_mask': mask})")
        restart = self._done.copy() if mode == AutoresetMode.NEXT_STEP else np.zeros(n, bool)
        obs, reward, term, trunc, step_info = self._batch.step(a)
        if self.goal_dict:  # the reward of the observed hands and goals, as HER recomputes it
            s = self._parts
            reward = self._batch.compute_reward(obs[:, s["achieved_goal"]],
                                                obs[:, s["desired_goal"]],
                                                step_info["collided"] | step_info["unstable"])
        stepped = ~restart
        infos: dict[str, Any] = {}
        if mode == AutoresetMode.SAME_STEP:
            done = term | trunc
            if done.any():
                final_obs = np.full(n, None, dtype=object)
                for i in np.flatnonzero(done):
                    final_obs[i] = self._format(obs[i].copy())
                infos.update(final_obs=final_obs, _final_obs=done.copy(),
                             final_info=_masked(step_info, done), _final_info=done.copy())
                restart, stepped = done, ~done
        if restart.any():
            rows = [int(i) for i in np.flatnonzero(restart)]
            self._batch.reset_rows(rows)
            obs[rows] = self._batch.observations()[rows]
            if mode == AutoresetMode.NEXT_STEP:
                reward[rows], term[rows], trunc[rows] = 0.0, False, False
        infos.update(_masked(step_info, stepped))
        self._done = (term | trunc) if mode != AutoresetMode.SAME_STEP else np.zeros(n, bool)
        return self._format(obs), reward, term, trunc, infos

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("HumanoidMultiIK: render() without render_mode='rgb_array'")
            return None
        return tuple(self._frame(i) for i in range(self.num_envs))

    def close_extras(self, **kwargs: Any) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


class HumanoidMultiIKGoalVectorEnv(HumanoidMultiIKVectorEnv):
    """`HumanoidMultiIKVectorEnv` with the Dict observation of `HumanoidMultiIKGoalEnv`."""

    GOAL_DICT = True

    def compute_reward(self, achieved_goal, desired_goal, info):
        """Eq. 8-9 for achieved hands and desired goals `(..., 6)` (goal-conditioned API)."""
        return self._compute_reward(achieved_goal, desired_goal, info)


def _masked(arrays: dict[str, np.ndarray], mask: np.ndarray) -> dict[str, np.ndarray]:
    """Info arrays with `_key` masks as SyncVectorEnv builds them: values where `mask`, zero
    elsewhere; no key at all when no environment has it."""
    if not mask.any():
        return {}
    out: dict[str, np.ndarray] = {}
    for k, v in arrays.items():
        m = mask.reshape((-1,) + (1,) * (v.ndim - 1))
        out[k] = np.where(m, v, np.zeros_like(v)).astype(_INFO_DTYPES[k])
        out[f"_{k}"] = mask.copy()
    return out


#: The former name of the vector env.
ReachVectorEnv = HumanoidMultiIKVectorEnv


def register() -> None:
    """Register the ids with Gymnasium (done on import of this module)."""
    for env_id, name in ((ENV_ID, "HumanoidMultiIK"), (GOAL_ENV_ID, "HumanoidMultiIKGoal")):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=f"{__name__}:{name}Env",
                         vector_entry_point=f"{__name__}:{name}VectorEnv")


register()
