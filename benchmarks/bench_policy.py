"""Policy rollout time per goal pair: float32 vs bfloat16 matmuls in the actor's MLP layers, and
the safety shield's cost.

    python benchmarks/bench_policy.py [--checkpoint C] [--pairs 1000] [--repeats 3]

Measured in one run: the default policy (or C) rolled out for 150 steps on the first `pairs`
pairs of the default evaluation set, all at once, kinematic model and actor under
torch.compile (after a warm-up that pays the compilation), one thread — the evaluation's
`policy` row. The anchor is the float32 rollout; the bfloat16 one (`Policy.set_matmul_dtype`,
autocast around the MLP only) is reported as its ratio, with both success rates so that the
speed is not bought with accuracy; the third row is the bfloat16 rollout through
`kin_train.deploy.shield` (the evaluation's `policy+shield` row), the fourth the same with the
shield's projection onto the linearised constraints (`ShieldConfig(project=True)`).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch

from kin_train.deploy.shield import ShieldConfig
from kin_train.evaluate import load_pairs
from kin_train.goals import default_eval_set
from kin_train.metrics import from_trajectory, success_summary
from kin_train.model import KinematicModel
from kin_train.networks import compiled_actor
from kin_train.policy import default_policy_path, load_policy
from kin_train.rollout import rollout
from robot import load_robot


def bench(checkpoint: Path, q_start, goals, matmul: torch.dtype | None, repeats: int,
          shield: bool | ShieldConfig = False) -> dict:
    policy = load_policy(checkpoint)
    if matmul is not None:
        policy.set_matmul_dtype(matmul)
    policy.actor = compiled_actor(policy.actor)
    model = KinematicModel(policy.robot, dtype=torch.float32, compile=True)
    t0 = time.perf_counter()
    rollout(policy, q_start, goals, steps=2, model=model, shield=shield)  # compilation
    compile_s = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        traj = rollout(policy, q_start, goals, model=model, shield=shield)
        times.append(time.perf_counter() - t0)
    ms = 1e3 * statistics.median(times) / len(q_start)
    return {"ms_per_pair": ms, "compile_s": compile_s, "times_s": times,
            **success_summary(from_trajectory(traj))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, default=None)
    parser.add_argument("--pairs", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON")
    args = parser.parse_args()
    torch.set_num_threads(1)
    checkpoint = args.checkpoint or default_policy_path()
    robot = load_robot("humanoid27")
    q_start, goals = load_pairs(default_eval_set(robot), args.pairs, robot)
    variants = (("float32", None, False), ("bfloat16", torch.bfloat16, False),
                ("bfloat16 + shield", torch.bfloat16, True),
                ("bfloat16 + projecting shield", torch.bfloat16, ShieldConfig(project=True)))
    rows = {name: bench(checkpoint, q_start, goals, dtype, args.repeats, shield)
            for name, dtype, shield in variants}
    ratio = rows["float32"]["ms_per_pair"] / rows["bfloat16"]["ms_per_pair"]
    shield_cost = rows["bfloat16 + shield"]["ms_per_pair"] / rows["bfloat16"]["ms_per_pair"]
    print(f"policy {checkpoint}, {len(q_start)} pairs, 150 steps, 1 thread, "
          f"{platform.machine()}, torch {torch.__version__}")
    print("| MLP matmuls | ms / pair | success 1 cm | success 2 cm | median error (mm) | "
          "paths with a violation |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['ms_per_pair']:.3f} | {r['success_1cm']:.1%} | "
              f"{r['success_2cm']:.1%} | {r['median_error_mm']:.2f} | {r['any_violation']:.1%} |")
    print(f"bfloat16 speed-up over float32 (same run): {ratio:.2f}x; "
          f"the shield's time factor: {shield_cost:.2f}x")
    if args.out:
        args.out.write_text(json.dumps({"checkpoint": str(checkpoint), "rows": rows,
                                        "speedup": ratio, "shield_factor": shield_cost,
                                        "date": time.strftime("%Y-%m-%d %H:%M"),
                                        "machine": platform.machine()}, indent=2) + "\n")


if __name__ == "__main__":
    main()
