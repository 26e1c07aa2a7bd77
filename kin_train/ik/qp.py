"""A small batched QP solver for constrained IK steps: a primal active-set method.

For every row n of a batch at once it solves

    min_x  1/2 x^T H x + c^T x   s.t.  lb <= x <= ub,   C x <= b

with H (N, d, d) positive definite, box bounds (N, d) and g general rows C (N, g, d)
(b = +inf marks an unused row). It starts from x = 0, which must be feasible (lb <= 0 <= ub,
b >= 0: the IK steps here are built so), and keeps every iterate feasible. Each iteration
solves the equality-constrained problem on the working set (box-active variables fixed at
their bound, active general rows as equalities: one masked (d + g)-square KKT solve for all
unfinished rows), then either stops at the first blocking constraint and adds it, or moves
the full step and checks the multipliers there: all non-negative means optimal, otherwise
the most negative one leaves the working set. Finished rows drop out of the batch. After
`max_iter` iterations an unfinished row still holds a feasible point no worse than x = 0.
There is no Python loop over rows.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class QPResult:
    x: torch.Tensor  # (N, d) the minimiser (where done), always feasible
    done: torch.Tensor  # (N,) bool: KKT conditions hold
    iterations: int  # active-set iterations run


def solve_qp(
    H: torch.Tensor,
    c: torch.Tensor,
    lb: torch.Tensor,
    ub: torch.Tensor,
    C: torch.Tensor | None = None,
    b: torch.Tensor | None = None,
    max_iter: int = 20,
) -> QPResult:
    """Minimise the batched QP above; see the module docstring."""
    n, d = c.shape
    dtype, device = c.dtype, c.device
    if C is None or b is None:
        C, b = c.new_zeros(n, 0, d), c.new_zeros(n, 0)
    g = C.shape[1]
    used = torch.isfinite(b) & (C.abs().sum(-1) > 0)
    b = torch.where(used, b, torch.inf)
    eye_all = torch.eye(d + g, dtype=dtype, device=device)
    zeros_gg = torch.zeros(n, g, g, dtype=dtype, device=device)
    KKT_all = torch.cat([torch.cat([H, C.transpose(1, 2)], dim=2),
                         torch.cat([C, zeros_gg], dim=2)], dim=1)  # (N, d+g, d+g)
    scale_all = H.diagonal(dim1=1, dim2=2).amax(-1).clamp_min(1e-30)

    x_out = torch.zeros_like(c)
    done_out = torch.zeros(n, dtype=torch.bool, device=device)
    # Working state of the unfinished rows `idx`.
    idx = torch.arange(n, device=device)
    x = torch.zeros_like(c)
    at_lo = torch.zeros(n, d, dtype=torch.bool, device=device)
    at_hi = torch.zeros_like(at_lo)
    active = torch.zeros(n, g, dtype=torch.bool, device=device)
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007 (the count is returned)
        Hs, cs, lbs, ubs = H[idx], c[idx], lb[idx], ub[idx]
        Cs, bs, useds, scale = C[idx], b[idx], used[idx], scale_all[idx]
        m = idx.shape[0]
        fixed = at_lo | at_hi
        replace = torch.cat([fixed, ~active], dim=1)
        K = torch.where(replace[..., None], eye_all, KKT_all[idx])
        # Keep systems with active rows that depend only on fixed variables solvable.
        reg = torch.cat([torch.zeros(m, d, dtype=dtype, device=device), active.to(dtype)], 1)
        K = K - torch.diag_embed(1e-12 * scale[:, None] * reg)
        rhs = torch.cat([torch.where(at_lo, lbs, torch.where(at_hi, ubs, -cs)),
                         torch.where(active, bs, 0.0)], dim=1)
        sol = torch.linalg.solve(K, rhs)
        x_star, nu = sol[:, :d], sol[:, d:]
        p = x_star - x
        # Largest feasible step along p: box, then general rows.
        ratio_hi = torch.where(~fixed & (p > 0), (ubs - x) / p.clamp_min(1e-300), torch.inf)
        ratio_lo = torch.where(~fixed & (p < 0), (lbs - x) / p.clamp_max(-1e-300), torch.inf)
        Cp = (Cs @ p[..., None])[..., 0]
        Cx = (Cs @ x[..., None])[..., 0]
        ratio_c = torch.where(~active & useds & (Cp > 1e-300), (bs - Cx) / Cp.clamp_min(1e-300),
                              torch.inf)
        ratios = torch.cat([ratio_hi, ratio_lo, ratio_c], dim=1).clamp_min(0.0)
        step, block = ratios.min(dim=1)
        blocked = step < 1.0
        x = x + step.clamp_max(1.0)[:, None] * p
        rows = torch.arange(m, device=device)
        add = torch.zeros(m, 2 * d + g, dtype=torch.bool, device=device)
        add[rows, block] = blocked
        # Full steps end at the working-set optimum: check the multipliers there.
        grad = (Hs @ x[..., None])[..., 0] + cs + (Cs.transpose(1, 2) @ nu[..., None])[..., 0]
        lam = torch.cat([torch.where(at_hi, -grad, torch.inf), torch.where(at_lo, grad, torch.inf),
                         torch.where(active, nu, torch.inf)], dim=1)
        worst, which = lam.min(dim=1)
        release = ~blocked & (worst < -1e-9 * scale)
        finished = ~blocked & ~release
        drop = torch.zeros_like(add)
        drop[rows, which] = release
        at_hi = (at_hi | add[:, :d]) & ~drop[:, :d]
        at_lo = (at_lo | add[:, d:2 * d]) & ~drop[:, d:2 * d]
        active = (active | add[:, 2 * d:]) & ~drop[:, 2 * d:]
        x_out[idx] = x
        done_out[idx] = finished
        keep = ~finished
        if not bool(keep.any()):
            break
        idx, x, at_lo, at_hi, active = idx[keep], x[keep], at_lo[keep], at_hi[keep], active[keep]
    x_out = torch.minimum(torch.maximum(x_out, lb), ub)
    return QPResult(x_out, done_out, it)
