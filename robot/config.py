"""The robot config: what a URDF cannot say, in one small TOML file per robot.

    name = "poppy_humanoid"
    urdf = "$ROBOT_DESCRIPTIONS/poppy_humanoid/robots/Poppy_Humanoid.URDF"
    package_root = "$ROBOT_DESCRIPTIONS/poppy_humanoid"   # for package:// URIs (optional)
    control_dt = 0.05                                      # s, the policy's control period
    controlled_joints = ["abs_y", ...]                     # the action order (upper body)

    [hands]                      # the two end-effector points: a link and an offset in it (m)
    left = { link = "l_forearm", offset = [0.0, 0.18, 0.0] }
    right = { link = "r_forearm", offset = [0.0, 0.18, 0.0] }

    [spine]                      # the observation's spine point, where both arms attach
    link = "chest"
    offset = [0.0, 0.05, 0.0]

    [feet]                       # the links that stand on the ground, left then right
    left = "l_foot"
    right = "r_foot"
    # soles: by default the footprint of the feet's collision geometry; or explicit rectangles
    # in each foot link's frame: left_sole = { centre = [x, y, z], half_extents = [hx, hy] }

    [standing_pose]              # joint angles (rad); joints not listed stand at 0
    l_shoulder_x = 0.2

    [velocity_limits]            # rad/s, for joints whose URDF gives none (or 0) or a placeholder
    [effort_limits]              # N m, the same for the MuJoCo servos' torque limits
    [servo]                      # optional MuJoCo position-servo settings by role, see SERVO_FIELDS
    held = { saturation = 0.02 }
    [collision]
    ignore_pairs = [["chest", "head"]]   # link pairs never to check (written by robot.check)

Every joint that is not controlled is held at its standing-pose angle (legs, head, fingers).
Paths may be absolute, relative to the config file, or use $VARIABLES from the environment.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from robot.urdf import RobotDescriptionError, expand_path

#: `[servo]`: the MuJoCo position servos' settings (dyn_test.scene.ServoRole) by joint role:
#: `held` (legs, head), `shared` (the joints both hands hang from) and `arm`; per role any of
#: saturation (rad of error at which a servo reaches its effort limit: kp = effort / it),
#: time_constant (kv = time_constant kp, s), armature (kg m^2), damping (N m s / rad) and
#: frictionloss (N m).
SERVO_ROLES = ("held", "shared", "arm")
SERVO_FIELDS = ("saturation", "time_constant", "armature", "damping", "frictionloss")

#: Config tables that only the MuJoCo transfer test reads: they are left out of the robot's
#: hash, so tuning the dynamic scene keeps a trained (kinematic) policy loadable.
DYNAMICS_ONLY = ("servo", "effort_limits")

_TOP_KEYS = {"name", "urdf", "package_root", "control_dt", "controlled_joints", "hands", "spine",
             "feet", "standing_pose", "velocity_limits", "effort_limits", "servo", "collision"}


@dataclass(frozen=True)
class Point:
    """A point rigidly attached to a link: `offset (3,)` in the link frame (m)."""

    link: str
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Sole:
    """An explicit sole rectangle in its foot link's frame: centre (3,) m, half extents (2,)
    along the world x and y axes (the feet stand level in the standing pose)."""

    centre: tuple[float, float, float]
    half_extents: tuple[float, float]


@dataclass(frozen=True)
class RobotConfig:
    """A parsed robot config (see the module docstring); paths are absolute."""

    path: Path
    name: str
    urdf: Path
    package_root: Path | None
    control_dt: float
    controlled_joints: tuple[str, ...]
    hands: tuple[Point, Point]
    spine: Point
    feet: tuple[str, str]
    soles: tuple[Sole, Sole] | None
    standing_pose: dict[str, float]
    velocity_limits: dict[str, float]
    effort_limits: dict[str, float]
    servo: dict[str, dict[str, float]]
    ignore_pairs: tuple[tuple[str, str], ...]
    raw: dict = field(repr=False, compare=False, default_factory=dict)

    def hash_payload(self) -> dict:
        """The config as data, without its file locations (a user's own copy of the same
        robot elsewhere hashes the same) and the tables only the dynamic scene reads."""
        return {k: v for k, v in self.raw.items()
                if k not in ("urdf", "package_root", *DYNAMICS_ONLY)}


def _vec(value, n: int, where: str) -> tuple[float, ...]:
    if not (isinstance(value, list) and len(value) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)):
        raise RobotDescriptionError(f"{where} must be a list of {n} numbers, got {value!r}")
    return tuple(float(x) for x in value)


def _point(value, where: str) -> Point:
    if not isinstance(value, dict) or "link" not in value:
        raise RobotDescriptionError(f"{where} must be a table with `link` (and optional "
                                    f"`offset = [x, y, z]`), got {value!r}")
    unknown = set(value) - {"link", "offset"}
    if unknown:
        raise RobotDescriptionError(f"{where}: unknown keys {sorted(unknown)}")
    return Point(str(value["link"]), _vec(value.get("offset", [0, 0, 0]), 3, f"{where}.offset"))


def _sole(value, where: str) -> Sole:
    if not isinstance(value, dict) or set(value) != {"centre", "half_extents"}:
        raise RobotDescriptionError(f"{where} must be {{ centre = [x, y, z], half_extents = "
                                    f"[hx, hy] }}, got {value!r}")
    half = _vec(value["half_extents"], 2, f"{where}.half_extents")
    if min(half) <= 0:
        raise RobotDescriptionError(f"{where}.half_extents must be positive, got {half}")
    return Sole(_vec(value["centre"], 3, f"{where}.centre"), half)


def _numbers(table, where: str) -> dict[str, float]:
    if not isinstance(table, dict):
        raise RobotDescriptionError(f"{where} must be a table of name = number")
    out = {}
    for k, v in table.items():
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise RobotDescriptionError(f"{where}.{k} must be a number, got {v!r}")
        out[str(k)] = float(v)
    return out


def _servo(table, where: str) -> dict[str, dict[str, float]]:
    """`[servo]` as {role: {field: value}} (see SERVO_ROLES, SERVO_FIELDS)."""
    if not isinstance(table, dict):
        raise RobotDescriptionError(f"{where} must be a table of role = {{ field = number }}")
    out = {}
    for role, values in table.items():
        if role not in SERVO_ROLES:
            raise RobotDescriptionError(f"{where}: unknown role {role!r} (roles: "
                                        f"{', '.join(SERVO_ROLES)})")
        if not isinstance(values, dict):
            raise RobotDescriptionError(f"{where}.{role} must be a table such as "
                                        f"{{ saturation = 0.02 }}, got {values!r}")
        bad = set(values) - set(SERVO_FIELDS)
        if bad:
            raise RobotDescriptionError(f"{where}.{role}: unknown fields {sorted(bad)} "
                                        f"(fields: {', '.join(SERVO_FIELDS)})")
        numbers = _numbers(values, f"{where}.{role}")
        if any(v < 0 for v in numbers.values()) or numbers.get("saturation", 1.0) == 0:
            raise RobotDescriptionError(f"{where}.{role}: values must be >= 0 and saturation "
                                        "> 0")
        out[role] = numbers
    return out


def load_config(path: Path | str) -> RobotConfig:
    """Parse and check a robot config file (names are checked against the URDF later, by
    `robot.model.RobotModel`)."""
    path = Path(path).absolute()
    if not path.is_file():
        raise RobotDescriptionError(f"robot config {path} not found")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RobotDescriptionError(f"robot config {path} is not valid TOML: {exc}") from exc
    where = f"robot config {path}"
    unknown = set(raw) - _TOP_KEYS
    if unknown:
        raise RobotDescriptionError(f"{where}: unknown keys {sorted(unknown)} (known: "
                                    f"{sorted(_TOP_KEYS)})")
    for key in ("name", "urdf", "controlled_joints", "hands", "spine", "feet"):
        if key not in raw:
            raise RobotDescriptionError(f"{where}: `{key}` is missing (see robot/config.py or "
                                        "docs/robot.md for the format)")
    controlled = raw["controlled_joints"]
    if not (isinstance(controlled, list) and controlled and all(isinstance(x, str)
                                                                 for x in controlled)):
        raise RobotDescriptionError(f"{where}: controlled_joints must be a non-empty list of "
                                    "joint names")
    if len(set(controlled)) != len(controlled):
        raise RobotDescriptionError(f"{where}: controlled_joints lists a joint twice")
    hands = raw["hands"]
    if not isinstance(hands, dict) or set(hands) != {"left", "right"}:
        raise RobotDescriptionError(f"{where}: [hands] must have exactly `left` and `right`")
    feet = raw["feet"]
    if not isinstance(feet, dict) or not {"left", "right"} <= set(feet) or \
            set(feet) - {"left", "right", "left_sole", "right_sole"}:
        raise RobotDescriptionError(f"{where}: [feet] needs `left` and `right` link names (and "
                                    "optionally both `left_sole` and `right_sole`)")
    soles = None
    if "left_sole" in feet or "right_sole" in feet:
        if not {"left_sole", "right_sole"} <= set(feet):
            raise RobotDescriptionError(f"{where}: give both [feet] left_sole and right_sole, "
                                        "or neither (the footprint of the collision geometry)")
        soles = (_sole(feet["left_sole"], f"{where}: feet.left_sole"),
                 _sole(feet["right_sole"], f"{where}: feet.right_sole"))
    dt = raw.get("control_dt", 0.05)
    if not isinstance(dt, (int, float)) or not 0 < dt <= 1:
        raise RobotDescriptionError(f"{where}: control_dt must be in (0, 1] s, got {dt!r}")
    servo = _servo(raw.get("servo", {}), f"{where}: servo")
    collision = raw.get("collision", {})
    if set(collision) - {"ignore_pairs"}:
        raise RobotDescriptionError(f"{where}: [collision] knows only `ignore_pairs`")
    pairs = collision.get("ignore_pairs", [])
    if not all(isinstance(p, list) and len(p) == 2 and all(isinstance(x, str) for x in p)
               for p in pairs):
        raise RobotDescriptionError(f"{where}: collision.ignore_pairs must be a list of "
                                    "[link, link] pairs")
    velocity = _numbers(raw.get("velocity_limits", {}), f"{where}: velocity_limits")
    if any(v <= 0 for v in velocity.values()):
        raise RobotDescriptionError(f"{where}: velocity_limits must be positive (rad/s)")
    effort = _numbers(raw.get("effort_limits", {}), f"{where}: effort_limits")
    if any(v <= 0 for v in effort.values()):
        raise RobotDescriptionError(f"{where}: effort_limits must be positive (N m)")
    folder = path.parent
    root = raw.get("package_root")
    return RobotConfig(
        path=path, name=str(raw["name"]),
        urdf=expand_path(str(raw["urdf"]), folder, f"{where}: urdf"),
        package_root=expand_path(str(root), folder, f"{where}: package_root") if root else None,
        control_dt=float(dt), controlled_joints=tuple(controlled),
        hands=(_point(hands["left"], f"{where}: hands.left"),
               _point(hands["right"], f"{where}: hands.right")),
        spine=_point(raw["spine"], f"{where}: spine"),
        feet=(str(feet["left"]), str(feet["right"])), soles=soles,
        standing_pose=_numbers(raw.get("standing_pose", {}), f"{where}: standing_pose"),
        velocity_limits=velocity, effort_limits=effort, servo=servo,
        ignore_pairs=tuple(tuple(sorted(p)) for p in pairs), raw=raw,
    )
