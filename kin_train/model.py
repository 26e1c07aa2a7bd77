"""The batched, differentiable kinematic model of a standing humanoid.

For configurations `q (N, n)` of the robot's n controlled joints (its config's order, radians)
one call gives, in the world frame: both hand points, the spine point, the whole-body CoM, the
quasi-static ZMP (paper Eq. 10 with zero momentum rates: the CoM's ground projection), the
signed stability margin to the double-support polygon and the signed SAT penetration depth of
every checked link-box pair. Every other joint is held at the standing pose; the base is fixed
in the world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch

from kin_train.collision import CollisionBoxes
from kin_train.fk import FastFK, Pose, Scalar, add, build_chain, float_rows_apply, mul, reference_link_poses
from robot import RobotModel, load_robot


@dataclass
class KinematicState:
    """World-frame kinematic quantities of N configurations."""

    hands: torch.Tensor  # (N, 2, 3) left, right hand points
    spine_top: torch.Tensor  # (N, 3) top of the spine, where both arms attach
    com: torch.Tensor  # (N, 3) whole-body centre of mass
    zmp: torch.Tensor  # (N, 2) quasi-static ZMP (CoM ground projection)
    margin: torch.Tensor  # (N,) signed distance of the ZMP to the support polygon edge, + inside
    pair_depth: torch.Tensor  # (N, P) signed SAT penetration depth per checked pair, + overlap

    @property
    def collided(self) -> torch.Tensor:
        """(N,) bool: any checked pair overlaps."""
        return (self.pair_depth > 0).any(dim=-1)

    def valid(self, min_margin: float, eps: float = 0.0) -> torch.Tensor:
        """(N,) bool: see `is_valid`."""
        return is_valid(self.margin, self.pair_depth, min_margin, eps)

    def take(self, index: torch.Tensor | slice) -> KinematicState:
        """The rows `index` of every field."""
        return KinematicState(*(getattr(self, name)[index] for name in _STATE_FIELDS))

    def index_copy(self, rows: torch.Tensor, other: KinematicState) -> KinematicState:
        """A copy with rows `rows (R,)` of every field replaced by `other`'s (R rows)."""
        return KinematicState(*(getattr(self, name).index_copy(0, rows, getattr(other, name))
                                for name in _STATE_FIELDS))

    @staticmethod
    def cat(states: list[KinematicState]) -> KinematicState:
        """The states' rows one after the other."""
        return KinematicState(*(torch.cat([getattr(s, name) for s in states])
                                for name in _STATE_FIELDS))


_STATE_FIELDS = tuple(KinematicState.__dataclass_fields__)


def static_chunks(q: torch.Tensor, bucket: int):
    """Yield `(chunk (bucket, ...), n)`: the rows of `q` in runs of `bucket`, the last one
    padded with copies of its first row, and how many of each chunk's rows are real. A
    compiled call (static shapes) then serves every number of rows with one graph."""
    for i in range(0, q.shape[0], bucket):
        chunk = q[i:i + bucket]
        yield torch.cat([chunk, chunk[:1].expand(bucket - chunk.shape[0], -1)]), chunk.shape[0]


def is_valid(margin: torch.Tensor, pair_depth: torch.Tensor, min_margin: float,
             eps: float = 0.0) -> torch.Tensor:
    """(N,) bool: stable with `min_margin + eps` (ZMP margins `(N,)`, m) and every checked box
    pair apart by at least `eps` (depths `(N, P)`). eps = 0 is the evaluation's judgement
    (margin at least min_margin, no pair overlapping); solvers and the shield accept steps
    with a small eps > 0, to stay valid under a model of another dtype."""
    return (margin >= min_margin + eps) & (pair_depth.amax(-1) <= -eps)


