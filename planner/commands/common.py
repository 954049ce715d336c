"""Small helpers shared by the subcommand modules: help formatting, JSON output, robot option."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

from planner.robot import Robot, load_robot


def add_command(sub, name: str, help: str, example: str, **kw) -> argparse.ArgumentParser:
    """Add a subcommand whose --help ends with a runnable example."""
    return sub.add_parser(
        name, help=help, description=help, epilog=f"Example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter, **kw,
    )


def add_robot_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None,
                   help="robot parameters (default: the shipped planner/data/robot.toml)")


def robot_from_args(args) -> Robot:
    return load_robot(getattr(args, "robot", None))


def to_jsonable(x):
    """numpy scalars/arrays -> plain Python for json.dumps; NaN/inf -> None."""
    if isinstance(x, dict):
        return {k: to_jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return to_jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def print_json(obj) -> None:
    print(json.dumps(to_jsonable(obj), indent=None))
