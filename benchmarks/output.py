"""Where benchmark figures go: the harness's --out folder (results/bench by default,
results/tmp/bench for --quick runs, so a quick run never overwrites the committed figures)."""

from __future__ import annotations

import os
from pathlib import Path

ENV = "ESPIN_BENCH_OUT"


def bench_out_dir() -> Path:
    """The folder the running benchmark writes its figures to."""
    return Path(os.environ.get(ENV, "results/bench"))
