"""`RobotModel`: a humanoid built from its URDF and its config, the one object the rest reads.

It holds plain Python and numpy data (no torch): the kinematic tree (every joint's origin, axis,
type and limits), the controlled joints in action order with their position and velocity
limits, the standing pose of every joint (held joints stay there), the hand and spine points,
the masses and inertias, a collision box per link and the checked box pairs
(`robot.boxes`), the support polygon, the world frame and the control period.

World frame: origin on the ground midway between the two sole centres in the standing pose,
z up (from the soles towards the base, snapped to the nearest base axis when within 2 degrees),
y to the robot's left (from the right sole centre to the left one), x forward (y x z); metres
and radians. The base (the URDF's root link) is fixed in it at `T_world_base`.

Soles: the footprint of each foot's collision geometry (every point within `SOLE_BAND` of the
lowest one, as a convex polygon), or explicit rectangles from the config.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, QhullError

from robot.config import Point, RobotConfig, load_config
from robot.urdf import RobotDescriptionError, UrdfSource

#: Points of a foot's collision geometry within this height of its lowest point (m) form its
#: footprint on the ground.
SOLE_BAND = 0.002
#: A controlled joint's velocity limit above this (rad/s) is reported as a likely placeholder.
MAX_VELOCITY = 50.0
#: The two soles' lowest points may differ in height by at most this (m) in the standing pose.
SOLE_LEVEL_TOLERANCE = 0.001
#: A footprint smaller than this (m^2) is no sole (a rounded or point-like foot).
MIN_SOLE_AREA = 1e-4
#: Snap the up and left axes to a base axis when they are within this angle of it (rad).
AXIS_SNAP = math.radians(2.0)


@dataclass(frozen=True)
class Joint:
    """A URDF joint. `origin (4, 4)` is T_parent_joint; `axis (3,)` unit, in the joint frame."""

    name: str
    type: str  # revolute | continuous | prismatic | fixed
    parent: str
    child: str
    origin: np.ndarray
    axis: np.ndarray
    lower: float
    upper: float
    velocity: float
    effort: float
    mimic: tuple[str, float, float] | None = None  # (master, multiplier, offset)

    @property
    def movable(self) -> bool:
        return self.type != "fixed"


@dataclass(frozen=True)
class Inertial:
    """Mass (kg), centre of mass `com (3,)` and inertia `(3, 3)` about it, in the link frame."""

    mass: float
    com: np.ndarray
    inertia: np.ndarray


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation matrix `(3, 3)` of `angle` about the unit `axis` (Rodrigues)."""
    x, y, z = axis
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]], dtype=float)
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def joint_motion(joint: Joint, angle: float) -> np.ndarray:
    """T_joint_child `(4, 4)` of a joint at `angle` (rad, or m for a prismatic joint)."""
    T = np.eye(4)
    if joint.type in ("revolute", "continuous"):
        T[:3, :3] = rotation(joint.axis, angle)
    elif joint.type == "prismatic":
        T[:3, 3] = joint.axis * angle
    return T


def _snap(v: np.ndarray) -> np.ndarray:
    """`v` (unit) replaced by the nearest signed base axis when within AXIS_SNAP of it."""
    k = int(np.abs(v).argmax())
    if math.acos(min(1.0, abs(float(v[k])))) < AXIS_SNAP:
        out = np.zeros(3)
        out[k] = math.copysign(1.0, v[k])
        return out
    return v / np.linalg.norm(v)


def _hull(points: np.ndarray) -> np.ndarray | None:
    """Convex hull vertices `(V, 2)` counter-clockwise, or None when degenerate."""
    try:
        hull = ConvexHull(points)
    except (QhullError, ValueError):
        return None
    return points[hull.vertices]  # scipy gives 2-D hulls counter-clockwise


