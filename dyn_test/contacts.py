"""Contact-derived quantities of one MuJoCo state: centre of pressure, self-contacts, falls.

All functions read `mujoco.MjModel` / `mujoco.MjData` after a step or `mj_forward` (so that
the contact list and the constraint forces belong together) and use `dyn_test.scene.SceneIndex`
for the addresses. World frame as everywhere (docs/design.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from scipy.spatial import ConvexHull

from dyn_test.scene import SceneIndex
from kin_train.api import polygon_margin


@dataclass
class FootForces:
    """Ground reaction on the soles: total normal force (N) and the moments that give the
    centre of pressure, `cop = moment_xy / normal`."""

    normal: float  # N, sum of the vertical contact-force components on both feet
    moment_xy: np.ndarray  # (2,) sum of fz * (x, y) over the foot contacts, N m

    @property
    def cop(self) -> np.ndarray:
        """(2,) centre of pressure, world x-y; NaN when the feet carry no load."""
        if self.normal <= 1e-9:
            return np.full(2, np.nan)
        return self.moment_xy / self.normal


def foot_forces(model: mujoco.MjModel, data: mujoco.MjData, idx: SceneIndex,
                is_foot: np.ndarray | None = None) -> FootForces:
    """Sum the floor-foot contact forces (mj_contactForce) of the current contact list.

    The floor is the plane z = 0, so each contact force acts at its contact point on the
    ground and the CoP of the vertical components is the ZMP of the ground reaction.
    `is_foot (ngeom,)` bool is an optional precomputed lookup of the foot geoms."""
    ncon = data.ncon
    if ncon == 0:
        return FootForces(0.0, np.zeros(2))
    if is_foot is None:
        is_foot = np.zeros(model.ngeom, dtype=bool)
        is_foot[idx.foot_geoms] = True
    contact = data.contact
    geom = contact.geom[:ncon]
    floor = idx.floor_geom
    other = np.where(geom[:, 0] == floor, geom[:, 1], geom[:, 0])
    rows = np.flatnonzero(((geom[:, 0] == floor) | (geom[:, 1] == floor)) & is_foot[other]
                          & (contact.efc_address[:ncon] >= 0))
    if rows.size == 0:
        return FootForces(0.0, np.zeros(2))
    local = np.zeros((rows.size, 6))
    for k, i in enumerate(rows):
        mujoco.mj_contactForce(model, data, int(i), local[k])
    frame = contact.frame[rows].reshape(-1, 3, 3)  # rows: normal, tangent 1, tangent 2 (world)
    fz = np.abs(np.einsum("ka,ka->k", frame[:, :, 2], local[:, :3]))
    return FootForces(float(fz.sum()), fz @ contact.pos[rows, :2])


def sole_corners(data: mujoco.MjData, idx: SceneIndex) -> np.ndarray:
    """(V, 2) world x-y vertices of both sole polygons at the feet's current poses."""
    out = []
    for body, local in zip(idx.foot_bodies, idx.sole_local, strict=True):
        R = data.xmat[body].reshape(3, 3)
        out.append(local @ R.T + data.xpos[body])
    return np.concatenate(out)[:, :2]


def support_polygon(data: mujoco.MjData, idx: SceneIndex) -> np.ndarray:
    """(V, 2) counter-clockwise convex hull of both soles where they are now (equal to the
    kinematic model's `polygon` while the feet stay where they stood)."""
    corners = sole_corners(data, idx)
    return corners[ConvexHull(corners).vertices]


def cop_margin(cop: np.ndarray, polygon: np.ndarray) -> float:
    """Signed distance (m) of the CoP to the support polygon's boundary, + inside; -inf when
    there is no CoP (no load on the feet). Same function as the kinematic model's ZMP margin."""
    if not np.all(np.isfinite(cop)):
        return -np.inf
    m = polygon_margin(torch.as_tensor(cop, dtype=torch.float64)[None],
                       torch.as_tensor(polygon, dtype=torch.float64))
    return float(m[0])


@dataclass(frozen=True)
class ContactSets:
    """Geom-pair lookup for classifying contacts, built once per model."""

    checked: np.ndarray  # (ngeom, ngeom) bool: robot geom pairs of the kinematic checked pairs
    robot: np.ndarray  # (ngeom,) bool: colliding robot geoms
    foot: np.ndarray  # (ngeom,) bool: geoms of the two feet
    floor: int

    @classmethod
    def build(cls, model: mujoco.MjModel, idx: SceneIndex,
              checked_pairs: list[tuple[str, str]]) -> ContactSets:
        body_of = {model.body(model.geom_bodyid[g]).name: [] for g in idx.robot_geoms}
        for g in idx.robot_geoms:
            body_of[model.body(model.geom_bodyid[g]).name].append(g)
        checked = np.zeros((model.ngeom, model.ngeom), dtype=bool)
        for a, b in checked_pairs:
            for ga in body_of.get(a, []):
                for gb in body_of.get(b, []):
                    checked[ga, gb] = checked[gb, ga] = True
        is_robot = np.zeros(model.ngeom, dtype=bool)
        is_robot[idx.robot_geoms] = True
        is_foot = np.zeros(model.ngeom, dtype=bool)
        is_foot[idx.foot_geoms] = True
        return cls(checked, is_robot, is_foot, idx.floor_geom)


@dataclass
class ContactSummary:
    """Classification of the current contact list."""

    checked_depth: float  # deepest penetration (m, >= 0) among checked self-collision pairs; 0
    checked_pairs: list[tuple[int, int]]  # geom pairs of those contacts
    non_sole_floor: int  # contacts between the floor and a robot geom other than a foot

    @property
    def collided(self) -> bool:
        return bool(self.checked_pairs)


def classify_contacts(data: mujoco.MjData, sets: ContactSets) -> ContactSummary:
    """Self-collisions among the checked pairs (penetrating contacts, dist < 0; the scene
    makes self-contacts for those pairs only) and floor contacts of robot geoms other than
    the feet."""
    ncon = data.ncon
    if ncon == 0:
        return ContactSummary(0.0, [], 0)
    geom = data.contact.geom[:ncon]
    dist = data.contact.dist[:ncon]
    g1, g2 = geom[:, 0], geom[:, 1]
    penetrating = dist < 0.0
    self_contact = sets.robot[g1] & sets.robot[g2] & penetrating
    checked = self_contact & sets.checked[g1, g2]
    floor_hit = ((g1 == sets.floor) & sets.robot[g2] & ~sets.foot[g2]) | (
        (g2 == sets.floor) & sets.robot[g1] & ~sets.foot[g1])
    pairs = [(int(a), int(b)) for a, b in geom[checked]]
    depth = float(-dist[checked].min()) if pairs else 0.0
    return ContactSummary(depth, pairs, int((floor_hit & penetrating).sum()))
