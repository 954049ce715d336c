"""``python -m planner.cli``: the ``espin`` command."""

import sys

from planner.cli import main

sys.exit(main())
