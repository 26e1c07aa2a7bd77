"""Baseline (a): damped-least-squares IK on the augmented Jacobian of both hands.

    dq = J^T (J J^T + lambda^2 I)^-1 e,   e = (goal_l - hand_l, goal_r - hand_r)  (6,)

with J (6, 13) the augmented hand Jacobian, the step scaled down so that no joint moves more
than `max_step` rad, and q + dq clipped to the joint limits. Stability and self-collision are
ignored (their violations along the path are measured by the evaluation). All N pairs are
solved at once; a row stops when both hands are within `tol` of their goals.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import torch

from kin_train.ik.common import SolveResult, clip_to_limits, stack_path
from kin_train.ik.kinematics import linearizer
from kin_train.model import KinematicModel


@dataclass
class DLSConfig:
    """Parameters of the damped-least-squares baseline."""

    max_iters: int = 200
    """Iteration budget per pair."""
    damping: float = 0.03
    """lambda in m: the damping of J J^T + lambda^2 I."""
    max_step: float = 0.2
    """Largest joint change per iteration (rad); larger steps are scaled down as a whole."""
    tol: float = 1e-4
    """Stop a row when both hand errors are below this (m)."""


def solve_dls(q_start: torch.Tensor, goals: torch.Tensor, model: KinematicModel,
              config: DLSConfig | None = None) -> SolveResult:
    """Solve N pairs `q_start (N, n)`, `goals (N, 2, 3)` (model dtype/device) by DLS."""
    cfg = config or DLSConfig()
    lin = linearizer(model)
    q = q_start.to(model.device, model.dtype).clone()
    goals = goals.to(model.device, model.dtype).reshape(-1, 6)
    n = q.shape[0]
    eye = torch.eye(6, dtype=model.dtype, device=model.device)
    active = torch.ones(n, dtype=torch.bool, device=model.device)
    iterations = torch.zeros(n, dtype=torch.long, device=model.device)
    path = [q.clone()]
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(cfg.max_iters):
            idx = active.nonzero().squeeze(-1)
            hands, J = lin.hands_and_jacobian(q[idx])
            e = goals[idx] - hands.reshape(-1, 6)
            err = e.reshape(-1, 2, 3).norm(dim=-1).amax(-1)
            reached = err < cfg.tol
            active[idx[reached]] = False
            keep = ~reached
            idx, J, e = idx[keep], J[keep], e[keep]
            if idx.numel() == 0:
                break
            A = J @ J.transpose(1, 2) + cfg.damping**2 * eye
            dq = (J.transpose(1, 2) @ torch.linalg.solve(A, e)[..., None])[..., 0]
            biggest = dq.abs().amax(-1, keepdim=True)
            dq = dq * (cfg.max_step / biggest.clamp_min(cfg.max_step))
            q[idx] = clip_to_limits(q[idx] + dq, model.lower, model.upper)
            iterations[idx] += 1
            path.append(q.clone())
    elapsed = time.perf_counter() - t0
    return SolveResult(stack_path(path), iterations.cpu(), elapsed, batched=True,
                       info={"solver": "dls", **asdict(cfg)})
