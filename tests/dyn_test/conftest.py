"""Fixtures of the dynamic tests: the scene and one environment, built once per session."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def scene(robot27):
    from dyn_test.scene import Scene

    return Scene.build(robot27)


@pytest.fixture(scope="session")
def scene_model(scene):
    return scene.model


@pytest.fixture(scope="session")
def kin_pairs(model64):
    return list(model64.pairs)


@pytest.fixture(scope="session")
def dyn_env(robot27, kin_pairs):
    """(env, task) with the default DynConfig; tests set their own episodes."""
    from dyn_test.env import make_environment

    return make_environment(robot27, seed=0, pairs=kin_pairs)
