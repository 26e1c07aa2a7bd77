"""Parametric description of the 27-DoF humanoid: every dimension, mass and limit written once.

`robot/build_urdf.py` turns this into `robot/humanoid27.urdf`; `robot/__init__.py` derives the
robot facts (joint groups, frames, standing pose, soles) from it. Proportions follow the Poppy
Humanoid (about 0.84 m, 5-DoF trunk abs_y/abs_x/abs_z/bust_y/bust_x, 4-DoF arms, 2-DoF head),
with a sixth (ankle roll) joint per leg to give the paper's 27 DoF.

Frames: every link frame sits on the joint that moves it; with all joints at zero the robot
stands straight, arms hanging, x forward, y to the robot's left, z up. Units: metres,
kilograms, radians, seconds.
"""

from __future__ import annotations

from dataclasses import dataclass, field

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Geometry:
    """A primitive shape in its link frame: a box (size = full extents), a sphere (radius)
    or a cylinder (radius, length along its local z)."""

    kind: str  # "box" | "sphere" | "cylinder"
    size: Vec3 = (0.0, 0.0, 0.0)
    radius: float = 0.0
    length: float = 0.0
    xyz: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Link:
    """A rigid link. `collision` is False for the small joint housings between two coincident
    joints: they sit inside the neighbouring body shells and carry mass, not collision shape."""

    name: str
    mass: float
    shape: Geometry
    collision: bool = True
    rgba: tuple[float, float, float, float] = (0.75, 0.75, 0.78, 1.0)


@dataclass(frozen=True)
class Joint:
    """A joint from `parent` to `child`; revolute unless `fixed`. The joint frame is placed at
    `xyz` in the parent link frame with no rotation; `axis` is in that frame."""

    name: str
    parent: str
    child: str
    xyz: Vec3
    axis: Vec3 = (0.0, 0.0, 1.0)
    lower: float = 0.0
    upper: float = 0.0
    velocity: float = 0.0  # rad/s
    effort: float = 0.0  # N m
    fixed: bool = False


# --- dimensions (m) ------------------------------------------------------------------------
HIP_Y = 0.05  # lateral offset of each hip joint from the pelvis origin
HIP_DROP = 0.04  # hip joints below the pelvis origin
THIGH = 0.18  # hip pitch to knee
SHANK = 0.18  # knee to ankle
ANKLE_HEIGHT = 0.04  # ankle joints above the sole
FOOT = (0.14, 0.075, 0.025)  # sole length (x), width (y), foot plate thickness
FOOT_FORWARD = 0.015  # sole centre ahead of the ankle
ABS_HEIGHT = 0.05  # abs_y/abs_x above the pelvis origin
SPINE_HEIGHT = 0.06  # abs_z above abs_x
BUST_HEIGHT = 0.08  # bust_y/bust_x above abs_z
SPINE_TOP_HEIGHT = 0.10  # top of the spine (shoulder line) above bust_x
SHOULDER_Y = 0.10  # lateral offset of each shoulder from the spine top
UPPER_ARM = 0.13  # shoulder to elbow
FOREARM = 0.15  # elbow to the hand point (the end effector)
NECK_HEIGHT = 0.02  # head_z above the spine top
HEAD_PITCH_HEIGHT = 0.02  # head_y above head_z
HEAD = (0.08, 0.08, 0.09)  # head box; its top is the top of the robot
HEAD_CENTRE = 0.025  # head box centre above head_y

PELVIS_HEIGHT = HIP_DROP + THIGH + SHANK + ANKLE_HEIGHT  # 0.44 with straight legs

# --- limits --------------------------------------------------------------------------------
TORSO_VEL, ARM_VEL, HEAD_VEL, LEG_VEL = 2.0, 3.0, 3.0, 3.0  # rad/s
SMALL_EFFORT, LARGE_EFFORT = 2.5, 6.0  # N m (MX-28- and MX-64-class servos)

_JOINT_HOUSING = Geometry("sphere", radius=0.015)
_GREY, _DARK, _BLUE = (0.78, 0.78, 0.8, 1.0), (0.25, 0.25, 0.28, 1.0), (0.25, 0.45, 0.85, 1.0)


