"""Read a settings file (robot.toml, rig.toml) or its shipped default, with one-line errors."""

from __future__ import annotations

import difflib
import sys
from importlib import resources
from pathlib import Path

from planner.core.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def read_toml(path: str | Path | None, package: str, default_name: str) -> tuple[dict, str]:
    """Parse ``path``, or ``<package>/data/<default_name>`` when ``path`` is None.

    Returns (table, source) where source names the file for messages. ConfigError (one line) for a
    missing file or bad TOML, saying which default to copy.
    """
    shipped = f"{package}/data/{default_name}"
    default_text = resources.files(package).joinpath("data").joinpath(default_name).read_text()
    if path is None:
        return tomllib.loads(default_text), shipped
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{default_name.split('.')[0]} file not found: {p}; pass an existing {default_name} (copy {shipped})")
    source = str(p)
    try:
        table = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML ({e})") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{source}: cannot be read ({e})") from None
    known = _keys(tomllib.loads(default_text))
    for section, keys in EXTRA_KEYS.get(default_name, {}).items():
        known.setdefault(section, set()).update(keys)
    check_keys(table, known, source)
    return table, source


EXTRA_KEYS = {"robot.toml": {"actuation": {"servo"}}, "rig.toml": {"insertion": {"stage_id"}}}
"""Keys a settings file may hold beyond those of its shipped default, per file and section ("" the
top): optional ones the shipped file leaves out, and retired ones whose loader explains the move."""


def _keys(table: dict, section: str = "") -> dict[str, set[str]]:
    """{section: its keys} of a parsed TOML table; an array of tables is one section (the union)."""
    out: dict[str, set[str]] = {section: set(table)}
    for k, v in table.items():
        sub = f"{section}.{k}" if section else k
        for t in (v if isinstance(v, list) else [v]):
            if isinstance(t, dict):
                for name, keys in _keys(t, sub).items():
                    out.setdefault(name, set()).update(keys)
    return out


def check_keys(table: dict, known: dict[str, set[str]], name: str) -> None:
    """ConfigError naming the first key of ``table`` that ``known`` ({section: keys}) lacks, with
    the nearest known key of its section (a misspelt key is never silently ignored)."""
    for section, keys in _keys(table).items():
        allowed = known.get(section)
        if allowed is None:
            continue  # a section that is unknown itself is reported as a key of its parent
        for key in sorted(keys - allowed):
            where = f"[{section}]" if section else "the top level"
            near = difflib.get_close_matches(key, sorted(allowed), n=1, cutoff=0.6)
            hint = f"; did you mean {near[0]}?" if near else f"; known keys there: {', '.join(sorted(allowed))}"
            raise ConfigError(f"unknown key {key} in {where} of {name}{hint}")
