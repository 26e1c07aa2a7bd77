"""Self-collision with one box per link (the paper's bounding-box approach).

The boxes and the checked pairs come from the robot (`robot.boxes`: a box fitted to each
link's collision geometry; every pair with a moving box that is not adjacent, ignored by the
config, touching in the standing pose or provably out of reach).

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

import functools
import random

import fcl
import numpy as np
import torch

from kin_train.fk import Pose, Scalar, as_const, mat_const
from robot import RobotModel
from robot.boxes import LinkBox

#: Added to |R_ij| in the SAT so that near-parallel edge pairs do not create false separations.
SAT_EPS = 1e-6
#: Most (configurations x pairs) that the eager SAT runs in its small-batch form: above it the
#: blocks are faster even uncompiled (both cross near 4,000-8,000 on a 2-core AVX2 CPU).
SMALL_BATCH = 8192
#: Rows per pass of `CollisionBoxes.apart`.
APART_ROWS = 512


def pair_clearances(standing_depth: torch.Tensor, clearance: float) -> torch.Tensor:
    """The clearance (m) to ask of each checked pair `(P,)`, from their SAT depths in the
    standing pose `(P,)`: `clearance`, but at most half a pair's standing clearance. Boxes of
    neighbouring links that stand closer (Poppy's hips and abdomen motors, 11.7 mm) would
    otherwise fall short of it in every posture: the training's collision hinge
    (kin_train.apg) would pay for them at every step, and the actor's repulsion
    (kin_train.avoidance) would act at small torso motions."""
    return torch.clamp(-0.5 * standing_depth, max=clearance)


class CollisionBoxes:
    """The robot's link boxes and checked pairs (`robot.boxes`), as the batched SAT and the
    python-fcl reference use them."""

    def __init__(self, robot: RobotModel):
        self.robot = robot
        self.boxes: dict[str, LinkBox] = dict(robot.boxes)
        self.pairs: list[tuple[str, str]] = list(robot.pairs)
        order, blocks = _block_layout(tuple(self.pairs))  # shared: copied
        self.order, self.blocks = list(order), list(blocks)
        # the boxes' half extents `(K, 3)` in `order` (cast to the caller's dtype per call)
        self._half = torch.tensor([self.boxes[name].half for name in self.order],
                                  dtype=torch.float64).reshape(-1, 3)
        index = {name: i for i, name in enumerate(self.order)}
        # Each checked pair's two boxes in `order` (the small-batch SAT's gather), and their
        # half extents with `cross_halves` (P, 3), (P, 3, 3), per dtype and device when used
        self._pair_index = (torch.tensor([index[a] for a, _ in self.pairs], dtype=torch.long),
                            torch.tensor([index[b] for _, b in self.pairs], dtype=torch.long))
        self._pair_halves: dict[tuple, tuple[torch.Tensor, ...]] = {}
        pos = {pair: k for k, pair in enumerate(
            (a, b) for a, lo, hi in self.blocks for b in self.order[lo:hi])}
        # Column of each checked pair (in `pairs` order) among the blocks' outputs.
        self._column = [pos[(a, b)] if (a, b) in pos else pos[(b, a)] for a, b in self.pairs]
        # Box rotations R_link_box as constants (None: axis-aligned, folded away).
        self._rotation = {name: None if box.axis_aligned else as_const(np.asarray(box.rotation))
                          for name, box in self.boxes.items()}

    def box_values(self, link_poses: dict[str, Pose], name: str) -> list[Scalar]:
        """12 Scalars of box `name` in the world: its centre (3), then R_world_box row-major
        (9)."""
        pose = link_poses[name]
        R = pose.R if self._rotation[name] is None else mat_const(pose.R, self._rotation[name])
        return pose.apply(self.boxes[name].centre) + [x for row in R for x in row]

    # --- fast path --------------------------------------------------------------------------
    def sat_depth(self, link_poses: dict[str, Pose], like: torch.Tensor) -> torch.Tensor:
        """Signed SAT penetration depth `(N, P)` for the checked pairs (P = len(self.pairs));
        > 0 means the pair collides. `like` gives N, dtype and device.

        The pairs are evaluated as `blocks`: one box against a contiguous run of boxes in
        `order` (a (K, N) table per pose component), so every load in the fused loop is a
        contiguous slice along N — no per-element gather, which cost 2/3 of the time."""
        values = {name: self.box_values(link_poses, name) for name in self.order}
        return self.sat_depth_values(values, like)

    def sat_depth_values(self, values: dict[str, list[Scalar]], like: torch.Tensor
                         ) -> torch.Tensor:
        """`sat_depth` from the boxes' world values (`box_values` of every box in `order`)."""
        n = like.shape[0]
        if not self.pairs:
            return like.new_zeros(n, 0)

        if torch.compiler.is_compiling() or n * len(self.pairs) > SMALL_BATCH:
            return self._sat_depth_blocks(values, like, self._half.to(like))
        return self._sat_depth_small(values, like)

    def _sat_depth_blocks(self, values: dict[str, list[Scalar]], like: torch.Tensor,
                          half: torch.Tensor) -> torch.Tensor:
        """The compiled form: `sat_depth_soa` per block, on 12 tables `(K, N)` of the boxes of
        `order`, with `half (K, 3)` -> `(N, P)`."""
        n = like.shape[0]

        def full(x: Scalar) -> torch.Tensor:
            return x if isinstance(x, torch.Tensor) else like.new_full((n,), x)

        table = [torch.stack([full(values[name][k]) for name in self.order]) for k in range(12)]
        out = []
        for a, lo, hi in self.blocks:
            va, vb = values[a], [t[lo:hi] for t in table]  # 12 x (N,) and 12 x (B, N)
            hb = [half[lo:hi, i:i + 1] for i in range(3)]
            out.append(sat_depth_soa(va[:3], [va[3:6], va[6:9], va[9:12]], self.boxes[a].half,
                                     vb[:3], [vb[3:6], vb[6:9], vb[9:12]], hb))
        return torch.cat(out)[self._column].t()

    def _sat_depth_small(self, values: dict[str, list[Scalar]], like: torch.Tensor
                         ) -> torch.Tensor:
        """The small-batch form, `(N, P)`. The structure-of-arrays blocks are written for
        torch.compile to fuse; run eagerly on a few rows they cost some 300 tiny kernels per
        block, so here the boxes' poses become one `(N, K, 12)` tensor (the folded constants
        in one go) for `sat_depth_table`."""
        return self.sat_depth_table(self.world_table(values, like).permute(2, 0, 1))

    def sat_depth_table(self, poses: torch.Tensor) -> torch.Tensor:
        """Signed SAT depth `(N, P)` from the boxes' world values as one tensor `poses
        (N, K, 12)` (`box_values` of each box of `order`): every pair is gathered once and
        tested by `sat_depth_batched` (tests: equal to the blocks)."""
        n = poses.shape[0]
        if not self.pairs:
            return poses.new_zeros(n, 0)
        key = (poses.dtype, poses.device)
        if key not in self._pair_halves:
            ia, ib = (i.to(poses.device) for i in self._pair_index)
            half = self._half.to(poses)
            ha, hb = half[ia], half[ib]
            self._pair_halves[key] = (ia, ib, ha, hb, cross_halves(ha), cross_halves(hb))
        ia, ib, ha, hb, Ha, Hb = self._pair_halves[key]
        pa, pb = poses[:, ia], poses[:, ib]  # (N, P, 12)
        p = pa.shape[1]
        return sat_depth_batched(pa[..., :3], pa[..., 3:].reshape(n, p, 3, 3), ha,
                                 pb[..., :3], pb[..., 3:].reshape(n, p, 3, 3), hb, Ha, Hb)

    # --- verdicts ---------------------------------------------------------------------------
    def world_table(self, values: dict[str, list[Scalar]], like: torch.Tensor) -> torch.Tensor:
        """The boxes' world values (`box_values` of every box of `order`) as one tensor
        `(K, 12, N)`; `like` gives N, dtype and device."""
        n = like.shape[0]
        flat = [x for name in self.order for x in values[name]]  # K x 12, box by box
        moving = [i for i, x in enumerate(flat) if isinstance(x, torch.Tensor)]
        table = like.new_tensor([0.0 if isinstance(x, torch.Tensor) else x for x in flat])
        table = table[:, None].expand(-1, n)
        if moving:  # out of place, so that torch.func (vmap, jacrev) can trace it
            table = table.index_copy(0, torch.tensor(moving, device=like.device),
                                     torch.stack([flat[i] for i in moving]).to(like))
        return table.reshape(len(self.order), 12, n)

    def _screen(self, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
        key = ("screen", like.dtype, like.device)
        if key not in self._pair_halves:
            ia, ib = (i.to(like.device) for i in self._pair_index)
            half = self._half.to(like)
            self._pair_halves[key] = (ia, ib, half, separation_reach(half[ia], half[ib]))
        return self._pair_halves[key]

    def may_touch(self, table: torch.Tensor, eps: float = 0.0) -> torch.Tensor:
        """`(P, N)` bool: False where a checked pair is provably apart by more than `eps` at
        the boxes' world values `table (K, 12, N)` (`world_table`), so that its SAT depth is
        below -eps.

        A pair is cleared when its centres are more than sqrt(3) (`separation_reach` + eps)
        apart (see there)."""
        ia, ib, _, reach = self._screen(table)
        offset = table[ib, :3] - table[ia, :3]  # (P, 3, N)
        return ~provably_apart((offset * offset).sum(1), reach[:, None], eps)  # NaN: may touch

    def apart(self, values: dict[str, list[Scalar]], like: torch.Tensor, eps: float = 0.0
              ) -> torch.Tensor:
        """Whether every checked pair is apart by at least `eps`: `(N,)` bool, the verdict of
        `sat_depth_values(values, like).amax(-1) <= -eps`, with the SAT run only on the pairs
        that `may_touch` leaves (a tenth of the G1's in valid postures): eager, 2-4x faster
        for hundreds of configurations."""
        n = like.shape[0]
        if not self.pairs:
            return torch.ones(n, dtype=torch.bool, device=like.device)
        table = self.world_table(values, like)
        # a few hundred rows at a time: the (P, rows) temporaries stay in the cache
        return torch.cat([self._apart_rows(table[:, :, lo:lo + APART_ROWS], eps)
                          for lo in range(0, n, APART_ROWS)])

    def _apart_rows(self, table: torch.Tensor, eps: float) -> torch.Tensor:
        """`apart` of the boxes' world values `table (K, 12, N)`."""
        ia, ib, half, _ = self._screen(table)
        pair, row = self.may_touch(table, eps).nonzero().unbind(1)
        ok = torch.ones(table.shape[2], dtype=torch.bool, device=table.device)
        if pair.numel() == 0:
            return ok
        a = table[ia[pair], :, row].t()  # (12, M)
        b = table[ib[pair], :, row].t()
        ha, hb = half[ia[pair]].t(), half[ib[pair]].t()  # (3, M)
        depth = sat_depth_soa(list(a[:3]), [list(a[3:6]), list(a[6:9]), list(a[9:12])],
                              list(ha), list(b[:3]), [list(b[3:6]), list(b[6:9]),
                                                      list(b[9:12])], list(hb))
        # a NaN depth is not apart, as in the full verdict
        return ok.index_fill(0, row[~(depth <= -eps)], False)

    # --- reference --------------------------------------------------------------------------
    def fcl_collisions(self, q: np.ndarray) -> np.ndarray:
        """python-fcl reference: `q (M, n)` or `(n,)` -> `(M, P)` / `(P,)` bool per checked
        pair. One configuration at a time, pair by pair, link poses by pytorch-kinematics."""
        q2 = np.atleast_2d(np.asarray(q, dtype=np.float64))
        all_poses = _reference_poses(self.robot, torch.as_tensor(q2))
        objects = {name: fcl.CollisionObject(fcl.Box(*(2 * np.asarray(box.half))))
                   for name, box in self.boxes.items()}
        request = fcl.CollisionRequest()
        out = np.zeros((q2.shape[0], len(self.pairs)), dtype=bool)
        for m in range(q2.shape[0]):
            for name, obj in objects.items():
                T = all_poses[name][m] @ self.boxes[name].T_link_box()
                obj.setTransform(fcl.Transform(T[:3, :3], T[:3, 3]))
            for p, (a, b) in enumerate(self.pairs):
                out[m, p] = fcl.collide(objects[a], objects[b], request, fcl.CollisionResult()) > 0
        return out if np.ndim(q) == 2 else out[0]


_CHAINS: dict[str, object] = {}


def _reference_poses(robot: RobotModel, q: torch.Tensor) -> dict[str, np.ndarray]:
    """World 4x4 link poses by pytorch-kinematics (float64): `(M, n)` -> {link: (M, 4, 4)}."""
    from kin_train.fk import build_chain, reference_link_poses

    if robot.hash not in _CHAINS:
        _CHAINS[robot.hash] = build_chain(robot)
    batch = reference_link_poses(robot, _CHAINS[robot.hash], q.reshape(-1, q.shape[-1]))
    return {k: v.numpy() for k, v in batch.items()}


@functools.lru_cache(maxsize=8)
def _block_layout(pairs: tuple[tuple[str, str], ...], trials: int = 10, iters: int = 1000,
                  seed: int = 0) -> tuple[list[str], list[tuple[str, int, int]]]:
    """An order of the boxes in `pairs` and blocks (a, lo, hi) covering every pair exactly
    once as a against order[lo:hi]. Few blocks make a fast SAT; a deterministic local search
    over orders (swaps that do not add blocks) finds 7-8 for the 60 pairs of humanoid27. It
    takes most of a second, so a robot's float32 and float64 models share one."""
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


def separation_reach(ha: torch.Tensor, hb: torch.Tensor) -> torch.Tensor:
    """`(P,)` for box pairs of half extents `ha, hb (P, 3)`: pairs whose centres are more than
    sqrt(3) (reach + eps) apart have a SAT depth (`sat_depth_soa`) below -eps.

    The largest component of the centres' offset in A's frame is at least D / sqrt(3), and
    along that axis A's projected radius is at most max_i ha_i and B's at most |hb| (a row of
    a rotation is a unit vector; SAT_EPS adds SAT_EPS sum_j hb_j), so that face axis's overlap
    is below -eps, and the SAT depth, the smallest overlap over the 15 axes, too. The same with
    A and B swapped; the smaller of the two."""
    return torch.minimum(ha.amax(-1) + hb.norm(dim=-1) + SAT_EPS * hb.sum(-1),
                         hb.amax(-1) + ha.norm(dim=-1) + SAT_EPS * ha.sum(-1))


def provably_apart(distance2: torch.Tensor, reach: torch.Tensor, eps: float) -> torch.Tensor:
    """Whether box pairs whose centres are sqrt(`distance2`) apart have a SAT depth below
    -eps, by their `separation_reach`: distance > sqrt(3) (reach + eps) (False for NaN)."""
    return distance2 > 3.0 * (reach + eps) ** 2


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


#: ε as a (3, 9) map: t @ SKEW is the row-major [t]x, the cross-product matrix of t.
SKEW = torch.tensor([[0, 0, 0, 0, 0, -1, 0, 1, 0],
                     [0, 0, 1, 0, 0, 0, -1, 0, 0],
                     [0, -1, 0, 1, 0, 0, 0, 0, 0]], dtype=torch.float64)
#: (3, 9) map of half extents h to the row-major matrix H[i, l] = h[3 - i - l] (l != i), 0 on
#: the diagonal: the edge axes' projected radii as matrix products (`sat_depth_batched`).
CROSS = torch.tensor([[0, 0, 0, 0, 0, 1, 0, 1, 0],
                      [0, 0, 1, 0, 0, 0, 1, 0, 0],
                      [0, 1, 0, 1, 0, 0, 0, 0, 0]], dtype=torch.float64)


def cross_halves(h: torch.Tensor) -> torch.Tensor:
    """`H (..., 3, 3)` of half extents `h (..., 3)`: H[i, l] = h[m] for {i, l, m} = {0, 1, 2},
    zero on the diagonal (see `sat_depth_batched`)."""
    return (h.unsqueeze(-2) @ CROSS.to(h)).reshape(*h.shape[:-1], 3, 3)


def sat_depth_batched(ca: torch.Tensor, Ra: torch.Tensor, ha: torch.Tensor,
                      cb: torch.Tensor, Rb: torch.Tensor, hb: torch.Tensor,
                      Ha: torch.Tensor | None = None, Hb: torch.Tensor | None = None
                      ) -> torch.Tensor:
    """`sat_depth_soa` on stacked tensors, a few dozen kernels for any number of pairs: centres
    `ca, cb (..., 3)` and rotations `Ra, Rb (..., 3, 3)` (axes as columns) in the world, half
    extents `ha, hb (..., 3)` broadcastable to them (`Ha, Hb`: their `cross_halves`, made here
    if not given). Returns `(...)`, > 0 when overlapping.

    The nine edge axes a_i x b_j as 3 x 3 matrices: with (i1, i2) and (j1, j2) the other two
    indices (cyclic), A's projected radius ha[i1] |C[i2, j]| + ha[i2] |C[i1, j]| is
    (Ha @ |C|)[i, j], B's is (|C| @ Hb)[i, j], and the centre's projection
    t[i2] C[i1, j] - t[i1] C[i2, j] is -([t]x @ C)[i, j]."""
    if Ha is None:
        Ha, Hb = cross_halves(ha), cross_halves(hb)
    C = Ra.transpose(-1, -2) @ Rb  # C[i, j] = a_i . b_j
    aC = C.abs() + SAT_EPS
    t = (Ra.transpose(-1, -2) @ (cb - ca).unsqueeze(-1)).squeeze(-1)  # in A's frame
    face_a = ha + (aC @ hb.unsqueeze(-1)).squeeze(-1) - t.abs()
    face_b = (ha.unsqueeze(-2) @ aC).squeeze(-2) + hb - (t.unsqueeze(-2) @ C).squeeze(-2).abs()
    skew = (t.unsqueeze(-2) @ SKEW.to(t)).reshape(*t.shape[:-1], 3, 3)
    inv_norm = torch.rsqrt((1.0 - C * C).clamp_min(1e-12)).clamp_max(1e6)
    edges = ((Ha @ aC + aC @ Hb - (skew @ C).abs()) * inv_norm).flatten(-2)
    return torch.cat([face_a, face_b, edges], dim=-1).amin(dim=-1)
