"""Faults and bad inputs end in one clear line, never run code from a file, never report a
broken path as clean and lose nothing (docs/reliability.md lists the trials)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
import torch

from kin_train.policy import CheckpointError, default_policy_path, load_policy

REPO = Path(__file__).resolve().parents[2]


class _Payload:
    """Unpickling this calls os.system, which creates the marker file."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _plant(path: Path, marker: Path, nested: bool = False) -> Path:
    payload = {"format": "humanoid-multi-ik/policy/v1", "actor_spec": _Payload(marker)}
    torch.save({"policy": payload} if nested else payload, path)
    return path


def _shipped_payload() -> dict:
    return torch.load(default_policy_path(), map_location="cpu", weights_only=True)


def test_shipped_policy_loads_with_weights_only():
    payload = _shipped_payload()
    assert isinstance(payload["actor_state"], dict)
    policy = load_policy(default_policy_path())
    for k, v in policy.actor.state_dict().items():
        assert torch.equal(v, payload["actor_state"][k]), k


@pytest.mark.parametrize("nested", [False, True])  # a policy file, a training checkpoint
def test_a_planted_payload_never_runs(tmp_path, nested):
    marker = tmp_path / "ran"
    path = _plant(tmp_path / "evil.pt", marker, nested)
    with pytest.raises(CheckpointError, match=r"refused: loading it would call `posix.system`"):
        load_policy(path)
    assert not marker.exists()


