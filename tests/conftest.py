"""Shared fixtures: expensive models are built once per test session."""

from __future__ import annotations

import pytest
import torch

torch.set_num_threads(2)


@pytest.fixture(scope="session")
def model64():
    from kin_train.model import KinematicModel

    return KinematicModel(dtype=torch.float64)


@pytest.fixture(scope="session")
def model32():
    from kin_train.model import KinematicModel

    return KinematicModel(dtype=torch.float32)
