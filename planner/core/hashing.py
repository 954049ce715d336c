"""sha256 of the things espin identifies by content: files, text, JSON-able settings, arrays.

Every cache key, input key and the robot's identity go through these; a settings dataclass enters
a key as :func:`settings_fields`, so two callers never hash the same settings two ways.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np


def sha256_bytes(data: bytes) -> str:
    """Hex sha256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def sha256_text(text: str) -> str:
    """Hex sha256 of ``text`` encoded as UTF-8."""
    return sha256_bytes(text.encode("utf-8"))


def canonical_json(obj) -> str:
    """The one canonical JSON form of ``obj``: sorted keys, no spaces (what identity hashes use)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def sha256_json(obj) -> str:
    """Hex sha256 of :func:`canonical_json` of ``obj`` (settings, parameters, key parts)."""
    return sha256_text(canonical_json(obj))


def settings_fields(settings, omit_if_default: tuple[str, ...] = ()) -> dict:
    """The one form in which a settings dataclass enters a key: ``dataclasses.asdict`` (nested
    settings as dicts), with the fields named in ``omit_if_default`` left out while they hold their
    default, so that a field added with a neutral default keeps the keys of settings that leave it
    alone (finished work stays resumable, cached data stays found)."""
    fields = dataclasses.asdict(settings)
    for f in dataclasses.fields(settings):
        if f.name in omit_if_default and fields[f.name] == f.default:
            del fields[f.name]
    return fields


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def sha256_arrays(*arrays, decimals: int | None = None) -> str:
    """Hex sha256 of arrays (None allowed) as contiguous float64/int64 bytes, separated so that
    (a, b) and (ab,) differ; ``decimals`` rounds floats first (keys that must not see 1e-12 noise)."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(b"|")
        if a is None:
            continue
        arr = np.asarray(a)
        if arr.dtype.kind == "f" and decimals is not None:
            arr = np.round(arr, decimals)
        h.update(np.ascontiguousarray(arr).tobytes())
    return h.hexdigest()
