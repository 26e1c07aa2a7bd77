"""A global fallback for the pairs a learned solver leaves unsolved: goal configurations from a
pool of valid postures, reached by a checked straight joint-space segment.

    from kin_train.deploy.fallback import ConfigurationPool, with_fallback
    pool = ConfigurationPool(model)                       # once per robot (about 2 s)
    q_path, iterations, info = with_fallback(q_path, iterations, q_start, goals, model, pool)

The policy (with refinement) solves most pairs in a fraction of a millisecond each; what it
misses are mostly far misses, where it went around the wrong side of an arm or the torso and
stalled. Local methods (the constrained QP IK from the start or from the policy's end) fix
only part of those: they follow the same greedy descent. This fallback does not descend:

1. **Goal configurations.** For every unsolved row, the `k` postures of a pool of valid
   configurations whose hands are nearest the goals (6-D distance) are moved onto the goals
   by damped least squares (`kin_train.ik.dls`; the IK's own path is not executed, so
   only its end is checked). Those that end within `tol` and valid are goal configurations.
2. **Connection.** The straight joint-space segment from the row's end configuration (if it
   is valid), else from its start, to a goal configuration, discretised so that no joint
   moves more than one control step at its velocity limit (`velocity_limit * dt`, what one
   policy action can do). It is accepted if every point on it is valid (ZMP margin at least
   `min_margin + eps`, every checked box pair apart by `eps`), the test the evaluation
   applies to every step. Candidates are ranked from the end before from the start, fewest
   steps first; the first choice of every row is checked in one batched model call, the
   next two of the rows it leaves in a second, all their other candidates in a third (in
   rounds: most of them fail early). The checks want verdicts only
   (`KinematicModel.valid`: no SAT for box pairs too far apart to touch).
3. **A via point.** A row whose every straight segment crosses an obstacle (an arm wrapped
   close to the torso: the straight line sweeps the wrist through it) gets two: from its
   origin to one of the `VIA_POOL` pool postures nearest it in joint space, and on to one of
   its goal configurations (a one-node roadmap query over the pool). Both legs are checked
   point by point like a straight segment; of the `VIA_KEEP` reachable via points with the
   fewest steps and the row's first `VIA_GOALS` goal configurations, the valid pair with the
   fewest steps wins.

An accepted segment is appended to the row's path (from its end) or replaces the path (from
its start); rows with no valid segment keep theirs. Only the ends of the given paths are
checked: they are assumed valid along the way (the shielded policy's and the refinement's are,
by construction). The planner decides before anything is executed: the path judged is the one
returned.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch

from kin_train.env import EnvConfig
from kin_train.ik.dls import DLSConfig, solve_dls
from kin_train.model import KinematicModel
from kin_train.sampling import sample_valid

#: Pool size: with 32768 postures the nearest ones are 5-10 cm from hard goal pairs, close
#: enough for the goal IK below to bring at least one of 8 onto the goals for every unsolved
#: pair of the default set (sampling them takes about 2 s in float64, once).
POOL_SIZE = 32768
#: Pool ranks tried per stage: the 8 nearest postures for every unsolved row, then the 9th to
#: 32nd, then the 33rd to 128th for the rows still left (on the default set after the hybrid's
#: policy and refinement: 109 of 112 rows, then 2, then 1). A stage costs ~0.05 s.
NEIGHBOURS = (8, 32, 128)
#: IK from a pool posture onto the goals: damped least squares, stability and collision
#: ignored on the way (only the end counts, and it is checked). From postures 5-10 cm away, 12
#: iterations bring 74 % of them within 1 mm and valid, and every row of the default set gets
#: one, in 0.05 s for 744 postures; the constrained refinement brings 95 % in 0.3 s (8
#: iterations), for no more rows solved.
GOAL_IK = DLSConfig(max_iters=12, tol=1e-4)
#: Via points tried per row left without a straight segment: the pool postures nearest its
#: origin (in control steps). On the G1's default set 7 of the 8 rows that no straight
#: segment serves get a two-leg path through one of their 512 nearest postures (1 to 21 of
#: 1024 are reachable in a straight line; 5 of the 8 rows get one from 256).
VIA_POOL = 512
#: Reachable via points per row (fewest steps first) and goal configurations per row (pool
#: rank order) whose second legs are checked: all pairs of the two.
VIA_KEEP = 4
VIA_GOALS = 16


class ConfigurationPool:
    """Valid configurations `q (P, n)` and their hand positions `hands (P, 2, 3)` (world
    frame, m), sampled once with a fixed seed on `model` (its dtype and device) when first
    needed: a query whose pairs all reach needs no pool."""

    def __init__(self, model: KinematicModel, size: int = POOL_SIZE, seed: int = 0,
                 min_margin: float | None = None):
        if size < 1:
            raise ValueError(f"ConfigurationPool: size must be positive, got {size}")
        self.model, self.size, self.seed = model, size, seed
        self.min_margin = EnvConfig().min_margin if min_margin is None else min_margin
        self._q: torch.Tensor | None = None
        self._hands: torch.Tensor | None = None
        self.setup_time_s = 0.0

    def sample(self) -> float:
        """Sample the pool unless done: the seconds this call took (0 once sampled)."""
        if self._q is not None:
            return 0.0
        t0 = time.perf_counter()
        generator = torch.Generator(self.model.device).manual_seed(self.seed)
        self._q, self._hands, _ = sample_valid(self.model, self.size, generator,
                                               self.min_margin)
        self.setup_time_s = time.perf_counter() - t0
        return self.setup_time_s

    @property
    def q(self) -> torch.Tensor:
        self.sample()
        return self._q

    @property
    def hands(self) -> torch.Tensor:
        self.sample()
        return self._hands

    def nearest(self, goals: torch.Tensor, k: int) -> torch.Tensor:
        """The `k` pool configurations `(N, k, n)` whose hands are nearest `goals (N, 2, 3)`
        (Euclidean distance over both hands' 6 coordinates), nearest first."""
        d = torch.cdist(goals.reshape(-1, 6).to(self.hands), self.hands.reshape(-1, 6))
        idx = d.topk(min(k, d.shape[1]), dim=1, largest=False).indices
        return self.q[idx]


def segment_steps(q_from: torch.Tensor, q_to: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """Steps `(N,)` (at least 1) of straight segments `q_from -> q_to (N, n)` so that no joint
    moves more than `step (n,)` per step."""
    return ((q_to - q_from).abs() / step).amax(-1).ceil().clamp_min(1).long()


def segment_points(q_from: torch.Tensor, q_to: torch.Tensor, steps: torch.Tensor,
                   done: int = 0, count: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The points `q_from + (i / steps) (q_to - q_from)`, i = done + 1 .. done + count
    (default: 1..steps), of N segments `(N, n)`, all segments' in order `(sum(count), n)`, and
    the segment of each point `(sum(count),)`. The one definition of a segment's path: what
    is checked is what is executed."""
    count = steps - done if count is None else count
    seg = torch.repeat_interleave(torch.arange(steps.shape[0], device=steps.device), count)
    first = torch.cumsum(count, 0) - count
    i = torch.arange(seg.shape[0], device=steps.device) - first[seg] + 1 + done
    t = (i.to(q_from.dtype) / steps[seg].to(q_from.dtype))[:, None]
    return q_from[seg] + t * (q_to[seg] - q_from[seg]), seg


def segments_valid(model: KinematicModel, q_from: torch.Tensor, q_to: torch.Tensor,
                   steps: torch.Tensor, min_margin: float, eps: float,
                   rounds_from: int | None = None) -> torch.Tensor:
    """Whether every point (`segment_points`) of each segment `(N, n)` is valid: `(N,)` bool.
    All points of all segments in one model call; with `rounds_from = c`, the points are
    checked in rounds (the first c of every segment, then the next 2c, 4c, ... of the
    segments still valid), for many candidates of which most fail early: the same verdicts
    up to rounding at the thresholds (a round of a few rows takes the model's float path)."""
    if rounds_from is not None and rounds_from < 1:
        raise ValueError(f"segments_valid: rounds_from must be >= 1, got {rounds_from}")
    valid = torch.ones(steps.shape[0], dtype=torch.bool, device=steps.device)
    if steps.numel() == 0:
        return valid
    done, size = 0, int(steps.max()) if rounds_from is None else rounds_from
    while True:
        rows = (valid & (steps > done)).nonzero().squeeze(1)
        if rows.numel() == 0:
            return valid
        # points done+1 .. done+size of each remaining segment (fewer where it ends before)
        points, seg = segment_points(q_from[rows], q_to[rows], steps[rows], done,
                                     (steps[rows] - done).clamp(max=size))
        with torch.no_grad():
            ok = model.valid(points, min_margin, eps)
        bad = torch.zeros(rows.numel(), dtype=torch.long, device=steps.device)
        valid[rows] = bad.index_add_(0, seg, (~ok).long()) == 0
        done, size = done + size, 2 * size


def _pad(path: torch.Tensor, length: int) -> torch.Tensor:
    """`path (T+1, N, n)` extended to `length` steps by holding its last configuration."""
    extra = length - path.shape[0]
    return path if extra <= 0 else torch.cat([path, path[-1:].expand(extra, -1, -1)])


@dataclass
class Segments:
    """The chosen path per row: `found (R,)`, `from_end (R,)`, `waypoints (R, W, n)` (its
    origin, W - 2 via points, its goal configuration) and `leg_steps (R, W - 1)` (steps of
    each straight leg between them); rows not found have arbitrary values."""

    found: torch.Tensor
    from_end: torch.Tensor
    waypoints: torch.Tensor
    leg_steps: torch.Tensor

    @property
    def q_to(self) -> torch.Tensor:
        """The goal configurations `(R, n)`."""
        return self.waypoints[:, -1]

    @property
    def steps(self) -> torch.Tensor:
        """Steps of the whole path `(R,)`."""
        return self.leg_steps.sum(1)

    def points(self, row: int) -> torch.Tensor:
        """The path's points after its origin `(steps[row], n)`, leg by leg
        (`segment_points`)."""
        wp, legs = self.waypoints[row], self.leg_steps[row]
        return torch.cat([segment_points(wp[w:w + 1], wp[w + 1:w + 2], legs[w:w + 1])[0]
                          for w in range(legs.shape[0])])


def connect(model: KinematicModel, q_end: torch.Tensor, end_ok: torch.Tensor,
             q_start: torch.Tensor, goals: torch.Tensor, seeds: torch.Tensor, tol: float,
             min_margin: float, eps: float
             ) -> tuple[Segments, torch.Tensor, torch.Tensor]:
    """Steps 1 and 2 of the module docstring for R rows: `q_end`, `q_start (R, n)`, `end_ok
    (R,)`, `goals (R, 2, 3)`, pool `seeds (R, k, n)` (float64, CPU). Returns the segments,
    the goal IK's ends `(R, k, n)` and which of them are goal configurations `(R, k)`. Also
    the trainer's teacher (kin_train.apg, `w_teacher`)."""
    r, k = seeds.shape[:2]
    dev, dt = model.device, model.dtype
    g = goals.to(dev, dt).repeat_interleave(k, 0)
    n = model.n_joints
    q_goal = solve_dls(seeds.reshape(-1, n).to(dev, dt), g, model, GOAL_IK).q_final
    with torch.no_grad():
        hands, ok = model.hands_and_valid(q_goal.to(dev, dt), min_margin, eps)
    reached = ((hands - g).norm(dim=-1).amax(-1) < tol) & ok
    reached = reached.cpu().reshape(r, k)
    q_goal = q_goal.reshape(r, k, n).to("cpu", torch.float64)
    # candidates (origin, goal configuration): from the end first (if valid), then from the
    # start; fewest steps first within each
    step = (model.velocity_limit * model.robot.control_dt).to("cpu", torch.float64)
    cand_from = torch.stack([q_end, q_start], 1)[:, :, None].expand(r, 2, k, n).reshape(r, -1, n)
    cand_to = q_goal[:, None].expand(r, 2, k, n).reshape(r, -1, n)
    cand_steps = segment_steps(cand_from, cand_to, step)  # (R, 2k)
    usable = torch.cat([reached & end_ok[:, None], reached], 1)
    key = cand_steps.double() + (torch.arange(2 * k) >= k).double() * 1e6
    order = torch.where(usable, key, math.inf).argsort(1)
    # the first choice of every row in one model call, then the next two of the rows it
    # leaves, then all their other candidates (a few rows with many candidates: a few calls,
    # not one per rank); the best-ranked valid candidate wins either way
    chosen = torch.full((r,), -1, dtype=torch.long)
    ok_sorted = torch.zeros(r, 2 * k, dtype=torch.bool)
    for ranks in (slice(0, 1), slice(1, 3), slice(3, None)):
        rr, jj = (usable.gather(1, order) & (chosen < 0)[:, None])[:, ranks].nonzero().unbind(1)
        if rr.numel() == 0:
            continue
        jj = jj + ranks.start
        c = order[rr, jj]
        ok_sorted[rr, jj] = segments_valid(
            model, cand_from[rr, c].to(dev, dt), cand_to[rr, c].to(dev, dt),
            cand_steps[rr, c].to(dev), min_margin, eps,
            rounds_from=None if ranks.start == 0 else 2).cpu()
        first = ok_sorted.float().argmax(1)  # the best-ranked valid candidate
        found = ok_sorted.any(1) & (chosen < 0)
        chosen[found] = order[found, first[found]]
    c = chosen.clamp_min(0)
    rows = torch.arange(r)
    segments = Segments(chosen >= 0, chosen < k,
                        torch.stack([cand_from[rows, c], cand_to[rows, c]], 1),
                        cand_steps[rows, c][:, None])
    return segments, q_goal, reached


def connect_via(model: KinematicModel, q_end: torch.Tensor, end_ok: torch.Tensor,
                q_start: torch.Tensor, q_goal: torch.Tensor, goal_ok: torch.Tensor,
                pool: ConfigurationPool, min_margin: float, eps: float,
                via_pool: int = VIA_POOL, keep: int = VIA_KEEP, goals_kept: int = VIA_GOALS
                ) -> Segments:
    """Step 3 of the module docstring for R rows: two-leg paths from the row's end `q_end
    (R, n)` where `end_ok (R,)`, else its start `q_start (R, n)`, through one of the
    `via_pool` pool postures nearest that origin (in control steps) to one of the goal
    configurations `q_goal (R, G, n)` where `goal_ok (R, G)`: the second legs from the `keep`
    reachable via points with the fewest steps to the first `goals_kept` goal configurations
    of each row. float64, CPU."""
    origin = torch.where(end_ok[:, None], q_end, q_start)
    dev, dt = model.device, model.dtype
    step = (model.velocity_limit * model.robot.control_dt).to("cpu", torch.float64)
    r, n = origin.shape
    pool_q = pool.q.to("cpu", torch.float64)
    # the via candidates: the pool postures fewest steps from each origin
    away = torch.stack([((pool_q - o) / step).abs().amax(1) for o in origin])  # (R, P)
    near = away.topk(min(via_pool, pool_q.shape[0]), dim=1, largest=False).indices
    vias = pool_q[near]  # (R, K, n)
    k = vias.shape[1]
    a = origin[:, None].expand(r, k, n).reshape(-1, n)
    first = segment_steps(a, vias.reshape(-1, n), step)
    ok1 = segments_valid(model, a.to(dev, dt), vias.reshape(-1, n).to(dev, dt), first.to(dev),
                         min_margin, eps, rounds_from=1).cpu().reshape(r, k)
    # per row the `keep` reachable vias with the fewest steps
    first = first.reshape(r, k)
    rank = torch.where(ok1, first.double(), math.inf).argsort(1)[:, :keep]
    kept_ok = ok1.gather(1, rank)  # (R, M)
    kept = vias.gather(1, rank[..., None].expand(-1, -1, n))  # (R, M, n)
    kept_first = first.gather(1, rank)
    # every (kept via, goal configuration) pair of a row: the second legs
    goal_ok = goal_ok & (goal_ok.cumsum(1) <= goals_kept)
    usable = kept_ok[:, :, None] & goal_ok[:, None, :]  # (R, M, G)
    rr, mm, gg = usable.nonzero().unbind(1)
    found = torch.zeros(r, dtype=torch.bool)
    waypoints = torch.zeros(r, 3, n, dtype=torch.float64)
    leg_steps = torch.ones(r, 2, dtype=torch.long)
    if rr.numel() == 0:
        return Segments(found, end_ok, waypoints, leg_steps)
    b_from, b_to = kept[rr, mm], q_goal[rr, gg]
    second = segment_steps(b_from, b_to, step)
    ok2 = segments_valid(model, b_from.to(dev, dt), b_to.to(dev, dt), second.to(dev),
                         min_margin, eps, rounds_from=1).cpu()
    total = torch.where(ok2, (kept_first[rr, mm] + second).double(), math.inf)
    for row in rr[ok2].unique().tolist():  # the fewest steps over the row's valid pairs
        j = torch.where(rr == row, total, math.inf).argmin()
        found[row] = True
        waypoints[row] = torch.stack([origin[row], b_from[j], b_to[j]])
        leg_steps[row] = torch.stack([kept_first[row, mm[j]], second[j]])
    return Segments(found, end_ok, waypoints, leg_steps)


def with_fallback(
    q_path: torch.Tensor,
    iterations: torch.Tensor,
    q_start: torch.Tensor,
    goals: torch.Tensor,
    model: KinematicModel,
    pool: ConfigurationPool | None = None,
    tol: float = 1e-3,
    neighbours: tuple[int, ...] = NEIGHBOURS,
    min_margin: float | None = None,
    eps: float = 1e-5,
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Re-plan the rows of `q_path (T+1, N, n)` (float64, CPU; `iterations (N,)` its steps
    per row) that end further than `tol` (m) from `goals (N, 2, 3)` or invalid, as the module
    docstring describes. `q_start (N, n)`: where each path starts; `pool`: built on `model`
    if not given (its setup time is in the info, not in `time_s`). `neighbours`: increasing
    pool ranks per stage: (8, 32, 128) tries the 8 nearest postures for every row, then the
    9th to 32nd for the rows still without a segment, then the 33rd to 128th.

    Returns the new path `(T'+1, N, n)`, iterations `(N,)` and info: `rows` (how many were
    re-planned), `replaced` (paths that now end at a goal configuration), `from_end` /
    `from_start` (where their segments start), `goal_configs` (rows with at least one goal
    configuration), `per_stage` (rows replaced by a straight segment per stage), `via` (rows
    replaced by a two-leg path through a via point, step 3), `segment_steps_max`, `time_s`
    (the whole fallback, including the checks) and `pool_setup_s`."""
    min_margin = EnvConfig().min_margin if min_margin is None else min_margin
    if not tol > 0:
        raise ValueError(f"with_fallback: tol must be positive, got {tol}")
    ranks = (0, *neighbours)
    if any(b <= a for a, b in zip(ranks, ranks[1:])):
        raise ValueError(f"with_fallback: neighbours must be positive and increasing, got "
                         f"{neighbours}")
    t0 = time.perf_counter()
    with torch.no_grad():
        hands, end_ok = model.hands_and_valid(q_path[-1].to(model.device, model.dtype),
                                              min_margin, eps)
    end_ok = end_ok.cpu()
    err = (hands - goals.to(hands)).norm(dim=-1).amax(-1).cpu()
    rows = ((err >= tol) | ~end_ok).nonzero().squeeze(1)
    info = {"tol_m": tol, "neighbours": list(neighbours), "rows": int(rows.numel()),
            "replaced": 0, "from_end": 0, "from_start": 0, "goal_configs": 0, "per_stage": [],
            "segment_steps_max": 0, "pool_setup_s": 0.0}
    if rows.numel():  # the pool's one-off sampling is reported apart from time_s
        pool = ConfigurationPool(model, min_margin=min_margin) if pool is None else pool
        info["pool_setup_s"] = pool.sample()
        t0 += info["pool_setup_s"]
    out, iterations = q_path, iterations.clone()
    n, width = q_path.shape[2], ranks[-1]
    if rows.numel():
        width = min(width, pool.q.shape[0])  # a small pool has fewer ranks than asked
    # every row's goal configurations, pool rank by rank (for the via stage)
    q_goal = torch.zeros(rows.numel(), width, n, dtype=torch.float64)
    goal_ok = torch.zeros(rows.numel(), width, dtype=torch.bool)
    todo = torch.arange(rows.numel())

    def record(seg: Segments) -> None:
        info["from_end"] += int((seg.found & seg.from_end).sum())
        info["from_start"] += int((seg.found & ~seg.from_end).sum())
        if seg.found.any():
            info["segment_steps_max"] = max(info["segment_steps_max"],
                                            int(seg.steps[seg.found].max()))

    for lo, hi in zip(ranks, ranks[1:]):
        if todo.numel() == 0:
            break
        cols = rows[todo]
        seeds = pool.nearest(goals[cols].to(pool.hands), hi)[:, lo:].to("cpu", torch.float64)
        if seeds.shape[1] == 0:  # the pool has no more ranks
            break
        hi = lo + seeds.shape[1]
        seg, q_goal[todo, lo:hi], goal_ok[todo, lo:hi] = connect(
            model, q_path[-1, cols], end_ok[cols], q_start[cols].double(), goals[cols].double(),
            seeds, tol, min_margin, eps)
        out, iterations = _append(out, iterations, cols, seg)
        info["per_stage"].append(int(seg.found.sum()))
        record(seg)
        todo = todo[~seg.found]
    todo = todo[goal_ok[todo].any(1)]
    info["via"] = 0
    if todo.numel():
        cols = rows[todo]
        seg = connect_via(model, q_path[-1, cols], end_ok[cols], q_start[cols].double(),
                          q_goal[todo], goal_ok[todo], pool, min_margin, eps)
        out, iterations = _append(out, iterations, cols, seg)
        info["via"] = int(seg.found.sum())
        record(seg)
    info |= {"replaced": info["from_end"] + info["from_start"],
             "goal_configs": int(goal_ok.any(1).sum()), "time_s": time.perf_counter() - t0}
    return out, iterations, info


def _append(q_path: torch.Tensor, iterations: torch.Tensor, cols: torch.Tensor,
            seg: Segments) -> tuple[torch.Tensor, torch.Tensor]:
    """The paths with the found segments: appended after the row's last step (origin: its
    end) or right after its start (origin: the start; the old path is dropped)."""
    if not seg.found.any():
        return q_path, iterations
    begin = torch.where(seg.from_end, iterations[cols], 0)
    steps = seg.steps
    length = max(q_path.shape[0], int((begin + steps)[seg.found].max()) + 1)
    out = _pad(q_path, length).clone()
    iterations = iterations.clone()
    for j in seg.found.nonzero().squeeze(1).tolist():
        col, b, n = int(cols[j]), int(begin[j]), int(steps[j])
        out[b + 1:b + n + 1, col] = seg.points(j).to(out.dtype)
        out[b + n + 1:, col] = seg.q_to[j]
        iterations[col] = b + n
    return out, iterations
