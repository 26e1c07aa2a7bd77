"""The Gymnasium interface: registered ids, Gymnasium's and Stable-Baselines3's checkers, seeding,
the vector env against a SyncVectorEnv of single envs, autoreset modes, reset options, invalid
input, the goal-conditioned variant, rendering and Gymnasium's vector wrappers."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env as gym_check_env
from gymnasium.utils.passive_env_checker import check_obs
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from kin_train.env import derived_kappa
from kin_train.gym_env import (
    ENV_ID,
    GOAL_ENV_ID,
    HumanoidMultiIKEnv,
    HumanoidMultiIKGoalEnv,
    HumanoidMultiIKVectorEnv,
    position_bound,
)
from kin_train.sampling import sample_valid, uniform_configurations


@pytest.fixture(scope="module")
def pairs(model64):
    """Valid starts with their hands and spine points, and valid goal pairs (float64)."""
    g = torch.Generator().manual_seed(11)
    q, hands, spine = sample_valid(model64, 8, g, 0.01)
    _, goals, _ = sample_valid(model64, 8, g, 0.01)
    return q.numpy(), hands.numpy(), spine.numpy(), goals.numpy()


def _rollout(env, seed, steps, actions_seed=0):
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(actions_seed)
    out = [obs]
    for _ in range(steps):
        obs, r, term, trunc, info = env.step(rng.uniform(-0.3, 0.3, env.action_space.shape)
                                             .astype(np.float32))
        out.append((obs, r, term, trunc, info))
        if term or trunc:
            obs, _ = env.reset()
            out.append(obs)
    return out


def test_ids_are_registered_for_make_and_make_vec():
    env = gym.make(ENV_ID)
    assert isinstance(env.unwrapped, HumanoidMultiIKEnv) and isinstance(env.unwrapped, gym.Env)
    assert env.observation_space.shape == (30,) and env.action_space.shape == (13,)
    assert isinstance(gym.make(GOAL_ENV_ID).unwrapped, HumanoidMultiIKGoalEnv)
    assert isinstance(gym.make("kin_train.gym_env:HumanoidMultiIK-v0").unwrapped,
                      HumanoidMultiIKEnv)
    vec = gym.make_vec(ENV_ID, num_envs=3)
    assert isinstance(vec, HumanoidMultiIKVectorEnv) and vec.num_envs == 3
    assert vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert vec.observation_space.shape == (3, 30) and vec.action_space.shape == (3, 13)
    sync = gym.make_vec(ENV_ID, num_envs=2, vectorization_mode="sync")
    assert isinstance(sync, SyncVectorEnv)
    assert sync.single_observation_space == vec.single_observation_space
    assert gym.make_vec(ENV_ID, num_envs=2, autoreset_mode="SameStep").metadata[
        "autoreset_mode"] == AutoresetMode.SAME_STEP


@pytest.mark.parametrize("env_id", [ENV_ID, GOAL_ENV_ID])
def test_gymnasium_and_sb3_checkers_pass(env_id):
    """Gymnasium's check_env (reset seeding, step determinism, spaces, data not reused) and
    Stable-Baselines3's, without a warning. SB3's checker calls compute_reward on the object
    it is given, which Gymnasium 1.x wrappers do not forward, so a goal env is checked
    unwrapped (SB3's HER itself reaches it through get_wrapper_attr)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(gym.make(env_id).unwrapped)
        gym_check_env(gym.make(env_id, render_mode="rgb_array").unwrapped,
                      skip_render_check=False)
        sb3_check_env(gym.make(env_id).unwrapped)
        if env_id == ENV_ID:
            sb3_check_env(gym.make(env_id))


def test_seeded_episodes_are_deterministic():
    env = gym.make(ENV_ID, episode_length=12)
    a, b = _rollout(env, 5, 30), _rollout(env, 5, 30)
    c = _rollout(env, 6, 30)
    for x, y in zip(a, b, strict=True):
        assert gym.utils.env_checker.data_equivalence(x, y, exact=True)
    assert not np.array_equal(a[0], c[0])
    check_obs(a[0], env.observation_space, "reset")


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_vector_env_equals_a_sync_vector_env_of_single_envs(mode, robot27):
    """Batched and one by one: the same observations, rewards, flags and info (keys, `_key`
    masks, `final_obs`/`final_info` in SAME_STEP) from list seeds, over episodes that end by
    time-out and by violation (full-speed random actions) and restart."""
    n, kw = 4, dict(robot=robot27, episode_length=6)
    vec = HumanoidMultiIKVectorEnv(n, autoreset_mode=mode, **kw)
    ref = SyncVectorEnv([lambda: HumanoidMultiIKEnv(**kw)] * n, autoreset_mode=mode)
    seeds = [3, 5, 7, 9]
    o1, i1 = vec.reset(seed=seeds)
    o2, i2 = ref.reset(seed=seeds)
    np.testing.assert_allclose(o1, o2, atol=1e-5)
    assert i1 == i2 == {}
    rng = np.random.default_rng(1)
    ends = np.zeros(2, dtype=int)
    for _ in range(16):
        a = rng.uniform(-1, 1, (n, 13)).astype(np.float32)
        s1, s2 = vec.step(a), ref.step(a)
        np.testing.assert_allclose(s1[0], s2[0], atol=1e-5)
        np.testing.assert_allclose(s1[1], s2[1], rtol=1e-4, atol=1e-4)
        assert s1[1].dtype == s2[1].dtype == np.float64 and s1[0].dtype == np.float32
        np.testing.assert_array_equal(s1[2], s2[2])
        np.testing.assert_array_equal(s1[3], s2[3])
        ends += [s1[2].sum(), s1[3].sum()]
        _assert_infos_close(s1[4], s2[4])
    assert ends.min() >= 1  # terminations and truncations both seen
    check_obs(s1[0], vec.observation_space, "step")


def _assert_infos_close(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        if isinstance(a[k], dict):
            _assert_infos_close(a[k], b[k])
        elif a[k].dtype == object:  # final_obs: one observation per finished env, else None
            for x, y in zip(a[k], b[k], strict=True):
                assert (x is None) == (y is None)
                if x is not None:
                    np.testing.assert_allclose(x, y, atol=1e-5)
        elif a[k].dtype == bool:
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        else:
            assert a[k].dtype == b[k].dtype, k
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-4, err_msg=k)


def test_next_step_restarts_a_finished_env_on_the_following_step(robot27):
    """NEXT_STEP: the step after a time-out returns the new episode's first observation with
    reward 0, no flags and no info (as a SyncVectorEnv does); the action is ignored."""
    vec = HumanoidMultiIKVectorEnv(2, robot=robot27, episode_length=3)
    vec.reset(seed=0)
    a = np.zeros((2, 13), np.float32)
    for _ in range(3):
        last, r, term, trunc, info = vec.step(a)
    assert trunc.all() and not term.any() and info["_is_success"].all()
    obs, r, term, trunc, info = vec.step(np.ones((2, 13), np.float32))
    assert (r == 0).all() and not (term | trunc).any() and info == {}
    assert not np.allclose(obs[:, 19:25], last[:, 19:25])  # new goals
    assert np.all(obs[:, 26] == 0) and np.all(obs[:, 25] == 0)  # a valid start
    obs2, r, *_ = vec.step(a)
    assert (r != 0).all()
    np.testing.assert_allclose(obs2[:, :13], obs[:, :13], atol=1e-6)  # zero velocity: stays


def test_disabled_mode_resets_by_mask_only(robot27):
    vec = HumanoidMultiIKVectorEnv(3, robot=robot27, autoreset_mode="Disabled", episode_length=2)
    obs0, _ = vec.reset(seed=[1, 2, 3])
    a = np.zeros((3, 13), np.float32)
    vec.step(a)
    obs, _, _, trunc, _ = vec.step(a)
    assert trunc.all()
    with pytest.raises(RuntimeError, match="reset_mask"):
        vec.step(a)
    mask = np.array([True, False, True])
    new, _ = vec.reset(seed=[7, None, 8], options={"reset_mask": mask})
    np.testing.assert_array_equal(new[1], obs[1])
    assert not np.allclose(new[0], obs[0])
    for bad in (np.zeros(3, bool), np.ones(2, bool), [True, False, True], np.ones(3, int)):
        with pytest.raises(ValueError, match="reset_mask"):
            vec.reset(options={"reset_mask": bad})
    with pytest.raises(RuntimeError, match="reset_mask"):
        vec.step(a)  # env 1 is still finished
    vec.reset(options={"reset_mask": np.array([False, True, False])})
    vec.step(a)


def test_list_seeds_seed_each_env_as_a_single_env(robot27):
    vec = HumanoidMultiIKVectorEnv(3, robot=robot27)
    single = HumanoidMultiIKEnv(robot=robot27)
    obs, _ = vec.reset(seed=[4, None, 6])
    np.testing.assert_allclose(obs[0], single.reset(seed=4)[0], atol=1e-5)
    np.testing.assert_allclose(obs[2], single.reset(seed=6)[0], atol=1e-5)
    np.testing.assert_array_equal(vec.reset(seed=10)[0], vec.reset(seed=[10, 11, 12])[0])
    for bad in ([1, 2], [1, 2, "x"], 1.5):
        with pytest.raises(ValueError, match="seed"):
            vec.reset(seed=bad)


def test_invalid_actions_are_rejected(robot27):
    env = HumanoidMultiIKEnv(robot=robot27)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(13, np.float32))
    env.reset(seed=0)
    for bad, match in ((np.full(13, np.nan), "NaN"), (np.r_[np.zeros(12), np.inf], "NaN or inf"),
                       (np.zeros(12), "shape"), (np.zeros((1, 13)), "shape"),
                       (np.array(["a"] * 13), "numeric")):
        with pytest.raises(ValueError, match=match):
            env.step(bad)
    obs, *_ = env.step(np.full(13, 5.0))  # finite values beyond [-1, 1] are clipped
    check_obs(obs, env.observation_space, "step")
    vec = HumanoidMultiIKVectorEnv(2, robot=robot27)
    vec.reset(seed=0)
    a = np.zeros((2, 13))
    a[1, 4] = np.nan
    with pytest.raises(ValueError, match=r"NaN or inf \(first at index \[1, 4\]\)"):
        vec.step(a)
    with pytest.raises(ValueError, match=r"shape \(2, 13\)"):
        vec.step(np.zeros(13))


