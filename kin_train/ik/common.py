"""What every IK solver returns, and small helpers they share."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch


@dataclass
class SolveResult:
    """The whole iteration path of a solver on N goal pairs.

    Every iteration counts as one trajectory step; a row that has stopped (converged,
    stalled or out of iterations) keeps its last configuration for the remaining steps.
    """

    q_path: torch.Tensor  # (T+1, N, n) rad; index 0 is the start configuration
    iterations: torch.Tensor  # (N,) long: iterations this row actually ran
    solve_time_s: float  # wall time of the whole solve (all rows)
    batched: bool  # True: all rows solved at once; time per pair = solve_time_s / N
    time_per_pair_s: torch.Tensor | None = None  # (N,) when solved pair by pair
    info: dict = field(default_factory=dict)  # solver parameters and counters (JSON-able)
    error_start: torch.Tensor | None = None  # (N,) larger hand error at the start, m (CPU)
    error_final: torch.Tensor | None = None  # (N,) the same at the end
    valid_start: torch.Tensor | None = None  # (N,) bool: the start passed the solver's test

    @property
    def q_final(self) -> torch.Tensor:
        return self.q_path[-1]


def stack_path(path: list[torch.Tensor]) -> torch.Tensor:
    """List of (N, n) configurations -> (T+1, N, n) float64 on the CPU."""
    return torch.stack([p.detach().to("cpu", torch.float64) for p in path])


def clip_to_limits(q: torch.Tensor, lower: torch.Tensor, upper: torch.Tensor) -> torch.Tensor:
    return torch.minimum(torch.maximum(q, lower), upper)
