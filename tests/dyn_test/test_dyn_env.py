"""The dynamic reach environment: standing, self-collision, falls, observation, determinism."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

import robot
from dyn_test.env import DynConfig, make_environment
from dyn_test.episode import run_episode
from dyn_test.scripted import JointTargetPolicy, ZeroPolicy
from kin_train.env import EnvConfig, ReachEnv
from kin_train.model import KinematicModel
from kin_train.observation import obs_dim
from tests.poses import GOALS, pose

R27 = robot.load_robot("humanoid27")

J = list(R27.controlled)


def test_zero_velocity_keeps_the_robot_standing_for_5_s(dyn_env):
    env, task = dyn_env
    steps = int(round(5.0 / R27.control_dt))
    r = run_episode(env, task, ZeroPolicy(), R27.q_standing, GOALS, steps=steps)
    assert r.steps == steps and not r.fell and not r.diverged
    assert not r.unstable.any() and not r.collided.any()
    assert r.cop_margin.min() > 0.05  # the CoP stays near the middle of the feet
    assert np.all(r.base_height > 0.43) and r.base_tilt.max() < 0.01
    assert r.slip.max() < 1e-3
    assert np.abs(r.hands - r.hands[0]).max() < 1e-3  # the pose is held
    held_joints = R27.joint_groups["held"]
    legs = [env.physics.model.ptr.joint(n).qposadr[0] for n in held_joints]
    held = np.array([R27.standing[n] for n in held_joints])
    assert np.abs(r.qpos[:, legs] - held).max() < 0.01


def test_forearm_driven_into_the_torso_is_a_self_collision(dyn_env):
    env, task = dyn_env
    target = pose(l_shoulder_y=-0.3, l_shoulder_x=-0.3, l_elbow_y=-2.2)
    r = run_episode(env, task, JointTargetPolicy(R27, target, speed=0.3), R27.q_standing,
                    GOALS, steps=40)
    assert not r.collided[0]  # the start is free
    assert r.collided.any() and not r.fell
    torso = {"pelvis", "abdomen", "spine", "chest"}
    assert any((a in torso) != (b in torso) and {a, b} & {"l_forearm", "l_upper_arm"}
               for a, b in r.collision_pairs), r.collision_pairs
    assert r.collision_depth.max() > 0
    assert not r.success and "self-collision" in r.failure


def test_torso_leaning_far_forward_is_a_fall_or_instability(dyn_env):
    env, task = dyn_env
    target = pose(abs_y=0.9, bust_y=0.7, l_shoulder_y=-1.6, r_shoulder_y=-1.6)
    r = run_episode(env, task, JointTargetPolicy(R27, target, speed=1.0), R27.q_standing,
                    GOALS, steps=60)
    assert not r.unstable[0]
    assert r.fell or r.unstable.any()
    assert r.cop_margin.min() < EnvConfig().min_margin
    assert not r.success


def test_fall_is_detected_and_ends_the_episode(dyn_env):
    """A hard, fast lean past the toes topples the robot: reported as a fall."""
    env, task = dyn_env
    target = pose(abs_y=0.9, bust_y=0.7, l_shoulder_y=-3.0, r_shoulder_y=-3.0)
    r = run_episode(env, task, JointTargetPolicy(R27, target, speed=1.0, gain=1.0),
                    R27.q_standing, GOALS, steps=80)
    assert r.fell and r.fall_step is not None and r.steps == r.fall_step < 80
    assert r.failure == "fell"


def test_observation_equals_the_kinematic_envs_at_the_same_state(dyn_env, model64):
    """After settling, the MuJoCo observation equals kin_train's env set to the measured joint
    angles: same layout and code path; hands and spine agree up to the stance's sag."""
    env, task = dyn_env
    q0 = pose(abs_y=0.2, l_shoulder_y=-0.8, r_shoulder_x=-0.6, r_elbow_y=-1.0)
    task.set_episode(q0, GOALS)
    obs = env.reset().observation["observation"]
    assert obs.shape == (obs_dim(13),)
    kin = ReachEnv(EnvConfig(num_envs=1, pool_size=8), model=model64)
    q_meas = torch.as_tensor(obs[:13])[None]
    ref = kin.set_state(q_meas, torch.as_tensor(GOALS)[None])[0].numpy()
    np.testing.assert_array_equal(obs[:13], ref[:13])
    np.testing.assert_allclose(obs[13:19], ref[13:19], atol=2e-3)  # hands
    np.testing.assert_array_equal(obs[19:25], ref[19:25])  # goals
    assert obs[25] == ref[25] == 0.0 and obs[26] == ref[26] == 0.0  # flags
    np.testing.assert_allclose(obs[27:30], ref[27:30], atol=2e-3)  # spine top
    # the hands in the observation are MuJoCo's hand sites (to rounding)
    d = env.physics.data.ptr
    m = env.physics.model.ptr
    hands = d.site_xpos[[m.site(f).id for f in ("hand_left", "hand_right")]].reshape(6)
    np.testing.assert_allclose(obs[13:19], hands, atol=1e-12)


