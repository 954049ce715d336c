"""Stream a certified plan to the servos, watch every cycle, and stop safely on any fault.

What happens, in order (``Executor.run``); each step's module says more:

1. **Refuse** a plan that is not certified, made for another robot than the one the rig was
   calibrated for, or breaking a limit of the one plan checker (:mod:`hw.setpoints`,
   :mod:`planner.model.limits`): PlanFileError, exit 4, before any port is opened.
2. **Setpoints** from the plan's bend angles and the *rig's* calibration on a grid at
   ``rig.stream_rate_hz``, with backlash compensation, and every one checked before anything
   moves and again just before it is sent: ticks within the rig's ``[min_ticks, max_ticks]``,
   bend limits, bend rate <= ``max_bend_rate`` (LimitError, never clamped; :mod:`hw.setpoints`).
3. **Connect** (:mod:`hw.connect`): ping each ID, check the model, refuse servos in a shutdown
   state, write the calibrated angle limits, the torque cap, the return delay; torque on.
4. **Move slowly** to the start pose of each segment (servo speed = ``start_speed``), watching it.
5. **Stream** at the setpoint time stamps on ``time.monotonic()``: per cycle one SYNC_WRITE, one
   read-back, and the decision of :mod:`hw.monitor` (servo error bits, read-backs without answer
   or corrupted, tracking error); count deadline misses (later than half a period). **Abort** on
   those, a vanished port, or Ctrl-C: stop streaming, hold the last present position (broadcast
   SYNC_WRITE, so a dead servo cannot block the stop), torque off if the rig says so, one-line
   reason, non-zero exit (7; 130 for Ctrl-C).
6. **Insertion** segments: the tube is pushed by hand, so the operator is prompted at every
   ``depth_step_mm`` and the bends for that depth are then set slowly; ``yes=True`` streams the
   insertion at its time stamps unattended.

Every cycle is one JSON line in the log (:mod:`hw.runlog`), followed by an ``abort`` record if
any and a ``summary`` record.
"""

from __future__ import annotations

import datetime as _dt
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hw import mx28
from hw.bus import Bus
from hw.connect import connect_servos, torque_on
from hw.emulator import Emulator
from hw.errors import ExecutionAborted, LimitError, PortVanished, StopRun
from hw.monitor import FaultMonitor, ReadBack, TrackingReference
from hw.rig import Rig
from hw.runlog import RunLog
from hw.setpoints import (
    SEGMENT_KINDS,
    Setpoints,
    apply_backlash,
    build_setpoints,
    check_goal,
    check_plan_for_rig,
    check_setpoints,
    depth_steps,
    summarize_setpoints,
)
from planner.core.errors import ConfigError, HardwareError
from planner.model.actuation import TickMap
from planner.model.robot import Robot
from planner.plan import Plan

SPIN_S = 0.0003
"""Busy-wait this long before each cycle's deadline instead of sleeping (wake-up latency)."""
APPROACH_POLL_S = 1.0 / 50
"""Period of the read-backs while moving slowly to a start pose, s."""


@dataclass
class _State:
    """Timing and positions of one run (the fault counts are the FaultMonitor's)."""

    t0: float = 0.0
    cycles: int = 0
    misses: int = 0
    skipped: int = 0
    late_ms: list = field(default_factory=list)
    last_ok_t: float | None = None
    first_fault_t: float | None = None
    present: list | None = None
    last_sent: list | None = None


def _motor_rad_s(bend_rate_rad_s: float, tick_map: TickMap) -> float:
    """Motor shaft speed that bends a section at ``bend_rate_rad_s`` through ``tick_map``, rad/s."""
    return bend_rate_rad_s * tick_map.ticks_per_rad * 2 * math.pi / mx28.TICKS_PER_REV


def _sleep_until(deadline: float) -> None:
    """Return at ``deadline`` (time.monotonic() s): sleep, then spin the last SPIN_S."""
    wait = deadline - time.monotonic()
    if wait > SPIN_S:
        time.sleep(wait - SPIN_S)
    while time.monotonic() < deadline:
        pass  # the last SPIN_S: a sleeping process wakes up late, a spinning one is there


