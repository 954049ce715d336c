"""Small helpers shared by the subcommand modules: the robot option and JSON output."""

from __future__ import annotations

import argparse
import json

from planner.core.atomic import plain
from planner.model.robot import Robot, load_robot


def add_robot_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None,
                   help="robot parameters (default: the shipped planner/data/robot.toml)")


def robot_from_args(args) -> Robot:
    return load_robot(getattr(args, "robot", None))


def print_json(obj) -> None:
    """One JSON object on stdout (numpy values as plain numbers, NaN/inf as null)."""
    print(json.dumps(plain(obj), indent=None))