def test_stability_flag_agrees_with_the_kinematic_env_near_the_edge(dyn_env, model64):
    """A lean whose quasi-static ZMP is inside the polygon but closer than min_margin to its
    edge stands, and both environments flag it unstable."""
    env, task = dyn_env
    q0 = pose(abs_y=0.75, bust_y=0.3, l_shoulder_y=-1.5, r_shoulder_y=-1.5)
    margin = float(model64(torch.as_tensor(q0)[None]).margin[0])
    assert 0.0 < margin < EnvConfig().min_margin
    r = run_episode(env, task, ZeroPolicy(), q0, GOALS, steps=10)
    assert not r.fell
    assert r.unstable.all()
    kin = ReachEnv(EnvConfig(num_envs=1, pool_size=8), model=model64)
    ref = kin.set_state(torch.as_tensor(r.q[-1])[None], torch.as_tensor(GOALS)[None])[0]
    assert ref[26] == 1.0


def test_cop_equals_momentum_balance(dyn_env):
    """The period-mean CoP from foot contact forces equals the one from the robot's momentum
    balance (ground moment = dL/dt + gravity moment), an independent computation."""
    from dyn_test.env import SubstepMonitor

    env, task = dyn_env
    m = env.physics.model.ptr
    d = env.physics.data.ptr
    root = m.body(R27.base_link).id
    M = m.body_subtreemass[root]
    g = -m.opt.gravity[2]

    class Recording(SubstepMonitor):  # also records the CoM at every substep
        def reset(self):
            super().reset()
            self.coms = []

        def __call__(self, data):
            super().__call__(data)
            self.coms.append(data.subtree_com[root].copy())

    def momentum():
        mujoco.mj_subtreeVel(m, d)
        c, v = d.subtree_com[root].copy(), d.subtree_linvel[root].copy()
        return M * v, d.subtree_angmom[root] + np.cross(c, M * v)

    original = env.physics.monitor
    recording = Recording(original.model, original.idx, original.sets)
    target = pose(abs_y=0.5, abs_x=0.3, l_shoulder_y=-1.2, r_shoulder_y=-0.6)
    policy = JointTargetPolicy(R27, target, speed=0.5)
    task.set_episode(R27.q_standing, GOALS)
    env.physics.monitor = recording
    try:
        ts = env.reset()
        moved = 0.0
        for _ in range(12):
            P0, L0 = momentum()
            ts = env.step(policy(torch.as_tensor(ts.observation["observation"])[None])[0].numpy())
            P1, L1 = momentum()
            T = m.opt.timestep * len(recording.coms)
            fz = (P1[2] - P0[2]) / T + M * g
            gravity = np.mean([np.cross(c, [0.0, 0.0, -M * g]) for c in recording.coms], axis=0)
            tau = (L1 - L0) / T - gravity  # moment of the ground forces about the origin
            cop_momentum = np.array([-tau[1], tau[0]]) / fz
            np.testing.assert_allclose(task.record.cop, cop_momentum, atol=5e-4)
            moved = max(moved, np.linalg.norm(task.record.cop - recording.coms[-1][:2]))
    finally:
        env.physics.monitor = original
    assert moved > 5e-3  # the motion was dynamic: the CoP left the CoM's projection