def test_evaluate_and_resume_refuse_a_planted_payload(tmp_path, capsys):
    from kin_train import evaluate, train
    from kin_train.config import make_config, to_dict

    marker = tmp_path / "ran"
    evil = _plant(tmp_path / "evil.pt", marker)
    goals = tmp_path / "g.npz"
    assert _goals_cli(goals, 3) == 0
    code = evaluate.main(["--goals", str(goals), "--out", str(tmp_path / "ev"),
                          "--checkpoint", str(evil), "--no-compile"])
    err = capsys.readouterr().err
    assert code == 2 and "refused" in err and len(err.strip().splitlines()) == 1
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps(to_dict(make_config("paper"))))
    _plant(run / "checkpoint.pt", marker, nested=True)
    code = train.main(["--resume", str(run), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "refused" in err and len(err.strip().splitlines()) == 1
    assert not marker.exists()
    assert not (tmp_path / "ev.npz").exists()


def _goals_cli(path: Path, n: int) -> int:
    from kin_train import goals

    return goals.main(["--n", str(n), "--seed", "3", "--out", str(path)])


def test_policy_without_actor_spec_is_one_line(tmp_path):
    payload = _shipped_payload()
    del payload["actor_spec"]
    torch.save(payload, tmp_path / "p.pt")
    with pytest.raises(CheckpointError, match="has no actor_spec"):
        load_policy(tmp_path / "p.pt")


def test_weights_that_do_not_fit_name_the_first_key_and_shapes(tmp_path):
    payload = _shipped_payload()
    key = next(k for k, v in payload["actor_state"].items() if v.ndim == 2)
    shape = tuple(payload["actor_state"][key].shape)
    payload["actor_state"][key] = torch.zeros(shape[0] + 1, shape[1])
    torch.save(payload, tmp_path / "p.pt")
    with pytest.raises(CheckpointError) as info:
        load_policy(tmp_path / "p.pt")
    text = str(info.value)
    assert f"actor_state.{key} is ({shape[0] + 1}, {shape[1]}) in the file, {shape} here" in text
    assert len(text) < 400 and "\n" not in text


# --- training: counted schedule, resume, disk and permission errors -------------------------
_TINY_APG = ["--preset", "default", "--env.num_envs", "8", "--env.pool_size", "256",
             "--apg.horizon", "2", "--apg.compile", "false", "--apg.hidden", "16",
             "--validate_every", "0", "--quiet"]
_TINY_DDPG = ["--preset", "paper", "--env.num_envs", "4", "--env.episode_length", "10",
              "--env.pool_size", "512", "--ddpg.actor_hidden", "32", "16",
              "--ddpg.critic_hidden", "32", "16", "--ddpg.warmup_steps", "64", "--quiet"]


def _tiny_apg_config(**top):
    from kin_train.config import make_config

    return make_config("default", {"env": {"num_envs": 8, "pool_size": 256},
                                   "apg": {"horizon": 2, "compile": False, "hidden": (16,)},
                                   "validate_every": 0, **top})


def _trainer_state(run: Path) -> dict:
    return torch.load(run / "checkpoint.pt", weights_only=True)["trainer"]


def _assert_same_state(a, b, where=""):
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _assert_same_state(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same_state(x, y, f"{where}[{i}]")
    else:
        assert a == b, where


def test_a_resumed_run_under_a_time_budget_continues_bitwise(tmp_path, monkeypatch):
    """The default preset's kind of run (a 1500-s budget and max_updates): one run straight
    through, one interrupted after its checkpoint at update 3 and resumed. Their final states
    (actor, weight average, Adam, RNGs, envs) are bitwise equal: the learning rate follows the
    updates, not the clock."""
    from kin_train import train as train_mod

    cfg = _tiny_apg_config(max_updates=6, checkpoint_every=3, time_budget_s=1500.0)
    train_mod.train(cfg, tmp_path / "a", quiet=True)

    real_make = train_mod.make_trainer

    def interrupted(cfg):
        trainer = real_make(cfg)
        iterate = trainer.iterate

        def step():
            if trainer.updates == 4:  # the checkpoint holds update 3
                raise KeyboardInterrupt
            return iterate()

        trainer.iterate = step
        return trainer

    monkeypatch.setattr(train_mod, "make_trainer", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train_mod.train(cfg, tmp_path / "b", quiet=True)
    monkeypatch.setattr(train_mod, "make_trainer", real_make)
    assert _trainer_state(tmp_path / "b")["updates"] == 3
    train_mod.train(cfg, tmp_path / "b", resume=True, quiet=True)
    a, b = _trainer_state(tmp_path / "a"), _trainer_state(tmp_path / "b")
    assert a["updates"] == b["updates"] == 6
    _assert_same_state(a, b)


def test_a_decaying_schedule_without_a_counted_horizon_is_refused(tmp_path, capsys):
    from kin_train import train as train_mod

    code = train_mod.main([*_TINY_APG, "--max_updates", "0", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 2 and "--max_updates" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


def test_resume_with_other_network_settings_names_the_first_mismatch(tmp_path, capsys):
    from kin_train import train as train_mod

    run = tmp_path / "run"
    assert train_mod.main([*_TINY_DDPG, "--max_episodes", "4", "--run-dir", str(run)]) == 0
    capsys.readouterr()
    code = train_mod.main(["--resume", str(run), "--ddpg.actor_hidden", "64", "16", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and len(err) < 400, err
    assert "is (32, 30) in the file, (64, 30) here" in err
    code = train_mod.main(["--resume", str(run), "--preset", "default", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "--preset does not go with --resume" in err


def test_a_full_disk_during_training_keeps_the_last_checkpoint(tmp_path, monkeypatch, capsys):
    """The second checkpoint write fails with ENOSPC: one line, exit 2, the first checkpoint
    (update 2) intact and no temporary left."""
    import errno

    from kin_train import outputs
    from kin_train import train as train_mod

    real_write = outputs._write_temporary
    writes = []

    def full(path, data):
        if path.name == "checkpoint.pt":
            writes.append(path)
            if len(writes) >= 2:
                raise OSError(errno.ENOSPC, "No space left on device")
        return real_write(path, data)

    monkeypatch.setattr(outputs, "_write_temporary", full)
    run = tmp_path / "run"
    code = train_mod.main([*_TINY_APG, "--max_updates", "6", "--checkpoint_every", "2",
                           "--run-dir", str(run)])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert "no space left" in err and "checkpoint.pt is intact" in err
    assert _trainer_state(run)["updates"] == 2
    assert not list(run.glob(".*.tmp"))


def test_a_file_size_limit_during_training_keeps_the_last_checkpoint(tmp_path):
    """In a real process under RLIMIT_FSIZE: a resumed run whose next checkpoint (its replay
    buffer has grown) no longer fits the limit ends in one line, exit 2; the checkpoint it
    resumed from is unchanged."""
    import resource
    import subprocess
    import sys

    from kin_train import train as train_mod

    run = tmp_path / "run"
    assert train_mod.main([*_TINY_DDPG, "--max_episodes", "12", "--run-dir", str(run)]) == 0
    before = (run / "checkpoint.pt").read_bytes()
    limit = len(before) + 4096

    def limited():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    res = subprocess.run([sys.executable, "-m", "kin_train.train", "--resume", str(run),
                          "--max_episodes", "60", "--quiet"], cwd=REPO, capture_output=True,
                         text=True, timeout=300, preexec_fn=limited)
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "Traceback" not in res.stderr
    assert "file too large" in res.stderr and "is intact" in res.stderr
    assert (run / "checkpoint.pt").read_bytes() == before
    assert not list(run.glob(".*.tmp"))


def test_stale_temporaries_of_a_killed_write_are_removed_at_start(tmp_path, capsys):
    from kin_train.outputs import prepare_output, temporary_file

    run = tmp_path / "run"
    run.mkdir()
    old = run / ".checkpoint.pt.k3v9_x2q.tmp"  # a writer without the pid in the name
    old.write_bytes(b"partial")
    dead = run / ".checkpoint.pt.999999999.ab12cd34.tmp"  # a process that no longer runs
    dead.write_bytes(b"partial")
    fd, live = temporary_file(run / "policy.pt")  # this process: a write in progress
    os.close(fd)
    keep = run / "notes.tmp"
    keep.write_text("not a temporary of ours")
    prepare_output(run, "--run-dir")
    assert not old.exists() and not dead.exists()
    assert Path(live).exists() and keep.exists()
    assert "removed 2 stale temporary" in capsys.readouterr().err


def test_an_unwritable_run_dir_ends_before_training(tmp_path, capsys):
    from kin_train import train as train_mod

    blocker = tmp_path / "file"
    blocker.write_text("")
    code = train_mod.main([*_TINY_APG, "--max_updates", "2", "--run-dir", str(blocker / "run")])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--run-dir" in err, err


def test_ctrl_c_in_training_is_one_line_and_130(tmp_path, monkeypatch, capsys):
    from kin_train import train as train_mod

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(train_mod, "make_trainer", interrupted)
    code = train_mod.main([*_TINY_APG, "--max_updates", "2", "--run-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err
    assert code == 130 and err.strip() == "interrupted"