def test_reset_options_fix_the_start_and_goals(robot27, model64, pairs):
    q, hands, spine, goals = pairs
    env = HumanoidMultiIKEnv(robot=robot27, dtype="float64")
    obs, _ = env.reset(seed=0, options={"q_start": q[0], "goals": goals[0]})
    expect = np.concatenate([q[0], hands[0].ravel(), goals[0].ravel(), [0, 0], spine[0]])
    np.testing.assert_allclose(obs, expect, atol=1e-6)
    obs, r, term, trunc, info = env.step(np.zeros(13))
    np.testing.assert_allclose(info["dist"], np.linalg.norm(hands[0] - goals[0], axis=-1),
                               atol=1e-6)
    assert r == pytest.approx(-10.0 * info["dist"].sum(), rel=1e-6) and not (term or trunc)
    # only the goals (start drawn), only the start (goals drawn)
    assert np.allclose(env.reset(options={"goals": goals[1]})[0][19:25], goals[1].ravel())
    assert np.allclose(env.reset(options={"q_start": q[2]})[0][:13], q[2])
    # goals at the start's own hands: reached, the success reward 2 beta
    env.reset(options={"q_start": q[3], "goals": hands[3]})
    _, r, _, _, info = env.step(np.zeros(13))
    assert info["is_success"] and r == pytest.approx(20.0)
    # the vector env takes one row per env
    vec = HumanoidMultiIKVectorEnv(2, robot=robot27, dtype="float64")
    obs, _ = vec.reset(seed=1, options={"q_start": q[:2], "goals": goals[:2]})
    np.testing.assert_allclose(obs[:, 19:25], goals[:2].reshape(2, 6), atol=1e-6)
    colliding = uniform_configurations(model64, 256, torch.Generator().manual_seed(0))
    bad_q = colliding[~model64(colliding).valid(0.01)][0].numpy()
    out_of_limits = q[0].copy()
    out_of_limits[3] = robot27.upper[3] + 0.1
    for options, match in (({"q_start": bad_q}, "not a valid start"),
                           ({"q_start": out_of_limits}, "outside its limits"),
                           ({"goals": np.full((2, 3), 5.0)}, "beyond the robot's reach"),
                           ({"goals": np.full((2, 3), np.nan)}, "NaN"),
                           ({"q_start": q[0][:12]}, "shape"),
                           ({"goal": goals[0]}, "unknown key")):
        with pytest.raises(ValueError, match=match):
            env.reset(options=options)
    with pytest.raises(ValueError, match=r"shape \(2, 13\)"):
        vec.reset(options={"q_start": q[0]})


