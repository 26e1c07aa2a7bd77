"""Collision avoidance as a secondary task of the actor: a null-space repulsion between boxes.

The gated actor follows the damped-least-squares step to the goals, and that step knows
nothing of the boxes: on a few goal pairs it settles into an IK solution with a forearm in
the head, or an arm at full speed cuts through the pelvis box on its first step. The classic
remedy of redundant manipulators is a secondary task in the null space of the primary one
(Liégeois 1977; Maciejewski & Klein 1985): move the posture away from the nearest collisions
without moving the hands.

`CollisionRepulsion` looks one control period ahead. At the configuration the proposed action
would reach, q' = clamp(q + a * (velocity limit * dt)), it takes the clearance deficit
s(q') = sum over checked pairs of relu(depth + clearance) (SAT depth, kin_train.collision) and
its gradient g = ds/dq', and solves the one-row task s -> 0 by a damped step in the hands'
null space N: dq_n = -s N g / (g^T N g + damping^2). What the null space cannot remove (g
mostly along the hands' motion) is removed in the full joint space, dq = dq_n - s_rest g /
(g^T g + damping^2), with s_rest = s + g^T dq_n: collisions come before reaching. Far from
every box pair s = 0 and the step is exactly zero.

The step must fit one control period's velocity limits. Where g lies almost in the range of
the hands' motion, g^T N g is tiny and dq_n huge, and clipping it joint by joint would turn it
into a sign vector that moves every joint at full speed in no useful direction. Instead the
null space takes the share alpha in [0, 1] of the deficit that keeps the step within the
limits, dq = alpha dq_n - s_rest(alpha) g / (g^T g + damping^2), alpha the largest that fits
(each joint's bound is linear in alpha); a deficit that even the full-space step cannot
remove in one period is shortened along that step's direction.

`MLPActor` adds the step as an action r = dq / (velocity limit * dt) ahead of
its own: a = r + (1 - max_j |r_j|) a_policy, which stays in [-1, 1] and leaves the policy
whatever speed the repulsion does not need (a policy at full speed towards a collision would
otherwise clip the repulsion away). Since the composed action is not q' - q, and one step on
the linearised deficit leaves about a quarter of a deep one, the step is taken again at the
configuration the composed action reaches and added (`iterations`, 2: Newton steps). The
repulsion is a fixed function of the state and the proposed action, computed without
gradient: a trainer that rolls its episodes through it sees it as part of the environment.
"""

from __future__ import annotations

import torch
from torch import nn

from kin_train.fk import Scalar, box_gradient, float_rows_apply
from kin_train.model import static_chunks
from robot import RobotModel


