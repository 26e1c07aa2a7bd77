"""Goal files (DESIGN.md): fixed sets of start configurations and reachable goal pairs.

    python -m kin_train.goals --n 1000 --seed 7 --out runs/goals_7.npz

Format: `.npz` with `q_start (N, 13)` rad (robot.UPPER_BODY_JOINTS order) and
`goals (N, 2, 3)` m, world frame (left, right), plus `q_goal (N, 13)` (the configuration whose
hands are the goals: one known solution), `seed` and `robot_hash`. Starts and goals
are independent valid configurations (stable with the minimum margin, collision-free); the
goals are both hands of one such configuration, so each pair is reachable.
"""

from __future__ import annotations

import argparse
import io
from pathlib import Path

import numpy as np
import torch

import robot
from kin_train.env import EnvConfig
from kin_train.model import KinematicModel
from kin_train.policy import atomic_write_bytes
from kin_train.rollout import InputError, validate_inputs
from kin_train.sampling import sample_valid

#: Goal-file streams are seeded apart from training (whose seeds are small integers), so that
#: evaluation pairs are disjoint from training draws.
GOAL_SEED_OFFSET = 1_000_003
DEFAULT_EVAL_SEED = 2026
DEFAULT_EVAL_SIZE = 1000
DEFAULT_EVAL_PATH = Path("runs/eval_goals.npz")


def generate_goal_set(n: int, seed: int, min_margin: float | None = None,
                      model: KinematicModel | None = None) -> dict[str, np.ndarray]:
    """`n` start configurations and reachable goal pairs from `seed` (float64)."""
    if n < 1:
        raise InputError(f"--n must be at least 1, got {n}")
    model = model or KinematicModel(dtype=torch.float64)
    margin = EnvConfig().min_margin if min_margin is None else min_margin
    g = torch.Generator().manual_seed(GOAL_SEED_OFFSET + seed)
    q_start, _, _ = sample_valid(model, n, g, margin)
    q_goal, hands, _ = sample_valid(model, n, g, margin)
    return {"q_start": q_start.double().numpy(), "goals": hands.double().numpy(),
            "q_goal": q_goal.double().numpy(),
            "seed": np.array(seed), "robot_hash": np.array(robot.description_hash())}


def save_goal_file(path: Path | str, data: dict[str, np.ndarray]) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **data)
    atomic_write_bytes(path, buffer.getvalue())


def load_goal_file(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """Load and validate a goal file; returns `(q_start (N, 13), goals (N, 2, 3))` float64."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"goal file {path} not found")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except Exception as exc:
        raise InputError(f"goal file {path} is not a readable .npz ({exc})") from exc
    missing = {"q_start", "goals"} - set(data)
    if missing:
        raise InputError(f"goal file {path} lacks {sorted(missing)}")
    q, g = validate_inputs(data["q_start"], data["goals"], f"goal file {path}")
    return q.numpy(), g.numpy()


def default_eval_set(path: Path | str = DEFAULT_EVAL_PATH) -> Path:
    """The default evaluation set (1000 pairs, fixed seed), generated on first use."""
    path = Path(path)
    if not path.is_file():
        save_goal_file(path, generate_goal_set(DEFAULT_EVAL_SIZE, DEFAULT_EVAL_SEED))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Generate a goal file of reachable pairs.")
    parser.add_argument("--n", type=int, default=DEFAULT_EVAL_SIZE, help="number of pairs")
    parser.add_argument("--seed", type=int, default=DEFAULT_EVAL_SEED, help="random seed")
    parser.add_argument("--out", type=Path, required=True, help="output .npz")
    parser.add_argument("--min-margin", type=float, default=None,
                        help="minimum ZMP margin in m (default: the env's)")
    args = parser.parse_args(argv)
    try:
        save_goal_file(args.out, generate_goal_set(args.n, args.seed, args.min_margin))
    except InputError as exc:
        parser.exit(2, f"error: {exc}\n")
    print(f"wrote {args.n} goal pairs to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
