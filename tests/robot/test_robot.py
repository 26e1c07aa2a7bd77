"""The robot description: loads, matches the paper's robot, and agrees across libraries."""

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


@pytest.fixture(scope="module")
def urdf():
    return robot.load_urdf()


def test_committed_urdf_is_generated_from_description():
    assert robot.URDF_PATH.read_text() == build_urdf.urdf_text(), (
        "robot/humanoid27.urdf is stale: run `python -m robot.build_urdf`")


def test_yourdfpy_validates_and_joint_groups(urdf):
    revolute = [n for n, j in urdf.joint_map.items() if j.type == "revolute"]
    assert len(revolute) == 27
    assert set(revolute) == set(robot.ALL_JOINTS)
    assert len(robot.LEG_JOINTS) == 12 and len(robot.HEAD_JOINTS) == 2
    assert len(robot.UPPER_BODY_JOINTS) == 13 and len(set(robot.UPPER_BODY_JOINTS)) == 13
    groups = set(robot.LEG_JOINTS) | set(robot.HEAD_JOINTS) | set(robot.UPPER_BODY_JOINTS)
    assert groups == set(robot.ALL_JOINTS)
    # The torso is the chain shared by both arms and the head: walk up from each shoulder.
    parent_joint = {j.child: j for j in urdf.joint_map.values()}

    def ancestors(link: str) -> list[str]:
        out = []
        while link in parent_joint:
            j = parent_joint[link]
            if j.type == "revolute":
                out.append(j.name)
            link = j.parent
        return out

    torso = set(robot.TORSO_JOINTS)
    for frame, arm in ((robot.HAND_FRAMES[0], robot.LEFT_ARM_JOINTS),
                       (robot.HAND_FRAMES[1], robot.RIGHT_ARM_JOINTS)):
        assert set(ancestors(frame)) == torso | set(arm)
    assert set(ancestors("head")) == torso | set(robot.HEAD_JOINTS)
    assert set(ancestors(robot.SPINE_TOP_FRAME)) == torso
    for sole in robot.SOLE_FRAMES:
        assert len(ancestors(sole)) == 6


def test_missing_or_malformed_urdf_names_the_file(tmp_path):
    missing = tmp_path / "nothing.urdf"
    with pytest.raises(robot.RobotDescriptionError, match="nothing.urdf"):
        robot.load_urdf(missing)
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'></robot")
    with pytest.raises(robot.RobotDescriptionError, match="bad.urdf"):
        robot.load_urdf(bad)
    other = tmp_path / "other.urdf"
    other.write_text("<robot name='x'><link name='a'/></robot>")
    with pytest.raises(robot.RobotDescriptionError, match="other.urdf"):
        robot.load_urdf(other)


def test_description_hash_tracks_the_file(tmp_path):
    copy = tmp_path / "copy.urdf"
    copy.write_bytes(robot.URDF_PATH.read_bytes())
    assert robot.description_hash(copy) == robot.description_hash()
    copy.write_text(copy.read_text().replace('value="0.4"', 'value="0.41"', 1))
    assert robot.description_hash(copy) != robot.description_hash()


def test_mass_under_5kg(urdf):
    mass = sum(link.inertial.mass for link in urdf.link_map.values() if link.inertial)
    assert 3.0 < mass < 5.0
    assert mass == pytest.approx(robot.TOTAL_MASS)


def test_inertias_positive_definite_and_triangle(urdf):
    for link in urdf.link_map.values():
        if link.inertial is None or link.inertial.mass == 0:
            continue
        inertia = link.inertial.inertia
        eig = np.linalg.eigvalsh(inertia)
        assert eig.min() > 0, link.name
        a, b, c = eig
        assert a + b >= c * (1 - 1e-9) and a + c >= b and b + c >= a, link.name


def _standing_poses(chain) -> dict[str, torch.Tensor]:
    q = torch.tensor(robot.UPPER_BODY_STANDING, dtype=torch.float64).unsqueeze(0)
    return {k: v[0].numpy() for k, v in fk.reference_link_poses(chain, q).items()}


@pytest.fixture(scope="module")
def chain():
    return fk.build_chain()


def test_standing_height(chain):
    T = _standing_poses(chain)
    for sole in robot.SOLE_FRAMES:
        assert abs(T[sole][2, 3]) < 1e-12  # soles flat on the ground plane
    height = T[robot.HEAD_TOP_FRAME][2, 3] - T[robot.SOLE_FRAMES[0]][2, 3]
    assert height == pytest.approx(0.84, abs=0.01)
    mid = (T[robot.SOLE_FRAMES[0]][:3, 3] + T[robot.SOLE_FRAMES[1]][:3, 3]) / 2
    np.testing.assert_allclose(mid, 0.0, atol=1e-12)  # world origin between the soles