class CollisionRepulsion(nn.Module):
    """The action that clears the box pairs at the next configuration, put ahead of the
    policy's (see the module docstring).

    Few rows are near a collision (about 1 % of the steps of an evaluation), so the deficit is
    screened for all rows without gradient and its gradient taken for the rows with s > 0
    only. With `compile_parts()` both run under torch.compile, the rows after the screen padded
    to multiples of `bucket` so that one graph serves every step (as kin_train.deploy.shield does)."""

    def __init__(self, robot: RobotModel, clearance: float, damping: float = 0.002,
                 bucket: int = 64, iterations: int = 2):
        super().__init__()
        if not clearance > 0:
            raise ValueError(f"CollisionRepulsion: clearance must be > 0 m, got {clearance}")
        if bucket < 1:
            raise ValueError(f"CollisionRepulsion: bucket must be >= 1, got {bucket}")
        if iterations < 1:
            raise ValueError(f"CollisionRepulsion: iterations must be >= 1, got {iterations}")
        from kin_train.collision import CollisionBoxes, pair_clearances
        from kin_train.fk import FastFK

        self.clearance, self.damping, self.bucket = float(clearance), float(damping), bucket
        self.iterations = iterations
        self.robot = robot
        self.fk = FastFK(robot)
        self.boxes = CollisionBoxes(robot)
        order = list(self.boxes.order)
        self._order = order

        def boxes(poses) -> list[Scalar]:
            return [x for name in order for x in self.boxes.box_values(poses, name)]

        # the boxes' world values, and with them the hands' Jacobian and the joints' world
        # axes and origins (a few rows' gradient, `_float_rows`), as generated programs
        self._box_program = self.fk.program(boxes, "repulsion_boxes")
        self._frames_program = self.fk.program(lambda poses: boxes(poses) + [
            x for h in robot.hands for row in self.fk.point_jacobian_scalars(poses, h)
            for x in row] + self.fk.axes_and_origins(poses), "repulsion_frames")
        # moves[k, j] = 1 where controlled joint j moves the box k of `order`
        self._moves = self.fk.joint_mask([self.boxes.boxes[name].link for name in order])
        tensor = dict(dtype=torch.float32)
        # each checked pair's clearance `(P,)`, float64 and not a buffer: cast per call, so
        # that a clearance of 1 cm is the same number in every dtype the actor is moved to
        standing = torch.as_tensor(robot.q_standing, dtype=torch.float64)[None]
        with torch.no_grad():
            depth = self.boxes.sat_depth_table(
                self._box_program.table(standing).reshape(1, -1, 12))[0]
        self.pair_clearance = pair_clearances(depth, self.clearance)
        self.register_buffer("step_scale", torch.as_tensor(robot.velocity * robot.control_dt,
                                                           **tensor), persistent=False)
        self.register_buffer("lower", torch.as_tensor(robot.lower, **tensor), persistent=False)
        self.register_buffer("upper", torch.as_tensor(robot.upper, **tensor), persistent=False)
        self.compiled = False
        self._compiled_parts: tuple | None = None  # made on first use (a deepcopy stays clean)

    #: `repulsion` kept out of torch.compile's graphs (its rows are data-dependent; the parts
    #: compile on their own). Made by `compile_parts`, not at import: importing torch's
    #: compiler takes about 2 s, which an eager query should not pay.
    _repulsion_outside_graph = None

    def compile_parts(self) -> CollisionRepulsion:
        """Run the screen and the gradient rows under torch.compile (worth it for the batches
        of training and evaluation; each compiles on its first call per batch size)."""
        self.compiled = True
        if CollisionRepulsion._repulsion_outside_graph is None:
            CollisionRepulsion._repulsion_outside_graph = torch.compiler.disable(
                CollisionRepulsion.repulsion)
        return self

    def _parts(self) -> tuple:
        """(screen, deficit): compiled or eager."""
        if not self.compiled:
            return self.screen, self.deficit
        if self._compiled_parts is None:
            self._compiled_parts = (torch.compile(self.screen, dynamic=False),
                                    torch.compile(self.deficit, dynamic=False))
        return self._compiled_parts

    def _deficit_at(self, values: list[Scalar], q: torch.Tensor) -> torch.Tensor:
        """s `(N,)` from the boxes' world values at q (12 per box of `boxes.order`)."""
        table = {name: values[12 * k:12 * k + 12] for k, name in enumerate(self._order)}
        return self._deficit(self.boxes.sat_depth_values(table, q))

    def _deficit(self, depth: torch.Tensor) -> torch.Tensor:
        """s `(N,)`: relu(SAT depth + each pair's clearance) summed over the pairs, from the
        depths `(N, P)` (> 0 overlapping)."""
        return torch.relu(depth + self.pair_clearance.to(depth)).sum(1)

    def screen(self, q: torch.Tensor) -> torch.Tensor:
        """The clearance deficit s `(N,)` (m, summed over pairs) at `q (N, n)`."""
        if float_rows_apply(q):  # a few rows: the boxes by the float program, one table
            return self._deficit(self.boxes.sat_depth_table(
                self._box_program.table(q).reshape(q.shape[0], -1, 12)))
        return self._deficit_at(self._box_program(q), q)

    def deficit(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The deficit s `(N,)` at `q (N, n)` and the hands' Jacobian `(N, 6, n)` there
        (differentiable in q)."""
        v = self._frames_program(q)
        k, n = 12 * len(self._order), self.robot.n
        J = torch.stack([x if isinstance(x, torch.Tensor) else q.new_full(q.shape[:1], x)
                         for x in v[k:k + 6 * n]], -1).reshape(-1, 6, n)
        return self._deficit_at(v[:k], q), J

    def _float_rows(self, q: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The deficit s `(M,)`, the hands' Jacobian `(M, 6, n)` and g = ds/dq `(M, n)` at a few
        rows `q (M, n)`, in float64 (cast to q's dtype): the boxes' world values, the Jacobian
        and the joints' world axes and origins by one float program (`fk.Program.table`), the
        gradient by autograd through the SAT to the boxes' values only and on to q by each
        joint's motion of the boxes it moves (`fk.box_gradient`), the chain rule that autograd
        takes through the tensor program (tests: equal). A few hundred operations where
        autograd through the program on (M,) tensors takes thousands forward and back."""
        m, n, k = q.shape[0], self.robot.n, len(self._order)
        table = self._frames_program.table(q.to(torch.float64))
        values = table[:, :12 * k].reshape(m, k, 12)
        J = table[:, 12 * k:12 * k + 6 * n].reshape(m, 6, n)
        frames = table[:, 12 * k + 6 * n:].reshape(m, n, 2, 3)
        axis, origin = frames[:, :, 0], frames[:, :, 1]  # (M, n, 3)
        with torch.enable_grad():
            leaf = values.requires_grad_(True)
            s = self._deficit(self.boxes.sat_depth_table(leaf))
            (grad,) = torch.autograd.grad(s.sum(), leaf)  # (M, K, 12)
        per_box = box_gradient(axis, origin, values.detach(), grad)  # (M, K, n)
        g = (per_box * self._moves).sum(1)  # (M, n)
        return s.detach().to(q.dtype), J.to(q.dtype), g.to(q.dtype)

    def _solve(self, q: torch.Tensor) -> torch.Tensor:
        """The repulsion as an action `(M, n)` in [-1, 1] at next configurations `q (M, n)`:
        the null space's largest share that fits the velocity limits, the rest of the
        deficit in the full joint space (see the module docstring)."""
        if not self.compiled and float_rows_apply(q):
            s, J, g = self._float_rows(q)
        else:
            with torch.enable_grad():
                leaf = q.detach().requires_grad_(True)
                s, J = self._parts()[1](leaf)
                (g,) = torch.autograd.grad(s.sum(), leaf)
        s, J = s.detach().unsqueeze(1), J.detach()
        damp = self.damping**2
        A = J @ J.transpose(1, 2) + damp * torch.eye(6, dtype=q.dtype, device=q.device)
        Ng = g - (J.transpose(1, 2) @ torch.linalg.solve(A, (J @ g.unsqueeze(-1)))).squeeze(-1)
        gNg = (g * Ng).sum(1, keepdim=True)
        scale = self.step_scale.to(q.dtype)
        null = -s / (gNg + damp) * Ng / scale  # the whole deficit in the null space
        full = -s / ((g * g).sum(1, keepdim=True) + damp) * g / scale  # ... in full space
        # r(alpha) = alpha null + (1 - alpha rho) full, rho the null step's share of s
        # removed (below 1 by the damping); each joint's |r_j| <= 1 bounds alpha from above
        slope = null - gNg / (gNg + damp) * full
        room = torch.where(slope.abs() > 1e-12, (torch.sign(slope) - full) / slope,
                           torch.full_like(slope, torch.inf))
        alpha = room.amin(1, keepdim=True).clamp(0.0, 1.0)
        alpha = torch.where(full.abs().amax(1, keepdim=True) > 1.0, 0.0, alpha)
        return self.shortened(full + alpha * slope)

    @staticmethod
    def shortened(r: torch.Tensor) -> torch.Tensor:
        """`r (M, n)` divided by max(1, max_j |r_j|): within the velocity limits, along its
        own direction (a joint-wise clip would change the direction of a long step)."""
        return r / r.abs().amax(1, keepdim=True).clamp(min=1.0)

    def _bucketed(self, fn, q: torch.Tensor) -> torch.Tensor:
        """`fn` at `q (M, n)`, row by row the same; in padded buckets of `bucket` rows when
        the parts are compiled (one graph for every M)."""
        if not self.compiled:
            return fn(q)
        return torch.cat([fn(chunk)[:n] for chunk, n in static_chunks(q, self.bucket)])

    def _clamped(self, q: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The env's next configuration: q + action * (velocity limit * dt) within the limits."""
        return torch.minimum(torch.maximum(q + action * self.step_scale.to(q.dtype),
                                           self.lower.to(q.dtype)), self.upper.to(q.dtype))

    @staticmethod
    def compose(r: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The repulsion `r (N, n)` (actions, in [-1, 1]) ahead of `action`:
        r + (1 - max_j |r_j|) action."""
        return r + (1.0 - r.abs().amax(1, keepdim=True)) * action

    @torch.no_grad()
    def repulsion(self, q: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The repulsion r `(N, n)` as an action in [-1, 1] for the proposed `action (N, n)`
        at `q (N, n)`: zero for the rows whose next configuration keeps every clearance. For
        the others the step is taken at the configuration the composed action reaches and
        added, `iterations` times (Newton steps on the linearised deficit: one leaves about a
        quarter of a deep deficit)."""
        r = torch.zeros_like(q)
        rows = (self._parts()[0](self._clamped(q, action)) > 0).nonzero().squeeze(1)
        if rows.numel() == 0:
            return r
        q_r, a_r = q[rows], action[rows]
        r_r = torch.zeros_like(a_r)
        todo = torch.arange(rows.numel(), device=q.device)  # rows still short of clearance
        for k in range(self.iterations):
            reached = self._clamped(q_r[todo], self.compose(self.shortened(r_r[todo]), a_r[todo]))
            if k > 0:  # a step where the screen finds the clearance is exactly zero: skip it
                short = self._bucketed(self._parts()[0], reached) > 0
                todo, reached = todo[short], reached[short]
                if todo.numel() == 0:
                    break
            r_r[todo] += self._bucketed(self._solve, reached)
        return r.index_copy_(0, rows, self.shortened(r_r))

    def forward(self, q: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """`action (N, n)` with the repulsion put first (`compose`)."""
        repulsion = CollisionRepulsion._repulsion_outside_graph if self.compiled else \
            CollisionRepulsion.repulsion
        return self.compose(repulsion(self, q, action.detach()), action)
