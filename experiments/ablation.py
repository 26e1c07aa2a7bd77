"""Ablation at equal wall-clock: train each variant for the same budget, evaluate on held-out pairs.

    python experiments/ablation.py --budget 300 --pairs 300 --out runs/ablation

Variants are the default preset with config overrides (see VARIANTS); `_U` holds the one that
was the `ungated` preset, the default until the gated actor replaced it. Each is trained through the
training CLI with the same seed and thread count, two at a time (one thread each), then its
policy is rolled out on the same held-out goal file (seed 77) and judged with the evaluation
metrics: success at 1 cm and 2 cm (both hands, no unstable or colliding step), median final
error and the fraction of trajectories with any violation. Writes OUT/ablation.md and .json.

The table holds every variant trained in OUT so far (`--only` limits what is trained now);
folders are numbered by a variant's position in VARIANTS, so new variants go at the end.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import torch

# Each APG row adds one mechanism to the row above; the first three have neither the momentum
# hinge, the desynchronised starts, the weight average, the precision term nor the teacher of
# the `ungated` preset (the default of 2026-12-13), the last row is the default preset. Rows
# are stored by position (OUT/v0, v1, ...), so new ones go at the end.
_NT = ["--apg.w_teacher", "0"]
_OLD = ["--apg.w_dynamic", "0", "--apg.ema_decay", "0", "--env.desync_start", "false",
        "--apg.w_log_reach", "0", *_NT]
# the ungated recipe: the default preset without the gate, the limit-aware DLS step, the
# acceleration term and the repulsion, with 1 cm clearances, a weaker precision term and
# 16-step windows
_U = ["--preset", "default", "--apg.dls_gate", "false", "--apg.dls_limits", "false",
      "--apg.dls_gate_gain", "1.0", "--apg.w_log_reach", "0.01", "--apg.collision_buffer", "0.01",
      "--apg.dynamic_buffer", "0.01", "--apg.w_accel", "0", "--apg.horizon", "16",
      "--apg.collision_repel", "0"]
# the gated rows: the default preset as it was before its collision clearance went to 1.5 cm
# (each row undoes what the rows below it added, so that it reruns its own configuration)
_D2 = ["--preset", "default", "--apg.collision_buffer", "0.02"]

VARIANTS: dict[str, list[str]] = {
    "paper (DDPG, paper networks)": ["--preset", "paper", "--max_episodes", "0"],
    "td3 (DDPG family default)": ["--preset", "td3"],
    "apg, no input features": [*_U, "--apg.reach_features", "false",
                               "--apg.dls_features", "false", *_OLD],
    "apg + reach features": [*_U, "--apg.dls_features", "false", *_OLD],
    "apg + reach + DLS features": [*_U, *_OLD],
    "apg + reach + DLS + momentum-ZMP hinge": [*_U, "--apg.ema_decay", "0",
                                               "--env.desync_start", "false",
                                               "--apg.w_log_reach", "0", *_NT],
    "+ desynchronised episode starts": [*_U, "--apg.ema_decay", "0",
                                        "--apg.w_log_reach", "0", *_NT],
    "+ averaged weights": [*_U, "--apg.w_log_reach", "0", *_NT],
    "+ precision term": [*_U, *_NT],
    "+ teacher for stalled episodes (ungated)": [*_U],
    "+ gated DLS step, gentle arrivals, 2 cm clearances": [*_D2, "--apg.collision_repel", "0",
                                                         "--apg.horizon", "16",
                                                         "--apg.dynamic_buffer", "0.02"],
    "+ 8-step windows": [*_D2, "--apg.collision_repel", "0", "--apg.dynamic_buffer", "0.02"],
    "+ 1.5 cm momentum-ZMP clearance": [*_D2, "--apg.collision_repel", "0",
                                        "--apg.dynamic_buffer", "0.015"],
    "+ 1.25 cm momentum-ZMP clearance": [*_D2, "--apg.collision_repel", "0"],
    "+ collision repulsion at deployment": [*_D2],
    "+ 1.5 cm collision clearance (default)": ["--preset", "default"],
}


def evaluate(policy_path: Path, goals: dict) -> dict:
    from kin_train.metrics import from_trajectory, success_summary
    from kin_train.rollout import rollout

    traj = rollout(str(policy_path), goals["q_start"], goals["goals"])
    return success_summary(from_trajectory(traj))


def transfer(policy_path: Path, out: Path, pairs: int) -> dict:
    """Dynamic success and falls over the first `pairs` pairs of the transfer goal file (kept
    from an earlier call when it ran on the same policy file and pairs)."""
    goals = Path("runs/transfer_goals.npz")
    done = out.with_suffix(".json")
    res = None
    if done.is_file() and done.stat().st_mtime > policy_path.stat().st_mtime:
        res = json.loads(done.read_text())
        if res["pairs"] != pairs or Path(res["goal_file"]) != goals:
            res = None
    if res is None:
        cmd = [sys.executable, "-m", "dyn_test.transfer", "--goals", str(goals),
               "--generate-goals", "--out", str(out), "--checkpoint", str(policy_path),
               "--episodes", str(pairs), "--quiet", "--snapshots", "0"]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
        res = json.loads(done.read_text())
    return {"dynamic_success": res["dynamic_success_rate"], "falls": res["falls"],
            "kinematic_success_transfer": res["kinematic_success_rate"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=float, default=300.0, help="training seconds each")
    parser.add_argument("--pairs", type=int, default=300, help="held-out pairs")
    parser.add_argument("--out", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--only", nargs="*", default=None, help="variant names to run")
    parser.add_argument("--parallel", type=int, default=2, help="runs at once")
    parser.add_argument("--transfer-pairs", type=int, default=30,
                        help="pairs of the MuJoCo transfer test per variant (0 = skip)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    dirs = {n: args.out / f"v{i}" for i, n in enumerate(VARIANTS)}
    selected = [n for n in VARIANTS if args.only is None or n in args.only]
    pending = [n for n in selected if not (dirs[n] / "policy.pt").exists()]
    while pending:
        batch, pending = pending[:args.parallel], pending[args.parallel:]
        procs = []
        for n in batch:
            # every row on the same clock: the compile counts, whatever the preset says
            cmd = [sys.executable, "-m", "kin_train.train", *VARIANTS[n], "--time_budget_s",
                   str(args.budget), "--budget_after_warmup", "false", "--max_wall_s", "0",
                   "--threads", "1", "--quiet", "--run-dir", str(dirs[n])]
            log = open(dirs[n].with_suffix(".log"), "w")
            procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT))
            print(f"[{time.strftime('%H:%M:%S')}] training {n}", flush=True)
        for p in procs:
            p.wait()
    from kin_train.goals import generate_goal_set

    goals = generate_goal_set("humanoid27", args.pairs, 77)
    rows = {}
    # the table: every variant trained so far in OUT (--only limits what is trained)
    for n in [n for n in VARIANTS if (dirs[n] / "policy.pt").exists()]:
        summary = json.loads((dirs[n] / "summary.json").read_text())
        rows[n] = {**evaluate(dirs[n] / "policy.pt", goals), "updates": summary["updates"],
                   "env_steps": summary["env_steps"], "wall_clock_s": summary["wall_clock_s"]}
        if args.transfer_pairs:
            rows[n].update(transfer(dirs[n] / "policy.pt", dirs[n] / "transfer",
                                    args.transfer_pairs))
        print(n, rows[n], flush=True)
    lines = [f"Training budget {args.budget:.0f} s each (one thread; this call trained "
             f"{args.parallel} run(s) at a time), {args.pairs} held-out pairs (seed 77), "
             "150-step rollouts. Dynamic: "
             f"the first {args.transfer_pairs} pairs of the transfer goal file through "
             "dyn_test.transfer (MuJoCo, full dynamics).", "",
             "| variant | success 1 cm | success 2 cm | median error (mm) | any violation | "
             "dynamic success (kinematic) | falls | updates | env steps |",
             "|---|---|---|---|---|---|---|---|---|"]
    for n, r in rows.items():
        dyn = (f"{r['dynamic_success']:.0%} ({r['kinematic_success_transfer']:.0%}) | "
               f"{r['falls']}") if "falls" in r else "- | -"
        lines.append(f"| {n} | {r['success_1cm']:.1%} | {r['success_2cm']:.1%} | "
                     f"{r['median_error_mm']:.1f} | {r['any_violation']:.1%} | {dyn} | "
                     f"{r['updates']} | {r['env_steps']:,} |")
    (args.out / "ablation.md").write_text("\n".join(lines) + "\n")
    (args.out / "ablation.json").write_text(json.dumps(rows, indent=2) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
