"""A classical fallback for the pairs a learned solver leaves unsolved.

    from kin_train.fallback import with_fallback
    q_path, iterations, info = with_fallback(q_path, iterations, q_start, goals, model)

The policy (with refinement) solves most pairs in a fraction of a millisecond each; the pairs
it misses are mostly far misses where it went around the wrong side of an arm or the torso, and
the constrained QP IK of `kin_train.baselines.constrained` solves most of those from the start
configuration. `with_fallback` re-plans exactly those rows: every row whose path ends with a
hand further than `tol` from its goal, or in an invalid configuration, is solved again from its
start by the constrained IK (batched over those rows, a capped iteration budget), and the new
path replaces the old one where it ends valid and either closer to the goals or where the old
one ended invalid. Only the ends are checked here: the constrained solver's line search keeps
its paths valid at every step from a valid start, and the paths it is given are assumed valid
along the way too (the shielded policy's and the refinement's are, by construction). The
planner decides before anything is executed: the path judged is the one returned.
"""

from __future__ import annotations

import time
from dataclasses import replace

import torch

from kin_train.baselines.constrained import ConstrainedConfig, ConstrainedIK
from kin_train.env import EnvConfig
from kin_train.model import KinematicModel

#: The constrained solver's defaults with a budget of 30 iterations: on the 79 rows of the
#: default set that the (unshielded) policy+refine left over 1 mm, it solved 59 in 30
#: iterations and 60 in 200, at twice the time.
FALLBACK_CONFIG = replace(ConstrainedConfig(), max_iters=30)


def _pad(path: torch.Tensor, length: int) -> torch.Tensor:
    """`path (T+1, N, 13)` extended to `length` steps by holding its last configuration."""
    extra = length - path.shape[0]
    return path if extra <= 0 else torch.cat([path, path[-1:].expand(extra, -1, -1)])


def with_fallback(
    q_path: torch.Tensor,
    iterations: torch.Tensor,
    q_start: torch.Tensor,
    goals: torch.Tensor,
    model: KinematicModel,
    tol: float = 1e-3,
    config: ConstrainedConfig | None = None,
    min_margin: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, dict]:
    """Re-plan the rows of `q_path (T+1, N, 13)` (float64, CPU; `iterations (N,)` its steps
    per row) that end further than `tol` (m) from `goals (N, 2, 3)`, from `q_start (N, 13)`,
    with the constrained IK on `model`. Valid: ZMP margin at least `min_margin` (default
    EnvConfig's) and no box pair overlapping, as the evaluation judges.

    Returns the new path `(T'+1, N, 13)`, iterations `(N,)` and info: `rows` (how many were
    re-planned), `replaced` (how many paths were replaced), `time_s` (the whole fallback,
    including the check) and the solver's settings."""
    cfg = config or FALLBACK_CONFIG
    min_margin = EnvConfig().min_margin if min_margin is None else min_margin
    t0 = time.perf_counter()
    if not tol > 0:
        raise ValueError(f"with_fallback: tol must be positive, got {tol}")
    g = goals.to(model.device, model.dtype)
    with torch.no_grad():
        end = model(q_path[-1].to(model.device, model.dtype))
    err = (end.hands - g).norm(dim=-1).amax(-1).cpu()
    valid = end.valid(min_margin).cpu()
    rows = ((err >= tol) | ~valid).nonzero().squeeze(1)
    info = {"tol_m": tol, "rows": int(rows.numel()), "replaced": 0,
            "config": {"max_iters": cfg.max_iters}}
    if rows.numel() == 0:
        info["time_s"] = time.perf_counter() - t0
        return q_path, iterations, info
    result = ConstrainedIK(model, cfg).solve(q_start[rows], goals[rows])
    with torch.no_grad():
        new_end = model(result.q_final.to(model.device, model.dtype))
    new_err = (new_end.hands - g[rows.to(model.device)]).norm(dim=-1).amax(-1).cpu()
    better = new_end.valid(min_margin).cpu() & ((new_err < err[rows]) | ~valid[rows])
    length = max(q_path.shape[0], result.q_path.shape[0])
    out = _pad(q_path, length).clone()
    take = rows[better]
    out[:, take] = _pad(result.q_path, length)[:, better].to(out.dtype)
    iterations = iterations.clone()
    iterations[take] = result.iterations[better]
    info.update(replaced=int(better.sum()), time_s=time.perf_counter() - t0)
    return out, iterations, info
