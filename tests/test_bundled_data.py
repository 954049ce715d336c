"""The repository stands alone under its licences: the top-level LICENSE is the licence
pyproject.toml declares, and every real data file bundled in tests/data has a README (naming it,
saying where it comes from) and a LICENSE beside it."""

from __future__ import annotations

import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # the tomli backport (a dependency on 3.10)
    import tomli as tomllib

REPO = Path(__file__).resolve().parent.parent
DATA = REPO / "tests" / "data"
NOTES = {"README.md", "LICENSE"}
"""The provenance and licence files (not data)."""


def _data_files() -> list[Path]:
    return sorted(p for p in DATA.rglob("*") if p.is_file() and p.name not in NOTES)


def test_licence_file_agrees_with_pyproject():
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["license"]["text"]
    text = (REPO / "LICENSE").read_text()
    assert declared == "MIT" and text.startswith("MIT License") and "the espin developers" in text


def test_every_bundled_data_file_has_its_provenance_and_licence_beside_it():
    files = _data_files()
    assert files, "no bundled test data found"
    for f in files:
        assert f.parent != DATA, f"{f.name}: data files go in a folder of their own with README and LICENSE"
        readme, licence = f.parent / "README.md", f.parent / "LICENSE"
        assert readme.is_file() and licence.is_file(), f"{f.relative_to(REPO)}: README.md and LICENSE beside it"
        assert f.name in readme.read_text(), f"{f.relative_to(REPO)}: its README does not name it"
        assert "creativecommons.org/licenses/" in licence.read_text(), f"{licence.relative_to(REPO)}: which licence?"
