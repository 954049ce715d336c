"""The method part of the airway-tree cache key: a hash of the source of every module that builds
a tree, so a changed rule (a name table, a radius estimate, the skeleton) invalidates cached
trees by itself. A test holds ``TREE_MODULES`` to what ``airway.airway`` imports."""

from __future__ import annotations

import hashlib
from importlib.util import find_spec
from pathlib import Path

TREE_MODULES = tuple(f"planner.world.airway.{m}" for m in (
    "airway", "branches", "junctions", "lobar_names", "name_tables", "naming", "sections", "tree")) + tuple(
    f"planner.world.geometry.{m}" for m in ("caps", "closest", "disk_query", "polyline", "skeleton", "topology", "voxels", "wall"))
"""Every project module the tree is built by (dotted)."""


def source_hash(paths) -> str:
    """sha256 hex of the bytes of the files ``paths``, each with its name, in the order given."""
    h = hashlib.sha256()
    for p in map(Path, paths):
        h.update(p.name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()


def module_files(modules) -> list[Path]:
    """The source file of each dotted module name (without importing it)."""
    return [Path(find_spec(m).origin) for m in modules]


AIRWAY_VERSION = source_hash(module_files(TREE_MODULES))
"""Part of the tree cache key: changes whenever the source of a module in ``TREE_MODULES`` does."""