class Executor:
    """Runs one plan on one rig. ``prompt(text) -> str`` asks the operator (default ``input``);
    ``yes`` skips the prompts; ``segments`` selects segment kinds; ``log_path`` None = no log."""

    def __init__(self, plan: Plan, rig: Rig, robot: Robot, *, segments=SEGMENT_KINDS, yes: bool = False,
                 log_path: str | Path | None = None, prompt=None, plan_path: str | None = None):
        bad = [s for s in segments if s not in SEGMENT_KINDS]
        if bad or not segments:
            raise ConfigError(f"--segments {','.join(segments)}: choose from insertion,sweep")
        self.plan, self.rig, self.robot = plan, rig, robot
        self.segments = tuple(segments)
        self.yes = yes
        self.log_path = log_path
        self.prompt = prompt
        self.plan_path = plan_path
        self.emulator: Emulator | None = None
        """The in-process emulator of a ``--port sim`` run (its stalls go into the summary)."""
        self._goal_field: mx28.Field | None = None
        """The goal position register; set once the servos are connected."""
        check_plan_for_rig(plan, rig, robot, self.segments)
        self.setpoints, self.warnings = build_setpoints(plan, rig, robot, self.segments)
        if rig.insertion_stage_id is not None:
            self.warnings.append(f"insertion stage servo {rig.insertion_stage_id} is named in {rig.source} but espin "
                                 "does not drive it yet: push the tube by hand at the prompts")
        # Check every setpoint before anything moves.
        apply_backlash(self.setpoints, rig)
        for sp in self.setpoints:
            check_setpoints(sp, rig, robot)

    # ---- summaries ------------------------------------------------------------------------
    def describe(self) -> dict:
        """What would be sent (the ``--dry-run`` result)."""
        segs = [summarize_setpoints(sp, self.rig, prompted=not self.yes) for sp in self.setpoints]
        return {"ok": True, "dry_run": True, "protocol": self.rig.protocol, "ids": self.rig.ids,
                "rate_hz": self.rig.stream_rate_hz, "segments": segs, "warnings": self.warnings}

    # ---- run -----------------------------------------------------------------------------------
    def check_operator(self) -> None:
        """ConfigError when insertion prompts are due but nobody can answer them."""
        if not self.yes and self.prompt is None and any(s.kind == "insertion" for s in self.setpoints) \
                and not sys.stdin.isatty():
            raise ConfigError("insertion needs the operator at every depth step: run in a terminal or pass --yes")

    def run(self, bus: Bus) -> dict:
        """Connect, move to start, stream; return the summary dict or raise ExecutionAborted."""
        self.check_operator()
        log = RunLog(self.log_path)
        self._log, self._st, self._bus = log, _State(t0=time.monotonic()), bus
        self._monitor = FaultMonitor(self.rig)
        log.write({"event": "start", "utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"),
                   "t0_monotonic_s": self._st.t0,
                   "plan": self.plan_path, "robot_sha256": self.robot.sha256, "rig": self.rig.source,
                   "port": bus.port, "protocol": bus.protocol, "baud": bus.baud, "ids": self.rig.ids,
                   "rate_hz": self.rig.stream_rate_hz, "segments": [sp.kind for sp in self.setpoints],
                   "warnings": self.warnings})
        for w in self.warnings:
            print(f"espin execute: warning: {w}", file=sys.stderr)
        try:
            self._run_or_stop()
        except StopRun as stop:
            summary = self._abort(stop)
            log.close()
            raise ExecutionAborted(f"stopped: {stop}" + ("" if stop.fault == "port_vanished" else
                                   f" — {summary['stop_action']}") + f"; log {self.log_path}",
                                   exit_code=stop.exit_code, summary=summary) from None
        summary = self._summary(ok=True, reason="completed")
        log.write(summary)
        log.close()
        return summary

    def _run_or_stop(self) -> None:
        """Connect and run every segment; any way this can end early becomes a StopRun."""
        try:
            self._connect()
            for sp in self.setpoints:
                if sp.kind == "insertion" and not self.yes:
                    self._run_prompted(sp)
                else:
                    self._move_slowly(sp.kind, sp.sent_ticks[0])
                    self._stream(sp)
        except KeyboardInterrupt:
            raise StopRun("interrupted by the operator (Ctrl-C)", "interrupt", exit_code=130) from None
        except LimitError as e:
            raise StopRun(str(e), "limit") from None
        except PortVanished as e:
            raise StopRun(str(e), "port_vanished") from None
        except HardwareError as e:  # connect-time problems (model, refused writes, no answer)
            raise StopRun(str(e), getattr(e, "reason", "hardware")) from None
        except StopRun:
            raise
        except Exception as e:  # a bug must still end in the safe stop and a whole log
            raise StopRun(f"internal error {type(e).__name__}: {e} (please report it with the log)", "internal") from e

    def _now(self) -> float:
        return time.monotonic() - self._st.t0

    # ---- connect ------------------------------------------------------------------------------
    def _connect(self) -> None:
        self._st.present = connect_servos(self._bus, self.rig, self._log, self._now)
        torque_on(self._bus, self.rig)
        self._goal_field = self._bus.table["goal_position"]
        self._pos_field = self._bus.table["present_position"]

    def _set_speed(self, bend_rate_rad_s: float) -> None:
        """Servo-side speed cap for a section bend rate (both servos, one broadcast)."""
        maps = self.rig.tick_maps(self.robot)
        values = {servo.id: mx28.speed_units(self._bus.protocol, _motor_rad_s(bend_rate_rad_s, m))
                  for servo, m in zip(self.rig.servos, maps, strict=False)}
        f = self._bus.table["speed"]
        self._bus.sync_write(f.address, f.size, values)

    def _speed_cap_ticks_s(self) -> np.ndarray:
        """(2,) ticks/s per servo at the speed register :meth:`_set_speed` writes for
        ``max_bend_rate`` (rounded to register units, as the servo sees it)."""
        p = self._bus.protocol
        return np.array([mx28.speed_ticks_per_s(p, mx28.speed_units(p, _motor_rad_s(self.rig.max_bend_rate_rad_s, m)))
                         for m in self.rig.tick_maps(self.robot)])

    # ---- one cycle -------------------------------------------------------------------------------
    def _cycle(self, phase: str, k: int, plan_t: float | None, goal, sent, late_ms: float | None,
               tracking_ref=None, write: bool = True, depth_mm: float | None = None) -> list[int] | None:
        """One bus cycle: send ``sent`` (if ``write``), read back, classify the faults (with the
        tracking error when ``tracking_ref`` = (ticks, allowance) is given), log one line, then
        stop the run if the faults say so. Returns the present ticks (None without an answer)."""
        st = self._st
        if write:
            self._send(sent)
        rb = self._monitor.read_back(self._bus, self._pos_field)
        now = self._now()
        if rb.fresh:
            st.present = rb.present
        self._monitor.classify(rb, tracking_ref)
        self._log.write(_cycle_record(phase, k, now, plan_t, late_ms, goal, sent, rb, depth_mm))
        st.cycles += 1
        if rb.faults and st.first_fault_t is None:
            st.first_fault_t = now
        self._monitor.decide(self._bus, rb, st.last_sent)
        if not rb.faults and not rb.stale:
            st.last_ok_t = now
            st.first_fault_t = None  # a fault streak ended; the next one starts afresh
        return rb.present

    def _send(self, sent) -> None:
        """Check ``sent`` (ticks per servo) one last time and write it to both servos at once."""
        check_goal(sent, self.rig)
        self._bus.sync_write(self._goal_field.address, self._goal_field.size,
                             {s.id: int(v) for s, v in zip(self.rig.servos, sent, strict=False)})
        self._st.last_sent = [int(v) for v in sent]

    # ---- motions ------------------------------------------------------------------------------------
    def _move_slowly(self, phase_kind: str, target_ticks) -> None:
        """Move to ``target_ticks`` (per servo) at the start speed and wait until there."""
        rig = self.rig
        target = [int(v) for v in target_ticks]
        check_goal(target, rig)
        cur = self._st.present or target
        maps = rig.tick_maps(self.robot)
        dist_rad = max(abs(t - c) / m.ticks_per_rad for t, c, m in zip(target, cur, maps, strict=False))
        self._set_speed(rig.start_speed_rad_s)
        budget = 2.0 * dist_rad / rig.start_speed_rad_s + 1.0
        t_end = time.monotonic() + budget
        k = 0
        write = True
        while True:
            # during the approach the servo lags by design: watch faults and the time budget, not tracking
            present = self._cycle(f"approach_{phase_kind}", k, None, target, target, None, write=write)
            write = False
            k += 1
            if present is not None and all(abs(p - t) <= 1 for p, t in zip(present, target, strict=False)):
                break
            if time.monotonic() > t_end:
                raise StopRun(f"did not reach the start pose {target} within {budget:.1f} s (present {present}); "
                              "the tendon may be jammed", "approach")
            time.sleep(APPROACH_POLL_S)
        self._set_speed(rig.max_bend_rate_rad_s)

    def _stream(self, sp: Setpoints) -> None:
        """Send every setpoint of ``sp`` at its time stamp, one cycle each."""
        st = self._st
        period = 1.0 / self.rig.stream_rate_hz
        cap = self._speed_cap_ticks_s()
        t_start = time.monotonic()
        ref = TrackingReference(sp.sent_ticks[0], cap, time.monotonic())
        k = 0
        while k < len(sp):
            _sleep_until(t_start + float(sp.t_s[k]))
            now = time.monotonic()
            k = self._skip_past(sp, k, t_start, now)
            late = now - (t_start + float(sp.t_s[k]))
            st.late_ms.append(late * 1e3)
            if late > period / 2:
                st.misses += 1
            reference = ref.step(time.monotonic(), sp.sent_ticks[k])
            self._cycle(sp.kind, k, sp.t_s[k], sp.goal_ticks[k], sp.sent_ticks[k], late * 1e3,
                        tracking_ref=(reference, (1, 1)),
                        depth_mm=sp.depth_mm[k] if sp.kind == "insertion" else None)
            k += 1

    def _skip_past(self, sp: Setpoints, k: int, t_start: float, now: float) -> int:
        """The setpoint to send at ``now``: after a stall (the OS did not run us), skip the ones
        already past instead of replaying them back to back, so the motion stays on time and the
        servo's speed cap (max_bend_rate) bounds the step. Skipped ones count as misses."""
        skip = k
        while skip + 1 < len(sp) and t_start + float(sp.t_s[skip + 1]) <= now:
            skip += 1
        self._st.misses += skip - k
        self._st.skipped += skip - k
        return skip

    def _run_prompted(self, sp: Setpoints) -> None:
        """Insertion by hand: at each depth step ask the operator to advance the tube, then set
        the bends for that depth slowly."""
        ask = self.prompt or input
        last_depth = None
        steps = depth_steps(sp.depth_mm, self.rig.depth_step_mm)
        for n, i in enumerate(steps):
            depth = float(sp.depth_mm[i])
            if last_depth is None or depth != last_depth:
                self._log.write({"event": "prompt", "t_s": self._now(), "step": n, "of": len(steps), "depth_mm": depth})
                answer = ask(f"[{n + 1}/{len(steps)}] advance the tube to {depth:.1f} mm insertion depth, then press "
                             "Enter (q + Enter stops): ")
                if str(answer).strip().lower() in ("q", "quit", "stop", "n", "no"):
                    raise StopRun(f"stopped by the operator at insertion step {n + 1}/{len(steps)} ({depth:.1f} mm)",
                                  "operator")
            last_depth = depth
            self._move_slowly("insertion", sp.sent_ticks[i])

    # ---- stop ------------------------------------------------------------------------------------------
    def _abort(self, stop: StopRun) -> dict:
        """The safe stop after ``stop``: hold (or torque off), log the abort and the summary."""
        st = self._st
        t_detect = self._now()
        action = "port gone: the servos hold their last goal (torque stays as it was)"
        held = None
        if stop.fault != "port_vanished":
            held = list(st.present) if st.present else (list(st.last_sent) if st.last_sent else None)
            action = self._command_stop(held)
        t_stop = self._now()
        rec = {"event": "abort", "t_s": round(t_stop, 6), "reason": str(stop), "fault": stop.fault, "servo": stop.servo,
               "last_ok_t_s": st.last_ok_t, "first_fault_t_s": st.first_fault_t, "detected_t_s": round(t_detect, 6),
               "stopped_t_s": round(t_stop, 6), "held_ticks": held, "stop_action": action}
        self._log.write(rec)
        summary = self._summary(ok=False, reason=str(stop), fault=stop.fault, stop_action=action)
        self._log.write(summary)
        return summary

    def _command_stop(self, held: list[int] | None) -> str:
        """Hold ``held`` (ticks per servo, clamped to the rig's range) and switch torque off if
        the rig says so; return what was done, for the log and the message."""
        bus, rig = self._bus, self.rig
        try:
            if held is not None and self._goal_field is not None:
                # broadcast: a muted or dead servo cannot block the stop with a missing reply
                bus.sync_write(self._goal_field.address, self._goal_field.size,
                               {s.id: int(min(max(v, s.min_ticks), s.max_ticks)) for s, v in zip(rig.servos, held, strict=False)})
            if rig.torque_off_on_abort:
                f = bus.table["torque_enable"]
                bus.sync_write(f.address, f.size, {s.id: 0 for s in rig.servos})
                return "torque off"
            return f"holding position {held} with torque on" if held is not None else "servos hold their last goal"
        except (PortVanished, HardwareError, OSError) as e:
            return f"could not command the stop ({e}); switch the 12 V supply off"

    def _summary(self, ok: bool, reason: str, **extra) -> dict:
        st, bus, mon = self._st, self._bus, self._monitor
        late = np.asarray(st.late_ms) if st.late_ms else np.zeros(1)
        return {"event": "summary", "ok": ok, "reason": reason, "cycles": st.cycles,
                "stream_cycles": len(st.late_ms), "deadline_misses": st.misses, "skipped_setpoints": st.skipped,
                "late_ms_p50": round(float(np.percentile(late, 50)), 4), "late_ms_p99": round(float(np.percentile(late, 99)), 4),
                "late_ms_max": round(float(late.max()), 4), "max_tracking_error_ticks": mon.max_err,
                "timeouts": mon.timeouts, "checksum_errors": mon.checksum_errors, "duration_s": round(self._now(), 4),
                "bus_tx_bytes": bus.stats.tx_bytes, "bus_rx_bytes": bus.stats.rx_bytes,
                "log": None if self.log_path is None else str(self.log_path), "warnings": self.warnings,
                **self._emulator_stalls(), **extra}

    def _emulator_stalls(self) -> dict:
        """For a ``--port sim`` run: when the emulator itself was paused (s since start, ms), which
        explains read-back timeouts on a busy computer; real servos never pause."""
        if self.emulator is None:
            return {}
        return {"emulator_stalls": [[round(t - self._st.t0, 4), round(d * 1e3, 2)] for t, d in self.emulator.stalls]}


