"""The transfer test never reports a non-finite path as clean, writes strict JSON, and checks
its output location before any episode runs (docs/reliability.md)."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch


def _strict_json(path: Path) -> dict:
    def refuse(token):
        raise ValueError(f"non-standard JSON token {token}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_kinematic_records_count_non_finite_steps_as_violations():
    from dyn_test.metrics import kinematic_records

    T1, n = 4, 2
    dist = torch.full((T1, n, 2), 0.001)
    margin = torch.full((T1, n), 0.05)
    q = torch.zeros(T1, n, 13)
    q[2:, 1] = float("nan")  # pair 1 goes non-finite at step 2
    dist[2:, 1] = float("nan")
    margin[2:, 1] = float("nan")
    traj = SimpleNamespace(dist=dist, margin=margin, q=q, unstable=margin < 0.01,
                           collided=torch.zeros(T1, n, dtype=torch.bool))
    ok, bad = kinematic_records(traj, 0.01)
    assert ok["success"] and not ok["unstable_any"] and not ok["non_finite"]
    assert not bad["success"] and bad["unstable_any"] and bad["collided_any"]
    assert bad["non_finite"] and bad["final_error_mm"] == [None, None]
    assert bad["min_zmp_margin_m"] is None


@pytest.fixture(scope="module")
def pairs(tmp_path_factory) -> Path:
    from kin_train import goals

    path = tmp_path_factory.mktemp("goals") / "g.npz"
    assert goals.main(["--n", "2", "--seed", "5", "--out", str(path)]) == 0
    return path


def test_transfer_with_nan_weights_fails_every_pair_and_writes_strict_json(tmp_path, pairs):
    from dyn_test import transfer
    from kin_train.api import default_policy_path

    payload = torch.load(default_policy_path(), weights_only=True)
    key = next(iter(payload["actor_state"]))
    payload["actor_state"][key] = torch.full_like(payload["actor_state"][key], float("nan"))
    torch.save(payload, tmp_path / "nan.pt")
    out = tmp_path / "t"
    assert transfer.main(["--goals", str(pairs), "--out", str(out), "--checkpoint",
                          str(tmp_path / "nan.pt"), "--steps", "3", "--snapshots", "0",
                          "--no-governor", "--quiet"]) == 0
    summary = _strict_json(out.with_suffix(".json"))
    assert summary["kinematic_success_rate"] == 0.0 and summary["dynamic_success_rate"] == 0.0
    assert summary["kinematic"]["unstable_fraction"] == 1.0
    assert summary["kinematic"]["self_collision_fraction"] == 1.0
    assert all(p["kinematic"]["non_finite"] for p in summary["per_pair"])
    assert summary["dynamic"]["diverged_fraction"] == 1.0
    with np.load(out.with_suffix(".npz")) as f:
        assert not f["success"].any()


def test_transfer_out_that_cannot_be_written_ends_before_any_episode(tmp_path, pairs,
                                                                    monkeypatch, capsys):
    from dyn_test import episode, transfer

    def no_episode(*a, **k):
        raise AssertionError("an episode ran before the output was checked")

    monkeypatch.setattr(episode, "run_episode", no_episode)
    blocker = tmp_path / "file"
    blocker.write_text("")
    code = transfer.main(["--goals", str(pairs), "--out", str(blocker / "t"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--out" in err, err
