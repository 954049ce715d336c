"""The ``espin`` process: :func:`planner.cli.main`, then an exit that skips the interpreter's
teardown.

Freeing every module and every CasADi expression graph at exit takes about 0.3 s after a plan, a
fifth of a warm ``espin plan``, and does nothing a process needs: the outputs are already written
whole (atomic writes) and the operating system reclaims the memory. So the process flushes its
streams, runs the ``atexit`` handlers (multiprocessing's clean-up, logging's flush) and ends with
``os._exit``. While a thread that is not a daemon still runs, the ordinary exit waits for it.
``main()`` itself returns normally: tests and other callers in the same process go on.
"""

from __future__ import annotations

import atexit
import os
import sys
import threading

from planner.cli import main


def console() -> None:
    """Run the ``espin`` command given in ``sys.argv`` and end the process with its exit code."""
    code = main()
    end_process(code)


def end_process(code: int) -> None:
    """Exit with ``code``: at once, after flushing and the atexit handlers, when no other
    non-daemon thread runs; through ``sys.exit`` otherwise."""
    others = [t for t in threading.enumerate() if t is not threading.main_thread() and not t.daemon and t.is_alive()]
    if others:
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # the reader went away or the stream is closed: nothing to keep
            pass
    atexit._run_exitfuncs()  # noqa: SLF001 - the handlers sys.exit would have run
    os._exit(code)