def _cycle_record(phase: str, k: int, now: float, plan_t, late_ms, goal, sent, rb: ReadBack, depth_mm) -> dict:
    """The log line of one cycle."""
    return {"event": "cycle", "phase": phase, "k": k, "t_s": round(now, 6),
            "plan_t_s": None if plan_t is None else round(float(plan_t), 6),
            "late_ms": None if late_ms is None else round(late_ms, 3),
            "goal": [int(v) for v in goal], "sent": [int(v) for v in sent], "present": rb.present,
            "err_ticks": rb.err_ticks, "faults": rb.faults, **({"stale_suspect": True} if rb.stale else {}),
            **({} if depth_mm is None else {"depth_mm": round(float(depth_mm), 3)})}


def execute(plan: Plan, rig: Rig, robot: Robot, port: str, *, segments=SEGMENT_KINDS, yes: bool = False,
            dry_run: bool = False, log_path: str | Path | None = None, prompt=None, plan_path: str | None = None,
            emulator_hook=None) -> dict:
    """The whole ``espin execute``: check, then (unless ``dry_run``) open ``port`` (``'sim'`` =
    an in-process emulator speaking the rig's protocol) and run. ``emulator_hook(emu)`` is called
    with the in-process emulator before the run (tests inject faults through it)."""
    ex = Executor(plan, rig, robot, segments=segments, yes=yes, log_path=log_path, prompt=prompt, plan_path=plan_path)
    if dry_run:
        return ex.describe()
    ex.check_operator()  # before an emulator or the port is opened
    emu = None
    if port == "sim":
        emu = Emulator(rig.protocol, rig.ids, rig.baud).start()
        ex.emulator = emu
        port = emu.port
        if emulator_hook is not None:
            emulator_hook(emu)
    try:
        with Bus(port, rig.baud, rig.protocol, timeout_s=rig.timeout_s, retries=1) as bus:
            return ex.run(bus)
    finally:
        if emu is not None:
            emu.stop()
