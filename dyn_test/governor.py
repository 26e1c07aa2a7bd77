"""A ZMP governor for the velocity-level controller: slow the commanded motion down where its
momentum ZMP would come too close to the edge of the support polygon.

The policy is trained to keep the momentum ZMP (paper Eq. 10, `kin_train.dynamics`) of its
commanded motion inside with a margin, and mostly does; on the transfer set the few pairs it
loses under dynamics are CoP margins a few millimetres under the 1 cm minimum for a few
control periods. The governor checks each period's commanded step before the servos get it:
the momentum ZMP of the commanded targets q_prev -> q_prev + f (q_next - q_prev) is evaluated
for every f in `fractions` (largest first) in one batched call of `MomentumZMP`, and the
largest f whose margin is at least `min_margin + buffer` is taken; when none is (a posture
whose quasi-static margin is itself inside the buffer), the largest f that keeps `min_margin`,
and when none does, the f with the largest margin (stopping short also moves the ZMP: a
deceleration is an acceleration). The policy still closes the loop on the measured state, so a
slowed step is made up later.

Cost: one model call per control period (a few milliseconds eager; `compile=True` makes it
~0.1 ms after a one-off compilation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from kin_train.api import EnvConfig, KinematicModel, MomentumZMP
from robot import RobotModel


@dataclass(frozen=True)
class GovernorConfig:
    """Settings of `ZMPGovernor`."""

    buffer: float = 0.008
    """Extra margin (m) over min_margin that the commanded motion's momentum ZMP must keep; it
    covers the robot's tracking of the commanded motion (MomentumZMP vs MuJoCo's CoP of the
    same motion: 1.3 mm median, 5 mm worst, benchmarks/momentum_zmp_check.py) and the servos'
    response to it. With the shipped policy on the transfer set: transfer ratio 0.91 with 8
    mm, 0.87 with 3 mm."""
    fractions: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25)
    """Fractions of the commanded step tried, largest first. Without 0: the governor slows
    the motion but never stops it, because under the model every start from rest is a
    momentum impulse (the servos spread it over several periods), so a governor allowed to
    stop would hold a robot at rest for good."""

    def __post_init__(self) -> None:
        if not self.buffer >= 0:  # also rejects NaN
            raise ValueError(f"GovernorConfig.buffer must be >= 0, got {self.buffer}")
        f = self.fractions
        if not f or f[0] != 1.0 or any(b >= a for a, b in zip(f, f[1:])) or f[-1] < 0:
            raise ValueError("GovernorConfig.fractions must start at 1.0 and decrease to >= 0")


class ZMPGovernor:
    """Scales each period's commanded step so that its momentum ZMP keeps a margin."""

    def __init__(self, robot: RobotModel, config: GovernorConfig | None = None,
                 min_margin: float = EnvConfig().min_margin, compile: bool = False):
        self.cfg = config or GovernorConfig()
        self.min_margin = float(min_margin)  # the stability margin the task judges by (m)
        self.model = KinematicModel(robot, dtype=torch.float64)
        self.zmp = MomentumZMP(self.model, robot.control_dt, compile=compile)
        self.fractions = torch.tensor(self.cfg.fractions, dtype=torch.float64)
        self.threshold = self.min_margin + self.cfg.buffer
        self.slowed = 0  # periods slowed since the last reset
        self.short = 0  # periods where no fraction kept min_margin (the best one was taken)

    def reset(self, q: np.ndarray) -> None:
        """At rest at the commanded configuration `q (n,)` (an episode's start)."""
        self.zmp.restart(torch.as_tensor(np.asarray(q, dtype=float))[None])
        self.slowed = self.short = 0

    @torch.no_grad()
    def __call__(self, q_prev: np.ndarray, q_next: np.ndarray) -> tuple[np.ndarray, float, float]:
        """The commanded step `q_prev (n,) -> q_next (n,)` -> the configuration to command
        instead (n,), the fraction taken and its momentum ZMP margin (m). Advances the
        momentum state by the step taken."""
        z = self.zmp
        if z.p1 is None:
            raise RuntimeError("ZMPGovernor: call reset(q) at the start of an episode")
        a = torch.as_tensor(np.asarray(q_prev, dtype=float))
        b = torch.as_tensor(np.asarray(q_next, dtype=float))
        cand = a[None] + self.fractions[:, None] * (b - a)[None]  # (F, n)
        f = cand.shape[0]
        state = [x.expand(f, *x.shape[1:]) for x in (z.p1, z.R1, z.c1, z.L1, z.Pz1)]
        _, margin, *after = z._step(cand, *state)
        i = int(margin.argmax())
        for threshold in (self.threshold, self.min_margin):
            ok = margin >= threshold
            if bool(ok.any()):
                i = int(ok.to(torch.int8).argmax())  # the largest fraction that keeps it
                break
        z.p1, z.R1, z.c1, z.L1, z.Pz1 = (x[i:i + 1].clone() for x in after)
        self.slowed += i > 0
        self.short += bool(margin[i] < self.min_margin)
        return cand[i].numpy(), float(self.fractions[i]), float(margin[i])
