"""The project's own robot (humanoid27): generated, matches the paper's robot, agrees across
libraries."""

from __future__ import annotations

import itertools
import re

import fcl
import mujoco
import numpy as np
import pytest
import torch

import robot
from kin_train import fk
from robot import build_urdf

URDF_PATH = robot.CONFIG_DIR.parent / "humanoid27.urdf"


@pytest.fixture(scope="module")
def r27():
    return robot.load_robot("humanoid27")


def test_committed_urdf_is_generated_from_description():
    assert URDF_PATH.read_text() == build_urdf.urdf_text(), (
        "robot/humanoid27.urdf is stale: run `python -m robot.build_urdf`")


def test_joint_groups_match_the_paper(r27):
    """27 DoF: 13 controlled (a 5-DoF torso shared by both arms, two 4-DoF arms), 14 held
    (two 6-DoF legs, a 2-DoF head)."""
    assert len(r27.movable) == 27 and r27.n == 13
    g = r27.joint_groups
    assert g["shared"] == ("abs_y", "abs_x", "abs_z", "bust_y", "bust_x")
    assert g["left"] == ("l_shoulder_y", "l_shoulder_x", "l_arm_z", "l_elbow_y")
    assert g["right"] == ("r_shoulder_y", "r_shoulder_x", "r_arm_z", "r_elbow_y")
    assert len(g["held"]) == 14 and {"head_z", "head_y"} <= set(g["held"])
    assert all(len(set(r27.joints_above(f)) & set(g["held"])) == 6 for f in r27.feet)


def test_mass_under_5kg(r27):
    assert 3.0 < r27.total_mass < 5.0


def test_inertias_positive_definite_and_triangle(r27):
    for name, x in r27.inertials.items():
        a, b, c = np.linalg.eigvalsh(x.inertia)
        assert a > 0, name
        assert a + b >= c * (1 - 1e-9) and a + c >= b and b + c >= a, name


def test_standing_height_and_world_frame(r27):
    T = r27.link_poses()
    for sole in ("l_sole_frame", "r_sole_frame"):
        assert abs(T[sole][2, 3]) < 1e-12  # soles flat on the ground plane
    assert T["head_top_frame"][2, 3] == pytest.approx(0.84, abs=0.01)
    mid = (T["l_sole_frame"][:3, 3] + T["r_sole_frame"][:3, 3]) / 2
    np.testing.assert_allclose(mid, 0.0, atol=1e-12)  # world origin between the soles
    np.testing.assert_allclose(r27.T_world_base[:3, :3], np.eye(3))
    # the footprint of the foot boxes is the sole rectangle of the description
    from robot import description

    hx, hy = description.FOOT[0] / 2, description.FOOT[1] / 2
    for poly, sole in zip(r27.sole_polygons, ("l_sole_frame", "r_sole_frame"), strict=True):
        c = T[sole][:2, 3]
        np.testing.assert_allclose(np.sort(np.abs(poly - c), axis=0),
                                   [[hx, hy]] * 4, atol=1e-12)


def test_standing_com_inside_support_polygon(r27):
    """The CoM (by hand from the URDF's inertials and yourdfpy's FK) lies 1 cm inside the
    hull of both sole rectangles."""
    import yourdfpy
    from scipy.spatial import ConvexHull

    urdf = yourdfpy.URDF.load(str(URDF_PATH), build_scene_graph=True, load_meshes=False)
    urdf.update_cfg(r27.standing)
    base = r27.T_world_base
    total, moment = 0.0, np.zeros(3)
    for name, link in urdf.link_map.items():
        if link.inertial is None:
            continue
        T = base @ urdf.get_transform(name, urdf.base_link)
        total += link.inertial.mass
        moment += link.inertial.mass * (T @ np.append(link.inertial.origin[:3, 3], 1.0))[:3]
    com = moment / total
    corners = []
    for sole in ("l_sole_frame", "r_sole_frame"):
        T = base @ urdf.get_transform(sole, urdf.base_link)
        for sx, sy in itertools.product((-0.07, 0.07), (-0.0375, 0.0375)):
            corners.append((T @ np.array([sx, sy, 0, 1]))[:2])
    hull = ConvexHull(np.array(corners))
    margin = float(-(hull.equations[:, :2] @ com[:2] + hull.equations[:, 2]).max())
    assert margin >= 0.01
    assert r27.standing_margin() == pytest.approx(margin, abs=1e-9)


