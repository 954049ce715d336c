"""Ctrl-C (SIGINT) and SIGTERM: one stop for the whole process, honoured at any moment.

:func:`install` (the first thing ``espin`` does) makes both signals raise KeyboardInterrupt in
Python code, so every command unwinds through its ``with`` blocks (staging folders are removed,
files are written whole or not at all) and the CLI prints one line and exits 130 or 143.

Inside a CasADi call a Python exception would be caught and printed by CasADi and the solve would
go on, so there the handler only records the signal: the solver's iteration callback
(:mod:`planner.problems.solver`) sees :func:`requested` and stops the solver at its next
iteration, and the signal is sent again every :data:`RETRY_S` until it lands in espin's own code.
:func:`check` raises at the seams where a stop must not be missed (after a solve, before an
output folder is swapped in).
"""

from __future__ import annotations

import os
import signal
import threading
import time

SIGNALS = (signal.SIGINT, signal.SIGTERM)
"""The signals that stop espin."""
RETRY_S = 0.05
"""How often a signal that arrived inside CasADi is sent again, s."""

_received: int | None = None
_retrying = threading.Event()
_deferred = False


def requested() -> int | None:
    """The stopping signal received (SIGINT or SIGTERM), or None."""
    return _received


def exit_code() -> int:
    """The shell's code for the signal received: 128 + its number (130 SIGINT, 143 SIGTERM)."""
    return 128 + int(_received or signal.SIGINT)


def check() -> None:
    """Raise KeyboardInterrupt when a stop was requested."""
    if _received is not None:
        raise KeyboardInterrupt


def reset() -> None:
    """Forget a received signal (for a process, such as a test run, that goes on after a stop)."""
    global _received
    _received = None


def _inside_casadi(frame) -> bool:
    while frame is not None:
        if "casadi" in os.path.basename(os.path.dirname(frame.f_code.co_filename)):
            return True
        frame = frame.f_back
    return False


def _resend(signum: int) -> None:
    """Send ``signum`` to this process again until the handler raises it (outside CasADi)."""
    while _retrying.is_set():
        time.sleep(RETRY_S)
        if _retrying.is_set():
            os.kill(os.getpid(), signum)


def _handler(signum, frame) -> None:
    global _received
    _received = _received or signum
    if _deferred or _inside_casadi(frame):
        if not _deferred and not _retrying.is_set():
            _retrying.set()
            threading.Thread(target=_resend, args=(signum,), daemon=True, name="espin-stop").start()
        return
    _retrying.clear()
    raise KeyboardInterrupt


def install(defer: bool = False) -> None:
    """Make SIGINT and SIGTERM stop this process as KeyboardInterrupt (main thread only);
    ``defer``: only record them until ``install()`` is called again (while imports run, where a
    KeyboardInterrupt would be a traceback)."""
    global _deferred
    if threading.current_thread() is not threading.main_thread():
        return
    _deferred = defer
    for sig in SIGNALS:
        signal.signal(sig, _handler)


class deferred:
    """``with deferred():`` a signal is recorded but raised only when the block ends (for the
    renames of an output-folder swap, which must not be cut in two)."""

    def __enter__(self):
        global _deferred
        _deferred = True
        return self

    def __exit__(self, *exc):
        global _deferred
        _deferred = False
        return False
