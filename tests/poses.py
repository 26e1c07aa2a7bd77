"""Upper-body configurations by joint name and a goal pair, shared by the scripted-motion tests
(kinematic shield, dynamic env, ZMP governor)."""

from __future__ import annotations

import numpy as np

import robot

#: A reachable goal pair in front of the chest (left, right), world frame, m.
GOALS = np.array([[0.10, 0.15, 0.50], [0.10, -0.15, 0.50]])


def pose(**angles: float) -> np.ndarray:
    """The standing upper-body configuration (13,) with the named joints set (rad)."""
    q = robot.UPPER_BODY_STANDING.copy()
    names = list(robot.UPPER_BODY_JOINTS)
    for name, value in angles.items():
        q[names.index(name)] = value
    return q
