"""How well the training model's momentum ZMP matches MuJoCo's, on a policy's kinematic plans.

    python experiments/momentum_zmp_check.py [--checkpoint C] [--goals runs/transfer_goals.npz]

Rolls the policy out kinematically on the goal file, then computes the support-polygon margin
of the ZMP with its momentum terms along every plan twice: with `kin_train.dynamics.MomentumZMP`
(what training penalises) and with `dyn_test.analysis.CommandedZMP` (MuJoCo's whole-body
momentum balance of the same commanded trajectory on a rigid stance). Prints the agreement and
how many plans dip below the minimum margin, and at which step.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from dyn_test.analysis import CommandedZMP
from dyn_test.scene import Scene
from kin_train.dynamics import MomentumZMP
from kin_train.env import EnvConfig
from kin_train.model import KinematicModel
from kin_train.policy import default_policy_path
from kin_train.rollout import rollout
from robot import load_robot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", default=None, help="policy (default: the shipped one)")
    parser.add_argument("--goals", default="runs/transfer_goals.npz")
    args = parser.parse_args()
    torch.set_num_threads(1)
    goals = np.load(args.goals)
    traj = rollout(args.checkpoint or str(default_policy_path()), goals["q_start"], goals["goals"])
    Q = traj.q.double()  # (T+1, N, 13)
    model = KinematicModel(load_robot("humanoid27"), dtype=torch.float64)
    mz = MomentumZMP(model, EnvConfig().dt)
    mz.restart(Q[0])
    ours = torch.stack([model(Q[0]).margin] + [mz.step(Q[k])[1] for k in range(1, len(Q))])
    ours = ours.numpy()
    cz = CommandedZMP(Scene.build(model.robot))
    ref = np.stack([cz(Q[:, i].numpy())[1] for i in range(Q.shape[1])], axis=1)
    worst = np.abs(ours - ref).max(0)
    floor = EnvConfig().min_margin
    low = ref.min(0) < floor
    first = [int(np.argmax(ref[:, i] < floor)) for i in np.where(low)[0]]
    print(f"{Q.shape[1]} plans of {Q.shape[0] - 1} steps from {args.goals}")
    print(f"largest |MomentumZMP - MuJoCo| margin difference per plan: median "
          f"{np.median(worst) * 1e3:.2f} mm, max {worst.max() * 1e3:.2f} mm")
    steps, counts = np.unique(first, return_counts=True)
    print(f"plans whose momentum ZMP margin dips below {floor * 1e3:.0f} mm: MuJoCo "
          f"{int(low.sum())}, MomentumZMP {int((ours.min(0) < floor).sum())}; first such step "
          f"(step: plans): {dict(zip(steps.tolist(), counts.tolist()))}")


if __name__ == "__main__":
    main()
