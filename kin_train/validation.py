"""Held-out validation during training, and keeping the best policy.

Gradient-trained reach policies can lose much of their accuracy within a few hundred updates
and regain it later (see the README's training curves), so the policy a run ships is the best
one on a fixed validation set, not simply the last. The validation pairs come from their own
seed, disjoint from the default evaluation set (seed 2026) and from training draws (the
trainer's generator).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from kin_train.goals import generate_goal_set
from kin_train.metrics import from_trajectory, success_summary
from kin_train.model import KinematicModel
from kin_train.rollout import rollout
from robot import RobotModel


@dataclass
class ValidationResult:
    updates: int
    success_1cm: float  # both hands within 1 cm at the end, no violating step
    success_2cm: float
    median_error_mm: float  # the worse hand's final error
    any_violation: float  # fraction of trajectories with an unstable or colliding step

    def row(self) -> dict:
        return dict(self.__dict__)


class Validator:
    """Rolls a policy out on `pairs` fixed held-out goal pairs (eager model: no compile for a
    new batch size; one validation of 256 pairs takes about a second)."""

    def __init__(self, robot: RobotModel, pairs: int, seed: int,
                 device: torch.device | str = "cpu"):
        goals = generate_goal_set(robot, pairs, seed)
        self.model = KinematicModel(robot, device=device, dtype=torch.float32)
        self.q_start = torch.as_tensor(goals["q_start"], dtype=torch.float32)
        self.goals = torch.as_tensor(goals["goals"], dtype=torch.float32)

    @torch.no_grad()
    def __call__(self, actor: torch.nn.Module, updates: int) -> ValidationResult:
        was_training = actor.training
        actor.eval()
        try:
            traj = rollout(actor, self.q_start, self.goals, model=self.model,
                           device=self.model.device)
        finally:
            actor.train(was_training)
        return ValidationResult(updates=updates, **success_summary(from_trajectory(traj)))
