"""Self-collision with one box per link (the paper's bounding-box approach).

`CollisionBoxes` reads each link's collision geometry from the URDF (yourdfpy), takes its
bounding box in the link frame (trimesh) and decides which pairs are checked: every pair that
is not adjacent in the kinematic tree (no other collision link between them), not touching in
the standing pose, and with at least one link moved by the upper-body joints.

Two checkers give the same answer:
- `fcl_collisions`: python-fcl, one configuration at a time (the reference);
- `sat_depth`: a batched separating-axis test on structure-of-arrays poses (fast path). It
  returns, per pair, the signed SAT penetration depth: the smallest overlap of the two boxes'
  projections over the 15 candidate axes (unit-normalised). Positive means the boxes overlap
  and is then the exact penetration depth; negative means separated (its magnitude is a lower
  bound on the distance). It is piecewise smooth in q, so it doubles as a penalty for
  gradient-based solvers.
"""

from __future__ import annotations

import itertools
import random
from dataclasses import dataclass

import fcl
import numpy as np
import torch
import trimesh

import robot
from kin_train.fk import Pose, Scalar

#: Added to |R_ij| in the SAT so that near-parallel edge pairs do not create false separations.
SAT_EPS = 1e-6


@dataclass(frozen=True)
class LinkBox:
    """A box rigidly attached to `link`: centre `(3,)` and half extents `(3,)` in the link
    frame, axes aligned with the link frame."""

    link: str
    centre: tuple[float, float, float]
    half: tuple[float, float, float]


def _geometry_mesh(geometry) -> trimesh.Trimesh:
    if geometry.box is not None:
        return trimesh.creation.box(extents=geometry.box.size)
    if geometry.sphere is not None:
        return trimesh.creation.icosphere(radius=geometry.sphere.radius)
    if geometry.cylinder is not None:
        return trimesh.creation.cylinder(radius=geometry.cylinder.radius,
                                         height=geometry.cylinder.length)
    raise ValueError("only box, sphere and cylinder collision geometry is supported")


class CollisionBoxes:
    """Link boxes and the checked pairs, from the URDF. All data here is plain Python/numpy."""

    def __init__(self, urdf=None):
        urdf = urdf or robot.load_urdf()
        self.boxes: dict[str, LinkBox] = {}
        for name, link in urdf.link_map.items():
            if not link.collisions:
                continue
            mesh = trimesh.util.concatenate([
                _geometry_mesh(c.geometry).apply_transform(
                    c.origin if c.origin is not None else np.eye(4))
                for c in link.collisions
            ])
            lo, hi = mesh.bounds  # tight for the axis-aligned primitives of this robot
            self.boxes[name] = LinkBox(name, tuple(float(x) for x in (lo + hi) / 2),
                                      tuple(float(x) for x in (hi - lo) / 2))

        parent = {j.child: j.parent for j in urdf.joint_map.values()}
        upper = set(robot.UPPER_BODY_JOINTS)
        moved_by = {j.child: j.name in upper for j in urdf.joint_map.values()}

        def is_moving(link: str) -> bool:
            while link in parent:
                if moved_by[link]:
                    return True
                link = parent[link]
            return False

        def geometric_parent(link: str) -> str | None:
            link = parent.get(link)
            while link is not None and link not in self.boxes:
                link = parent.get(link)
            return link

        self.moving = {name for name in self.boxes if is_moving(name)}
        candidates = [
            (a, b) for a, b in itertools.combinations(self.boxes, 2)
            if (a in self.moving or b in self.moving)
            and geometric_parent(a) != b and geometric_parent(b) != a
        ]
        standing = torch.tensor(robot.UPPER_BODY_STANDING, dtype=torch.float64)
        poses = _reference_poses(standing)
        free = [(a, b) for a, b in candidates
                if not _fcl_collide(self.boxes[a], poses[a], self.boxes[b], poses[b])]
        # Pairs that no configuration within the joint limits can bring into contact are
        # proved so (see `_out_of_reach`) and skipped: the answer for them is always "free".
        reach = _Reach(urdf, poses, upper)
        self.out_of_reach: list[tuple[str, str]] = [
            (a, b) for a, b in free if reach.out_of_reach(self.boxes[a], self.boxes[b])]
        self.pairs: list[tuple[str, str]] = [x for x in free if x not in self.out_of_reach]
        self.order, self.blocks = _block_layout(self.pairs)
        pos = {pair: k for k, pair in enumerate(
            (a, b) for a, lo, hi in self.blocks for b in self.order[lo:hi])}
        # Column of each checked pair (in `pairs` order) among the blocks' outputs.
        self._column = [pos[(a, b)] if (a, b) in pos else pos[(b, a)] for a, b in self.pairs]

    # --- fast path --------------------------------------------------------------------------
    def sat_depth(self, link_poses: dict[str, Pose], like: torch.Tensor) -> torch.Tensor:
        """Signed SAT penetration depth `(N, P)` for the checked pairs (P = len(self.pairs));
        > 0 means the pair collides. `like` gives N, dtype and device.

        The pairs are evaluated as `blocks`: one box against a contiguous run of boxes in
        `order` (a (K, N) table per pose component), so every load in the fused loop is a
        contiguous slice along N — no per-element gather, which cost 2/3 of the time."""
        n = like.shape[0]

        def full(x: Scalar) -> torch.Tensor:
            return x if isinstance(x, torch.Tensor) else like.new_full((n,), x)

        values = {}  # box -> 12 Scalars: world centre (3), then R row-major (9)
        for name in self.order:
            pose = link_poses[name]
            values[name] = pose.apply(self.boxes[name].centre) + [x for row in pose.R for x in row]
        table = [torch.stack([full(values[name][k]) for name in self.order]) for k in range(12)]
        half = like.new_tensor([self.boxes[name].half for name in self.order])  # (K, 3)
        out = []
        for a, lo, hi in self.blocks:
            va, vb = values[a], [t[lo:hi] for t in table]  # 12 x (N,) and 12 x (B, N)
            hb = [half[lo:hi, i:i + 1] for i in range(3)]
            out.append(sat_depth_soa(va[:3], [va[3:6], va[6:9], va[9:12]], self.boxes[a].half,
                                     vb[:3], [vb[3:6], vb[6:9], vb[9:12]], hb))
        return torch.cat(out)[self._column].t()

    # --- reference --------------------------------------------------------------------------
    def fcl_collisions(self, q_upper: np.ndarray) -> np.ndarray:
        """python-fcl reference: `q_upper (M, 13)` or `(13,)` -> `(M, P)` / `(P,)` bool per
        checked pair. One configuration at a time, pair by pair."""
        q = np.atleast_2d(np.asarray(q_upper, dtype=np.float64))
        all_poses = _reference_poses(torch.as_tensor(q))
        objects = {name: fcl.CollisionObject(fcl.Box(*(2 * np.asarray(box.half))))
                   for name, box in self.boxes.items()}
        request = fcl.CollisionRequest()
        out = np.zeros((q.shape[0], len(self.pairs)), dtype=bool)
        for m in range(q.shape[0]):
            for name, obj in objects.items():
                obj.setTransform(_fcl_transform(self.boxes[name], all_poses[name][m]))
            for p, (a, b) in enumerate(self.pairs):
                out[m, p] = fcl.collide(objects[a], objects[b], request, fcl.CollisionResult()) > 0
        return out if np.ndim(q_upper) == 2 else out[0]


