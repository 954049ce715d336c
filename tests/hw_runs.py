"""Executor runs against the emulator for the hw tests, the rig they use, and the one excuse a
re-run may have.

No verdict here depends on how fast this machine is. The emulator shares the CPUs with the
executor (and, in CI, with other work), so every run against it uses :func:`emulator_rig`: the
shipped rig with the read-back timeout of a ``--port sim`` run (:data:`EMULATOR_TIMEOUT_S`),
which a loaded OS does not exceed; a real rig keeps its own. Faults
are injected on the run's progress (goals taken, the high voltage switched on), not after a time,
and a safe stop is judged by how many cycles it took (:func:`cycles_to_stop`), which a late cycle
does not change.

A run can still stop on read-back timeouts because the OS did not run the emulator for longer
than that. Such a run may be repeated once, and only when the emulator's own record
(:attr:`hw.emulator.emulator.Emulator.stalls`, also in the summary of a ``--port sim`` run) shows
a pause that overlaps a timed-out read-back. Every re-run is counted and reported as a
:class:`StallRetry` warning (pytest lists them in its warnings summary), so a timeout bug that
comes and goes cannot hide behind re-runs.
"""

from __future__ import annotations

import os
import signal
import threading
import time
import warnings

from hw.errors import ExecutionAborted
from hw.rig.rig import load_rig
from hw.run.executor import SIM_TIMEOUT_S
from hw.run.runlog import read_log

EMULATOR_TIMEOUT_S = SIM_TIMEOUT_S
"""Read-back timeout of every test run against an emulator, s: what a ``port='sim'`` run gets
(:data:`hw.run.executor.SIM_TIMEOUT_S`). The shipped rig's 10 ms is for servos that never pause;
a busy OS pauses an emulator for tens of ms. Three misses in a row still stop a run."""


def emulator_rig(**changes):
    """The shipped rig for a run against an emulator (:data:`EMULATOR_TIMEOUT_S`), with ``changes``."""
    return load_rig().with_changes(**{"timeout_s": EMULATOR_TIMEOUT_S, **changes})


def cycles_to_stop(recs: list[dict], t_inject: float) -> int:
    """Cycles whose read-back ended after the injection at ``t_inject`` (monotonic s), up to and
    including the one that stopped the run: how many the executor needed to see the fault."""
    abort = next(r for r in recs if r["event"] == "abort")
    return sum(1 for r in recs if r["event"] == "cycle" and abs_t(recs, r["t_s"]) > t_inject
               and r["t_s"] <= abort["detected_t_s"])

def last_goals_taken(emu, servo_id: int, n: int = 2) -> list[int]:
    """The last ``n`` goals servo ``servo_id`` took, in the order the bus delivered them (its own
    goal log): a count of transactions on the servo's side, which no late cycle reorders."""
    return [g for _, g in emu.servos[servo_id].goal_log[-n:]]


def stop_latency_ms(recs: list[dict]) -> float:
    """Milliseconds from the fault's detection to the bends' hold broadcast, on the executor's
    clock (the abort record): a measurement to report, never to judge (a loaded machine runs late)."""
    abort = next(r for r in recs if r["event"] == "abort")
    return (abort.get("bends_held_t_s", abort["stopped_t_s"]) - abort["detected_t_s"]) * 1e3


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


def hv_switched_on(emu) -> bool:
    """The espin board's high-voltage output has been switched on (a jet-on phase began)."""
    return any(on for _, on in emu.board.hv_log)


def bend_reached(rig, robot, section: int, theta_rad: float):
    """A ``when`` for :class:`InjectWhenStreaming`: the goal of ``section`` (1 or 2) has reached
    the bend ``theta_rad`` (from straight, through the rig's calibration): a point of the plan,
    however many cycles a loaded machine dropped on the way."""
    m = rig.tick_maps(robot)[section - 1]
    zero, target = int(m.to_ticks(0.0)), int(m.to_ticks(theta_rad))
    goals = None

    def reached(emu) -> bool:
        nonlocal goals
        goals = goals if goals is not None else emu.servos[rig.servos[section - 1].id].goal_log
        return bool(goals) and (goals[-1][1] - zero) * (1 if target >= zero else -1) >= abs(target - zero)
    return reached


def stage_pushed(rig, mm: float):
    """A ``when`` for :class:`InjectWhenStreaming`: the stage's goal has pushed the tube ``mm`` in."""
    target = int(rig.stage.ticks(mm))
    sign = 1 if target >= rig.stage.home_ticks else -1

    def reached(emu) -> bool:
        goals = emu.servos[rig.stage.id].goal_log
        return bool(goals) and (goals[-1][1] - target) * sign >= 0
    return reached


class InjectWhenStreaming:
    """An emulator hook that injects a fault once the run has got far enough: ``when(emu)`` holds
    (default: at once) and then servo ``watch_id`` has taken ``after_goals`` more goal positions
    (the stream is under way, whatever the machine's speed); records the injection time on the
    emulator's clock (``t_inject``, None if it never came).

    ``kind`` is an emulator fault, or 'push' (the section is displaced by 60 ticks and held there:
    somebody pulls the tendon) or 'interrupt' (SIGINT to this process, as Ctrl-C)."""

    def __init__(self, kind: str, sid: int | None = None, after_goals: int = 40, watch_id: int = 1, when=None, **kw):
        self.kind, self.sid, self.after_goals, self.watch_id, self.kw = kind, sid, after_goals, watch_id, kw
        self.when = when
        self.t_inject: float | None = None
        self.emu = None
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def __call__(self, emu) -> None:
        self.emu = emu
        self._thread = threading.Thread(target=self._wait_and_inject, daemon=True)
        self._thread.start()

    def _wait_for(self, ready) -> bool:
        """Poll ``ready()`` until it holds (True) or the run is over (False)."""
        while not self._done.is_set():
            if ready():  # reads of lists the emulator only appends to: no lock, the emulator is not held up
                return True
            time.sleep(0.0005)
        return False

    def _wait_and_inject(self) -> None:
        emu = self.emu
        goals = emu.servos[self.watch_id].goal_log
        if self.when is not None and not self._wait_for(lambda: self.when(emu)):
            return
        start = len(goals)
        if not self._wait_for(lambda: len(goals) - start >= self.after_goals):
            return
        with emu.lock:
            self.t_inject = emu.clock()
            if self.kind == "push":  # displaced and held there: a tracking error whatever the cycles' timing
                emu.servos[self.sid].position += 60
                emu.servos[self.sid].faults.stall = True
            elif self.kind != "interrupt":
                emu.inject(self.kind, self.sid, **self.kw)
        if self.kind == "interrupt":
            os.kill(os.getpid(), signal.SIGINT)

    def finish(self) -> None:
        """Call after the run: no injection may reach a later run."""
        self._done.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
