"""The classical fallback: only unsolved rows are re-planned, and only a closer end replaces."""

from __future__ import annotations

from dataclasses import replace

import torch

from kin_train.baselines.constrained import solve_constrained
from kin_train.fallback import FALLBACK_CONFIG, with_fallback
from kin_train.goals import generate_goal_set
from kin_train.metrics import evaluate_path


def _pairs(model, n=6):
    pairs = generate_goal_set(n=n, seed=11, model=model)
    return (torch.as_tensor(pairs["q_start"], dtype=torch.float64),
            torch.as_tensor(pairs["goals"], dtype=torch.float64),
            torch.as_tensor(pairs["q_goal"], dtype=torch.float64))


def test_unsolved_rows_get_the_constrained_path(model64):
    q0, g, q_goal = _pairs(model64)
    # a "solver" that solved rows 0-2 exactly (it ended at their goal configurations, in 3
    # steps) and left rows 3-5 at their starts
    solved = torch.arange(6) < 3
    path = torch.stack([q0, q0, torch.where(solved[:, None], q_goal, q0)])
    its = torch.full((6,), 2)
    out, iterations, info = with_fallback(path, its, q0, g, model64)
    assert info["rows"] == 3 and info["replaced"] >= 1
    ref = solve_constrained(q0[3:], g[3:], model64, FALLBACK_CONFIG)
    n = ref.q_path.shape[0]
    torch.testing.assert_close(out[:3, :3], path[:, :3])  # solved rows untouched ...
    torch.testing.assert_close(out[-1, :3], q_goal[:3])  # ... and held at their end
    err_before = (model64(q0[3:]).hands - g[3:]).norm(dim=-1).amax(-1)
    err_ref = (model64(ref.q_final).hands - g[3:]).norm(dim=-1).amax(-1)
    for k in range(3):
        row = 3 + k
        if err_ref[k] < err_before[k]:
            torch.testing.assert_close(out[:n, row], ref.q_path[:, k])
            assert iterations[row] == ref.iterations[k]
        else:
            torch.testing.assert_close(out[-1, row], q0[row])
    states = evaluate_path(model64, out, g, iterations)
    assert not (states.collided | states.unstable).any()


def test_a_worse_fallback_keeps_the_original_path(model64):
    q0, g, q_goal = _pairs(model64, n=2)
    # both rows end close to (not at) their goal: the fallback with no iterations ends at the
    # start, further away, so nothing is replaced
    near = q0 + 0.9 * (q_goal - q0)
    path = torch.stack([q0, near])
    out, iterations, info = with_fallback(path, torch.ones(2, dtype=torch.long), q0, g, model64,
                                          config=replace(FALLBACK_CONFIG, max_iters=0))
    assert info["rows"] == 2 and info["replaced"] == 0
    torch.testing.assert_close(out, path, rtol=0, atol=0)
    assert iterations.tolist() == [1, 1]


def test_nothing_to_do_returns_the_path_unchanged(model64):
    q0, g, q_goal = _pairs(model64, n=3)
    path = torch.stack([q0, q_goal])
    out, iterations, info = with_fallback(path, torch.ones(3, dtype=torch.long), q0, g, model64)
    assert info["rows"] == 0 and out is path
