"""DDPG / APG trainers: the paper's networks, updates, targets, checkpoints and the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import robot
from kin_train.config import from_dict, make_config, to_dict
from kin_train.model import KinematicModel
from kin_train.networks import ActorSpec, CReLU, PaperActor, PaperCritic
from kin_train.policy import CheckpointError, load_policy, policy_from_payload
from tests.poses import COLLIDE, poppy_hip_pairs

R27 = robot.load_robot("humanoid27")

REPO = Path(__file__).resolve().parents[2]


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_paper_network_parameter_counts():
    # actor: 30 -> 700 (BN) -> CReLU 1400 -> 400 (BN) -> CReLU 800 -> 13
    actor = 30 * 700 + 700 + 2 * 700 + 1400 * 400 + 400 + 2 * 400 + 800 * 13 + 13
    # critic: 43 -> 700 (BN) -> CReLU 1400 -> 400 -> CReLU 800 -> 1
    critic = 43 * 700 + 700 + 2 * 700 + 1400 * 400 + 400 + 800 * 1 + 1
    assert _count(PaperActor(ActorSpec(), 13)) == actor
    assert _count(PaperCritic(13)) == critic


def test_crelu_doubles_width_and_keeps_information():
    x = torch.randn(5, 7)
    y = CReLU()(x)
    assert y.shape == (5, 14)
    torch.testing.assert_close(y[:, :7] - y[:, 7:], x)


def test_paper_modes():
    actor = PaperActor(ActorSpec(), 13).eval()
    obs = torch.randn(8, 30)
    torch.testing.assert_close(actor(obs), actor(obs))  # eval: no dropout, BN running stats
    actor.train()
    assert not torch.equal(actor(obs), actor(obs))  # train: dropout active


def _small_ddpg(**ddpg):
    base = {"actor_target_every": 10, "critic_target_every": 11, "warmup_steps": 64,
            "actor_hidden": (64, 32), "critic_hidden": (64, 32)}
    base.update(ddpg)
    return make_config("paper", {"env": {"num_envs": 4, "pool_size": 512}, "ddpg": base})


def test_paper_preset_values():
    cfg = make_config("paper")
    d = cfg.ddpg
    assert (d.optimizer, d.actor_lr, d.critic_lr, d.buffer_size, d.batch_size) == \
        ("rmsprop_tf", 1e-4, 1e-4, 50_000, 64)
    assert (d.actor_target_every, d.critic_target_every, d.tau) == (1000, 1100, 0.0)
    assert cfg.max_episodes == 10_000 and cfg.env.episode_length == 150
    assert d.critic_l2 == 0.01 and d.actor == d.critic == "paper"


def test_default_preset_is_the_dataclass_defaults_and_fits_its_shipped_policy():
    """The `default` preset is the dataclass defaults with 1024 desynchronised environments
    (so `--help` shows its values), and the shipped policy was trained with its configuration
    (the retired settings of then at the values this code implements)."""
    from kin_train.config import TrainConfig
    from kin_train.networks import ActorSpec
    from kin_train.policy import shipped_policy

    default = to_dict(make_config("default"))
    plain = to_dict(TrainConfig())
    assert {k: v for k, v in default.items() if k != "env"} == \
        {k: v for k, v in plain.items() if k != "env"}
    assert (default["env"]["num_envs"], default["env"]["desync_start"]) == (1024, True)
    sidecar = json.loads(shipped_policy("humanoid27").with_suffix(".json").read_text())
    shipped = to_dict(from_dict(sidecar["config"]))  # fields added since take their defaults
    retired = {"apg": {"dls_residual": False, "dls_gate_null": False, "dls_gate_clip": 1.0,
                       "zmp_outer_fraction": 1.0, "collision_outer_fraction": 1.0,
                       "dynamic_outer_fraction": None, "hinge_inner": 0.005,
                       "dynamic_dip_gain": 0.0, "w_limit": 0.0, "limit_buffer": 0.1,
                       "repel_in_training": False, "teacher_dls_steps": 0, "w_hint": 0.0},
               "env": {"retry_failed": 0.0}}
    for part, values in retired.items():
        for key, value in values.items():
            assert sidecar["config"][part].get(key, value) == value, key
    shipped["max_updates"] = default["max_updates"]  # the shipped run followed its budget
    # DDPG's first update waits for batch + 1 transitions (Algorithm 1) since; APG ignores it
    assert (shipped["ddpg"]["warmup_steps"], default["ddpg"]["warmup_steps"]) == (64, 65)
    shipped["ddpg"]["warmup_steps"] = default["ddpg"]["warmup_steps"]
    # kappa (Eq. 8) only scales the env's logged return under APG: 10 then, derived since
    assert (shipped["env"]["kappa"], default["env"]["kappa"]) == (10.0, None)
    shipped["env"]["kappa"] = None
    assert shipped == default
    spec = load_policy(shipped_policy("humanoid27")).spec
    assert spec.dls_gate and spec.dls_limits and spec.dls_gate_gain == 0.5
    assert spec.collision_repel == 0.01
    with pytest.raises(ValueError, match="dls_residual"):
        ActorSpec.from_dict({**spec.to_dict(), "dls_residual": True})


def test_update_changes_actor_and_critic_and_targets_copy_on_schedule():
    from kin_train.ddpg import DDPGTrainer

    tr = DDPGTrainer(_small_ddpg())
    while tr.buffer.size < 64:
        tr.iterate()
    actor0 = [p.clone() for p in tr.actor.parameters()]
    critic0 = [p.clone() for p in tr.critics.parameters()]
    target0 = [p.clone() for p in tr.actor_target.parameters()]
    tr.update()
    assert any(not torch.equal(a, b) for a, b in zip(actor0, tr.actor.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(critic0, tr.critics.parameters()))
    copies_a, copies_c = [], []
    for _ in range(30):
        before_a = [p.clone() for p in tr.actor_target.parameters()]
        before_c = [p.clone() for p in tr.critic_targets.parameters()]
        tr.update()
        if any(not torch.equal(a, b) for a, b in zip(before_a, tr.actor_target.parameters())):
            copies_a.append(tr.updates)
            for p, q in zip(tr.actor.parameters(), tr.actor_target.parameters()):
                torch.testing.assert_close(p, q, rtol=0, atol=0)
        if any(not torch.equal(a, b) for a, b in zip(before_c, tr.critic_targets.parameters())):
            copies_c.append(tr.updates)
    assert copies_a == [10, 20, 30] and copies_c == [11, 22]
    assert all(torch.equal(a, b) for a, b in zip(target0, target0))


def test_td3_switches_run():
    from kin_train.ddpg import DDPGTrainer

    cfg = make_config("td3", {"env": {"num_envs": 8, "pool_size": 512},
                              "ddpg": {"warmup_steps": 64, "batch_size": 64, "buffer_size": 4096}})
    tr = DDPGTrainer(cfg)
    for _ in range(20):
        _, stats = tr.iterate()
    assert len(tr.critics) == 2 and "critic_loss" in stats


def test_her_relabels_with_future_hands():
    from kin_train.replay import ReplayBuffer

    buf = ReplayBuffer(64, 2, 30, 13)
    for t in range(10):
        obs = torch.zeros(2, 30)
        nxt = torch.zeros(2, 30)
        nxt[:, 13:19] = t  # hands at step t
        buf.add(obs, torch.zeros(2, 13), torch.zeros(2), nxt, torch.zeros(2, dtype=torch.bool),
                torch.tensor([0, 1]))
    o, _, r, n, _ = buf.sample(256, torch.Generator().manual_seed(0), her_ratio=1.0,
                               her_horizon=3, kappa=400.0)
    # relabelled goals are hands from the same env 0..2 steps later
    goal_step = n[:, 19]
    hand_step = n[:, 13]
    assert ((goal_step - hand_step >= 0) & (goal_step - hand_step <= 2)).all()
    zero = goal_step == hand_step
    assert (r[zero] > 0).all()  # both hands at the goal: the success reward


def test_checkpoint_round_trip_same_actions_and_same_continuation(tmp_path):
    from kin_train.ddpg import DDPGTrainer
    from kin_train.policy import atomic_torch_save, safe_torch_load

    cfg = _small_ddpg()
    tr = DDPGTrainer(cfg)
    for _ in range(30):
        tr.iterate()
    atomic_torch_save(tr.state_dict(), tmp_path / "ck.pt")
    a_next = [tr.iterate()[1] for _ in range(5)]
    params_a = [p.clone() for p in tr.actor.parameters()]

    tr2 = DDPGTrainer(cfg)
    tr2.load_state_dict(safe_torch_load(tmp_path / "ck.pt"))
    b_next = [tr2.iterate()[1] for _ in range(5)]
    assert a_next == b_next
    for p, q in zip(params_a, tr2.actor.parameters()):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    obs = torch.randn(6, 30)
    torch.testing.assert_close(tr.act(obs, explore=False), tr2.act(obs, explore=False))


@pytest.mark.parametrize("w_dynamic", [100.0, 0.0])  # with and without the momentum hinge
def test_apg_update_and_round_trip(tmp_path, w_dynamic):
    from kin_train.apg import APGTrainer
    from kin_train.policy import atomic_torch_save, safe_torch_load

    cfg = make_config("default", {"env": {"num_envs": 16, "pool_size": 512},
                                  "apg": {"horizon": 4, "compile": False, "hidden": (32, 32),
                                          "w_dynamic": w_dynamic}})
    tr = APGTrainer(cfg)
    before = [p.clone() for p in tr.actor.parameters()]
    _, stats = tr.iterate()
    assert any(not torch.equal(a, b) for a, b in zip(before, tr.actor.parameters()))
    assert stats["loss"] > 0 and stats["reach"] > 0
    atomic_torch_save(tr.state_dict(), tmp_path / "ck.pt")
    s1 = [tr.iterate()[1]["loss"] for _ in range(3)]
    tr2 = APGTrainer(cfg)
    tr2.load_state_dict(safe_torch_load(tmp_path / "ck.pt"))
    assert s1 == [tr2.iterate()[1]["loss"] for _ in range(3)]
    for p, q in zip(tr.ema.parameters(), tr2.ema.parameters()):  # the weight average resumes
        torch.testing.assert_close(p, q, rtol=0, atol=0)


def test_apg_repulsion_acts_only_once_loaded(tmp_path):
    """In training the rollouts and the average see the network alone, exactly as without the
    repulsion; the policy file rebuilds the actor with it on."""
    from kin_train.policy import atomic_torch_save, policy_from_payload

    tr = _one_step_apg(collision_repel=0.01)
    plain = _one_step_apg(collision_repel=0.0)
    assert tr.actor.repel is not None and plain.actor.repel is None
    assert not tr.actor.repel_enabled and not tr.ema.repel_enabled
    obs = tr.env.obs.clone()
    obs[:, :13] = torch.as_tensor(COLLIDE, dtype=obs.dtype)  # a forearm in the torso
    with torch.no_grad():
        trained = tr.actor(obs)
        network = tr.actor._policy_action(obs)
    # the same seed builds the same network: without the switch the trainers take one step
    assert torch.equal(network, plain.actor(obs))
    assert torch.equal(trained, network)
    assert tr.iterate()[1] == plain.iterate()[1]
    atomic_torch_save(tr.policy(), tmp_path / "p.pt")
    loaded = policy_from_payload(torch.load(tmp_path / "p.pt", weights_only=False))
    assert loaded.spec.collision_repel == 0.01 and loaded.actor.repel_enabled
    expected = tr.actor.repel(obs[:, :13], tr.actor._policy_action(obs))
    torch.testing.assert_close(loaded(obs), expected.detach())


def _one_step_apg(**apg):
    """A small APG trainer (8 envs, one-step horizon, no dynamic hinge, no segment teacher) with
    the `apg` settings given: two of them with the same seed take the same first step."""
    from kin_train.apg import APGTrainer

    base = {"horizon": 1, "compile": False, "hidden": (16,), "w_dynamic": 0.0, "w_teacher": 0.0}
    cfg = make_config("default", {"env": {"num_envs": 8, "pool_size": 256, "desync_start": False},
                                  "apg": {**base, **apg}})
    return APGTrainer(cfg)


def test_apg_collision_hinge_asks_a_close_standing_pair_for_half_its_clearance():
    """The hinge's clearance is collision_buffer for every pair of humanoid27 (none stands
    within twice it), and half the standing clearance for Poppy's hip-abdomen pairs, so that
    the standing pose pays no collision hinge; the collision term at standing is zero."""
    from kin_train.apg import APGTrainer

    tr = _one_step_apg()
    assert torch.all(tr.collision_buffer == tr.cfg.apg.collision_buffer)
    cfg = make_config("default", {"robot": "poppy_humanoid",
                                  "env": {"num_envs": 8, "pool_size": 256, "desync_start": False},
                                  "apg": {"horizon": 1, "compile": False, "hidden": (16,),
                                          "w_dynamic": 0.0, "w_teacher": 0.0}})
    poppy = APGTrainer(cfg)
    m = poppy.model
    depth = m(m.standing[None]).pair_depth[0]
    close = poppy_hip_pairs(m.pairs)
    torch.testing.assert_close(poppy.collision_buffer[close], -0.5 * depth[close])
    others = torch.ones(len(m.pairs), dtype=torch.bool)
    others[close] = False
    assert torch.all(poppy.collision_buffer[others] == cfg.apg.collision_buffer)
    assert float(torch.relu(poppy.collision_buffer + depth).sum()) == 0.0
    assert float(torch.relu(cfg.apg.collision_buffer + depth).sum()) > 0.005  # as it was


def test_apg_precision_term_adds_its_formula():
    """With w_log_reach the reach term grows by exactly w * mean_i log(1 + d_i / scale) at the
    same first step (same seed: same envs, same initial actor, same action)."""
    plain, precise = _one_step_apg(w_log_reach=0.0), _one_step_apg(w_log_reach=0.5)
    r0, r1 = plain.iterate()[1]["reach"], precise.iterate()[1]["reach"]
    dist = (precise.env.state.hands - precise.env.goals).norm(dim=-1)
    expect = 0.5 * float(torch.log1p(dist.detach() / precise.cfg.apg.log_reach_scale).mean())
    assert r1 - r0 == pytest.approx(expect, rel=1e-4)
    assert expect > 0


def test_apg_acceleration_term_follows_the_previous_action():
    """w_accel adds w * mean_j (a_j - a_prev_j)^2: at an episode's first step a_prev = 0 (the
    env starts at rest), at the next it is the action the env took, and the trainer carries
    it from one update to the next."""
    plain, tr = _one_step_apg(w_accel=0.0), _one_step_apg(w_accel=0.5)
    a0 = tr.actor(tr.env.obs).detach()
    t0, t1 = plain.iterate()[1], tr.iterate()[1]
    assert t1["accel"] == pytest.approx(float((a0**2).mean()), rel=1e-5) and t1["accel"] > 0
    assert t1["loss"] - t0["loss"] == pytest.approx(0.5 * t1["accel"], abs=1e-7)  # float32 loss
    torch.testing.assert_close(tr.prev_action, a0)  # no episode ended: t = 1 of 150
    a1 = tr.actor(tr.env.obs).detach()
    t2 = tr.iterate()[1]
    assert t2["accel"] == pytest.approx(float(((a1 - a0) ** 2).mean()), rel=1e-4)
    assert t2["accel"] != pytest.approx(float((a1**2).mean()), rel=1e-3)


def test_apg_weight_average_follows_its_recursion():
    """ema <- d ema + (1 - d) actor after every update, starting from the initial actor; with
    ema_decay 0 there is none and only the live actor is validated."""
    from kin_train.apg import APGTrainer

    d = 0.9
    cfg = make_config("default", {"env": {"num_envs": 8, "pool_size": 256},
                                  "apg": {"horizon": 2, "compile": False, "hidden": (16,),
                                          "w_dynamic": 0.0, "ema_decay": d, "lr": 0.05}})
    tr = APGTrainer(cfg)
    expect = [p.detach().clone() for p in tr.actor.parameters()]
    for _ in range(3):
        tr.iterate()
        expect = [d * e + (1 - d) * p.detach() for e, p in zip(expect, tr.actor.parameters())]
    for e, p, live in zip(expect, tr.ema.parameters(), tr.actor.parameters()):
        torch.testing.assert_close(p, e)
        assert not torch.allclose(p, live)
    assert set(tr.actors()) == {"live", "ema"}
    assert not any(p.requires_grad for p in tr.ema.parameters())
    cfg.apg.ema_decay = 0.0
    assert set(APGTrainer(cfg).actors()) == {"live"}


def _cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "kin_train.train", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300, **kw)


TINY = ["--preset", "paper", "--env.num_envs", "4", "--env.episode_length", "10",
        "--env.pool_size", "512", "--ddpg.actor_hidden", "32", "16", "--ddpg.critic_hidden",
        "32", "16", "--ddpg.warmup_steps", "64", "--quiet"]


def test_cli_end_to_end_writes_checkpoint_csv_and_plots(tmp_path):
    run = tmp_path / "run"
    res = _cli(*TINY, "--max_episodes", "12", "--run-dir", str(run))
    assert res.returncode == 0, res.stderr
    for name in ("checkpoint.pt", "policy.pt", "episodes.csv", "config.json",
                 "fig4_reward.png", "fig5_error.png", "summary.json"):
        assert (run / name).is_file(), name
    policy = load_policy(run / "policy.pt")
    assert policy(torch.zeros(2, 30)).shape == (2, 13)
    assert json.loads((run / "summary.json").read_text())["episodes"] >= 12
    assert _cli(*TINY, "--max_episodes", "12", "--run-dir", str(run)).returncode != 0


def test_help_is_short_and_help_all_lists_every_config_field_with_true_defaults():
    from dataclasses import fields

    from kin_train.config import APGConfig, DDPGConfig, EnvConfig, TrainConfig

    short, full = _cli("--help").stdout, _cli("--help-all").stdout
    assert len(short.splitlines()) < 80 and "--apg.w_teacher" not in short
    for prefix, cls in (("", TrainConfig), ("env.", EnvConfig), ("ddpg.", DDPGConfig),
                        ("apg.", APGConfig)):
        for f in fields(cls):
            if f.name in ("env", "ddpg", "apg"):
                continue
            assert f"--{prefix}{f.name}" in full, f.name
    # the values shown are the default preset's, not the dataclass defaults it overrides
    squashed = " ".join(full.split())
    assert "--env.num_envs ENV.NUM_ENVS Number of environments stepped at once (N). " \
           "(default preset: 1024)" in squashed


def test_flags_parse_fields_by_their_annotation():
    """Tuple fields take several values, the others one typed by the field's annotation."""
    from kin_train.train import CLI_ARGS, build_parser, config_overrides

    args = build_parser().parse_args(["--apg.hidden", "8", "8", "--apg.horizon", "4"])
    over = config_overrides(args, skip=CLI_ARGS)
    assert over == {"apg": {"hidden": (8, 8), "horizon": 4}}
    assert make_config("default", over).apg.hidden == (8, 8)


