"""Forward kinematics of a standing humanoid: a pytorch-kinematics reference and a fast path.

Every joint but the robot's controlled ones is held at the standing pose and the base is fixed
in the world frame (`RobotModel.T_world_base`). Both paths return world-frame link poses.

The fast path is a structure-of-arrays program generated once from the robot's joint tree:
every rotation entry and position coordinate is either a Python float (a constant, folded at
build time) or a `(N,)` tensor. A joint is R_child = R_parent R_origin Rot(axis, q), with
Rot(a, q) = a a^T + cos q (I - a a^T) + sin q [a]x written as constant matrices, so rotated
joint origins and arbitrary axes cost only their non-zero terms (a principal axis touches two
columns), fixed and held joints cost nothing below the first controlled joint, and the program
has no indexing or host round-trips, so it also compiles well with `torch.compile`. Tests prove
it equal to pytorch-kinematics and MuJoCo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

if TYPE_CHECKING:
    import pytorch_kinematics as pk

    from robot import Point, RobotModel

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


# --- code generation: the folded program as straight-line tensor code --------------------------
class _Sym:
    """A symbolic (N,) tensor: arithmetic on it records a line of code in its `_Trace`. The
    scalar algebra above folds constants before it gets here, so a trace holds only the
    operations that touch tensors."""

    __slots__ = ("trace", "name")

    def __init__(self, trace: _Trace, name: str):
        self.trace, self.name = trace, name

    def _binary(self, op: str, other, reverse: bool = False) -> _Sym:
        o = other.name if isinstance(other, _Sym) else repr(float(other))
        a, b = (o, self.name) if reverse else (self.name, o)
        return self.trace.emit(f"{a} {op} {b}", (self, other))

    def __mul__(self, other):
        return self._binary("*", other)

    def __rmul__(self, other):
        return self._binary("*", other, reverse=True)

    def __add__(self, other):
        return self._binary("+", other)

    def __radd__(self, other):
        return self._binary("+", other, reverse=True)

    def __sub__(self, other):
        return self._binary("-", other)

    def __rsub__(self, other):
        return self._binary("-", other, reverse=True)

    def __neg__(self):
        return self.trace.emit(f"-{self.name}", (self,))

    def abs(self) -> _Sym:
        return self.trace.emit(f"abs({self.name})", (self,))  # tensors and floats alike


class _Trace:
    """The lines of a generated program, with the names each line reads (for pruning)."""

    def __init__(self):
        self.lines: list[tuple[str, str, tuple[str, ...]]] = []  # (name, expression, reads)

    def emit(self, expr: str, args: tuple) -> _Sym:
        name = f"t{len(self.lines)}"
        reads = tuple(a.name for a in args if isinstance(a, _Sym))
        self.lines.append((name, expr, reads))
        return _Sym(self, name)


#: Up to this many rows, `Program.table` runs the program on Python floats, row by row: on a
#: (1,) tensor each of its hundreds of operations is a kernel dispatch (a few microseconds), on
#: a float some 50 ns. Measured for humanoid27's model program on one AVX2 core: 17 µs a row
#: against 1.4-1.6 ms for the tensor program at any N up to 64, so the two cross near 90 rows.
FLOAT_ROWS = 64


def float_rows_apply(q: torch.Tensor) -> bool:
    """Whether `q (N, n)` may take the float path: few rows on the CPU, outside torch.compile
    and torch.func transforms, and no gradient wanted through it."""
    return (q.shape[0] <= FLOAT_ROWS and q.device.type == "cpu"
            and not torch.compiler.is_compiling()
            and not (q.requires_grad and torch.is_grad_enabled())
            and not torch._C._functorch.is_functorch_wrapped_tensor(q))


class Program:
    """A generated straight-line program (see `generate`) in two forms of the same lines: on
    `(N,)` tensors (differentiable, what torch.compile traces) and on Python floats, one row
    at a time (float64; the fast form for a few rows)."""

    def __init__(self, tensor_fn, float_fn, slots: list[bool], consts: list[float | None],
                 source: str):
        self._tensor_fn, self._float_fn = tensor_fn, float_fn
        self._slots, self._consts = slots, consts
        self.source = source
        self.width = len(slots)

    def __call__(self, q: torch.Tensor) -> list[Scalar]:
        """The outputs at `q (N, n)`: `(N,)` tensors, and floats where folded to constants."""
        values = iter(self._tensor_fn(q))
        return [next(values) if sym else c for sym, c in zip(self._slots, self._consts,
                                                             strict=True)]

    def table(self, q: torch.Tensor) -> torch.Tensor:
        """Every output at `q (N, n)` as one `(N, width)` tensor of q's dtype: by the float
        form for a few rows (`float_rows_apply`), else by the tensor program."""
        if float_rows_apply(q):
            try:
                rows = [self._float_fn(r) for r in q.detach().to(torch.float64).tolist()]
            except ValueError:  # math.cos(inf) raises where torch.cos gives NaN: as tensors
                pass
            else:  # through numpy: a third of torch.tensor's time on nested lists
                return torch.from_numpy(np.array(rows, dtype=np.float64)).to(q.dtype)
        return torch.stack([x if isinstance(x, torch.Tensor) else q.new_full(q.shape[:1], x)
                            for x in self(q)], -1)


def generate(n_joints: int, body, name: str = "generated") -> Program:
    """Compile `body(cos, sin, q) -> list[Scalar]` (each argument a list of n_joints symbolic
    (N,) tensors of the controlled joints' cosines, sines and angles) into a `Program`
    `f(q (N, n)) -> list[Scalar]` that runs only the tensor operations left after constant
    folding, as straight-line code (no Python-level folding per call; torch.compile traces it
    quickly). Constant outputs are returned as floats."""
    trace = _Trace()
    cos = [_Sym(trace, f"c{i}") for i in range(n_joints)]
    sin = [_Sym(trace, f"s{i}") for i in range(n_joints)]
    qs = [_Sym(trace, f"q{i}") for i in range(n_joints)]
    outputs = body(cos, sin, qs)
    needed = {o.name for o in outputs if isinstance(o, _Sym)}
    keep = []
    for line_name, expr, reads in reversed(trace.lines):  # only what the outputs read
        if line_name in needed:
            keep.append(f"    {line_name} = {expr}")
            needed.update(reads)
    keep.reverse()
    names = ", ".join(f"{v}{i}" for v in "csq" for i in range(n_joints))
    src = [f"def {name}(q):",
           f"    {names}, = (*torch.cos(q).unbind(-1), *torch.sin(q).unbind(-1), "
           "*q.unbind(-1))",
           *keep,
           "    return (" + "".join(f"{o.name}, " for o in outputs if isinstance(o, _Sym)) + ")"]
    # the same lines on one row of floats, every output (constants too) in order
    float_src = [f"def {name}_row(q):",
                 f"    {names}, = (*map(cos, q), *map(sin, q), *q)",
                 *keep,
                 "    return (" + "".join(f"{o.name if isinstance(o, _Sym) else repr(float(o))}, "
                                          for o in outputs) + ")"]
    namespace: dict = {"torch": torch, "cos": math.cos, "sin": math.sin}
    exec(compile("\n".join(src), f"<{name}>", "exec"), namespace)  # noqa: S102 - our own code
    exec(compile("\n".join(float_src), f"<{name}_row>", "exec"), namespace)  # noqa: S102
    slots = [isinstance(o, _Sym) for o in outputs]
    consts = [None if isinstance(o, _Sym) else float(o) for o in outputs]
    return Program(namespace[name], namespace[f"{name}_row"], slots, consts, "\n".join(src))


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


Const3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def mat_const(R: list[list[Scalar]], M: Const3) -> list[list[Scalar]]:
    """R @ M for a constant matrix `M` (nested Python floats, zeros and ones folded). The
    constants are plain floats so that torch.compile traces no numpy."""
    return [[dot(R[i], [M[k][j] for k in range(3)]) for j in range(3)] for i in range(3)]


def as_const(M: np.ndarray) -> Const3:
    """A (3, 3) array as nested Python floats, entries within 1e-12 of 0 or +-1 exact."""
    M = _clean(M)
    return tuple(tuple(float(M[i, j]) for j in range(3)) for i in range(3))


@dataclass(frozen=True)
class _JointStep:
    parent: str
    child: str
    origin_p: tuple[float, float, float]  # joint origin in the parent frame
    origin_R: Const3 | None  # rotation of the joint origin (None: identity)
    axis: tuple[float, float, float] | None  # unit axis in the joint frame; None: no motion
    terms: tuple[Const3, Const3, Const3] | None  # Rot(axis, q) = P + cos q Q + sin q K
    index: int  # index among the controlled joints, or -1 (held or fixed: a constant)
    held_angle: float  # the standing-pose angle of a held joint
    prismatic: bool = False


def _rotation_terms(axis: tuple[float, float, float]):
    """Rot(a, q) = P + cos(q) Q + sin(q) K with constant `(3, 3)` P = a a^T, Q = I - a a^T,
    K = [a]x."""
    a = np.asarray(axis, dtype=float)
    P = np.outer(a, a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=float)
    return P, np.eye(3) - P, K


def _clean(M: np.ndarray) -> np.ndarray:
    """Entries within 1e-12 of 0 or +-1 set exactly, so that folding drops them."""
    M = np.array(M, dtype=float)
    for target in (0.0, 1.0, -1.0):
        M[np.abs(M - target) < 1e-12] = target
    return M


def _rotate(R: list[list[Scalar]], terms: tuple[Const3, Const3, Const3], c: Scalar,
            s: Scalar) -> list[list[Scalar]]:
    """R @ Rot(axis, q) with c = cos q, s = sin q and `terms` = (P, Q, K) of the axis
    (constant terms folded: a principal axis costs four multiply-adds per column pair, as a
    hand-written rotation would)."""
    P, Q, K = terms
    out = [[0.0] * 3 for _ in range(3)]
    for i in range(3):
        for j in range(3):
            out[i][j] = add(add(dot(R[i], [P[k][j] for k in range(3)]),
                                mul(c, dot(R[i], [Q[k][j] for k in range(3)]))),
                            mul(s, dot(R[i], [K[k][j] for k in range(3)])))
    return out


def build_chain(robot: RobotModel, dtype: torch.dtype = torch.float64,
                device: torch.device | str = "cpu") -> pk.Chain:
    """The pytorch-kinematics chain of the whole robot (every joint), rooted at its base."""
    import pytorch_kinematics as pk  # the reference only: its import takes about a second

    # pytorch-kinematics parses joint origins in float32; set them from the robot's float64
    # origins (yourdfpy) and rebuild the chain so that a float64 chain is exact to rounding.
    chain = pk.build_chain_from_urdf(robot.source.clean_text().encode())
    stack = [chain._root]
    while stack:
        frame = stack.pop()
        frame.link.offset = pk.Transform3d(dtype=torch.float64)  # URDF links have none
        for child in frame.children:
            origin = robot.joints[child.joint.name].origin
            child.joint.offset = pk.Transform3d(
                matrix=torch.as_tensor(origin, dtype=torch.float64), dtype=torch.float64)
            stack.append(child)
    chain = pk.Chain(chain._root, dtype=torch.float64)
    return chain.to(dtype=dtype, device=device)


class FastFK:
    """Generated structure-of-arrays FK of every link of `robot` (see the module docstring).

    `__call__(q (N, n))` (controlled joints in the robot's order) returns `{link: Pose}` in the
    world frame; links that no controlled joint moves are constants.
    """

    def __init__(self, robot: RobotModel):
        self.robot = robot
        index = {name: i for i, name in enumerate(robot.controlled)}
        children: dict[str, list] = {}
        for j in robot.joints.values():
            children.setdefault(j.parent, []).append(j)
        self.steps: list[_JointStep] = []
        pending = [robot.base_link]
        while pending:
            link = pending.pop(0)
            for j in children.get(link, []):
                R0 = _clean(j.origin[:3, :3])
                moves = j.type != "fixed"
                axis = tuple(float(x) for x in j.axis) if moves else None
                self.steps.append(_JointStep(
                    parent=j.parent, child=j.child,
                    origin_p=tuple(float(x) for x in j.origin[:3, 3]),
                    origin_R=None if np.array_equal(R0, np.eye(3)) else as_const(R0),
                    axis=axis,
                    terms=tuple(as_const(M) for M in _rotation_terms(axis))
                    if moves and j.type != "prismatic" else None,
                    index=index.get(j.name, -1),
                    held_angle=float(robot.standing.get(j.name, 0.0)),
                    prismatic=j.type == "prismatic"))
                pending.append(j.child)
        self.base_name = robot.base_link
        T = _clean(robot.T_world_base)
        self._base = Pose([[float(T[i, k]) for k in range(3)] for i in range(3)],
                          [float(T[i, 3]) for i in range(3)])
        self._by_child = {st.child: st for st in self.steps}
        self._links = [self.base_name] + [st.child for st in self.steps]

        def flat(c, s, q) -> list[Scalar]:
            P = self.poses(c, s, q)
            return [x for k in self._links for x in (*P[k].R[0], *P[k].R[1], *P[k].R[2], *P[k].p)]

        self._all = generate(robot.n, flat, "fast_fk")

    def __call__(self, q: torch.Tensor) -> dict[str, Pose]:
        """World poses of every link at `q (N, n)`, by the generated program."""
        v = self._all(q)
        return {k: Pose([v[12 * i:12 * i + 3], v[12 * i + 3:12 * i + 6], v[12 * i + 6:12 * i + 9]],
                        v[12 * i + 9:12 * i + 12]) for i, k in enumerate(self._links)}

    def program(self, outputs, name: str = "program"):
        """`f(q (N, n)) -> list[Scalar]` computing `outputs(poses) -> list[Scalar]` (anything
        written with this module's scalar algebra on the link poses: points, Jacobians, box
        corners) as one generated program (see `generate`)."""
        return generate(self.robot.n, lambda c, s, q: outputs(self.poses(c, s, q)), name)

    def poses(self, cos: list[Scalar], sin: list[Scalar], qs: list[Scalar]) -> dict[str, Pose]:
        """The folded FK on any Scalars: the controlled joints' cosines, sines and angles."""
        poses = {self.base_name: self._base}
        for st in self.steps:
            parent = poses[st.parent]
            p = parent.apply(st.origin_p)
            R = parent.R if st.origin_R is None else mat_const(parent.R, st.origin_R)
            if st.axis is not None:
                if st.prismatic:
                    d = qs[st.index] if st.index >= 0 else st.held_angle
                    p = [add(p[i], mul(d, dot(R[i], list(st.axis)))) for i in range(3)]
                else:
                    if st.index >= 0:
                        c, s = cos[st.index], sin[st.index]
                    else:
                        c, s = math.cos(st.held_angle), math.sin(st.held_angle)
                    R = _rotate(R, st.terms, c, s)
            poses[st.child] = Pose(R, p)
        return poses

    def point(self, poses: dict[str, Pose], point: Point) -> list[Scalar]:
        """World position of a point rigidly attached to a link."""
        return poses[point.link].apply(point.offset)

    def joint_axes(self, poses: dict[str, Pose]) -> list[tuple[list[Scalar], list[Scalar]]]:
        """Per controlled joint (in order): its world axis and origin (3 Scalars each)."""
        out: list = [None] * self.robot.n
        for st in self.steps:
            if st.index >= 0:
                child = poses[st.child]
                axis = [dot(child.R[i], list(st.axis)) for i in range(3)]
                out[st.index] = (axis, child.p)
        return out

    def point_jacobian_scalars(self, poses: dict[str, Pose], point: Point
                               ) -> list[list[Scalar]]:
        """The Jacobian of `point`'s world position as Scalars `[row][joint]` (3 x n): column
        k is axis_k x (p - o_k) for an ancestor joint k, else 0."""
        target = self.point(poses, point)
        J: list[list[Scalar]] = [[0.0] * self.robot.n for _ in range(3)]
        axes = self.joint_axes(poses)
        for st in self._ancestor_steps(point.link):
            axis, origin = axes[st.index]
            r = [sub(target[i], origin[i]) for i in range(3)]
            cross = [sub(mul(axis[1], r[2]), mul(axis[2], r[1])),
                     sub(mul(axis[2], r[0]), mul(axis[0], r[2])),
                     sub(mul(axis[0], r[1]), mul(axis[1], r[0]))]
            for i in range(3):
                J[i][st.index] = cross[i]
        return J

    def point_jacobian(self, poses: dict[str, Pose], point: Point) -> torch.Tensor:
        """Jacobian `(N, 3, n)` of the world position of `point` w.r.t. the controlled
        joints (see `point_jacobian_scalars`)."""
        ref = next(x for pose in poses.values() for x in pose.p if isinstance(x, torch.Tensor))
        J = self.point_jacobian_scalars(poses, point)
        return torch.stack([torch.stack([x if isinstance(x, torch.Tensor)
                                         else torch.full_like(ref, x) for x in row], -1)
                            for row in J], 1)

    def axes_and_origins(self, poses: dict[str, Pose]) -> list[Scalar]:
        """`joint_axes` flattened: per controlled joint its axis, then its origin (6 n)."""
        return [x for axis, origin in self.joint_axes(poses) for x in (*axis, *origin)]

    def joint_mask(self, links: list[str]) -> torch.Tensor:
        """`(len(links), n)` float64: 1 where controlled joint j moves link k (lies between the
        root and it), else 0."""
        mask = torch.zeros(len(links), self.robot.n, dtype=torch.float64)
        for k, link in enumerate(links):
            mask[k, [st.index for st in self._ancestor_steps(link)]] = 1.0
        return mask

    def _ancestor_steps(self, link: str) -> list[_JointStep]:
        out = []
        while link in self._by_child:
            st = self._by_child[link]
            if st.index >= 0:
                out.append(st)
            link = st.parent
        return out


def box_gradient(axis: torch.Tensor, origin: torch.Tensor, values: torch.Tensor,
                 grad: torch.Tensor) -> torch.Tensor:
    """d f / d q_j `(N, B, n)` of a scalar f through the world values `values (N, B, 12)` of
    boxes (centre c, then R row-major, axes as columns r_i) moved by every joint j, given
    d f / d values `grad (N, B, 12)` and the joints' world axes a_j and origins o_j `(N, n, 3)`
    (mask the joints that do not move a box).

    A joint's rotation moves c by a_j x (c - o_j) and each r_i by a_j x r_i, so with the triple
    product u . (a x v) = a . (v x u) the derivative is a_j . w - (a_j x o_j) . G_c, where
    w = sum_i r_i x G_i + c x G_c (G_c, G_i: the gradient's centre part and its columns): two
    small contractions instead of the (N, B, n, 3, 3) chain rule."""
    n, b = values.shape[:2]
    centre, R = values[..., :3], values[..., 3:].reshape(n, b, 3, 3)
    g_centre, g_R = grad[..., :3], grad[..., 3:].reshape(n, b, 3, 3)
    w = torch.linalg.cross(R.transpose(-1, -2), g_R.transpose(-1, -2), dim=-1).sum(-2) + \
        torch.linalg.cross(centre, g_centre, dim=-1)  # (N, B, 3)
    moment = torch.linalg.cross(axis, origin, dim=-1)  # (N, n, 3)
    return torch.einsum("njx,nbx->nbj", axis, w) - torch.einsum("njx,nbx->nbj", moment, g_centre)


def full_configuration(robot: RobotModel, q: torch.Tensor, names: list[str]) -> torch.Tensor:
    """(N, n) controlled angles -> (N, len(names)) in the joint order `names` (e.g. a
    pytorch-kinematics chain's), the other joints at the standing pose (mimic joints follow
    their masters)."""
    if any(robot.joints[n].mimic is not None for n in names):
        rows = [robot.full_pose(x) for x in q.detach().cpu().double().numpy()]
        return torch.tensor([[r[n] for n in names] for r in rows], dtype=q.dtype,
                            device=q.device)
    standing = torch.tensor([robot.standing[n] for n in names], dtype=q.dtype, device=q.device)
    full = standing.expand(q.shape[0], -1).clone()
    idx = torch.tensor([names.index(n) for n in robot.controlled], device=q.device)
    full[:, idx] = q
    return full


def reference_link_poses(robot: RobotModel, chain: pk.Chain, q: torch.Tensor
                         ) -> dict[str, torch.Tensor]:
    """World-frame 4x4 poses `(N, 4, 4)` of every link by pytorch-kinematics (reference)."""
    names = list(chain.get_joint_parameter_names())
    rel = chain.forward_kinematics(full_configuration(robot, q, names))
    T_world_base = torch.as_tensor(robot.T_world_base, dtype=q.dtype, device=q.device)
    return {name: T_world_base @ tf.get_matrix() for name, tf in rel.items()}
