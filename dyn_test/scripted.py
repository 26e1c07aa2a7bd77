"""Scripted policies with the learned policy's interface: `policy(obs (N, n + 17)) -> action (N, n)`
in [-1, 1]. They drive tests (zero velocity, joint-space targets) and stand in for a trained
policy in a transfer test (`JacobianPolicy`, a damped-least-squares IK controller on the
kinematic model), run through exactly the same environments as a learned one.
"""

from __future__ import annotations

import numpy as np
import torch

from kin_train.api import KinematicModel, split_observation
from robot import RobotModel


def velocity_to_action(dq: torch.Tensor, robot: RobotModel) -> torch.Tensor:
    """A joint displacement per control period `(N, n)` (rad) -> the action that commands it."""
    vel = torch.as_tensor(robot.velocity, dtype=dq.dtype, device=dq.device)
    return (dq / (vel * robot.control_dt)).clamp(-1.0, 1.0)


class ZeroPolicy:
    """Zero joint velocity: hold the start configuration."""

    label = "scripted:zero"

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        n = split_observation(obs)["q"].shape[1]
        return torch.zeros(obs.shape[0], n, dtype=obs.dtype, device=obs.device)


class JointTargetPolicy:
    """Move the controlled joints towards a configuration `q_goal (n,)`, each joint at up to
    `speed` times its velocity limit, closing `gain` of the remaining error per period."""

    label = "scripted:joint-target"

    def __init__(self, robot: RobotModel, q_goal, speed: float = 0.5, gain: float = 0.5):
        self.robot = robot
        self.q_goal = torch.as_tensor(np.asarray(q_goal, dtype=float))
        self.speed, self.gain = speed, gain

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        q = split_observation(obs)["q"]
        dq = self.gain * (self.q_goal.to(q) - q)
        return velocity_to_action(dq, self.robot).clamp(-self.speed, self.speed)


class JacobianPolicy:
    """Weighted damped-least-squares IK on the kinematic model, in closed loop on the observed
    hand positions: dq = W^-1 J^T (J W^-1 J^T + lambda^2 I)^-1 (gain * (goals - hands)), with
    the hand Jacobian J (6 x n) by forward differences of the model's FK at the observed
    joint angles. The joints shared by both arms (the torso) are weighted `torso_weight` times
    heavier than arm joints so the arms do most of the work; actions are capped at
    `max_action`. It knows nothing of balance or self-collision."""

    label = "scripted:jacobian"

    def __init__(self, robot: RobotModel, gain: float = 0.3, damping: float = 0.03,
                 torso_weight: float = 4.0, max_action: float = 1.0,
                 model: KinematicModel | None = None):
        self.robot = robot
        self.model = model or KinematicModel(robot, dtype=torch.float64)
        self.gain, self.damping, self.max_action = gain, damping, max_action
        self.label = (f"scripted:jacobian(gain={gain:g}, damping={damping:g}, "
                      f"torso_weight={torso_weight:g}, max_action={max_action:g})")
        w = torch.ones(robot.n, dtype=torch.float64)
        shared = set(robot.joint_groups["shared"])
        w[[k for k, name in enumerate(robot.controlled) if name in shared]] = torso_weight
        self.w_inv = 1.0 / w
        self.eps = 1e-5

    def _hands(self, q: torch.Tensor) -> torch.Tensor:
        poses = self.model.fast_fk(q)
        cols = []
        for hand in self.robot.hands:
            cols += [x if isinstance(x, torch.Tensor) else q.new_full(q.shape[:1], x)
                     for x in self.model.fast_fk.point(poses, hand)]
        return torch.stack(cols, dim=-1)  # (N, 6)

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        parts = split_observation(obs.to(torch.float64))
        q = parts["q"]
        n, k = q.shape
        hands = torch.cat([parts["hand_left"], parts["hand_right"]], dim=-1)
        goals = torch.cat([parts["goal_left"], parts["goal_right"]], dim=-1)
        eye = torch.eye(k, dtype=torch.float64)
        batch = torch.cat([q[:, None, :], q[:, None, :] + self.eps * eye[None]], dim=1)
        h = self._hands(batch.reshape(-1, k)).reshape(n, k + 1, 6)
        J = ((h[:, 1:] - h[:, :1]) / self.eps).transpose(1, 2)  # (N, 6, n)
        JW = J * self.w_inv
        A = JW @ J.transpose(1, 2) + self.damping**2 * torch.eye(6, dtype=torch.float64)
        e = self.gain * (goals - hands)
        dq = (JW.transpose(1, 2) @ torch.linalg.solve(A, e[..., None]))[..., 0]
        return velocity_to_action(dq, self.robot).clamp(-self.max_action,
                                                       self.max_action).to(obs.dtype)
