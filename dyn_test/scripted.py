"""Scripted policies with the learned policy's interface: `policy(obs (N, 30)) -> action (N, 13)`
in [-1, 1]. They drive tests (zero velocity, joint-space targets) and stand in for a trained
policy in a transfer test (`JacobianPolicy`, a damped-least-squares IK controller on the
kinematic model), run through exactly the same environments as a learned one.
"""

from __future__ import annotations

import numpy as np
import torch

import robot
from kin_train.observation import ACT_DIM, split_observation

_VEL = torch.as_tensor(robot.UPPER_BODY_VELOCITY, dtype=torch.float64)


def velocity_to_action(dq: torch.Tensor) -> torch.Tensor:
    """A joint displacement per control period `(N, 13)` (rad) -> the action that commands it."""
    return (dq / (_VEL.to(dq) * robot.CONTROL_DT)).clamp(-1.0, 1.0)


class ZeroPolicy:
    """Zero joint velocity: hold the start configuration."""

    label = "scripted:zero"

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.zeros(obs.shape[0], ACT_DIM, dtype=obs.dtype, device=obs.device)


class JointTargetPolicy:
    """Move the upper body towards a joint configuration `q_goal (13,)`, each joint at up to
    `speed` times its velocity limit, closing `gain` of the remaining error per period."""

    label = "scripted:joint-target"

    def __init__(self, q_goal, speed: float = 0.5, gain: float = 0.5):
        self.q_goal = torch.as_tensor(np.asarray(q_goal, dtype=float))
        self.speed, self.gain = speed, gain

    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        q = split_observation(obs)["q"]
        dq = self.gain * (self.q_goal.to(q) - q)
        return velocity_to_action(dq).clamp(-self.speed, self.speed)


class JacobianPolicy:
    """Weighted damped-least-squares IK on the kinematic model, in closed loop on the observed
    hand positions: dq = W^-1 J^T (J W^-1 J^T + lambda^2 I)^-1 (gain * (goals - hands)), with
    the hand Jacobian J (6 x 13) by forward differences of the model's FK at the observed
    joint angles. Torso joints are weighted `torso_weight` times heavier than arm joints so
    the arms do most of the work; actions are capped at `max_action`. It knows nothing of
    balance or self-collision."""

    label = "scripted:jacobian"

    def __init__(self, gain: float = 0.3, damping: float = 0.03, torso_weight: float = 4.0,
                 max_action: float = 1.0, model=None):
        from kin_train.model import KinematicModel

        self.model = model or KinematicModel(dtype=torch.float64)
        self.gain, self.damping, self.max_action = gain, damping, max_action
        self.label = (f"scripted:jacobian(gain={gain:g}, damping={damping:g}, "
                      f"torso_weight={torso_weight:g}, max_action={max_action:g})")
        w = torch.ones(ACT_DIM, dtype=torch.float64)
        w[: len(robot.TORSO_JOINTS)] = torso_weight
        self.w_inv = 1.0 / w
        self.eps = 1e-5

    def _hands(self, q: torch.Tensor) -> torch.Tensor:
        poses = self.model.fast_fk(q)
        cols = []
        for frame in robot.HAND_FRAMES:
            cols += [x if isinstance(x, torch.Tensor) else q.new_full(q.shape[:1], x)
                     for x in poses[frame].p]
        return torch.stack(cols, dim=-1)  # (N, 6)

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor) -> torch.Tensor:
        parts = split_observation(obs.to(torch.float64))
        q = parts["q"]
        n = q.shape[0]
        hands = torch.cat([parts["hand_left"], parts["hand_right"]], dim=-1)
        goals = torch.cat([parts["goal_left"], parts["goal_right"]], dim=-1)
        eye = torch.eye(ACT_DIM, dtype=torch.float64)
        batch = torch.cat([q[:, None, :], q[:, None, :] + self.eps * eye[None]], dim=1)
        h = self._hands(batch.reshape(-1, ACT_DIM)).reshape(n, ACT_DIM + 1, 6)
        J = ((h[:, 1:] - h[:, :1]) / self.eps).transpose(1, 2)  # (N, 6, 13)
        JW = J * self.w_inv
        A = JW @ J.transpose(1, 2) + self.damping**2 * torch.eye(6, dtype=torch.float64)
        e = self.gain * (goals - hands)
        dq = (JW.transpose(1, 2) @ torch.linalg.solve(A, e[..., None]))[..., 0]
        return velocity_to_action(dq).clamp(-self.max_action, self.max_action).to(obs.dtype)
