"""The global fallback: only unsolved rows are re-planned, every added step is checked and
within one control step of motion, and rows it cannot connect keep their paths."""

from __future__ import annotations

import pytest
import torch

import robot
from kin_train.deploy.fallback import (
    ConfigurationPool,
    connect_via,
    segment_points,
    segment_steps,
    segments_valid,
    with_fallback,
)
from kin_train.goals import generate_goal_set
from kin_train.metrics import evaluate_path

R27 = robot.load_robot("humanoid27")

MIN_MARGIN, EPS = 0.01, 1e-5


@pytest.fixture(scope="module")
def pool(model64):
    return ConfigurationPool(model64, size=4096, seed=3)


def _pairs(model, n=6, seed=11):
    pairs = generate_goal_set(model, n, seed)
    return (torch.as_tensor(pairs["q_start"], dtype=torch.float64),
            torch.as_tensor(pairs["goals"], dtype=torch.float64),
            torch.as_tensor(pairs["q_goal"], dtype=torch.float64))


def _step(model):
    return (model.velocity_limit * R27.control_dt).double()


def test_nearest_is_a_sort_of_the_pool_by_hand_distance(pool):
    goals = pool.hands[:5] + 0.03
    near = pool.nearest(goals, 3)
    d = (pool.hands.reshape(1, -1, 6) - goals.reshape(-1, 1, 6)).norm(dim=-1)
    torch.testing.assert_close(near, pool.q[d.argsort(1)[:, :3]])


def _valid_point_by_point(model, a, b, steps) -> bool:
    t = torch.arange(1, steps + 1, dtype=torch.float64)[:, None] / steps
    return bool(model(a + t * (b - a)).valid(MIN_MARGIN, EPS).all())


def test_segment_check_equals_a_point_by_point_check(model64, pool):
    # segments between random pool postures: some cross a collision or an unstable posture
    gen = torch.Generator().manual_seed(0)
    a = pool.q[torch.randint(0, 4096, (40,), generator=gen)]
    b = pool.q[torch.randint(0, 4096, (40,), generator=gen)]
    steps = segment_steps(a, b, _step(model64))
    got = segments_valid(model64, a, b, steps, MIN_MARGIN, EPS)
    in_rounds = segments_valid(model64, a, b, steps, MIN_MARGIN, EPS, rounds_from=1)
    ref = [_valid_point_by_point(model64, a[j], b[j], int(steps[j])) for j in range(40)]
    assert got.tolist() == ref and in_rounds.tolist() == ref
    assert 0 < sum(ref) < 40  # both outcomes occur: the check can fail
    # no joint moves more than one control step at its velocity limit
    assert ((b - a).abs() / steps[:, None] <= _step(model64) + 1e-12).all()


class _Recorder:
    """A stand-in model that calls every configuration valid and records what it was given."""

    def __init__(self):
        self.seen: list[torch.Tensor] = []

    def valid(self, q, min_margin, eps):
        self.seen.append(q.clone())
        return torch.ones(q.shape[0], dtype=torch.bool)


@pytest.mark.parametrize("rounds_from", [1, 3])
def test_the_rounds_check_every_point_of_a_valid_segment_once(rounds_from):
    gen = torch.Generator().manual_seed(2)
    a, b = torch.rand(5, 4, generator=gen, dtype=torch.float64), torch.rand(5, 4, generator=gen,
                                                                          dtype=torch.float64)
    steps = torch.tensor([1, 2, 7, 16, 40])
    recorder = _Recorder()
    assert segments_valid(recorder, a, b, steps, MIN_MARGIN, EPS, rounds_from=rounds_from).all()
    seen = torch.cat(recorder.seen)
    points, _ = segment_points(a, b, steps)
    assert seen.shape == points.shape
    order = lambda x: x[torch.argsort(x[:, 0] * 1e6 + x[:, 1])]  # noqa: E731
    torch.testing.assert_close(order(seen), order(points), rtol=0, atol=0)
    assert len(recorder.seen) == 1 + (40 > rounds_from) + (40 > 3 * rounds_from) + \
        (40 > 7 * rounds_from) + (40 > 15 * rounds_from) + (40 > 31 * rounds_from)


