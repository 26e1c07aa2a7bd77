"""Where a dynamic failure comes from: the ZMP that the *commanded* motion itself demands.

`commanded_zmp` replays a commanded joint trajectory (the servo targets, one per control
step) on a rigid stance — base at its standing pose, perfect tracking — and computes the
period-mean ZMP from the whole body's momentum balance, exactly like the measured CoP is a
period mean of the contact forces (test_cop_equals_momentum_balance checks that balance on
the simulated robot). The kinematic model's quasi-static ZMP drops the momentum terms of the
paper's Eq. 10; this keeps them. So, per step:

- commanded ZMP margin < min_margin: the motion the policy asked for is dynamically unstable
  by itself (a gap in the kinematic training criterion, no simulator detail);
- commanded margin fine but measured CoP margin < min_margin: the gap comes from the robot's
  response (servo lag and overshoot, stance compliance, foot rocking).
"""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from dyn_test.contacts import cop_margin
from dyn_test.scene import Scene, set_standing


class CommandedZMP:
    """Rigid-stance ZMP of commanded trajectories for one scene model."""

    def __init__(self, scene: Scene):
        self.robot = scene.robot
        self.model = copy.deepcopy(scene.model)
        self.data = mujoco.MjData(self.model)
        self.idx = scene.index
        self.dofs = self.idx.joint_dof[self.idx.upper_in_all]
        self.root = self.idx.base_body
        self.mass = float(self.model.body_subtreemass[self.root])
        self.g = float(-self.model.opt.gravity[2])
        set_standing(self.model, self.data, self.robot)
        mujoco.mj_kinematics(self.model, self.data)
        from dyn_test.contacts import support_polygon

        self.polygon = support_polygon(self.data, self.idx)

    def _momentum(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                  np.ndarray]:
        m, d = self.model, self.data
        set_standing(m, d, self.robot, q)
        d.qvel[self.dofs] = v
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_comVel(m, d)
        mujoco.mj_subtreeVel(m, d)
        c = d.subtree_com[self.root].copy()
        P = self.mass * d.subtree_linvel[self.root]
        return P, d.subtree_angmom[self.root] + np.cross(c, P), c

    def __call__(self, q_target: np.ndarray, dt: float | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """`q_target (T+1, n)` -> (zmp (T+1, 2), margin (T+1,)). Step k is the mean over the
        period ending at k, whose velocity (q_k - q_{k-1}) / dt starts at its beginning; step
        0 is the quasi-static ZMP of the start."""
        dt = self.robot.control_dt if dt is None else dt
        Q = np.asarray(q_target, dtype=float)
        T = len(Q) - 1
        V = np.zeros((T + 1, Q.shape[1]))  # V[k]: velocity during the period ending at k
        V[1:] = np.diff(Q, axis=0) / dt
        zmp = np.zeros((T + 1, 2))
        _, _, c0 = self._momentum(Q[0], V[0])
        zmp[0] = c0[:2]
        for k in range(1, T + 1):
            # from just before the period's velocity change (at its start) to its end
            P0, L0, ca = self._momentum(Q[k - 1], V[k - 1])
            P1, L1, cb = self._momentum(Q[k], V[k])
            fz = (P1[2] - P0[2]) / dt + self.mass * self.g
            weight = np.array([0.0, 0.0, -self.mass * self.g])
            gravity = 0.5 * (np.cross(ca, weight) + np.cross(cb, weight))
            tau = (L1 - L0) / dt - gravity
            zmp[k] = np.array([-tau[1], tau[0]]) / fz
        margin = np.array([cop_margin(z, self.polygon) for z in zmp])
        return zmp, margin
