"""The one disk cache: derived data (repaired meshes, airway trees, SDF grids) keyed by a hash
of everything it was made from, so an entry never goes stale; it is only ever missing.

Folder: ``$ESPIN_CACHE_DIR``, else ``$XDG_CACHE_HOME/espin``, else ``~/.cache/espin``. Entries are
written atomically; a damaged or unreadable entry reads as missing, and a cache that cannot be
written (read-only home, full disk) only costs time.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from planner.core.atomic import atomic_write_bytes, read_json_or_none


def cache_dir() -> Path:
    """The cache folder (created on use)."""
    env = os.environ.get("ESPIN_CACHE_DIR")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "espin"
    base.mkdir(parents=True, exist_ok=True)
    return base


@contextmanager
def using_cache_dir(folder: str | Path) -> Iterator[Path]:
    """Within the block, the cache is ``folder`` (``$ESPIN_CACHE_DIR`` set, then restored or
    removed as it was): for tests and benchmarks that must measure or isolate cold caches."""
    old = os.environ.get("ESPIN_CACHE_DIR")
    os.environ["ESPIN_CACHE_DIR"] = str(folder)
    try:
        yield Path(folder)
    finally:
        if old is None:
            os.environ.pop("ESPIN_CACHE_DIR", None)
        else:
            os.environ["ESPIN_CACHE_DIR"] = old


def cache_path(kind: str, key: str, suffix: str) -> Path:
    """Where the entry of ``kind`` ('mesh', 'tree', 'sdf', ...) for hex ``key`` lives."""
    return cache_dir() / f"{kind}-{key[:32]}{suffix}"


def load_npz(path: Path) -> dict | None:
    """The arrays of an .npz entry, or None when it is missing or unreadable (never pickles)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, KeyError, EOFError):
        return None


def store_npz(path: Path, **arrays) -> None:
    """Write an .npz entry atomically; a cache that cannot be written is skipped."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    try:
        atomic_write_bytes(path, buf.getvalue())
    except OSError:
        pass


def load_json(path: Path):
    """The parsed JSON entry, or None when it is missing or unreadable."""
    return read_json_or_none(path)


def store_json(path: Path, obj) -> None:
    """Write a JSON entry atomically (compact); a cache that cannot be written is skipped."""
    try:
        atomic_write_bytes(path, json.dumps(obj, separators=(",", ":"), allow_nan=False).encode("utf-8"))
    except OSError:
        pass
