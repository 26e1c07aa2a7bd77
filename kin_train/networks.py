"""Actor and critic networks: the paper's (§3.2.1, Fig. 3) and a plain MLP actor.

Every actor maps observations `(N, n + 17)` to actions `(N, n)` in [-1, 1] for a robot with n
controlled joints (the paper's: 30 -> 13) and carries its own observation normaliser (fixed
mean/std buffers), so a policy file and its robot are enough to act. Networks with kinematic
inputs (the DLS step, the collision repulsion) are built for one `KinematicModel`'s robot.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from kin_train.fk import float_rows_apply
from kin_train.observation import hand_errors, obs_dim
from robot import RobotModel


class CReLU(nn.Module):
    """Concatenated ReLU: [relu(x), relu(-x)] (doubles the width)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([torch.relu(x), torch.relu(-x)], dim=-1)


class ObsNormalizer(nn.Module):
    """(obs - mean) / std with fixed buffers (identity until `set`)."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def set(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        self.mean.copy_(mean)
        self.std.copy_(std.clamp_min(1e-3))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.mean) / self.std


@dataclass
class ActorSpec:
    """What `build_actor` needs to rebuild an actor (stored in checkpoints)."""

    kind: str = "paper"  # "paper" | "mlp"
    hidden: tuple[int, ...] = (700, 400)
    dropout: tuple[float, ...] = (0.2, 0.2)  # paper actor only
    reach_features: bool = False  # mlp only: add goal - hand errors (see ReachFeatures)
    dls_features: bool = False  # mlp only: add the damped-least-squares hint (DLSFeatures)
    dls_limits: bool = False  # mlp only: the DLS hint leaves out joints it would push past a limit
    dls_gate: bool = False  # mlp only: a learned gate mixes the network's action with the DLS step
    dls_gate_gain: float = 1.0  # mlp only: the gated step is clip(gain * DLS step, -1, 1)
    collision_repel: float = 0.0  # mlp only: clearance (m) of the null-space repulsion (0 = off)

    #: Settings of earlier actors that no longer exist, at the value this code implements.
    RETIRED = {"dls_residual": False, "dls_gate_null": False, "dls_gate_clip": 1.0}

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> ActorSpec:
        """The spec of a stored actor; one made with a retired setting at another value than
        the one this code implements is refused (ValueError)."""
        for key, value in cls.RETIRED.items():
            if key in d and d[key] != value:
                raise ValueError(f"the actor was made with {key}={d[key]!r}, a setting this "
                                 "version no longer has (docs/research_log.md names the commit "
                                 "that had it)")
        return cls(kind=d["kind"], hidden=tuple(d["hidden"]), dropout=tuple(d.get("dropout", ())),
                   reach_features=bool(d.get("reach_features", False)),
                   dls_features=bool(d.get("dls_features", False)),
                   dls_limits=bool(d.get("dls_limits", False)),
                   dls_gate=bool(d.get("dls_gate", False)),
                   dls_gate_gain=float(d.get("dls_gate_gain", 1.0)),
                   collision_repel=float(d.get("collision_repel", 0.0)))


class PaperActor(nn.Module):
    """Paper actor: 30 -> FC 700 -> BN -> CReLU (1400) -> dropout 0.2 -> FC 400 -> BN -> CReLU
    (800) -> dropout 0.2 -> FC 13 -> tanh (for n joints: n + 17 in, n out)."""

    def __init__(self, spec: ActorSpec, n_joints: int):
        super().__init__()
        h1, h2 = spec.hidden
        d1, d2 = spec.dropout
        self.normalizer = ObsNormalizer(obs_dim(n_joints))
        self.net = nn.Sequential(
            nn.Linear(obs_dim(n_joints), h1), nn.BatchNorm1d(h1), CReLU(), nn.Dropout(d1),
            nn.Linear(2 * h1, h2), nn.BatchNorm1d(h2), CReLU(), nn.Dropout(d2),
            nn.Linear(2 * h2, n_joints), nn.Tanh(),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.normalizer(obs))


class PaperCritic(nn.Module):
    """Paper critic: state ⊕ action (43) -> FC 700 -> BN -> CReLU (1400) -> dropout 0.3 ->
    FC 400 -> CReLU (800) -> dropout 0.2 -> FC 1 (linear). L2 0.01 on all layers' weights is
    applied by the trainer through `l2_penalty`."""

    def __init__(self, n_joints: int, hidden: tuple[int, int] = (700, 400), dropout=(0.3, 0.2)):
        super().__init__()
        h1, h2 = hidden
        self.normalizer = ObsNormalizer(obs_dim(n_joints))
        self.net = nn.Sequential(
            nn.Linear(obs_dim(n_joints) + n_joints, h1), nn.BatchNorm1d(h1), CReLU(), nn.Dropout(dropout[0]),
            nn.Linear(2 * h1, h2), CReLU(), nn.Dropout(dropout[1]),
            nn.Linear(2 * h2, 1),
        )

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.normalizer(obs), action], dim=-1)).squeeze(-1)

    def l2_penalty(self) -> torch.Tensor:
        return sum((m.weight**2).sum() for m in self.net if isinstance(m, nn.Linear))


class ReachFeatures(nn.Module):
    """Extra inputs computed from the observation: the per-hand error goal - hand (6), scaled
    by 1 / `scale` m, and its per-hand norm on a log scale (2), so that millimetre errors are
    visible to the network next to metre-scale positions."""

    def __init__(self, scale: float = 0.02):
        super().__init__()
        self.scale = scale

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        err = hand_errors(obs).reshape(-1, 2, 3)
        norm = err.norm(dim=-1)
        feats = [err.reshape(-1, 6) / self.scale, torch.log(norm + 1e-4) + 4.0]
        return torch.cat(feats, dim=-1)


class DLSFeatures(nn.Module):
    """Kinematic hint computed from the observation: the damped-least-squares joint step that
    would move both hands towards their goals, dq = J^T (J J^T + damping^2 I)^-1 e, with J the
    (6, n) hand Jacobian at the observed joint angles (fast FK of the same robot) and e the
    observed goal - hand errors, expressed as the action that takes that step in one control
    period (dq / (velocity limit * dt)), clipped to [-clip, clip]. Differentiable.

    With `limits`, joints within `limit_eps` rad of a limit that the step would push further
    out are left out (their Jacobian columns zeroed) and the step is solved again: the hint then
    says how the other joints reach the goals, where the plain step would push a joint the
    env's clamp holds still (one pass of the usual clamping loop of IK solvers)."""

    def __init__(self, robot: RobotModel, damping: float = 0.02, clip: float = 3.0,
                 limits: bool = False, limit_eps: float = 0.02):
        super().__init__()
        from kin_train.fk import FastFK

        self.robot = robot
        self.fk = FastFK(robot)
        # the hands' Jacobian (6 x n, row-major) as one generated program
        self._jacobian = self.fk.program(lambda poses: [
            x for h in robot.hands for row in self.fk.point_jacobian_scalars(poses, h)
            for x in row], "hand_jacobian")
        self.damping, self.clip = damping, clip
        self.limits, self.limit_eps = limits, limit_eps
        scale = torch.as_tensor(robot.velocity * robot.control_dt, dtype=torch.float32)
        self.register_buffer("step_scale", scale, persistent=False)
        self.register_buffer("lower", torch.as_tensor(robot.lower, dtype=torch.float32),
                             persistent=False)
        self.register_buffer("upper", torch.as_tensor(robot.upper, dtype=torch.float32),
                             persistent=False)

    def _solve(self, J: torch.Tensor, err: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """dq (N, n) = J^T A^-1 err and A = J J^T + damping^2 I (N, 6, 6) for J (N, 6, n),
        err (N, 6)."""
        A = J @ J.transpose(1, 2) + self.damping**2 * torch.eye(6, dtype=J.dtype,
                                                                 device=J.device)
        # an exported graph (kin_train.aot) solves by unrolled Cholesky: AOTInductor has no
        # compiled kernel for linalg.solve and would call back into Python for it
        solve = cholesky_solve if torch.compiler.is_exporting() else torch.linalg.solve
        return (J.transpose(1, 2) @ solve(A, err.unsqueeze(-1))).squeeze(-1), A

    def solve(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The hint `(N, n)` (see the class docstring) with the hands' Jacobian J `(N, 6, n)`
        (all joints, also those the hint leaves out) and its A = J J^T + damping^2 I
        `(N, 6, 6)`."""
        q = obs[:, :self.robot.n]
        J = self._jacobian.table(q).reshape(-1, 6, self.robot.n)
        err = hand_errors(obs)  # (N, 6) goal - hand
        dq, A = self._solve(J, err)
        if self.limits:
            lo, hi = self.lower.to(q.dtype), self.upper.to(q.dtype)
            blocked = ((q <= lo + self.limit_eps) & (dq < 0)) | ((q >= hi - self.limit_eps) & (dq > 0))
            # with nothing blocked the second solve repeats the first exactly: a few eager rows
            # skip it (a batch or a traced graph solves again rather than branch on data)
            if not float_rows_apply(q) or bool(blocked.any()):
                dq = self._solve(J * (~blocked).to(J.dtype).unsqueeze(1), err)[0]
        return (dq / self.step_scale.to(obs.dtype)).clamp(-self.clip, self.clip), J, A

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.solve(obs)[0]


def cholesky_solve(A: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """x `(N, k, 1)` with A x = b for symmetric positive definite `A (N, k, k)`, by a Cholesky
    factorisation unrolled into elementwise operations on the N rows (for small k: what a
    compiler fuses into one loop; equal to torch.linalg.solve to rounding, tests)."""
    k = A.shape[-1]
    L: list[list[torch.Tensor]] = [[] for _ in range(k)]
    for i in range(k):
        for j in range(i + 1):
            s = A[:, i, j]
            for m in range(j):
                s = s - L[i][m] * L[j][m]
            L[i].append(torch.sqrt(s) if i == j else s / L[j][j])
    y: list[torch.Tensor] = []
    for i in range(k):
        s = b[:, i, 0]
        for m in range(i):
            s = s - L[i][m] * y[m]
        y.append(s / L[i][i])
    x: list[torch.Tensor | None] = [None] * k
    for i in reversed(range(k)):
        s = y[i]
        for m in range(i + 1, k):
            s = s - L[m][i] * x[m]
        x[i] = s / L[i][i]
    return torch.stack(x, 1).unsqueeze(-1)


class MLPActor(nn.Module):
    """Plain actor: normaliser (+ reach / DLS features) -> (Linear -> ELU) x len(hidden) ->
    Linear -> tanh.

    With `dls_gate` the network has one more output z, and the action is the mixture
    (1 - g) tanh(u) + g clip(k hint, -1, 1) with g = sigmoid(z): following the kinematic step is
    one unit's decision rather than a precise n-dimensional output, where a stalled policy
    would have to reproduce the step that finishes the reach. g starts near 0 (bias
    `GATE_BIAS`), so the untrained actor is the plain one. The gain k = `dls_gate_gain`: with
    k = 1 the gated step lands on the goal in one period, so an arm moving at full speed
    stops dead on arrival; with k < 1 it covers the fraction k of the remaining error per
    period and the speed decays geometrically (gentler decelerations under dynamics).

    With `collision_repel` b > 0 the action ends with a collision-avoiding secondary task: the
    joint step that opens every checked box pair to b at the next configuration, in the hands'
    null space first, is put ahead of the action (kin_train.avoidance)."""

    GATE_BIAS = -4.0

    def __init__(self, spec: ActorSpec, robot: RobotModel):
        super().__init__()
        n = robot.n
        self.n_joints = n
        self.robot, self.spec = robot, spec
        self.normalizer = ObsNormalizer(obs_dim(n))
        self.features = ReachFeatures() if spec.reach_features else None
        self.dls = DLSFeatures(robot, limits=spec.dls_limits) \
            if (spec.dls_features or spec.dls_gate) else None
        self.gate = spec.dls_gate
        self.gate_gain = spec.dls_gate_gain
        if not 0.0 < self.gate_gain <= 1.0:
            raise ValueError(f"ActorSpec: dls_gate_gain must be in (0, 1], got {self.gate_gain}")
        if not spec.collision_repel >= 0.0:
            raise ValueError("ActorSpec: collision_repel must be >= 0 m, got "
                             f"{spec.collision_repel}")
        self.repel = None
        # a run-time switch, not part of the spec: a trainer that rolls its episodes out without
        # the repulsion turns it off; a loaded policy always has it on
        self.repel_enabled = True
        if spec.collision_repel > 0.0:
            from kin_train.avoidance import CollisionRepulsion

            self.repel = CollisionRepulsion(robot, spec.collision_repel)
        layers: list[nn.Module] = []
        width = obs_dim(n) + (8 if self.features is not None else 0) + (n if self.dls else 0)
        for h in spec.hidden:
            layers += [nn.Linear(width, h), nn.ELU()]
            width = h
        last = nn.Linear(width, n + (1 if self.gate else 0))
        nn.init.uniform_(last.weight, -1e-3, 1e-3)  # start near zero velocity
        nn.init.zeros_(last.bias)
        if self.gate:
            nn.init.constant_(last.bias[n:], self.GATE_BIAS)
        self.net = nn.Sequential(*layers, last)
        # dtype of the layers' matmuls under autocast (None: the actor's own dtype)
        self.matmul_dtype: torch.dtype | None = None
        # a loaded policy's ahead-of-time compiled step for one observation (kin_train.aot):
        # (obs (1, n + 17)) -> (action before the repulsion, the repulsion's screen)
        self.aot = None

    def gate_value(self, obs: torch.Tensor) -> torch.Tensor:
        """The gate g `(N,)` at observations `obs (N, n + 17)` (only with `dls_gate`)."""
        if not self.gate:
            raise ValueError("gate_value: this actor has no gate (dls_gate is off)")
        return torch.sigmoid(self._head(obs)[0][:, self.n_joints])

    def _head(self, obs: torch.Tensor) -> tuple[torch.Tensor, tuple | None]:
        """The last layer's output `(N, n [+1])` and `DLSFeatures.solve`'s (hint `(N, n)`,
        J, A) (None without the DLS input)."""
        x = self.normalizer(obs)
        if self.features is not None:
            x = torch.cat([x, self.features(obs)], dim=-1)
        dls = None
        if self.dls is not None:
            dls = self.dls.solve(obs)
            x = torch.cat([x, dls[0]], dim=-1)
        # matmul_dtype (e.g. bfloat16): the layers under autocast, weights kept as they are
        with torch.autocast(x.device.type, dtype=self.matmul_dtype or torch.bfloat16,
                            enabled=self.matmul_dtype is not None):
            out = self.net(x).to(x.dtype)
        return out, dls

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        if self.aot is not None and self._fits_package(obs):
            action, deficit = self.aot(obs)
            if self.repel is None or not self.repel_enabled or not bool(deficit > 0):
                return action  # the repulsion is exactly zero where the screen finds no deficit
            return self.repel(obs[:, :self.n_joints], action)
        action = self._policy_action(obs)
        if self.repel is None or not self.repel_enabled:
            return action
        return self.repel(obs[:, :self.n_joints], action)

    def _fits_package(self, obs: torch.Tensor) -> bool:
        """Whether `obs` is what the compiled step was built for: one float32 row on the
        CPU, no gradient, no autocast, outside torch.compile."""
        return (obs.shape[0] == 1 and obs.dtype == torch.float32 and obs.device.type == "cpu"
                and self.matmul_dtype is None and not torch.is_grad_enabled()
                and not torch.compiler.is_compiling()
                and self.normalizer.mean.dtype == torch.float32)  # moves with the weights

    def step_for_export(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What the compiled step computes for `obs (1, n + 17)`: the action before the
        repulsion `(1, n)` and the repulsion's clearance deficit at the configuration it
        reaches `(1,)` (zeros without a repulsion)."""
        action = self._policy_action(obs)
        if self.repel is None:
            return action, obs.new_zeros(obs.shape[0])
        q = obs[:, :self.n_joints]
        return action, self.repel.screen(self.repel._clamped(q, action))

    def _policy_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The network's (gated) action `(N, n)`, before the collision repulsion."""
        out, dls = self._head(obs)
        if self.gate:
            g = torch.sigmoid(out[:, self.n_joints:])
            step = (self.gate_gain * dls[0]).clamp(-1.0, 1.0)
            return (1.0 - g) * torch.tanh(out[:, :self.n_joints]) + g * step
        return torch.tanh(out)


class MLPCritic(nn.Module):
    """Plain critic for the DDPG-family default: normaliser ⊕ action -> MLP -> Q."""

    def __init__(self, n_joints: int, hidden: tuple[int, ...] = (256, 256)):
        super().__init__()
        self.normalizer = ObsNormalizer(obs_dim(n_joints))
        layers: list[nn.Module] = []
        width = obs_dim(n_joints) + n_joints
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        self.net = nn.Sequential(*layers, nn.Linear(width, 1))

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([self.normalizer(obs), action], dim=-1)).squeeze(-1)

    def l2_penalty(self) -> torch.Tensor:
        return sum((m.weight**2).sum() for m in self.net if isinstance(m, nn.Linear))


def compiled_actor(actor: nn.Module) -> nn.Module:
    """`torch.compile(actor)` (static shapes, the same parameters). An MLP actor's collision
    repulsion picks its rows data-dependently, so it stays outside that graph and compiles
    its own parts (kin_train.avoidance)."""
    if getattr(actor, "repel", None) is not None:
        actor.repel.compile_parts()
    return torch.compile(actor, dynamic=False)


def build_actor(spec: ActorSpec, robot: RobotModel) -> nn.Module:
    """The actor `spec` describes, for `robot`."""
    if spec.kind == "paper":
        return PaperActor(spec, robot.n)
    if spec.kind == "mlp":
        return MLPActor(spec, robot)
    raise ValueError(f"unknown actor kind {spec.kind!r} (expected 'paper' or 'mlp')")
