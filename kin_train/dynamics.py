"""The ZMP with its momentum terms (paper Eq. 10) along batched trajectories of configurations.

The env judges stability by the quasi-static ZMP (the CoM's ground projection). Under full
dynamics the centre of pressure also moves with the rates of change of linear and angular
momentum, so a policy trained on the quasi-static ZMP alone can topple the robot by
accelerating its arms and torso sharply (dyn_test). `MomentumZMP` gives the period-mean ZMP of
a trajectory sampled once per control period, from each moving link's centre of mass, inertia
and rotation, velocities constant within a period (as the velocity-level controller commands):

    L_k = sum_i m_i p_i,k x v_i,k + I_i,k w_i,k                          (about the world origin)
    v_i,k = (p_i,k - p_i,k-1) / dt,   [w_i,k]x = skew(R_i,k R_i,k-1^T) / dt
    tau = (L_k - L_k-1) / dt - c_mid x (0, 0, -M g),   f_z = (P_z,k - P_z,k-1) / dt + M g
    zmp = (-tau_y, tau_x) / f_z                                          (ground at z = 0)

This is the momentum balance that `dyn_test.analysis.CommandedZMP` evaluates with MuJoCo's
full rigid bodies; the only difference is the finite-difference velocities. At rest it equals
the quasi-static ZMP. Every episode starts at rest.
"""

from __future__ import annotations

import numpy as np
import torch

from kin_train.fk import Scalar
from kin_train.model import KinematicModel, polygon_margin

GRAVITY = 9.81  # m/s^2, as in the MuJoCo scene


class MomentumZMP:
    """Momentum ZMP of N trajectories stepped one control period at a time.

    State of the last configuration: the centres of mass (N, M, 3) and rotations (N, M, 3, 3)
    of the M links with mass that the upper body moves, the CoM (N, 3), the angular momentum
    (N, 3) and the vertical linear momentum (N,) of the period that ended there. `restart` puts
    environments at rest; `step` consumes the next configuration, returns its ZMP and margin.
    """

    def __init__(self, model: KinematicModel, dt: float, compile: bool = False):
        self.model, self.dt = model, float(dt)
        probe = model.fast_fk(torch.zeros(1, model.n_joints, dtype=model.dtype,
                                          device=model.device))
        self.moving = [name for name, (_, local) in model.masses.items()
                       if any(isinstance(x, torch.Tensor) for x in probe[name].apply(local))]
        tensor = dict(dtype=model.dtype, device=model.device)
        self.mass = torch.tensor([model.masses[n][0] for n in self.moving], **tensor)
        # (M, 3, 3) about the centre of mass, in the link frame
        inertia = [model.robot.inertials[n].inertia for n in self.moving]
        self.inertia = torch.as_tensor(np.array(inertia), **tensor)
        self.total_mass = model.total_mass
        self._points = torch.compile(self._points_tensors, dynamic=False) if compile \
            else self._points_tensors
        self._step = torch.compile(self._step_tensors, dynamic=False) if compile \
            else self._step_tensors
        self.p1 = self.R1 = self.c1 = self.L1 = self.Pz1 = None

    def _points_tensors(self, q: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """World centres of mass (N, M, 3) and rotations (N, M, 3, 3) of the moving links, and
        the whole-body CoM (N, 3)."""
        poses = self.model.fast_fk(q)

        def full(x: Scalar) -> torch.Tensor:
            return x if isinstance(x, torch.Tensor) else q.new_full(q.shape[:1], x)

        def vec(xs: list[Scalar]) -> torch.Tensor:
            return torch.stack([full(x) for x in xs], dim=-1)

        points = torch.stack([vec(poses[n].apply(self.model.masses[n][1])) for n in self.moving],
                             dim=1)
        rot = torch.stack([torch.stack([vec(row) for row in poses[n].R], dim=-2)
                           for n in self.moving], dim=1)
        return points, rot, vec(self.model._com(poses))

    def restart(self, q: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Put the environments where `mask (N,)` is True (all when None) at rest at `q (N, n)`."""
        with torch.no_grad():
            p, R, c = self._points(q.detach())
        L, Pz = torch.zeros_like(c), torch.zeros_like(c[:, 0])
        if mask is None or self.p1 is None:
            self.p1, self.R1, self.c1, self.L1, self.Pz1 = p, R, c, L, Pz
            return

        def pick(new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
            return torch.where(mask.view(-1, *[1] * (new.dim() - 1)), new, old)

        self.p1, self.R1, self.c1 = pick(p, self.p1), pick(R, self.R1), pick(c, self.c1)
        self.L1, self.Pz1 = pick(L, self.L1), pick(Pz, self.Pz1)

    def step(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The next configuration `q (N, n)` -> its period-mean ZMP (N, 2) (world x-y) and
        signed support-polygon margin (N,) (m, + inside). Differentiable in q."""
        zmp, margin, *state = self._step(q, self.p1, self.R1, self.c1, self.L1, self.Pz1)
        self.p1, self.R1, self.c1, self.L1, self.Pz1 = state
        return zmp, margin

    def _step_tensors(self, q, p1, R1, c1, L1, Pz1):
        """The pure step: no state, so it compiles as one graph. Products of the (…, 3, 3)
        rotations are written as broadcast sums, which fuse, rather than tiny matmuls."""
        p, R, c = self._points_tensors(q)
        dt, mass = self.dt, self.mass[None, :, None]
        v = (p - p1) / dt
        A = (R[..., :, None, :] * R1[..., None, :, :]).sum(-1)  # R R1^T: rotation over the period
        w = torch.stack([A[..., 2, 1] - A[..., 1, 2], A[..., 0, 2] - A[..., 2, 0],
                         A[..., 1, 0] - A[..., 0, 1]], dim=-1) / (2 * dt)
        u = (R * w[..., :, None]).sum(-2)  # R^T w: angular velocity in the link frame
        spin = (R * (self.inertia * u[..., None, :]).sum(-1)[..., None, :]).sum(-1)  # R I R^T w
        L = (mass * torch.cross(p, v, dim=-1) + spin).sum(1)
        Pz = (mass[..., 0] * v[..., 2]).sum(1)
        weight = self.total_mass * GRAVITY
        fz = (Pz - Pz1) / dt + weight
        mid = 0.5 * (c1 + c)
        tau_x = (L[:, 0] - L1[:, 0]) / dt + weight * mid[:, 1]
        tau_y = (L[:, 1] - L1[:, 1]) / dt - weight * mid[:, 0]
        zmp = torch.stack([-tau_y, tau_x], dim=-1) / fz[:, None]
        return zmp, polygon_margin(zmp, self.model.polygon), p, R, c, L, Pz

    def state_dict(self) -> dict:
        return {"p1": self.p1, "R1": self.R1, "c1": self.c1, "L1": self.L1, "Pz1": self.Pz1}

    def load_state_dict(self, sd: dict) -> None:
        self.p1, self.R1, self.c1, self.L1, self.Pz1 = (sd[k] for k in ("p1", "R1", "c1", "L1",
                                                                         "Pz1"))

    def detach_(self) -> None:
        """Cut the autograd graph (truncated backpropagation)."""
        self.p1, self.R1, self.c1 = self.p1.detach(), self.R1.detach(), self.c1.detach()
        self.L1, self.Pz1 = self.L1.detach(), self.Pz1.detach()
