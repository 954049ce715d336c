"""The run log of ``espin execute``: JSON lines, one object per line, flushed per line so the file
is intact after any abort. Records: ``start``, ``connect`` (one per servo), ``prompt``, ``cycle``
(one per bus cycle), then ``abort`` if the run stopped early, and ``summary`` last.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from pathlib import Path


class RunLog:
    """JSON-lines log at ``path`` (None: records are dropped), one object per line, flushed per
    line (intact after any abort)."""

    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path is not None else None
        self._f = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "w", encoding="utf-8")

    def write(self, record: dict) -> None:
        if self._f is None:
            return
        self._f.write(json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            try:
                os.fsync(self._f.fileno())
            except OSError:
                pass
            self._f.close()
            self._f = None


def default_log_path(plan_path: str | Path | None) -> Path:
    """``results/execute/<plan stem>-<UTC time>.jsonl`` (relative to the working directory)."""
    stem = Path(plan_path).stem if plan_path else "plan"
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return Path("results") / "execute" / f"{stem}-{stamp}.jsonl"


def read_log(path: str | Path) -> list[dict]:
    """All records of a log (raises ValueError on a damaged line)."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
