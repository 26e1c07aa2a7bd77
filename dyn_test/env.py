"""The dm-control environment of the reach task under full rigid-body dynamics.

Flavour: `dm_control.rl.control.Environment` with a `base.Task` (the control-suite idiom), not
composer. The scene is one fixed MjModel built by `dyn_test.scene` (MjSpec, not an mjcf entity
tree), there is no scene composition or observable buffering to gain from composer, and the
control-suite loop is the thinner one. What composer would add, per-substep hooks, we get from
`HumanoidPhysics.step`, which runs the physics substeps one at a time and hands each to a
`SubstepMonitor`: contact events that last less than a control period (a forearm knocking
the torso) are not missed, and the centre of pressure is averaged over the period.

One control step (the robot's control period, e.g. 25 physics steps of 2 ms):
  1. `ReachTask.before_step`, the velocity-level controller: the policy's action (n,) in
     [-1, 1] times each joint's velocity limit is the commanded joint velocity v; the target
     is integrated as in the kinematic env, q_target += v * dt clipped to the joint limits
     (`ReachTask.integrate`, tested equal to `kin_train.env.ReachEnv.integrate`). Optionally
     (`DynConfig.accel_limit`, off by default) v may change by at most a_max * dt per period,
     and a ZMP governor (`DynConfig.zmp_governor`, off by default; `dyn_test.governor`) may
     then shorten the period's step where its momentum ZMP would come too close to the edge
     (so with both, v can change by more than a_max * dt where the governor acts).
  2. `HumanoidPhysics.step`: 25 mj_steps. Before each, `ReachTask._substep_control` writes the
     upper-body servo commands: the target moving at v through the period (it reaches q_target
     at the period's end), plus velocity and gravity feedforward offsets (see `DynConfig`);
     legs and head keep their standing-pose targets throughout. After each, the
     `SubstepMonitor` reads the contacts. Then mj_forward, so that every derived quantity
     belongs to the final state. MuJoCo warnings (a diverging simulation) raise dm_control's
     PhysicsError, which the episode runner turns into a failed episode.
  3. `ReachTask.get_observation`: the policy's observation (n + 17), laid out by
     `kin_train.api.build_observation` (the same code path as the kinematic env) from
     MuJoCo state: measured joint angles, hand and spine-top sites, the goals, the collision
     flag (a checked-pair self-contact during the period) and the stability flag (the period's
     mean CoP closer than EnvConfig().min_margin to the support polygon's edge, or outside).

Before an episode the robot is put at its start configuration (base at the standing pose) and
settles for `DynConfig.settle_time` with gravity ramped in; step 0 of an episode is that
settled state.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from dm_control import mujoco as dm_mujoco
from dm_control.mujoco import wrapper
from dm_control.rl import control
from dm_control.suite import base
from dm_env import specs

from dyn_test.contacts import (
    ContactSets,
    classify_contacts,
    cop_margin,
    foot_forces,
    support_polygon,
)
from dyn_test.governor import GovernorConfig, ZMPGovernor
from dyn_test.scene import Scene, SceneConfig, SceneIndex, UncheckedOverlaps, set_standing
from kin_train.api import EnvConfig, build_observation, resolve_kappa, reward_terms
from robot import RobotModel


@dataclass(frozen=True)
class DynConfig:
    """Settings of the dynamic reach environment and of what counts as a fall."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    """Physics, actuators and contacts."""
    episode_length: int = EnvConfig().episode_length
    """Control steps per episode (the kinematic env's, 150)."""
    settle_time: float = 1.0
    """Seconds the robot holds its start configuration before the episode starts. Gravity is
    ramped from 0 to g over the first `gravity_ramp` of them so that the servos take up the
    load quasi-statically (a robot dropped into a leaning pose under full gravity rocks)."""
    gravity_ramp: float = 0.6
    """Seconds of the gravity ramp within the settle time."""
    gravity_feedforward: bool = True
    """Add the upper-body joints' gravity and Coriolis torques (MuJoCo's qfrc_bias of those
    dofs: the load of the subtree beyond each joint, independent of the contacts) to their
    servo command, as a model-based servo controller does; without it the torso and arms sag
    by torque / kp, which moves the CoM by millimetres, next to a 1 cm stability margin.
    Legs and head stay pure position servos."""
    velocity_feedforward: bool = True
    """Servo law tau = kp (q_target - q) + kv (v - qdot) (True), i.e. the commanded velocity is
    fed forward, instead of MuJoCo's plain position servo kp (q_target - q) - kv qdot, whose
    damping lags and pushes back on the stance at every velocity command. Implemented by
    offsetting the position actuator's control by (kv / kp) v."""
    min_margin: float = EnvConfig().min_margin
    """CoP margin (m) below which a step counts as unstable (the kinematic env's)."""
    tolerance: float = EnvConfig().tolerance
    """Reach tolerance (m) of success (the kinematic env's)."""
    fall_height: float = 0.8
    """A fall: the base lower than this fraction of its standing height."""
    fall_tilt: float = 0.35
    """A fall: the pelvis z axis tilted from vertical by more than this (rad)."""
    start_noise: float = 0.0
    """Uniform perturbation (rad) of the upper-body start angles, drawn from the task's seeded
    generator (0: the start configuration exactly)."""
    accel_limit: float | None = None
    """Profile acceleration of the velocity-level controller, rad/s^2 (None: none, the
    kinematic contract q_target += v * dt exactly). With a limit the applied joint velocity
    follows the commanded one at most this fast, like a servo's acceleration profile; the
    policy closes the loop on the measured state either way."""
    start_ramp: int = 0
    """Soft start of the velocity-level controller: over the first `start_ramp` control
    periods of an episode the commanded velocity is scaled by k / start_ramp (k = 1, 2, ...),
    so the robot does not jump from rest to the policy's velocity in one period (0 = off)."""
    ramp_targets: bool = True
    """Move the servo targets at the commanded velocity within each control period (True), or
    jump them to q_target at the period's start (False)."""
    zmp_governor: GovernorConfig | None = None
    """The controller's ZMP governor (`dyn_test.governor`): each period's commanded step is
    shortened where its momentum ZMP would keep less than min_margin + buffer (None = off)."""
    governor_compile: bool = False
    """torch.compile the governor's model call (pays off over many episodes)."""
    terminate_on_fall: bool = True
    """End the episode at a fall (nothing is gained by simulating the robot on the floor)."""

    def __post_init__(self) -> None:
        bad = {k: v for k, v in dict(
            episode_length=self.episode_length >= 1, settle_time=self.settle_time >= 0,
            gravity_ramp=0 <= self.gravity_ramp <= self.settle_time,
            tolerance=self.tolerance > 0, fall_height=self.fall_height > 0,
            fall_tilt=self.fall_tilt > 0, start_noise=self.start_noise >= 0,
            accel_limit=self.accel_limit is None or self.accel_limit > 0,
            start_ramp=self.start_ramp >= 0).items() if not v}
        if bad:
            raise ValueError("DynConfig: invalid " + ", ".join(
                f"{k}={getattr(self, k)!r}" for k in bad))


class SubstepMonitor:
    """Accumulates contact-derived quantities over the physics substeps of a control period."""

    def __init__(self, model: mujoco.MjModel, idx: SceneIndex, sets: ContactSets):
        self.model, self.idx, self.sets = model, idx, sets
        self.reset()

    def reset(self) -> None:
        self.substeps = 0
        self.normal = 0.0  # sum over substeps of the feet's normal force
        self.moment = np.zeros(2)
        self.collided = False
        self.depth = 0.0
        self.pairs: set[tuple[int, int]] = set()
        self.non_sole_floor = 0

    def __call__(self, data: mujoco.MjData) -> None:
        ff = foot_forces(self.model, data, self.idx, self.sets.foot)
        self.normal += ff.normal
        self.moment += ff.moment_xy
        cs = classify_contacts(data, self.sets)
        if cs.collided:
            self.collided = True
            self.depth = max(self.depth, cs.checked_depth)
            self.pairs.update(cs.checked_pairs)
        self.non_sole_floor += cs.non_sole_floor
        self.substeps += 1

    @property
    def cop(self) -> np.ndarray:
        """(2,) force-weighted mean CoP over the period; NaN when the feet carried no load."""
        return self.moment / self.normal if self.normal > 1e-9 else np.full(2, np.nan)


class HumanoidPhysics(dm_mujoco.Physics):
    """dm_control Physics whose `step` runs the substeps one by one through a monitor."""

    monitor: SubstepMonitor | None = None
    #: Called before each substep as `controller(data, k, nstep)` (k = 0 .. nstep-1).
    controller: Callable[[mujoco.MjData, int, int], None] | None = None

    def step(self, nstep: int = 1) -> None:
        m, d = self.model.ptr, self.data.ptr
        with self.check_invalid_state():
            if self.monitor is not None:
                self.monitor.reset()
            for k in range(nstep):
                if self.controller is not None:
                    self.controller(d, k, nstep)
                mujoco.mj_step(m, d)
                if self.monitor is not None:
                    self.monitor(d)
            mujoco.mj_forward(m, d)

    #: Physics steps per control period and the robot's scene (set by `make_physics`).
    period: int = 1
    scene: Scene | None = None

    def settle(self, seconds: float, gravity_ramp: float = 0.0) -> None:
        """Step with the current controls for `seconds`, gravity rising linearly from zero over
        the first `gravity_ramp` seconds (monitor records the last period)."""
        m = self.model.ptr
        g = m.opt.gravity.copy()
        dt = m.opt.timestep
        n_ramp = int(round(gravity_ramp / dt))
        try:
            for k in range(n_ramp):
                m.opt.gravity[:] = g * (k + 1) / n_ramp
                if self.controller is not None:
                    self.controller(self.data.ptr, 0, 1)
                mujoco.mj_step(m, self.data.ptr)
        finally:
            m.opt.gravity[:] = g
        n = int(round(seconds / dt)) - n_ramp
        period = self.period
        while n > 0:
            self.step(min(period, n))
            n -= period
        if n_ramp and int(round(seconds / dt)) <= n_ramp:
            self.step(1)


@dataclass
class StepRecord:
    """What one control step looked like (the end of the period, or over it)."""

    q: np.ndarray  # (n,) measured angles of the controlled joints
    q_target: np.ndarray  # (n,) commanded targets
    hands: np.ndarray  # (2, 3) hand sites
    spine_top: np.ndarray  # (3,)
    cop: np.ndarray  # (2,) period-mean CoP, NaN without load
    cop_margin: float  # m, + inside; -inf without load
    collided: bool  # a checked-pair self-contact during the period
    collision_depth: float  # m, deepest such penetration
    collision_pairs: list[tuple[str, str]]
    non_sole_floor: int  # substep-contacts of non-foot robot geoms with the floor
    unchecked_overlap: float  # m, deepest overlap of an unchecked pair's meshes (not judged)
    unchecked_pairs: list[tuple[str, str]]  # those pairs (dyn_test.scene.UncheckedOverlaps)
    base_height: float  # m, base origin
    base_tilt: float  # rad, base's world-up axis from vertical
    slip: np.ndarray  # (2,) horizontal displacement of each sole since the episode start, m
    normal_force: float  # N, mean total normal force on the feet over the period


class ReachTask(base.Task):
    """Reach both goals with both hands while standing; see the module docstring."""

    def __init__(self, robot: RobotModel, config: DynConfig | None = None, random=None,
                 pairs: list[tuple[str, str]] | None = None):
        super().__init__(random=random)
        self.robot = robot
        self.cfg = config or DynConfig()
        self._pairs = list(robot.pairs) if pairs is None else pairs
        self._lower = robot.lower.copy()
        self._upper = robot.upper.copy()
        self._vel = robot.velocity.copy()
        self._dt = robot.control_dt
        self.n = robot.n
        self.q_start = robot.q_standing.copy()
        # the base's world-up axis in its own frame (tilt) and its standing height (falls)
        self._base_up = robot.T_world_base[2, :3].copy()
        self._fall_height = self.cfg.fall_height * float(robot.T_world_base[2, 3])
        self.goals = np.zeros((2, 3))
        self.q_target = self.q_start.copy()
        self.record: StepRecord | None = None
        self._idx: SceneIndex | None = None
        self._sole_start = np.zeros((2, 2))
        self._q_prev = self.q_target.copy()
        self._v = np.zeros(self.n)
        self._period = 0  # control periods since the episode start
        self._upper_act = np.zeros(0, dtype=int)
        self._ff = np.zeros(self.n)
        self._inv_kp = np.zeros(self.n)
        self._upper_dof = np.zeros(0, dtype=int)
        self.overlaps = UncheckedOverlaps(robot)
        self.governor = None if self.cfg.zmp_governor is None else ZMPGovernor(
            robot, self.cfg.zmp_governor, self.cfg.min_margin,
            compile=self.cfg.governor_compile)

    # --- episode set-up -------------------------------------------------------------------
    def set_episode(self, q_start: np.ndarray, goals: np.ndarray) -> None:
        """The next episode's start configuration (n,) and goals (2, 3), world frame."""
        q_start = np.asarray(q_start, dtype=float).reshape(self.n)
        goals = np.asarray(goals, dtype=float).reshape(2, 3)
        if not (np.all(np.isfinite(q_start)) and np.all(np.isfinite(goals))):
            raise ValueError("set_episode: q_start and goals must be finite")
        self.q_start, self.goals = q_start, goals

    def attach(self, physics: HumanoidPhysics) -> None:
        """Bind the task to a physics (addresses, contact sets, monitor)."""
        m = physics.model.ptr
        self._idx = physics.scene.index
        self._upper_act = self._idx.actuators[self._idx.upper_in_all]
        kp = m.actuator_gainprm[self._upper_act, 0]
        self._ff = -m.actuator_biasprm[self._upper_act, 2] / kp  # kv / kp, s
        self._inv_kp = 1.0 / kp
        self._upper_dof = self._idx.joint_dof[self._idx.upper_in_all]
        physics.controller = self._substep_control
        physics.monitor = SubstepMonitor(m, self._idx, ContactSets.build(m, self._idx,
                                                                         self._pairs))

    def initialize_episode(self, physics: HumanoidPhysics) -> None:
        if self._idx is None or physics.monitor is None:
            self.attach(physics)
        m, d, idx = physics.model.ptr, physics.data.ptr, self._idx
        q0 = self.q_start
        if self.cfg.start_noise > 0:
            q0 = q0 + self.random.uniform(-self.cfg.start_noise, self.cfg.start_noise, self.n)
        q0 = np.clip(q0, self._lower, self._upper)
        set_standing(m, d, self.robot, q0)
        m.site_pos[idx.goal_sites] = self.goals
        self.q_target = q0.copy()
        self._q_prev = q0.copy()
        self._v = np.zeros(self.n)
        self._period = 0
        if self.governor is not None:
            self.governor.reset(q0)
        mujoco.mj_forward(m, d)
        with physics.check_invalid_state():
            physics.settle(self.cfg.settle_time, self.cfg.gravity_ramp)
        if self.cfg.settle_time <= 0:
            physics.step(1)
        self._sole_start = d.site_xpos[idx.sole_sites, :2].copy()
        self.record = self._make_record(physics)

    # --- control --------------------------------------------------------------------------
    def action_spec(self, physics) -> specs.BoundedArray:
        return specs.BoundedArray((self.n,), np.float64, -1.0, 1.0, name="joint_velocity")

    def integrate(self, q_target: np.ndarray, action: np.ndarray) -> np.ndarray:
        """q_target + v * dt, v = clip(action, -1, 1) * velocity limit, clipped to the limits
        (the kinematic env's update, applied to the servo targets)."""
        v = np.clip(action, -1.0, 1.0) * self._vel
        return np.clip(q_target + v * self._dt, self._lower, self._upper)

    def before_step(self, action, physics: HumanoidPhysics) -> None:
        action = np.asarray(action, dtype=float).reshape(self.n)
        if not np.all(np.isfinite(action)):
            raise ValueError("the policy returned a non-finite action")
        self._q_prev = self.q_target
        v = np.clip(action, -1.0, 1.0) * self._vel
        self._period += 1
        if self._period <= self.cfg.start_ramp:
            v = v * (self._period / self.cfg.start_ramp)
        if self.cfg.accel_limit is not None:
            dv = self.cfg.accel_limit * self._dt
            v = np.clip(v, self._v - dv, self._v + dv)
        self.q_target = np.clip(self.q_target + v * self._dt, self._lower, self._upper)
        if self.governor is not None:
            self.q_target = self.governor(self._q_prev, self.q_target)[0]
        self._v = (self.q_target - self._q_prev) / self._dt  # what was applied (limits too)

    def _substep_control(self, data: mujoco.MjData, k: int, nstep: int) -> None:
        """Within a control period the servo target moves at the commanded velocity, reaching
        q_target at the period's end (a continuous integration of v, not a step)."""
        if self.cfg.ramp_targets:
            target = self._q_prev + (k + 1) / nstep * (self.q_target - self._q_prev)
        else:
            target = self.q_target
        if self.cfg.velocity_feedforward:
            target = target + self._ff * self._v
        if self.cfg.gravity_feedforward:  # qfrc_bias of the last substep's state
            target = target + self._inv_kp * data.qfrc_bias[self._upper_dof]
        data.ctrl[self._upper_act] = target

    def after_step(self, physics: HumanoidPhysics) -> None:
        self.record = self._make_record(physics)

    # --- state read-out -------------------------------------------------------------------
    def _make_record(self, physics: HumanoidPhysics) -> StepRecord:
        d, idx, mon = physics.data.ptr, self._idx, physics.monitor
        m = physics.model.ptr
        R = d.xmat[idx.base_body].reshape(3, 3)
        cop = mon.cop
        overlap, overlap_pairs = self.overlaps(d.qpos)
        return StepRecord(
            q=d.qpos[idx.joint_qpos[idx.upper_in_all]].copy(),
            q_target=self.q_target.copy(),
            hands=d.site_xpos[idx.hand_sites].copy(),
            spine_top=d.site_xpos[idx.spine_site].copy(),
            cop=cop,
            cop_margin=cop_margin(cop, support_polygon(d, idx)),
            collided=mon.collided,
            collision_depth=mon.depth,
            collision_pairs=sorted({tuple(sorted(
                m.body(m.geom_bodyid[g]).name for g in p)) for p in mon.pairs}),
            non_sole_floor=mon.non_sole_floor,
            unchecked_overlap=overlap, unchecked_pairs=overlap_pairs,
            base_height=float(d.xpos[idx.base_body, 2]),
            base_tilt=float(np.arccos(np.clip((R @ self._base_up)[2], -1.0, 1.0))),
            slip=np.linalg.norm(d.site_xpos[idx.sole_sites, :2] - self._sole_start, axis=-1),
            normal_force=mon.normal / max(mon.substeps, 1),
        )

    def unstable(self, rec: StepRecord | None = None) -> bool:
        rec = rec or self.record
        return not rec.cop_margin >= self.cfg.min_margin  # NaN/-inf margins are unstable

    def fell(self, rec: StepRecord | None = None) -> bool:
        rec = rec or self.record
        return (rec.base_height < self._fall_height or rec.base_tilt > self.cfg.fall_tilt
                or rec.non_sole_floor > 0)

    def observation_tensor(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        """The policy observation (1, n + 17) of the current record, via build_observation."""
        rec = self.record

        def t(x) -> torch.Tensor:
            return torch.as_tensor(np.asarray(x, dtype=float), dtype=dtype)

        return build_observation(t(rec.q)[None], t(rec.hands)[None], t(self.goals)[None],
                                 torch.tensor([rec.collided]), torch.tensor([self.unstable(rec)]),
                                 t(rec.spine_top)[None])

    def get_observation(self, physics) -> collections.OrderedDict:
        return collections.OrderedDict(observation=self.observation_tensor()[0].numpy())

    def get_reward(self, physics) -> float:
        rec = self.record
        dist = torch.as_tensor(np.linalg.norm(rec.hands - self.goals, axis=-1))[None]
        violation = torch.tensor([rec.collided or self.unstable(rec)])
        env_cfg = EnvConfig(tolerance=self.cfg.tolerance)
        terms = reward_terms(dist, violation, env_cfg, resolve_kappa(env_cfg, self.robot))
        return float(sum(terms.values())[0])

    def get_termination(self, physics) -> float | None:
        if self.cfg.terminate_on_fall and self.fell():
            return 0.0
        return None


def make_physics(robot: RobotModel, config: DynConfig | None = None) -> HumanoidPhysics:
    cfg = config or DynConfig()
    scene = Scene.build(robot, cfg.scene)
    physics = HumanoidPhysics.from_model(wrapper.MjModel(scene.model))
    physics.scene = scene
    physics.period = scene.n_substeps
    return physics


def make_environment(robot: RobotModel, config: DynConfig | None = None,
                     seed: int | None = None, pairs: list[tuple[str, str]] | None = None
                     ) -> tuple[control.Environment, ReachTask]:
    """A control.Environment of the reach task of `robot`; returns (env, task). Call
    `task.set_episode(q_start, goals)` before each `env.reset()`."""
    cfg = config or DynConfig()
    physics = make_physics(robot, cfg)
    task = ReachTask(robot, cfg, random=np.random.RandomState(seed), pairs=pairs)
    task.attach(physics)
    env = control.Environment(physics, task,
                              time_limit=(cfg.episode_length + 1) * robot.control_dt,
                              control_timestep=robot.control_dt, legacy_step=False)
    return env, task
