"""Pairs per second and peak memory of `kin_train.evaluate` on a large goal set, chunked and not.

    python benchmarks/bench_eval_chunks.py --pairs 10000 --chunks 4096 10048 --out runs/bench_chunks

Generates (once) a goal file of `--pairs` pairs, then for every `--chunks` value runs

    python -m kin_train.evaluate --goals G --out OUT/chunkC --solver policy --no-compile \\
        --threads 1 --chunk C

in its own process and reports the wall time (start-up and judging included), pairs per
second and that process's peak resident memory (ru_maxrss of `resource.getrusage
(RUSAGE_CHILDREN)`, read in a wrapper process that has no other child). A chunk size of at
least the set's size runs it in one batch. Writes OUT/bench.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=31337)
    parser.add_argument("--chunks", type=int, nargs="+", default=[4096])
    parser.add_argument("--solver", default="policy")
    parser.add_argument("--out", type=Path, default=Path("runs/bench_chunks"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    goals = args.out / f"goals_{args.pairs}_{args.seed}.npz"
    if not goals.is_file():
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "kin_train.goals", "--n", str(args.pairs),
                        "--seed", str(args.seed), "--out", str(goals)], cwd=REPO, check=True)
        print(f"generated {goals} in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    rows = []
    for chunk in args.chunks:
        cmd = [sys.executable, "-m", "kin_train.evaluate", "--goals", str(goals), "--out",
               str(args.out / f"chunk{chunk}"), "--solver", args.solver, "--no-compile",
               "--threads", "1", "--chunk", str(chunk)]
        wrapper = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, "
                   "stdout=subprocess.DEVNULL); "
                   "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-c", wrapper, *cmd], cwd=REPO, check=True,
                             capture_output=True, text=True)
        wall = time.perf_counter() - t0
        peak_kb = int(res.stdout.split()[-1])  # KiB on Linux
        summary = json.loads((args.out / f"chunk{chunk}.json").read_text())
        row = {"chunk": chunk, "pairs": args.pairs, "wall_s": round(wall, 1),
               "pairs_per_s": round(args.pairs / wall, 1),
               "solve_time_s": round(summary["metrics"]["solve_time_s"], 1),
               "peak_rss_mb": round(peak_kb / 1024), "chunks": summary["info"].get("chunks", 1),
               "success_rate": summary["metrics"]["success_rate"],
               "command": " ".join(["python", *cmd[1:]])}
        rows.append(row)
        print(json.dumps(row), file=sys.stderr)
    load = os.getloadavg()
    result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} "
                         f"cores, load average {load[0]:.2f}", "runs": rows}
    (args.out / "bench.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
