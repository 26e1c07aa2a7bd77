"""The paper preset: TensorFlow 1's RMSProp, the env judged by the momentum ZMP (paper Eq. 10)
and a resumed DDPG run continuing exactly as an uninterrupted one."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from kin_train.config import make_config
from kin_train.env import EnvConfig, ReachEnv
from kin_train.fk import reference_link_poses
from kin_train.model import polygon_margin
from kin_train.tf_rmsprop import TFRMSprop

GRAVITY = 9.81


def test_tf_rmsprop_follows_tensorflow_1s_update():
    """ms starts at 1, epsilon inside the root (tensorflow/python/training/rmsprop.py)."""
    w = torch.tensor([1.0, -2.0], dtype=torch.float64, requires_grad=True)
    opt = TFRMSprop([w], lr=0.1, decay=0.9, eps=1e-10)
    ms, ref = np.ones(2), np.array([1.0, -2.0])
    for _ in range(3):
        opt.zero_grad()
        (w ** 3).sum().backward()
        g = 3 * ref ** 2
        ms = 0.9 * ms + 0.1 * g ** 2
        ref = ref - 0.1 * g / np.sqrt(ms + 1e-10)
        opt.step()
        np.testing.assert_allclose(w.detach().numpy(), ref, rtol=1e-12)


def test_paper_preset_is_the_papers_where_the_paper_gives_a_number(robot27):
    cfg = make_config("paper")
    d = cfg.ddpg
    assert (d.optimizer, d.actor_lr, d.critic_lr, d.critic_l2) == ("rmsprop_tf", 1e-4, 1e-4, 0.01)
    assert (d.buffer_size, d.batch_size, d.warmup_steps) == (50_000, 64, 65)
    assert (d.tau, d.actor_target_every, d.critic_target_every) == (0.0, 1000, 1100)
    assert (d.actor, d.critic, tuple(d.actor_hidden), tuple(d.critic_hidden)) == \
        ("paper", "paper", (700, 400), (700, 400))
    assert not (d.twin_critics or d.obs_norm or d.her_ratio or d.target_noise)
    assert d.noise_decay < 1.0 and d.policy_delay == 1 and d.updates_per_step == 1.0
    assert (cfg.max_episodes, cfg.env.episode_length, cfg.env.num_envs) == (10_000, 150, 1)
    assert cfg.env.zmp == "momentum" and cfg.env.kappa is None and cfg.threads == 1
    assert cfg.env.terminate_on_violation


def _env(model, zmp: str, n: int = 3, seed: int = 0) -> ReachEnv:
    cfg = EnvConfig(num_envs=n, pool_size=256, zmp=zmp, auto_reset=False)
    return ReachEnv(cfg, torch.Generator().manual_seed(seed), model=model)


def test_momentum_zmp_at_rest_is_the_quasi_static_one(model64):
    env = _env(model64, "momentum")
    _, _, _, _, info = env.step(torch.zeros(3, model64.n_joints, dtype=torch.float64))
    torch.testing.assert_close(info["margin"], env.state.margin, rtol=0, atol=1e-12)


def _eq10_margins(model, traj: torch.Tensor, dt: float) -> torch.Tensor:
    """Paper Eq. 10 written out with the reference FK (pytorch-kinematics, float64): link
    velocities and angular velocities by finite differences over each period, the momenta
    about the world origin, their rates by finite differences; the trajectory `(T+1, N, n)`
    starts at rest. Returns the margins `(T, N)` of periods 1..T."""
    robot = model.robot
    poses = [reference_link_poses(robot, model.chain, q) for q in traj]
    names = [n for n, x in robot.inertials.items() if x.mass > 0]

    def com(k):
        return sum(model.masses[n][0] * (poses[k][n][:, :3, :3] @ torch.tensor(model.masses[n][1],
                   dtype=torch.float64) + poses[k][n][:, :3, 3]) for n in names) / model.total_mass

    def momenta(k):  # angular (N, 3) and vertical linear (N,) momentum over period k
        L, Pz = 0.0, 0.0
        for n in names:
            m, local = model.masses[n]
            local = torch.tensor(local, dtype=torch.float64)
            R0, R1 = poses[k - 1][n][:, :3, :3], poses[k][n][:, :3, :3]
            p0 = R0 @ local + poses[k - 1][n][:, :3, 3]
            p1 = R1 @ local + poses[k][n][:, :3, 3]
            v = (p1 - p0) / dt
            A = R1 @ R0.transpose(1, 2)
            w = torch.stack([A[:, 2, 1] - A[:, 1, 2], A[:, 0, 2] - A[:, 2, 0],
                             A[:, 1, 0] - A[:, 0, 1]], -1) / (2 * dt)
            inertia = torch.as_tensor(np.array(robot.inertials[n].inertia), dtype=torch.float64)
            spin = (R1 @ inertia @ R1.transpose(1, 2) @ w[..., None])[..., 0]
            L = L + m * torch.cross(p1, v, dim=-1) + spin
            Pz = Pz + m * v[:, 2]
        return L, Pz

    Mg = model.total_mass * GRAVITY
    out, L_prev, Pz_prev = [], 0.0, 0.0
    for k in range(1, len(traj)):
        L, Pz = momenta(k)
        dL, dPz = (L - L_prev) / dt, (Pz - Pz_prev) / dt
        c = 0.5 * (com(k - 1) + com(k))
        px = (Mg * c[:, 0] - dL[:, 1]) / (Mg + dPz)
        py = (Mg * c[:, 1] + dL[:, 0]) / (Mg + dPz)
        out.append(polygon_margin(torch.stack([px, py], -1), model.polygon))
        L_prev, Pz_prev = L, Pz
    return torch.stack(out)


def test_env_judges_stability_by_eq10_with_finite_difference_momenta(model64):
    env = _env(model64, "momentum", n=3, seed=1)
    g = torch.Generator().manual_seed(2)
    traj, margins, flags = [env.q.clone()], [], []
    for _ in range(4):
        obs, _, _, _, info = env.step(2 * torch.rand(3, model64.n_joints, generator=g,
                                                     dtype=torch.float64) - 1)
        traj.append(env.q.clone())
        margins.append(info["margin"])
        flags.append(info["unstable"])
    margins = torch.stack(margins)
    ref = _eq10_margins(model64, torch.stack(traj), env.dt)
    # MomentumZMP leaves out links whose centre of mass stays put while they turn (humanoid27's
    # abs_y_link, on its joint's axis), whose spin the reference counts: some 10 micrometres
    torch.testing.assert_close(margins, ref, rtol=0, atol=3e-5)
    assert torch.equal(torch.stack(flags), margins < env.cfg.min_margin)
    assert torch.equal(obs[:, 29] > 0.5, flags[-1])  # the observation's stability flag
    static = model64(torch.stack(traj[1:]).reshape(-1, model64.n_joints)).margin.reshape(4, 3)
    assert (margins - static).abs().max() > 1e-3  # not the quasi-static margin


def test_momentum_state_restarts_at_rest_on_reset_and_round_trips(model64):
    env = _env(model64, "momentum", n=2, seed=3)
    g = torch.Generator().manual_seed(4)
    act = lambda: 2 * torch.rand(2, model64.n_joints, generator=g, dtype=torch.float64) - 1  # noqa: E731
    env.step(act())
    env.reset(torch.tensor([True, False]))
    sd = {k: v for k, v in env.state_dict().items()}
    a = act()
    _, _, _, _, info = env.step(a)
    fresh = _env(model64, "momentum", n=2, seed=3)
    fresh.load_state_dict(sd)
    _, _, _, _, info2 = fresh.step(a)
    torch.testing.assert_close(info["margin"], info2["margin"], rtol=0, atol=0)
    # the reset row starts at rest: its first period is judged from rest at its new start
    start = sd["q"][:1]
    ref = _eq10_margins(model64, torch.stack([start, env.q[:1]]), env.dt)[0]
    torch.testing.assert_close(info["margin"][:1], ref, rtol=0, atol=3e-5)


def _read(path, drop=("wall_s",)):
    with open(path, newline="") as f:
        return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]


@pytest.mark.parametrize("stop_at", [23])
def test_resumed_paper_run_continues_exactly_as_an_uninterrupted_one(tmp_path, stop_at):
    """Replay buffer, optimisers (TF RMSProp's mean squares), targets, noise schedule,
    generator and dropout RNG, env and momentum-ZMP state: a run stopped at `stop_at` updates
    and resumed gives the same episodes, update statistics and weights, bitwise."""
    from kin_train.train import train

    tiny = {"max_updates": 50, "checkpoint_every": 10, "validate_every": 0, "max_episodes": 0,
            "env": {"episode_length": 12, "pool_size": 128, "pool_refresh_steps": 30},
            "ddpg": {"actor_hidden": (16, 8), "critic_hidden": (16, 8), "batch_size": 8,
                     "warmup_steps": 9, "buffer_size": 40, "actor_target_every": 7,
                     "critic_target_every": 8, "noise_decay": 0.9}}
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    train(make_config("paper", tiny), whole, quiet=True)
    train(make_config("paper", {**tiny, "max_updates": stop_at}), parts, quiet=True)
    train(make_config("paper", tiny), parts, resume=True, quiet=True)
    for name in ("episodes.csv", "updates.csv"):
        a, b = _read(whole / name), _read(parts / name)
        assert a == b and len(a) > 2, name
    wa = torch.load(whole / "checkpoint.pt", weights_only=False)["trainer"]
    wb = torch.load(parts / "checkpoint.pt", weights_only=False)["trainer"]
    assert wa["updates"] == wb["updates"] == 50
    for key in ("actor", "critics", "actor_target", "critic_targets"):
        for k, v in wa[key].items():
            assert torch.equal(v, wb[key][k]), (key, k)


def test_resuming_a_finished_run_logs_no_validation_twice(tmp_path):
    """A run resumed after its end (or killed just after a validation) adds no row for an
    update it has already validated."""
    from kin_train.train import train

    tiny = {"max_updates": 20, "checkpoint_every": 10, "validate_every": 10, "max_episodes": 0,
            "validate_pairs": 4, "env": {"episode_length": 12, "pool_size": 128},
            "ddpg": {"actor_hidden": (16, 8), "critic_hidden": (16, 8), "batch_size": 8,
                     "warmup_steps": 9, "buffer_size": 40}}
    train(make_config("paper", tiny), tmp_path, quiet=True)
    before = _read(tmp_path / "validation.csv")
    assert [r["updates"] for r in before] == ["0", "10", "20"]
    train(make_config("paper", tiny), tmp_path, resume=True, quiet=True)
    assert _read(tmp_path / "validation.csv") == before


def test_seed_band_is_the_t_interval_of_the_mean_over_seeds(tmp_path):
    from scipy import stats

    from kin_train.plots import plot_seeds, seed_band

    curves = [np.array([1.0, 2.0, 3.0, 9.0]), np.array([2.0, 2.0, 5.0]), np.array([3.0, 5.0, 4.0])]
    mean, lo, hi = seed_band(curves)
    y = np.array([c[:3] for c in curves])
    half = stats.t.ppf(0.975, 2) * y.std(0, ddof=1) / np.sqrt(3)
    np.testing.assert_allclose(mean, y.mean(0))
    np.testing.assert_allclose(hi - mean, half)
    np.testing.assert_allclose(mean - lo, half)
    dirs = []
    for k in range(2):
        d = tmp_path / f"seed_{k}"
        d.mkdir()
        with open(d / "episodes.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["episode", "avg_reward", "err_left_mm", "err_right_mm", "wall_s", "success"])
            for e in range(1, 30):
                w.writerow([e, -e * (k + 1), 100 + e, 90 + e, e, False])
        dirs.append(d)
    paths = plot_seeds(dirs, tmp_path / "sweep")
    assert all(p.is_file() for p in paths) and len(paths) == 2


@pytest.mark.slow
def test_tune_sweep_of_two_seeds_writes_run_folders_and_figures(tmp_path):
    """experiments/tune.py end to end on a local Ray (slow: Ray's start)."""
    pytest.importorskip("ray")
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[2]
    out = tmp_path / "sweep"
    res = subprocess.run(
        [sys.executable, "experiments/tune.py", "--preset", "paper", "--seeds", "2",
         "--run-dir", str(out), "--max-concurrent", "1", "--report-every", "15",
         "--max_episodes", "6", "--env.episode_length", "10", "--env.pool_size", "256",
         "--env.zmp", "static", "--ddpg.actor_hidden", "16", "8", "--ddpg.critic_hidden", "16",
         "8", "--ddpg.batch_size", "8", "--ddpg.warmup_steps", "9", "--validate_every", "0"],
        cwd=repo, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    for k in range(2):
        assert (out / f"seed_{k}" / "checkpoint.pt").is_file()
    assert (out / "fig4_reward_seeds.png").is_file() and (out / "seeds.json").is_file()


def test_td_target_is_eq4_with_the_target_networks_in_eval_mode():
    """y = r + gamma (1 - terminal) Q'(s', mu'(s')) with both target networks in eval mode
    (batch-norm running statistics, no dropout), before and after hard copies."""
    from kin_train.ddpg import DDPGTrainer

    cfg = make_config("paper", {"env": {"pool_size": 256, "zmp": "static"},
                                "ddpg": {"actor_hidden": (16, 8), "critic_hidden": (16, 8),
                                         "batch_size": 8, "warmup_steps": 9,
                                         "actor_target_every": 3, "critic_target_every": 4}})
    tr = DDPGTrainer(cfg)
    while tr.buffer.size < 9:
        tr.iterate()
    for _ in range(6):
        state = tr.generator.get_state()
        g = torch.Generator().set_state(state)
        obs, action, reward, next_obs, terminal = tr.buffer.sample(8, g)
        with torch.no_grad():
            y = reward + 0.99 * (~terminal).float() * tr.critic_targets[0](
                next_obs, tr.actor_target(next_obs))
        stats = tr.update()
        assert stats["target_mean"] == pytest.approx(float(y.mean()), rel=1e-6)
        assert not tr.actor_target.training and not any(m.training for m in tr.critic_targets.modules())


def test_paper_fixed_is_the_paper_preset_with_the_quasi_static_zmp_only():
    from kin_train.config import to_dict

    paper, fixed = to_dict(make_config("paper")), to_dict(make_config("paper_fixed"))
    assert fixed["env"].pop("zmp") == "static" and paper["env"].pop("zmp") == "momentum"
    assert fixed == paper
