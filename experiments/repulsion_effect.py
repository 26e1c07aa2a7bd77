"""What the actor's collision repulsion changes for given weights: the same policy with the
repulsion off and at each clearance asked for, on one goal file.

    python experiments/repulsion_effect.py [--checkpoint C ...] [--goals runs/eval_goals.npz]
        [--clearance 0 0.005 0.01]

For each policy file and clearance b (0 = off) it rebuilds the actor with
`collision_repel = b` (kin_train.avoidance; the weights untouched), evaluates it exactly as
`python -m kin_train.evaluate --solver policy --no-compile` does (150 steps, bfloat16 matmuls,
judged in float64 over the whole path) and prints success within 1 cm, the share of paths
with a violating step, the violating pairs and the rollout's time. The success figures are
those of the compiled evaluation too (the compile changes no step); the times are not.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import torch

from kin_train.evaluate import load_pairs, run_solver
from kin_train.model import KinematicModel
from kin_train.policy import atomic_torch_save, default_policy_path, safe_torch_load
from robot import load_robot


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", nargs="+", default=None,
                        help="policy files (default: the shipped one)")
    parser.add_argument("--goals", default="runs/eval_goals.npz")
    parser.add_argument("--clearance", type=float, nargs="+", default=[0.0, 0.01],
                        help="repulsion clearances in m (0 = off)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    q_start, goals = load_pairs(Path(args.goals), None, load_robot("humanoid27"))
    model64 = KinematicModel(load_robot("humanoid27"), dtype=torch.float64)
    print("| policy | repulsion clearance | success 1 cm | paths violating | violating pairs "
          "| rollout s (eager) |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for checkpoint in args.checkpoint or [str(default_policy_path())]:
            payload = safe_torch_load(checkpoint, "policy")
            payload = payload.get("policy", payload)
            for b in args.clearance:
                payload["actor_spec"]["collision_repel"] = float(b)
                path = Path(tmp) / "policy.pt"
                atomic_torch_save(payload, path)
                ev = run_solver("policy", q_start, goals, checkpoint=path, model64=model64)
                bad = np.nonzero(ev.arrays["violation"].any(0))[0].tolist()
                m = ev.metrics
                print(f"| {checkpoint} | {b * 100:g} cm | {100 * m['success_rate_1cm']:.1f} % "
                      f"| {100 * m['violation_path']['any']:.1f} % | {bad} "
                      f"| {m['solve_time_s']:.1f} |")


if __name__ == "__main__":
    main()