def _housing(name: str, mass: float) -> Link:
    return Link(name, mass, _JOINT_HOUSING, collision=False, rgba=_DARK)


def _leg(side: str, sign: float) -> tuple[list[Link], list[Joint]]:
    """One leg; `sign` is +1 for the left leg, -1 for the right (mirrors y and roll limits)."""
    s = side[0]
    links = [
        _housing(f"{s}_hip_yaw_link", 0.04),
        _housing(f"{s}_hip_roll_link", 0.08),
        Link(f"{s}_thigh", 0.28, Geometry("box", (0.05, 0.05, 0.15), xyz=(0, 0, -0.09)), rgba=_GREY),
        Link(f"{s}_shank", 0.22, Geometry("box", (0.045, 0.045, 0.14), xyz=(0, 0, -0.09)), rgba=_GREY),
        _housing(f"{s}_ankle_link", 0.04),
        Link(
            f"{s}_foot",
            0.14,
            Geometry("box", FOOT, xyz=(FOOT_FORWARD, 0, -ANKLE_HEIGHT + FOOT[2] / 2)),
            rgba=_DARK,
        ),
    ]
    roll = (-0.4, 0.4)
    lo, hi = (roll[0], roll[1]) if sign > 0 else (-roll[1], -roll[0])
    v, e = LEG_VEL, LARGE_EFFORT
    joints = [
        Joint(f"{s}_hip_z", "pelvis", f"{s}_hip_yaw_link", (0, sign * HIP_Y, -HIP_DROP),
              (0, 0, 1), -0.5, 0.5, v, e),
        Joint(f"{s}_hip_x", f"{s}_hip_yaw_link", f"{s}_hip_roll_link", (0, 0, 0),
              (1, 0, 0), lo, hi, v, e),
        Joint(f"{s}_hip_y", f"{s}_hip_roll_link", f"{s}_thigh", (0, 0, 0),
              (0, 1, 0), -1.5, 0.5, v, e),
        Joint(f"{s}_knee_y", f"{s}_thigh", f"{s}_shank", (0, 0, -THIGH), (0, 1, 0), 0.0, 2.3, v, e),
        Joint(f"{s}_ankle_y", f"{s}_shank", f"{s}_ankle_link", (0, 0, -SHANK),
              (0, 1, 0), -0.8, 0.8, v, e),
        Joint(f"{s}_ankle_x", f"{s}_ankle_link", f"{s}_foot", (0, 0, 0), (1, 0, 0), lo, hi, v, e),
        Joint(f"{s}_sole", f"{s}_foot", f"{s}_sole_frame", (FOOT_FORWARD, 0, -ANKLE_HEIGHT),
              fixed=True),
    ]
    return links, joints


def _arm(side: str, sign: float) -> tuple[list[Link], list[Joint]]:
    """One 4-DoF arm hanging from the spine top. Shoulder and elbow pitch are negative when the
    arm or forearm swings forward; shoulder roll is positive away from the body on the left."""
    s = side[0]
    links = [
        _housing(f"{s}_shoulder", 0.04),
        _housing(f"{s}_upper_arm_roll", 0.05),
        Link(f"{s}_upper_arm", 0.14,
             Geometry("box", (0.045, 0.045, 0.12), xyz=(0, 0, -0.07)), rgba=_GREY),
        Link(f"{s}_forearm", 0.12,
             Geometry("box", (0.04, 0.04, 0.15), xyz=(0, 0, -FOREARM / 2)), rgba=_BLUE),
    ]
    roll = (-0.3, 1.8)
    lo, hi = (roll[0], roll[1]) if sign > 0 else (-roll[1], -roll[0])
    v, e = ARM_VEL, SMALL_EFFORT
    joints = [
        Joint(f"{s}_shoulder_y", "chest", f"{s}_shoulder",
              (0, sign * SHOULDER_Y, SPINE_TOP_HEIGHT), (0, 1, 0), -3.1, 1.0, v, e),
        Joint(f"{s}_shoulder_x", f"{s}_shoulder", f"{s}_upper_arm_roll", (0, 0, 0),
              (1, 0, 0), lo, hi, v, e),
        Joint(f"{s}_arm_z", f"{s}_upper_arm_roll", f"{s}_upper_arm", (0, 0, 0),
              (0, 0, 1), -1.5, 1.5, v, e),
        Joint(f"{s}_elbow_y", f"{s}_upper_arm", f"{s}_forearm", (0, 0, -UPPER_ARM),
              (0, 1, 0), -2.4, 0.0, v, e),
        Joint(f"{s}_hand", f"{s}_forearm", f"{s}_hand_frame", (0, 0, -FOREARM), fixed=True),
    ]
    return links, joints