def polygon_area(vertices: np.ndarray) -> float:
    x, y = vertices[:, 0], vertices[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def polygon_centroid(vertices: np.ndarray) -> np.ndarray:
    x, y = vertices[:, 0], vertices[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    a = cross.sum() / 2
    return np.array([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]) \
        / (6 * a)


class RobotModel:
    """A standing humanoid: URDF + config (see the module docstring).

    Build it with `robot.load_robot(name_or_config_path)`. Arrays are float64 numpy; joint
    vectors are in `controlled` order unless named otherwise."""

    def __init__(self, config: RobotConfig):
        self.config = config
        self.name = config.name
        self.source = UrdfSource(config.urdf, config.package_root)
        self.urdf_path = self.source.path
        self.control_dt = config.control_dt
        where = f"URDF {self.urdf_path}"
        self._read_tree(where)
        self._read_joints(where)
        self._read_points(where)
        self._read_inertials(where)
        self._read_geometry()
        self._place_in_world(where)
        from robot.boxes import fit_boxes, select_pairs

        self.boxes = fit_boxes(self)
        self.pairs, self.excluded_pairs = select_pairs(self)
        self.hash = hashlib.sha256(self.urdf_path.read_bytes() + json.dumps(
            config.hash_payload(), sort_keys=True).encode()).hexdigest()

    def __repr__(self) -> str:
        return (f"RobotModel({self.name!r}: {self.n} controlled joints of {len(self.movable)}, "
                f"{len(self.boxes)} boxes, {len(self.pairs)} checked pairs)")

    # --- construction ---------------------------------------------------------------------
    def _read_tree(self, where: str) -> None:
        import yourdfpy

        try:
            urdf = yourdfpy.URDF.load(io.StringIO(self.source.clean_text()),
                                      build_scene_graph=False, load_meshes=False)
        except RobotDescriptionError:
            raise
        except Exception as exc:  # lxml / yourdfpy raise many types for a bad document
            raise RobotDescriptionError(f"{where} is malformed: {exc}") from exc
        self.urdf = urdf
        children = {j.child for j in urdf.joint_map.values()}
        roots = [name for name in urdf.link_map if name not in children]
        if len(roots) != 1:
            raise RobotDescriptionError(f"{where}: expected one root link, found {roots}")
        self.base_link = roots[0]
        mimic = self.source.mimic_joints()
        self.joints: dict[str, Joint] = {}
        for name, j in urdf.joint_map.items():
            if j.type not in ("revolute", "continuous", "prismatic", "fixed"):
                raise RobotDescriptionError(f"{where}: joint {name!r} has type {j.type!r}; only "
                                            "revolute, continuous, prismatic and fixed joints "
                                            "are supported below the base")
            limit = j.limit
            axis = np.asarray(j.axis if j.axis is not None else (1.0, 0.0, 0.0), dtype=float)
            if j.type != "fixed":
                norm = float(np.linalg.norm(axis))
                if norm < 1e-9:
                    raise RobotDescriptionError(f"{where}: joint {name!r} has a zero axis")
                axis = axis / norm
            self.joints[name] = Joint(
                name=name, type=j.type, parent=j.parent, child=j.child,
                origin=np.asarray(j.origin if j.origin is not None else np.eye(4), dtype=float),
                axis=axis,
                lower=float(limit.lower) if limit is not None and limit.lower is not None
                else -math.inf,
                upper=float(limit.upper) if limit is not None and limit.upper is not None
                else math.inf,
                velocity=float(limit.velocity or 0.0) if limit is not None else 0.0,
                effort=float(limit.effort or 0.0) if limit is not None else 0.0,
                mimic=mimic.get(name))
        self.parent_joint: dict[str, Joint] = {j.child: j for j in self.joints.values()}
        self.links: tuple[str, ...] = tuple(urdf.link_map)
        self.movable: tuple[str, ...] = tuple(n for n, j in self.joints.items() if j.movable)

    def _read_joints(self, where: str) -> None:
        cfg = self.config
        cw = f"robot config {cfg.path}"
        unknown = [n for n in cfg.controlled_joints if n not in self.joints]
        if unknown:
            raise RobotDescriptionError(f"{cw}: controlled_joints {unknown} are not joints of "
                                        f"{self.urdf_path} (its movable joints: "
                                        f"{list(self.movable)})")
        for name in cfg.controlled_joints:
            j = self.joints[name]
            if j.type == "continuous":
                raise RobotDescriptionError(f"{where}: controlled joint {name!r} is continuous "
                                            "(no limits); the action needs position limits")
            if j.type != "revolute":
                raise RobotDescriptionError(f"{where}: controlled joint {name!r} is {j.type}; "
                                            "only revolute joints can be controlled")
            if j.mimic is not None:
                raise RobotDescriptionError(f"{where}: controlled joint {name!r} mimics "
                                            f"{j.mimic[0]!r}; control its master instead")
            if not j.lower < j.upper:
                raise RobotDescriptionError(f"{where}: joint {name!r} has limits [{j.lower}, "
                                            f"{j.upper}]; give it <limit lower= upper=>")
        for name, j in self.joints.items():
            if j.mimic is not None and j.mimic[0] in cfg.controlled_joints:
                raise RobotDescriptionError(f"{where}: joint {name!r} mimics the controlled joint "
                                            f"{j.mimic[0]!r}; mimic joints that follow a "
                                            "controlled joint are not supported")
        bad = [n for n in cfg.standing_pose if n not in self.movable]
        if bad:
            raise RobotDescriptionError(f"{cw}: standing_pose names {bad}, which are not movable "
                                        f"joints of {self.urdf_path}")
        self.controlled: tuple[str, ...] = cfg.controlled_joints
        self.n = len(self.controlled)
        self.held: tuple[str, ...] = tuple(n for n in self.movable if n not in self.controlled)
        pose = {}
        for name in self.movable:
            j = self.joints[name]
            if j.mimic is not None:
                continue
            angle = cfg.standing_pose.get(name, 0.0)
            if not j.lower - 1e-9 <= angle <= j.upper + 1e-9:
                raise RobotDescriptionError(
                    f"{cw}: standing_pose {name} = {angle} is outside its limits [{j.lower}, "
                    f"{j.upper}]" + ("" if name in cfg.standing_pose else
                                     "; 0 is not allowed here, give it a standing angle"))
            pose[name] = angle
        for name in self.movable:
            j = self.joints[name]
            if j.mimic is not None:
                master, mult, off = j.mimic
                pose[name] = mult * pose[master] + off
        self.standing: dict[str, float] = pose
        self.lower = np.array([self.joints[n].lower for n in self.controlled])
        self.upper = np.array([self.joints[n].upper for n in self.controlled])
        for key, allowed, what in (("velocity_limits", self.controlled, "controlled"),
                                   ("effort_limits", self.movable, "movable")):
            bad = sorted(set(getattr(cfg, key)) - set(allowed))
            if bad:
                raise RobotDescriptionError(f"{cw}: [{key}] names {bad}, which are not {what} "
                                            f"joints (those: {list(allowed)})")
        velocity = []
        for n in self.controlled:
            v = cfg.velocity_limits.get(n, self.joints[n].velocity)
            if not v > 0:
                raise RobotDescriptionError(f"{where}: joint {n!r} has no velocity limit; add "
                                            f"`{n} = <rad/s>` to [velocity_limits] in {cfg.path}")
            velocity.append(v)
        self.velocity = np.array(velocity)
        self.effort = {n: cfg.effort_limits.get(n, self.joints[n].effort) for n in self.movable}
        self.q_standing = np.array([pose[n] for n in self.controlled])

    def _read_points(self, where: str) -> None:
        cfg = self.config
        cw = f"robot config {cfg.path}"
        for label, point in (("hands.left", cfg.hands[0]), ("hands.right", cfg.hands[1]),
                             ("spine", cfg.spine)):
            if point.link not in self.links:
                raise RobotDescriptionError(f"{cw}: {label}.link {point.link!r} is not a link of "
                                            f"{self.urdf_path}")
        for foot in cfg.feet:
            if foot not in self.links:
                raise RobotDescriptionError(f"{cw}: feet link {foot!r} is not a link of "
                                            f"{self.urdf_path}")
        self.hands: tuple[Point, Point] = cfg.hands
        self.spine: Point = cfg.spine
        self.feet: tuple[str, str] = cfg.feet
        for label, point in (("hands.left", cfg.hands[0]), ("hands.right", cfg.hands[1])):
            if not set(self.controlled) & set(self.joints_above(point.link)):
                raise RobotDescriptionError(f"{cw}: {label} ({point.link}) is moved by none of "
                                            "the controlled joints")
        for foot in cfg.feet:
            moving = set(self.controlled) & set(self.joints_above(foot))
            if moving:
                raise RobotDescriptionError(f"{cw}: foot {foot!r} is moved by controlled joints "
                                            f"{sorted(moving)}; the feet must stay on the ground")

    def _read_inertials(self, where: str) -> None:
        self.inertials: dict[str, Inertial] = {}
        for name, link in self.urdf.link_map.items():
            inertial = link.inertial
            mass = float(inertial.mass) if inertial is not None and inertial.mass else 0.0
            if mass <= 0:
                if link.visuals or link.collisions:
                    raise RobotDescriptionError(
                        f"{where}: link {name!r} has geometry but no mass (<inertial><mass "
                        "value=...>); the ZMP needs every body's mass: add its <inertial>")
                continue
            T = np.asarray(inertial.origin if inertial.origin is not None else np.eye(4))
            I_local = np.asarray(inertial.inertia if inertial.inertia is not None
                                 else np.zeros((3, 3)), dtype=float)
            self.inertials[name] = Inertial(mass, T[:3, 3].copy(),
                                            T[:3, :3] @ I_local @ T[:3, :3].T)
        self.total_mass = float(sum(x.mass for x in self.inertials.values()))

    def _read_geometry(self) -> None:
        """Collision geometry per link as (kind, T_link_geom (4, 4), data): kind 'box' (size
        (3,)), 'sphere' (radius), 'cylinder' (radius, length) or 'mesh' (trimesh.Trimesh in
        the geometry's frame)."""
        self.collision: dict[str, list[tuple[str, np.ndarray, object]]] = {}
        for name, link in self.urdf.link_map.items():
            items = []
            for c in link.collisions:
                T = np.asarray(c.origin if c.origin is not None else np.eye(4), dtype=float)
                g = c.geometry
                if g.box is not None:
                    items.append(("box", T, np.asarray(g.box.size, dtype=float)))
                elif g.sphere is not None:
                    items.append(("sphere", T, float(g.sphere.radius)))
                elif g.cylinder is not None:
                    items.append(("cylinder", T, (float(g.cylinder.radius),
                                                  float(g.cylinder.length))))
                elif g.mesh is not None:
                    items.append(("mesh", T, self._load_mesh(g.mesh.filename, g.mesh.scale,
                                                             name)))
            if items:
                self.collision[name] = items

    def _load_mesh(self, filename: str, scale, link: str) -> trimesh.Trimesh:
        path = Path(filename)  # clean_text() already resolved it
        try:
            mesh = trimesh.load(str(path), force="mesh")
        except Exception as exc:
            raise RobotDescriptionError(f"URDF {self.urdf_path}: link {link!r}: cannot read mesh "
                                        f"{path} ({type(exc).__name__}: {exc}); STL, OBJ and DAE "
                                        "(with pycollada) are supported") from exc
        if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) == 0:
            raise RobotDescriptionError(f"URDF {self.urdf_path}: link {link!r}: mesh {path} is "
                                        "empty")
        if scale is not None:
            mesh = mesh.copy()
            mesh.apply_scale(np.broadcast_to(np.asarray(scale, dtype=float), (3,)))
        return mesh

    def _place_in_world(self, where: str) -> None:
        cfg = self.config
        cw = f"robot config {cfg.path}"
        T_base = self.link_poses_base(self.standing)
        down = 0.5 * (T_base[self.feet[0]][:3, 3] + T_base[self.feet[1]][:3, 3])
        if np.linalg.norm(down) < 1e-6:
            raise RobotDescriptionError(f"{cw}: the feet are at the base origin; cannot tell up")
        up = _snap(-down / np.linalg.norm(down))
        # a provisional frame (e1, e2, up) of the ground plane, base coordinates
        e1 = np.cross(up, np.eye(3)[int(np.abs(up).argmin())])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(up, e1)
        if cfg.soles is None:
            points = [self._footprint_points(f, T_base[f], up) for f in self.feet]
            lows = [float((p @ up).min()) for p in points]
            if abs(lows[0] - lows[1]) > SOLE_LEVEL_TOLERANCE:
                raise RobotDescriptionError(
                    f"{cw}: in the standing pose the feet's lowest points differ in height by "
                    f"{abs(lows[0] - lows[1]) * 1000:.1f} mm; fix the standing pose of the legs")
            ground = min(lows)
            soles_2d = [p[p @ up <= ground + SOLE_BAND] @ np.stack([e1, e2]).T for p in points]
        else:
            centres = [T_base[f][:3, :3] @ np.asarray(s.centre) + T_base[f][:3, 3]
                       for f, s in zip(self.feet, cfg.soles, strict=True)]
            ground = float(np.mean([c @ up for c in centres]))
            soles_2d = [np.array([[c @ e1, c @ e2]]) for c in centres]
        hulls = [_hull(s) if len(s) >= 3 else None for s in soles_2d]
        centres_2d = [polygon_centroid(h) if h is not None and polygon_area(h) >= MIN_SOLE_AREA
                      else s.mean(axis=0) for h, s in zip(hulls, soles_2d, strict=True)]
        centres = [c[0] * e1 + c[1] * e2 + ground * up for c in centres_2d]
        across = centres[0] - centres[1]
        if np.linalg.norm(across) < 1e-3:
            raise RobotDescriptionError(f"{cw}: the two soles are less than 1 mm apart")
        left = _snap(across / np.linalg.norm(across))
        if abs(float(left @ up)) > 1e-9:  # snapped to an axis that is not level
            left = across / np.linalg.norm(across)
        forward = np.cross(left, up)
        R = np.stack([forward, left, up])  # rows: the world axes in base coordinates
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = -R @ (0.5 * (centres[0] + centres[1]))
        T[np.abs(T) < 1e-15] = 0.0
        self.T_world_base = T
        polygons = []
        for k, foot in enumerate(self.feet):
            if cfg.soles is None:
                world = points[k] @ R.T + T[:3, 3]
                sole = world[world[:, 2] <= world[:, 2].min() + SOLE_BAND][:, :2]
            else:
                c = (T[:3, :3] @ centres[k] + T[:3, 3])[:2]
                hx, hy = cfg.soles[k].half_extents
                sole = np.array([c + (sx * hx, sy * hy)
                                 for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
            poly = _hull(sole) if len(sole) >= 3 else None
            if poly is None or polygon_area(poly) < MIN_SOLE_AREA:
                raise RobotDescriptionError(
                    f"{cw}: foot {foot!r}: its collision geometry touches the ground over less "
                    f"than {MIN_SOLE_AREA * 1e4:.0f} cm^2 in the standing pose (a rounded or "
                    "point-like sole); give explicit soles: [feet] left_sole = { centre = "
                    "[x, y, z], half_extents = [hx, hy] } (and right_sole), in the foot frame")
            polygons.append(poly)
        self.sole_polygons: tuple[np.ndarray, np.ndarray] = (polygons[0], polygons[1])
        self.sole_centres = np.array([[*polygon_centroid(p), 0.0] for p in polygons])
        self.support_polygon: np.ndarray = _hull(np.concatenate(polygons))
        margin = self.standing_margin()
        if margin <= 0:
            raise RobotDescriptionError(f"{cw}: the standing pose is not statically stable (its "
                                        f"CoM lies {-margin * 1000:.1f} mm outside the support "
                                        "polygon); fix the standing pose")

    def _footprint_points(self, foot: str, T_base_foot: np.ndarray, up: np.ndarray
                          ) -> np.ndarray:
        """Points `(M, 3)` (base frame) of the foot's collision geometry that can touch the
        ground (`up (3,)` in the base frame): box corners, mesh vertices, the lowest point of
        each sphere, a cylinder's rim."""
        items = self.collision.get(foot)
        if not items:
            raise RobotDescriptionError(
                f"robot config {self.config.path}: foot {foot!r} has no collision geometry; give "
                "explicit soles ([feet] left_sole / right_sole)")
        pts = []
        for kind, T_link_geom, data in items:
            T = T_base_foot @ T_link_geom
            if kind == "sphere":
                pts.append((T[:3, 3] - data * up)[None])
                continue
            if kind == "box":
                local = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                  for sz in (-1, 1)]) * (np.asarray(data) / 2)
            elif kind == "cylinder":
                mesh = trimesh.creation.cylinder(radius=data[0], height=data[1], sections=64)
                local = mesh.vertices
            else:
                local = np.asarray(data.vertices)
            pts.append(local @ T[:3, :3].T + T[:3, 3])
        return np.concatenate(pts)

    def base_origin_xml(self) -> tuple[str, str]:
        """The base's world pose as URDF `<origin>` attributes (xyz, rpy)."""
        from scipy.spatial.transform import Rotation

        T = self.T_world_base
        rpy = Rotation.from_matrix(T[:3, :3]).as_euler("xyz")  # extrinsic: URDF's convention
        return " ".join(repr(float(x)) for x in T[:3, 3]), " ".join(repr(float(x)) for x in rpy)

    # --- kinematics (float64, numpy; the standing pose and tools, not hot paths) -----------
    def joints_above(self, link: str) -> list[str]:
        """Names of the joints from the base down to `link` (root first)."""
        out = []
        while link in self.parent_joint:
            j = self.parent_joint[link]
            out.append(j.name)
            link = j.parent
        return out[::-1]

    def full_pose(self, q: np.ndarray | None = None) -> dict[str, float]:
        """Angles of every movable joint: the standing pose with the controlled joints at
        `q (n,)` (mimic joints follow their masters)."""
        pose = dict(self.standing)
        if q is not None:
            pose.update(zip(self.controlled, (float(x) for x in q), strict=True))
            for name in self.movable:
                j = self.joints[name]
                if j.mimic is not None:
                    master, mult, off = j.mimic
                    pose[name] = mult * pose[master] + off
        return pose

    def link_poses_base(self, pose: dict[str, float]) -> dict[str, np.ndarray]:
        """T_base_link `(4, 4)` of every link for the joint angles `pose`."""
        out = {self.base_link: np.eye(4)}
        pending = [self.base_link]
        children: dict[str, list[Joint]] = {}
        for j in self.joints.values():
            children.setdefault(j.parent, []).append(j)
        while pending:
            link = pending.pop()
            for j in children.get(link, []):
                out[j.child] = out[link] @ j.origin @ joint_motion(j, pose.get(j.name, 0.0))
                pending.append(j.child)
        return out

    def link_poses(self, q: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """T_world_link `(4, 4)` of every link with the controlled joints at `q (n,)` (default:
        the standing pose)."""
        return {k: self.T_world_base @ v for k, v in
                self.link_poses_base(self.full_pose(q)).items()}

    def world_to_base(self, points: np.ndarray) -> np.ndarray:
        """Points `(..., 3)` from the world frame to the base (URDF root link) frame, the
        frame a robot's own software usually works in."""
        T = np.linalg.inv(self.T_world_base)
        return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]

    def base_to_world(self, points: np.ndarray) -> np.ndarray:
        """Points `(..., 3)` from the base frame to the world frame (goals for the solvers)."""
        T = self.T_world_base
        return np.asarray(points, dtype=float) @ T[:3, :3].T + T[:3, 3]

    def all_joints(self, q: np.ndarray) -> np.ndarray:
        """Configurations `(..., n)` of the controlled joints -> `(..., J)` of every movable
        joint in `self.movable` order, the held ones at the standing pose (mimic joints
        following their masters): what a hardware or ROS controller is sent."""
        q = np.asarray(q, dtype=float)
        flat = q.reshape(-1, self.n)
        out = np.array([[pose[name] for name in self.movable]
                        for pose in (self.full_pose(row) for row in flat)])
        return out.reshape(*q.shape[:-1], len(self.movable))

    def point_world(self, point: Point, poses: dict[str, np.ndarray]) -> np.ndarray:
        T = poses[point.link]
        return T[:3, :3] @ np.asarray(point.offset) + T[:3, 3]

    def com(self, poses: dict[str, np.ndarray]) -> np.ndarray:
        """Whole-body centre of mass `(3,)` from link poses."""
        moment = sum(x.mass * (poses[k][:3, :3] @ x.com + poses[k][:3, 3])
                     for k, x in self.inertials.items())
        return moment / self.total_mass

    def standing_margin(self) -> float:
        """Signed distance (m, + inside) of the standing CoM's ground projection to the
        support polygon's edge."""
        c = self.com(self.link_poses())[:2]
        v = self.support_polygon
        e = np.roll(v, -1, axis=0) - v
        inward = np.stack([-e[:, 1], e[:, 0]], -1) / np.linalg.norm(e, axis=1, keepdims=True)
        return float(((c - v) * inward).sum(-1).min())

    # --- derived facts --------------------------------------------------------------------
    @cached_property
    def joint_groups(self) -> dict[str, tuple[str, ...]]:
        """Controlled joints by role: `shared` (move both hands: the torso), `left` and
        `right` (one hand each, the arms), and `held` (every other movable joint)."""
        above = [set(self.joints_above(p.link)) for p in self.hands]
        return {"shared": tuple(n for n in self.controlled if n in above[0] and n in above[1]),
                "left": tuple(n for n in self.controlled if n in above[0] and n not in above[1]),
                "right": tuple(n for n in self.controlled if n in above[1] and n not in above[0]),
                "held": self.held}

    @cached_property
    def moving_links(self) -> frozenset[str]:
        """Links moved by at least one controlled joint."""
        controlled = set(self.controlled)
        return frozenset(link for link in self.links
                         if controlled & set(self.joints_above(link)))

    @cached_property
    def arm_reach(self) -> float:
        """An upper bound (m) on how far either hand point can be from the spine point: the
        joint offsets on the way from their nearest common link plus the offsets (triangle
        inequality; rotations keep lengths). Scales lengths across robots."""
        out = 0.0
        spine_path = self.joints_above(self.spine.link)
        for hand in self.hands:
            path = self.joints_above(hand.link)
            common = 0
            while common < min(len(path), len(spine_path)) and path[common] == spine_path[common]:
                common += 1
            length = sum(float(np.linalg.norm(self.joints[j].origin[:3, 3]))
                         for j in path[common:] + spine_path[common:])
            out = max(out, length + float(np.linalg.norm(hand.offset))
                      + float(np.linalg.norm(self.spine.offset)))
        return out

    def origin_reach(self, point) -> float:
        """An upper bound (m) on how far `point` (a link and an offset in it: a hand, the spine
        point) can be from the world origin: the base's distance from it, plus every joint
        offset from the base to the point's link, plus the point's offset (triangle
        inequality; rotations keep lengths)."""
        base = float(np.linalg.norm(self.T_world_base[:3, 3]))
        return base + sum(float(np.linalg.norm(self.joints[j].origin[:3, 3]))
                          for j in self.joints_above(point.link)) \
            + float(np.linalg.norm(point.offset))

    @cached_property
    def hand_reach(self) -> float:
        """`origin_reach` of the farther-reaching hand (m): goals beyond it are refused."""
        return max(self.origin_reach(hand) for hand in self.hands)

    @cached_property
    def limit_warnings(self) -> list[str]:
        """Limits that look like a URDF's placeholders (some publish 50000 for unknown ones):
        controlled joints faster than MAX_VELOCITY, and efforts above 10x the torque of the
        whole robot's weight at the arm reach (the MuJoCo servos' gains scale with them)."""
        out = []
        for name, v in zip(self.controlled, self.velocity, strict=True):
            if v > MAX_VELOCITY:
                out.append(f"joint {name!r}: velocity limit {v:g} rad/s looks like a placeholder;"
                           f" give `{name} = <rad/s>` in [velocity_limits]")
        torque = 10.0 * self.total_mass * 9.81 * self.arm_reach
        big = [n for n in self.movable if self.effort[n] > torque]
        if big:
            names = ", ".join(big[:4]) + (f" and {len(big) - 4} more" if len(big) > 4 else "")
            out.append(f"joints {names}: effort limits up to {max(self.effort[n] for n in big):g} "
                       f"N m, above 10x the robot's weight at its arm reach ({torque:.0f} N m), "
                       "look like placeholders; the MuJoCo servos scale with them, so give real "
                       "ones in [effort_limits] (N m) before the transfer test")
        return out

    def describe(self) -> str:
        """A human-readable summary (joint groups, limits, boxes, pairs, the standing margin)."""
        g = self.joint_groups
        lines = [f"robot {self.name}: {self.urdf_path}",
                 f"  hash {self.hash[:16]}…, mass {self.total_mass:.3f} kg, control period "
                 f"{self.control_dt} s, base link {self.base_link!r}",
                 f"  controlled joints ({self.n}; observation {self.n + 17}, action {self.n}):"]
        for role in ("shared", "left", "right"):
            lines.append(f"    {role:6s} {', '.join(g[role]) or '-'}")
        lines.append(f"  held at the standing pose ({len(g['held'])}): {', '.join(g['held'])}")
        for name, lo, hi, v in zip(self.controlled, self.lower, self.upper, self.velocity,
                                   strict=True):
            lines.append(f"    {name:28s} [{lo:+.3f}, {hi:+.3f}] rad, {v:.2f} rad/s, standing "
                         f"{self.standing[name]:+.3f}")
        lines.append(f"  hands: {self.hands[0]} / {self.hands[1]}; spine: {self.spine}")
        lines.append(f"  arm reach bound {self.arm_reach:.3f} m")
        lines.append(f"  feet {self.feet}: support polygon {len(self.support_polygon)} vertices, "
                     f"{polygon_area(self.support_polygon) * 1e4:.1f} cm^2; standing ZMP margin "
                     f"{self.standing_margin() * 1000:.1f} mm")
        lines.append(f"  {len(self.boxes)} collision boxes, {len(self.pairs)} checked pairs "
                     f"({len(self.excluded_pairs)} pairs excluded: "
                     + ", ".join(f"{k} {v}" for k, v in self._exclusion_counts().items()) + ")")
        lines += [f"  warning: {w}" for w in self.limit_warnings]
        return "\n".join(lines)

    def _exclusion_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for reason in self.excluded_pairs.values():
            counts[reason] = counts.get(reason, 0) + 1
        return counts


_CACHE: dict[tuple[str, float], RobotModel] = {}


def build(config_path: Path | str) -> RobotModel:
    """The RobotModel of a config file (cached per path and modification time: building
    fits boxes to meshes and proves pairs out of reach, about a second)."""
    path = Path(config_path).absolute()
    if not path.is_file():
        raise RobotDescriptionError(f"robot config {path} not found")
    key = (str(path), path.stat().st_mtime)
    if key not in _CACHE:
        _CACHE[key] = RobotModel(load_config(path))
    return _CACHE[key]
