"""Latency of one query: a solver object built once, then solve() on 1, 10, 100, 1000 pairs.

    python benchmarks/bench_latency.py [--robot humanoid27] [--sizes 1 10 100 1000]
        [--solvers policy hybrid mink] [--repeats 3] [--out benchmarks/latency.json]

Per solver and batch size, in one process on one thread: `cold` is building the solver
(imports done; policy and models loaded) plus its first solve of that batch size and the
one-off sampling of the hybrid's fallback pool (which the first query that needs the
fallback pays); `warm` is the median of further solves of fresh pairs of the same size:
`--repeats` of them, and at least `--min-pairs` pairs in all (100 single-pair queries: one
pair's time depends on how many steps it takes, so three would be a draw of three).
`cold_start_s` (first row of each solver) is a new Python process with an empty
torch.compile cache: imports, loading, one pair solved. At N = 1 (and for the small batches
the policy solvers roll out one pair after the other) each rollout step is one call of the
policy step package (kin_train.aot: the actor and the env's step) where it is built;
`..._eager` repeats the warm queries and the cold start without the packages.
The policy solvers run eagerly (no torch.compile: a compile costs minutes once per batch size,
see docs/evaluation.md). Pairs
are drawn from a goal set of the robot with a seed the evaluation sets do not use. Figures are
ms per query (the whole batch) and per pair.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from kin_train.goals import generate_goal_set
from kin_train.model import KinematicModel
from kin_train.solvers import make_solver
from robot import load_robot
from robot.cli import add_robot_argument

COLD_START = """
import time
t0 = time.perf_counter()
import sys
import numpy as np
import torch
torch.set_num_threads(1)
from kin_train.solvers import make_solver
from robot import load_robot
solver = make_solver(sys.argv[1], load_robot(sys.argv[2]))
pair = np.load(sys.argv[3])
solver.solve(pair["q"], pair["g"])
print(time.perf_counter() - t0)
"""


def cold_start(name: str, robot: str, q: np.ndarray, g: np.ndarray,
               package: bool = True) -> float:
    """Seconds from a new process's start to one solved pair: imports, loading, the solve,
    with an empty TORCHINDUCTOR_CACHE_DIR (a warm compile cache does not count); without
    `package`, also without the compiled packages (kin_train.aot)."""
    with tempfile.TemporaryDirectory() as tmp:
        np.savez(Path(tmp) / "pair.npz", q=q[None], g=g[None])
        env = os.environ | {"TORCHINDUCTOR_CACHE_DIR": str(Path(tmp) / "inductor")}
        if not package:
            env["HUMANOID_MULTI_IK_AOT_DIR"] = str(Path(tmp) / "no_packages")
        out = subprocess.run([sys.executable, "-c", COLD_START, name, robot,
                              str(Path(tmp) / "pair.npz")], env=env, check=True,
                             capture_output=True, text=True)
    return round(float(out.stdout.strip().splitlines()[-1]), 2)


def warm_median(solver, q_all: np.ndarray, g_all: np.ndarray, n: int, count: int) -> float:
    """The median time (s) of `count` warm queries of n pairs: blocks 1 to count of the pairs
    (block 0 served the cold query)."""
    times = []
    for k in range(1, count + 1):
        t1 = time.perf_counter()
        solver.solve(q_all[k * n:(k + 1) * n], g_all[k * n:(k + 1) * n])
        times.append(time.perf_counter() - t1)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1, 10, 100, 1000])
    parser.add_argument("--solvers", nargs="+", default=["policy", "hybrid", "mink"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--min-pairs", type=int, default=100)
    parser.add_argument("--seed", type=int, default=90210)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/latency.json"))
    add_robot_argument(parser)
    args = parser.parse_args()
    torch.set_num_threads(1)
    robot = load_robot(args.robot)
    model64 = KinematicModel(robot, dtype=torch.float64)

    def queries(n: int) -> int:
        return max(args.repeats, -(-args.min_pairs // n))

    need = max(n * (queries(n) + 1) for n in args.sizes)
    pairs = generate_goal_set(model64, need, args.seed)
    q_all, g_all = pairs["q_start"], pairs["goals"]
    rows = []
    for name in args.solvers:
        for n in args.sizes:
            if name == "mink" and n > 100:  # one pair at a time: linear in n
                continue
            t0 = time.perf_counter()
            solver = make_solver(name, model64)
            r = solver.solve(q_all[:n], g_all[:n])
            if getattr(solver, "pool", None) is not None:
                solver.pool.sample()
            cold = time.perf_counter() - t0
            med = warm_median(solver, q_all, g_all, n, queries(n))
            row = {"solver": name, "pairs": n, "queries": queries(n), "cold_s": round(cold, 3),
                   "warm_ms_per_query": round(med * 1e3, 2),
                   "warm_ms_per_pair": round(med * 1e3 / n, 3),
                   "first_solve_time_s": round(r.solve_time_s, 3)}
            if n == 1 and name != "mink":  # the same queries without the packages
                actor = solver.policy.actor
                package = getattr(actor, "aot", None)
                where = os.environ.get("HUMANOID_MULTI_IK_AOT_DIR")
                with tempfile.TemporaryDirectory() as empty:
                    os.environ["HUMANOID_MULTI_IK_AOT_DIR"] = empty  # no env step package
                    actor.aot = None
                    try:
                        row["warm_ms_per_query_eager"] = round(
                            warm_median(solver, q_all, g_all, n, queries(n)) * 1e3, 2)
                    finally:  # the packages' place as it was, for the solvers after this one
                        if where is None:
                            del os.environ["HUMANOID_MULTI_IK_AOT_DIR"]
                        else:
                            os.environ["HUMANOID_MULTI_IK_AOT_DIR"] = where
                        actor.aot = package
            if n == args.sizes[0]:
                row["cold_start_s"] = cold_start(name, args.robot, q_all[0], g_all[0])
                row["cold_start_s_eager"] = cold_start(name, args.robot, q_all[0],
                                                            g_all[0], package=False)
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = {"robot": robot.name, "date": time.strftime("%Y-%m-%d"),
           "machine": f"{platform.machine()} {platform.processor() or ''}, 1 thread, torch "
                      f"{torch.__version__}, {torch.backends.cpu.get_cpu_capability()}",
           "rows": rows}
    args.out.write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