class _Reach:
    """Conservative reach bounds: where can a link's box be, relative to another link?

    Take the nearest common ancestor link F of boxes A and B. A box rigidly attached to F
    (no upper-body joint between them) has a fixed pose in F. Otherwise the box stays within
    the ball centred on the first moving joint below F, of radius the sum of the joint-origin
    offsets below that joint plus the farthest box corner from the box's own link origin
    (triangle inequality; rotations preserve lengths). If the two regions cannot meet, the
    pair can never collide.
    """

    def __init__(self, urdf, standing_poses: dict[str, np.ndarray], upper: set[str]):
        self.parent_joint = {j.child: j for j in urdf.joint_map.values()}
        self.upper = upper
        self.T = standing_poses  # world poses in the standing pose (for constant offsets)

    def path(self, link: str) -> list[str]:
        """Links from the root down to `link`, inclusive."""
        out = [link]
        while out[-1] in self.parent_joint:
            out.append(self.parent_joint[out[-1]].parent)
        return out[::-1]

    def region(self, box: LinkBox, frame: str) -> tuple[np.ndarray, float, bool]:
        """(centre in `frame`, radius, rigid) bounding where `box` can be relative to `frame`."""
        path = self.path(box.link)
        below = path[path.index(frame) + 1:]
        moving = [k for k, link in enumerate(below) if self.parent_joint[link].name in self.upper]
        T_frame_inv = np.linalg.inv(self.T[frame])
        corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
        corners = corners * np.asarray(box.half) + np.asarray(box.centre)
        if not moving:  # rigid in `frame`: its (constant) corners, as a ball around them
            T = T_frame_inv @ self.T[box.link]
            pts = corners @ T[:3, :3].T + T[:3, 3]
            centre = pts.mean(axis=0)
            return centre, float(np.linalg.norm(pts - centre, axis=1).max()), True
        first = below[moving[0]]
        pivot = (T_frame_inv @ self.T[first])[:3, 3]  # the first moving joint's origin
        radius = sum(float(np.linalg.norm(self.parent_joint[link].origin[:3, 3]))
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


_CHAIN = None


def _reference_poses(q_upper: torch.Tensor) -> dict[str, np.ndarray]:
    """World 4x4 link poses by pytorch-kinematics (float64): `(13,)` -> {link: (4, 4)},
    `(M, 13)` -> {link: (M, 4, 4)}."""
    global _CHAIN
    from kin_train.fk import build_chain, reference_link_poses

    if _CHAIN is None:
        _CHAIN = build_chain()
    batch = reference_link_poses(_CHAIN, q_upper.reshape(-1, q_upper.shape[-1]))
    return {k: (v.numpy() if q_upper.ndim == 2 else v[0].numpy()) for k, v in batch.items()}


def _fcl_transform(box: LinkBox, T_world_link: np.ndarray) -> fcl.Transform:
    """World pose of the box (its centre, the link's axes)."""
    centre = T_world_link[:3, :3] @ np.asarray(box.centre) + T_world_link[:3, 3]
    return fcl.Transform(T_world_link[:3, :3], centre)


def _fcl_object(box: LinkBox, T_world_link: np.ndarray) -> fcl.CollisionObject:
    return fcl.CollisionObject(fcl.Box(*(2 * np.asarray(box.half))),
                               _fcl_transform(box, T_world_link))


def _fcl_collide(a: LinkBox, Ta: np.ndarray, b: LinkBox, Tb: np.ndarray) -> bool:
    return fcl.collide(_fcl_object(a, Ta), _fcl_object(b, Tb),
                       fcl.CollisionRequest(), fcl.CollisionResult()) > 0


def _block_layout(pairs: list[tuple[str, str]], trials: int = 10, iters: int = 1000, seed: int = 0
                  ) -> tuple[list[str], list[tuple[str, int, int]]]:
    """An order of the boxes in `pairs` and blocks (a, lo, hi) covering every pair exactly
    once as a against order[lo:hi]. Few blocks make a fast SAT; a deterministic local search
    over orders (swaps that do not add blocks) finds 7-8 for the 60 pairs of this robot."""
    boxes = sorted({x for pair in pairs for x in pair})
    partners = {x: set() for x in boxes}
    for a, b in pairs:
        partners[a].add(b)
        partners[b].add(a)

    def blocks(order: list[str]) -> list[tuple[str, int, int]]:
        pos = {x: i for i, x in enumerate(order)}
        out = []
        for x in order:
            later = sorted(pos[y] for y in partners[x] if pos[y] > pos[x])
            for k, i in enumerate(later):
                if k and i == later[k - 1] + 1:
                    out[-1] = (x, out[-1][1], i + 1)
                else:
                    out.append((x, i, i + 1))
        return out

    rng, best = random.Random(seed), None
    for _ in range(trials):
        order = boxes[:]
        rng.shuffle(order)
        cost = len(blocks(order))
        for _ in range(iters):
            i, j = rng.randrange(len(order)), rng.randrange(len(order))
            order[i], order[j] = order[j], order[i]
            new = len(blocks(order))
            if new <= cost:
                cost = new
            else:
                order[i], order[j] = order[j], order[i]
        if best is None or cost < len(best[1]):
            best = (order[:], blocks(order))
    return best


def sat_depth_soa(ca, Ra, ha, cb, Rb, hb) -> torch.Tensor:
    """Signed SAT depth of box pairs in structure-of-arrays form.

    Every argument is a list of tensors broadcastable to one batch shape (e.g. (N, P)):
    ca[k] world centre component k; Ra[k][i] component k of box A's axis i (R row-major, axes
    as columns); ha[i] half extent i; likewise for B. Returns the smallest unit-normalised
    projection overlap over the 15 candidate axes (> 0: the boxes overlap by that depth).
    Elementwise only, so `torch.compile` fuses it into one loop.
    """
    A = [[Ra[k][i] for k in range(3)] for i in range(3)]  # A[i][k]: axis i, component k
    B = [[Rb[k][j] for k in range(3)] for j in range(3)]
    C = [[A[i][0] * B[j][0] + A[i][1] * B[j][1] + A[i][2] * B[j][2] for j in range(3)]
         for i in range(3)]  # C[i][j] = a_i . b_j
    aC = [[C[i][j].abs() + SAT_EPS for j in range(3)] for i in range(3)]
    d = [cb[k] - ca[k] for k in range(3)]
    t = [A[i][0] * d[0] + A[i][1] * d[1] + A[i][2] * d[2] for i in range(3)]  # in A's frame
    overlaps = []
    for i in range(3):  # face axes of A
        overlaps.append(ha[i] + hb[0] * aC[i][0] + hb[1] * aC[i][1] + hb[2] * aC[i][2]
                        - t[i].abs())
    for j in range(3):  # face axes of B
        proj = C[0][j] * t[0] + C[1][j] * t[1] + C[2][j] * t[2]
        overlaps.append(ha[0] * aC[0][j] + ha[1] * aC[1][j] + ha[2] * aC[2][j] + hb[j]
                        - proj.abs())
    for i in range(3):  # edge axes a_i x b_j; (i1, i2), (j1, j2) the other indices, cyclic
        i1, i2 = (i + 1) % 3, (i + 2) % 3
        for j in range(3):
            j1, j2 = (j + 1) % 3, (j + 2) % 3
            ra = ha[i1] * aC[i2][j] + ha[i2] * aC[i1][j]
            rb = hb[j1] * aC[i][j2] + hb[j2] * aC[i][j1]
            proj = t[i2] * C[i1][j] - t[i1] * C[i2][j]
            inv_norm = torch.rsqrt((1.0 - C[i][j] * C[i][j]).clamp_min(1e-12)).clamp_max(1e6)
            overlaps.append((ra + rb - proj.abs()) * inv_norm)
    out = overlaps[0]
    for x in overlaps[1:]:
        out = torch.minimum(out, x)
    return out
