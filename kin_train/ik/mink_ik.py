"""Baseline (c): mink, MuJoCo differential IK solved as a QP (daqp), one pair at a time.

The MuJoCo model is built from the robot's URDF. A `world` link with a fixed joint to the base
at `RobotModel.T_world_base` is added and static bodies are not fused, so MuJoCo's world frame
is the project's world frame and body 1 (the base) roots the whole robot: mink's ComTask, which
uses the subtree CoM of body 1, then regulates the whole-body CoM. The held joints are locked
at the standing pose (their joints are removed, the standing angle folded into the body
orientation), so the model has exactly the robot's controlled joints. Sites `l_hand_site` /
`r_hand_site` sit at the hand points, and the URDF's geometry is replaced by the kinematic
model's link boxes, each named `<link>_box`, so that mink avoids the same boxes that the
evaluation judges and the checked pairs map onto MuJoCo geoms.

Per iteration mink solves min sum_i |J_i v - gain_i e_i|^2_{W_i} + damping |v|^2 subject to
its limits, with
- two position-only FrameTasks for the hand sites (cost 1),
- a ComTask on the x-y CoM towards the support polygon's centroid (cost `com_cost`),
- a PostureTask towards the standing pose (cost `posture_cost`),
- ConfigurationLimit (joint limits), VelocityLimit (`max_step` rad per iteration, dt = 1) and
  CollisionAvoidanceLimit on every checked pair (minimum distance `min_distance`, active
  within `detection_distance`).
Stability (the ZMP margin) is not a constraint mink offers: the CoM task only pulls towards
the centre, so instability is possible and is measured by the evaluation.

mujoco and mink are imported here only (training code never imports MuJoCo).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from kin_train.ik.common import SolveResult
from kin_train.model import KinematicModel
from robot import RobotModel


@dataclass
class MinkConfig:
    """Parameters of the mink baseline."""

    max_iters: int = 200
    """Iteration budget per pair."""
    tol: float = 1e-4
    """Stop when both hand errors are below this (m)."""
    com_cost: float = 0.1
    """ComTask cost on x and y (z is free)."""
    posture_cost: float = 1e-3
    """PostureTask cost towards the standing pose."""
    damping: float = 1e-4
    """Levenberg-Marquardt damping of solve_ik."""
    max_step: float = 0.1
    """Velocity limit per joint (rad per iteration; dt = 1)."""
    min_distance: float = 0.005
    """CollisionAvoidanceLimit: minimum distance kept between checked boxes (m)."""
    detection_distance: float = 0.1
    """CollisionAvoidanceLimit: pairs closer than this are constrained (m)."""
    stall_iters: int = 20
    """Stop when the larger hand error has not improved by stall_tol for this many iterations."""
    stall_tol: float = 1e-6
    """Improvement (m) that counts as progress."""
    solver: str = "daqp"
    """qpsolvers backend."""


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def build_mujoco_model(robot: RobotModel):
    """The MuJoCo model of the controlled joints (see the module docstring); returns
    `mujoco.MjModel`."""
    import mujoco

    xyz, rpy = robot.base_origin_xml()
    text = robot.source.clean_text(
        geometry=False, weld=(robot.base_link, xyz, rpy),
        mujoco='<compiler fusestatic="false" discardvisual="true" angle="radian"/>')
    spec = mujoco.MjSpec.from_string(text)
    for body in spec.bodies:
        for joint in list(body.joints):
            if joint.name in robot.controlled:
                continue
            if np.linalg.norm(joint.pos) > 1e-12:
                raise NotImplementedError(f"joint {joint.name} is not at its body origin")
            angle = robot.standing[joint.name]
            axis = np.asarray(joint.axis, dtype=np.float64)
            axis = axis / np.linalg.norm(axis)
            if joint.type == mujoco.mjtJoint.mjJNT_SLIDE:
                body.pos = np.asarray(body.pos) + angle * (
                    _rotate(np.asarray(body.quat, dtype=np.float64), axis))
            else:
                rot = np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])
                body.quat = _quat_mul(np.asarray(body.quat, dtype=np.float64), rot)
            spec.delete(joint)
    for name, box in robot.boxes.items():  # the kinematic model's boxes, not the meshes
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.asarray(box.rotation, dtype=np.float64).reshape(9))
        spec.body(name).add_geom(name=f"{name}_box", type=mujoco.mjtGeom.mjGEOM_BOX,
                                 size=list(box.half), pos=list(box.centre), quat=quat.tolist(),
                                 mass=0.0, density=0.0)
    for side, hand in zip("lr", robot.hands, strict=True):
        spec.body(hand.link).add_site(name=f"{side}_hand_site", pos=list(hand.offset))
    model = spec.compile()
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    if sorted(names) != sorted(robot.controlled) or model.nq != robot.n:
        raise RuntimeError(f"MuJoCo model has joints {names}, expected the {robot.n} "
                           "controlled joints")
    return model


def _rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    """`v (3,)` rotated by the unit quaternion `quat (4,)` (w, x, y, z)."""
    w, u = quat[0], quat[1:]
    return v + 2 * np.cross(u, np.cross(u, v) + w * v)


class MinkIK:
    """mink IK for the standing humanoid; `solve_one` solves a pair, `solve` all of them."""

    def __init__(self, model: KinematicModel, config: MinkConfig | None = None):
        import mink
        import mujoco

        self.mink, self.mujoco = mink, mujoco
        self.cfg = cfg = config or MinkConfig()
        robot = model.robot
        self.mj = build_mujoco_model(robot)
        mj = self.mj
        # qpos index of each controlled joint, in the robot's order.
        self.qpos_index = np.array([mj.jnt_qposadr[mujoco.mj_name2id(
            mj, mujoco.mjtObj.mjOBJ_JOINT, n)] for n in robot.controlled])
        self.configuration = mink.Configuration(mj)
        self.hand_tasks = [mink.FrameTask(f"{s}_hand_site", "site", position_cost=1.0,
                                          orientation_cost=0.0) for s in "lr"]
        self.com_task = mink.ComTask(cost=np.array([cfg.com_cost, cfg.com_cost, 0.0]))
        polygon = model.polygon.detach().cpu().double().numpy()
        self.com_target = np.array([*_polygon_centroid(polygon), 0.0])
        self.com_task.set_target(self.com_target)
        self.posture_task = mink.PostureTask(mj, cost=cfg.posture_cost)
        standing = np.zeros(mj.nq)
        standing[self.qpos_index] = robot.q_standing
        self.posture_task.set_target(standing)
        self.geom_pairs = [([f"{a}_box"], [f"{b}_box"]) for a, b in model.pairs]
        self.collision_limit = mink.CollisionAvoidanceLimit(
            mj, self.geom_pairs, minimum_distance_from_collisions=cfg.min_distance,
            collision_detection_distance=cfg.detection_distance)
        self.limits = [
            mink.ConfigurationLimit(mj),
            mink.VelocityLimit(mj, {n: cfg.max_step for n in robot.controlled}),
            self.collision_limit,
        ]
        self.tasks = [*self.hand_tasks, self.com_task, self.posture_task]
        self._site_ids = [mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_SITE, f"{s}_hand_site")
                          for s in "lr"]

    @property
    def n_collision_pairs(self) -> int:
        """Geom pairs mink constrains (after its own parent/child and weld filters)."""
        return len(self.collision_limit.geom_id_pairs)

    def to_qpos(self, q: np.ndarray) -> np.ndarray:
        qpos = np.zeros(self.mj.nq)
        qpos[self.qpos_index] = q
        return qpos

    def hands(self) -> np.ndarray:
        return np.stack([self.configuration.data.site_xpos[i] for i in self._site_ids])

    def solve_one(self, q_start: np.ndarray, goals: np.ndarray) -> tuple[np.ndarray, int]:
        """Iterate from `q_start (n,)` to `goals (2, 3)`; returns the path `(T+1, n)` and
        the number of iterations."""
        mink, cfg = self.mink, self.cfg
        conf = self.configuration
        conf.update(self.to_qpos(q_start))
        for task, goal in zip(self.hand_tasks, goals, strict=True):
            task.set_target(mink.SE3.from_translation(np.asarray(goal, dtype=np.float64)))
        path = [conf.q[self.qpos_index].copy()]
        best, since, iterations = np.inf, 0, 0
        while iterations < cfg.max_iters:
            err = np.linalg.norm(self.hands() - goals, axis=-1).max()
            if err < cfg.tol:
                break
            if err < best - cfg.stall_tol:
                best, since = err, 0
            else:
                since += 1
                if since >= cfg.stall_iters:
                    break
            try:
                v = mink.solve_ik(conf, self.tasks, 1.0, cfg.solver, damping=cfg.damping,
                                  limits=self.limits)
            except mink.NoSolutionFound:
                break
            conf.integrate_inplace(v, 1.0)
            iterations += 1
            path.append(conf.q[self.qpos_index].copy())
        return np.array(path), iterations

    def solve(self, q_start: torch.Tensor, goals: torch.Tensor) -> SolveResult:
        """Solve N pairs one after the other, timing each."""
        q0 = q_start.detach().cpu().double().numpy()
        g = goals.detach().cpu().double().numpy()
        n = q0.shape[0]
        paths, iters, times = [], np.zeros(n, dtype=np.int64), np.zeros(n)
        t_all = time.perf_counter()
        for i in range(n):
            t0 = time.perf_counter()
            path, it = self.solve_one(q0[i], g[i])
            times[i] = time.perf_counter() - t0
            paths.append(path)
            iters[i] = it
        elapsed = time.perf_counter() - t_all
        T1 = max(len(p) for p in paths)
        q_path = np.stack([np.concatenate([p, np.repeat(p[-1:], T1 - len(p), axis=0)])
                           for p in paths], axis=1)  # (T+1, N, n)
        info = {"solver": "mink", **asdict(self.cfg), "collision_pairs": self.n_collision_pairs,
                "com_target": self.com_target[:2].tolist()}
        return SolveResult(torch.from_numpy(q_path), torch.from_numpy(iters), elapsed,
                           batched=False, time_per_pair_s=torch.from_numpy(times), info=info)


def _polygon_centroid(vertices: np.ndarray) -> np.ndarray:
    """Area centroid of a simple polygon `vertices (V, 2)`."""
    x, y = vertices[:, 0], vertices[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    return np.array([((x + xn) * cross).sum(), ((y + yn) * cross).sum()]) / (6 * area)


def solve_mink(q_start: torch.Tensor, goals: torch.Tensor, model: KinematicModel,
               config: MinkConfig | None = None) -> SolveResult:
    """Baseline (c) on N pairs (see the module docstring)."""
    return MinkIK(model, config).solve(q_start, goals)
