"""Refinement: reaches 1 mm from near-goal configurations, keeps the path valid, batched
equals row by row, and leaves invalid starts alone."""

from __future__ import annotations

import torch

from kin_train.deploy.refine import perturbed_valid, refine
from kin_train.metrics import evaluate_path
from kin_train.sampling import sample_valid, uniform_configurations


def _near_goal(model, n, seed, sigma=0.03):
    g = torch.Generator().manual_seed(seed)
    q_goal, goals, _ = sample_valid(model, n, g, 0.01)
    start = perturbed_valid(q_goal, sigma, model, g, 0.01)
    return start, goals


def test_refine_reaches_1mm_with_a_clean_path(model64):
    start, goals = _near_goal(model64, 100, 31)
    before = (model64(start).hands - goals).norm(dim=-1).amax(-1)
    assert before.median() > 0.005  # the starts are genuinely off the goals
    q, info = refine(start, goals, model64, record_path=True)
    err = (model64(q).hands - goals).norm(dim=-1).amax(-1)
    assert (err < 1e-3).double().mean() >= 0.99
    torch.testing.assert_close(info["error_after"], err)
    states = evaluate_path(model64, info["path"], goals, info["iterations"])
    assert not states.violation.any()
    assert not info["invalid_start"].any()
    sq = (states.dist**2).sum(-1)
    assert (sq[1:] <= sq[:-1]).all()  # never moves away from the goals


def test_refine_batched_equals_row_by_row(model64):
    start, goals = _near_goal(model64, 6, 32, sigma=0.05)
    q_batch, info = refine(start, goals, model64)
    for i in range(6):
        q_row, info_row = refine(start[i:i + 1], goals[i:i + 1], model64)
        torch.testing.assert_close(q_row[0], q_batch[i], atol=1e-9, rtol=0)
        assert int(info_row["iterations"][0]) == int(info["iterations"][i])


def test_refine_keeps_dtype_and_leaves_invalid_or_solved_rows(model32, model64):
    q = uniform_configurations(model64, 500, torch.Generator().manual_seed(33))
    s = model64(q)
    colliding = q[s.collided][:1]
    start, goals = _near_goal(model64, 2, 34)
    solved = start[:1]
    rows = torch.cat([colliding, solved, start[1:]])
    targets = torch.cat([goals[:1], model64(solved).hands, goals[1:]])
    q_out, info = refine(rows.float(), targets.float(), model32)
    assert q_out.dtype == torch.float32
    assert info["invalid_start"].tolist() == [True, False, False]
    assert torch.equal(q_out[:2], rows.float()[:2])  # invalid start and an already solved row
    assert info["iterations"][:2].tolist() == [0, 0]
    assert info["error_after"][2] < 1e-3
