"""Evaluate a solver on a goal file (docs/design.md, Evaluation protocol).

    python -m kin_train.evaluate --goals runs/eval_goals.npz --out runs/eval/policy
    python -m kin_train.evaluate --goals runs/eval_goals.npz --out runs/eval/mink --solver mink

Writes PREFIX.npz (q_final, q_final_all (every joint, in the JSON's `joint_names` order),
hands_final, success, dist_final, the per-step violation /
unstable / collided flags of every trajectory, steps_to_reach, iterations, ...) and
PREFIX.json (the metrics of `kin_train.metrics` plus the solver's settings), both atomically,
and prints a table. Without --checkpoint the policy is `default_policy_path()`.

Solvers (--solver): the registry of `kin_train.solvers`. Every solver starts from the file's
`q_start` and is judged on its whole path (control steps or iterations) by the same float64
kinematic model, except `refine-near-goal`, which stands in for a policy's final states when
no trained policy exists: it starts from each pair's goal configuration perturbed by joint
noise (re-drawn until valid).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from kin_train.env import EnvConfig
from kin_train.goals import GOAL_SEED_OFFSET, load_goal_file
from kin_train.metrics import compute_metrics, evaluate_path, metrics_from_arrays, per_pair_arrays
from kin_train.model import KinematicModel
from kin_train.outputs import prepare_prefix, replace_together
from kin_train.policy import CheckpointError, json_bytes, load_policy
from kin_train.rollout import InputError
from kin_train.solvers import (
    MATMUL_DTYPES,
    NEAR_GOAL_SIGMA,
    POLICY_SOLVERS,
    PolicySolver,
    Solver,
    make_solver,
    native_bfloat16,
)
from kin_train.solvers import SOLVERS as SOLVER_CLASSES
from robot import DEFAULT_ROBOT, RobotDescriptionError, RobotModel, load_robot
from robot.cli import add_robot_argument

#: name -> description (the table's legend): the solvers of kin_train.solvers.
SOLVERS: dict[str, str] = {name: cls.description for name, cls in SOLVER_CLASSES.items()}
#: `--policy-matmul` choices: a dtype, or "auto" (resolve_matmul).
MATMUL_CHOICES = ("auto", *MATMUL_DTYPES)
#: Most pairs per chunk of the policy solvers: a larger set runs in equal chunks (multiples
#: of 64 rows, so that the vectorised float32 kernels see a chunk's rows in the lanes the
#: unchunked run gives them; see join_evaluations for what stays equal), with a progress bar,
#: its per-pair results joined and judged as one set, so that memory is bounded by one
#: chunk's paths: a 150-step policy rollout and its judging take some 75 kB per pair. Larger
#: batches amortise the actor's per-step overhead (its collision repulsion): 51 us per pair
#: and step at 4096 pairs, 39 us at 8192 (docs/benchmarks_reliability.md).
EVAL_CHUNK = 8192
#: Per-step arrays `(T+1, N)` of an evaluation; the others are per pair `(N, ...)`.
STEP_ARRAYS = ("violation", "unstable", "collided")


class EvaluationError(RuntimeError):
    """An evaluation cannot run (e.g. no goal configurations for refine-near-goal)."""


@dataclass
class Evaluation:
    """One solver on one goal file: metrics (JSON), per-pair arrays (npz) and settings."""

    solver: str
    metrics: dict
    arrays: dict[str, np.ndarray]
    info: dict = field(default_factory=dict)

    def summary(self) -> dict:
        return {"solver": self.solver, "description": SOLVERS.get(self.solver, ""),
                "metrics": self.metrics, "info": self.info}


# --- goal configurations (for refine-near-goal) ---------------------------------------------
def goal_configurations(path: Path | str, model: KinematicModel) -> np.ndarray:
    """The joint configurations whose hands are the goals of a goal file `(N, n)` (of the
    robot of `model`, a float64 model).

    Goal files store only hand positions; the configurations are regenerated from the file's
    seed by the procedure of `kin_train.goals.generate_goal_set` and checked against the file
    (start configurations and goals must match to 1e-9). Raises EvaluationError otherwise.
    """
    from kin_train.sampling import sample_valid

    path = Path(path)
    q_start, goals = load_goal_file(path, model.robot)
    with np.load(path, allow_pickle=False) as f:
        if "q_goal" in f.files:
            q_goal = np.asarray(f["q_goal"], dtype=np.float64)
            if q_goal.shape != q_start.shape or not np.isfinite(q_goal).all():
                raise EvaluationError(f"goal file {path}: q_goal must be finite, shaped like "
                                      f"q_start {q_start.shape}, got {q_goal.shape}")
            return q_goal
        if "seed" not in f.files:
            raise EvaluationError(f"goal file {path} has no seed: cannot rebuild its goal "
                                  "configurations")
        seed = int(f["seed"])
    g = torch.Generator().manual_seed(GOAL_SEED_OFFSET + seed)
    n = q_start.shape[0]
    q_s, _, _ = sample_valid(model, n, g, EnvConfig().min_margin)
    q_g, hands, _ = sample_valid(model, n, g, EnvConfig().min_margin)
    if not (np.allclose(q_s.double().numpy(), q_start, atol=1e-9)
            and np.allclose(hands.double().numpy(), goals, atol=1e-9)):
        raise EvaluationError(f"goal file {path} does not reproduce from its seed {seed} with "
                              "the default minimum margin: cannot rebuild its goal configurations")
    return q_g.double().numpy()


# --- running solvers ------------------------------------------------------------------------
def _judge(solver: str, model64: KinematicModel, q_path: torch.Tensor, goals: torch.Tensor,
           iterations: torch.Tensor, solve_time_s: float, time_per_pair_s=None,
           info: dict | None = None) -> Evaluation:
    states = evaluate_path(model64, q_path, goals, iterations)
    metrics = compute_metrics(states, solve_time_s, iterations.numpy(),
                              None if time_per_pair_s is None else np.asarray(time_per_pair_s))
    arrays = per_pair_arrays(states)
    arrays["iterations"] = iterations.numpy()
    arrays["goals"] = goals.double().numpy()
    if time_per_pair_s is not None:
        arrays["time_per_pair_s"] = np.asarray(time_per_pair_s, dtype=np.float64)
    # every joint, held ones at the standing pose, in the order of info["joint_names"]: what a
    # hardware or ROS controller is sent
    robot = model64.robot
    arrays["q_final_all"] = robot.all_joints(arrays["q_final"])
    return Evaluation(solver, metrics, arrays,
                      (info or {}) | {"joint_names": list(robot.movable)})


def chunk_rows(chunk: int | None) -> int | None:
    """`chunk` rounded up to a multiple of 64 (None: no chunking)."""
    if chunk is None:
        return None
    if chunk < 1:
        raise InputError(f"the chunk size must be positive, got {chunk}")
    return -(-chunk // 64) * 64


def solver_settings(name: str, checkpoint=None, steps=None, compile_policy: bool = False,
                    policy_matmul: str = "auto", goal_configs=None, sigma: float = NEAR_GOAL_SIGMA,
                    seed: int = 0) -> dict:
    """The settings of the evaluation's options that solver `name` takes."""
    if name in POLICY_SOLVERS:
        return {"checkpoint": checkpoint, "steps": steps, "compile": compile_policy,
                "matmul": policy_matmul}
    if name == "refine-near-goal":
        if goal_configs is None:
            raise EvaluationError("refine-near-goal needs the goal configurations of the file")
        return {"goal_configs": goal_configs, "sigma": sigma, "seed": seed}
    return {}