def _support_polygon_margin(point_xy: np.ndarray, T: dict) -> float:
    """Margin of a point inside the convex hull of both sole rectangles (positive inside)."""
    hx, hy = robot.SOLE_HALF_EXTENTS
    corners = []
    for sole in robot.SOLE_FRAMES:
        for sx, sy in itertools.product((-hx, hx), (-hy, hy)):
            corners.append((T[sole] @ np.array([sx, sy, 0, 1]))[:2])
    corners = np.array(corners)
    from scipy.spatial import ConvexHull

    hull = ConvexHull(corners)
    # hull.equations: n.x + d <= 0 inside, n unit
    return float(-(hull.equations[:, :2] @ point_xy + hull.equations[:, 2]).max())


def test_standing_com_inside_support_polygon(urdf, chain):
    T = _standing_poses(chain)
    total, moment = 0.0, np.zeros(3)
    for name, link in urdf.link_map.items():
        if link.inertial is None:
            continue
        com = (T[name] @ np.append(link.inertial.origin[:3, 3], 1.0))[:3]
        total += link.inertial.mass
        moment += link.inertial.mass * com
    com = moment / total
    assert _support_polygon_margin(com[:2], T) >= 0.01


def _collision_objects(urdf, T):
    out = {}
    for name, link in urdf.link_map.items():
        for c in link.collisions:
            g = c.geometry
            if g.box is not None:
                shape = fcl.Box(*g.box.size)
            elif g.sphere is not None:
                shape = fcl.Sphere(g.sphere.radius)
            else:
                shape = fcl.Cylinder(g.cylinder.radius, g.cylinder.length)
            M = T[name] @ c.origin
            out[name] = fcl.CollisionObject(shape, fcl.Transform(M[:3, :3], M[:3, 3]))
    return out


def test_standing_pose_free_of_non_adjacent_contact(urdf, chain):
    T = _standing_poses(chain)
    objects = _collision_objects(urdf, T)
    parent = {j.child: j.parent for j in urdf.joint_map.values()}

    def geometric_parent(link: str) -> str | None:
        link = parent.get(link)
        while link is not None and link not in objects:
            link = parent.get(link)
        return link

    checked = 0
    for a, b in itertools.combinations(objects, 2):
        if geometric_parent(a) == b or geometric_parent(b) == a:
            continue
        result = fcl.DistanceResult()
        d = fcl.distance(objects[a], objects[b], fcl.DistanceRequest(), result)
        assert d > 1e-3, f"{a} and {b} touch in the standing pose"
        checked += 1
    assert checked > 50


def mujoco_pk_pose_error(pk_urdf=robot.URDF_PATH, n: int = 100, seed: int = 0) -> float:
    """Largest difference between MuJoCo's body poses (the project's URDF) and
    pytorch-kinematics' (from `pk_urdf`), float64, over `n` random configurations of all 27
    joints. The pelvis is MuJoCo's (fixed) world body."""
    model = mujoco.MjModel.from_xml_path(str(robot.URDF_PATH))
    data = mujoco.MjData(model)
    chain = fk.build_chain(urdf_path=pk_urdf)
    names = list(chain.get_joint_parameter_names())
    lo = np.array([robot.JOINT_LIMITS[n][0] for n in names])
    hi = np.array([robot.JOINT_LIMITS[n][1] for n in names])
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


def test_mujoco_compiles_with_same_joints():
    model = mujoco.MjModel.from_xml_path(str(robot.URDF_PATH))
    names = {model.joint(i).name for i in range(model.njnt)}
    assert names == set(robot.ALL_JOINTS)
    assert all(model.jnt_type[i] == mujoco.mjtJoint.mjJNT_HINGE for i in range(model.njnt))
    for name, (lo, hi) in robot.JOINT_LIMITS.items():
        np.testing.assert_allclose(model.jnt_range[model.joint(name).id], (lo, hi), atol=1e-9)


def test_pytorch_kinematics_matches_mujoco():
    assert mujoco_pk_pose_error() < 1e-9


def test_pose_comparison_catches_a_flipped_axis(tmp_path):
    """The same comparison with one joint axis flipped on the pytorch-kinematics side."""
    text = robot.URDF_PATH.read_text()
    flipped = re.sub(r'(<joint name="l_elbow_y".*?<axis xyz=")0 1 0', r"\g<1>0 -1 0", text,
                     count=1, flags=re.S)
    assert flipped != text
    path = tmp_path / "flipped.urdf"
    path.write_text(flipped)
    assert mujoco_pk_pose_error(path, n=5) > 1e-3