def _body() -> tuple[list[Link], list[Joint]]:
    v, e = TORSO_VEL, LARGE_EFFORT
    links = [
        Link("pelvis", 0.40, Geometry("box", (0.08, 0.14, 0.07), xyz=(0, 0, 0.005)), rgba=_GREY),
        _housing("abs_y_link", 0.04),
        Link("abdomen", 0.18, Geometry("box", (0.07, 0.11, 0.05), xyz=(0, 0, 0.03)), rgba=_DARK),
        Link("spine", 0.20, Geometry("box", (0.07, 0.10, 0.065), xyz=(0, 0, 0.04)), rgba=_GREY),
        _housing("bust_y_link", 0.04),
        Link("chest", 0.45, Geometry("box", (0.08, 0.15, 0.11), xyz=(0, 0, 0.06)), rgba=_BLUE),
        _housing("neck", 0.04),
        Link("head", 0.22, Geometry("box", HEAD, xyz=(0, 0, HEAD_CENTRE)), rgba=_GREY),
    ]
    joints = [
        Joint("abs_y", "pelvis", "abs_y_link", (0, 0, ABS_HEIGHT), (0, 1, 0), -0.4, 0.9, v, e),
        Joint("abs_x", "abs_y_link", "abdomen", (0, 0, 0), (1, 0, 0), -0.5, 0.5, v, e),
        Joint("abs_z", "abdomen", "spine", (0, 0, SPINE_HEIGHT), (0, 0, 1), -1.2, 1.2, v, e),
        Joint("bust_y", "spine", "bust_y_link", (0, 0, BUST_HEIGHT), (0, 1, 0), -0.4, 0.7, v, e),
        Joint("bust_x", "bust_y_link", "chest", (0, 0, 0), (1, 0, 0), -0.4, 0.4, v, e),
        Joint("spine_top", "chest", "spine_top_frame", (0, 0, SPINE_TOP_HEIGHT), fixed=True),
        Joint("head_z", "chest", "neck", (0, 0, SPINE_TOP_HEIGHT + NECK_HEIGHT), (0, 0, 1),
              -1.5, 1.5, HEAD_VEL, SMALL_EFFORT),
        Joint("head_y", "neck", "head", (0, 0, HEAD_PITCH_HEIGHT), (0, 1, 0), -0.6, 0.6,
              HEAD_VEL, SMALL_EFFORT),
        Joint("head_top", "head", "head_top_frame", (0, 0, HEAD_CENTRE + HEAD[2] / 2), fixed=True),
    ]
    return links, joints


@dataclass(frozen=True)
class Description:
    """The whole robot: links, joints (revolute and fixed frames) and the standing pose."""

    name: str
    links: list[Link]
    joints: list[Joint]
    standing_pose: dict[str, float] = field(default_factory=dict)


def describe() -> Description:
    """Build the robot description (pure data; no file access)."""
    links, joints = _body()
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for part in (_leg, _arm):
            ls, js = part(side, sign)
            links += ls
            joints += js
    # Standing pose: straight legs, upright torso, arms hanging slightly abducted with a little
    # elbow flexion so the forearms clear the pelvis.
    pose = {j.name: 0.0 for j in joints if not j.fixed}
    pose.update({"l_shoulder_x": 0.12, "r_shoulder_x": -0.12,
                 "l_elbow_y": -0.2, "r_elbow_y": -0.2})
    return Description("humanoid27", links, joints, pose)