def run_solver(
    solver: str | Solver,
    q_start: np.ndarray | torch.Tensor,
    goals: np.ndarray | torch.Tensor,
    checkpoint: Path | str | None = None,
    steps: int | None = None,
    goal_configs: np.ndarray | None = None,
    sigma: float = NEAR_GOAL_SIGMA,
    seed: int = 0,
    model64: KinematicModel | None = None,
    compile_policy: bool = False,
    policy_matmul: str = "auto",
    chunk: int | None = EVAL_CHUNK,
    progress: bool = True,
) -> Evaluation:
    """Run `solver` (a name in SOLVERS with the options below, or a built
    `kin_train.solvers.Solver`) on all pairs and judge it with the float64 `model64`
    (default: one of the checkpoint's robot, else of the default robot).

    The policy solvers run sets of more than `chunk` pairs (rounded up to a multiple of 64;
    None: all at once) in equal chunks of at most that many, one solver object for all, with a
    progress bar on stderr unless not `progress` (`join_evaluations`).

    Raises CheckpointError for a bad or missing policy, InputError for bad inputs and
    EvaluationError when the solver cannot run on this file."""
    if isinstance(solver, Solver):
        model64 = solver.model64
    else:
        if solver not in SOLVERS:
            raise InputError(f"unknown solver {solver!r}; choose from {', '.join(SOLVERS)}")
        if model64 is None:
            robot = load_policy(checkpoint).robot if checkpoint is not None else \
                load_robot(DEFAULT_ROBOT)
            model64 = KinematicModel(robot, dtype=torch.float64)
        settings = solver_settings(solver, checkpoint, steps, compile_policy, policy_matmul,
                                   goal_configs, sigma, seed)
        try:
            solver = make_solver(solver, model64, **settings)
        except ValueError as exc:
            raise InputError(str(exc)) from exc
        except RuntimeError as exc:
            raise EvaluationError(str(exc)) from exc
    q0 = torch.as_tensor(np.asarray(q_start), dtype=torch.float64)
    g = torch.as_tensor(np.asarray(goals), dtype=torch.float64)
    n = q0.shape[0]

    rows = chunk_rows(chunk)
    if isinstance(solver, PolicySolver) and rows is not None and n > rows:
        from tqdm import tqdm

        count = -(-n // rows)
        rows = chunk_rows(-(-n // count))  # equal chunks: no small last one
        parts = []
        with tqdm(total=n, desc=solver.name, unit="pairs", file=sys.stderr,
                  disable=not progress, dynamic_ncols=True) as bar:
            for lo in range(0, n, rows):
                parts.append(run_solver(solver, q0[lo:lo + rows], g[lo:lo + rows], chunk=None))
                bar.update(min(rows, n - lo))
        return join_evaluations(parts, rows)
    r = solver.solve(q0, g)
    return _judge(solver.name, model64, r.q_path, g, r.iterations, r.solve_time_s,
                  r.time_per_pair_s, info=r.info)


# --- chunks ---------------------------------------------------------------------------------
#: info entries of a chunk that add up over chunks, and those whose largest value counts
_INFO_SUMS = {"compile_time_s", "policy_time_s", "refine_time_s", "refine_invalid_start",
              "shielded_steps", "shielded_pairs", "held_pairs", "rows", "replaced", "from_end",
              "from_start", "goal_configs", "time_s", "pool_setup_s", "per_stage"}
_INFO_MAX = {"segment_steps_max", "steps"}


def _join_info(infos: list[dict]) -> dict:
    out = {}
    for key, first in infos[0].items():
        values = [i.get(key) for i in infos]
        if isinstance(first, dict):
            out[key] = _join_info(values)
        elif key == "per_stage":  # rows replaced per fallback stage
            width = max(len(v) for v in values)
            out[key] = [sum(v[k] for v in values if k < len(v)) for k in range(width)]
        elif key in _INFO_SUMS and all(isinstance(v, (int, float)) for v in values):
            out[key] = sum(values)
        elif key in _INFO_MAX and all(isinstance(v, (int, float)) for v in values):
            out[key] = max(values)
        else:
            out[key] = first
    return out


def join_evaluations(parts: list[Evaluation], chunk: int | None = None) -> Evaluation:
    """One evaluation of the pairs of `parts` (chunks of one set, in order): per-pair arrays
    joined (per-step ones padded with each row's last step, as `evaluate_path` holds a row
    that stopped), the metrics recomputed from them, times and counts added up.

    Every pair is judged exactly as in one run of the whole set; its path is the same as
    there up to the last bits of the float32 rollout, whose kernels depend on the batch (its
    size, where a row sits in it, and which rows the collision repulsion gathers): on 130
    pairs of the shipped policy in chunks of 64, every flag, step count and rate was the
    same and positions agreed within 2e-6 rad (tests/kin_train/test_reliability.py); on
    10,000 and 20,000 pairs no success or violation flag differed, but a few paths parted
    (up to 0.18 rad) and error percentiles moved (docs/benchmarks_reliability.md)."""
    first = parts[0]
    steps = max(p.arrays["violation"].shape[0] for p in parts)
    arrays = {}
    for key in first.arrays:
        values = [p.arrays[key] for p in parts]
        if key in STEP_ARRAYS:
            values = [np.concatenate([v, np.repeat(v[-1:], steps - v.shape[0], axis=0)])
                      for v in values]
            arrays[key] = np.concatenate(values, axis=1)
        else:
            arrays[key] = np.concatenate(values, axis=0)
    solve_time = sum(p.metrics["solve_time_s"] for p in parts)
    metrics = metrics_from_arrays(arrays, solve_time, arrays.get("iterations"),
                                  arrays.get("time_per_pair_s"), first.metrics["tolerance_m"])
    info = _join_info([p.info for p in parts]) | {"chunks": len(parts), "chunk_pairs": chunk}
    return Evaluation(first.solver, metrics, arrays, info)


# --- results files --------------------------------------------------------------------------
def save_evaluation(prefix: Path | str, ev: Evaluation, extra: dict | None = None) -> None:
    """PREFIX.npz (per-pair arrays) and PREFIX.json (summary, strict JSON), replaced together:
    both are written to temporaries first, so a failed write leaves the old pair as it was."""
    prefix = Path(prefix)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **ev.arrays)
    replace_together({prefix.with_name(prefix.name + ".npz"): buffer.getvalue(),
                      prefix.with_name(prefix.name + ".json"):
                      json_bytes({**ev.summary(), **(extra or {})})})


def load_evaluation(prefix: Path | str) -> tuple[dict, dict[str, np.ndarray]]:
    """(summary, arrays) written by `save_evaluation`."""
    prefix = Path(prefix)
    summary = json.loads(prefix.with_name(prefix.name + ".json").read_text())
    with np.load(prefix.with_name(prefix.name + ".npz"), allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    return summary, arrays


# --- the table ------------------------------------------------------------------------------
def _f(x, fmt: str) -> str:
    return "–" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)


TABLE_HEADER = (
    "| solver | success 1 cm | 2 cm | 1 mm | left err mm (mean / med / p95) | right err mm "
    "(mean / med / p95) | any violation on path (unstable / collision) | violation at end "
    "| min ZMP margin mm | steps to reach (median) | iterations (mean) | ms / pair |"
)


def table_row(solver: str, m: dict) -> str:
    el, er = m["error_mm"]["left"], m["error_mm"]["right"]
    vp, ve = m["violation_path"], m["violation_end"]
    it = m.get("iterations", {}).get("mean")
    timing = f"{_f(m['time_per_pair_ms'], '.2f')}" + (" (seq.)" if m["timing"] == "sequential"
                                                       else " (batch)")
    return (f"| {solver} | {m['success_rate_1cm']:.1%} | {m['success_rate_2cm']:.1%} | "
            f"{m['success_rate_1mm']:.1%} | {_f(el['mean'], '.2f')} / {_f(el['median'], '.3f')}"
            f" / {_f(el['p95'], '.2f')} | {_f(er['mean'], '.2f')} / {_f(er['median'], '.3f')} /"
            f" {_f(er['p95'], '.2f')} | {vp['any']:.1%} ({vp['unstable']:.1%} / "
            f"{vp['collision']:.1%}) | {ve['any']:.1%} | {_f(m['min_margin_mm'], '.2f')} | "
            f"{_f(m['steps_to_reach']['median'], '.0f')} | {_f(it, '.1f')} | {timing} |")


def format_table(rows: list[tuple[str, dict]]) -> str:
    """Markdown table of (solver, metrics) rows."""
    sep = "|" + "|".join("---" for _ in range(TABLE_HEADER.count("|") - 1)) + "|"
    return "\n".join([TABLE_HEADER, sep, *(table_row(s, m) for s, m in rows)])


def machine_info() -> dict:
    import os
    import platform

    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    return {"cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "load_average": list(load) if load else None, "platform": platform.platform(),
            "torch": torch.__version__,
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "native_bfloat16": native_bfloat16()}


# --- CLI ------------------------------------------------------------------------------------
def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from exc
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def add_policy_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-compile", dest="compile", action="store_false",
                        help="run the policy rollout eagerly (default: torch.compile the model "
                             "and actor after a warm-up; compile time is reported apart)")
    parser.add_argument("--policy-matmul", choices=MATMUL_CHOICES, default="auto",
                        help="dtype of the MLP actor's layers (default auto: bfloat16 on CPUs "
                             "with AVX-512 BF16 or AMX, where it is 1.1-1.4x faster with the "
                             "same success on the default set, benchmarks/bench_policy.py; "
                             "float32 elsewhere, where bfloat16 is emulated and some 45x "
                             "slower; the rest stays float32, and so does the paper's actor)")
    parser.add_argument("--chunk", type=positive_int, default=EVAL_CHUNK,
                        help="policy solvers: most pairs per chunk (rounded up to a multiple "
                             "of 64); larger sets run in equal chunks with a progress bar and "
                             f"bounded memory (default {EVAL_CHUNK})")


def add_threads_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=positive_int, default=1,
                        help="torch intra-op threads (default 1: the solvers run many small "
                        "batched ops, for which a second thread mostly adds contention; on "
                        "the shared 2-core machine 1 thread was 3-4x faster than 2)")