def test_kill_and_resume(tmp_path):
    run = tmp_path / "run"
    args = [*TINY, "--max_episodes", "100000", "--checkpoint_every", "20", "--run-dir", str(run)]
    proc = subprocess.Popen([sys.executable, "-m", "kin_train.train", *args], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "checkpoint.pt").exists():
        time.sleep(0.5)
    time.sleep(3)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    updates_at_kill = ck["trainer"]["updates"]
    assert updates_at_kill >= 20
    res = _cli("--resume", str(run), "--max_updates", str(updates_at_kill + 30), "--quiet")
    assert res.returncode == 0, res.stderr
    after = torch.load(run / "checkpoint.pt", weights_only=False)
    assert after["trainer"]["updates"] >= updates_at_kill + 30
    rows = (run / "episodes.csv").read_text().strip().splitlines()[1:]
    episodes = [int(r.split(",")[0]) for r in rows]
    assert episodes == list(range(1, len(episodes) + 1))  # no duplicates after the resume


def test_corrupt_checkpoint_names_the_file(tmp_path):
    run = tmp_path / "run"
    assert _cli(*TINY, "--max_episodes", "4", "--run-dir", str(run)).returncode == 0
    data = (run / "checkpoint.pt").read_bytes()
    (run / "checkpoint.pt").write_bytes(data[: len(data) // 2])
    res = _cli("--resume", str(run), "--quiet")
    assert res.returncode != 0
    assert "checkpoint.pt" in res.stderr and "Traceback" not in res.stderr
    with pytest.raises(CheckpointError, match="checkpoint.pt"):
        load_policy(run / "checkpoint.pt")


def test_validation_ships_the_best_policy(tmp_path, monkeypatch):
    """With validate_every, policy.pt is the policy of the best validation row and
    policy_last.pt the final one; validation.csv logs every validation."""
    import csv

    from kin_train import train as train_mod
    from kin_train import validation

    # per update (live, ema): the averaged weights of the second validation are the best
    scores = iter([0.2, 0.1, 0.5, 0.6, 0.4, 0.3, 0.1, 0.0])
    judged = []

    class SlowWorker:  # the worker's interface, judged here; results only handed back when
        #                  the loop waits for them (as from a worker that lags behind)
        def __init__(self, *a, **k):
            self.done = []

        def submit(self, updates, weights, payload):
            judged.append({k: v.clone() for k, v in payload["actor_state"].items()})
            self.done.append(((updates, weights, payload), validation.ValidationResult(
                updates, next(scores), 0.0, 1.0, 0.0)))

        def collect(self, keep=None):
            ready = 0 if keep is None else max(len(self.done) - keep, 0)
            out, self.done = self.done[:ready], self.done[ready:]
            return out

        def close(self):
            pass

    monkeypatch.setattr(validation, "ValidationWorker", SlowWorker)
    snapshots = {}
    real_save = train_mod.atomic_torch_save

    def spy(obj, path):
        if Path(path).name == "policy_best.pt":
            snapshots["best"] = {k: v.clone() for k, v in obj["actor_state"].items()}
        real_save(obj, path)

    monkeypatch.setattr(train_mod, "atomic_torch_save", spy)
    cfg = make_config("default", {"env": {"num_envs": 8, "pool_size": 256},
                                  "apg": {"horizon": 2, "compile": False, "hidden": (16,),
                                          "lr": 0.05},
                                  "max_updates": 4, "validate_every": 1, "time_budget_s": 0.0})
    run = tmp_path / "run"
    summary = train_mod.train(cfg, run, quiet=True)
    rows = list(csv.DictReader(open(run / "validation.csv")))
    assert [(int(r["updates"]), r["weights"]) for r in rows] == [
        (u, w) for u in (1, 2, 3, 4) for w in ("live", "ema")]
    assert summary["best_validation"]["updates"] == 2
    assert summary["best_validation"]["weights"] == "ema"
    assert (run / "validation.png").is_file()
    best, last = torch.load(run / "policy.pt"), torch.load(run / "policy_last.pt")
    for k, v in best["actor_state"].items():
        torch.testing.assert_close(v, snapshots["best"][k])
    # the shipped weights are the average's at update 2 (row 3), not the live actor's (row 2)
    for k, v in best["actor_state"].items():
        torch.testing.assert_close(v, judged[3][k])
    assert any(not torch.equal(v, judged[2][k]) for k, v in best["actor_state"].items())
    assert any(not torch.equal(v, last["actor_state"][k]) for k, v in best["actor_state"].items())


@pytest.mark.parametrize("after_warmup, max_wall, updates", [
    (False, 0.0, 1),     # the 100-s first update (the compile) spends the 10-s budget
    (True, 0.0, 11),     # the budget starts after it: 10 more 1-s updates
    (True, 105.0, 6),    # and the wall-clock cap still ends the loop, warm-up included
])
def test_time_budget_can_leave_out_the_first_updates_compile(tmp_path, monkeypatch, after_warmup,
                                                           max_wall, updates):
    """On a clock that only moves in the updates (the first takes 100 s, as a cold compile
    does, the rest 1 s each), the budget's clock starts after the first update with
    `budget_after_warmup`, the cap counts everything, and the summary reports both."""
    import kin_train.train as train_mod

    clock = [1000.0]
    monkeypatch.setattr(train_mod.time, "time", lambda: clock[0])
    real_make = train_mod.make_trainer
    progress = []

    def make(cfg):
        trainer = real_make(cfg)
        iterate = trainer.iterate

        def timed():
            progress.append(trainer.progress)
            clock[0] += 100.0 if trainer.updates == 0 else 1.0
            return iterate()

        trainer.iterate = timed
        return trainer

    monkeypatch.setattr(train_mod, "make_trainer", make)
    cfg = make_config("default", {"env": {"num_envs": 4, "pool_size": 64},
                                  "apg": {"horizon": 1, "compile": False, "hidden": (8,)},
                                  "validate_every": 0, "time_budget_s": 10.0,
                                  "budget_after_warmup": after_warmup, "max_wall_s": max_wall})
    summary = train_mod.train(cfg, tmp_path / "run", quiet=True)
    assert summary["updates"] == updates
    assert summary["wall_clock_s"] == 100.0 + updates - 1
    assert summary["warmup_s"] == (100.0 if after_warmup else 0.0)
    assert summary["budget_s"] == (updates - 1 if after_warmup else 100.0)
    # the clocks only stop the run: the schedule follows the updates (max_updates is the
    # default preset's)
    assert progress == [u / cfg.max_updates for u in range(updates)]


def test_csv_log_resume_relays_old_rows_by_name(tmp_path):
    """On resume a log written without a column (validation.csv before the weight average) is
    cut to the checkpoint's rows and re-laid out by column name, the new column filled."""
    import csv

    from kin_train.train import CsvLog

    path = tmp_path / "validation.csv"
    path.write_text("updates,success_1cm,wall_s\n50,0.25,9.5\n100,0.5,19.0\n150,0.1,28.0\n")
    log = CsvLog(path, ["updates", "weights", "success_1cm", "wall_s"], keep_rows=2,
                 fill={"weights": "live"})
    log.write([{"updates": 150, "weights": "ema", "success_1cm": 0.75, "wall_s": 30.0}])
    log.close()
    rows = list(csv.DictReader(open(path)))
    assert [(r["updates"], r["weights"], r["success_1cm"]) for r in rows] == [
        ("50", "live", "0.25"), ("100", "live", "0.5"), ("150", "ema", "0.75")]


def test_validation_worker_gives_the_validators_results_in_order():
    """The worker process validates policy payloads as `Validator` does here, row for row,
    hands the jobs back in submission order, and reports a failing job as an error."""
    from kin_train.apg import APGTrainer
    from kin_train.validation import ValidationWorker, Validator

    cfg = make_config("default", {"env": {"num_envs": 4, "pool_size": 64},
                                  "apg": {"horizon": 1, "compile": False, "hidden": (8,)}})
    trainer = APGTrainer(cfg)
    payloads = [trainer.policy("live")]
    with torch.no_grad():  # a second, different set of weights
        for p in trainer.actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    payloads.append(trainer.policy("live"))
    inline = Validator(R27, 6, 5)
    expected = [inline(policy_from_payload(p).actor, u).row() for u, p in enumerate(payloads)]
    worker = ValidationWorker(R27, 6, 5)
    try:
        for u, p in enumerate(payloads):
            worker.submit(u, f"w{u}", p)
        got = worker.collect(keep=0)
        assert worker.pending == 0
        assert [(job[0], job[1]) for job, _ in got] == [(0, "w0"), (1, "w1")]
        assert [res.row() for _, res in got] == expected
        assert expected[0] != expected[1]  # the two weights are told apart
        worker.submit(2, "broken", {"format": "nonsense"})
        with pytest.raises(RuntimeError, match="not a policy file"):
            worker.collect(keep=0)
    finally:
        process = worker._process
        del worker  # the worker process goes with its object, closed or not
    import gc

    gc.collect()
    process.join(timeout=15.0)
    assert not process.is_alive()


def test_validator_on_a_standing_still_policy():
    """A policy that never moves: valid starts stay valid (no violation), no goal is reached,
    and the median error is the start-to-goal distance of the worse hand."""
    from kin_train.validation import Validator

    v = Validator(R27, 8, 11)

    class Still(torch.nn.Module):
        def forward(self, obs):
            return torch.zeros(obs.shape[0], 13)

    r = v(Still(), updates=0)
    assert r.success_1cm == 0.0 and r.any_violation == 0.0

    hands = KinematicModel(R27)(v.q_start).hands
    worst = (hands - v.goals).norm(dim=-1).max(-1).values
    assert r.median_error_mm == pytest.approx(float(worst.median()) * 1e3, rel=1e-4)


def test_apg_teacher_heads_for_checked_goal_configurations(tmp_path):
    """w_teacher: stalled environments get a goal configuration within 1 mm of their goals,
    valid, joined to their configuration by a segment valid at every control step; the target
    action moves along it at the velocity limits; the term is zero elsewhere; a checkpoint
    resumes it."""
    from kin_train.apg import APGTrainer
    from kin_train.deploy.fallback import segment_steps, segments_valid
    from kin_train.policy import atomic_torch_save, safe_torch_load

    cfg = make_config("default", {"env": {"num_envs": 16, "pool_size": 512,
                                          "desync_start": False},
                                  "apg": {"horizon": 2, "compile": False, "hidden": (16,),
                                          "w_dynamic": 0.0, "w_teacher": 0.1,
                                          "teacher_after": 0, "teacher_pool": 4096}})
    tr = APGTrainer(cfg)
    t = tr.teacher
    t.assign(tr.env)
    rows = t.active.nonzero().squeeze(1)
    assert rows.numel() >= 8  # most of 16 fresh pairs are far from their goals
    m64 = KinematicModel(R27, dtype=torch.float64)
    q_star, q = t.q_star[rows].double(), tr.env.q[rows].double()
    s = m64(q_star)
    assert ((s.hands - tr.env.goals[rows].double()).norm(dim=-1) < 1e-3 + 1e-5).all()
    assert s.valid(0.01).all()
    step = (m64.velocity_limit * R27.control_dt)
    assert segments_valid(m64, q, q_star, segment_steps(q, q_star, step), 0.01, 0.0).all()
    target = t.target(tr.env.q)[rows].double()
    assert target.abs().amax(-1).sub(1.0).abs().max() < 1e-5  # full speed ...
    direction = (q_star - q) / step
    torch.testing.assert_close(target * direction.abs().amax(-1, keepdim=True), direction,
                               atol=1e-4, rtol=1e-4)  # ... along the segment
    zero = torch.zeros(16, 13)
    loss = t.loss(zero, tr.env.q)
    torch.testing.assert_close(loss[rows], (t.target(tr.env.q)[rows] ** 2).sum(-1))
    assert (loss[~t.active] == 0).all() and (t.loss(t.target(tr.env.q), tr.env.q) == 0).all()
    _, stats = tr.iterate()
    assert stats["teacher"] > 0
    atomic_torch_save(tr.state_dict(), tmp_path / "ck.pt")
    s1 = [tr.iterate()[1]["loss"] for _ in range(2)]
    tr2 = APGTrainer(cfg)
    tr2.load_state_dict(safe_torch_load(tmp_path / "ck.pt"))
    assert s1 == [tr2.iterate()[1]["loss"] for _ in range(2)]


def test_dls_hint_leaves_out_joints_pushed_past_a_limit():
    """With limits, a joint at its lower limit that the plain DLS step drives further down gets
    no motion, and the others equal an independent damped solve without that joint (numpy);
    away from the limits the hint is the plain one."""
    import numpy as np

    from kin_train.fk import FastFK
    from kin_train.networks import DLSFeatures

    plain, limited = DLSFeatures(R27), DLSFeatures(R27, limits=True)
    lo, hi = R27.lower, R27.upper
    q = torch.as_tensor((lo + hi) / 2, dtype=torch.float32)[None].clone()
    fk = FastFK(R27)
    obs = torch.zeros(1, 30)
    obs[:, :13] = q
    obs[:, 19:25] = torch.tensor([[0.03, -0.02, 0.04, -0.03, 0.01, 0.02]])  # err = goal - hand
    assert torch.equal(limited(obs), plain(obs))  # mid-range: nothing blocked

    j = 1  # abs_x, the joint far misses press most often
    obs[:, j] = float(lo[j])
    if plain(obs)[0, j] > 0:  # make the plain step push it out of range
        obs[:, 19:25] = -obs[:, 19:25]
    assert plain(obs)[0, j] < 0
    hint = limited(obs)[0].double()
    assert hint[j] == 0

    poses = fk(obs[:, :13])
    J = torch.cat([fk.point_jacobian(poses, f) for f in R27.hands], dim=1)[0].double().numpy()
    J[:, j] = 0.0
    err = obs[0, 19:25].double().numpy()
    dq = J.T @ np.linalg.solve(J @ J.T + plain.damping**2 * np.eye(6), err)
    expect = np.clip(dq / (R27.velocity * R27.control_dt), -3, 3)
    np.testing.assert_allclose(hint.numpy(), expect, atol=2e-3)
    assert not torch.allclose(hint.float(), plain(obs)[0])


@pytest.mark.parametrize("gain", [1.0, 0.5])
def test_gated_actor_mixes_its_action_with_the_dls_step(gain):
    """dls_gate: with the gate shut the action is the plain tanh head, open it is the clipped
    DLS step times the gain (computed independently by DLSFeatures), and in between their
    sigmoid mixture; the untrained gate is nearly shut. Residual and gate together, and a gain
    outside (0, 1], are refused."""
    from kin_train.networks import ActorSpec, DLSFeatures, MLPActor

    torch.manual_seed(0)
    actor = MLPActor(ActorSpec(kind="mlp", hidden=(32,), dls_gate=True, dls_gate_gain=gain), R27)
    obs = torch.randn(8, 30) * 0.1
    obs[:, 19:25] += 0.3  # goals away from the hands: steps beyond the clip for some joints
    last = actor.net[-1]
    assert last.out_features == 14
    assert float(torch.sigmoid(last.bias[-1])) < 0.02
    hint = (gain * DLSFeatures(R27)(obs)).clamp(-1, 1)
    assert (hint.abs() == 1).any() and ((hint.abs() > 0.05) & (hint.abs() < 1)).any()
    x = torch.cat([actor.normalizer(obs), actor.dls(obs)], dim=-1)
    for bias in (-60.0, 60.0, 0.0):  # shut, open, half
        with torch.no_grad():
            last.bias[-1] = bias
        out = actor.net(x)
        g = torch.sigmoid(out[:, 13:])
        if bias != 0.0:
            torch.testing.assert_close(g, torch.full_like(g, float(bias > 0)), atol=1e-12, rtol=0)
        torch.testing.assert_close(actor(obs), (1 - g) * torch.tanh(out[:, :13]) + g * hint,
                                   atol=1e-6, rtol=1e-6)
        torch.testing.assert_close(actor.gate_value(obs), g.squeeze(-1))
    with pytest.raises(ValueError, match="no gate"):
        MLPActor(ActorSpec(kind="mlp", hidden=(32,)), R27).gate_value(obs)
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="dls_gate_gain"):
            MLPActor(ActorSpec(kind="mlp", hidden=(32,), dls_gate=True, dls_gate_gain=bad), R27)


def test_gated_actor_trains_and_round_trips_as_a_policy():
    """An APG update with dls_gate moves the gate's bias (the gradient reaches it), and the
    saved policy rebuilds the gated actor with the same actions."""
    from kin_train.policy import policy_from_payload

    tr = _one_step_apg(dls_gate=True, dls_gate_gain=0.5)
    bias0 = float(tr.actor.net[-1].bias[-1])
    tr.iterate()
    assert float(tr.actor.net[-1].bias[-1]) != bias0
    pol = policy_from_payload(tr.policy("live"))
    assert pol.spec.dls_gate and pol.spec.dls_gate_gain == 0.5
    assert pol.actor.net[-1].out_features == 14
    obs = tr.env.obs.detach()
    torch.testing.assert_close(pol(obs), tr.actor(obs).detach())


def test_atomic_writes_get_the_mode_of_a_plain_open(tmp_path):
    """Files written atomically (checkpoints, policies, sidecars) are not left private to
    their writer: their mode is what open() would give under the current umask."""
    from kin_train.policy import atomic_write_json

    umask = os.umask(0o022)
    try:
        atomic_write_json(tmp_path / "a.json", {"x": 1})
        plain = tmp_path / "b.json"
        plain.write_text("{}")
        assert (tmp_path / "a.json").stat().st_mode & 0o777 == plain.stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(umask)
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}


