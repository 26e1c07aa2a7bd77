"""Check a robot config: load it, print what the project made of it, draw it, and find the link
pairs the self-collision check should ignore.

    python -m robot.check robot/configs/poppy_humanoid.toml              # summary + picture
    python -m robot.check robot/configs/poppy_humanoid.toml --write-pairs  # and the pair list

The summary lists the joint groups (shared by both arms, each arm, held), limits, hand and spine
points, the support polygon, the standing ZMP margin, the boxes and how many pairs are checked.
The picture (PNG, default runs/check_<robot>.png) shows the standing robot with its collision
boxes (red: moved by the controlled joints) and its support polygon (green).

`--write-pairs` does what MoveIt's setup assistant does for its collision matrix: it samples
`--samples` configurations of the controlled joints uniformly within their limits and, from
how often each checked pair's boxes overlap, writes the config's `[collision] ignore_pairs`:
- pairs that never overlap in any sample (checking them costs time and finds nothing);
- pairs that overlap in at least `--often` of the samples: a structural overlap of the
  one-box-per-link model (two links joined by a small one, a box that encloses the joint of
  the next link), which would make most of the workspace count as a collision.
The list replaces the config's `[collision]` table; the comment beside each pair says why.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from robot import RobotDescriptionError, RobotModel, config_path, load_robot

#: Default share of samples above which a pair's box overlap counts as structural.
OFTEN = 0.2


def pair_rates(robot: RobotModel, samples: int, seed: int = 0) -> np.ndarray:
    """Share `(P,)` of uniform random configurations in which each checked pair's boxes
    overlap (the batched SAT of kin_train, float64)."""
    import torch

    from kin_train.model import KinematicModel

    model = KinematicModel(robot, dtype=torch.float64)
    g = torch.Generator().manual_seed(seed)
    hits = torch.zeros(len(robot.pairs), dtype=torch.float64)
    for start in range(0, samples, 4096):
        n = min(4096, samples - start)
        q = model.lower + (model.upper - model.lower) * torch.rand(
            n, robot.n, generator=g, dtype=torch.float64)
        with torch.no_grad():
            hits += (model.eager(q).pair_depth > 0).double().sum(0)
    return (hits / samples).numpy()


def ignore_block(robot: RobotModel, rates: np.ndarray, samples: int, often: float) -> str:
    """The `[collision]` TOML table for the pairs to ignore (see the module docstring)."""
    keep = {tuple(sorted(p)): why for p, why in robot.excluded_pairs.items() if why == "ignored"}
    lines = ["[collision]",
             f"# written by `python -m robot.check --write-pairs` ({samples} uniform samples):",
             "# pairs whose boxes never overlap, or overlap in at least "
             f"{often:.0%} of the samples", "ignore_pairs = ["]
    found = []
    for (a, b), r in zip(robot.pairs, rates, strict=True):
        if r == 0 or r >= often:
            found.append((tuple(sorted((a, b))),
                          "never" if r == 0 else f"{r:.0%} of samples"))
    for pair in sorted(keep):
        if pair not in {p for p, _ in found}:
            found.append((pair, "kept from the previous list"))
    for (a, b), why in sorted(found):
        lines.append(f'    ["{a}", "{b}"],  # {why}')
    lines.append("]")
    return "\n".join(lines) + "\n"


def write_block(path: Path, block: str) -> None:
    """Replace the `[collision]` table of the config at `path` by `block` (or append it)."""
    text = path.read_text()
    match = re.search(r"^\[collision\]\s*$", text, flags=re.M)
    if match:
        nxt = re.search(r"^\[[^\]]+\]\s*$", text[match.end():], flags=re.M)
        end = match.end() + nxt.start() if nxt else len(text)
        # keep a comment block that belongs to the next table
        text = text[:match.start()] + block + ("\n" + text[end:] if nxt else "")
    else:
        text = text.rstrip("\n") + "\n\n" + block
    path.write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="robot config (.toml) or a name in robot/configs/")
    parser.add_argument("--picture", type=Path, default=None,
                        help="PNG of the robot and its boxes (default runs/check_ROBOT.png)")
    parser.add_argument("--no-picture", action="store_true", help="skip the picture")
    parser.add_argument("--write-pairs", action="store_true",
                        help="sample the pairs and write [collision] ignore_pairs into the config")
    parser.add_argument("--samples", type=int, default=20000,
                        help="configurations sampled for --write-pairs (default 20000)")
    parser.add_argument("--often", type=float, default=OFTEN,
                        help=f"overlap share that makes a pair structural (default {OFTEN})")
    args = parser.parse_args(argv)
    try:
        path = config_path(args.config)
        robot = load_robot(path)
        print(robot.describe())
        if args.write_pairs:
            if args.samples < 100 or not 0 < args.often <= 1:
                parser.error("--samples must be >= 100 and --often in (0, 1]")
            rates = pair_rates(robot, args.samples)
            write_block(path, ignore_block(robot, rates, args.samples, args.often))
            updated = load_robot(path)
            print(f"wrote [collision] ignore_pairs into {path}: {len(updated.pairs)} pairs "
                  f"checked now (was {len(robot.pairs)})")
            robot = updated
        if not args.no_picture:
            from robot.render import render_png

            out = args.picture or Path("runs") / f"check_{robot.name}.png"
            print(f"wrote {render_png(out, robot, boxes=True)}")
    except RobotDescriptionError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
