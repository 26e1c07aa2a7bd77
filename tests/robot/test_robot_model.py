"""Any humanoid from its URDF and config: the three robots against independent references, and
what real descriptions bring (package:// paths, file-name case, floating bases, missing facts)."""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch

import robot
from kin_train import fk
from kin_train.model import KinematicModel
from robot import RobotDescriptionError

ROBOTS = ("humanoid27", "poppy_humanoid", "unitree_g1")
DESCRIPTIONS = Path(os.environ.get("ROBOT_DESCRIPTIONS", "/nonexistent"))


@pytest.fixture(scope="module", params=ROBOTS)
def any_robot(request):
    return robot.load_robot(request.param)


def _random_q(r, n: int, seed: int) -> torch.Tensor:
    return torch.as_tensor(np.random.default_rng(seed).uniform(r.lower, r.upper, (n, r.n)))


def _stack(xs, n):
    return torch.stack([x if isinstance(x, torch.Tensor) else torch.full((n,), x, dtype=torch.float64)
                        for x in xs], -1)


def test_the_three_robots_load_with_their_facts():
    r27, poppy, g1 = (robot.load_robot(n) for n in ROBOTS)
    assert (r27.n, poppy.n, g1.n) == (13, 13, 17)
    assert len(poppy.movable) == 25 and len(g1.movable) == 29
    assert len(g1.joint_groups["shared"]) == 3 and len(g1.joint_groups["left"]) == 7
    assert 2.5 < poppy.total_mass < 2.7 and 35.0 < g1.total_mass < 35.2
    # Poppy's pelvis frame has x to the robot's left and -y forward: the world frame is found
    # from the soles, not assumed
    np.testing.assert_allclose(poppy.T_world_base[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    for r in (r27, poppy, g1):
        assert r.standing_margin() > 0.02
        assert r.support_polygon.shape[1] == 2 and len(r.pairs) > 50
        # the sole centres are mirror images about the x-z plane, midway at the origin
        np.testing.assert_allclose(r.sole_centres.mean(0), 0.0, atol=1e-9)


def test_fast_fk_equals_pytorch_kinematics(any_robot):
    """Every link, float64 to 1e-9 m, float32 to 1e-5 m, on random configurations."""
    r = any_robot
    q = _random_q(r, 40, 1)
    ref = fk.reference_link_poses(r, fk.build_chain(r), q)
    for dtype, tol in ((torch.float64, 1e-9), (torch.float32, 1e-5)):
        poses = fk.FastFK(r)(q.to(dtype))
        worst = max(float((_stack(p.p, 40).double() - ref[k][:, :3, 3]).abs().max())
                    for k, p in poses.items())
        R = max(float((torch.stack([_stack(row, 40) for row in p.R], 1).double()
                       - ref[k][:, :3, :3]).abs().max()) for k, p in poses.items())
        assert worst < tol and R < 10 * tol, (dtype, worst, R)


def test_fast_fk_equals_mujoco(any_robot):
    """MuJoCo's own URDF import, base welded at T_world_base: body positions and the hand
    points to 1e-6 m (pytorch-kinematics is not involved)."""
    r = any_robot
    xyz, rpy = r.base_origin_xml()
    text = r.source.clean_text(geometry=False, weld=(r.base_link, xyz, rpy),
                               mujoco='<compiler fusestatic="false"/>')
    model = mujoco.MjModel.from_xml_string(text)
    data = mujoco.MjData(model)
    q = _random_q(r, 20, 2)
    poses = fk.FastFK(r)(q)
    km = KinematicModel(r, dtype=torch.float64)
    hands = km(q).hands
    worst = 0.0
    for k in range(20):
        pose = r.full_pose(q[k].numpy())
        for name, angle in pose.items():
            data.qpos[model.jnt_qposadr[model.joint(name).id]] = angle
        mujoco.mj_kinematics(model, data)
        for b in range(1, model.nbody):
            name = model.body(b).name
            if name == "world":
                continue
            p = np.array([float(x if not isinstance(x, torch.Tensor) else x[k])
                          for x in poses[name].p])
            worst = max(worst, np.abs(p - data.xpos[b]).max())
        for side, hand in enumerate(r.hands):
            b = model.body(hand.link).id
            p = data.xmat[b].reshape(3, 3) @ np.asarray(hand.offset) + data.xpos[b]
            worst = max(worst, np.abs(p - hands[k, side].numpy()).max())
    assert worst < 1e-6


def test_torch_boxes_agree_with_python_fcl(any_robot):
    """The batched SAT against python-fcl on the fitted boxes (oriented ones included), at
    random configurations: the same verdict for every pair. (benchmarks/check_boxes.py runs
    10,000 configurations per robot.)"""
    r = any_robot
    model = KinematicModel(r, dtype=torch.float64)
    q = _random_q(r, 150, 4)
    ours = (model(q).pair_depth > 0).numpy()
    ref = model.boxes.fcl_collisions(q.numpy())
    assert ours.any(), "no configuration collided: the test would not see a disagreement"
    assert (ours == ref).all()


def test_boxes_contain_the_collision_geometry(any_robot):
    r = any_robot
    for link, box in r.boxes.items():
        from robot.boxes import _points

        pts = np.concatenate([_points(k, T, d) for k, T, d in r.collision[link]])
        local = (pts - box.centre) @ np.asarray(box.rotation)
        assert (np.abs(local) <= np.asarray(box.half) + 1e-9).all(), link


def test_hash_covers_urdf_and_config_not_locations(tmp_path):
    """A user's own copy of the same robot elsewhere is the same robot; an edited config or
    URDF is not."""
    base = robot.load_robot("poppy_humanoid")
    copy_root = tmp_path / "descriptions"
    shutil.copytree(DESCRIPTIONS / "poppy_humanoid", copy_root / "poppy_humanoid")
    cfg = (robot.CONFIG_DIR / "poppy_humanoid.toml").read_text().replace(
        "$ROBOT_DESCRIPTIONS", str(copy_root))
    (tmp_path / "poppy.toml").write_text(cfg)
    assert robot.load_robot(tmp_path / "poppy.toml").hash == base.hash
    (tmp_path / "edited.toml").write_text(cfg.replace("0.19", "0.20"))
    assert robot.load_robot(tmp_path / "edited.toml").hash != base.hash


def _poppy_variant(tmp_path, edit=lambda text: text, config_edit=lambda text: text) -> Path:
    """A copy of Poppy's description (URDF edited by `edit`) and a config for it."""
    root = tmp_path / "poppy"
    shutil.copytree(DESCRIPTIONS / "poppy_humanoid", root)
    urdf = root / "robots" / "Poppy_Humanoid.URDF"
    urdf.write_text(edit(urdf.read_text()))
    cfg = (robot.CONFIG_DIR / "poppy_humanoid.toml").read_text()
    cfg = cfg.replace("$ROBOT_DESCRIPTIONS/poppy_humanoid", str(root))
    path = tmp_path / "variant.toml"
    path.write_text(config_edit(cfg))
    return path


def _servo_table(table: str):
    """A config edit that puts `table` (TOML text) in place of the config's own `[servo]`."""
    def edit(text: str) -> str:
        start = text.index("[servo]\n")
        end = text.index("\n\n", start)
        return text[:start] + text[end + 2:] + "\n" + table + "\n"
    return edit


def test_package_paths_resolve_with_case_differences(tmp_path):
    """Poppy's URDF says `package://meshes/l_hip_respondable.STL`; the disk has `.stl`."""
    r = robot.load_robot("poppy_humanoid")
    found = r.source.resolve("package://meshes/l_hip_respondable.STL")
    assert found.name == "l_hip_respondable.stl" and found.is_file()
    # without package_root the URDF's ancestors are searched
    path = _poppy_variant(tmp_path, config_edit=lambda t: "\n".join(
        line for line in t.splitlines() if not line.startswith("package_root")))
    assert len(robot.load_robot(path).boxes) == len(r.boxes)
    with pytest.raises(RobotDescriptionError, match="not found"):
        r.source.resolve("package://meshes/no_such_mesh.STL")


def test_a_floating_base_joint_is_removed(tmp_path):
    """G1 ships its floating base commented out; the same URDF with it in place is the same
    robot kinematically."""
    root = tmp_path / "g1"
    shutil.copytree(DESCRIPTIONS / "unitree_g1", root)
    urdf = root / "g1_29dof.urdf"
    text = urdf.read_text()
    text = text.replace("<!-- <link name=\"world\"></link>", "<link name=\"world\"></link>")
    text = text.replace("<child link=\"pelvis\"/>\n  </joint> -->",
                        "<child link=\"pelvis\"/>\n  </joint>")
    assert '<joint name="floating_base_joint" type="floating">' in text and "-->" in text
    urdf.write_text(text)
    cfg = (robot.CONFIG_DIR / "unitree_g1.toml").read_text().replace(
        "$ROBOT_DESCRIPTIONS/unitree_g1", str(root))
    (tmp_path / "g1.toml").write_text(cfg)
    floating = robot.load_robot(tmp_path / "g1.toml")
    plain = robot.load_robot("unitree_g1")
    assert floating.base_link == "pelvis"
    np.testing.assert_allclose(floating.T_world_base, plain.T_world_base)
    assert floating.pairs == plain.pairs


@pytest.mark.parametrize("edit, config_edit, message", [
    (lambda t: t, lambda t: t.replace('"abs_y", "abs_x"', '"abs_y", "no_such_joint"'),
     "no_such_joint.*are not joints"),
    (lambda t: t, lambda t: t.replace('link = "l_forearm"', 'link = "l_hand"'),
     "hands.left.link 'l_hand' is not a link"),
    (lambda t: t, lambda t: t.replace('right = "r_foot"', 'right = "r_shin"'),
     "feet's lowest points differ|r_shin"),
    (lambda t: t.replace('<mass value="0.0486512481725727"></mass>', ''), lambda t: t,
     "l_forearm.*no mass"),
    (lambda t: t.replace('velocity="7.0"></limit>\n\t</joint>\n\t<joint name="l_elbow_y"',
                         'velocity="0"></limit>\n\t</joint>\n\t<joint name="l_elbow_y"'),
     lambda t: t.replace("l_arm_z = 3.0\n", ""), "l_arm_z.*no velocity limit.*velocity_limits"),
    (lambda t: t, lambda t: "unknown_key = 1\n" + t, "unknown keys.*unknown_key"),
    (lambda t: t, lambda t: t.replace("[standing_pose]", "[standing_pose]\nl_elbow_y = 3.0"),
     "l_elbow_y = 3.0 is outside its limits"),
])
def test_bad_descriptions_name_the_file_the_element_and_the_fix(tmp_path, edit, config_edit,
                                                                message):
    path = _poppy_variant(tmp_path, edit, config_edit)
    with pytest.raises(RobotDescriptionError, match=message):
        robot.load_robot(path)


def test_missing_files_and_variables_are_clear_errors(tmp_path, monkeypatch):
    with pytest.raises(RobotDescriptionError, match="unknown robot 'nao'"):
        robot.load_robot("nao")
    monkeypatch.delenv("ROBOT_DESCRIPTIONS")
    with pytest.raises(RobotDescriptionError, match=r"\$ROBOT_DESCRIPTIONS is not set"):
        robot.load_config(robot.CONFIG_DIR / "unitree_g1.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n")
    with pytest.raises(RobotDescriptionError, match="not valid TOML"):
        robot.load_config(bad)


def test_explicit_soles_replace_the_footprint(tmp_path):
    """G1's feet touch the ground at four 5 mm spheres; an explicit rectangle of the same
    corners gives the same support polygon."""
    g1 = robot.load_robot("unitree_g1")
    cfg = (robot.CONFIG_DIR / "unitree_g1.toml").read_text().replace(
        'right = "right_ankle_roll_link"',
        'right = "right_ankle_roll_link"\n'
        'left_sole = { centre = [0.035, 0.0, -0.035], half_extents = [0.085, 0.0275] }\n'
        'right_sole = { centre = [0.035, 0.0, -0.035], half_extents = [0.085, 0.0275] }')
    (tmp_path / "g1.toml").write_text(cfg)
    explicit = robot.load_robot(tmp_path / "g1.toml")
    from robot.model import polygon_area

    # the footprint is a trapezoid (the toe spheres are 5 mm further apart), the rectangle
    # spans the same length and the mean width: same area, origins within a few millimetres
    assert polygon_area(explicit.support_polygon) == pytest.approx(
        polygon_area(g1.support_polygon), rel=0.03)
    np.testing.assert_allclose(explicit.T_world_base[:3, 3], g1.T_world_base[:3, 3], atol=5e-3)
    assert len(explicit.support_polygon) == 4


def test_frames_and_named_configurations_for_hardware():
    """Goals move between the world and the base (URDF root) frame exactly; a configuration of
    the controlled joints expands to every joint by name, held ones at the standing pose."""
    poppy = robot.load_robot("poppy_humanoid")
    q = _random_q(poppy, 3, 9).numpy()
    hands = KinematicModel(poppy, dtype=torch.float64)(torch.as_tensor(q)).hands.numpy()
    base = poppy.world_to_base(hands)
    np.testing.assert_allclose(poppy.base_to_world(base), hands, atol=1e-12)
    # in the base frame the hand is where the URDF's own chain puts it (yourdfpy)
    import yourdfpy

    urdf = yourdfpy.URDF.load(str(poppy.urdf_path), build_scene_graph=True, load_meshes=False)
    urdf.update_cfg(dict(zip(poppy.movable, poppy.all_joints(q[0]), strict=True)))
    T = urdf.get_transform(poppy.hands[0].link, urdf.base_link)
    np.testing.assert_allclose(T[:3, :3] @ np.asarray(poppy.hands[0].offset) + T[:3, 3],
                               base[0, 0], atol=1e-9)
    full = poppy.all_joints(q)
    assert full.shape == (3, 25)
    for k, name in enumerate(poppy.movable):
        if name in poppy.controlled:
            np.testing.assert_allclose(full[:, k], q[:, poppy.controlled.index(name)])
        else:
            assert (full[:, k] == poppy.standing[name]).all()


def test_dynamics_only_tables_override_and_stay_out_of_the_hash(tmp_path):
    """[effort_limits] and [servo] reach the MuJoCo servos and leave the robot's hash (and so
    its trained policies) as they are; [velocity_limits] is part of it."""
    from dyn_test.scene import SceneConfig, ServoRole
    from robot.config import SERVO_FIELDS

    assert set(SERVO_FIELDS) == {f.name for f in dataclasses.fields(ServoRole)}
    base = robot.load_robot("poppy_humanoid")
    extra = ('[effort_limits]\nl_elbow_y = 3.5\n'
             '\n[servo]\narm = { saturation = 0.05, damping = 0.1 }')
    tuned = robot.load_robot(_poppy_variant(tmp_path, config_edit=_servo_table(extra)))
    assert tuned.hash == base.hash and tuned.effort["l_elbow_y"] == 3.5
    servo = SceneConfig().for_robot(tuned).servo(tuned, "l_elbow_y")
    assert servo.kp == pytest.approx(3.5 / 0.05) and servo.damping == 0.1
    faster = robot.load_robot(_poppy_variant(
        tmp_path / "v", config_edit=lambda t: t.replace("l_elbow_y = 3.0", "l_elbow_y = 2.0")))
    assert faster.hash != base.hash


@pytest.mark.parametrize("table, match", [
    ('[servo]\nshared = 25.0', "servo.shared must be a table"),
    ('[servo]\nlegs = { saturation = 0.1 }', "unknown role 'legs'"),
    ('[servo]\narm = { kp = 10.0 }', r"unknown fields \['kp'\]"),
    ('[effort_limits]\nl_elbow = 3.0', r"\[effort_limits\] names \['l_elbow'\]"),
    ('[effort_limits]\nl_elbow_y = -1.0', "effort_limits must be positive"),
])
def test_bad_limit_and_servo_tables_are_named(tmp_path, table, match):
    path = _poppy_variant(tmp_path, config_edit=_servo_table(table))
    with pytest.raises(RobotDescriptionError, match=match):
        robot.load_robot(path)


def test_velocity_limits_of_other_joints_are_an_error(tmp_path):
    path = _poppy_variant(tmp_path, config_edit=lambda t: t.replace("abs_y = 2.0",
                                                                    "abs_y = 2.0\nl_knee_y = 3.0"))
    with pytest.raises(RobotDescriptionError, match=r"\[velocity_limits\] names \['l_knee_y'\]"):
        robot.load_robot(path)


def test_placeholder_limits_are_reported(tmp_path):
    """Some URDFs publish 50000 for unknown limits: robot.check (describe), training and the
    transfer test report them."""
    assert robot.load_robot("poppy_humanoid").limit_warnings == []
    extra = '\n[effort_limits]\nl_knee_y = 50000.0\nhead_y = 50000.0\n'
    r = robot.load_robot(_poppy_variant(tmp_path, config_edit=lambda t: t + extra))
    (warning,) = r.limit_warnings
    assert "l_knee_y" in warning and "head_y" in warning and "[effort_limits]" in warning
    assert "warning: joints" in r.describe()
    fast = robot.load_robot(_poppy_variant(
        tmp_path / "v", config_edit=lambda t: t.replace("l_elbow_y = 3.0", "l_elbow_y = 5000.0")))
    assert any("l_elbow_y" in w and "[velocity_limits]" in w for w in fast.limit_warnings)
