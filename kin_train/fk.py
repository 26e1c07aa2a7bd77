"""Forward kinematics of the standing humanoid: a pytorch-kinematics reference and a fast path.

Legs and head are held at the standing pose and the pelvis is fixed in the world frame, so
only the 13 upper-body joints move. Both paths return world-frame link poses.

The fast path is a structure-of-arrays program generated once from the same
pytorch-kinematics chain: every rotation entry and position coordinate is either a Python
float (a constant, folded at build time) or a `(N,)` tensor. Rotating about a principal axis
touches only two columns (four multiply-adds per entry pair), fixed links cost nothing, and the
generated program has no indexing or host round-trips, so it also compiles well with
`torch.compile`. Tests prove it equal to pytorch-kinematics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pytorch_kinematics as pk
import torch

import robot

Scalar = float | torch.Tensor  # a folded constant or a (N,) tensor


# --- scalar algebra with constant folding ------------------------------------------------------
def _is_const(x: Scalar) -> bool:
    return isinstance(x, float)


def mul(a: Scalar, b: Scalar) -> Scalar:
    if _is_const(a) and _is_const(b):
        return a * b
    if _is_const(a):
        a, b = b, a
    if _is_const(b):
        if b == 0.0:
            return 0.0
        if b == 1.0:
            return a
        if b == -1.0:
            return -a
    return a * b


def add(a: Scalar, b: Scalar) -> Scalar:
    if _is_const(a) and _is_const(b):
        return a + b
    if _is_const(a) and a == 0.0:
        return b
    if _is_const(b) and b == 0.0:
        return a
    return a + b


def sub(a: Scalar, b: Scalar) -> Scalar:
    return add(a, mul(b, -1.0))


def dot(xs: list[Scalar], ys: list[Scalar]) -> Scalar:
    out: Scalar = 0.0
    for x, y in zip(xs, ys, strict=True):
        out = add(out, mul(x, y))
    return out


def sabs(x: Scalar) -> Scalar:
    return abs(x) if _is_const(x) else x.abs()


@dataclass
class Pose:
    """A world-frame pose in structure-of-arrays form: `R[i][j]` and `p[i]` are Scalars."""

    R: list[list[Scalar]]
    p: list[Scalar]

    def column(self, j: int) -> list[Scalar]:
        return [self.R[0][j], self.R[1][j], self.R[2][j]]

    def apply(self, v: tuple[float, float, float]) -> list[Scalar]:
        """World position of the point `v` given in this frame."""
        return [add(self.p[i], dot(self.R[i], list(v))) for i in range(3)]


def _rotate_principal(R: list[list[Scalar]], axis: int, sign: float, c: Scalar, s: Scalar):
    """R @ Rot(sign * e_axis, q), with c = cos q, s = sin q."""
    s = mul(s, sign)
    j1, j2 = (axis + 1) % 3, (axis + 2) % 3  # Rot mixes the two other columns
    out = [row[:] for row in R]
    for i in range(3):
        a, b = R[i][j1], R[i][j2]
        out[i][j1] = add(mul(a, c), mul(b, s))
        out[i][j2] = sub(mul(b, c), mul(a, s))
    return out


@dataclass(frozen=True)
class _JointStep:
    parent: str
    child: str
    offset: tuple[float, float, float]  # joint origin in the parent frame
    axis: int  # 0, 1, 2 (x, y, z); -1 for fixed
    sign: float
    upper_index: int  # index in UPPER_BODY_JOINTS, or -1 when held at the standing pose
    held_angle: float  # the standing-pose angle of a held joint


def _principal_axis(axis: torch.Tensor, name: str) -> tuple[int, float]:
    a = axis.detach().double().flatten()
    k = int(a.abs().argmax())
    if not torch.allclose(a.abs(), torch.nn.functional.one_hot(torch.tensor(k), 3).double()):
        raise NotImplementedError(f"joint {name}: the fast path needs a principal axis, got {a}")
    return k, float(a[k].sign())


def build_chain(
    dtype: torch.dtype = torch.float64,
    device: torch.device | str = "cpu",
    urdf_path=robot.URDF_PATH,
) -> pk.Chain:
    """The pytorch-kinematics chain of the whole robot (27 joints), rooted at the pelvis."""
    # pytorch-kinematics parses joint origins in float32; re-read them in float64 (yourdfpy)
    # and rebuild the chain so that a float64 chain is exact to rounding.
    urdf = robot.load_urdf(urdf_path)
    chain = pk.build_chain_from_urdf(open(urdf_path, "rb").read())
    stack = [chain._root]
    while stack:
        frame = stack.pop()
        frame.link.offset = pk.Transform3d(dtype=torch.float64)  # URDF links have none
        for child in frame.children:
            origin = urdf.joint_map[child.joint.name].origin
            child.joint.offset = pk.Transform3d(
                matrix=torch.as_tensor(origin, dtype=torch.float64), dtype=torch.float64)
            stack.append(child)
    chain = pk.Chain(chain._root, dtype=torch.float64)
    return chain.to(dtype=dtype, device=device)


class FastFK:
    """Generated structure-of-arrays FK for the frames named at construction.

    `__call__(q (N, 13))` returns `{frame: Pose}` in the world frame.
    """

    def __init__(self, chain: pk.Chain):
        upper = {n: i for i, n in enumerate(robot.UPPER_BODY_JOINTS)}
        self.steps: list[_JointStep] = []
        self.frame_names: list[str] = [chain._root.name]

        def walk(frame) -> None:
            for child in frame.children:
                off = child.joint.offset
                if off is None:
                    M = torch.eye(4, dtype=torch.float64)
                else:
                    M = off.get_matrix()[0].double()
                if not torch.allclose(M[:3, :3], torch.eye(3, dtype=torch.float64)):
                    raise NotImplementedError(
                        f"joint {child.joint.name}: the fast path needs unrotated joint origins"
                    )
                lo = child.link.offset
                if lo is not None and not torch.allclose(
                    lo.get_matrix()[0].double(), torch.eye(4, dtype=torch.float64)
                ):
                    raise NotImplementedError(f"link {child.name}: link offsets are unsupported")
                name = child.joint.name
                if child.joint.joint_type == "fixed":
                    axis, sign = -1, 1.0
                else:
                    axis, sign = _principal_axis(child.joint.axis, name)
                self.steps.append(_JointStep(
                    parent=frame.name, child=child.name,
                    offset=tuple(float(x) for x in M[:3, 3]), axis=axis, sign=sign,
                    upper_index=upper.get(name, -1),
                    held_angle=float(robot.STANDING_POSE.get(name, 0.0)),
                ))
                self.frame_names.append(child.name)
                walk(child)

        walk(chain._root)
        self.base_name = chain._root.name

    def __call__(self, q: torch.Tensor) -> dict[str, Pose]:
        cos, sin = torch.cos(q).unbind(-1), torch.sin(q).unbind(-1)
        eye: list[list[Scalar]] = [[1.0 if i == j else 0.0 for j in range(3)] for i in range(3)]
        poses = {self.base_name: Pose(eye, [float(x) for x in robot.BASE_POSITION_STANDING])}
        for st in self.steps:
            parent = poses[st.parent]
            p = parent.apply(st.offset)
            R = parent.R
            if st.axis >= 0:
                if st.upper_index >= 0:
                    c, s = cos[st.upper_index], sin[st.upper_index]
                else:
                    c, s = math.cos(st.held_angle), math.sin(st.held_angle)
                R = _rotate_principal(R, st.axis, st.sign, c, s)
            poses[st.child] = Pose(R, p)
        return poses


    def point_jacobian(self, poses: dict[str, Pose], frame: str) -> torch.Tensor:
        """Jacobian `(N, 3, 13)` of the world position of `frame`'s origin w.r.t. the 13
        upper-body joints: column k is axis_k x (p - o_k) for an ancestor joint k, else 0."""
        target = poses[frame].p
        ancestors = self._ancestor_steps(frame)
        ref = next(x for x in target if isinstance(x, torch.Tensor))
        cols = [torch.zeros_like(ref).unsqueeze(-1).expand(-1, 3)] * len(robot.UPPER_BODY_JOINTS)
        for st in ancestors:
            child = poses[st.child]
            axis = [mul(x, st.sign) for x in child.column(st.axis)]
            r = [sub(target[i], child.p[i]) for i in range(3)]
            cross = [sub(mul(axis[1], r[2]), mul(axis[2], r[1])),
                     sub(mul(axis[2], r[0]), mul(axis[0], r[2])),
                     sub(mul(axis[0], r[1]), mul(axis[1], r[0]))]
            cols[st.upper_index] = torch.stack(
                [c if isinstance(c, torch.Tensor) else torch.full_like(ref, c) for c in cross], -1)
        return torch.stack(cols, dim=-1)

    def _ancestor_steps(self, frame: str) -> list[_JointStep]:
        by_child = {st.child: st for st in self.steps}
        out, link = [], frame
        while link in by_child:
            st = by_child[link]
            if st.upper_index >= 0:
                out.append(st)
            link = st.parent
        return out


def full_configuration(q_upper: torch.Tensor, names: list[str]) -> torch.Tensor:
    """(N, 13) upper-body angles -> (N, 27) in the joint order `names` (e.g. a
    pytorch-kinematics chain's), the other joints at the standing pose."""
    standing = torch.tensor([robot.STANDING_POSE[n] for n in names],
                            dtype=q_upper.dtype, device=q_upper.device)
    full = standing.expand(q_upper.shape[0], -1).clone()
    idx = torch.tensor([names.index(n) for n in robot.UPPER_BODY_JOINTS], device=q_upper.device)
    full[:, idx] = q_upper
    return full


def reference_link_poses(chain: pk.Chain, q_upper: torch.Tensor) -> dict[str, torch.Tensor]:
    """World-frame 4x4 poses `(N, 4, 4)` of every frame by pytorch-kinematics (reference)."""
    names = list(chain.get_joint_parameter_names())
    rel = chain.forward_kinematics(full_configuration(q_upper, names))
    T_world_base = torch.eye(4, dtype=q_upper.dtype, device=q_upper.device)
    T_world_base[:3, 3] = torch.tensor(robot.BASE_POSITION_STANDING, dtype=q_upper.dtype)
    return {name: T_world_base @ tf.get_matrix() for name, tf in rel.items()}

