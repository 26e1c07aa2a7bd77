"""Refinement: polish configurations near their goals with a few constrained Jacobian steps.

    from kin_train.deploy.refine import refine
    q_refined, info = refine(traj.q[-1], goals, model)       # e.g. a policy's final state

All N rows at once, in torch, with no Python loop over rows: the constrained IK step of
`kin_train.ik.constrained` (augmented hand Jacobian, Levenberg-Marquardt damping,
linearised ZMP-margin and box-penetration constraints in a batched QP, trust region) with a
backtracking line search that accepts a step only if the new configuration is stable with the
minimum margin, collision-free and closer to the goals. Every configuration on the refined
path is therefore valid, and no row ends further from its goals than it started. Rows that
start invalid (unstable or colliding) are left untouched and flagged in `info`.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from kin_train.ik.constrained import ConstrainedConfig, ConstrainedIK
from kin_train.model import KinematicModel

#: Refinement settings: near-Gauss-Newton damping, no posture term, short budget, early stall
#: detection.
REFINE_CONFIG = ConstrainedConfig(max_iters=12, tol=1e-4, damping=1e-5, trust_region=0.1,
                                  stall_iters=4, damping_max=1e-1, posture_weight=0.0)


def refine(
    q: torch.Tensor,
    goals: torch.Tensor,
    model: KinematicModel,
    max_iters: int | None = None,
    tol: float | None = None,
    config: ConstrainedConfig | None = None,
    record_path: bool = False,
) -> tuple[torch.Tensor, dict]:
    """Refine `q (N, n)` towards `goals (N, 2, 3)` on `model` (its device and dtype).

    Returns `q_refined (N, n)` (the input's dtype and device) and `info` with `iterations
    (N,)`, `error_before`/`error_after (N,)` (larger hand error, m), `converged (N,)` (below
    `tol`), `invalid_start (N,)`, `time_s` (wall time of the whole batch) and, with
    `record_path`, `path (T+1, N, n)` (every iteration a step, float64 CPU)."""
    cfg = config or REFINE_CONFIG
    if max_iters is not None:
        cfg = replace(cfg, max_iters=max_iters)
    if tol is not None:
        cfg = replace(cfg, tol=tol)
    solver = ConstrainedIK(model, cfg)
    q_in = q.detach()
    result = solver.solve(q_in, goals, record_path=record_path)
    q_out = result.q_final.to(q_in.device, q_in.dtype)
    after = result.error_final  # the solver's own bookkeeping: no extra model calls
    info = {
        "iterations": result.iterations,
        "error_before": result.error_start,
        "error_after": after,
        "converged": after < cfg.tol,
        "invalid_start": ~result.valid_start,
        "time_s": result.solve_time_s,
        "config": result.info,
    }
    if record_path:
        info["path"] = result.q_path
    return q_out, info


def perturbed_valid(
    q_centre: torch.Tensor,
    sigma: float,
    model: KinematicModel,
    generator: torch.Generator,
    min_margin: float,
    rounds: int = 50,
) -> torch.Tensor:
    """Valid configurations near `q_centre (N, n)`: q_centre + N(0, sigma^2) per joint,
    clipped to the joint limits, re-drawn per row until stable with `min_margin` and
    collision-free (rows never valid after `rounds` draws keep q_centre). Used to stand in
    for a policy's final configurations when no trained policy exists."""
    q_centre = q_centre.to(model.device, model.dtype)
    out = q_centre.clone()
    todo = torch.ones(q_centre.shape[0], dtype=torch.bool, device=model.device)
    with torch.no_grad():
        for _ in range(rounds):
            idx = todo.nonzero().squeeze(-1)
            if idx.numel() == 0:
                break
            noise = torch.randn(idx.shape[0], q_centre.shape[1], generator=generator,
                                dtype=model.dtype, device=model.device) * sigma
            cand = torch.minimum(torch.maximum(q_centre[idx] + noise, model.lower), model.upper)
            s = model(cand)
            ok = s.valid(min_margin)
            out[idx[ok]] = cand[ok]
            todo[idx[ok]] = False
    return out
