"""The ``espin`` command: one module per subcommand, loaded only when that subcommand runs.

Each subcommand module (``planner/cli/<name>.py``) has ``EXAMPLE`` (text for its --help),
``add_arguments(parser)`` and ``run(args) -> exit code``. :data:`SUBCOMMANDS` names them with
their one-line help, so ``espin --help`` imports none of them and ``espin robot fk`` imports only
what the robot model needs: the start-up cost of a command is the cost of what it uses.

User errors (planner.core.errors.EspinError) become one line on stderr and the error's exit code;
Ctrl-C and SIGTERM, at any moment, one line and 130 or 143 (planner.core.interrupt).
No layer imports this package: it sits on top of every layer.
"""

from __future__ import annotations

from planner.core import interrupt

interrupt.install(defer=True)  # first: a stop during the imports below is kept for main() to honour

import argparse  # noqa: E402
import importlib  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import re  # noqa: E402
import signal  # noqa: E402
import sys  # noqa: E402

from planner.core.atomic import plain  # noqa: E402
from planner.core.errors import EspinError, Interrupted  # noqa: E402
from planner.core.version import __version__  # noqa: E402

SUBCOMMANDS: dict = {
    "plan": ("planner.cli.plan",
             "plan a certified insertion to a target in a phantom (or a bench sweep) and write the plan file"),
    "check": ("planner.cli.check", "re-certify a plan: schema, robot, phantom hash, kinematics, exact FCL clearance"),
    "batch": ("planner.cli.batch", "plan every phantom mesh in a folder x its targets; write summary.csv, each plan "
                                   "and an HTML/Markdown report"),
    "design": ("planner.cli.design", "robot designs x phantoms x targets with the batch engine: which bend limits, "
                                     "section lengths and diameters reach which airways"),
    "view": ("planner.cli.view", "the plan in 3D: one HTML file that opens offline (or --slicer DIR: files for 3D Slicer)"),
    "serve": ("planner.cli.serve", "a resident planner on loopback: the phantom in 3D in a browser, plan by clicking"),
    "execute": ("planner.cli.execute",
                "stream a certified plan to the servos (or the emulator) and stop safely on any fault"),
    "emulator": ("planner.cli.emulator",
                 "MX-28 servos on a pseudo-terminal: prints its /dev/pts path, runs until Ctrl-C"),
    "calibrate": ("planner.cli.calibrate", "fit zero, gain and backlash per section from (ticks, measured bend deg) "
                                           "pairs; write rig.toml"),
    "phantom": ("generate bronchus phantoms; inspect an airway mesh (entry, branches, targets); measure trees", {
        "generate": ("planner.cli.phantom_generate", "write seeded bronchus phantom(s) (mesh + sidecar NAME.json)"),
        "info": ("planner.cli.phantom_info", "entry, branches and reachable targets of an airway mesh"),
        "stats": ("planner.cli.phantom_stats", "morphometry of airway trees (bronchus angles, lengths, diameters, "
                                               "trachea shape, straight-tube reach): tables, figures, realism table"),
    }),
    "robot": ("show the robot model: parameters, forward kinematics, joint profile", {
        "info": ("planner.cli.robot_info", "robot parameters, section layout and tick resolution"),
        "fk": ("planner.cli.robot_fk", "needle tip pose for given section bends"),
        "profile": ("planner.cli.robot_profile",
                    "joint contour (eqs 5-10), closure and critical N, centreline change; writes figures"),
    }),
}
"""name -> (module, help) for a subcommand, or (help, {name: (module, help)}) for a group."""


def _chosen(argv: list[str]) -> list[str]:
    """The subcommand path the user typed (e.g. ['robot', 'fk']): the first words that are not options."""
    words = [a for a in argv if not a.startswith("-")]
    path, table = [], SUBCOMMANDS
    for w in words:
        entry = table.get(w) if isinstance(table, dict) else None
        if entry is None:
            break
        path.append(w)
        if not isinstance(entry[1], dict):
            break
        table = entry[1]
    return path


