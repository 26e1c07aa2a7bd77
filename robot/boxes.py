"""One collision box per link (the paper's bounding-box approach) and the pairs worth checking.

`fit_boxes` fits a box to each link's collision geometry — meshes, boxes, cylinders and spheres
alike: the link-frame axis-aligned box, or trimesh's oriented bounding box where that is at least
5 % smaller in volume. A box of a mesh is the box of its convex hull.

`select_pairs` keeps every pair with at least one box moved by the controlled joints except
- `adjacent`: a link and its geometric parent (the nearest ancestor that has a box);
- `ignored`: listed in the config's `[collision] ignore_pairs`;
- `standing`: the boxes overlap in the standing pose (python-fcl), which a robot in its own
  standing pose cannot avoid;
- `out of reach`: proved never to meet by `Reach` (no configuration within the limits brings
  them together).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import fcl
import numpy as np
import trimesh

if TYPE_CHECKING:
    from robot.model import RobotModel

#: An oriented box replaces the axis-aligned one only when it is this much smaller in volume.
OBB_GAIN = 0.95


@dataclass(frozen=True)
class LinkBox:
    """A box rigidly attached to `link`: centre `(3,)`, half extents `(3,)` and rotation
    `R_link_box (3, 3)` (its axes as columns) in the link frame."""

    link: str
    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    rotation: tuple[tuple[float, float, float], ...] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0),
                                                         (0.0, 0.0, 1.0))

    @property
    def axis_aligned(self) -> bool:
        return self.rotation == LinkBox.__dataclass_fields__["rotation"].default

    def T_link_box(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = np.asarray(self.rotation)
        T[:3, 3] = self.centre
        return T

    def corners(self) -> np.ndarray:
        """The 8 corners `(8, 3)` in the link frame."""
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        return (signs * np.asarray(self.half)) @ np.asarray(self.rotation).T + self.centre


def _points(kind: str, T: np.ndarray, data) -> np.ndarray:
    """Points `(M, 3)` in the link frame whose hull contains the geometry."""
    if kind == "mesh":
        local = np.asarray(data.convex_hull.vertices if len(data.vertices) > 8 else data.vertices)
    else:
        if kind == "box":
            half = np.asarray(data) / 2
        elif kind == "sphere":
            half = np.full(3, data)
        else:  # cylinder along its z
            half = np.array([data[0], data[0], data[1] / 2])
        signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        local = signs * half
    return local @ T[:3, :3].T + T[:3, 3]


def fit_box(link: str, items: list) -> LinkBox:
    """The box of one link's collision geometry (see the module docstring)."""
    pts = np.concatenate([_points(kind, T, data) for kind, T, data in items])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    aabb = LinkBox(link, tuple(float(x) for x in (lo + hi) / 2),
                   tuple(float(x) for x in (hi - lo) / 2))
    if len(pts) < 4:
        return aabb
    try:
        to_origin, extents = trimesh.bounds.oriented_bounds(pts)
    except Exception:  # degenerate (flat) point sets: the axis-aligned box is exact
        return aabb
    if np.prod(extents) >= OBB_GAIN * np.prod(hi - lo):
        return aabb
    T = np.linalg.inv(to_origin)  # T_link_box
    R = T[:3, :3]
    return LinkBox(link, tuple(float(x) for x in T[:3, 3]), tuple(float(x) for x in extents / 2),
                   tuple(tuple(float(x) for x in row) for row in R))


def fit_boxes(model: RobotModel) -> dict[str, LinkBox]:
    """`{link: LinkBox}` for every link with collision geometry, in URDF link order."""
    return {link: fit_box(link, model.collision[link]) for link in model.links
            if link in model.collision}


def fcl_object(box: LinkBox, T_world_link: np.ndarray) -> fcl.CollisionObject:
    """The python-fcl box at its world pose."""
    T = T_world_link @ box.T_link_box()
    return fcl.CollisionObject(fcl.Box(*(2 * np.asarray(box.half))),
                               fcl.Transform(T[:3, :3], T[:3, 3]))


def fcl_collide(a: LinkBox, Ta: np.ndarray, b: LinkBox, Tb: np.ndarray) -> bool:
    return fcl.collide(fcl_object(a, Ta), fcl_object(b, Tb), fcl.CollisionRequest(),
                       fcl.CollisionResult()) > 0


