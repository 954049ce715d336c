"""Small helpers shared by the subcommand modules: the robot option, JSON output and the number type."""

from __future__ import annotations

import argparse
import json
import math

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


def finite_float(text: str) -> float:
    """The argparse type of every numeric option that takes a real number: inf, -inf and nan are
    refused (argparse names the option in its one-line error)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    return value
