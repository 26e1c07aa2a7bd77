"""The kinematic model of each robot against its independent references, at scale.

    python benchmarks/check_models.py [--robots humanoid27 poppy_humanoid unitree_g1]
        [--fk 1000] [--boxes 10000] [--out benchmarks/check_models.json]

Per robot: the fast FK (float64 and float32) against pytorch-kinematics and against MuJoCo's
own URDF import (every body, the hand points), the largest position error in metres; and the
batched SAT's verdict on every checked box pair against python-fcl on `--boxes` random
configurations (disagreements must be zero). The tests run the same comparisons on a few
dozen configurations.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

from kin_train import fk
from kin_train.model import KinematicModel
from robot import load_robot


def fk_errors(robot, n: int, seed: int = 0) -> dict:
    q = torch.as_tensor(np.random.default_rng(seed).uniform(robot.lower, robot.upper,
                                                            (n, robot.n)))
    ref = fk.reference_link_poses(robot, fk.build_chain(robot), q)
    out = {}
    for name, dtype in (("float64", torch.float64), ("float32", torch.float32)):
        poses = fk.FastFK(robot)(q.to(dtype))
        worst = 0.0
        for link, pose in poses.items():
            p = torch.stack([x if isinstance(x, torch.Tensor) else torch.full((n,), x)
                             for x in pose.p], -1).double()
            worst = max(worst, float((p - ref[link][:, :3, 3]).abs().max()))
        out[f"fast_vs_pytorch_kinematics_{name}_m"] = worst
    xyz, rpy = robot.base_origin_xml()
    model = mujoco.MjModel.from_xml_string(robot.source.clean_text(
        geometry=False, weld=(robot.base_link, xyz, rpy), mujoco='<compiler fusestatic="false"/>'))
    data = mujoco.MjData(model)
    poses = fk.FastFK(robot)(q)
    worst = 0.0
    for k in range(min(n, 300)):
        for joint, angle in robot.full_pose(q[k].numpy()).items():
            data.qpos[model.jnt_qposadr[model.joint(joint).id]] = angle
        mujoco.mj_kinematics(model, data)
        for b in range(1, model.nbody):
            name = model.body(b).name
            if name == "world":
                continue
            p = np.array([float(x[k]) if isinstance(x, torch.Tensor) else x
                          for x in poses[name].p])
            worst = max(worst, float(np.abs(p - data.xpos[b]).max()))
    out["fast_vs_mujoco_float64_m"] = worst
    out["mujoco_configurations"] = min(n, 300)
    return out


def box_agreement(robot, n: int, seed: int = 1) -> dict:
    model = KinematicModel(robot, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    disagree = colliding = 0
    t0 = time.perf_counter()
    for start in range(0, n, 1000):
        m = min(1000, n - start)
        q = model.lower + (model.upper - model.lower) * torch.rand(m, robot.n, generator=g,
                                                                   dtype=torch.float64)
        ours = (model.eager(q).pair_depth > 0).numpy()
        ref = model.boxes.fcl_collisions(q.numpy())
        disagree += int((ours != ref).sum())
        colliding += int(ref.any(1).sum())
    return {"configurations": n, "pairs": len(robot.pairs), "disagreements": disagree,
            "configurations_with_a_collision": colliding,
            "seconds": round(time.perf_counter() - t0, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", nargs="+",
                        default=["humanoid27", "poppy_humanoid", "unitree_g1"])
    parser.add_argument("--fk", type=int, default=1000, help="configurations for the FK check")
    parser.add_argument("--boxes", type=int, default=10000,
                        help="configurations for the box check")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/check_models.json"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = {"date": time.strftime("%Y-%m-%d"), "machine": platform.platform(),
               "robots": {}}
    for name in args.robots:
        robot = load_robot(name)
        results["robots"][name] = {"fk": fk_errors(robot, args.fk),
                                   "boxes": box_agreement(robot, args.boxes)}
        print(name, json.dumps(results["robots"][name]), flush=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