def load_pairs(goals: Path, limit: int | None, robot: RobotModel
               ) -> tuple[np.ndarray, np.ndarray]:
    q_start, g = load_goal_file(goals, robot)
    if limit is not None:
        q_start, g = q_start[:limit], g[:limit]
    return q_start, g


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Evaluate a solver (default: the learned policy) on a goal file.",
        epilog="solvers: " + "; ".join(f"{k}: {v}" for k, v in SOLVERS.items()))
    parser.add_argument("--goals", type=Path, required=True, help="goal file (.npz)")
    parser.add_argument("--out", type=Path, required=True,
                        help="output prefix: writes PREFIX.npz and PREFIX.json")
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="policy or training checkpoint (default: the robot's shipped "
                             "policy, kin_train/policies/ROBOT.pt)")
    parser.add_argument("--solver", default="policy", choices=list(SOLVERS),
                        help="which solver to evaluate (default: policy)")
    parser.add_argument("--steps", type=positive_int, default=None,
                        help="policy rollout steps (default: the episode length, 150; "
                        "policy+refine and hybrid: 60 steps, then refinement)")
    parser.add_argument("--limit", type=positive_int, default=None,
                        help="evaluate only the first N pairs")
    parser.add_argument("--sigma", type=float, default=NEAR_GOAL_SIGMA,
                        help="joint noise (rad) of refine-near-goal's starts")
    parser.add_argument("--seed", type=int, default=0, help="seed of refine-near-goal's noise")
    add_policy_arguments(parser)
    add_threads_argument(parser)
    add_robot_argument(parser)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        prepare_prefix(args.out, (".npz", ".json"), "--out")
        robot = load_robot(args.robot)
        q_start, goals = load_pairs(args.goals, args.limit, robot)
        model64 = KinematicModel(robot, dtype=torch.float64)
        goal_configs = None
        if args.solver == "refine-near-goal":
            goal_configs = goal_configurations(args.goals, model64)[:len(q_start)]
        ev = run_solver(args.solver, q_start, goals, checkpoint=args.checkpoint,
                        steps=args.steps, goal_configs=goal_configs, sigma=args.sigma,
                        seed=args.seed, model64=model64, compile_policy=args.compile,
                        policy_matmul=args.policy_matmul, chunk=args.chunk)
        save_evaluation(args.out, ev, {"goal_file": str(args.goals), "limit": args.limit,
                                       "robot": robot.name, "robot_hash": robot.hash,
                                       "machine": machine_info()})
    except (InputError, CheckpointError, EvaluationError, RobotDescriptionError,
            OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: {args.out}.npz and .json are as they were", file=sys.stderr)
        return 130
    print(format_table([(ev.solver, ev.metrics)]))
    print(f"\nwrote {args.out}.npz and {args.out}.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
