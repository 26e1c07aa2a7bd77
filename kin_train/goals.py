"""Goal files (docs/design.md): fixed sets of start configurations and reachable goal pairs.

    python -m kin_train.goals --n 1000 --seed 7 --out runs/goals_7.npz [--robot poppy_humanoid]

Format: `.npz` with `q_start (N, n)` rad (the robot's controlled-joint order) and
`goals (N, 2, 3)` m, world frame (left, right), plus `q_goal (N, n)` (the configuration whose
hands are the goals: one known solution), `seed`, `robot` (its name) and `robot_hash`. Loading
a goal file made for another robot is an error. Starts and goals
are independent valid configurations (stable with the minimum margin, collision-free); the
goals are both hands of one such configuration, so each pair is reachable.
"""

from __future__ import annotations

import argparse
import io
import sys
import zipfile
from pathlib import Path

import numpy as np
import torch

from kin_train.env import EnvConfig
from kin_train.model import KinematicModel
from kin_train.outputs import prepare_prefix
from kin_train.policy import atomic_write_bytes
from kin_train.rollout import InputError, validate_inputs
from kin_train.sampling import sample_valid
from robot import DEFAULT_ROBOT, RobotDescriptionError, RobotModel, load_robot
from robot.cli import add_robot_argument

#: Goal-file streams are seeded apart from training (whose seeds are small integers), so that
#: evaluation pairs are disjoint from training draws.
GOAL_SEED_OFFSET = 1_000_003
DEFAULT_EVAL_SEED = 2026
DEFAULT_EVAL_SIZE = 1000


def default_eval_path(robot: RobotModel) -> Path:
    """Where the default evaluation set of `robot` lives (generated on first use)."""
    return Path("runs") / ("eval_goals.npz" if robot.name == DEFAULT_ROBOT
                           else f"eval_goals_{robot.name}.npz")


def generate_goal_set(model: KinematicModel | RobotModel | str, n: int, seed: int,
                      min_margin: float | None = None) -> dict[str, np.ndarray]:
    """`n` start configurations and reachable goal pairs of the robot of `model` (a
    KinematicModel, or a robot: then a float64 one is built) from `seed` (float64)."""
    if n < 1:
        raise InputError(f"--n must be at least 1, got {n}")
    if not isinstance(model, KinematicModel):
        model = KinematicModel(model, dtype=torch.float64)
    margin = EnvConfig().min_margin if min_margin is None else min_margin
    g = torch.Generator().manual_seed(GOAL_SEED_OFFSET + seed)
    q_start, _, _ = sample_valid(model, n, g, margin)
    q_goal, hands, _ = sample_valid(model, n, g, margin)
    return {"q_start": q_start.double().numpy(), "goals": hands.double().numpy(),
            "q_goal": q_goal.double().numpy(),
            "seed": np.array(seed), "robot": np.array(model.robot.name),
            "robot_hash": np.array(model.robot.hash)}


def save_goal_file(path: Path | str, data: dict[str, np.ndarray]) -> None:
    buffer = io.BytesIO()
    np.savez(buffer, **data)
    atomic_write_bytes(path, buffer.getvalue())


def load_goal_file(path: Path | str, robot: RobotModel) -> tuple[np.ndarray, np.ndarray]:
    """Load and validate a goal file of `robot`; returns `(q_start (N, n), goals (N, 2, 3))`
    float64."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"goal file {path} not found")
    if not zipfile.is_zipfile(path):
        raise InputError(f"goal file {path} is not a .npz archive (not a zip file)")
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}
    except ValueError as exc:  # object arrays: loading them would unpickle
        raise InputError(f"goal file {path} holds object arrays (pickled Python objects), "
                         "which are never loaded; a goal file holds numeric arrays") from exc
    except Exception as exc:
        first = (str(exc).strip().splitlines() or [""])[0][:160]
        raise InputError(f"goal file {path} is not a readable .npz ({type(exc).__name__}: "
                         f"{first})") from exc
    odd = [k for k, v in data.items() if not isinstance(v, np.ndarray)]
    if odd:
        raise InputError(f"goal file {path}: entry {odd[0]!r} is not a .npy array")
    missing = {"q_start", "goals"} - set(data)
    if missing:
        raise InputError(f"goal file {path} lacks {sorted(missing)}")
    if "robot_hash" in data and str(data["robot_hash"]) != robot.hash:
        made_for = str(data["robot"]) if "robot" in data else "another robot description"
        raise InputError(f"goal file {path} was made for {made_for} (hash "
                         f"{str(data['robot_hash'])[:12]}…), not for {robot.name} (hash "
                         f"{robot.hash[:12]}…); generate one with `python -m kin_train.goals "
                         f"--robot {robot.name}`")
    q, g = validate_inputs(data["q_start"], data["goals"], f"goal file {path}", robot)
    return q.numpy(), g.numpy()


def default_eval_set(robot: RobotModel, path: Path | str | None = None) -> Path:
    """The default evaluation set of `robot` (1000 pairs, fixed seed), generated on first
    use."""
    path = Path(path) if path is not None else default_eval_path(robot)
    if not path.is_file():
        save_goal_file(path, generate_goal_set(robot, DEFAULT_EVAL_SIZE, DEFAULT_EVAL_SEED))
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Generate a goal file of reachable pairs.")
    parser.add_argument("--n", type=int, default=DEFAULT_EVAL_SIZE, help="number of pairs")
    parser.add_argument("--seed", type=int, default=DEFAULT_EVAL_SEED, help="random seed")
    parser.add_argument("--out", type=Path, required=True, help="output .npz")
    parser.add_argument("--min-margin", type=float, default=None,
                        help="minimum ZMP margin in m (default: the env's)")
    add_robot_argument(parser)
    args = parser.parse_args(argv)
    try:
        prepare_prefix(args.out, ("",), "--out")  # before the pairs are drawn
        save_goal_file(args.out, generate_goal_set(load_robot(args.robot), args.n, args.seed,
                                                   args.min_margin))
    except (InputError, RobotDescriptionError, OSError) as exc:
        parser.exit(2, f"error: {exc}\n")
    except KeyboardInterrupt:
        print(f"interrupted: {args.out} is as it was", file=sys.stderr)
        return 130
    print(f"wrote {args.n} goal pairs to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