def test_same_seed_same_episode_and_seed_matters(kin_pairs):
    cfg = DynConfig(start_noise=0.02)
    q0, policy = pose(l_shoulder_y=-0.5), JointTargetPolicy(R27, pose(l_shoulder_y=-1.0), speed=0.5)

    def run(seed):
        env, task = make_environment(R27, cfg, seed=seed, pairs=kin_pairs)
        return run_episode(env, task, policy, q0, GOALS, steps=20)

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a.qpos, b.qpos)
    np.testing.assert_array_equal(a.cop, b.cop)
    assert not np.array_equal(a.qpos, c.qpos)


def test_diverging_simulation_is_a_failed_episode_not_a_crash(dyn_env):
    env, task = dyn_env
    d = env.physics.data.ptr

    def exploding(obs):
        d.qvel[:] = 1e12  # a blown-up state, as a diverging simulation produces
        return torch.zeros(1, 13)

    r = run_episode(env, task, exploding, R27.q_standing, GOALS, steps=5)
    assert r.diverged and not r.success and r.failure == "diverged"
    assert r.divergence

    r = run_episode(env, task, lambda obs: torch.full((1, 13), float("nan")),
                    R27.q_standing, GOALS, steps=5)
    assert r.diverged and not r.success
    # the environment is usable again afterwards
    r = run_episode(env, task, ZeroPolicy(), R27.q_standing, GOALS, steps=3)
    assert r.completed and not r.fell


def test_velocity_controller_integrates_like_the_kinematic_env(dyn_env, model64):
    env, task = dyn_env
    kin = ReachEnv(EnvConfig(num_envs=1, pool_size=8), model=model64)
    rng = np.random.default_rng(0)
    q = R27.q_standing.copy()
    for _ in range(5):
        a = rng.uniform(-1.5, 1.5, 13)
        ours = task.integrate(q, a)
        theirs = kin.integrate(torch.as_tensor(q)[None], torch.as_tensor(a)[None])[0].numpy()
        np.testing.assert_allclose(ours, theirs, atol=1e-12)
        q = ours


def test_jacobian_controller_reaches_a_gentle_goal_under_dynamics(dyn_env, model64):
    """End to end: closed-loop IK on the observed hands reaches both goals within 1 cm under
    dynamics, standing and collision-free."""
    from dyn_test.scripted import JacobianPolicy

    env, task = dyn_env
    q_goal = pose(l_shoulder_y=-0.6, l_elbow_y=-0.6, r_shoulder_y=-0.3, r_shoulder_x=-0.4)
    goals = model64(torch.as_tensor(q_goal)[None]).hands[0].numpy()
    policy = JacobianPolicy(R27, gain=0.1, max_action=0.1, model=model64)
    r = run_episode(env, task, policy, R27.q_standing, goals, steps=80)
    assert r.success, (r.failure, r.final_error)
    assert r.final_error.max() < 2e-3 and r.dist[0].min() > 0.05


def test_commanded_zmp_static_steady_and_onset(scene, model64):
    """The rigid-stance ZMP of a commanded motion: the quasi-static ZMP when still or moving
    steadily; at a velocity step of the torso pitch it moves against the pitch (reaction),
    in proportion to the step."""
    from dyn_test.analysis import CommandedZMP

    cz = CommandedZMP(scene)
    q0 = pose(abs_y=0.3, l_shoulder_y=-0.7)
    still = np.repeat(q0[None], 4, axis=0)
    zmp, margin = cz(still)
    kin = model64(torch.as_tensor(still))
    np.testing.assert_allclose(zmp, kin.zmp.numpy(), atol=1e-9)
    np.testing.assert_allclose(margin, kin.margin.numpy(), atol=1e-9)

    def onset(speed):
        traj = np.repeat(q0[None], 6, axis=0)
        traj[1:, J.index("abs_y")] += speed * R27.control_dt * np.arange(1, 6)
        return traj, cz(traj)[0]

    traj, z1 = onset(0.2)
    _, z2 = onset(0.4)
    quasi = model64(torch.as_tensor(traj)).zmp.numpy()
    shift1 = z1[1] - quasi[1]
    assert shift1[0] < -5e-3  # the torso pitches forward: the CoP moves back
    quasi2 = model64(torch.as_tensor(onset(0.4)[0])).zmp.numpy()
    shift2 = z2[1] - quasi2[1]
    assert shift2[0] == pytest.approx(2 * shift1[0], rel=0.1)
    np.testing.assert_allclose(z1[3:], quasi[3:], atol=1.5e-3)  # steady motion: quasi-static


