"""The kinematic model against independent references (pytorch-kinematics, python-fcl, numpy)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import robot
from kin_train.collision import sat_depth_soa
from kin_train.model import polygon_margin
from kin_train.sampling import sample_valid, uniform_configurations

R27 = robot.load_robot("humanoid27")


def _random_q(model, n, seed):
    return uniform_configurations(model, n, torch.Generator().manual_seed(seed))


def test_fast_path_equals_pytorch_kinematics(model64):
    q = _random_q(model64, 200, 0)
    fast, ref = model64(q), model64.reference(q)
    torch.testing.assert_close(fast.hands, ref.hands, atol=1e-12, rtol=0)
    torch.testing.assert_close(fast.spine_top, ref.spine_top, atol=1e-12, rtol=0)
    torch.testing.assert_close(fast.com, ref.com, atol=1e-12, rtol=0)
    torch.testing.assert_close(fast.margin, ref.margin, atol=1e-12, rtol=0)
    assert fast.hands.shape == (200, 2, 3) and fast.zmp.shape == (200, 2)


def test_standing_pose_values(model64):
    q = torch.tensor(R27.q_standing).unsqueeze(0)
    s = model64(q)
    assert s.spine_top[0, 2].item() == pytest.approx(0.73, abs=1e-12)
    assert s.margin.item() > 0.01 and not s.collided.item()
    assert s.hands[0, 0, 1] > 0 > s.hands[0, 1, 1]  # left hand on the left (+y)


def test_float32_matches_float64(model32, model64):
    q = _random_q(model64, 100, 1)
    s32, s64 = model32(q.float()), model64(q)
    torch.testing.assert_close(s32.hands.double(), s64.hands, atol=1e-5, rtol=0)
    assert s32.hands.dtype == torch.float32


def test_polygon_margin_against_hand_computed():
    square = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
    pts = torch.tensor([[0.5, 0.5], [0.9, 0.5], [1.5, 0.5], [2.0, 2.0], [0.5, -0.25]],
                       dtype=torch.float64)
    expected = torch.tensor([0.5, 0.1, -0.5, -np.sqrt(2.0), -0.25], dtype=torch.float64)
    torch.testing.assert_close(polygon_margin(pts, square), expected)  # the float rows
    graded = pts.clone().requires_grad_(True)  # the tensor form
    torch.testing.assert_close(polygon_margin(graded, square).detach(), expected)


def test_polygon_margin_float_rows_equal_the_tensor_form(model64):
    """The robot's support polygon, 60 points in and around it: a few rows (floats) equal the
    tensor form (a batch of 200 rows) to 1e-12 m; a NaN point gives NaN, not a margin."""
    gen = torch.Generator().manual_seed(5)
    pts = (torch.rand(200, 2, generator=gen, dtype=torch.float64) - 0.5) * 0.6
    poly = model64.polygon
    batch = polygon_margin(pts, poly)
    assert (batch > 0).any() and (batch < 0).any()
    rows = torch.cat([polygon_margin(pts[i:i + 20], poly) for i in range(0, 60, 20)])
    torch.testing.assert_close(rows, batch[:60], rtol=0, atol=1e-12)
    bad = pts[:3].clone()
    bad[1, 0] = float("nan")
    out = polygon_margin(bad, poly)
    assert out[1].isnan() and torch.isfinite(out[[0, 2]]).all()
    broken = poly.clone()
    broken[2, 1] = float("nan")  # a NaN corner: NaN margins, as the tensor form gives
    assert polygon_margin(pts[:3], broken).isnan().all()
    repeated = torch.cat([poly[:1], poly])  # a zero-length edge: the tensor form, no error
    torch.testing.assert_close(polygon_margin(pts[:3], repeated).isnan(),
                               polygon_margin(pts[:3].requires_grad_(), repeated).isnan())


def test_zmp_is_com_projection_and_margin_sign(model64):
    q = _random_q(model64, 500, 2)
    s = model64(q)
    torch.testing.assert_close(s.zmp, s.com[:, :2])
    hx = float(model64.polygon[:, 0].max())
    outside_x = s.zmp[:, 0].abs() > hx
    assert (s.margin[outside_x] < 0).all()


def test_gradients_match_finite_differences(model64):
    q = _random_q(model64, 4, 3).requires_grad_(True)

    def scalar(x):
        s = model64(x)
        active = s.pair_depth.clamp_min(-0.05)  # keep the SAT term in play
        return (s.hands.sum() + 3 * s.com.sum() + s.margin.sum() + s.spine_top.sum()
                + active.sum())

    assert torch.autograd.gradcheck(scalar, (q,), eps=1e-6, atol=1e-5, rtol=1e-4)


def _collision_heavy_configurations(model, n, seed):
    """Uniform configurations, half of them with the arms swung in towards the body so that
    many forearms and upper arms meet the torso, head or each other."""
    g = torch.Generator().manual_seed(seed)
    q = uniform_configurations(model, n, g)
    names = R27.controlled
    rows = torch.arange(n) % 2 == 0
    for joint, inward in (("l_shoulder_x", model.lower), ("r_shoulder_x", model.upper)):
        k = names.index(joint)
        span = (model.upper[k] - model.lower[k]) * 0.3
        near = inward[k] + torch.sign(0.5 * (model.upper[k] + model.lower[k]) - inward[k]) * span \
            * torch.rand(n, generator=g, dtype=q.dtype)
        q[rows, k] = near[rows]
    return q


def test_sat_agrees_with_python_fcl_on_10000_configurations(model64):
    q = _collision_heavy_configurations(model64, 10_000, 4)
    depth = model64(q).pair_depth
    fast = (depth > 0).numpy()
    ref = model64.boxes.fcl_collisions(q.numpy())
    colliding = ref.any(axis=1).mean()
    assert colliding >= 0.2, f"only {colliding:.0%} of the sample collides"
    disagree = fast != ref
    # Any disagreement must be a contact within 1e-6 m of touching.
    assert np.all(np.abs(depth.numpy()[disagree]) < 1e-6), depth.numpy()[disagree]
    assert disagree.mean() < 1e-4


@pytest.mark.parametrize("name", ["humanoid27", "unitree_g1"])
def test_small_batch_sat_equals_the_blocks_and_python_fcl(name, robot27):
    """Batches of at most SMALL_BATCH configuration-pairs take the gathered form: its depths
    equal the blocks' (the same rows inside a large batch) and its verdicts python-fcl's."""
    import robot
    from kin_train.collision import SMALL_BATCH
    from kin_train.model import KinematicModel

    model = KinematicModel(robot27 if name == "humanoid27" else robot.load_robot(name),
                           dtype=torch.float64)
    small = SMALL_BATCH // len(model.boxes.pairs)
    q = _collision_heavy_configurations(model, 4 * small, 5)
    large = model(q).pair_depth  # the blocks
    depth = torch.cat([model(q[i:i + small]).pair_depth for i in range(0, len(q), small)])
    assert (depth > 0).any(dim=1).float().mean() >= 0.2
    assert torch.allclose(depth, large, rtol=0.0, atol=1e-12)
    ref = model.boxes.fcl_collisions(q[:200].numpy())
    disagree = (depth[:200] > 0).numpy() != ref
    assert np.all(np.abs(depth[:200].numpy()[disagree]) < 1e-6)


def test_sat_depth_is_penetration_depth_for_offset_boxes():
    """Two axis-aligned unit cubes offset along x overlap by 1 - dx; rotated copies agree."""
    one = torch.ones(())
    zero = torch.zeros(())
    eye = [[one, zero, zero], [zero, one, zero], [zero, zero, one]]
    half = [torch.tensor(0.5)] * 3
    for dx, expected in ((0.3, 0.7), (0.9, 0.1), (1.2, -0.2)):
        cb = [torch.tensor(dx), zero, zero]
        d = sat_depth_soa([zero] * 3, eye, half, cb, eye, half)
        assert d.item() == pytest.approx(expected, abs=1e-5)


def test_out_of_reach_pairs_never_collide(model64):
    """Pairs proved out of reach are dropped from the check; python-fcl confirms they stay
    apart on a large random sample."""
    boxes = model64.boxes
    out_of_reach = [p for p, why in model64.robot.excluded_pairs.items() if why == "out of reach"]
    assert len(out_of_reach) > 0
    q = _random_q(model64, 300, 5).numpy()
    saved = boxes.pairs
    try:
        boxes.pairs = out_of_reach
        assert not boxes.fcl_collisions(q).any()
    finally:
        boxes.pairs = saved


def test_checked_pairs_rule(model64):
    boxes, r = model64.boxes, model64.robot
    for a, b in boxes.pairs:
        assert a in r.moving_links or b in r.moving_links
    checked = set(boxes.pairs) | {p for p, why in r.excluded_pairs.items()
                                  if why == "out of reach"}
    assert ("chest", "l_upper_arm") not in checked  # adjacent through the shoulder housings
    assert ("l_forearm", "r_forearm") in checked
    assert ("l_thigh", "r_thigh") not in checked  # neither moves


def test_sample_valid_is_valid_and_seeded(model64):
    q1, hands1, _ = sample_valid(model64, 300, torch.Generator().manual_seed(7), 0.01)
    q2, _, _ = sample_valid(model64, 300, torch.Generator().manual_seed(7), 0.01)
    torch.testing.assert_close(q1, q2)
    s = model64(q1)
    assert (s.margin >= 0.01).all() and not s.collided.any()
    torch.testing.assert_close(s.hands, hands1)
    assert ((q1 >= model64.lower) & (q1 <= model64.upper)).all()


def test_block_layout_covers_every_pair_once(model64):
    """The SAT blocks (one box against a contiguous run of the box order) cover exactly the
    checked pairs, each once, and the output columns follow `pairs`."""
    from kin_train.collision import _block_layout

    boxes = model64.boxes
    covered = [frozenset((a, b)) for a, lo, hi in boxes.blocks for b in boxes.order[lo:hi]]
    assert len(covered) == len(set(covered)) == len(boxes.pairs)
    assert set(covered) == {frozenset(p) for p in boxes.pairs}
    assert len(boxes.blocks) <= 10  # 60 pairs; the gather-free layout is only fast when few
    flat = [(a, b) for a, lo, hi in boxes.blocks for b in boxes.order[lo:hi]]
    for (a, b), col in zip(boxes.pairs, boxes._column):
        assert frozenset(flat[col]) == frozenset((a, b))
    small = [("a", "b"), ("a", "c"), ("b", "c"), ("d", "a")]
    order, blocks = _block_layout(tuple(small))
    got = sorted(tuple(sorted((x, y))) for x, lo, hi in blocks for y in order[lo:hi])
    assert got == sorted(tuple(sorted(p)) for p in small)


def test_generated_programs_equal_the_folded_algebra(model64):
    """The straight-line programs (fk.generate) compute exactly what the scalar algebra they
    were traced from computes on tensors, and hold only tensor operations."""
    from kin_train.fk import Pose

    fk = model64.fast_fk
    q = _random_q(model64, 7, 3)
    cos, sin, qs = (list(x.unbind(-1)) for x in (torch.cos(q), torch.sin(q), q))
    direct = fk.poses(cos, sin, qs)
    generated = fk(q)
    for name, pose in direct.items():
        a = [*pose.R[0], *pose.R[1], *pose.R[2], *pose.p]
        b = generated[name]
        assert isinstance(b, Pose)
        for x, y in zip(a, [*b.R[0], *b.R[1], *b.R[2], *b.p], strict=True):
            if isinstance(x, float):
                assert x == y
            else:
                torch.testing.assert_close(x, y, rtol=0, atol=1e-15)
    source = fk._all.source
    assert "torch.cos" in source and " 0.0 *" not in source and "* 1.0\n" not in source


@pytest.mark.parametrize("name", ["humanoid27", "poppy_humanoid", "unitree_g1"])
def test_float_rows_equal_the_tensor_program(name, robot27):
    """A few rows without gradient take the generated programs' float form (fk.Program.table):
    the same values as the tensor program, and the same kinematic state as those rows inside
    a batch too large for it."""
    from kin_train.fk import FLOAT_ROWS, float_rows_apply
    from kin_train.model import KinematicModel

    model = KinematicModel(robot27 if name == "humanoid27" else robot.load_robot(name),
                           dtype=torch.float64)
    q = _collision_heavy_configurations(model, 3 * FLOAT_ROWS, 9)
    rows = q[:FLOAT_ROWS]
    assert float_rows_apply(rows) and not float_rows_apply(q)
    assert not float_rows_apply(rows.clone().requires_grad_(True))
    for program in (model._program, model.fast_fk._all):
        floats = program.table(rows)
        tensors = program.table(rows.clone().requires_grad_(True)).detach()
        assert floats.shape == (FLOAT_ROWS, program.width)
        torch.testing.assert_close(floats, tensors, rtol=0, atol=1e-12)
    odd = rows[:3].clone()
    odd[0, 0], odd[1, 0] = float("inf"), float("nan")  # as the tensor program has them: NaN
    torch.testing.assert_close(model._program.table(odd),
                               model._program.table(odd.requires_grad_(True)).detach(),
                               rtol=0, atol=1e-12, equal_nan=True)
    large = model(q)
    for i in (0, 1, 5):
        one = model(q[i:i + 1])
        for field in ("hands", "spine_top", "com", "margin", "pair_depth"):
            torch.testing.assert_close(getattr(one, field)[0], getattr(large, field)[i],
                                       rtol=0, atol=1e-12)
    assert (model(rows).pair_depth > 0).any(dim=1).any()  # colliding rows among them


@pytest.mark.parametrize("name", ["humanoid27", "poppy_humanoid", "unitree_g1"])
def test_screened_verdicts_equal_the_full_ones(name, robot27):
    """`KinematicModel.valid` (the SAT only on the pairs `may_touch` leaves) gives the verdicts
    of the full state on valid, uniform and collision-heavy configurations, at the evaluation's
    eps = 0 and the solvers' 1e-5, NaN rows included; every pair the screen clears has a SAT
    depth below -eps."""
    from kin_train.model import KinematicModel

    model = KinematicModel(robot27 if name == "humanoid27" else robot.load_robot(name),
                           dtype=torch.float64)
    g = torch.Generator().manual_seed(11)
    valid, _, _ = sample_valid(model, 300, g, 0.01)
    q = torch.cat([valid, uniform_configurations(model, 700, g)])
    if name == "humanoid27":
        q = torch.cat([q, _collision_heavy_configurations(model, 300, 12)])
    q[7, 3] = float("nan")
    state = model(q)
    assert not state.valid(0.01)[7]
    for eps in (0.0, 1e-5, 0.01):
        hands, ok = model.hands_and_valid(q, 0.01, eps)
        assert torch.equal(ok, state.valid(0.01, eps))
        assert torch.equal(model.valid(q, 0.01, eps), ok)
        torch.testing.assert_close(hands, state.hands, rtol=0, atol=0, equal_nan=True)
        _, _, _, values = model._tensor_outputs(q)
        touch = model.boxes.may_touch(model.boxes.world_table(values, q), eps).t()
        cleared = ~touch
        cleared[7] = False
        assert (state.pair_depth[cleared] < -eps).all()
        assert cleared.float().mean() > 0.5  # the screen clears most pairs
    mixed = state.valid(0.01).float().mean()
    assert 0.05 < mixed < 0.95, f"{mixed:.0%} valid: the verdicts are not tested both ways"


def test_the_separation_reach_is_a_bound_where_it_is_tight():
    """A tiny box on the diagonal of a cube: the SAT depth is 0.5 - d at the offset (d, d, d),
    and the screen (`provably_apart`) clears it only beyond d = 0.5 + |hb| + eps; a bound
    without the sqrt(3) on eps would clear offsets whose depth is above -eps."""
    from kin_train.collision import provably_apart, separation_reach

    eps = 1e-3
    ha, hb = torch.full((3,), 0.5, dtype=torch.float64), torch.full((3,), 1e-9,
                                                                      dtype=torch.float64)
    d = 0.5 + torch.linspace(0.0, 3 * eps, 301, dtype=torch.float64)
    eye = [[torch.ones_like(d) if i == j else torch.zeros_like(d) for j in range(3)]
           for i in range(3)]
    zero = torch.zeros_like(d)
    depth = sat_depth_soa([zero] * 3, eye, list(ha), [d] * 3, eye, list(hb))
    reach = separation_reach(ha[None], hb[None])[0]
    cleared = provably_apart(3.0 * d * d, reach, eps)  # centres sqrt(3) d apart
    assert cleared.any() and (~cleared).any()
    assert (depth[cleared] < -eps).all()
    loose = 3.0 ** 0.5 * d > 3.0 ** 0.5 * reach + eps
    assert (depth[loose] >= -eps).any()  # the test tells the two bounds apart
