"""How often white Gaussian exploration noise alone ends an episode, judged by the quasi-static
and by the momentum ZMP (EnvConfig.zmp), from random valid starts.

    python experiments/exploration_violations.py [--envs 2048] [--steps 10]

For each noise std (of the joint velocity limits) the actions are pure noise, a new draw every
control period, as DDPG's Gaussian exploration adds to a policy that commands zero: the share
of environments that violate (unstable or self-colliding) at the first step and within
`--steps` steps. docs/training.md ("The paper preset") quotes its table.
"""

from __future__ import annotations

import argparse

import torch

import robot
from kin_train.env import EnvConfig, ReachEnv
from kin_train.model import KinematicModel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=2048)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--stds", type=float, nargs="+", default=[0.02, 0.05, 0.1, 0.2, 0.3, 1.0])
    parser.add_argument("--robot", default="humanoid27")
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = KinematicModel(robot.load_robot(args.robot))
    print(f"| ZMP | noise std | violating at step 1 | violating within {args.steps} steps |")
    print("|---|---|---|---|")
    for zmp in ("momentum", "static"):
        for std in args.stds:
            cfg = EnvConfig(num_envs=args.envs, pool_size=4096, zmp=zmp, auto_reset=False)
            env = ReachEnv(cfg, torch.Generator().manual_seed(0), model=model)
            g = torch.Generator().manual_seed(1)
            dead = torch.zeros(args.envs, dtype=torch.bool)
            first = None
            for _ in range(args.steps):
                _, _, term, _, _ = env.step(std * torch.randn(args.envs, model.n_joints, generator=g))
                dead |= term
                first = float(term.float().mean()) if first is None else first
            print(f"| {zmp} | {std} | {100 * first:.1f} % | {100 * float(dead.float().mean()):.1f} % |",
                  flush=True)


if __name__ == "__main__":
    main()
