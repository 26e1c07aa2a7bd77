"""The violation penalty kappa of Eq. 8 ("a large negative reward"): derived from alpha, the
robot's arm reach and the episode length so that ending an episode by a violation never pays,
and the reward terms with it on hand-computed cases of Eq. 8-9."""

from __future__ import annotations

import pytest
import torch

from kin_train.config import make_config
from kin_train.env import (
    DISCOUNT,
    EnvConfig,
    ReachEnv,
    derived_kappa,
    resolve_kappa,
    reward_terms,
)
from kin_train.sampling import sample_valid, uniform_configurations


def _terms(cfg, kappa, d_left, d_right, violation):
    dist = torch.tensor([[d_left, d_right]], dtype=torch.float64)
    terms = reward_terms(dist, torch.tensor([violation]), cfg, kappa)
    return sum(terms.values()).item(), {k: v.item() for k, v in terms.items()}


def test_derived_kappa_is_its_formula(robot27):
    """kappa = alpha d (1 - gamma^T) / (1 - gamma), d = the arm reach bound (hand-computed
    for humanoid27: 0.52142 m, 77.8548 discounted steps); a number overrides it."""
    cfg = EnvConfig()
    assert cfg.kappa is None and DISCOUNT == 0.99
    assert robot27.arm_reach == pytest.approx(0.521421, abs=1e-6)
    assert derived_kappa(cfg, robot27) == pytest.approx(10.0 * 0.5214214 * 77.85482, rel=1e-6)
    assert ReachEnv(EnvConfig(num_envs=1, pool_size=8), model=_model(robot27)).kappa == \
        pytest.approx(405.95, abs=0.01)
    short = EnvConfig(alpha=2.0, episode_length=10)
    assert derived_kappa(short, robot27) == pytest.approx(
        2.0 * robot27.arm_reach * sum(0.99**t for t in range(10)), rel=1e-12)
    assert resolve_kappa(EnvConfig(kappa=10.0), robot27) == 10.0
    assert ReachEnv(EnvConfig(num_envs=1, pool_size=8, kappa=3.5), model=_model(robot27)).kappa \
        == 3.5
    with pytest.raises(ValueError, match="kappa"):
        EnvConfig(kappa=-1.0)


def _model(robot):
    from kin_train.model import KinematicModel

    return KinematicModel(robot, dtype=torch.float64)


def test_reward_terms_with_the_derived_kappa_equal_eq_8_9(robot27):
    """Hand-computed: r_i = -alpha d_i when valid, -kappa when not, +lambda for a hand within
    tolerance, r_i = beta for both when both are in a valid step; r = r_1 + r_2."""
    cfg = EnvConfig()
    k = resolve_kappa(cfg, robot27)
    r, t = _terms(cfg, k, 0.2, 0.3, False)
    assert r == pytest.approx(-10.0 * 0.2 - 10.0 * 0.3) and t["violation"] == 0
    r, t = _terms(cfg, k, 0.2, 0.3, True)
    assert r == pytest.approx(-2 * k) and t["violation"] == pytest.approx(-2 * k)
    assert t["reach"] == 0
    r, _ = _terms(cfg, k, 0.005, 0.3, True)
    assert r == pytest.approx(-2 * k + 1.0)
    r, _ = _terms(cfg, k, 0.005, 0.3, False)
    assert r == pytest.approx(-10.0 * 0.005 + 1.0 - 10.0 * 0.3)
    r, t = _terms(cfg, k, 0.005, 0.009, False)
    assert r == pytest.approx(20.0) and t["success"] == pytest.approx(20.0)
    # both hands at their goals in a violating step: no success reward (dying never pays)
    r, t = _terms(cfg, k, 0.005, 0.009, True)
    assert r == pytest.approx(-2 * k + 2 * 1.0) and t["success"] == 0
    with pytest.raises(ValueError, match="resolve_kappa"):
        reward_terms(torch.zeros(1, 2), torch.tensor([True]), cfg)  # kappa left unresolved


def test_violating_at_once_returns_less_than_standing_still(model64):
    """The discounted return (gamma = DISCOUNT) of an episode that violates at its first step
    is below that of standing still for the whole 150 steps with the hands at the median start
    distance of sampled pairs, both from real env steps (with the former kappa = 10 it was far
    above: dying paid)."""
    g = torch.Generator().manual_seed(3)
    q_start, hands, _ = sample_valid(model64, 1024, g, 0.01)
    _, goals, _ = sample_valid(model64, 1024, g, 0.01)
    d = (hands - goals).norm(dim=-1).mean(-1)
    median = int(d.argsort()[len(d) // 2])
    assert 0.3 < float(d[median]) < 0.4  # humanoid27: 0.35 m per hand
    q = uniform_configurations(model64, 256, g)
    bad = int((~model64(q).valid(0.01)).nonzero()[0, 0])  # unstable or colliding
    cfg = EnvConfig(num_envs=2, pool_size=8, auto_reset=False)
    env = ReachEnv(cfg, model=model64)
    env.set_state(torch.stack([q[bad], q_start[median]]), torch.stack([goals[median]] * 2))
    rewards, terminated = [], []
    for _ in range(cfg.episode_length):
        _, r, term, trunc, _ = env.step(torch.zeros(2, 13, dtype=torch.float64))
        rewards.append(r)
        terminated.append(term)
    rewards = torch.stack(rewards)
    assert terminated[0][0] and not torch.stack(terminated)[:, 1].any() and trunc[1]
    g_die = float(rewards[0, 0])
    g_still = float(sum(DISCOUNT**t * rewards[t, 1] for t in range(cfg.episode_length)))
    assert g_die == pytest.approx(-2 * env.kappa)
    assert float(rewards[0, 1]) == pytest.approx(-10.0 * float((hands[median] - goals[median])
                                                               .norm(dim=-1).sum()), rel=1e-9)
    assert g_die < g_still < 0
    assert -2 * 10.0 > g_still  # what the former kappa = 10 paid for dying


def test_paper_preset_uses_the_derived_kappa(model32):
    cfg = make_config("paper", {"env": {"pool_size": 256}})
    assert cfg.env.kappa is None
    env = ReachEnv(cfg.env, model=model32)
    assert env.kappa == pytest.approx(derived_kappa(cfg.env, model32.robot)) and env.kappa > 400
