"""Evaluation metrics (docs/design.md, Evaluation protocol), the same for every solver.

A solver's output is judged on its whole trajectory: the learned policy's control steps or
an IK solver's iterations (every iteration is a step). `PathStates` holds what the metrics
need per step; `evaluate_path` builds it from configurations with the kinematic model, so
every solver is judged by the same code. `compute_metrics` turns it into the summary:

- success: both hands within the tolerance (1 cm; also 2 cm and 1 mm) at the end AND no step
  of the trajectory unstable (ZMP margin below the minimum) or in self-collision;
- per-hand final error in mm (mean, median, 95th percentile, max);
- fractions of trajectories with any instability / self-collision along the path (any step,
  start and end included) and at the end, separately;
- ZMP margin: the minimum over all steps and pairs, and the median of per-pair minima;
- steps to reach: the first step where both hands are within the tolerance;
- iterations run and solve time per goal pair.

A step whose configuration, hand positions or ZMP margin is not finite (NaN, inf: e.g. a
policy with NaN weights) counts as unstable and in collision, so its path is never clean and
never a success (`PathStates.nonfinite`; NaN comparisons alone would leave every flag unset).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from kin_train.env import EnvConfig
from kin_train.model import KinematicModel

SUCCESS_TOLERANCES_M: dict[str, float] = {"1cm": 0.01, "2cm": 0.02, "1mm": 0.001}


@dataclass
class PathStates:
    """Per-step quantities of N trajectories of T steps (index 0 is the start)."""

    dist: torch.Tensor  # (T+1, N, 2) per-hand distance to its goal, m
    margin: torch.Tensor  # (T+1, N) ZMP stability margin, m (+ inside)
    collided: torch.Tensor  # (T+1, N) bool
    unstable: torch.Tensor  # (T+1, N) bool
    q_final: torch.Tensor  # (N, n)
    hands_final: torch.Tensor  # (N, 2, 3)
    nonfinite: torch.Tensor | None = None  # (T+1, N) bool: a non-finite configuration at
    #                                         that step (more are found from dist and margin)

    def __post_init__(self) -> None:
        """Mark every step with a non-finite distance or margin (and, at the end, a non-finite
        final configuration or hand position) as unstable and collided."""
        bad = ~torch.isfinite(self.dist).all(-1) | ~torch.isfinite(self.margin)
        bad[-1] |= ~torch.isfinite(self.q_final).all(-1) | \
            ~torch.isfinite(self.hands_final).flatten(1).all(-1)
        if self.nonfinite is not None:
            bad = bad | self.nonfinite
        self.nonfinite = bad
        self.unstable = self.unstable | bad
        self.collided = self.collided | bad

    @property
    def violation(self) -> torch.Tensor:
        """(T+1, N) bool: unstable or in self-collision at that step."""
        return self.unstable | self.collided

    def succeeded(self, tolerance: float) -> torch.Tensor:
        """(N,) bool: both hands within `tolerance` (m) at the end and no violating step."""
        return (self.dist[-1].amax(-1) < tolerance) & ~self.violation.any(0)


def from_trajectory(traj) -> PathStates:
    """PathStates of a `kin_train.rollout.Trajectory`."""
    return PathStates(traj.dist.double().cpu(), traj.margin.double().cpu(), traj.collided.cpu(),
                      traj.unstable.cpu(), traj.q[-1].double().cpu(),
                      traj.hands[-1].double().cpu(),
                      nonfinite=~torch.isfinite(traj.q).all(-1).cpu())


def success_summary(states: PathStates) -> dict[str, float]:
    """The four headline figures of a batch of trajectories: success within 1 cm and 2 cm
    (clean path), the median of the worse hand's final error (mm) and the fraction of
    trajectories with any violating step. Used by training-time validation and the ablation."""
    return {
        "success_1cm": float(states.succeeded(SUCCESS_TOLERANCES_M["1cm"]).double().mean()),
        "success_2cm": float(states.succeeded(SUCCESS_TOLERANCES_M["2cm"]).double().mean()),
        "median_error_mm": float(states.dist[-1].amax(-1).median() * 1e3),
        "any_violation": float(states.violation.any(0).double().mean()),
    }


@torch.no_grad()
def evaluate_path(
    model: KinematicModel,
    q_path: torch.Tensor,
    goals: torch.Tensor,
    iterations: torch.Tensor | None = None,
    min_margin: float | None = None,
    chunk: int = 8192,
) -> PathStates:
    """Judge configurations `q_path (T+1, N, n)` towards `goals (N, 2, 3)` with `model`.

    With `iterations (N,)`, row n is taken to stand still after step iterations[n] (its
    later entries must repeat that configuration); only the distinct steps are evaluated,
    `chunk` configurations per model call (8192: a float64 call on 32768 took some 500 MB at
    its peak, on 8192 under 200 MB, and judging 2000 150-step paths was no slower).
    """
    min_margin = EnvConfig().min_margin if min_margin is None else min_margin
    T1, n, d = q_path.shape
    steps = torch.arange(T1)[:, None]
    last = torch.full((n,), T1 - 1) if iterations is None else iterations.clamp(0, T1 - 1)
    distinct = steps <= last[None, :]  # (T+1, N)
    flat_q = q_path[distinct]  # (M, n)
    hands, margin, collided = [], [], []
    for i in range(0, flat_q.shape[0], chunk):
        s = model(flat_q[i:i + chunk].to(model.device, model.dtype))
        hands.append(s.hands.double().cpu())
        margin.append(s.margin.double().cpu())
        collided.append(s.collided.cpu())
    hands_t = torch.cat(hands)
    rows = torch.arange(n)[None, :].expand(T1, n)[distinct]
    dist_flat = (hands_t - goals.double().cpu()[rows]).norm(dim=-1)
    # Scatter the distinct steps, then hold each row's last state.
    fill = torch.minimum(steps.expand(T1, n), last[None, :])  # (T+1, N) source step
    pos = torch.full((T1, n), -1, dtype=torch.long)
    pos[distinct] = torch.arange(flat_q.shape[0])
    src = pos.gather(0, fill)
    margin_t = torch.cat(margin)[src]
    return PathStates(
        dist=dist_flat[src], margin=margin_t, collided=torch.cat(collided)[src],
        unstable=margin_t < min_margin, q_final=q_path[-1].double().cpu(),
        hands_final=hands_t[src[-1]], nonfinite=~torch.isfinite(q_path).all(-1).cpu(),
    )


def _stats_mm(x_m: np.ndarray) -> dict[str, float]:
    x = np.asarray(x_m, dtype=np.float64) * 1e3
    if x.size == 0:
        return {"mean": float("nan"), "median": float("nan"), "p95": float("nan"),
                "max": float("nan")}
    return {"mean": float(x.mean()), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def per_pair_arrays(states: PathStates, tolerance: float = 0.01) -> dict[str, np.ndarray]:
    """Per-pair outcome arrays (for the results .npz)."""
    dist_final = states.dist[-1].numpy()  # (N, 2)
    violation = states.violation.numpy()  # (T+1, N)
    within = (states.dist.amax(-1) < tolerance).numpy()  # (T+1, N)
    reached_any = within.any(axis=0)
    steps_to_reach = np.where(reached_any, within.argmax(axis=0), -1)
    out = {
        "q_final": states.q_final.numpy(),
        "hands_final": states.hands_final.numpy(),
        "dist_final": dist_final,
        "success": states.succeeded(tolerance).numpy(),
        "violation": violation,
        "unstable": states.unstable.numpy(),
        "collided": states.collided.numpy(),
        "margin_min": states.margin.amin(0).numpy(),
        "steps_to_reach": steps_to_reach,
        "non_finite": states.nonfinite.any(0).numpy(),
    }
    for key, tol in SUCCESS_TOLERANCES_M.items():
        out[f"success_{key}"] = states.succeeded(tol).numpy()
    return out


def compute_metrics(
    states: PathStates,
    solve_time_s: float,
    iterations: np.ndarray | torch.Tensor | None = None,
    time_per_pair_s: np.ndarray | torch.Tensor | None = None,
    tolerance: float = 0.01,
) -> dict:
    """The JSON summary of one solver on one goal file (see the module docstring).

    `solve_time_s` is the wall time of the whole solve; with `time_per_pair_s (N,)` (a
    sequential solver) the per-pair statistics come from it, else the time per pair is
    `solve_time_s / N` (all pairs solved at once)."""
    return metrics_from_arrays(per_pair_arrays(states, tolerance), solve_time_s, iterations,
                               time_per_pair_s, tolerance)


def metrics_from_arrays(
    arrays: dict[str, np.ndarray],
    solve_time_s: float,
    iterations: np.ndarray | torch.Tensor | None = None,
    time_per_pair_s: np.ndarray | torch.Tensor | None = None,
    tolerance: float = 0.01,
) -> dict:
    """`compute_metrics` from the per-pair arrays of `per_pair_arrays` (with `tolerance`):
    what an evaluation run in chunks joins before judging the whole set."""
    n = arrays["success"].shape[0]
    dist = arrays["dist_final"]
    unstable, collided = arrays["unstable"], arrays["collided"]
    steps = arrays["steps_to_reach"]
    reached = steps >= 0
    clean = ~arrays["violation"].any(axis=0)
    out: dict = {
        "n_pairs": int(n),
        "tolerance_m": float(tolerance),
        "success_rate": float(arrays["success"].mean()),
        **{f"success_rate_{k}": float(arrays[f"success_{k}"].mean())
           for k in SUCCESS_TOLERANCES_M},
        "reached_rate": float((dist.max(-1) < tolerance).mean()),
        "clean_rate": float(clean.mean()),
        "error_mm": {"left": _stats_mm(dist[:, 0]), "right": _stats_mm(dist[:, 1])},
        "violation_path": {
            "any": float(arrays["violation"].any(axis=0).mean()),
            "unstable": float(unstable.any(axis=0).mean()),
            "collision": float(collided.any(axis=0).mean()),
        },
        "violation_end": {
            "any": float((unstable[-1] | collided[-1]).mean()),
            "unstable": float(unstable[-1].mean()),
            "collision": float(collided[-1].mean()),
        },
        "non_finite_path": float(arrays["non_finite"].mean()),
        "min_margin_mm": float(arrays["margin_min"].min()) * 1e3,
        "min_margin_mm_median": float(np.median(arrays["margin_min"])) * 1e3,
        "steps_to_reach": {
            "reached_fraction": float(reached.mean()),
            "mean": float(steps[reached].mean()) if reached.any() else float("nan"),
            "median": float(np.median(steps[reached])) if reached.any() else float("nan"),
            "p95": float(np.percentile(steps[reached], 95)) if reached.any() else float("nan"),
        },
        "trajectory_steps": int(arrays["violation"].shape[0] - 1),
        "solve_time_s": float(solve_time_s),
    }
    if iterations is not None:
        it = np.asarray(iterations, dtype=np.float64)
        out["iterations"] = {"mean": float(it.mean()), "median": float(np.median(it)),
                             "max": float(it.max())}
    if time_per_pair_s is not None:
        tp = np.asarray(time_per_pair_s, dtype=np.float64) * 1e3
        out["timing"] = "sequential"
        out["time_per_pair_ms"] = float(tp.mean())
        out["time_per_pair_ms_median"] = float(np.median(tp))
        out["time_per_pair_ms_p95"] = float(np.percentile(tp, 95))
    else:
        out["timing"] = "batched"
        out["time_per_pair_ms"] = float(solve_time_s) / n * 1e3
    return out
