"""Executor runs against the emulator for the hw tests, and the one excuse a re-run may have.

A run on this shared machine can stop on read-back timeouts because the OS did not run the
emulator for tens of milliseconds; real servos never pause. Such a run may be repeated once, and
only when the emulator's own record (:attr:`hw.emulator.emulator.Emulator.stalls`, also in the summary of
a ``--port sim`` run) shows a pause that overlaps a timed-out read-back. Every re-run is counted
and reported as a :class:`StallRetry` warning (pytest lists them in its warnings summary), so a
timeout bug that comes and goes cannot hide behind re-runs.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import warnings

from hw.errors import ExecutionAborted
from hw.run.runlog import read_log

RETRIES: list[str] = []
"""Every re-run of this session, one line each (what stopped, and the stall that explains it)."""


class StallRetry(UserWarning):
    """A run was repeated because the emulator proved the machine stalled."""


def abs_t(recs: list[dict], t_s: float) -> float:
    """A log time (s since the run's start) on the monotonic clock the emulator uses."""
    return recs[0]["t0_monotonic_s"] + t_s


def _stalls(recs: list[dict], emu=None) -> list[tuple[float, float]]:
    """(monotonic start s, length s) of the emulator's stalls: from ``emu``, else from the log's summary."""
    if emu is not None:
        return list(emu.stalls)
    summary = recs[-1]
    return [(abs_t(recs, t), ms / 1e3) for t, ms in summary.get("emulator_stalls", [])]


def stall_explains_timeout(recs: list[dict], timeout_s: float, emu=None) -> str | None:
    """The stall that explains a stop on read-back timeouts (a line for the report), or None.

    Explained means: the run stopped with fault 'timeout', and an emulator stall of at least
    half the read-back timeout overlaps one of the timed-out read-backs of the last 0.3 s (or,
    for a stop while connecting, lies anywhere in the run)."""
    aborts = [r for r in recs if r["event"] == "abort"]
    if not aborts or aborts[0]["fault"] != "timeout":
        return None
    abort = aborts[0]
    t_end = abs_t(recs, abort["detected_t_s"])
    timed_out = [abs_t(recs, r["t_s"]) for r in recs if r["event"] == "cycle"
                 and any(f.get("fault") == "timeout" for f in r["faults"])]
    windows = [(t - timeout_s - 0.003, t) for t in timed_out if t >= t_end - 0.3]
    if not windows:  # stopped while connecting: no cycle to point at
        windows = [(abs_t(recs, 0.0), t_end)]
    for start, length in _stalls(recs, emu):
        if length >= timeout_s / 2 and any(start <= b and start + length >= a for a, b in windows):
            return f"emulator stalled {length * 1e3:.0f} ms, {t_end - start:.3f} s before the stop on timeouts"
    return None


def note_retry(what: str, why: str) -> None:
    RETRIES.append(f"{what}: {why}")
    warnings.warn(f"re-ran {what} after a proven stall ({why}); {len(RETRIES)} re-run(s) this session",
                  StallRetry, stacklevel=2)


def clean_run(run, log_path, timeout_s: float, what: str, reset=None):
    """``run()`` (which writes ``log_path``) for a run that should complete. Re-run once, after
    ``reset()``, only when it stopped on timeouts that an emulator stall explains; any other
    stop, or a second stop, fails the test."""
    try:
        return run()
    except ExecutionAborted as e:
        why = stall_explains_timeout(read_log(log_path), timeout_s)
        if why is None:
            raise AssertionError(f"{what} should have completed: {e}") from e
    note_retry(what, why)
    if reset is not None:
        reset()
    return run()


class InjectWhenStreaming:
    """An emulator hook that injects a fault once servo ``watch_id`` has taken ``after_goals``
    goal positions (the stream is under way, whatever the machine's speed), and records the
    injection time on the emulator's clock (``t_inject``, None if it never came).

    ``kind`` is an emulator fault, or 'push' (the section is displaced by 60 ticks: somebody
    pulls the tendon) or 'interrupt' (SIGINT to this process, as Ctrl-C)."""

    def __init__(self, kind: str, sid: int | None = None, after_goals: int = 40, watch_id: int = 1, **kw):
        self.kind, self.sid, self.after_goals, self.watch_id, self.kw = kind, sid, after_goals, watch_id, kw
        self.t_inject: float | None = None
        self.emu = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def __call__(self, emu) -> None:
        self.emu = emu
        self._thread = threading.Thread(target=self._wait_and_inject, daemon=True)
        self._thread.start()

    def _wait_and_inject(self) -> None:
        emu = self.emu
        while not self._done.is_set():
            if len(emu.servos[self.watch_id].goal_log) >= self.after_goals:
                break
            time.sleep(0.0005)
        else:
            return
        with emu.lock:
            self.t_inject = emu.clock()
            if self.kind == "push":
                emu.servos[self.sid].position += 60
            elif self.kind != "interrupt":
                emu.inject(self.kind, self.sid, **self.kw)
        if self.kind == "interrupt":
            os.kill(os.getpid(), signal.SIGINT)

    def finish(self) -> None:
        """Call after the run: no injection may reach a later run."""
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
