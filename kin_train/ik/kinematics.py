"""First-order kinematics for the Jacobian solvers, batched over N configurations.

`Linearizer` turns the kinematic model into what a constrained IK step needs at `q (N, n)`:

- the augmented hand Jacobian `J (N, 6, n)` (left hand rows 0-2, right 3-5) and the CoM
  Jacobian, both analytic from the fast FK poses: for revolute joint i with world axis a_i
  through p_i, a point x downstream of it moves as a_i x (x - p_i); the CoM column is
  (m_i / M) a_i x (c_i - p_i) with m_i, c_i the mass and CoM of the subtree below joint i;
- the gradient of the ZMP stability margin `(N, n)`: the polygon-distance gradient in the
  ground plane (autograd on `polygon_margin` alone) times the CoM Jacobian's x-y rows;
- for the `k` checked link-box pairs closest to contact in each row, their signed SAT depth
  and its gradient `(N, k, n)` (autograd through FK and the SAT of those pairs only, one
  backward pass for all rows and pairs at once).

Everything stays on the model's device and dtype; there is no Python loop over rows.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch

from kin_train.collision import sat_depth_batched
from kin_train.fk import Pose, Scalar, box_gradient
from kin_train.model import KinematicModel, polygon_margin


@dataclass
class Linearization:
    """First-order model of hands and constraints at `q (N, n)`."""

    J_hands: torch.Tensor  # (N, 6, n) d(left xyz, right xyz)/dq
    margin_grad: torch.Tensor  # (N, n) d margin / dq
    pair_index: torch.Tensor  # (N, k) long: the k pairs closest to contact, per row
    pair_depth: torch.Tensor  # (N, k) their signed SAT depth (> 0 overlapping)
    pair_grad: torch.Tensor  # (N, k, n) d depth / dq


class Linearizer:
    """Analytic Jacobians and constraint gradients of a `KinematicModel`."""

    def __init__(self, model: KinematicModel):
        self.model = model
        steps = model.fast_fk.steps
        children: dict[str, list[str]] = {}
        for st in steps:
            children.setdefault(st.parent, []).append(st.child)

        def below(frame: str) -> set[str]:
            out, stack = {frame}, [frame]
            while stack:
                for c in children.get(stack.pop(), []):
                    out.add(c)
                    stack.append(c)
            return out

        joint_steps = sorted((st for st in steps if st.index >= 0), key=lambda st: st.index)
        if [st.index for st in joint_steps] != list(range(model.n_joints)):
            raise RuntimeError("the FK chain does not move every controlled joint exactly once")
        subtree = [below(st.child) for st in joint_steps]
        tensor = dict(dtype=model.dtype, device=model.device)
        self.hand_mask = torch.tensor(
            [[1.0 if h.link in sub else 0.0 for sub in subtree] for h in model.robot.hands],
            **tensor)  # (2, n)
        self.mass_links = list(model.masses)
        masses = torch.tensor([model.masses[n][0] for n in self.mass_links], **tensor)
        self.link_masses = masses  # (L,)
        # D[i, l] = mass of link l when it lies below joint i, else 0.
        self.mass_below = torch.stack([
            masses * torch.tensor([1.0 if n in sub else 0.0 for n in self.mass_links], **tensor)
            for sub in subtree])  # (n, L)
        self.total_mass = float(model.total_mass)
        # Collision boxes, as in CollisionBoxes.sat_depth.
        boxes = model.boxes
        self.box_names = list(boxes.boxes)
        index = {n: k for k, n in enumerate(self.box_names)}
        self.pair_a = torch.tensor([index[a] for a, _ in model.pairs], device=model.device)
        self.pair_b = torch.tensor([index[b] for _, b in model.pairs], device=model.device)
        self.box_half = torch.tensor([boxes.boxes[n].half for n in self.box_names], **tensor)
        if not self.box_names:  # no box at all: an empty (0, 3) table
            self.box_half = torch.zeros(0, 3, **tensor)
        fk = model.fast_fk
        links = self.mass_links

        def frames(poses: dict[str, Pose]) -> list[Scalar]:
            out = fk.axes_and_origins(poses)
            out += [x for h in model.robot.hands for x in fk.point(poses, h)]
            return out + [x for name in links
                          for x in poses[name].apply(model.masses[name][1])]

        # the joints' world axes and origins, the hands and the links' mass centres at q as one
        # generated program (kin_train.fk): on floats for a few rows (a single query's
        # refinement), where the same scalar algebra on (1,) tensors costs a dispatch a term
        self._frames = fk.program(frames, "ik_frames")
        # the boxes' world values (`box_names` order) and the joints' world axes and origins,
        # for the pairs' gradients (`pair_gradients`)
        self._box_frames = fk.program(lambda poses: [
            x for name in self.box_names for x in boxes.box_values(poses, name)]
            + fk.axes_and_origins(poses), "ik_boxes")
        # moves[k, j] = 1 where controlled joint j moves box k of `box_names`
        self.box_moves = fk.joint_mask([boxes.boxes[name].link for name in self.box_names]
                                       ).to(**tensor)
        # the same without the mass centres, for the hands alone (about half the terms)
        self._hand_frames = fk.program(lambda poses: frames(poses)[:6 * model.n_joints + 6],
                                       "ik_hand_frames")

    # --- hands and CoM ------------------------------------------------------------------
    def hands_and_jacobians(self, q: torch.Tensor):
        """Hands `(N, 2, 3)`, hand Jacobian `(N, 6, n)`, CoM `(N, 3)`, CoM Jacobian
        `(N, 3, n)` at `q (N, n)` (no autograd)."""
        with torch.no_grad():
            N, n = q.shape
            table = self._frames.table(q)  # (N, 6 n + 6 + 3 L)
            a, p, hands, J_hands = self._hand_jacobian(table)
            centres = table[:, 6 * n + 6:].reshape(N, len(self.mass_links), 3)
            moment = torch.einsum("il,nlk->nik", self.mass_below, centres)  # (N, 13, 3)
            m_below = self.mass_below.sum(-1)  # (13,)
            Jc = torch.linalg.cross(a, moment - m_below[None, :, None] * p, dim=-1)
            J_com = (Jc / self.total_mass).transpose(1, 2)  # (N, 3, n)
            com = (centres * self.link_masses[None, :, None]).sum(1) / self.total_mass
        return hands, J_hands, com, J_com

    def hands_and_jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Hands `(N, 2, 3)` and hand Jacobian `(N, 6, n)` at `q (N, n)` (no autograd): those of
        `hands_and_jacobians`, from a program without the links' mass centres."""
        with torch.no_grad():
            _, _, hands, J_hands = self._hand_jacobian(self._hand_frames.table(q))
        return hands, J_hands

    def _hand_jacobian(self, table: torch.Tensor):
        """Joint axes and origins `(N, n, 3)`, hands `(N, 2, 3)` and hand Jacobian `(N, 6, n)`
        from a frames table `(N, 6 n + 6 + ...)` (world frame)."""
        N, n = table.shape[0], self.model.n_joints
        ap = table[:, :6 * n].reshape(N, n, 2, 3)
        a, p = ap[:, :, 0], ap[:, :, 1]
        hands = table[:, 6 * n:6 * n + 6].reshape(N, 2, 3)
        lever = hands[:, :, None, :] - p[:, None, :, :]  # (N, 2, n, 3)
        Jh = torch.linalg.cross(a[:, None].expand_as(lever), lever, dim=-1)
        Jh = Jh * self.hand_mask[None, :, :, None]
        return a, p, hands, Jh.permute(0, 1, 3, 2).reshape(N, 6, n)

    def margin_gradient(self, com: torch.Tensor, J_com: torch.Tensor) -> torch.Tensor:
        """d margin / dq `(N, n)` from the CoM and its Jacobian."""
        with torch.enable_grad():
            zmp = com[:, :2].detach().requires_grad_(True)
            (g,) = torch.autograd.grad(polygon_margin(zmp, self.model.polygon).sum(), zmp)
        return torch.einsum("nk,nkj->nj", g, J_com[:, :2, :])

    # --- collision pairs -----------------------------------------------------------------
    def pair_gradients(self, q: torch.Tensor, pair_index: torch.Tensor):
        """Depth `(N, k)` and gradient `(N, k, n)` of the pairs `pair_index (N, k)` at `q (N, n)`:
        the boxes' world values and the joints' world axes and origins by one generated
        program, autograd through the SAT of the selected pairs to their boxes' values, and on
        to q by each joint's motion of the boxes it moves (`fk.box_gradient`): the chain rule
        that autograd takes through the forward kinematics (tests: equal to autograd through
        the model)."""
        n, k = pair_index.shape
        if n == 0 or k == 0:
            return q.new_zeros(n, k), q.new_zeros(n, k, q.shape[1])
        dof, boxes = q.shape[1], len(self.box_names)
        with torch.no_grad():
            table = self._box_frames.table(q)
        values = table[:, :12 * boxes].reshape(n, boxes, 12)
        frames = table[:, 12 * boxes:].reshape(n, dof, 2, 3)
        axis, origin = frames[:, :, 0], frames[:, :, 1]  # (N, n, 3)
        ia, ib = self.pair_a[pair_index], self.pair_b[pair_index]  # (N, k)
        rows = torch.arange(n, device=q.device)[:, None]
        with torch.enable_grad():
            a = values[rows, ia].requires_grad_(True)  # (N, k, 12)
            b = values[rows, ib].requires_grad_(True)
            depth = sat_depth_batched(a[..., :3], a[..., 3:].reshape(n, k, 3, 3),
                                      self.box_half[ia], b[..., :3],
                                      b[..., 3:].reshape(n, k, 3, 3), self.box_half[ib])
            grad_a, grad_b = torch.autograd.grad(depth.sum(), (a, b))
        g = box_gradient(axis, origin, a.detach(), grad_a) * self.box_moves[ia] + \
            box_gradient(axis, origin, b.detach(), grad_b) * self.box_moves[ib]
        return depth.detach(), g

    def linearize(self, q: torch.Tensor, pair_depth: torch.Tensor, k_pairs: int = 3,
                  activation: float = 0.02) -> Linearization:
        """Everything a constrained step needs at `q`, given `pair_depth = model(q).pair_depth`
        `(N, P)`.

        The `k_pairs` pairs with the largest depth in each row are returned; gradients are
        computed only for rows where at least one pair is within `activation` m of contact
        (others get zero gradients and their depth, which makes the constraint inactive).
        """
        hands, J_hands, com, J_com = self.hands_and_jacobians(q)
        margin_grad = self.margin_gradient(com, J_com)
        k = min(k_pairs, pair_depth.shape[1])
        depth_k, index_k = pair_depth.topk(k, dim=1)
        grad_k = q.new_zeros(q.shape[0], k, q.shape[1])
        near = (depth_k[:, 0] > -activation).nonzero().squeeze(-1)
        if near.numel():
            d_near, g_near = self.pair_gradients(q[near], index_k[near])
            grad_k[near] = g_near
            depth_k = depth_k.clone()
            depth_k[near] = d_near
        return Linearization(J_hands, margin_grad, index_k, depth_k, grad_k)


_LINEARIZERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def linearizer(model: KinematicModel) -> Linearizer:
    """`model`'s Linearizer, made once per model: its tables and generated program take a few
    milliseconds, which a solver built per query (a single pair's refinement) would pay each
    time."""
    if model not in _LINEARIZERS:
        _LINEARIZERS[model] = Linearizer(model)
    return _LINEARIZERS[model]
