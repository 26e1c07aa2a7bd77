"""Shared fixtures: expensive models are built once per test session.

The public humanoid descriptions (Poppy Humanoid, Unitree G1) are read from the folder that
$ROBOT_DESCRIPTIONS names; by default the descriptions checked out beside the project.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

torch.set_num_threads(2)

_DESCRIPTIONS = Path(__file__).resolve().parents[2] / "shared" / "robots"
if "ROBOT_DESCRIPTIONS" not in os.environ and _DESCRIPTIONS.is_dir():
    os.environ["ROBOT_DESCRIPTIONS"] = str(_DESCRIPTIONS)


@pytest.fixture(scope="session")
def robot27():
    """The project's own 27-DoF humanoid."""
    import robot

    return robot.load_robot("humanoid27")


@pytest.fixture(scope="session")
def model64(robot27):
    from kin_train.model import KinematicModel

    return KinematicModel(robot27, dtype=torch.float64)


@pytest.fixture(scope="session")
def model32(robot27):
    from kin_train.model import KinematicModel

    return KinematicModel(robot27, dtype=torch.float32)
