"""Env-steps/s of the batched reach environment vs a MuJoCo per-configuration loop.

    python benchmarks/bench_env.py --out benchmarks/results.json [--robot NAME]   (make bench)

Measured in one run on this machine: the full env step (integration, FK, CoM/ZMP margin, box
self-collision on the checked pairs, reward, auto-reset) at N = 1, 64, 1024, 16384, eager and
under torch.compile; the anchor, MuJoCo on the same URDF (mj_kinematics + mj_comPos +
mj_collision restricted to the same link pairs) in a Python loop over configurations; and the
python-fcl reference checker.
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

from kin_train.env import EnvConfig, ReachEnv
from kin_train.model import KinematicModel
from robot import RobotModel, load_robot
from robot.cli import add_robot_argument


def bench_env(robot: RobotModel, n: int, compile: bool, seconds: float,
              aot: bool = True) -> float:
    env = ReachEnv(EnvConfig(num_envs=n, pool_size=4096), torch.Generator().manual_seed(0),
                   model=KinematicModel(robot), compile=compile)
    if not aot:  # the eager step where a compiled package would serve (kin_train.aot)
        env._aot = None
    g = torch.Generator().manual_seed(1)
    actions = torch.rand(16, n, robot.n, generator=g) * 2 - 1
    with torch.no_grad():
        for k in range(5):  # warm-up (and compilation)
            env.step(actions[k % 16])
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            env.step(actions[steps % 16])
            steps += 1
    return steps * n / (time.perf_counter() - start)


def mujoco_model(robot: RobotModel) -> mujoco.MjModel:
    """The URDF in MuJoCo (its own collision geometry) with collisions restricted to the
    checked link pairs; the base welded to the world."""
    spec = mujoco.MjSpec.from_string(robot.source.clean_text(
        mujoco='<compiler fusestatic="false" discardvisual="true" strippath="false"/>'))
    pairs = robot.pairs
    bodies = [b.name for b in spec.bodies if b.name and b.name != "world"]
    wanted = {frozenset(p) for p in pairs}
    for i, a in enumerate(bodies):
        for b in bodies[i + 1:]:
            if frozenset((a, b)) not in wanted:
                spec.add_exclude(bodyname1=a, bodyname2=b)
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = 1, 1
    return spec.compile()


def bench_mujoco(robot: RobotModel, seconds: float) -> float:
    model = mujoco_model(robot)
    data = mujoco.MjData(model)
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    rng = np.random.default_rng(0)
    qs = rng.uniform(lo, hi, size=(1000, model.nq))
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        data.qpos[:] = qs[n % 1000]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        mujoco.mj_collision(model, data)
        n += 1
    return n / (time.perf_counter() - start)


def bench_fcl(model: KinematicModel, seconds: float) -> float:
    q = model.lower + (model.upper - model.lower) * torch.rand(200, model.n_joints,
                                                               dtype=torch.float64)
    n, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        model.boxes.fcl_collisions(q.numpy())
        n += 200
    return n / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results.json"))
    parser.add_argument("--seconds", type=float, default=3.0, help="time per measurement")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024, 16384])
    add_robot_argument(parser)
    args = parser.parse_args()
    torch.set_num_threads(2)
    robot = load_robot(args.robot)
    model = KinematicModel(robot, dtype=torch.float64)
    results = {"robot": robot.name, "machine": f"{platform.machine()}, "
               f"{torch.get_num_threads()} threads, torch {torch.__version__}, mujoco "
               f"{mujoco.__version__}, {torch.backends.cpu.get_cpu_capability()}",
               "date": time.strftime("%Y-%m-%d"), "checked_pairs": model.n_pairs}
    results["mujoco_loop_configs_per_s"] = bench_mujoco(robot, args.seconds)
    results["fcl_configs_per_s"] = bench_fcl(model, args.seconds)
    eager, compiled, plain = {}, {}, {}
    for n in args.sizes:
        eager[str(n)] = bench_env(robot, n, False, args.seconds)
        compiled[str(n)] = bench_env(robot, n, True, args.seconds)
        print(f"N={n:6d}  eager {eager[str(n)]:12,.0f}  compiled {compiled[str(n)]:12,.0f} "
              "env-steps/s", flush=True)
        if n == 1:  # "eager" at N = 1 steps through the compiled package where it is built
            plain[str(n)] = bench_env(robot, n, False, args.seconds, aot=False)
            print(f"N={n:6d}  eager without the package {plain[str(n)]:12,.0f}", flush=True)
    best = {n: max(eager[n], compiled[n]) for n in eager}
    results["env_steps_per_s"] = best
    results["env_steps_per_s_eager"] = eager
    results["env_steps_per_s_compiled"] = compiled
    results["env_steps_per_s_eager_without_package"] = plain
    top = str(max(args.sizes))
    results["env_vs_mujoco_ratio"] = best[top] / results["mujoco_loop_configs_per_s"]
    results["env_vs_fcl_ratio"] = best[top] / results["fcl_configs_per_s"]
    print(json.dumps(results, indent=2))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
