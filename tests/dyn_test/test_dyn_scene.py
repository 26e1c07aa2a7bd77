"""The MuJoCo scene: built from the same URDF, it must agree with the kinematic model, for
every robot."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import torch

import robot
from dyn_test.scene import (
    GOAL_SITES,
    HAND_SITES,
    SPINE_SITE,
    Scene,
    SceneConfig,
    UncheckedOverlaps,
    robot_body_pairs,
    set_standing,
)
from kin_train.fk import reference_link_poses
from kin_train.model import KinematicModel

ROBOTS = ("humanoid27", "poppy_humanoid", "unitree_g1")


@pytest.fixture(scope="module", params=ROBOTS)
def built(request):
    r = robot.load_robot(request.param)
    return Scene.build(r), KinematicModel(r, dtype=torch.float64)


def _random_valid(model64, n, seed):
    from kin_train.sampling import sample_valid

    q, _, _ = sample_valid(model64, n, torch.Generator().manual_seed(seed), 0.0)
    return q


def test_scene_compiles_with_free_base_and_all_actuators(built):
    scene, _ = built
    m, r, idx = scene.model, scene.robot, scene.index
    assert m.opt.timestep <= 0.002
    assert scene.n_substeps * m.opt.timestep == pytest.approx(r.control_dt)
    assert m.nu == len(r.movable)
    assert m.nq == 7 + len(r.movable) and m.nv == 6 + len(r.movable)
    assert m.jnt_type[m.joint("root").id] == mujoco.mjtJoint.mjJNT_FREE
    assert m.body_parentid[idx.base_body] == 0  # the base hangs from the world, free
    for name in r.movable:
        act, jnt = m.actuator(name), m.joint(name)
        j = r.joints[name]
        assert act.trnid[0] == jnt.id
        assert tuple(jnt.range) == pytest.approx((j.lower, j.upper))
        assert tuple(act.forcerange) == pytest.approx((-j.effort, j.effort))
        assert act.gainprm[0] > 0 and act.biasprm[1] == -act.gainprm[0]  # position servo


def test_servo_gains_scale_with_effort_and_keep_humanoid27s():
    r = robot.load_robot("humanoid27")
    cfg = SceneConfig()
    legs, torso, arm = (cfg.servo(r, n) for n in ("l_knee_y", "abs_y", "l_elbow_y"))
    assert (legs.kp, legs.kv) == pytest.approx((400.0, 20.0))
    assert (torso.kp, torso.kv) == pytest.approx((300.0, 6.0))
    assert (arm.kp, arm.kv) == pytest.approx((60.0, 1.0))
    g1 = robot.load_robot("unitree_g1")
    assert cfg.servo(g1, "left_knee_joint").kp == pytest.approx(139.0 / 0.015)


def test_total_and_link_masses_equal_the_urdf(built):
    scene, model64 = built
    m, r = scene.model, scene.robot
    assert m.body_subtreemass[m.body(r.base_link).id] == pytest.approx(r.total_mass, abs=1e-9)
    assert r.total_mass == pytest.approx(model64.total_mass, abs=1e-12)
    for name, x in r.inertials.items():
        assert m.body(name).mass[0] == pytest.approx(x.mass, abs=1e-12), name


def test_link_poses_sites_and_com_equal_the_kinematic_model(built):
    """Every link pose, the hand/spine sites and the CoM, at random configurations with the
    base at its standing pose, equal pytorch-kinematics' and the fast model's."""
    scene, model64 = built
    m, r = scene.model, scene.robot
    d = mujoco.MjData(m)
    q = _random_valid(model64, 6, 0)
    ref = reference_link_poses(r, model64.chain, q)
    state = model64(q)
    for k in range(q.shape[0]):
        set_standing(m, d, r, q[k].numpy())
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        for b in range(1, m.nbody):
            name = m.body(b).name
            T = ref[name][k].numpy()
            np.testing.assert_allclose(d.xpos[b], T[:3, 3], atol=1e-6, err_msg=name)
            np.testing.assert_allclose(d.xmat[b].reshape(3, 3), T[:3, :3], atol=1e-6,
                                       err_msg=name)
        hands = d.site_xpos[[m.site(s).id for s in HAND_SITES]]
        np.testing.assert_allclose(hands, state.hands[k].numpy(), atol=1e-9)
        np.testing.assert_allclose(d.site_xpos[m.site(SPINE_SITE).id],
                                   state.spine_top[k].numpy(), atol=1e-9)
        np.testing.assert_allclose(d.subtree_com[m.body(r.base_link).id],
                                   state.com[k].numpy(), atol=1e-9)


def test_standing_soles_on_the_floor_and_match_the_support_polygon(built):
    from dyn_test.contacts import support_polygon

    scene, model64 = built
    m, r, idx = scene.model, scene.robot, scene.index
    d = mujoco.MjData(m)
    set_standing(m, d, r)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.site_xpos[idx.sole_sites, 2], 0.0, atol=1e-9)
    ours = support_polygon(d, idx)
    theirs = model64.polygon.numpy()
    assert len(ours) == len(theirs)
    for v in theirs:  # same vertex set
        assert np.min(np.linalg.norm(ours - v, axis=1)) < 1e-9


def test_the_feet_meet_the_floor_at_every_vertex_of_their_sole_polygons(built):
    """Pressed 0.5 mm into the floor in the standing pose, the robot touches it at exactly the
    vertices of the kinematic model's sole polygons (MuJoCo's own mesh-plane contacts would
    be four points per foot, inside Poppy's footprint) and with nothing else."""
    scene, _ = built
    m, r, idx = scene.model, scene.robot, scene.index
    d = mujoco.MjData(m)
    set_standing(m, d, r)
    d.qpos[idx.root_qpos + 2] -= 0.0005
    mujoco.mj_forward(m, d)
    floor = [c for c in d.contact[:d.ncon] if idx.floor_geom in (c.geom1, c.geom2)]
    vertices = np.concatenate(r.sole_polygons)
    assert len(floor) == len(vertices)
    touched = np.array([c.pos[:2] for c in floor])
    for v in vertices:
        assert np.min(np.linalg.norm(touched - v, axis=1)) < 1e-9
    feet = set(idx.foot_bodies.tolist())
    assert all(m.geom_bodyid[c.geom1 + c.geom2 - idx.floor_geom] in feet for c in floor)


