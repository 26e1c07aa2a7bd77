"""Robot facts of the 27-DoF humanoid: the one source `kin_train` and `dyn_test` read.

Everything here is derived from `robot/description.py`, which also generates the URDF
(`URDF_PATH`). World frame (DESIGN.md): origin on the ground midway between the two sole
centres in the standing pose, x forward, y left, z up; metres and radians.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from robot import description as _d

URDF_PATH: Path = Path(__file__).with_name("humanoid27.urdf")

_DESC = _d.describe()
_JOINTS = {j.name: j for j in _DESC.joints if not j.fixed}

TORSO_JOINTS: tuple[str, ...] = ("abs_y", "abs_x", "abs_z", "bust_y", "bust_x")
LEFT_ARM_JOINTS: tuple[str, ...] = ("l_shoulder_y", "l_shoulder_x", "l_arm_z", "l_elbow_y")
RIGHT_ARM_JOINTS: tuple[str, ...] = ("r_shoulder_y", "r_shoulder_x", "r_arm_z", "r_elbow_y")
#: The 13 controlled joints, in the order of actions and of the observation's joint part.
UPPER_BODY_JOINTS: tuple[str, ...] = TORSO_JOINTS + LEFT_ARM_JOINTS + RIGHT_ARM_JOINTS
LEG_JOINTS: tuple[str, ...] = tuple(
    f"{s}_{j}" for s in "lr" for j in ("hip_z", "hip_x", "hip_y", "knee_y", "ankle_y", "ankle_x")
)
HEAD_JOINTS: tuple[str, ...] = ("head_z", "head_y")
ALL_JOINTS: tuple[str, ...] = tuple(_JOINTS)  # URDF order, 27 revolute joints

BASE_LINK = "pelvis"
HAND_FRAMES: tuple[str, str] = ("l_hand_frame", "r_hand_frame")  # (left, right) end effectors
SPINE_TOP_FRAME = "spine_top_frame"  # top of the spine, where both arms attach
FOOT_FRAMES: tuple[str, str] = ("l_foot", "r_foot")  # the links that carry the soles
SOLE_FRAMES: tuple[str, str] = ("l_sole_frame", "r_sole_frame")  # sole centres, z = 0 on ground
HEAD_TOP_FRAME = "head_top_frame"
#: Sole rectangle half extents (x, y) in its sole frame: the sole is [-hx, hx] x [-hy, hy].
SOLE_HALF_EXTENTS: tuple[float, float] = (_d.FOOT[0] / 2, _d.FOOT[1] / 2)
#: Position of the base (pelvis) frame in the world frame in the standing pose; its
#: orientation is the identity. Legs straight, so the soles lie flat on z = 0.
BASE_POSITION_STANDING: tuple[float, float, float] = (-_d.FOOT_FORWARD, 0.0, _d.PELVIS_HEIGHT)

CONTROL_DT = 0.05  # s, the policy's control period (training and dynamics alike)

#: Standing pose over all 27 joints (rad); statically stable, free of self-collision.
STANDING_POSE: dict[str, float] = dict(_DESC.standing_pose)
JOINT_LIMITS: dict[str, tuple[float, float]] = {n: (j.lower, j.upper) for n, j in _JOINTS.items()}
VELOCITY_LIMITS: dict[str, float] = {n: j.velocity for n, j in _JOINTS.items()}
EFFORT_LIMITS: dict[str, float] = {n: j.effort for n, j in _JOINTS.items()}
LINK_MASSES: dict[str, float] = {link.name: link.mass for link in _DESC.links}
TOTAL_MASS: float = float(sum(LINK_MASSES.values()))

UPPER_BODY_LOWER = np.array([JOINT_LIMITS[n][0] for n in UPPER_BODY_JOINTS])
UPPER_BODY_UPPER = np.array([JOINT_LIMITS[n][1] for n in UPPER_BODY_JOINTS])
UPPER_BODY_VELOCITY = np.array([VELOCITY_LIMITS[n] for n in UPPER_BODY_JOINTS])
UPPER_BODY_STANDING = np.array([STANDING_POSE[n] for n in UPPER_BODY_JOINTS])


class RobotDescriptionError(RuntimeError):
    """The URDF is missing, unreadable or does not describe this robot."""


def _read_urdf(path: Path) -> bytes:
    path = Path(path)
    if not path.is_file():
        raise RobotDescriptionError(
            f"robot description {path} not found: regenerate it with `python -m robot.build_urdf`"
        )
    return path.read_bytes()


def description_hash(path: Path | str = URDF_PATH) -> str:
    """SHA-256 (hex) of the URDF file: it changes whenever the robot description changes."""
    return hashlib.sha256(_read_urdf(Path(path))).hexdigest()


def load_urdf(path: Path | str = URDF_PATH):
    """Load and validate the URDF with yourdfpy; returns a `yourdfpy.URDF`.

    Raises RobotDescriptionError naming the file when it is missing, malformed, fails
    yourdfpy's validation or lacks the joints and frames listed in this module.
    """
    import yourdfpy

    path = Path(path)
    _read_urdf(path)
    try:
        urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False)
    except Exception as exc:  # lxml / yourdfpy raise many types for a bad document
        raise RobotDescriptionError(f"robot description {path} is malformed: {exc}") from exc
    if not urdf.validate():
        raise RobotDescriptionError(f"robot description {path} failed yourdfpy validation")
    revolute = {n for n, j in urdf.joint_map.items() if j.type == "revolute"}
    missing = (set(ALL_JOINTS) - revolute) | (
        {*HAND_FRAMES, SPINE_TOP_FRAME, *SOLE_FRAMES, *FOOT_FRAMES} - set(urdf.link_map)
    )
    if missing:
        raise RobotDescriptionError(
            f"robot description {path} lacks {sorted(missing)}: it does not describe this robot"
        )
    return urdf
