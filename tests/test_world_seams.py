"""The world's seams: the one reader registry (the docs table lists exactly its formats) and the
airway-tree cache key, derived from the source of the modules that build a tree and from the
settings' fields."""

from __future__ import annotations

import ast
import dataclasses
import re
import subprocess
import sys
from pathlib import Path

from planner.world.airway.airway import tree_cache_key
from planner.world.airway.tree import TreeSettings
from planner.world.airway.version import TREE_MODULES, module_files, source_hash
from planner.world.mesh.readers import (
    READERS,
    is_mesh_file,
    mesh_format,
    reader_for,
    supported_suffixes,
)
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom

ROOT = Path(__file__).resolve().parent.parent


def _docs_format_rows() -> dict[str, set[str]]:
    """reader name -> suffixes, from the format table of docs/phantoms.md."""
    rows = {}
    for line in (ROOT / "docs" / "phantoms.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.strip().startswith("|") and len(cells) == 3 and cells[0].startswith("`."):
            rows[cells[1]] = set(re.findall(r"`(\.[a-z.]+)`", cells[0]))
    return rows


def test_the_docs_format_table_lists_exactly_the_registry():
    assert _docs_format_rows() == {r.name: set(r.suffixes) for r in READERS}


def test_every_suffix_has_one_reader():
    suffixes = [s for r in READERS for s in r.suffixes]
    assert len(suffixes) == len(set(suffixes)) and sorted(suffixes) == list(supported_suffixes())
    assert reader_for("a.SEG.NRRD").name == "label map" and mesh_format("a.nii.gz") == ".nii.gz"
    assert reader_for("a.vtp").name == "VTK" and is_mesh_file("a.glb") and not is_mesh_file("a.json")


def _world_imports(module: str) -> set[str]:
    """The planner.world modules ``module`` imports at its top level (dotted)."""
    tree = ast.parse(module_files([module])[0].read_text())
    out = set()
    for node in tree.body:
        if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("planner.world."):
            out.add(node.module)
    return out


def test_the_tree_key_covers_every_module_that_builds_a_tree():
    seen, todo = set(), ["planner.world.airway.airway"]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += sorted(_world_imports(m))
    assert seen - {"planner.world.airway.version"} == set(TREE_MODULES)


def test_a_changed_rule_changes_the_tree_key(tmp_path):
    a, b = tmp_path / "a.py", tmp_path / "b.py"
    a.write_text("CHILD_NAMES = {'RMB': ('RUL', 'BI')}\n")
    b.write_text("X = 1\n")
    before = source_hash([a, b])
    a.write_text("CHILD_NAMES = {'RMB': ('BI', 'RUL')}\n")
    assert source_hash([a, b]) != before


def test_the_vtk_and_label_map_readers_load_only_when_such_a_file_is_read():
    code = ("import sys, planner.world.phantom, planner.cli.batch; "
            "print(sorted(m for m in ('vtk', 'vtkmodules', 'nibabel', 'nrrd', "
            "'planner.world.mesh.vtk_io', 'planner.world.mesh.label_map') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


def test_the_tree_cache_key_follows_the_settings_fields_not_their_repr():
    """The key takes the settings as ``settings_fields`` (names and values): the same settings give
    the same key, any changed field another, and a repr that changes alone (a renamed class, a
    reordered display) cannot bring back a tree built with other settings."""
    ph = load_phantom(DEFAULT_PHANTOM)
    base = tree_cache_key(ph, TreeSettings())
    assert tree_cache_key(ph, TreeSettings()) == base
    for change in ({"pitch_mm": 0.6}, {"spur_mm": 2.0}, {"smooth_window": 9}, {"target_voxels": 8_000_000},
                   {"max_voxels": 60_000_000}):
        assert tree_cache_key(ph, dataclasses.replace(TreeSettings(), **change)) != base, change
    assert tree_cache_key(ph, TreeSettings(), frame=("RAS", "sidecar")) != base

    @dataclasses.dataclass(frozen=True)
    class Renamed(TreeSettings):  # another repr, the same fields and values
        pass
    assert repr(Renamed()) != repr(TreeSettings()) and tree_cache_key(ph, Renamed()) == base