def _bits_collide(m, g1: int, g2: int) -> bool:
    """MuJoCo's contype/conaffinity rule for a geom pair."""
    return bool(m.geom_contype[g1] & m.geom_conaffinity[g2]
                or m.geom_contype[g2] & m.geom_conaffinity[g1])


def test_contact_bits_let_the_floor_meet_the_body_and_the_sole_points_only(built):
    """No two robot geoms collide by their bits (only the explicit pairs make self-contacts);
    the floor meets every robot geom but the feet's own, which meet it through their sole
    points."""
    scene, _ = built
    m, idx = scene.model, scene.index
    robot_geoms = [int(g) for g in idx.robot_geoms]
    feet = set(idx.foot_bodies.tolist())
    for k, g1 in enumerate(robot_geoms):
        assert not any(_bits_collide(m, g1, g2) for g2 in robot_geoms[k + 1:])
        sole_point = m.geom(g1).name.startswith(tuple(f"{f}_sole_" for f in scene.robot.feet))
        expected = sole_point or m.geom_bodyid[g1] not in feet
        assert _bits_collide(m, g1, idx.floor_geom) == expected, m.geom(g1).name


def test_self_contacts_are_the_checked_pairs_and_clear_at_valid_configurations(built):
    """MuJoCo generates self-contacts for exactly the kinematic model's checked pairs, so a
    configuration the model finds collision-free touches nowhere but the floor (the G1's
    torso hull overlapped the upper arms in such configurations before)."""
    scene, model64 = built
    m, r = scene.model, scene.robot
    assert set(robot_body_pairs(m)) == {tuple(sorted(p)) for p in model64.pairs}
    d = mujoco.MjData(m)
    for q in [None, *_random_valid(model64, 40, 5).numpy()]:
        set_standing(m, d, r, q)
        d.qpos[2] += 0.01  # lifted off the floor: no contact at all
        mujoco.mj_forward(m, d)
        assert d.ncon == 0


def test_unchecked_overlaps_report_what_the_scene_does_not_collide(built):
    """The pairs left out of the checked ones (the config's ignored pairs among them) get no
    contacts in the scene; `UncheckedOverlaps` finds where their meshes overlap: never when
    standing, and for the G1 in a third of the configurations the kinematic model calls
    valid (its elbow-torso and shoulder-torso pairs are ignored: their boxes overlap
    structurally)."""
    scene, model64 = built
    m, r = scene.model, scene.robot
    probe = UncheckedOverlaps(r)
    checked = {tuple(sorted(p)) for p in model64.pairs}
    assert probe.pairs and not checked & set(probe.pairs)
    d = mujoco.MjData(m)
    set_standing(m, d, r)
    assert probe(d.qpos) == (0.0, [])
    found = 0
    for q in _random_valid(model64, 30, 5).numpy():
        set_standing(m, d, r, q)
        depth, pairs = probe(d.qpos)
        assert set(pairs) <= set(probe.pairs) and (depth > 0) == bool(pairs)
        found += depth > 0
    if r.name == "unitree_g1":
        assert found >= 5
    if r.name == "humanoid27":
        assert found == 0


def test_goal_sites_are_visual_only(scene):
    m = scene.model
    for name in GOAL_SITES:
        assert m.site(name).bodyid[0] == 0  # world-fixed markers, not on the robot
    assert m.body_subtreemass[0] == pytest.approx(scene.robot.total_mass)