def test_goal_env_reward_is_compute_reward_of_its_observation(robot27):
    env = HumanoidMultiIKGoalEnv(robot=robot27)
    obs, _ = env.reset(seed=2)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"}
    assert obs["observation"].shape == (18,) and obs["desired_goal"].shape == (6,)
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 13).astype(np.float32))
        assert r == env.compute_reward(obs["achieved_goal"], obs["desired_goal"], info)
        if term or trunc:
            break
    both = np.stack([obs["achieved_goal"]] * 3)
    desired = np.stack([obs["achieved_goal"], obs["desired_goal"], obs["desired_goal"]])
    valid = {"collided": False, "unstable": False}
    r = env.compute_reward(both, desired, [valid, valid, {"collided": True, "unstable": False}])
    dist = np.linalg.norm((both[1].astype(np.float64) - desired[1]).reshape(2, 3), axis=-1)
    assert r.shape == (3,) and r[0] == pytest.approx(20.0)  # relabelled: both hands reached
    assert r[1] == pytest.approx(-10.0 * dist.sum() + (dist < 0.01).sum(), rel=1e-9)
    assert r[2] == pytest.approx(-2 * env.kappa + (dist < 0.01).sum())
    vec = gym.make_vec(GOAL_ENV_ID, num_envs=2, robot=robot27)
    vobs, _ = vec.reset(seed=[2, 3])
    np.testing.assert_allclose(vobs["desired_goal"][0], env.reset(seed=2)[0]["desired_goal"],
                               atol=1e-6)


