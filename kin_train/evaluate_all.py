"""`make eval`: the default policy and every baseline on the default evaluation set.

    python -m kin_train.evaluate_all                       # all solvers, runs/eval
    python -m kin_train.evaluate_all --solvers dls,constrained --limit 200 --run-dir runs/e1

For each solver it writes RUN_DIR/<solver>.npz and .json (see `kin_train.evaluate`), then
RUN_DIR/results.md (the markdown table, with the command, goal file and machine) and
RUN_DIR/results.json (every summary), all atomically, and prints the table. When no policy
exists yet (none shipped, no runs/*/policy.pt) the policy rows are skipped with a note; a
policy that exists but cannot be loaded (corrupt, another robot or observation layout) is an
error (exit status 2).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from kin_train.evaluate import (
    POLICY_SOLVERS,
    SOLVERS,
    EvaluationError,
    add_policy_arguments,
    add_threads_argument,
    format_table,
    goal_configurations,
    load_pairs,
    machine_info,
    positive_int,
    run_solver,
    save_evaluation,
)
from kin_train.goals import default_eval_path, default_eval_set
from kin_train.model import KinematicModel
from kin_train.outputs import prepare_output
from kin_train.plots import plot_success_vs_tolerance
from kin_train.policy import CheckpointError, atomic_write_bytes, atomic_write_json, default_policy_path
from kin_train.rollout import InputError
from kin_train.solvers import resolve_matmul
from robot import RobotDescriptionError, load_robot
from robot.cli import add_robot_argument

DEFAULT_RUN_DIR = "runs/eval"  # runs/eval_<robot> for another robot than humanoid27
DEFAULT_SOLVERS = ("policy", "policy+shield", "policy+refine", "hybrid", "dls", "constrained",
                   "mink", "refine-near-goal", "refine-start")


def _solver_list(text: str) -> list[str]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in names if s not in SOLVERS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown solver(s) {unknown or text!r}; choose from {', '.join(SOLVERS)}")
    return names


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Evaluate the default policy and every "
                                     "baseline on the default evaluation set.")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help=f"where results go (default {DEFAULT_RUN_DIR}, or "
                             f"{DEFAULT_RUN_DIR}_ROBOT for another robot)")
    parser.add_argument("--goals", type=Path, default=None,
                        help="goal file (default runs/eval_goals.npz, or "
                             "runs/eval_goals_ROBOT.npz; generated if missing)")
    parser.add_argument("--solvers", type=_solver_list, default=list(DEFAULT_SOLVERS),
                        help="comma-separated solvers (default: " + ",".join(DEFAULT_SOLVERS)
                        + ")")
    parser.add_argument("--limit", type=positive_int, default=None,
                        help="evaluate only the first N pairs")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="policy to evaluate (default: the robot's shipped policy)")
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="policy rollout steps (default: the episode length, 150; "
                        "policy+refine and hybrid: 60 steps, then refinement)")
    add_policy_arguments(parser)
    add_threads_argument(parser)
    add_robot_argument(parser)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    command = "python -m kin_train.evaluate_all " + " ".join(sys.argv[1:] if argv is None
                                                               else argv)
    notes: list[str] = []
    try:
        robot = load_robot(args.robot)
        if args.run_dir is None:
            args.run_dir = Path(DEFAULT_RUN_DIR if default_eval_path(robot).name ==
                                "eval_goals.npz" else f"{DEFAULT_RUN_DIR}_{robot.name}")
        prepare_output(args.run_dir, "--run-dir")  # before any solver runs
        goals_path = args.goals if args.goals is not None else default_eval_set(robot)
        q_start, goals = load_pairs(goals_path, args.limit, robot)
        solvers = list(args.solvers)
        if args.checkpoint is None and any(s in POLICY_SOLVERS for s in solvers):
            try:
                default_policy_path(robot)
            except CheckpointError as exc:
                notes.append(f"{exc}: skipped the policy rows")
                print(f"note: {exc}: skipping the policy rows", file=sys.stderr)
                solvers = [s for s in solvers if s not in POLICY_SOLVERS]
        model64 = KinematicModel(robot, dtype=torch.float64)
        goal_configs = None
        if "refine-near-goal" in solvers:
            try:
                goal_configs = goal_configurations(goals_path, model64)[:len(q_start)]
            except EvaluationError as exc:
                notes.append(f"{exc}: skipped refine-near-goal")
                print(f"note: {exc}: skipping refine-near-goal", file=sys.stderr)
                solvers.remove("refine-near-goal")
        rows, summaries, curves = [], [], {}
        started = machine_info()
        for solver in solvers:
            t0 = time.perf_counter()
            ev = run_solver(solver, q_start, goals, checkpoint=args.checkpoint,
                            steps=args.steps, goal_configs=goal_configs, model64=model64,
                            compile_policy=args.compile, policy_matmul=args.policy_matmul,
                            chunk=args.chunk)
            wall = time.perf_counter() - t0
            name = solver.replace("+", "_")
            extra = {"goal_file": str(goals_path), "limit": args.limit, "wall_time_s": wall,
                     "robot": robot.name}
            save_evaluation(args.run_dir / name, ev, extra)
            rows.append((solver, ev.metrics))
            curves[solver] = (ev.arrays["dist_final"], ev.arrays["violation"].any(0))
            summaries.append({**ev.summary(), **extra})
            print(f"{solver}: success {ev.metrics['success_rate']:.1%}, "
                  f"{ev.metrics['time_per_pair_ms']:.2f} ms/pair ({wall:.1f} s with judging)",
                  file=sys.stderr)
        finished = machine_info()
        table = format_table(rows)
        figure = plot_success_vs_tolerance(
            curves, args.run_dir / "success_vs_tolerance.png",
            f"Success against tolerance ({len(q_start)} pairs of {goals_path.name})")
        md = [
            f"# Evaluation of {robot.name} on {goals_path} ({len(q_start)} pairs)", "",
            f"Command: `{command}`", "",
            table, "",
            f"![success against tolerance]({figure.name})", "",
            "Success: both hands within the tolerance at the end and no step of the trajectory "
            "unstable (ZMP margin below "
            "0.01 m) or in self-collision. Every solver iteration counts as a trajectory step. "
            "Times are wall-clock per goal pair: batch = the whole batch's time / N, seq. = "
            "the mean of per-pair times. The policy's MLP layers run in "
            f"{resolve_matmul(args.policy_matmul)} (`--policy-matmul {args.policy_matmul}`), "
            "everything else in float32 (policy "
            "rollout) or float64 (solvers and judging).", "",
            *(f"- **{s}**: {SOLVERS[s]}" for s, _ in rows), "",
            f"Machine: {finished['cpu_count']} CPUs ({finished['cpu_capability']}, native "
            f"bfloat16: {'yes' if finished['native_bfloat16'] else 'no'}), torch "
            f"{finished['torch']} with "
            f"{finished['torch_threads']} threads; load average at start "
            f"{_load(started)}, at end {_load(finished)}.",
            *(f"\nNote: {n}" for n in notes),
        ]
        atomic_write_bytes(args.run_dir / "results.md", ("\n".join(md) + "\n").encode())
        atomic_write_json(args.run_dir / "results.json",
                          {"command": command, "robot": robot.name, "robot_hash": robot.hash,
                           "goal_file": str(goals_path),
                           "n_pairs": len(q_start), "notes": notes, "results": summaries,
                           "machine": {"start": started, "end": finished}})
    except (InputError, CheckpointError, EvaluationError, RobotDescriptionError,
            OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: {args.run_dir}/results.md and results.json were not updated; "
              "every file there is whole (a solver's .npz/.json pair is replaced only once "
              "both are written)", file=sys.stderr)
        return 130
    print(table)
    for n in notes:
        print(f"\nnote: {n}")
    print(f"\nwrote {args.run_dir}/results.md and results.json")
    return 0


def _load(info: dict) -> str:
    load = info.get("load_average")
    return "n/a" if not load else f"{load[0]:.2f}"


if __name__ == "__main__":
    raise SystemExit(main())
