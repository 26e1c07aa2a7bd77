"""The `--robot` option that every command shares."""

from __future__ import annotations

import argparse

from robot import DEFAULT_ROBOT, available_robots


def add_robot_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--robot", default=DEFAULT_ROBOT, metavar="NAME|CONFIG",
        help=f"robot: a config file (.toml) or a name in robot/configs/ ({', '.join(available_robots())}; "
             f"default {DEFAULT_ROBOT})")
