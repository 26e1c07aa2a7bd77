"""Upper-body configurations by joint name and a goal pair, shared by the scripted-motion tests
(kinematic shield, dynamic env, ZMP governor)."""

from __future__ import annotations

import numpy as np

from robot import load_robot

_ROBOT = load_robot("humanoid27")

#: A reachable goal pair in front of the chest (left, right), world frame, m.
GOALS = np.array([[0.10, 0.15, 0.50], [0.10, -0.15, 0.50]])


def pose(**angles: float) -> np.ndarray:
    """The standing configuration (13,) of humanoid27's controlled joints with the named
    joints set (rad)."""
    q = _ROBOT.q_standing.copy()
    names = list(_ROBOT.controlled)
    for name, value in angles.items():
        q[names.index(name)] = value
    return q

#: the left forearm folded into the torso: a self-collision
COLLIDE = pose(l_shoulder_y=-0.3, l_shoulder_x=-0.3, l_elbow_y=-2.2)

#: a state of a trained policy's rollout (transfer pair 55, `runs/cb015_s1`) and its proposed
#: action, whose next step cuts the left forearm into the pelvis box: the deficit's gradient
#: lies almost in the range of the hands' motion, so the null-space step is many times the
#: velocity limits
PELVIS_CUT_Q = np.array([-0.383984387, -0.364698291, 0.201783180, 0.052143421, -0.107495815,
                         0.618460655, 0.348708928, -0.952841759, -0.942286670, -1.571733356,
                         -1.032882929, 0.352102935, -1.648257613])
PELVIS_CUT_ACTION = np.array([-0.032520637, -0.023299530, -0.322701663, -0.110052079,
                              -0.003215225, -0.473815888, 0.371646762, 0.351796448, 0.334386498,
                              0.148864061, -0.434588850, -0.418855220, 0.327751786])


def poppy_hip_pairs(pairs: list[tuple[str, str]]) -> list[int]:
    """Indices in `pairs` of Poppy's two hip–abdomen-motor pairs, whose boxes stand 11.7 and
    12.0 mm apart in every posture (the close standing pairs of the collision clearances)."""
    close = [i for i, pair in enumerate(pairs) if set(pair) in ({"l_hip", "abs_motors"},
                                                               {"r_hip", "abs_motors"})]
    assert len(close) == 2
    return close
