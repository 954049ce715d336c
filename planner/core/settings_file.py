"""Read a settings file (robot.toml, rig.toml) or its shipped default, with one-line errors."""

from __future__ import annotations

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
    if path is None:
        text = resources.files(package).joinpath("data").joinpath(default_name).read_text()
        source = shipped
    else:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"{default_name.split('.')[0]} file not found: {p}; pass an existing {default_name} (copy {shipped})")
        text = p.read_text()
        source = str(p)
    try:
        return tomllib.loads(text), source
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: not valid TOML ({e})") from None
