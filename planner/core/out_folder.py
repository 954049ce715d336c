"""An output folder written whole: a run writes into a staging folder beside it and only a
finished run takes its place. A folder never mixes two runs (no figure of an earlier plan beside
a new plan.json), and a run that fails or is interrupted leaves the previous folder as it was.

The swap is two renames in the same parent folder (the old folder aside, the new one in, then the
old one deleted): readers see the old folder or the new one; a crash between the two renames
leaves the old one as ``.NAME.old-*`` beside the staging folder, nothing half-written.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path

from planner.core.atomic import current_umask
from planner.core.errors import ConfigError


class OutputFolder:
    """``with OutputFolder(path, owned, option) as staging:`` write into ``staging``; on a clean
    exit it replaces ``path``. ``owned``: the file names a run writes; an existing ``path`` holding
    anything else is refused at construction (before any work), so a folder that is not a run's
    (``--out .``, ``--out ~/data``) is never replaced. ``option`` names the option in messages."""

    def __init__(self, path: str | Path, owned: Iterable[str], option: str = "--out"):
        self.path = Path(path)
        self.owned = frozenset(owned)
        self.option = option
        self._staging: Path | None = None
        self._check()

    def _check(self) -> None:
        p = self.path
        if p.exists() and not p.is_dir():
            raise ConfigError(f"{self.option} {p} is a file; give a folder (it is written whole, one run's files)")
        if p.is_dir():
            foreign = sorted(e.name for e in p.iterdir() if e.name not in self.owned)
            if foreign:
                shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
                raise ConfigError(f"{self.option} {p} holds files espin did not write ({shown}); each run replaces "
                                  "the whole folder, so give a new or empty folder, or one an earlier run wrote")

    def __enter__(self) -> Path:
        parent = self.path.absolute().parent
        parent.mkdir(parents=True, exist_ok=True)
        self._staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.new-", dir=parent))
        os.chmod(self._staging, 0o777 & ~current_umask())  # mkdtemp makes it 0700; a folder as mkdir would
        return self._staging

    def __exit__(self, exc_type, exc, tb) -> bool:
        staging, self._staging = self._staging, None
        if exc_type is not None:
            shutil.rmtree(staging, ignore_errors=True)
            return False
        target = self.path.absolute()
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            os.rename(target, old / target.name)
            os.rename(staging, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(staging, target)
        return False