def test_kappa_and_kwargs(robot27):
    env = gym.make(ENV_ID, robot=robot27).unwrapped
    assert env.kappa == pytest.approx(derived_kappa(env.config, robot27))
    assert gym.make(ENV_ID, robot=robot27, kappa=5.0, episode_length=20).unwrapped.kappa == 5.0
    with pytest.raises(TypeError, match="pool_size"):
        HumanoidMultiIKEnv(robot=robot27, pool_size=3)
    with pytest.raises(ValueError, match="render_mode"):
        HumanoidMultiIKEnv(robot=robot27, render_mode="human")
    with pytest.raises(ValueError, match="autoreset_mode"):
        HumanoidMultiIKVectorEnv(2, robot=robot27, autoreset_mode="sometimes")


def test_other_robots_by_name_and_config_path():
    """unitree_g1 (17 joints, 1.3 m tall): its spaces, and observations inside them."""
    import robot

    env = gym.make(ENV_ID, robot=str(robot.config_path("unitree_g1")), episode_length=15)
    assert env.observation_space.shape == (34,) and env.action_space.shape == (17,)
    b = position_bound(env.unwrapped.robot)
    assert b > 1.6 and np.allclose(env.observation_space.high[17:20], b)
    obs, _ = env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(20):
        obs, r, term, trunc, _ = env.step(env.action_space.sample())
        check_obs(obs, env.observation_space, "step")
        if term or trunc:
            obs, _ = env.reset()


def test_render_is_a_picture_of_the_robot_and_its_goals(robot27, pairs):
    q, _, _, goals = pairs
    env = gym.make(ENV_ID, robot=robot27, render_mode="rgb_array")
    env.reset(seed=0, options={"q_start": q[0], "goals": goals[0]})
    a = env.render()
    assert a.shape == (360, 360, 3) and a.dtype == np.uint8 and a.std() > 10
    env.reset(options={"q_start": q[1], "goals": goals[1]})
    assert np.abs(env.render().astype(int) - a).sum() > 0
    red = (a[..., 0] > 180) & (a[..., 1] < 90) & (a[..., 2] < 90)
    assert red.sum() > 10  # the left goal's star
    with pytest.warns(UserWarning, match="render_mode"):
        assert gym.make(ENV_ID, robot=robot27).unwrapped.render() is None
    vec = HumanoidMultiIKVectorEnv(2, robot=robot27, render_mode="rgb_array")
    vec.reset(seed=0)
    frames = vec.render()
    assert len(frames) == 2 and frames[0].shape == (360, 360, 3)
    vec.close()


def test_gymnasium_vector_wrappers_run_over_the_vector_env(robot27):
    """NormalizeObservation, RecordEpisodeStatistics and ClipAction (NEXT_STEP), and episode
    statistics in SAME_STEP: the recorded returns are the sums of the step rewards."""
    from gymnasium.wrappers.vector import (
        ClipAction,
        FlattenObservation,
        NormalizeObservation,
        RecordEpisodeStatistics,
    )

    for mode in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
        vec = HumanoidMultiIKVectorEnv(3, robot=robot27, autoreset_mode=mode, episode_length=4)
        env = RecordEpisodeStatistics(ClipAction(vec))
        if mode == AutoresetMode.NEXT_STEP:
            env = NormalizeObservation(FlattenObservation(env))
        obs, _ = env.reset(seed=[0, 1, 2])
        returns = np.zeros(3)
        seen = 0
        for _ in range(10):
            obs, r, term, trunc, info = env.step(np.full((3, 13), 2.0, np.float32))
            returns += r
            if "episode" in info:
                done = info["_episode"]
                np.testing.assert_allclose(info["episode"]["r"][done], returns[done], rtol=1e-5)
                returns[done] = 0.0
                seen += done.sum()
        assert seen >= 3 and np.isfinite(obs).all()
    with pytest.raises(ValueError, match="NEXT_STEP"):
        NormalizeObservation(HumanoidMultiIKVectorEnv(2, robot=robot27, autoreset_mode="SameStep"))