def test_standing_pose_free_of_non_adjacent_contact(r27):
    """python-fcl on the URDF's own primitives (not the fitted boxes)."""
    T = r27.link_poses()
    objects = {}
    for name, items in r27.collision.items():
        for kind, T_link_geom, data in items:
            assert kind == "box"
            M = T[name] @ T_link_geom
            objects[name] = fcl.CollisionObject(fcl.Box(*data), fcl.Transform(M[:3, :3], M[:3, 3]))
    from robot.boxes import geometric_parent

    checked = 0
    for a, b in itertools.combinations(objects, 2):
        if geometric_parent(r27, a) == b or geometric_parent(r27, b) == a:
            continue
        d = fcl.distance(objects[a], objects[b], fcl.DistanceRequest(), fcl.DistanceResult())
        assert d > 1e-3, f"{a} and {b} touch in the standing pose"
        checked += 1
    assert checked > 50


def mujoco_pk_pose_error(pk_urdf=URDF_PATH, n: int = 100, seed: int = 0) -> float:
    """Largest difference between MuJoCo's body poses (the project's URDF) and
    pytorch-kinematics' (from `pk_urdf`), float64, over `n` random configurations of all 27
    joints. The pelvis is MuJoCo's (fixed) world body."""
    import pytorch_kinematics as pk

    r27 = robot.load_robot("humanoid27")
    model = mujoco.MjModel.from_xml_path(str(URDF_PATH))
    data = mujoco.MjData(model)
    chain = pk.build_chain_from_urdf(open(pk_urdf, "rb").read()).to(dtype=torch.float64)
    names = list(chain.get_joint_parameter_names())
    lo = np.array([r27.joints[n].lower for n in names])
    hi = np.array([r27.joints[n].upper for n in names])
    rng = np.random.default_rng(seed)
    q = rng.uniform(lo, hi, size=(n, len(names)))
    rel = chain.forward_kinematics(torch.tensor(q))
    worst = 0.0
    for k in range(n):
        for i, name in enumerate(names):
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = q[k, i]
        mujoco.mj_kinematics(model, data)
        for b in range(1, model.nbody):
            T = rel[model.body(b).name].get_matrix()[k].numpy()
            worst = max(worst, np.abs(T[:3, 3] - data.xpos[b]).max(),
                        np.abs(T[:3, :3] - data.xmat[b].reshape(3, 3)).max())
    return worst


def test_mujoco_compiles_with_same_joints(r27):
    model = mujoco.MjModel.from_xml_path(str(URDF_PATH))
    names = {model.joint(i).name for i in range(model.njnt)}
    assert names == set(r27.movable)
    assert all(model.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE for i in range(model.njnt))
    for name in r27.movable:
        j = r27.joints[name]
        np.testing.assert_allclose(model.jnt_range[model.joint(name).id], (j.lower, j.upper),
                                   atol=1e-9)


def test_pytorch_kinematics_matches_mujoco():
    assert mujoco_pk_pose_error() < 1e-6  # pytorch-kinematics parses origins in float32


def test_pose_comparison_catches_a_flipped_axis(tmp_path):
    """The same comparison with one joint axis flipped on the pytorch-kinematics side."""
    text = URDF_PATH.read_text()
    flipped = re.sub(r'(<joint name="l_elbow_y".*?<axis xyz=")0 1 0', r"\g<1>0 -1 0", text,
                     count=1, flags=re.S)
    assert flipped != text
    path = tmp_path / "flipped.urdf"
    path.write_text(flipped)
    assert mujoco_pk_pose_error(path, n=5) > 1e-3


def test_fast_fk_is_the_project_chain_exactly(r27):
    """The fast FK of humanoid27 against pytorch-kinematics (float64 chain), all links."""
    chain = fk.build_chain(r27)
    q = torch.as_tensor(np.random.default_rng(3).uniform(r27.lower, r27.upper, (50, r27.n)))
    ref = fk.reference_link_poses(r27, chain, q)
    poses = fk.FastFK(r27)(q)
    for name, pose in poses.items():
        p = torch.stack([x if isinstance(x, torch.Tensor) else torch.full((50,), x, dtype=torch.float64)
                         for x in pose.p], -1)
        assert (p - ref[name][:, :3, 3]).abs().max() < 1e-12, name


def test_check_picture_marks_the_hand_and_spine_points(tmp_path, r27):
    """robot.check's picture shows where the config put the hands (red left, blue right),
    drawn over the geometry: pure-colour dots in both views (the spine's black dot is not
    told apart from the text here)."""
    import matplotlib.image

    from robot.render import render_png

    img = matplotlib.image.imread(render_png(tmp_path / "check.png", r27, boxes=True))[..., :3]
    for rgb in ((1, 0, 0), (0, 0, 1)):
        near = (np.abs(img - np.array(rgb)) < 0.05).all(-1)
        left, right = near[:, :img.shape[1] // 2], near[:, img.shape[1] // 2:]
        assert left.sum() > 20 and right.sum() > 20, rgb
