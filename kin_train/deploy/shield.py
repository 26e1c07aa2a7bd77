"""A safety shield for policy rollouts: no step may leave the valid set.

The learned policy keeps the ZMP inside and the boxes apart on most paths, but not on all
(about 1 % of evaluation paths touch a collision). A shield is the usual deployment answer: it
lets the policy's step through when the next configuration is valid and otherwise shortens
it. For a row whose proposed next configuration q' = q + dq is invalid (ZMP margin below
`min_margin + eps` or any box pair deeper than `-eps`), the fractions q + f dq, f in
`fractions` (largest first, ending with 0 = stay), are checked in one model call and the
largest valid one is taken. Staying at a valid q is always valid, so a path that starts valid
stays valid at every step, by induction. The buffer `eps` keeps a float32 check on the safe
side of the float64 judge.

What it guarantees, and what it costs: validity at every control step (the same sampled steps
the evaluation judges; a box could still pass through another between two steps) under the
quasi-static ZMP (the momentum ZMP is the dynamic test's governor's business). A row sent back
to where it was sees the same observation again, so a deterministic, memoryless policy (the
learned actors are) proposes the same invalid step for ever: `rollout` holds such rows with a
zero action from then on. On the default evaluation set the shield touches 11 of 1000 rollouts
and 9 of them end held, short of their goals: it buys safety, not success.

Only the rows the env flags are re-evaluated (they are rare). Their number varies from step
to step: an eager model takes them as they are (but pays its fixed cost of ~7 ms per call); a
torch.compile'd model gets them padded to a fixed bucket, so one compiled graph (built on the
shield's first use) serves every step without recompiling.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from kin_train.model import KinematicModel, KinematicState, static_chunks


@dataclass(frozen=True)
class ShieldConfig:
    """Settings of `SafetyShield`."""

    min_margin: float = 0.01
    """Smallest ZMP stability margin (m) of a valid configuration (EnvConfig.min_margin)."""
    eps: float = 1e-5
    """Extra buffer (m) on the margin and on box depths (as kin_train.deploy.refine's line search)."""
    fractions: tuple[float, ...] = (0.5, 0.25, 0.125, 0.0)
    """Step fractions tried, largest first; the last must be 0 (stay)."""
    project: bool = False
    """Replace an invalid step first by its projection onto the linearised constraints at the
    previous configuration (the step closest to it that keeps the ZMP margin, the closest box
    pairs and the joint and velocity limits: `ConstrainedIK.project`), and try the projected
    step whole and then its fractions: the row slides along the constraint instead of
    stopping short."""

    def __post_init__(self) -> None:
        if not self.eps >= 0:
            raise ValueError(f"ShieldConfig.eps must be >= 0, got {self.eps}")
        if any(not 0.0 <= f < 1.0 for f in self.fractions):
            raise ValueError("ShieldConfig.fractions must lie in [0, 1)")
        if not self.fractions or self.fractions[-1] != 0.0:
            raise ValueError("ShieldConfig.fractions must end with 0.0 (stay where it is)")
        if any(b >= a for a, b in zip(self.fractions, self.fractions[1:])):
            raise ValueError("ShieldConfig.fractions must be strictly decreasing")


class SafetyShield:
    """Shortens steps that would leave the valid set (see the module docstring)."""

    def __init__(self, model: KinematicModel, config: ShieldConfig | None = None,
                 bucket: int = 64, step_bound: torch.Tensor | None = None):
        """`step_bound (13,)`: the largest joint change per step (velocity limit x dt), which a
        projected step must respect too."""
        if bucket < 1:
            raise ValueError(f"SafetyShield: bucket must be >= 1, got {bucket}")
        self.model = model
        self.cfg = config or ShieldConfig()
        self.bucket = bucket
        self.step_bound = step_bound
        self._ik = None
        if self.cfg.project:
            from kin_train.ik.constrained import ConstrainedConfig, ConstrainedIK

            self._ik = ConstrainedIK(model, ConstrainedConfig(min_margin=self.cfg.min_margin,
                                                              eps=self.cfg.eps))
        if model.compiled:  # compile the padded call now, not in the middle of a rollout
            self._evaluate(torch.zeros(1, model.lower.shape[-1], dtype=model.dtype,
                                       device=model.device))

    def _evaluate(self, q: torch.Tensor) -> KinematicState:
        """The model's state at `q (M, n)`, padded to multiples of `bucket` rows when the
        model is compiled."""
        if not self.model.compiled:
            return self.model.eager(q)
        parts = [self.model(chunk) for chunk, _ in static_chunks(q, self.bucket)]
        return KinematicState.cat(parts).take(slice(0, q.shape[0]))

    def valid(self, state: KinematicState) -> torch.Tensor:
        """(N,) bool: stable with the buffered margin and every box pair apart by eps."""
        return state.valid(self.cfg.min_margin, self.cfg.eps)

    @torch.no_grad()
    def correct(self, q_prev: torch.Tensor, q_next: torch.Tensor, state_next: KinematicState
                ) -> tuple[torch.Tensor, torch.Tensor, KinematicState, torch.Tensor] | None:
        """Check the proposed steps `q_prev (N, n) -> q_next (N, n)` (`state_next`: the
        model's state at q_next) and shorten the invalid ones.

        Returns None when every step is valid (nothing to shorten: the common case, checked
        with a few operations, as a single pair's rollout runs it at every step), else `rows
        (R,)` (long: the rows shortened), their configurations `q (R, n)` and states (R rows),
        and `stayed (N,)` bool: the rows sent back to q_prev. A row that stayed sees the same
        observation again, so a deterministic policy would propose the same invalid step:
        `rollout` gives such rows a zero action from then on, which needs no check."""
        bad = ~self.valid(state_next)
        if not bool(bad.any()):
            return None
        stayed = torch.zeros_like(bad)
        rows = bad.nonzero().squeeze(1)
        fractions = self.cfg.fractions
        q0, dq = q_prev[rows], q_next[rows] - q_prev[rows]
        if self._ik is not None:
            s0 = self._evaluate(q0)
            dq = self._ik.project(q0, dq, s0.margin, s0.pair_depth, self.step_bound)
            fractions = (1.0, *fractions)
        f = torch.tensor(fractions, dtype=q_prev.dtype, device=q_prev.device)
        cand = (q0[None] + f[:, None, None] * dq[None]).reshape(-1, q0.shape[1])  # (F R, n)
        states = self._evaluate(cand)
        n_r = rows.numel()
        ok = self.valid(states).reshape(-1, n_r)
        ok[-1] = True  # staying put is the last resort (valid whenever q_prev was)
        pick = ok.to(torch.int8).argmax(0)  # the first (largest) valid fraction per row
        flat = pick * n_r + torch.arange(n_r, device=pick.device)
        stayed[rows] = pick == len(fractions) - 1
        return rows, cand[flat], states.take(flat), stayed
