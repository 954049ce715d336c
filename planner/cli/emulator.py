"""``espin emulator``: MX-28 servos (the two sections and the insertion stage) and the espin board on
a pseudo-terminal; prints its /dev/pts path (``--json``: the port and settings as one JSON object)
and serves until Ctrl-C or SIGTERM. ``espin execute --port /dev/pts/N`` then runs against it with
no hardware."""

from __future__ import annotations

from hw.emulator.emulator import add_emulator_arguments, run_emulator_cli

EXAMPLE = ("espin emulator --protocol 1        # then: espin execute plan.json --port /dev/pts/N\n"
           "  espin emulator --fault mute:2@5   # servo 2 falls silent after 5 s\n"
           "  espin emulator --fault stall:3@8  # the insertion stage stalls after 8 s\n"
           "  espin emulator --json             # {\"port\": \"/dev/pts/N\", \"protocol\": 1, \"ids\": [1, 2, 3], ...}")


def add_arguments(p) -> None:
    add_emulator_arguments(p)


def run(args) -> int:
    return run_emulator_cli(args)