def _add_leaf(sub, name: str, module: str, help_text: str, load: bool) -> None:
    """A subcommand parser; its module's options and ``run`` only when it was chosen (``load``)."""
    if not load:
        sub.add_parser(name, help=help_text, description=help_text)
        return
    mod = importlib.import_module(module)
    p = sub.add_parser(name, help=help_text, description=help_text, epilog=f"Example:\n  {mod.EXAMPLE}",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    mod.add_arguments(p)
    p.set_defaults(func=mod.run)


NEGATIVE_VALUE = re.compile(r"-(\d|\.\d|inf\b|nan\b|infinity\b)", re.IGNORECASE)
"""A value that begins with a minus sign but is a number or a list of numbers (``-12.5,160,-480``,
``-0.5``, ``-inf``), which argparse would take for an option."""


def _value_options(parser: argparse.ArgumentParser) -> set[str]:
    """The option strings, in ``parser`` and its subcommands, that take exactly one value."""
    found = set()
    for action in parser._actions:  # argparse offers no public walk over its actions
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                found |= _value_options(sub)
        elif action.option_strings and action.nargs is None:
            found.update(o for o in action.option_strings if o.startswith("--"))
    return found


def join_negative_values(parser: argparse.ArgumentParser, argv: list[str]) -> list[str]:
    """``argv`` with each ``--option -12.5,160,-480`` written ``--option=-12.5,160,-480`` (the
    form argparse reads), for the options of ``parser`` that take a value."""
    options, out, i = _value_options(parser), [], 0
    while i < len(argv):
        if argv[i] in options and i + 1 < len(argv) and NEGATIVE_VALUE.match(argv[i + 1]):
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The ``espin`` parser, with the options of the subcommand chosen in ``argv`` loaded."""
    parser = argparse.ArgumentParser(
        prog="espin",
        description="Plan, check and execute electrospinning with a two-section continuum robot.",
        epilog="Example: espin plan            # plan on the default phantom, write results/plan/\n"
        "         espin robot info --json\n"
        "Units: mm and degrees at the command line (option names say which).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"espin {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    path = _chosen(argv)
    for name, entry in SUBCOMMANDS.items():
        if not isinstance(entry[1], dict):
            _add_leaf(sub, name, entry[0], entry[1], load=path[:1] == [name])
            continue
        group_help, leaves = entry
        g = sub.add_parser(name, help=group_help, description=group_help)
        gsub = g.add_subparsers(dest=f"{name}_command", metavar=f"{name.upper()}_COMMAND", required=True)
        for leaf, (module, help_text) in leaves.items():
            _add_leaf(gsub, leaf, module, help_text, load=path[:2] == [name, leaf])
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = " ".join(_chosen(argv)[:1]) or "espin"
    try:
        interrupt.install()
        interrupt.check()
        parser = build_parser(argv)  # imports the chosen subcommand: a stop may come here too
        args = parser.parse_args(join_negative_values(parser, argv))
        if not getattr(args, "func", None):
            parser.print_help()
            return 0
        return _run(args)
    except KeyboardInterrupt:
        return _stopped(command, None)


def _run(args) -> int:
    """The chosen subcommand, its user errors as one line and their exit code."""
    try:
        code = int(args.func(args) or 0)
        interrupt.check()  # a stop that a library swallowed: the command did not finish as asked
        return code
    except BrokenPipeError:  # the reader went away (e.g. `espin phantom info ... | head`): stop quietly
        sys.stdout = open(os.devnull, "w")  # so the interpreter's own flush at exit has nowhere to fail
        return 0
    except Interrupted as e:
        return _stopped(args.command, e)
    except EspinError as e:
        if getattr(args, "json", False):
            print(json.dumps({"error": {"reason": e.reason, "message": str(e), **_jsonable(e.details)}}))
        print(f"espin {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code


def _stopped(command: str, e: Interrupted | None) -> int:
    """One line for a Ctrl-C or SIGTERM (with what was kept, when the command said), its exit code."""
    text = str(e) if e is not None else "interrupted"
    if interrupt.requested() == signal.SIGTERM and text.startswith("interrupted"):
        text = "terminated" + text[len("interrupted"):]
    try:
        print(f"espin {command}: {text}", file=sys.stderr, flush=True)
    except (OSError, ValueError):  # stderr gone with the terminal
        pass
    return interrupt.exit_code()


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in d.items():
        try:
            out[k] = json.loads(json.dumps(plain(v)))
        except (TypeError, ValueError):
            out[k] = str(v)
    return out
