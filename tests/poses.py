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

#: the left forearm folded into the torso: a self-collision
COLLIDE = pose(l_shoulder_y=-0.3, l_shoulder_x=-0.3, l_elbow_y=-2.2)