def polygon_margin(points: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Signed distance `(N,)` from `points (N, 2)` to the boundary of the convex polygon
    `vertices (V, 2)` (counter-clockwise): positive inside, negative outside (exact Euclidean
    distance to the polygon on both sides). A few finite rows without gradient are computed
    on Python floats (some 20 tensor operations cost more than the arithmetic); non-finite
    values or a repeated vertex take the tensor form (NaN where it gives NaN)."""
    if float_rows_apply(points) and not vertices.requires_grad:
        rows, corners = points.tolist(), vertices.tolist()
        if all(math.isfinite(x) for row in rows + corners for x in row) and all(
                a != b for a, b in zip(corners, corners[1:] + corners[:1])):
            return points.new_tensor([_margin_floats(x, y, corners) for x, y in rows])
    a = vertices
    b = torch.roll(vertices, -1, dims=0)
    edge = b - a  # (V, 2)
    length = edge.norm(dim=-1)
    inward = torch.stack([-edge[:, 1], edge[:, 0]], dim=-1) / length[:, None]
    rel = points[:, None, :] - a[None]  # (N, V, 2)
    line_dist = (rel * inward).sum(-1)  # (N, V), + inside
    inside = line_dist.min(dim=-1).values
    t = ((rel * edge).sum(-1) / length**2).clamp(0.0, 1.0)
    seg_dist = (rel - t[..., None] * edge).norm(dim=-1).min(dim=-1).values
    return torch.where(inside >= 0, inside, -seg_dist)


def _margin_floats(x: float, y: float, vertices: list[list[float]]) -> float:
    """`polygon_margin` of one point on floats (the same formulas)."""
    inside, outside = math.inf, math.inf
    for (ax, ay), (bx, by) in zip(vertices, vertices[1:] + vertices[:1]):
        ex, ey = bx - ax, by - ay
        length2 = ex * ex + ey * ey
        rx, ry = x - ax, y - ay
        inside = min(inside, (rx * -ey + ry * ex) / math.sqrt(length2))
        t = min(max((rx * ex + ry * ey) / length2, 0.0), 1.0)
        outside = min(outside, math.hypot(rx - t * ex, ry - t * ey))
    return inside if inside >= 0 else -outside


class KinematicModel:
    """The kinematic model of `robot` on a device and dtype (both belong to the object).

    `compile=True` wraps the fast path in `torch.compile` (worth it for large N on CPU; the
    first call per batch size compiles).
    """

    def __init__(
        self,
        robot: RobotModel | str | Path,
        device: torch.device | str = "cpu",
        dtype: torch.dtype = torch.float32,
        compile: bool = False,
    ):
        self.robot = load_robot(robot)
        self.device = torch.device(device)
        self.dtype = dtype
        self.fast_fk = FastFK(self.robot)
        self.boxes = CollisionBoxes(self.robot)
        self.pairs = self.boxes.pairs
        self.masses = {name: (x.mass, tuple(float(v) for v in x.com))
                       for name, x in self.robot.inertials.items()}
        self.total_mass = self.robot.total_mass
        self.polygon = torch.as_tensor(self.robot.support_polygon, dtype=dtype, device=self.device)
        tensor = dict(dtype=dtype, device=self.device)
        self.lower = torch.as_tensor(self.robot.lower, **tensor)
        self.upper = torch.as_tensor(self.robot.upper, **tensor)
        self.velocity_limit = torch.as_tensor(self.robot.velocity, **tensor)
        self.standing = torch.as_tensor(self.robot.q_standing, **tensor)
        self.compiled = compile
        # hands, spine point, CoM and every box's world values as one generated program
        self._order = list(self.boxes.order)
        self._program = self.fast_fk.program(self._outputs, "kinematic_model")
        self._forward = torch.compile(self._forward_tensors, dynamic=False) if compile \
            else self._forward_tensors
        self._chain = None

    @property
    def n_joints(self) -> int:
        """Number of controlled joints (the action's size)."""
        return self.robot.n

    @property
    def n_pairs(self) -> int:
        return len(self.pairs)

    @property
    def chain(self):
        """The pytorch-kinematics chain (float64, CPU): the FK reference, built on first use."""
        if self._chain is None:
            self._chain = build_chain(self.robot)
        return self._chain

    def __call__(self, q: torch.Tensor) -> KinematicState:
        """Kinematic state of `q (N, n)` (the model's dtype and device)."""
        return KinematicState(*self._forward(q))

    def eager(self, q: torch.Tensor) -> KinematicState:
        """The same without torch.compile: for calls of varying batch size (sampling), which
        would otherwise recompile for every new N."""
        return KinematicState(*self._forward_tensors(q))

    def _com(self, poses: dict[str, Pose]) -> list[Scalar]:
        moment: list[Scalar] = [0.0, 0.0, 0.0]
        for name, (mass, local) in self.masses.items():
            world = poses[name].apply(local)
            moment = [add(moment[k], mul(world[k], mass)) for k in range(3)]
        return [mul(m, 1.0 / self.total_mass) for m in moment]

    def points(self, poses: dict[str, Pose], q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Hands `(N, 2, 3)` and spine point `(N, 3)` (world) from fast-FK poses of `q`."""
        def stack(xs: list[Scalar]) -> torch.Tensor:
            return torch.stack([x if isinstance(x, torch.Tensor) else q.new_full(q.shape[:1], x)
                                for x in xs], dim=-1)

        hands = torch.stack([stack(self.fast_fk.point(poses, h)) for h in self.robot.hands], 1)
        return hands, stack(self.fast_fk.point(poses, self.robot.spine))

    def _outputs(self, poses: dict[str, Pose]) -> list[Scalar]:
        """The program's outputs: hands (6), spine point (3), CoM (3), then 12 values per box
        of `self._order` (centre, rotation row-major)."""
        out = [x for h in self.robot.hands for x in self.fast_fk.point(poses, h)]
        out += self.fast_fk.point(poses, self.robot.spine) + self._com(poses)
        for name in self._order:
            out += self.boxes.box_values(poses, name)
        return out

    def _forward_tensors(self, q: torch.Tensor):
        if float_rows_apply(q):  # a few rows: the program on floats, one table (fk.Program)
            t = self._program.table(q)
            hands, spine_top, com = t[:, :6].reshape(-1, 2, 3), t[:, 6:9], t[:, 9:12]
            depth = self.boxes.sat_depth_table(t[:, 12:].reshape(q.shape[0], -1, 12))
        else:
            hands, spine_top, com, values = self._tensor_outputs(q)
            depth = self.boxes.sat_depth_values(values, q)
        zmp = com[:, :2]
        return hands, spine_top, com, zmp, polygon_margin(zmp, self.polygon), depth

    def _tensor_outputs(self, q: torch.Tensor):
        """The program on tensors: hands `(N, 2, 3)`, spine point `(N, 3)`, CoM `(N, 3)` and
        each box's 12 world values ({box: list of Scalars})."""
        v = self._program(q)

        def stack(xs: list[Scalar]) -> torch.Tensor:
            return torch.stack([x if isinstance(x, torch.Tensor) else
                                q.new_full(q.shape[:1], x) for x in xs], dim=-1)

        hands = torch.stack([stack(v[0:3]), stack(v[3:6])], dim=1)
        values = {name: v[12 + 12 * k:24 + 12 * k] for k, name in enumerate(self._order)}
        return hands, stack(v[6:9]), stack(v[9:12]), values

    def valid(self, q: torch.Tensor, min_margin: float, eps: float = 0.0) -> torch.Tensor:
        """`self(q).valid(min_margin, eps)` `(N,)` bool, without the SAT depths of the box
        pairs that are provably further apart (`CollisionBoxes.apart`): 2-4x faster for
        hundreds of configurations and more, where only the verdict is wanted (the fallback's
        segment checks). Eager, as `eager`; few-row or differentiable calls take its full
        state."""
        return self.hands_and_valid(q, min_margin, eps)[1]

    def hands_and_valid(self, q: torch.Tensor, min_margin: float, eps: float = 0.0
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """The hands `(N, 2, 3)` and `valid(q, min_margin, eps)` of one pass."""
        if float_rows_apply(q) or (q.requires_grad and torch.is_grad_enabled()):
            state = self.eager(q)
            return state.hands, state.valid(min_margin, eps)
        hands, _, com, values = self._tensor_outputs(q)
        stable = polygon_margin(com[:, :2], self.polygon) >= min_margin + eps
        return hands, stable & self.boxes.apart(values, q, eps)

    # --- reference (tests) ------------------------------------------------------------------
    def reference(self, q: torch.Tensor) -> KinematicState:
        """The same quantities by pytorch-kinematics and python-fcl (slow; float64, CPU).
        pair_depth here is +1 / -1 for colliding / free (fcl gives no signed depth)."""
        q64 = q.detach().to("cpu", torch.float64)
        poses = reference_link_poses(self.robot, self.chain, q64)

        def point(p) -> torch.Tensor:
            T = poses[p.link]
            return T[:, :3, :3] @ torch.tensor(p.offset, dtype=torch.float64) + T[:, :3, 3]

        hands = torch.stack([point(h) for h in self.robot.hands], dim=1)
        spine_top = point(self.robot.spine)
        moment = torch.zeros(q64.shape[0], 3, dtype=torch.float64)
        for name, (mass, local) in self.masses.items():
            T = poses[name]
            moment += mass * (T[:, :3, :3] @ torch.tensor(local, dtype=torch.float64)
                              + T[:, :3, 3])
        com = moment / self.total_mass
        margin = polygon_margin(com[:, :2], self.polygon.to("cpu", torch.float64))
        depth = torch.tensor(self.boxes.fcl_collisions(q64.numpy()), dtype=torch.float64) * 2 - 1
        return KinematicState(hands, spine_top, com, com[:, :2], margin, depth)
