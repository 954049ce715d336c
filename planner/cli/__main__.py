"""``python -m planner.cli``: the ``espin`` command."""

from planner.cli.console import console

console()
