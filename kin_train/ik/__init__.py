"""Jacobian IK on the kinematic model: the steps the shipped system is built on (the refinement
and the fallback use `dls` and `constrained`) and the solvers the learned policy is compared
with, all judged like it.

- `dls`: (a) damped least squares on the augmented 6 x n hand Jacobian, clipped to the joint
  limits; stability and self-collision ignored.
- `constrained`: (b) the same Jacobian with the ZMP margin and the box penetration depths as
  linearised constraints of a batched QP, and a line search that never accepts a violating
  step.
- `mink_ik`: (c) mink (MuJoCo differential IK) with hand frame tasks, a CoM task, a posture
  task, joint, velocity and collision-avoidance limits, one pair at a time. It imports mujoco
  and mink lazily, so importing this package does not need them.

Every solver returns a `SolveResult` holding its whole iteration path.
"""

from kin_train.ik.common import SolveResult
from kin_train.ik.constrained import ConstrainedConfig, ConstrainedIK, solve_constrained
from kin_train.ik.dls import DLSConfig, solve_dls

__all__ = ["ConstrainedConfig", "ConstrainedIK", "DLSConfig", "SolveResult", "solve_constrained",
           "solve_dls"]