class Reach:
    """Conservative reach bounds: where can a link's box be, relative to another link?

    Take the nearest common ancestor link F of boxes A and B. A box rigidly attached to F (no
    controlled joint between them) has a fixed pose in F. Otherwise the box stays within the
    ball centred on the first controlled joint below F, of radius the sum of the joint-origin
    offsets below that joint plus the farthest box corner from the box's own link origin
    (triangle inequality; rotations preserve lengths). If the two regions cannot meet, the pair
    can never collide.
    """

    def __init__(self, model: RobotModel, standing: dict[str, np.ndarray]):
        self.model = model
        self.controlled = set(model.controlled)
        self.T = standing  # link poses in the standing pose (for the constant offsets)

    def path(self, link: str) -> list[str]:
        """Links from the root down to `link`, inclusive."""
        out = [link]
        while out[-1] in self.model.parent_joint:
            out.append(self.model.parent_joint[out[-1]].parent)
        return out[::-1]

    def region(self, box: LinkBox, frame: str) -> tuple[np.ndarray, float, bool]:
        """(centre in `frame`, radius, rigid) bounding where `box` can be relative to `frame`."""
        joint = self.model.parent_joint
        path = self.path(box.link)
        below = path[path.index(frame) + 1:]
        moving = [k for k, link in enumerate(below) if joint[link].name in self.controlled]
        T_frame_inv = np.linalg.inv(self.T[frame])
        corners = box.corners()
        if not moving:  # rigid in `frame`: its (constant) corners, as a ball around them
            T = T_frame_inv @ self.T[box.link]
            pts = corners @ T[:3, :3].T + T[:3, 3]
            centre = pts.mean(axis=0)
            return centre, float(np.linalg.norm(pts - centre, axis=1).max()), True
        first = below[moving[0]]
        pivot = (T_frame_inv @ self.T[first])[:3, 3]  # the first controlled joint's origin
        radius = sum(float(np.linalg.norm(joint[link].origin[:3, 3]))
                     for link in below[moving[0] + 1:])
        radius += float(np.linalg.norm(corners, axis=1).max())
        return pivot, radius, False

    def out_of_reach(self, a: LinkBox, b: LinkBox) -> bool:
        pa, pb = self.path(a.link), self.path(b.link)
        common = [x for x, y in zip(pa, pb, strict=False) if x == y][-1]
        (ca, ra, rigid_a), (cb, rb, rigid_b) = self.region(a, common), self.region(b, common)
        if rigid_a and rigid_b:
            return True  # constant relative pose, free in the standing pose: always free
        return float(np.linalg.norm(ca - cb)) > ra + rb


def geometric_parent(model: RobotModel, link: str) -> str | None:
    """The nearest ancestor of `link` that has a collision box (None at the root)."""
    p = model.parent_joint[link].parent if link in model.parent_joint else None
    while p is not None and p not in model.boxes:
        p = model.parent_joint[p].parent if p in model.parent_joint else None
    return p


def select_pairs(model: RobotModel) -> tuple[list[tuple[str, str]], dict[tuple[str, str], str]]:
    """The checked pairs (in link order) and `{excluded pair: reason}` (module docstring)."""
    boxes, moving = model.boxes, model.moving_links
    ignored = {tuple(sorted(p)) for p in model.config.ignore_pairs}
    unknown = sorted({x for p in ignored for x in p} - set(model.links))
    if unknown:
        from robot.urdf import RobotDescriptionError

        raise RobotDescriptionError(f"robot config {model.config.path}: collision.ignore_pairs "
                                    f"names {unknown}, which are not links of the URDF")
    standing = model.link_poses()
    reach = Reach(model, standing)
    checked: list[tuple[str, str]] = []
    excluded: dict[tuple[str, str], str] = {}
    for a, b in itertools.combinations(boxes, 2):
        if a not in moving and b not in moving:
            continue
        key = tuple(sorted((a, b)))
        if geometric_parent(model, a) == b or geometric_parent(model, b) == a:
            excluded[key] = "adjacent"
        elif key in ignored:
            excluded[key] = "ignored"
        elif fcl_collide(boxes[a], standing[a], boxes[b], standing[b]):
            excluded[key] = "standing"
        elif reach.out_of_reach(boxes[a], boxes[b]):
            excluded[key] = "out of reach"
        else:
            checked.append((a, b))
    return checked, excluded
