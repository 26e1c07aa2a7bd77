"""The ahead-of-time compiled step of one environment (kin_train.aot) against the eager step.

The package is built once into the cache (`make install` builds it; here it is built if
missing, about a minute)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from kin_train import aot
from kin_train.env import EnvConfig, ReachEnv
from kin_train.model import KinematicModel
from tests.poses import COLLIDE


@pytest.fixture(scope="module")
def env27(robot27):
    env = ReachEnv(EnvConfig(num_envs=1, pool_size=64), torch.Generator().manual_seed(0),
                   model=KinematicModel(robot27))
    aot.build_step(env)  # kept if it exists
    return ReachEnv(EnvConfig(num_envs=1, pool_size=64), torch.Generator().manual_seed(0),
                    model=KinematicModel(robot27))


def test_the_compiled_step_equals_the_eager_one(env27, robot27):
    """On random configurations and actions, a colliding pose and one tipped past the support
    polygon, every output of the package equals the eager step's (`_transition_tensors`, the
    counters, the reached hands, the episode's ends): counters and flags exactly, the
    values to float32 rounding (5e-5 m: the SAT's edge axes divide by |a_i x b_j|, which
    amplifies it; the float32 model is as close to the float64 one, test_model)."""
    assert env27._aot is not None
    g = torch.Generator().manual_seed(3)
    lo, hi = env27.model.lower, env27.model.upper
    qs = list(lo + (hi - lo) * torch.rand(24, 1, 13, generator=g))
    qs.append(torch.as_tensor(COLLIDE, dtype=torch.float32).reshape(1, 13))
    draws = lo + (hi - lo) * torch.rand(4096, 13, generator=g)
    tipped = (env27.model(draws).margin < 0.0).nonzero()[0]  # ZMP outside the polygon
    qs.append(draws[tipped])
    seen = {"collided": False, "unstable": False, "free": False, "truncated": False}
    for q in qs:
        action = 2 * torch.rand(1, 13, generator=g) - 1
        goals = env27.model(q).hands + 0.05 * torch.randn(1, 2, 3, generator=g)
        t = torch.randint(env27.cfg.episode_length - 3, env27.cfg.episode_length, (1,),
                          generator=g)  # some steps end the episode by its length
        ret = torch.randn(1, generator=g)
        with torch.no_grad():
            ref = env27._transition_tensors(q, action, goals)
            ref = (*ref[:-1], t + 1, ret + ref[6], ref[2] < env27.cfg.tolerance,
                   *env27._ends(t + 1, ref[3], ref[4]))
            got = env27._aot(q, action, goals, t, ret)
        assert len(got) == len(ref)
        for r, o in zip(ref, got):
            if isinstance(r, dict):
                assert r.keys() == o.keys()
                r, o = list(r.values()), list(o.values())
            elif dataclasses.is_dataclass(r):
                r = [getattr(r, f.name) for f in dataclasses.fields(r)]
                o = [getattr(o, f.name) for f in dataclasses.fields(o)]
            else:
                r, o = [r], [o]
            for a, b in zip(r, o):
                assert a.dtype == b.dtype and a.shape == b.shape
                if not a.is_floating_point():
                    assert torch.equal(a, b)
                else:
                    torch.testing.assert_close(b, a, rtol=1e-5, atol=5e-5)
        seen["collided"] |= bool(ref[3])
        seen["unstable"] |= bool(ref[4])
        seen["free"] |= not bool(ref[3] | ref[4])
        seen["truncated"] |= bool(ref[-1])
    assert all(seen.values()), seen  # every kind of step was compared


def test_env_steps_through_the_package_only_where_it_fits(env27, robot27, monkeypatch):
    """The step takes the package for inputs without gradient; with gradient it stays eager,
    and an env whose step differs (another reward weight, another end of its episodes, two
    envs) has none."""
    calls = []
    real = env27._aot
    monkeypatch.setattr(env27, "_aot", lambda *a: calls.append(1) or real(*a))
    with torch.no_grad():
        env27.step(torch.zeros(1, 13))
    assert calls == [1]
    env27.step(torch.zeros(1, 13, requires_grad=True))
    assert calls == [1]
    model = env27.model
    assert ReachEnv(EnvConfig(num_envs=1, pool_size=8, alpha=5.0), model=model)._aot is None
    assert ReachEnv(EnvConfig(num_envs=1, pool_size=8, terminate_on_violation=False),
                    model=model)._aot is None
    assert ReachEnv(EnvConfig(num_envs=1, pool_size=8, episode_length=40), model=model
                    )._aot is None
    assert ReachEnv(EnvConfig(num_envs=2, pool_size=8), model=model)._aot is None


def test_a_package_is_keyed_by_everything_its_step_depends_on(env27, monkeypatch):
    """Another robot, dtype, reward setting, source or torch version gives another file."""
    base = aot.step_path(env27)
    other_cfg = ReachEnv(EnvConfig(num_envs=1, pool_size=8, tolerance=0.02), model=env27.model)
    assert aot.step_path(other_cfg) != base
    monkeypatch.setattr(aot, "source_hash", lambda: "edited")
    assert aot.step_path(env27) != base
    monkeypatch.undo()
    monkeypatch.setattr(aot.torch, "__version__", "0.0")
    assert aot.step_path(env27) != base


def test_episodes_through_the_package_are_the_eager_ones(env27, robot27):
    """300 steps of random actions with auto-reset, one env through the package and one
    eager, from the same generator: the same episodes (ends, resets, counters) and the same
    observations and rewards to float32 rounding."""
    envs = [ReachEnv(EnvConfig(num_envs=1, pool_size=64), torch.Generator().manual_seed(5),
                     model=KinematicModel(robot27)) for _ in range(2)]
    assert envs[0]._aot is not None
    envs[1]._aot = None
    g = torch.Generator().manual_seed(6)
    ends = 0
    with torch.no_grad():
        for _ in range(300):
            action = 2 * torch.rand(1, 13, generator=g) - 1
            (o0, r0, te0, tr0, i0), (o1, r1, te1, tr1, i1) = (e.step(action) for e in envs)
            assert torch.equal(te0, te1) and torch.equal(tr0, tr1)
            assert torch.equal(i0["episode_length"], i1["episode_length"])
            torch.testing.assert_close(o0, o1, rtol=1e-5, atol=5e-5)
            torch.testing.assert_close(r0, r1, rtol=1e-5, atol=1e-3)
            ends += int(te0 | tr0)
    assert ends >= 3  # episodes ended and were reset on the way


def test_a_damaged_package_steps_eagerly_with_a_warning(env27, tmp_path, monkeypatch):
    """A package file that does not load leaves the env eager, with a warning naming it."""
    monkeypatch.setenv("HUMANOID_MULTI_IK_AOT_DIR", str(tmp_path))
    path = aot.step_path(env27)
    path.write_bytes(b"not a package")
    with pytest.warns(RuntimeWarning, match="cannot load"):
        env = ReachEnv(EnvConfig(num_envs=1, pool_size=8), model=env27.model)
    assert env._aot is None
    obs, *_ = env.step(torch.zeros(1, 13))
    assert torch.isfinite(obs).all()


def test_a_single_gym_env_draws_through_the_package_what_it_draws_eagerly(env27, robot27):
    """A single Gymnasium env judges its reset candidates one at a time through the package
    and stops at the first valid one: the starts and goals of 30 seeded resets are those the
    eager judgement of the whole batch of candidates picks."""
    import numpy as np

    from kin_train.gym_env import HumanoidMultiIKEnv

    envs = [HumanoidMultiIKEnv(robot=robot27) for _ in range(2)]
    assert envs[0]._batch.env.has_compiled_step
    envs[1]._batch.env._aot = None
    for seed in range(30):
        a, b = (e.reset(seed=seed)[0] for e in envs)
        np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.fixture(scope="module")
def policy27(robot27):
    """The shipped humanoid27 policy with its actor's package (built if missing, ~90 s)."""
    from kin_train.policy import load_policy, shipped_policy

    aot.build_actor(load_policy(shipped_policy("humanoid27"), robot27).actor)
    policy = load_policy(shipped_policy("humanoid27"), robot27)
    assert policy.actor.aot is not None
    return policy