def _hold_valid_configurations(dyn_env, model64, n, seed):
    from kin_train.sampling import sample_valid

    env, task = dyn_env
    min_margin = EnvConfig().min_margin + 0.003  # clear of the threshold by the stance's sag
    q, hands, _ = sample_valid(model64, n, torch.Generator().manual_seed(seed), min_margin)
    kin_margin = model64(q).margin.numpy()
    for k in range(n):
        r = run_episode(env, task, ZeroPolicy(), q[k].numpy(), hands[k].numpy(), steps=20)
        assert r.completed and not r.fell and not r.collided.any(), k
        assert not r.unstable.any(), (k, r.cop_margin.min(), kin_margin[k])
        # the static CoP margin equals the quasi-static ZMP margin up to the stance's sag
        assert abs(r.cop_margin[-1] - kin_margin[k]) < 3e-3, k
        assert np.abs(r.q[-1] - q[k].numpy()).max() < 1e-3  # gravity feedforward holds it


def test_valid_configurations_are_held_stably(dyn_env, model64):
    _hold_valid_configurations(dyn_env, model64, 4, seed=5)


@pytest.mark.slow
def test_many_valid_configurations_are_held_stably(dyn_env, model64):
    _hold_valid_configurations(dyn_env, model64, 60, seed=6)


def test_start_ramp_scales_the_first_periods(kin_pairs):
    """With start_ramp = 4 a constant command moves the servo targets by k/4 of v*dt in
    periods k = 1..4 and by v*dt afterwards (the kinematic contract)."""
    env, task = make_environment(R27, DynConfig(start_ramp=4), seed=0, pairs=kin_pairs)
    q0 = pose(l_shoulder_y=-0.5)
    task.set_episode(q0, GOALS)
    env.reset()
    action = np.zeros(13)
    action[J.index("l_shoulder_y")] = -0.5
    step = -0.5 * R27.velocity[J.index("l_shoulder_y")] * R27.control_dt
    prev, moves = task.q_target.copy(), []
    for _ in range(6):
        env.step(action)
        moves.append(task.q_target[J.index("l_shoulder_y")] - prev[J.index("l_shoulder_y")])
        prev = task.q_target.copy()
    np.testing.assert_allclose(moves, step * np.array([0.25, 0.5, 0.75, 1.0, 1.0, 1.0]),
                               atol=1e-12)


#: Poppy start postures of the transfer set (seed 2718) near the edge of the support polygon:
#: 11 mm inside its outer side, 20 mm inside its front. Both fell standing still before the
#: feet met the floor at their sole polygons' vertices and the legs got stiffer servos.
POPPY_NEAR_EDGE = (
    [-0.6767, 0.5928, -1.2727, -0.6444, 0.0173, 0.7605, -0.6297, -1.1848, -0.86, -0.4166,
     1.8227, 0.0879, 2.5129],
    [-0.6388, -0.6112, -0.8493, -0.5595, -0.5125, 1.8893, -1.4256, 0.8159, -1.3912, 0.7758,
     1.0289, -1.3303, 0.3479],
)


def test_poppy_stands_still_near_the_edge_of_its_soles():
    poppy = robot.load_robot("poppy_humanoid")
    model = KinematicModel(poppy, dtype=torch.float64)
    env, task = make_environment(poppy, seed=0)
    for q in POPPY_NEAR_EDGE:
        q = np.array(q)
        margin = float(model(torch.as_tensor(q[None])).margin[0])
        assert 0.01 < margin < 0.021  # valid, near the edge
        r = run_episode(env, task, ZeroPolicy(), q, GOALS, steps=30)
        assert r.completed and not r.fell and r.base_tilt.max() < 0.02
        assert r.cop_margin.min() > 0.005
