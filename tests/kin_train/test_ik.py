"""Jacobian IK baselines against independent references: autograd Jacobians, daqp on the QP,
reachable pairs solved, and the constrained solver's paths re-judged by the model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import robot
from kin_train.ik.constrained import ConstrainedConfig, ConstrainedIK, solve_constrained
from kin_train.ik.dls import solve_dls
from kin_train.ik.kinematics import Linearizer
from kin_train.ik.qp import solve_qp
from kin_train.metrics import evaluate_path
from kin_train.sampling import sample_valid, uniform_configurations

R27 = robot.load_robot("humanoid27")


@pytest.fixture(scope="module")
def lin64(model64):
    return Linearizer(model64)


def test_analytic_jacobians_match_autograd(model64, lin64):
    q = uniform_configurations(model64, 6, torch.Generator().manual_seed(11))

    def f(x):
        s = model64(x[None])
        return torch.cat([s.hands.reshape(-1), s.com[0], s.margin, s.pair_depth[0]])

    J = torch.func.vmap(torch.func.jacrev(f))(q)  # (6, 6 + 3 + 1 + P, 13)
    hands, J_hands, com, J_com = lin64.hands_and_jacobians(q)
    s = model64(q)
    torch.testing.assert_close(hands, s.hands, atol=1e-12, rtol=0)
    torch.testing.assert_close(com, s.com, atol=1e-12, rtol=0)
    torch.testing.assert_close(J_hands, J[:, :6], atol=1e-12, rtol=0)
    torch.testing.assert_close(J_com, J[:, 6:9], atol=1e-12, rtol=0)
    for rows in (q, q.repeat(20, 1)):  # the float program (few rows) and the tensor one
        hands_only, J_only = lin64.hands_and_jacobian(rows)
        torch.testing.assert_close(hands_only, model64(rows).hands, atol=1e-12, rtol=0)
        torch.testing.assert_close(J_only, J_hands.repeat(len(rows) // 6, 1, 1), atol=1e-12,
                                   rtol=0)
    lin = lin64.linearize(q, s.pair_depth, k_pairs=4, activation=10.0)
    torch.testing.assert_close(lin.margin_grad, J[:, 9], atol=1e-12, rtol=0)
    J_pairs = J[:, 10:].gather(1, lin.pair_index[..., None].expand(-1, -1, 13))
    torch.testing.assert_close(lin.pair_grad, J_pairs, atol=1e-12, rtol=0)
    torch.testing.assert_close(lin.pair_depth, s.pair_depth.gather(1, lin.pair_index))
    # The selected pairs are the deepest ones.
    torch.testing.assert_close(lin.pair_depth[:, 0], s.pair_depth.amax(-1))


def test_qp_matches_daqp():
    import qpsolvers

    g = torch.Generator().manual_seed(5)
    n, d, m = 60, 13, 4
    A = torch.randn(n, 6, d, generator=g, dtype=torch.float64) * 0.3
    H = A.transpose(1, 2) @ A + 1e-4 * torch.eye(d, dtype=torch.float64)
    c = torch.randn(n, d, generator=g, dtype=torch.float64) * 0.05
    lb = -torch.rand(n, d, generator=g, dtype=torch.float64) * 0.3
    ub = torch.rand(n, d, generator=g, dtype=torch.float64) * 0.3
    C = torch.randn(n, m, d, generator=g, dtype=torch.float64)
    b = torch.rand(n, m, generator=g, dtype=torch.float64) * 0.05
    b[:, -1] = torch.inf  # an unused row
    res = solve_qp(H, c, lb, ub, C, b, max_iter=60)
    assert res.done.all()
    for i in range(n):
        ref = qpsolvers.solve_qp(H[i].numpy(), c[i].numpy(), C[i, :-1].numpy(), b[i, :-1].numpy(),
                                 lb=lb[i].numpy(), ub=ub[i].numpy(), solver="daqp")
        np.testing.assert_allclose(res.x[i].numpy(), ref, atol=1e-8)
    assert ((C[:, :-1] @ res.x[..., None])[..., 0] <= b[:, :-1] + 1e-12).all()
    assert ((res.x >= lb) & (res.x <= ub)).all()


def test_qp_unfinished_rows_stay_feasible():
    g = torch.Generator().manual_seed(6)
    n, d = 40, 13
    A = torch.randn(n, 6, d, generator=g, dtype=torch.float64)
    H = A.transpose(1, 2) @ A + 1e-6 * torch.eye(d, dtype=torch.float64)
    c = -torch.randn(n, d, generator=g, dtype=torch.float64)
    box = torch.full((n, d), 0.01, dtype=torch.float64)  # many bounds bind
    C = torch.randn(n, 2, d, generator=g, dtype=torch.float64)
    b = torch.full((n, 2), 0.001, dtype=torch.float64)
    res = solve_qp(H, c, -box, box, C, b, max_iter=2)
    assert not res.done.all()
    assert ((C @ res.x[..., None])[..., 0] <= b + 1e-12).all()
    obj = 0.5 * (res.x[:, None] @ H @ res.x[..., None])[:, 0, 0] + (c * res.x).sum(-1)
    assert (obj <= 1e-15).all()  # no worse than x = 0


def test_dls_solves_a_reachable_pair_below_1mm(model64):
    q_start = torch.tensor(R27.q_standing)[None]
    offset = torch.tensor([0.1, -0.1, 0.2, 0.1, 0.0, -0.4, 0.3, 0.2, -0.5, -0.3, -0.2, 0.1, -0.6],
                          dtype=torch.float64)
    q_goal = (q_start + offset).clamp(model64.lower, model64.upper)
    goals = model64(q_goal).hands
    r = solve_dls(q_start, goals, model64)
    err = (model64(r.q_final).hands - goals).norm(dim=-1).max()
    assert err < 1e-3
    assert torch.equal(r.q_path[0], q_start)
    assert r.q_path.shape == (int(r.iterations[0]) + 1, 1, 13)
    assert ((r.q_final >= model64.lower) & (r.q_final <= model64.upper)).all()


def test_constrained_paths_are_valid_and_success_is_honest(model64):
    """Reachable pairs plus goals that only an unstable or colliding configuration reaches:
    every configuration on every path is valid (re-judged, python-fcl on the final ones), and
    rows that end near an unreachable goal are still valid."""
    g = torch.Generator().manual_seed(21)
    q_start, _, _ = sample_valid(model64, 14, g, 0.01)
    _, goals_ok, _ = sample_valid(model64, 8, g, 0.01)
    q_bad = uniform_configurations(model64, 1000, g)
    s_bad = model64(q_bad)
    invalid = (s_bad.margin < 0.0) | s_bad.collided
    goals_bad = s_bad.hands[invalid][:6]
    goals = torch.cat([goals_ok, goals_bad])
    r = solve_constrained(q_start, goals, model64, ConstrainedConfig(max_iters=40, stall_iters=6))
    states = evaluate_path(model64, r.q_path, goals, r.iterations)
    assert not states.violation.any(), "a configuration on the path is unstable or collides"
    assert (states.margin >= 0.01).all()
    fcl = model64.boxes.fcl_collisions(r.q_final.numpy())
    assert not fcl.any()
    err = states.dist[-1].amax(-1)
    assert (err[:8] < 0.01).float().mean() >= 0.75  # most reachable pairs are solved
    # The error never grows along a path (steps are accepted only when it shrinks).
    sq = (states.dist**2).sum(-1)
    assert (sq[1:] <= sq[:-1]).all()


def test_constrained_leaves_invalid_starts_alone(model64):
    q = uniform_configurations(model64, 500, torch.Generator().manual_seed(3))
    s = model64(q)
    bad = q[s.collided][:2]
    goals = model64(torch.tensor(R27.q_standing)[None]).hands.expand(2, 2, 3)
    r = ConstrainedIK(model64, ConstrainedConfig(max_iters=5)).solve(bad, goals)
    assert torch.equal(r.q_final, bad)
    assert r.info["invalid_start"] == 2 and (r.iterations == 0).all()


def test_mink_model_matches_the_kinematic_model(model64):
    mujoco = pytest.importorskip("mujoco")
    pytest.importorskip("mink")
    from kin_train.ik.mink_ik import MinkIK

    ik = MinkIK(model64)
    assert ik.n_collision_pairs == len(model64.pairs)  # every checked pair maps onto geoms
    q = uniform_configurations(model64, 10, torch.Generator().manual_seed(4))
    s = model64(q)
    data = mujoco.MjData(ik.mj)
    for i in range(10):
        data.qpos[:] = ik.to_qpos(q[i].numpy())
        mujoco.mj_kinematics(ik.mj, data)
        mujoco.mj_comPos(ik.mj, data)
        hands = np.stack([data.site_xpos[k] for k in ik._site_ids])
        np.testing.assert_allclose(hands, s.hands[i].numpy(), atol=1e-12)
        np.testing.assert_allclose(data.subtree_com[1], s.com[i].numpy(), atol=1e-12)


def test_mink_solves_an_easy_pair(model64):
    pytest.importorskip("mink")
    from kin_train.ik.mink_ik import MinkIK

    q_start = torch.tensor(R27.q_standing)[None]
    q_goal = q_start + torch.tensor([0.0, 0.05, 0.1, 0.0, 0.0, -0.3, 0.2, 0.0, -0.3,
                                     -0.3, -0.2, 0.0, -0.3], dtype=torch.float64)
    goals = model64(q_goal).hands
    r = MinkIK(model64).solve(q_start, goals)
    assert not r.batched and r.time_per_pair_s.shape == (1,)
    assert (model64(r.q_final).hands - goals).norm(dim=-1).max() < 1e-3


@pytest.mark.parametrize("rows", [0, 512])
def test_stacked_line_search_equals_a_sequential_one(model64, rows):
    """ConstrainedIK.line_search picks, per row, the first fraction that is valid and closer to
    the goals, as trying the fractions one by one does, with the first fraction tried alone
    first (rows = 0) or all fractions in one call (240 candidates <= 512). Goals at q + c dq
    make different fractions the first to pass (c = 0.05: only 1/8; c < 0: none)."""
    ik = ConstrainedIK(model64, ConstrainedConfig(line_search_rows=rows))
    g = torch.Generator().manual_seed(5)
    q, _, _ = sample_valid(model64, 60, g, ik.min_margin + 1e-3)
    dq = (torch.rand(q.shape, generator=g, dtype=q.dtype) - 0.5) * 0.6
    c = torch.tensor([0.8, 0.3, 0.1, 0.05, -0.1], dtype=q.dtype).repeat(12)[:, None]
    s = model64(q)
    goals = model64(q + c * dq).hands.reshape(-1, 6)
    hands = s.hands.reshape(-1, 6)
    acc, q_new, h_new, m_new, d_new = ik.line_search(q, dq, goals, hands, s.margin, s.pair_depth)
    # sequential reference
    ref_acc = torch.zeros(len(q), dtype=torch.bool)
    ref_q, ref_frac = q.clone(), torch.zeros(len(q), dtype=q.dtype)
    for frac in ik.cfg.line_search:
        qc = torch.minimum(torch.maximum(q + frac * dq, model64.lower), model64.upper)
        sc = model64(qc)
        closer = ((goals - sc.hands.reshape(-1, 6)) ** 2).sum(-1) < ((goals - hands) ** 2).sum(-1)
        ok = ik.valid(sc.margin, sc.pair_depth) & closer & ~ref_acc
        ref_q[ok], ref_frac[ok], ref_acc = qc[ok], frac, ref_acc | ok
    assert torch.equal(acc, ref_acc)
    torch.testing.assert_close(q_new, ref_q, rtol=0, atol=0)
    torch.testing.assert_close(h_new[acc], model64(q_new[acc]).hands.reshape(-1, 6))
    torch.testing.assert_close(m_new[~acc], s.margin[~acc], rtol=0, atol=0)
    # the cases the stacking must get right: later fractions first, and rows with none
    assert {0.5, 0.125}.issubset(set(ref_frac[ref_acc].tolist())) and (~ref_acc).any()


@pytest.mark.parametrize("name", ["humanoid27", "poppy_humanoid", "unitree_g1"])
@pytest.mark.parametrize("rows", [5, 80])  # the float program and the tensor one
def test_pair_gradients_equal_autograd_through_the_model(name, rows, robot27):
    """The selected pairs' gradients (autograd through the SAT to the boxes' values, then
    `fk.box_gradient`) equal autograd through the whole model, pair by pair."""
    import robot
    from kin_train.ik.kinematics import linearizer
    from kin_train.model import KinematicModel

    model = KinematicModel(robot27 if name == "humanoid27" else robot.load_robot(name),
                           dtype=torch.float64)
    q = uniform_configurations(model, rows, torch.Generator().manual_seed(5))
    index = model(q).pair_depth.topk(3, dim=1).indices  # (N, 3), colliding pairs among them
    depth, grad = linearizer(model).pair_gradients(q, index)
    rep = q[:, None].expand(-1, 3, -1).reshape(3 * rows, -1).clone().requires_grad_(True)
    ref = model(rep).pair_depth.gather(1, index.reshape(-1, 1))[:, 0]
    (ref_grad,) = torch.autograd.grad(ref.sum(), rep)
    torch.testing.assert_close(depth, ref.detach().reshape(rows, 3), rtol=0, atol=1e-12)
    torch.testing.assert_close(grad, ref_grad.reshape(rows, 3, -1), rtol=0, atol=1e-12)
    assert (grad.abs().amax(-1) > 1e-3).float().mean() > 0.9
