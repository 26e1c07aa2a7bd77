"""Baseline (b): constrained IK on the differentiable kinematic model, batched over pairs.

Each iteration, for every unfinished row at a valid configuration q (stable with the
minimum margin, collision-free), solves the QP

    min_dq  1/2 |J dq - e|^2 + 1/2 mu |dq|^2 + posture term
    s.t.    lower - q <= dq <= upper - q                                   joint limits
            -grad_margin . dq <= gain * (margin - min_margin - eps)        ZMP stays inside
            grad_depth_p . dq <= gain * (-depth_p - eps)   for the k pairs closest to contact

(J the augmented 6x13 hand Jacobian, e the stacked hand errors; the right-hand sides are
clamped at 0 so that dq = 0 is always feasible; the posture term pulls the joints towards
mid-range, mostly in the hands' null space, and fades out within `posture_fade` of the goals,
which keeps rows out of joint-limit corners) with the batched active-set solver in
`kin_train.ik.qp`, and scaled down as a whole so that no joint moves more than the
trust region. The step is then checked on the full nonlinear model with a backtracking line
search over step fractions (1, then 1/2, 1/4, 1/8 in one model call): it is accepted only if
the new configuration is valid (margin >= min_margin + eps, every pair depth <= -eps) and the
hand error decreases. Accepted steps shrink the Levenberg-Marquardt damping mu, rejected steps
grow it and the row stays put. So every configuration on the path is valid and the error is
monotone. A row finishes when both hands are within `tol`, when its error has not improved by
`stall_tol` over `stall_iters` iterations, or at `max_iters`.

`ConstrainedIK.solve` is also the engine of `kin_train.deploy.refine` (few iterations from a
configuration near the goal).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from kin_train.env import EnvConfig
from kin_train.ik.common import SolveResult, clip_to_limits, stack_path
from kin_train.ik.kinematics import linearizer
from kin_train.ik.qp import solve_qp
from kin_train.model import KinematicModel, is_valid


@dataclass
class ConstrainedConfig:
    """Parameters of the constrained IK solver."""

    max_iters: int = 200
    """Iteration budget per pair."""
    tol: float = 1e-4
    """Stop a row when both hand errors are below this (m)."""
    damping: float = 1e-3
    """Initial Levenberg-Marquardt damping mu (m^2)."""
    damping_min: float = 1e-7
    """Smallest damping after a run of accepted steps."""
    damping_max: float = 10.0
    """Largest damping; a row rejected at this damping counts as stalled."""
    trust_region: float = 0.2
    """Largest change of any joint per iteration (rad); larger steps are scaled down."""
    k_pairs: int = 3
    """Collision pairs per row linearised as constraints (those closest to contact)."""
    activation: float = 0.03
    """Pairs whose SAT depth is above -activation (m) are constrained."""
    gain: float = 0.9
    """Fraction of the remaining slack a linearised constraint may use per step."""
    eps: float = 1e-5
    """Safety margin (m) on the stability margin and on pair depths for accepting a step."""
    line_search: tuple[float, ...] = (1.0, 0.5, 0.25, 0.125)
    """Step fractions tried in order."""
    line_search_rows: int = 512
    """Up to this many candidate rows (fractions x rows searched), every fraction goes into one
    model call; above it the first fraction is tried alone first. An eager model call costs
    about the same up to a few hundred rows, so late iterations, with few rows left, make one
    call instead of two; early ones, with many rows, avoid evaluating fractions most rows do not
    need. The result is the same either way."""
    stall_iters: int = 20
    """A row whose error has not improved by stall_tol in this many iterations stops."""
    stall_tol: float = 1e-6
    """Improvement (m, of the larger hand error) that counts as progress."""
    qp_iters: int = 30
    """Active-set iterations of the QP per step."""
    posture_weight: float = 0.01
    """Weight w of a secondary term 1/2 w f sum_j ((dq_j - f beta (mid_j - q_j)) / span_j)^2
    pulling each joint towards the middle of its range (span_j its range, beta =
    posture_step); f = min(1, error / posture_fade) fades it out near the goals. 0: off."""
    posture_step: float = 1.0
    """beta: the fraction of the way to mid-range the posture term asks for per iteration
    (mostly taken in the hands' null space; the trust region bounds the whole step)."""
    posture_fade: float = 0.05
    """Hand error (m) below which the posture term fades linearly to zero."""
    buffer: float = 0.0
    """The linearised constraints aim this far (m) inside the stability margin and pair
    clearance; the acceptance test itself only asks for eps (the buffer absorbs curvature)."""
    min_margin: float | None = None
    """Minimum ZMP margin (m); None: the environment's (EnvConfig().min_margin)."""


class ConstrainedIK:
    """Constrained Jacobian IK on `model` (its device and dtype)."""

    def __init__(self, model: KinematicModel, config: ConstrainedConfig | None = None):
        self.model = model
        self.cfg = config or ConstrainedConfig()
        self.min_margin = (EnvConfig().min_margin if self.cfg.min_margin is None
                           else self.cfg.min_margin)
        self.lin = linearizer(model)

    def valid(self, margin: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """(N,) bool: the acceptance test (stricter than the evaluation's by eps)."""
        return is_valid(margin, depth, self.min_margin, self.cfg.eps)

    def constraints(self, q: torch.Tensor, margin: torch.Tensor, depth: torch.Tensor, lin
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The linearised constraints on a step dq at valid `q (N, n)` (margins `(N,)`, pair
        depths `(N, P)`, `lin` its Linearization): bounds `lb, ub (N, n)` (joint limits) and
        rows `C (N, 1 + k, n)`, `b (N, 1 + k)` with C dq <= b (ZMP margin, the k closest
        pairs; b = inf for pairs beyond `activation`). dq = 0 is always feasible."""
        cfg, m = self.cfg, self.model
        lb = (m.lower - q).clamp_max(0.0)
        ub = (m.upper - q).clamp_min(0.0)
        C = torch.cat([-lin.margin_grad[:, None, :], lin.pair_grad], dim=1)
        b_margin = cfg.gain * (margin - self.min_margin - cfg.eps - cfg.buffer)
        b_pairs = cfg.gain * (-lin.pair_depth - cfg.eps - cfg.buffer)
        b = torch.cat([b_margin[:, None], b_pairs], dim=1).clamp_min(0.0)
        off = torch.cat([torch.zeros_like(b_margin[:, None], dtype=torch.bool),
                         lin.pair_depth <= -cfg.activation], dim=1)
        return lb, ub, C, torch.where(off, torch.inf, b)

    @torch.no_grad()
    def project(self, q: torch.Tensor, dq: torch.Tensor, margin: torch.Tensor,
                depth: torch.Tensor, bound: torch.Tensor | None = None) -> torch.Tensor:
        """The step closest to `dq (N, n)` (Euclidean, in joint space) that satisfies the
        linearised constraints at valid `q` (see `constraints`), with |dq_j| <= `bound (13,)`
        if given: a safety filter's projection (kin_train.deploy.shield)."""
        lin = self.lin.linearize(q, depth, self.cfg.k_pairs, self.cfg.activation)
        lb, ub, C, b = self.constraints(q, margin, depth, lin)
        if bound is not None:
            lb, ub = torch.maximum(lb, -bound), torch.minimum(ub, bound)
        eye = torch.eye(q.shape[1], dtype=q.dtype, device=q.device).expand(q.shape[0], -1, -1)
        return solve_qp(eye, -dq, lb, ub, C, b, max_iter=self.cfg.qp_iters).x

    @torch.no_grad()
    def step_direction(self, q: torch.Tensor, e: torch.Tensor, margin: torch.Tensor,
                       depth: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
        """The QP step `dq (N, n)` at valid `q` with hand errors `e (N, 6)`."""
        cfg, m = self.cfg, self.model
        lin = self.lin.linearize(q, depth, cfg.k_pairs, cfg.activation)
        J = lin.J_hands
        eye = torch.eye(q.shape[1], dtype=q.dtype, device=q.device)
        H = J.transpose(1, 2) @ J + mu[:, None, None] * eye
        c = -(J.transpose(1, 2) @ e[..., None])[..., 0]
        if cfg.posture_weight > 0:
            err = e.reshape(-1, 2, 3).norm(dim=-1).amax(-1)
            f = (err / cfg.posture_fade).clamp_max(1.0)[:, None]  # (N, 1)
            wj = cfg.posture_weight * f / (m.upper - m.lower) ** 2  # (N, n)
            H = H + torch.diag_embed(wj)
            c = c - wj * f * cfg.posture_step * (0.5 * (m.lower + m.upper) - q)
        lb, ub, C, b = self.constraints(q, margin, depth, lin)
        dq = solve_qp(H, c, lb, ub, C, b, max_iter=cfg.qp_iters).x
        # Trust region: scale the whole step (the feasible set is convex and holds dq = 0, so
        # the scaled step stays feasible).
        biggest = dq.abs().amax(-1, keepdim=True)
        return dq * (cfg.trust_region / biggest.clamp_min(cfg.trust_region))

    @torch.no_grad()
    def line_search(self, q: torch.Tensor, dq: torch.Tensor, goals: torch.Tensor,
                    hands: torch.Tensor, margin: torch.Tensor, depth: torch.Tensor):
        """Backtracking along `dq (R, n)` from valid `q (R, n)` with goals and current hands
        `(R, 6)`, margins `(R,)` and pair depths `(R, P)`: per row the first fraction of
        `line_search` whose configuration is valid and closer to the goals. With more than
        `line_search_rows` candidates the first fraction is tried for every row, the remaining
        ones stacked into one model call for the rows it rejected; otherwise all fractions go
        into one call (the result is that of a sequential search either way). Returns
        `accepted (R,)` and the new q, hands, margin and depth (unchanged where not
        accepted)."""
        m = self.model
        q, hands, margin, depth = q.clone(), hands.clone(), margin.clone(), depth.clone()
        e = goals - hands
        sq_err = (e * e).sum(-1)
        accepted = torch.zeros(q.shape[0], dtype=torch.bool, device=q.device)
        fracs = list(self.cfg.line_search)
        groups = [fracs] if len(fracs) * q.shape[0] <= self.cfg.line_search_rows \
            else [fracs[:1], fracs[1:]]
        for group in groups:
            todo = (~accepted).nonzero().squeeze(-1)
            if todo.numel() == 0 or not group:
                break
            f = torch.tensor(group, dtype=q.dtype, device=q.device)  # (F,)
            qc = clip_to_limits(q[todo][None] + f[:, None, None] * dq[todo][None],
                                m.lower, m.upper).reshape(-1, q.shape[1])  # (F * T, 13)
            sc = m(qc)
            hc = sc.hands.reshape(len(group), -1, 6)
            ec = goals[todo][None] - hc
            ok = (self.valid(sc.margin, sc.pair_depth).reshape(len(group), -1)
                  & ((ec * ec).sum(-1) < sq_err[todo][None]))  # (F, T)
            hit = ok.any(0)
            first = ok.to(torch.uint8).argmax(0)  # the first passing fraction of each row
            sel = (first * todo.shape[0] + torch.arange(todo.shape[0], device=q.device))[hit]
            rows = todo[hit]
            q[rows], hands[rows] = qc[sel], hc.reshape(-1, 6)[sel]
            margin[rows], depth[rows] = sc.margin[sel], sc.pair_depth[sel]
            accepted[rows] = True
        return accepted, q, hands, margin, depth

    @torch.no_grad()
    def solve(self, q_start: torch.Tensor, goals: torch.Tensor, record_path: bool = True,
              max_iters: int | None = None) -> SolveResult:
        """Solve N pairs from `q_start (N, n)` to `goals (N, 2, 3)`.

        Rows whose start is not valid are left where they are (info["invalid_start"]).
        """
        cfg, m = self.cfg, self.model
        max_iters = cfg.max_iters if max_iters is None else max_iters
        t0 = time.perf_counter()
        q = clip_to_limits(q_start.to(m.device, m.dtype).clone(), m.lower, m.upper)
        goals = goals.to(m.device, m.dtype).reshape(-1, 6)
        n = q.shape[0]
        s = m(q)
        hands, margin, depth = s.hands.reshape(n, 6), s.margin, s.pair_depth
        err = (goals - hands).reshape(n, 2, 3).norm(dim=-1).amax(-1)
        err_start = err.clone()
        mu = torch.full((n,), cfg.damping, dtype=m.dtype, device=m.device)
        best = err.clone()
        since_best = torch.zeros(n, dtype=torch.long, device=m.device)
        iterations = torch.zeros(n, dtype=torch.long, device=m.device)
        valid_start = self.valid(margin, depth)
        active = valid_start & (err >= cfg.tol)
        accepted_total = rejected_total = 0
        path = [q.clone()] if record_path else []
        for _ in range(max_iters):
            idx = active.nonzero().squeeze(-1)
            if idx.numel() == 0:
                break
            qa, ea = q[idx], goals[idx] - hands[idx]
            dq = self.step_direction(qa, ea, margin[idx], depth[idx], mu[idx])
            accepted, q_new, h_new, m_new, d_new = self.line_search(
                qa, dq, goals[idx], hands[idx], margin[idx], depth[idx])
            rows = idx[accepted]
            q[rows], hands[rows] = q_new[accepted], h_new[accepted]
            margin[rows], depth[rows] = m_new[accepted], d_new[accepted]
            n_acc = int(accepted.sum())
            accepted_total += n_acc
            rejected_total += idx.numel() - n_acc
            mu[idx] = torch.where(accepted, (mu[idx] * 0.3).clamp_min(cfg.damping_min),
                                  mu[idx] * 10.0)
            iterations[idx] += 1
            err_a = (goals[idx] - hands[idx]).reshape(-1, 2, 3).norm(dim=-1).amax(-1)
            err[idx] = err_a
            improved = err_a < best[idx] - cfg.stall_tol
            best[idx] = torch.where(improved, err_a, best[idx])
            since_best[idx] = torch.where(improved, 0, since_best[idx] + 1)
            stop = (err_a < cfg.tol) | (since_best[idx] >= cfg.stall_iters) \
                | (mu[idx] > cfg.damping_max)
            active[idx[stop]] = False
            if record_path:
                path.append(q.clone())
        elapsed = time.perf_counter() - t0
        # (the settings are flat: vars is asdict without its deep copies, a fifth of a ms)
        info = {"solver": "constrained", **vars(cfg), "min_margin": self.min_margin,
                "accepted_steps": accepted_total, "rejected_steps": rejected_total,
                "invalid_start": int((~valid_start).sum())}
        info["line_search"] = list(cfg.line_search)
        q_path = stack_path(path) if record_path else q[None].detach().cpu().double()
        return SolveResult(q_path, iterations.cpu(), elapsed, batched=True, info=info,
                           error_start=err_start.cpu(), error_final=err.cpu(),
                           valid_start=valid_start.cpu())


def solve_constrained(q_start: torch.Tensor, goals: torch.Tensor, model: KinematicModel,
                      config: ConstrainedConfig | None = None) -> SolveResult:
    """Baseline (b) on N pairs (see the module docstring)."""
    return ConstrainedIK(model, config).solve(q_start, goals)
