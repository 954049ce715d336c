"""One bus cycle of a run, and what the run keeps from cycle to cycle.

A cycle: check the goals one last time (:func:`hw.run.setpoints.check_goal`), send them to every axis
in one SYNC_WRITE and read every axis back in one BULK_READ/SYNC_READ (:mod:`hw.rig.axes`), both
packets in one write (one USB transfer to the OpenCM, whose full-speed frames are 1 ms), let the
:class:`hw.run.monitor.FaultMonitor` mark the faults, write one JSON line to the log, and stop the run
(StopRun) if the faults say so.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from hw.bus import servo_facts
from hw.bus.bus import Bus
from hw.rig.axes import Axis
from hw.rig.rig import Rig
from hw.run.monitor import FaultMonitor, ReadBack
from hw.run.runlog import RunLog
from hw.run.setpoints import check_goal


@dataclass(frozen=True)
class CycleGoals:
    """What one cycle sends and logs."""

    phase: str
    """What is running (the log line's ``phase``)."""
    k: int
    """The cycle's number within its phase."""
    goal: list
    """The goal per axis at this time, ticks."""
    sent: list
    """What is sent per axis (the goal with backlash compensation), ticks."""
    plan_t_s: float | None = None
    """Plan time of the goal, s into the phase (None: not streaming)."""
    late_ms: float | None = None
    """How late the cycle started after its deadline, ms (None: not streaming)."""


@dataclass
class RunState:
    """Timing and positions of one run (the fault counts are the FaultMonitor's)."""

    t0: float = 0.0
    """time.monotonic() at the start of the run, s."""
    cycles: int = 0
    stream_cycles: int = 0
    late: int = 0
    """Streaming cycles that started more than half a period after their deadline."""
    missed_deadlines: int = 0
    """Deadlines that passed with no cycle at all (the next cycle sent the goal of its own time)."""
    late_ms: list = field(default_factory=list)
    last_ok_t: float | None = None
    first_fault_t: float | None = None
    present: list | None = None
    """Last fresh present position per axis, ticks."""
    last_sent: list | None = None
    """Last goals sent per axis, ticks."""
    max_lead_mm: float = 0.0
    """Largest lead of the bends' plan depth over the measured depth (stage runs), mm."""
    phase: str = ""
    """What is running (for the progress line and the abort record)."""
    tube_moved: bool = False
    """An insertion or retraction has started: the tube may be inside."""


class Cycler:
    """The bus cycles of one run over ``axes`` (the sections, then the stage if it is driven)."""

    def __init__(self, bus: Bus, rig: Rig, axes: list[Axis], log: RunLog, st: RunState):
        self.bus, self.rig, self.axes, self.log, self.st = bus, rig, axes, log, st
        self.monitor = FaultMonitor(rig, axes)
        self.goal_field = bus.table["goal_position"]
        self.has_stage = any(a.is_stage for a in axes)

    def now(self) -> float:
        """Seconds since the run's start."""
        return time.monotonic() - self.st.t0

    def goals_packet(self, sent) -> bytes:
        """Check ``sent`` (ticks per axis) one last time; the SYNC_WRITE that sends it to every axis."""
        n = len(self.rig.servos)  # the sections' axes come first, the stage's after them
        check_goal(sent[:n], self.rig, sent[n] if self.has_stage else None)
        self.st.last_sent = [int(v) for v in sent]
        return self.bus.sync_write_packet(self.goal_field.address, self.goal_field.size,
                                          {a.id: int(v) for a, v in zip(self.axes, sent, strict=True)})

    def cycle(self, g: CycleGoals, tracking_ref=None, write: bool = True, extra: dict | None = None) -> ReadBack:
        """Send ``g.sent`` (if ``write``), read back, classify (tracking against ``tracking_ref`` =
        (ticks, allowance) per axis when given), log one line (with ``extra`` fields), then stop
        the run if the faults say so. Returns the read-back."""
        st = self.st
        # the goals and the read-back in one write: one USB transfer to the OpenCM per cycle
        rb = self.monitor.read_back(self.bus, self.goals_packet(g.sent) if write else b"")
        now = self.now()
        if rb.fresh:
            st.present = rb.present
        self.monitor.classify(rb, tracking_ref)
        self.log.write(cycle_record(g, now, rb, extra))
        st.cycles += 1
        if rb.faults and st.first_fault_t is None:
            st.first_fault_t = now
        self.monitor.decide(rb, st.last_sent)
        if not rb.faults and not rb.stale:
            st.last_ok_t = now
            st.first_fault_t = None  # a fault streak ended; the next one starts afresh
        return rb

    # ---- servo-side speed caps ------------------------------------------------------------------
    def set_speeds(self, motor_rad_s) -> None:
        """Each axis's speed register for a motor speed (rad/s), in one broadcast."""
        f = self.bus.table["speed"]
        self.bus.sync_write(f.address, f.size, {a.id: servo_facts.speed_units(self.bus.protocol, v)
                                                for a, v in zip(self.axes, motor_rad_s, strict=True)})

    def caps_ticks_s(self, motor_rad_s) -> np.ndarray:
        """(axes,) ticks/s at the speed registers :meth:`set_speeds` writes (rounded to register
        units, as the servo sees them)."""
        p = self.bus.protocol
        return np.array([servo_facts.speed_ticks_per_s(p, servo_facts.speed_units(p, v)) for v in motor_rad_s])


def cycle_record(g: CycleGoals, now: float, rb: ReadBack, extra: dict | None) -> dict:
    """The log line of one cycle at ``now`` (s since the run's start)."""
    rec = {"event": "cycle", "phase": g.phase, "k": g.k, "t_s": round(now, 6),
           "plan_t_s": None if g.plan_t_s is None else round(float(g.plan_t_s), 6),
           "late_ms": None if g.late_ms is None else round(g.late_ms, 3),
           "goal": [int(v) for v in g.goal], "sent": [int(v) for v in g.sent], "present": rb.present,
           "err_ticks": rb.err_ticks, "faults": rb.faults, **({"stale_suspect": True} if rb.stale else {})}
    if rb.loads is not None and any(x is not None for x in rb.loads):
        rec["load_pct"] = [None if x is None else round(x, 1) for x in rb.loads]
    rec.update(extra or {})
    return rec
