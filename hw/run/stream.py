"""Moving the axes: slowly to a phase's start pose, then streaming the phase on the clock.

**Streaming does not skip.** Cycle deadlines lie on a grid of ``1 / stream.rate_hz``; each cycle
sends the goal of the *current* time, interpolated between the checked setpoints around it
(:meth:`hw.run.setpoints.Setpoints.at`), so a late cycle costs latency, never a setpoint. After a late
cycle the next deadline is the next grid time still ahead (no burst of replays), but never one past
the phase's last deadline (that one always gets its cycle, which sends the phase's end); deadlines
that passed without a cycle are counted, so cycles + missed deadlines is the phase's number of
deadlines however late the cycles ran.

**Bends follow the measured depth.** In an insertion or retraction with the stage, the stage is
commanded by the clock and the bends by :class:`hw.run.follow.DepthFollower` from the stage's last
read-back, so the bends never lead the tube. The phase ends when the clock has reached its end and
the bends have too (the tube arrived); a tube that does not arrive is a fault.
"""

from __future__ import annotations

import math
import time

import numpy as np

from hw.bus import servo_facts
from hw.errors import StopRun
from hw.run.cycle import CycleGoals, Cycler
from hw.run.follow import DepthFollower
from hw.run.monitor import TrackingReference
from hw.run.setpoints import Setpoints

SPIN_S = 0.0003
"""Busy-wait this long before each cycle's deadline instead of sleeping (wake-up latency)."""
APPROACH_POLL_S = 1.0 / 50
"""Period of the read-backs while moving slowly to a start pose, s."""
ARRIVAL_MARGIN_S = 2.0
"""How long, beyond what its speed needs, the tube may take to reach the end of a phase, s."""


def sleep_until(deadline: float) -> None:
    """Return at ``deadline`` (time.monotonic() s): sleep, then spin the last SPIN_S."""
    wait = deadline - time.monotonic()
    if wait > SPIN_S:
        time.sleep(wait - SPIN_S)
    while time.monotonic() < deadline:
        pass  # the last SPIN_S: a sleeping process wakes up late, a spinning one is there


def motor_rad_s(bend_rate_rad_s: float, tick_map) -> float:
    """Motor shaft speed that bends a section at ``bend_rate_rad_s`` through ``tick_map``, rad/s."""
    return bend_rate_rad_s * tick_map.ticks_per_rad * 2 * math.pi / servo_facts.SERVO.ticks_per_rev


