"""Steps/s of the Gymnasium interface as a library sees it (docs/gym.md).

    python benchmarks/bench_gym.py [--robot NAME] [--threads 1] [--out benchmarks/results_gym.json]

- single: `gym.make("HumanoidMultiIK-v0")` (with Gymnasium's default wrappers), one robot,
  random actions, reset when an episode ends (resets are timed too); with the compiled step
  of `kin_train.aot` where its package is built, and without it (eager);
- goal: the same for `gym.make("HumanoidMultiIKGoal-v0")` (Dict observation; each step's
  reward is `compute_reward` of its observation);
- vector: `gym.make_vec("HumanoidMultiIK-v0", num_envs=16)` (the batched vector env,
  NextStep autoreset), env steps/s = vector steps x 16;
- sync: `gym.make_vec(..., vectorization_mode="sync")`, 16 single envs one after the other,
  for comparison.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import kin_train.gym_env  # noqa: F401  (registers the ids)
from kin_train.gym_env import ENV_ID, GOAL_ENV_ID
from robot import DEFAULT_ROBOT


def _actions(space: gym.spaces.Box, count: int = 4096) -> np.ndarray:
    """`count` random actions of `space`, drawn before the clock starts: the rates are the
    environment's, not those of Gymnasium's sampler (about 15 us a draw)."""
    space.seed(0)
    return np.stack([space.sample() for _ in range(count)])


def bench_single(robot: str, seconds: float, aot: bool = True, env_id: str = ENV_ID) -> float:
    env = gym.make(env_id, robot=robot)
    if not aot:  # the eager step, for comparison (kin_train.aot)
        env.unwrapped._batch.env._aot = None
    actions = _actions(env.action_space)
    env.reset(seed=0)
    for a in actions[:10]:  # warm-up
        env.step(a)
    env.reset(seed=1)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, term, trunc, _ = env.step(actions[steps % len(actions)])
        steps += 1
        if term or trunc:
            env.reset()
    return steps / (time.perf_counter() - start)


def bench_vector(robot: str, num_envs: int, seconds: float, mode: str) -> float:
    envs = gym.make_vec(ENV_ID, num_envs=num_envs, robot=robot, vectorization_mode=mode)
    actions = _actions(envs.action_space, 256)
    envs.reset(seed=0)
    for a in actions[:5]:
        envs.step(a)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        envs.step(actions[steps % len(actions)])
        steps += 1
    return steps * num_envs / (time.perf_counter() - start)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default=DEFAULT_ROBOT)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--seconds", type=float, default=20.0, help="per measurement")
    parser.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    result = {
        "single_steps_per_s": bench_single(args.robot, args.seconds),
        "single_steps_per_s_without_package": bench_single(args.robot, args.seconds, aot=False),
        "goal_env_steps_per_s": bench_single(args.robot, args.seconds, env_id=GOAL_ENV_ID),
        "vector_env_steps_per_s": bench_vector(args.robot, args.num_envs, args.seconds,
                                               "vector_entry_point"),
        "sync_env_steps_per_s": bench_vector(args.robot, args.num_envs, args.seconds, "sync"),
        "num_envs": args.num_envs, "robot": args.robot, "threads": args.threads,
        "machine": f"{cpu_name()}, {torch.get_num_threads()} torch thread(s), "
                   f"{len(os.sched_getaffinity(0))} cores",
        "torch": torch.__version__, "gymnasium": gym.__version__, "numpy": np.__version__,
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
    }
    print(json.dumps(result, indent=1))
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
