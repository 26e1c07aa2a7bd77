"""The MuJoCo scene: built from the same URDF, it must agree with the kinematic model."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

import robot
from dyn_test.scene import GOAL_SITES, SceneConfig, SceneIndex, robot_body_pairs, set_standing
from kin_train.fk import reference_link_poses


def _random_valid(model64, n, seed):
    from kin_train.sampling import sample_valid

    q, _, _ = sample_valid(model64, n, torch.Generator().manual_seed(seed), 0.0)
    return q


def test_scene_compiles_with_free_base_and_all_actuators(scene_model):
    m = scene_model
    idx = SceneIndex(m)
    assert m.opt.timestep <= 0.002
    assert SceneConfig().n_substeps * m.opt.timestep == pytest.approx(robot.CONTROL_DT)
    assert m.nu == len(robot.ALL_JOINTS) == 27
    assert m.nq == 7 + 27 and m.nv == 6 + 27
    assert m.jnt_type[m.joint("root").id] == mujoco.mjtJoint.mjJNT_FREE
    assert m.body_parentid[idx.base_body] == 0  # the pelvis hangs from the world, free
    for name in robot.ALL_JOINTS:
        act, jnt = m.actuator(name), m.joint(name)
        assert act.trnid[0] == jnt.id
        assert tuple(jnt.range) == pytest.approx(robot.JOINT_LIMITS[name])
        assert tuple(act.forcerange) == pytest.approx((-robot.EFFORT_LIMITS[name],
                                                       robot.EFFORT_LIMITS[name]))
        assert act.gainprm[0] > 0 and act.biasprm[1] == -act.gainprm[0]  # position servo


def test_total_and_link_masses_equal_the_urdf(scene_model, model64):
    m = scene_model
    assert m.body_subtreemass[m.body(robot.BASE_LINK).id] == pytest.approx(robot.TOTAL_MASS,
                                                                              abs=1e-12)
    assert robot.TOTAL_MASS == pytest.approx(model64.total_mass, abs=1e-12)
    for name, mass in robot.LINK_MASSES.items():
        if mass > 0:
            assert m.body(name).mass[0] == pytest.approx(mass, abs=1e-12), name


@pytest.mark.parametrize("seed", [0, 1])
def test_link_poses_sites_and_com_equal_the_kinematic_model(scene_model, model64, seed):
    """Every link pose, the hand/spine/sole sites and the CoM, at random configurations with
    the base at its standing pose, equal pytorch-kinematics' and the fast model's."""
    m = scene_model
    d = mujoco.MjData(m)
    q = _random_valid(model64, 8, seed)
    ref = reference_link_poses(model64.chain, q)
    state = model64(q)
    for k in range(q.shape[0]):
        set_standing(m, d, q[k].numpy())
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        for b in range(1, m.nbody):
            name = m.body(b).name
            T = ref[name][k].numpy()
            np.testing.assert_allclose(d.xpos[b], T[:3, 3], atol=1e-10, err_msg=name)
            np.testing.assert_allclose(d.xmat[b].reshape(3, 3), T[:3, :3], atol=1e-10,
                                       err_msg=name)
        for frame in (*robot.HAND_FRAMES, robot.SPINE_TOP_FRAME, *robot.SOLE_FRAMES):
            np.testing.assert_allclose(d.site_xpos[m.site(frame).id], ref[frame][k][:3, 3],
                                       atol=1e-10, err_msg=frame)
        hands = d.site_xpos[[m.site(f).id for f in robot.HAND_FRAMES]]
        np.testing.assert_allclose(hands, state.hands[k].numpy(), atol=1e-10)
        np.testing.assert_allclose(d.site_xpos[m.site(robot.SPINE_TOP_FRAME).id],
                                   state.spine_top[k].numpy(), atol=1e-10)
        np.testing.assert_allclose(d.subtree_com[m.body(robot.BASE_LINK).id],
                                   state.com[k].numpy(), atol=1e-10)


def test_standing_soles_on_the_floor_and_match_the_support_polygon(scene_model, model64):
    from dyn_test.contacts import support_polygon

    m = scene_model
    d = mujoco.MjData(m)
    set_standing(m, d)
    mujoco.mj_forward(m, d)
    idx = SceneIndex(m)
    np.testing.assert_allclose(d.site_xpos[idx.sole_sites, 2], 0.0, atol=1e-12)
    ours = support_polygon(d, idx)
    theirs = model64.polygon.numpy()
    assert len(ours) == len(theirs)
    for v in theirs:  # same vertex set
        assert np.min(np.linalg.norm(ours - v, axis=1)) < 1e-12


def test_self_contact_filter_covers_the_checked_pairs_and_is_clear_when_standing(
        scene_model, kin_pairs):
    m = scene_model
    generated = set(robot_body_pairs(m))
    assert {tuple(sorted(p)) for p in kin_pairs} <= generated
    # geometric neighbours (across the massless housings) never generate contacts
    assert ("chest", "l_upper_arm") not in generated and ("l_thigh", "pelvis") not in generated
    d = mujoco.MjData(m)
    set_standing(m, d)
    d.qpos[2] += 0.01  # lift off the floor: no contact at all in the standing pose
    mujoco.mj_forward(m, d)
    assert d.ncon == 0


def test_goal_sites_are_visual_only(scene_model):
    m = scene_model
    for name in GOAL_SITES:
        s = m.site(name)
        assert s.bodyid[0] == 0  # world-fixed markers, not on the robot
    # sites carry no mass and no collision; the robot mass is unchanged by them
    assert m.body_subtreemass[0] == pytest.approx(robot.TOTAL_MASS)