class Mover:
    """The motions of one run: ``cycler`` for the bus, the rig's tick maps ``maps``, ``progress``
    (a :class:`hw.run.progress.Progress`) for the operator's terminal."""

    def __init__(self, cycler: Cycler, maps, progress):
        self.c, self.maps, self.progress = cycler, maps, progress
        self.rig = cycler.rig
        self.stage = self.rig.stage if cycler.has_stage else None

    def motor_speeds(self, bend_rate_rad_s: float, stage_mm_s: float) -> list[float]:
        """Motor speeds (rad/s) of every axis for a bend rate and a tube speed."""
        v = [motor_rad_s(bend_rate_rad_s, m) for m in self.maps]
        return v + ([self.stage.motor_rad_s(stage_mm_s)] if self.stage else [])

    # ---- slowly to a pose ---------------------------------------------------------------------
    def move_slowly(self, what: str, target) -> None:
        """Move every axis to ``target`` (ticks per axis) at the start speeds and wait until there."""
        rig, st = self.rig, self.c.st
        target = [int(v) for v in target]
        cur = st.present or target
        n = len(self.maps)  # the sections' axes, then the stage's
        bend_s = max(abs(t - c) / m.ticks_per_rad for t, c, m in zip(target[:n], cur[:n], self.maps, strict=True))
        budget = 2.0 * bend_s / rig.start_speed_rad_s + 1.0
        if self.stage:
            stage_mm_s = self.stage.max_speed_mm_s / 2
            budget = max(budget, 2.0 * abs(target[n] - cur[n]) * self.stage.mm_per_tick / stage_mm_s + 1.0)
        self.c.set_speeds(self.motor_speeds(rig.start_speed_rad_s, self.stage.max_speed_mm_s / 2 if self.stage else 0))
        t_end = time.monotonic() + budget
        k, write = 0, True
        while True:
            # during the approach the servo lags by design: watch faults and the time budget, not tracking
            rb = self.c.cycle(CycleGoals(f"approach_{what}", k, target, target), write=write)
            write, k = False, k + 1
            if rb.present is not None and all(abs(p - t) <= 1 for p, t in zip(rb.present, target, strict=False)):
                break
            if time.monotonic() > t_end:
                raise StopRun(f"did not reach the start pose {target} within {budget:.1f} s (present {rb.present}); "
                              "a tendon or the stage may be jammed", "approach")
            time.sleep(APPROACH_POLL_S)
        self.c.set_speeds(self.motor_speeds(rig.max_bend_rate_rad_s, self.stage.max_speed_mm_s if self.stage else 0))

    # ---- streaming ----------------------------------------------------------------------------
    def stream(self, sp: Setpoints, follow: bool, s0: float = 0.0) -> None:
        """Stream ``sp`` from plan time ``s0`` (s into the phase), one cycle per deadline; the
        bends follow the measured depth when ``follow`` (insertion, retraction with the stage)."""
        st, c = self.c.st, self.c
        period = 1.0 / self.rig.stream_rate_hz
        caps = c.caps_ticks_s(self.motor_speeds(self.rig.max_bend_rate_rad_s,
                                                self.stage.max_speed_mm_s if self.stage else 0))
        follower = DepthFollower(sp.t_s, sp.depth_mm, self.stage.mm_per_tick) if follow else None
        if follower is not None:
            follower.s = s0
            follower.k = sp.index_at(s0)[0]
        measured = float(sp.at(s0).depth_mm)
        t_start = time.monotonic() - s0
        ref = TrackingReference(np.asarray(self._sent(sp.at(s0), sp.at(s0))), caps, time.monotonic())
        allowance = (1,) * len(self.maps) + ((2,) if self.stage else ())
        n = int(math.floor(s0 / period))
        last = int(math.ceil(sp.duration_s / period - 1e-9))  # the deadline at (or just after) the phase's end
        arrive_by = None
        while True:
            deadline = t_start + n * period
            sleep_until(deadline)
            now = time.monotonic()
            s_clock = min(now - t_start, sp.duration_s)
            late = now - deadline
            clock_goal = sp.at(s_clock)
            s_bend = follower.advance(s_clock, measured) if follower else s_clock
            bend_goal = clock_goal if follower is None else sp.at(s_bend)
            goal, sent = self._goal(bend_goal, clock_goal), self._sent(bend_goal, clock_goal)
            extra = self._extra(sp, bend_goal, clock_goal, measured, follower)
            rb = c.cycle(CycleGoals(sp.kind, n, goal, sent, plan_t_s=s_clock, late_ms=late * 1e3),
                         tracking_ref=(ref.step(time.monotonic(), np.asarray(sent)), allowance), extra=extra)
            self._count(late, period)
            if self.stage and rb.fresh:
                measured = sp.home_depth_mm + float(self.stage.pushed_mm(rb.present[len(self.maps)]))
            if follower is not None:
                st.max_lead_mm = max(st.max_lead_mm, follower.lead_mm(measured))
            self.progress.update(st, sp, s_bend, rb)
            if s_clock >= sp.duration_s and (follower is None or follower.done):
                st.missed_deadlines += max(0, last - n)  # a late last cycle stood in for the deadlines to the end
                return
            if s_clock >= sp.duration_s:
                arrive_by = arrive_by or now + self._arrival_s(sp, measured)
                if now > arrive_by:
                    raise StopRun(f"the tube did not reach {sp.depth_mm[-1] - sp.home_depth_mm:.1f} mm (the end of the "
                                  f"{sp.kind}) in time: it is at {measured - sp.home_depth_mm:.1f} mm; the stage is "
                                  "stalled, obstructed or slipping", "stage", self.stage.id)
            n_next = int(math.floor((time.monotonic() - t_start) / period)) + 1
            if s_clock < sp.duration_s:  # the phase's last deadline is never skipped
                n_next = min(n_next, max(n + 1, last))
            st.missed_deadlines += max(0, n_next - n - 1)
            n = max(n + 1, n_next)

    def _goal(self, bend_goal, clock_goal) -> list[int]:
        return bend_goal.goal_ticks + ([clock_goal.stage_ticks] if self.stage else [])

    def _sent(self, bend_goal, clock_goal) -> list[int]:
        return bend_goal.sent_ticks + ([clock_goal.stage_ticks] if self.stage else [])

    def _extra(self, sp: Setpoints, bend_goal, clock_goal, measured: float, follower) -> dict:
        """The stage's fields of a cycle's log line: the tube's mark readings, mm."""
        if not self.stage:
            return {"depth_mm": round(float(clock_goal.depth_mm), 3)} if sp.kind != "sweep" else {}
        home = sp.home_depth_mm
        out = {"goal_mm": round(clock_goal.depth_mm - home, 3), "measured_mm": round(measured - home, 3)}
        if follower is not None:
            out["bends_at_mm"] = round(bend_goal.depth_mm - home, 3)
        return out

    def _count(self, late: float, period: float) -> None:
        st = self.c.st
        st.stream_cycles += 1
        st.late_ms.append(late * 1e3)
        if late > period / 2:
            st.late += 1

    def _arrival_s(self, sp: Setpoints, measured: float) -> float:
        left = abs(sp.depth_mm[-1] - measured)
        return left / self.stage.max_speed_mm_s + ARRIVAL_MARGIN_S