def test_ship_copies_the_policy_and_records_its_run_and_evaluations(tmp_path):
    """ship: NAME.pt is the run's policy.pt byte for byte, NAME.json holds the run's config,
    seed, command and the evaluation files; a missing evaluation file fails before anything
    is written."""
    from kin_train.policy import shipped_policy
    from kin_train.ship import ship

    run = tmp_path / "run"
    run.mkdir()
    (run / "policy.pt").write_bytes(shipped_policy("humanoid27").read_bytes())
    config = to_dict(make_config("default"))
    (run / "config.json").write_text(json.dumps(config))
    (run / "summary.json").write_text(json.dumps({"command": "train --preset default",
                                                  "updates": 7, "policy": "best on validation"}))
    ev = tmp_path / "policy.json"
    ev.write_text(json.dumps({"success_1cm": 0.5}))
    dest = tmp_path / "out" / "mine.pt"
    with pytest.raises(FileNotFoundError):
        ship(run, [tmp_path / "missing.json"], dest=dest)
    assert not dest.exists() and not dest.with_suffix(".json").exists()
    ship(run, [ev], dest=dest, invocation="make train")
    assert dest.read_bytes() == shipped_policy("humanoid27").read_bytes()
    side = json.loads(dest.with_suffix(".json").read_text())
    assert side["config"] == config and side["seed"] == config["seed"]
    assert side["command"] == "train --preset default" and side["invocation"] == "make train"
    assert side["updates"] == 7 and side["evaluations"] == {"policy": {"success_1cm": 0.5}}
