"""``espin emulator``: MX-28 servos on a pseudo-terminal (prints its /dev/pts path), until Ctrl-C;
``espin execute --port /dev/pts/N`` then runs against it with no hardware."""

from __future__ import annotations

from hw.emulator import add_emulator_arguments, run_emulator_cli

EXAMPLE = ("espin emulator --protocol 1        # then: espin execute plan.json --port /dev/pts/N\n"
           "  espin emulator --fault mute:2@5   # servo 2 falls silent after 5 s")


def add_arguments(p) -> None:
    add_emulator_arguments(p)


def run(args) -> int:
    return run_emulator_cli(args)