def test_unsolved_rows_get_checked_segments_to_goal_configurations(model64, pool):
    q0, g, q_goal = _pairs(model64)
    # a "solver" that solved rows 0-2 exactly (ended at their goal configurations in 2 steps)
    # and left rows 3-5 at their starts
    solved = torch.arange(6) < 3
    path = torch.stack([q0, q0, torch.where(solved[:, None], q_goal, q0)])
    its = torch.full((6,), 2)
    out, iterations, info = with_fallback(path, its, q0, g, model64, pool)
    assert info["rows"] == 3 and info["replaced"] == 3 and info["pool_setup_s"] == 0.0
    torch.testing.assert_close(out[:3, :3], path[:, :3], rtol=0, atol=0)  # solved: untouched
    torch.testing.assert_close(out[-1, :3], q_goal[:3], rtol=0, atol=0)
    # the unsolved rows keep their old path up to its end (their ends are valid), then move
    # at most one velocity step per step to a configuration within 1 mm of the goals
    torch.testing.assert_close(out[:3, 3:], path[:, 3:], rtol=0, atol=0)
    assert info["from_end"] == 3
    motion = (out[1:, 3:] - out[:-1, 3:]).abs()
    assert (motion <= _step(model64) + 1e-12).all()
    states = evaluate_path(model64, out, g, iterations)
    assert not (states.collided | states.unstable).any()
    err = (model64(out[-1]).hands - g).norm(dim=-1).amax(-1)
    assert (err < 1e-3).all()
    assert (iterations[3:] > 2).all() and (iterations[:3] == 2).all()
    torch.testing.assert_close(out[iterations, torch.arange(6)], out[-1])


def test_an_invalid_end_is_replanned_from_the_start(model64, pool):
    q0, g, q_goal = _pairs(model64, n=2)
    bad = q0.clone()
    bad[:, 0] += 10.0  # far outside the joint limits: not a valid configuration to leave from
    path = torch.stack([q0, bad])
    out, iterations, info = with_fallback(path, torch.ones(2, dtype=torch.long), q0, g,
                                          model64, pool)
    assert info["rows"] == 2 and info["from_end"] == 0
    assert info["from_start"] == info["replaced"] >= 1
    for row in range(2):
        if iterations[row] != 1:  # re-planned: the bad end is gone from the path
            torch.testing.assert_close(out[0, row], q0[row])
            assert not (out[:, row] == bad[row]).all(-1).any()


def test_a_via_point_connects_what_no_straight_segment_does(model64, pool):
    """Pool postures as origins and goal configurations whose straight segment crosses an
    obstacle: the two-leg path found is valid at every point, moves at most one velocity
    step per step, and goes from the origin to one of the row's goal configurations."""
    gen = torch.Generator().manual_seed(4)
    a = pool.q[torch.randint(0, 4096, (200,), generator=gen)]
    b = pool.q[torch.randint(0, 4096, (200,), generator=gen)]
    step = _step(model64)
    blocked = ~segments_valid(model64, a, b, segment_steps(a, b, step), MIN_MARGIN, EPS)
    a, b = a[blocked][:6], b[blocked][:6]
    goal_ok = torch.ones(6, 1, dtype=torch.bool)
    goal_ok[5] = False  # a row with no goal configuration gets nothing
    via_pool = 128
    seg = connect_via(model64, a, torch.ones(6, dtype=torch.bool), a, b[:, None], goal_ok, pool,
                      MIN_MARGIN, EPS, via_pool=via_pool, keep=via_pool)
    assert seg.found.sum() >= 2 and not seg.found[5] and seg.from_end.all()
    # the fewest steps over every via point of the row whose two legs pass the point-by-point
    # check (none where no via point serves)
    for row in range(5):
        vias = pool.q[((pool.q - a[row]) / step).abs().amax(1).argsort()[:via_pool]]
        best = None
        for via in vias:
            legs = [(a[row], via), (via, b[row])]
            n = [int(segment_steps(x[None], y[None], step)) for x, y in legs]
            if all(_valid_point_by_point(model64, x, y, k) for (x, y), k in zip(legs, n)):
                best = sum(n) if best is None else min(best, sum(n))
        assert (best is not None) == bool(seg.found[row])
        if best is not None:
            assert int(seg.steps[row]) == best
    for row in seg.found.nonzero().squeeze(1).tolist():
        path = torch.cat([a[row][None], seg.points(row)])
        assert path.shape[0] == int(seg.steps[row]) + 1
        torch.testing.assert_close(path[-1], b[row], rtol=0, atol=1e-12)
        assert ((path[1:] - path[:-1]).abs() <= step + 1e-12).all()
        assert model64(path).valid(MIN_MARGIN, EPS).all()
        # the via point is a pool posture, and the legs are the module's straight segments
        via = seg.waypoints[row, 1]
        assert (pool.q == via).all(1).any()
        first = segment_points(a[row][None], via[None], seg.leg_steps[row, :1])[0]
        torch.testing.assert_close(path[1:first.shape[0] + 1], first, rtol=0, atol=0)


