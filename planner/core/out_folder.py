"""An output folder written whole: a run writes into a staging folder beside it and only a
finished run takes its place. A folder never mixes two runs (no figure of an earlier plan beside
a new plan.json), and a run that fails or is interrupted leaves the previous folder as it was.

The swap is two renames in the same parent folder (the old folder aside, the new one in, then the
old one deleted): readers see the old folder or the new one; a crash between the two renames
leaves the old one as ``.NAME.old-*`` beside the staging folder, nothing half-written. A Ctrl-C or
SIGTERM before the swap discards the staging folder; during the swap it waits for the swap to end.

One run at a time writes a folder: a second run into the same folder is refused at once (the first
holds ``.NAME.lock`` beside it while it runs), so each run's success line names what it wrote.
"""

from __future__ import annotations

import errno
import fcntl
import os
import shutil
import tempfile
from collections.abc import Iterable
from pathlib import Path

from planner.core import interrupt
from planner.core.atomic import current_umask
from planner.core.errors import ConfigError

NAME_MAX = 255
"""Longest file name in bytes on the usual file systems (ext4, xfs, tmpfs, btrfs)."""
PATH_MAX = 4096
"""Longest path in bytes the Linux system calls accept."""
SPARE_BYTES = 24
"""Room a name needs for the staging and lock names made from it (``.NAME.new-XXXXXXXX``)."""


def check_writable(path: str | Path, option: str) -> None:
    """ConfigError (one line, naming ``option``) unless ``path`` (a file or folder to be made or
    replaced) can be written: its name and length fit, no parent is a file, and the nearest folder
    that exists takes a new entry (a probe made and removed at once: the only test that sees
    read-only mounts, /proc, /sys and immutable folders, also as root)."""
    p = Path(os.path.abspath(path))
    for part in p.parts[1:]:
        if len(os.fsencode(part)) > NAME_MAX - SPARE_BYTES:
            raise ConfigError(f"{option}: the name {part[:40]}... is {len(os.fsencode(part))} bytes long; "
                              f"names are at most {NAME_MAX - SPARE_BYTES} bytes here, give a shorter one")
    if len(os.fsencode(str(p))) > PATH_MAX - 2 * SPARE_BYTES:
        raise ConfigError(f"{option}: the path {str(p)[:40]}... is {len(os.fsencode(str(p)))} bytes long; "
                          f"give one under {PATH_MAX - 2 * SPARE_BYTES} bytes")
    folder = p.parent
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    if not folder.is_dir():
        raise ConfigError(f"{option} {path}: {folder} is a file, not a folder; give a path inside a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".espin-probe-", dir=folder))
    except OSError as e:
        raise ConfigError(f"{option} {path}: cannot write in {folder} ({e.strerror or e}); "
                          "give a folder you can write") from None


class _Lock:
    """An exclusive lock on ``path`` (a file made for it, removed on release), or ConfigError."""

    def __init__(self, path: Path, what: str):
        while True:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                os.close(fd)
                if e.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                raise ConfigError(f"another espin run is writing {what} (it holds {path}); wait for it to end "
                                  "or give another folder") from None
            try:  # the holder before us may have removed the file after we opened it: lock the new one
                same = os.stat(path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                self.path, self.fd = path, fd
                return
            os.close(fd)

    def release(self) -> None:
        if self.fd is not None:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            os.close(self.fd)
            self.fd = None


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
        self._lock: _Lock | None = None
        self._check()
        if self.path.absolute().parent.is_dir():
            self._lock = _Lock(self._lock_path(), f"{self.option} {self.path}")

    def _lock_path(self) -> Path:
        return self.path.absolute().parent / f".{self.path.name}.lock"

    def release(self) -> None:
        """Let another run write the folder (at the end of the ``with`` block, or when this
        object goes away unused)."""
        if self._lock is not None:
            self._lock.release()
            self._lock = None

    def __del__(self):
        self.release()

    def _check(self) -> None:
        p = self.path
        check_writable(p, self.option)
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
        if self._lock is None:
            self._lock = _Lock(self._lock_path(), f"{self.option} {self.path}")
        self._staging = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.new-", dir=parent))
        os.chmod(self._staging, 0o777 & ~current_umask())  # mkdtemp makes it 0700; a folder as mkdir would
        return self._staging

    def __exit__(self, exc_type, exc, tb) -> bool:
        staging, self._staging = self._staging, None
        try:
            if exc_type is None and interrupt.requested() is None:
                with interrupt.deferred():  # the two renames are never cut in two
                    self._swap(staging)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
            self.release()
        interrupt.check()  # a stop during the run: nothing was swapped in
        return False

    def _swap(self, staging: Path) -> None:
        target = self.path.absolute()
        if target.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=target.parent))
            os.rename(target, old / target.name)
            os.rename(staging, target)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(staging, target)

