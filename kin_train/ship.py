"""Ship a trained policy with the project: `kin_train/policies/NAME.pt` (NAME `default` unless
`--name` says otherwise) + a sidecar JSON.

    python -m kin_train.ship runs/default-20261213-124720 [--eval runs/eval/policy.json ...]
    python -m kin_train.ship runs/ungated-... --name ungated   # kin_train/policies/ungated.pt

Copies the run's `policy.pt` (actor only, the docs/design.md policy contract) to `NAME.pt` and
writes `NAME.json` beside it with the run's preset and configuration, seed, command, wall-clock,
machine, and the evaluation metrics from the given evaluation JSON files. Nothing in the
weights or numbers is edited: they are copied from the run and its evaluations.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from kin_train.policy import CheckpointError, atomic_write_json, load_policy, shipped_policy


def ship(run_dir: Path, evals: list[Path], dest: Path | None = None,
         invocation: str | None = None) -> Path:
    """Copy RUN_DIR/policy.pt to `dest` (default: kin_train/policies/<robot>.pt) with a JSON
    sidecar of how it was made."""
    policy_path = run_dir / "policy.pt"
    robot = load_policy(policy_path).robot  # validates format, layout and robot hash
    dest = dest or shipped_policy(robot.name)
    summary = json.loads((run_dir / "summary.json").read_text())
    config = json.loads((run_dir / "config.json").read_text())
    # read everything before writing anything: a bad path leaves the shipped files as they were
    evaluations = {p.stem: json.loads(p.read_text()) for p in evals}
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = dest.with_suffix(".tmp")
    shutil.copyfile(policy_path, tmp)
    tmp.replace(dest)
    sidecar = {
        "source_run": run_dir.name,
        "robot": robot.name,
        "robot_hash": robot.hash,
        "command": summary.get("command"),
        "invocation": invocation,
        "wall_clock_s": summary.get("wall_clock_s"),
        "machine": summary.get("machine"),
        "episodes": summary.get("episodes"),
        "updates": summary.get("updates"),
        "env_steps": summary.get("env_steps"),
        "selected": summary.get("policy", "last"),
        "best_validation": summary.get("best_validation"),
        "seed": config.get("seed"),
        "algo": config.get("algo"),
        "config": config,
        "evaluations": evaluations,
    }
    atomic_write_json(dest.with_suffix(".json"), sidecar)
    return dest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Ship a run's policy as the default policy.")
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--eval", type=Path, nargs="*", default=[],
                        help="evaluation JSON files to record in the sidecar")
    parser.add_argument("--name", default=None,
                        help="file name in kin_train/policies/ (default: the robot's name, the "
                             "policy make eval and make transfer-test use)")
    parser.add_argument("--invocation", default=None,
                        help="how the run was started, as typed (e.g. 'make train')")
    args = parser.parse_args(argv)
    if args.name is not None and not args.name.isidentifier():
        parser.error(f"--name must be a plain identifier, got {args.name!r}")
    dest = shipped_policy(args.name) if args.name else None
    try:
        written = ship(args.run_dir, args.eval, dest=dest, invocation=args.invocation)
    except (CheckpointError, OSError, ValueError) as exc:  # one line, nothing half-written
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {written}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