def test_rows_with_no_goal_configuration_keep_their_paths(model64, pool):
    q0, g, _ = _pairs(model64, n=2)
    far = g + torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64)  # out of reach
    path = torch.stack([q0, q0])
    out, iterations, info = with_fallback(path, torch.ones(2, dtype=torch.long), q0, far,
                                          model64, pool, neighbours=(2,))
    assert info["rows"] == 2 and info["replaced"] == 0 and info["goal_configs"] == 0
    assert out is path and iterations.tolist() == [1, 1]


def test_a_pool_smaller_than_the_last_stage_is_used_whole(model64):
    """Stages up to rank 128 over a pool of 20 postures: the second stage takes ranks 9-20,
    the third has none left."""
    q0, g, _ = _pairs(model64, n=2)
    tiny = ConfigurationPool(model64, size=20, seed=2)
    far = g + torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64)  # no goal configuration
    path = torch.stack([q0, q0])
    out, iterations, info = with_fallback(path, torch.ones(2, dtype=torch.long), q0, far,
                                          model64, tiny)
    assert info["rows"] == 2 and info["replaced"] == 0 and len(info["per_stage"]) == 2


def test_nothing_to_do_returns_the_path_unchanged(model64, pool):
    q0, g, q_goal = _pairs(model64, n=3)
    path = torch.stack([q0, q_goal])
    out, iterations, info = with_fallback(path, torch.ones(3, dtype=torch.long), q0, g, model64,
                                          pool)
    assert info["rows"] == 0 and out is path


@pytest.mark.parametrize("neighbours", [(0,), (4, 4), (8, 4)])
def test_bad_neighbour_stages_are_refused(model64, pool, neighbours):
    q0, g, _ = _pairs(model64, n=1)
    with pytest.raises(ValueError, match="neighbours"):
        with_fallback(q0[None], torch.zeros(1, dtype=torch.long), q0, g, model64, pool,
                      neighbours=neighbours)


def test_the_fallback_works_for_a_17_joint_robot():
    """The G1 (17 controlled joints): unsolved rows (paths that never left their starts) get
    checked segments to goal configurations, every point valid."""
    from kin_train.model import KinematicModel

    g1 = KinematicModel("unitree_g1", dtype=torch.float64)
    q0, goals, _ = _pairs(g1, n=4, seed=5)
    small = ConfigurationPool(g1, size=2048, seed=1)
    path = q0[None].clone()
    out, iterations, info = with_fallback(path, torch.zeros(4, dtype=torch.long), q0, goals, g1,
                                          small)
    assert out.shape[2] == 17 and info["rows"] == 4 and info["replaced"] >= 1
    states = evaluate_path(g1, out, goals, iterations)
    assert not states.violation.any()