def test_cholesky_solve_equals_linalg_solve():
    from kin_train.networks import cholesky_solve

    g = torch.Generator().manual_seed(0)
    J = torch.randn(64, 6, 13, generator=g, dtype=torch.float64)
    A = J @ J.transpose(1, 2) + 1e-4 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(64, 6, 1, generator=g, dtype=torch.float64)
    torch.testing.assert_close(cholesky_solve(A, b), torch.linalg.solve(A, b), rtol=1e-9,
                               atol=1e-9)


def test_the_actor_package_equals_the_eager_actor(policy27, env27):
    """On observations of random valid states, of states near a collision (where the screen
    finds a deficit) and far from their goals, the package's action and screen equal the
    eager `step_for_export`'s (float32 rounding), and the actor's output with the package
    equals its eager output, the repulsion included."""
    actor = policy27.actor
    g = torch.Generator().manual_seed(8)
    model = env27.model
    lo, hi = model.lower, model.upper
    obs = []
    for _ in range(200):
        q = lo + (hi - lo) * torch.rand(1, 13, generator=g)
        goals = model(q).hands + 0.3 * torch.randn(1, 2, 3, generator=g)
        obs.append(env27.set_state(q, goals).clone())
    obs.append(env27.set_state(torch.as_tensor(COLLIDE, dtype=torch.float32).reshape(1, 13),
                               goals).clone())
    deficits = 0
    with torch.no_grad():
        for o in obs:
            a_ref, s_ref = actor.step_for_export(o)
            a_pkg, s_pkg = actor.aot(o)
            torch.testing.assert_close(a_pkg, a_ref, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(s_pkg, s_ref, rtol=1e-4, atol=5e-5)
            deficits += int(s_ref > 0)
            package = actor.aot
            full = actor(o)
            actor.aot = None
            eager = actor(o)
            actor.aot = package
            torch.testing.assert_close(full, eager, rtol=1e-4, atol=1e-4)
    assert 5 <= deficits < len(obs)  # the repulsion's rows and the others were both compared


def test_policy_rollouts_through_the_actor_package_are_the_eager_ones(policy27, robot27,
                                                                      monkeypatch):
    """Single-pair rollouts (until still) with and without the package: the same final
    configurations to 1e-4 rad and the same verdicts."""
    from kin_train.goals import generate_goal_set
    from kin_train.rollout import rollout

    monkeypatch.setattr(aot, "load_policy_step", lambda actor, env: None)  # the actor's alone
    pairs = generate_goal_set(robot27, 6, 4242)
    package = policy27.actor.aot
    for i in range(6):
        q, goals = pairs["q_start"][i:i + 1], pairs["goals"][i:i + 1]
        policy27.actor.aot = package
        a = rollout(policy27, q, goals, until_still=True)
        policy27.actor.aot = None
        b = rollout(policy27, q, goals, until_still=True)
        policy27.actor.aot = package
        n = min(a.q.shape[0], b.q.shape[0])
        torch.testing.assert_close(a.q[n - 1], b.q[n - 1], rtol=0, atol=1e-4)
        assert bool((a.collided | a.unstable).any()) == bool((b.collided | b.unstable).any())
        assert bool((a.dist[-1] < 0.01).all()) == bool((b.dist[-1] < 0.01).all())


def test_the_actor_package_is_used_only_where_it_fits(policy27, monkeypatch):
    """One float32 observation without gradient; not two rows, a gradient, autocast or a
    float64 actor; another policy's weights have another package file."""
    import copy

    actor = policy27.actor
    calls = []
    real = actor.aot
    monkeypatch.setattr(actor, "aot", lambda o: calls.append(1) or real(o))
    obs = torch.zeros(1, 30)
    with torch.no_grad():
        actor(obs)
        assert calls == [1]
        actor(torch.zeros(2, 30))
        actor.matmul_dtype = torch.bfloat16
        actor(obs)
        actor.matmul_dtype = None
    actor(obs.requires_grad_(True))
    assert calls == [1]
    other = copy.deepcopy(actor)
    with torch.no_grad():
        other.net[0].bias += 1e-3
    assert aot.actor_path(other) != aot.actor_path(actor)
    assert aot.actor_path(other).name.startswith("humanoid27-actor-")
    other = copy.deepcopy(actor)
    other.spec = dataclasses.replace(other.spec, dls_gate_gain=0.25)
    assert aot.actor_path(other) != aot.actor_path(actor)


@pytest.fixture(scope="module")
def policy_step27(policy27, robot27):
    """The shipped policy's step in the rollouts' one environment (built if missing, ~90 s)."""
    env = ReachEnv(EnvConfig(num_envs=1, auto_reset=False, pool_size=0),
                   model=KinematicModel(robot27))
    aot.build_policy_step(policy27.actor, env)
    step = aot.load_policy_step(policy27.actor, env)
    assert step is not None
    return env, aot._loader(aot.policy_step_path(policy27.actor, env))


def test_the_policy_step_package_is_the_actor_then_the_step(policy27, policy_step27):
    """On random valid states, states near a collision and the pelvis cut, the package's
    action is the actor's before its repulsion, its step the env's step with that action, its
    deficit the actor's screen at the configuration reached (float32 rounding); a parked row
    takes a zero action; `within` and the stillness bound give arrived and done."""
    from tests.poses import PELVIS_CUT_Q

    env, loader = policy_step27
    actor = policy27.actor
    g = torch.Generator().manual_seed(9)
    lo, hi = env.model.lower, env.model.upper
    qs = [lo + (hi - lo) * torch.rand(1, 13, generator=g) for _ in range(60)]
    qs += [torch.as_tensor(x, dtype=torch.float32).reshape(1, 13) for x in (COLLIDE,
                                                                            PELVIS_CUT_Q)]
    no, yes = torch.zeros(1, dtype=torch.bool), torch.ones(1, dtype=torch.bool)
    deficits = 0
    with torch.no_grad():
        for q in qs:
            goals = env.model(q).hands + 0.3 * torch.randn(1, 2, 3, generator=g)
            obs = env.set_state(q, goals)
            flat = loader.run([env.q, obs, env.goals, env.t, env.episode_return, no, no,
                               torch.tensor(-1.0)])
            *out, action, deficit, arrived, done = flat
            a_ref, s_ref = actor.step_for_export(obs)
            torch.testing.assert_close(action, a_ref, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(deficit, s_ref, rtol=1e-4, atol=5e-5)
            ref = env._transition_tensors(q, action, goals)
            got = aot._unflatten(out)
            torch.testing.assert_close(got[0], ref[0], rtol=0, atol=1e-6)  # q
            for f in ("hands", "margin", "pair_depth"):
                torch.testing.assert_close(getattr(got[1], f), getattr(ref[1], f), rtol=1e-5,
                                           atol=5e-5)
            assert torch.equal(got[3], ref[3]) and torch.equal(got[4], ref[4])  # flags
            torch.testing.assert_close(got[6], ref[6], rtol=1e-5, atol=1e-3)  # reward
            assert not bool(arrived) and bool(done) == bool((got[0] - q).abs().max() <= 1e-5)
            deficits += int(s_ref > 0)
            parked = loader.run([env.q, obs, env.goals, env.t, env.episode_return, yes, no,
                                 torch.tensor(10.0)])
            assert not parked[-4].any() and torch.equal(parked[0], q)  # zero action: stays
            assert bool(parked[-2]) and bool(parked[-1])  # within 10 m: arrived, done
    assert 2 <= deficits < len(qs)  # rows where the repulsion acts and others were compared


def test_policy_rollouts_through_the_policy_step_are_the_stepwise_ones(policy27, robot27,
                                                                        policy_step27,
                                                                        monkeypatch):
    """Single-pair rollouts as the solvers run them (until still or within 1 mm; with the
    shield, without the repulsion, as `hybrid`) through the policy step and step by step:
    the same number of steps, the same final configurations to 1e-4 rad and the same
    verdicts; the step hands over to the actor's own output where the repulsion acts."""
    from kin_train.goals import generate_goal_set
    from kin_train.rollout import rollout
    from tests.poses import GOALS, PELVIS_CUT_Q

    pairs = generate_goal_set(robot27, 8, 4343)
    starts = [pairs["q_start"][i:i + 1] for i in range(8)] + [PELVIS_CUT_Q[None]]
    goals = [pairs["goals"][i:i + 1] for i in range(8)] + [GOALS[None]]
    real = aot.load_policy_step
    calls = {"fused": 0, "handed over": 0}

    def counting(actor, env):
        step = real(actor, env)
        assert step is not None

        def wrapped(*args):
            out = step(*args)
            calls["fused" if out is not None else "handed over"] += 1
            return out
        return wrapped

    actor = policy27.actor
    for shield in (False, True):
        actor.repel_enabled = not shield
        for q, g in zip(starts, goals, strict=True):
            monkeypatch.setattr(aot, "load_policy_step", counting)
            a = rollout(policy27, q, g, until_still=True, until_within=1e-3, shield=shield)
            monkeypatch.setattr(aot, "load_policy_step", lambda actor, env: None)
            b = rollout(policy27, q, g, until_still=True, until_within=1e-3, shield=shield)
            assert a.q.shape == b.q.shape
            torch.testing.assert_close(a.q[-1], b.q[-1], rtol=0, atol=1e-4)
            assert torch.equal(a.collided | a.unstable, b.collided | b.unstable)
            assert torch.equal(a.shielded, b.shielded)
            assert bool((a.dist[-1] < 0.01).all()) == bool((b.dist[-1] < 0.01).all())
    actor.repel_enabled = True
    assert calls["fused"] > 100 and calls["handed over"] >= 1, calls


@pytest.mark.parametrize("name", ["policy", "hybrid"])
def test_small_batches_one_pair_at_a_time_are_the_batch(name, policy_step27, robot27):
    """A solver rolls a small batch out one pair after the other through the policy step:
    the same final configurations (1e-4 rad) and successes as the eager batch, and each
    pair's path padded with its last configuration to the longest."""
    from kin_train.goals import generate_goal_set
    from kin_train.solvers import make_solver

    pairs = generate_goal_set(robot27, 5, 5151)
    # float32 matmuls in the batch too ("auto" gives batches bfloat16 where it is native)
    solver = make_solver(name, robot27, matmul="float32")
    assert solver.one_pair_compiled and solver.one_at_a_time >= 5
    rows = solver.solve(pairs["q_start"], pairs["goals"])
    assert rows.info["one_at_a_time"]
    solver.one_at_a_time = 0
    batch = solver.solve(pairs["q_start"], pairs["goals"])
    assert "one_at_a_time" not in batch.info
    torch.testing.assert_close(rows.q_path[-1], batch.q_path[-1], rtol=0, atol=1e-4)
    goals = torch.as_tensor(pairs["goals"])
    for result in (rows, batch):
        assert torch.isfinite(result.q_path).all()
    model = solver.model64
    within = [(model(r.q_path[-1]).hands - goals).norm(dim=-1).amax(-1) < 0.01
              for r in (rows, batch)]
    assert torch.equal(*within)
    if name == "policy":  # a pair that stopped early stands still to the end of the path
        single = make_solver(name, robot27, matmul="float32").solve(pairs["q_start"][:1],
                                                                   pairs["goals"][:1])
        t = single.q_path.shape[0]
        assert t < rows.q_path.shape[0]
        torch.testing.assert_close(rows.q_path[:t, 0], single.q_path[:, 0], rtol=0, atol=0)
        assert (rows.q_path[t:, 0] == single.q_path[-1, 0]).all()
