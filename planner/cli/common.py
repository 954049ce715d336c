"""Small helpers shared by the subcommand modules: help formatting, JSON output, robot option."""

from __future__ import annotations

import argparse
import json

from planner.core.atomic import plain
from planner.model.robot import Robot, load_robot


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


to_jsonable = plain
"""numpy -> plain Python for json.dumps (planner.core.atomic.plain)."""


def print_json(obj) -> None:
    print(json.dumps(to_jsonable(obj), indent=None))
