"""The ``espin`` command. Each subcommand lives in its own module under ``planner/commands``
(or ``hw/commands.py``) exposing ``register(subparsers)``; this file only wires them together and
turns user errors into one line on stderr and a non-zero exit."""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import sys

from planner import __version__
from planner.core.errors import EspinError

# Subcommand modules, in --help order. A module that is not there yet is skipped.
COMMAND_MODULES = (
    "planner.cli.plan",
    "planner.cli.check",
    "planner.cli.batch",
    "planner.cli.rig",
    "planner.cli.phantom",
    "planner.cli.robot",
)


class _Formatter(argparse.RawDescriptionHelpFormatter):
    pass


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="espin",
        description="Plan, check and execute electrospinning with a two-section continuum robot.",
        epilog="Example: espin plan            # plan on the default phantom, write results/plan/\n"
        "         espin robot info --json\n"
        "Units: mm and degrees at the command line (option names say which).",
        formatter_class=_Formatter,
    )
    parser.add_argument("--version", action="version", version=f"espin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        if importlib.util.find_spec(name) is None:
            continue  # that part of espin is not installed in this tree
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except EspinError as e:
        if getattr(args, "json", False):
            print(json.dumps({"error": {"reason": e.reason, "message": str(e), **_jsonable(e.details)}}))
        print(f"espin {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print(f"espin {args.command}: interrupted", file=sys.stderr)
        return 130


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        try:
            json.dumps(v)
            out[k] = v
        except TypeError:
            out[k] = str(v)
    return out


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
