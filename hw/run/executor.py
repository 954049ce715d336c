"""Run a certified plan on the rig, watch every cycle, and stop safely on any fault.

What happens, in order (``Executor.run``); each step's module says more:

1. **Refuse** a plan that is not certified, made for another robot than the one the rig was
   calibrated for, failing a check of the one plan checker that needs no mesh (limits, including
   the stage's travel; ticks against the bends; the insertion's poses against the kinematics:
   :mod:`hw.run.setpoints`, :mod:`planner.model.limits`), or changed since it was certified (its
   certificate's digest; a plan file must carry one): PlanFileError, exit 4, before any port is
   opened.
2. **Phases** (:mod:`hw.run.phases`): the chosen segments cut at their jet changes, then (unless
   ``stay``) the retraction; every setpoint checked before anything moves (LimitError, never
   clamped).
3. **Connect** (:mod:`hw.run.connect`): the sections; the insertion stage (multi-turn) when it drives
   the tube; the espin board when the high voltage is an output (:mod:`hw.rig.jet_switch`). Home the
   stage (the operator confirms the tube at its 0 mark) or trust its reading.
   A plan whose rigid tube is tilted about the entry point (the rig has no tilt actuator) first
   asks the operator to set the tilt (:meth:`hw.run.operator.Operator.tilt_tube`), before homing or
   pushing; unattended (``--yes``) such a plan is refused, nobody could confirm it.
4. Per phase: the high voltage to the phase's jet state (a prompt, an announcement, or the
   output; logged), a slow move to the phase's start pose, then the stream (:mod:`hw.run.stream`:
   the goal of the current time every cycle; in an insertion or retraction with the stage the
   bends follow the measured depth). Without the stage (``manual_insertion`` or no [stage]) the
   operator moves the tube at every ``depth_step_mm`` (:mod:`hw.run.operator`) and the bends are set
   for that depth once it is confirmed.
5. **Abort** on any fault, a vanished port, an operator's "q" or Ctrl-C: the safe stop
   (:mod:`hw.run.safestop`: the stage first, then the bends, the high voltage off), one-line reason
   with the retraction command when the tube may be inside, non-zero exit (7; 130 for Ctrl-C).

Every cycle is one JSON line in the log (:mod:`hw.run.runlog`), followed by an ``abort`` record if
any and a ``summary`` record.
"""

from __future__ import annotations

import datetime as _dt
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hw.bus.bus import Bus
from hw.errors import ExecutionAborted, LimitError, PortVanished, StopRun
from hw.rig.axes import rig_axes
from hw.rig.jet_switch import HvSwitch
from hw.rig.rig import Rig
from hw.run.connect import connect_servos, connect_stage, home_stage, torque_on
from hw.run.cycle import Cycler, RunState
from hw.run.operator import Operator
from hw.run.phases import build_phases
from hw.run.progress import Progress
from hw.run.runlog import RunLog
from hw.run.safestop import command_stop
from hw.run.setpoints import (
    SEGMENT_KINDS,
    Setpoints,
    apply_backlash,
    check_plan_for_rig,
    check_setpoints,
    depth_steps,
)
from hw.run.stream import Mover
from planner.core.errors import ConfigError, HardwareError
from planner.model.robot import Robot
from planner.model.tube_tilt import tilt_direction, tilt_instruction
from planner.plan import Plan

SIM_TIMEOUT_S = 0.05
"""Shortest read-back timeout of a run on the in-process emulator (``port='sim'``), s: it shares
this computer's CPUs with the executor, and a busy OS can pause it for tens of ms, which real
servos never do. A real rig keeps its own (``bus.timeout_ms``)."""


@dataclass(frozen=True)
class RunOptions:
    """How one run goes (``espin execute``'s options)."""

    segments: tuple[str, ...] = SEGMENT_KINDS
    """The segment kinds to run (insertion, sweep)."""
    yes: bool = False
    """Skip the operator's prompts (unattended)."""
    log_path: str | Path | None = None
    """The JSON-lines run log (None: no log)."""
    prompt: Callable[[str], str] | None = None
    """Asks the operator: ``prompt(text) -> answer`` (None: ``input``)."""
    plan_path: str | None = None
    """The plan file, for the log and the retraction command an abort offers."""
    manual_insertion: bool = False
    """The tube is pushed by hand at prompts even if the rig has a stage."""
    retract: bool = False
    """Only retract (the tube is in, at the end of the insertion)."""
    stay: bool = False
    """Leave the tube in at the end."""
    progress: Progress | None = None
    """The live line on a terminal (None: none)."""
    retract_hint: str = ""
    """Options appended to the retraction command an abort offers (the CLI's port and rig)."""
    require_digest: bool = False
    """Refuse a plan without a certificate digest (``espin execute``: a plan file, which anyone may
    have edited); a digest that does not match is refused whatever this says."""

    def __post_init__(self):
        object.__setattr__(self, "segments", tuple(self.segments))
        bad = [s for s in self.segments if s not in SEGMENT_KINDS]
        if bad or not self.segments:
            raise ConfigError(f"--segments {','.join(self.segments)}: choose from insertion,sweep")
        if self.retract and self.stay:
            raise ConfigError("--retract and --stay contradict each other: --retract only takes the tube out")


class Executor:
    """Runs one plan on one rig with ``options`` (a :class:`RunOptions`; ``**fields`` are its
    fields as keywords, a shorthand for ``RunOptions(...)``)."""

    def __init__(self, plan: Plan, rig: Rig, robot: Robot, options: RunOptions | None = None, **fields):
        o = replace(options or RunOptions(), **fields)
        segments, retract, stay = o.segments, o.retract, o.stay
        self.plan, self.rig, self.robot = plan, rig, robot
        self.options = o
        self.segments = segments
        self.yes, self.log_path, self.prompt, self.plan_path = o.yes, o.log_path, o.prompt, o.plan_path
        self.only_retract = retract
        has_insertion = plan.segment("insertion") is not None
        self.with_stage = rig.stage is not None and not o.manual_insertion and has_insertion
        self.retract_after = has_insertion and not stay and not retract
        self.progress = o.progress or Progress(enabled=False)
        self.emulator = None
        """The in-process emulator of a ``--port sim`` run (its stalls go into the summary), else None."""
        self.retract_hint = o.retract_hint
        """Extra options for the retraction command the abort message offers (the CLI's port and rig)."""
        check_plan_for_rig(plan, rig, robot, self.segments + (("insertion",) if retract else ()), self.with_stage,
                           o.require_digest, o.plan_path or "PLAN")
        self.setpoints, self.warnings = build_phases(plan, rig, robot, self.segments, with_stage=self.with_stage,
                                                     retract=retract or self.retract_after, only_retract=retract)
        apply_backlash(self.setpoints, rig)
        # The tube's tilt is set by hand before an insertion (a retraction or a sweep finds it set).
        angle, _ = tilt_direction(plan)
        self.tilt_deg = math.degrees(angle) if "insertion" in self.segments and not retract else 0.0
        """How far the operator must tilt the tube before the push, deg (0: not at all)."""
        for sp in self.setpoints:  # every setpoint checked before anything moves
            check_setpoints(sp, rig, robot)

    # ---- summaries ------------------------------------------------------------------------
    def describe(self) -> dict:
        """What would be sent (the ``--dry-run`` result)."""
        return {"ok": True, "dry_run": True, "protocol": self.rig.protocol, "ids": self.rig.ids,
                "stage": self.rig.stage.id if self.with_stage else None, "hv": self.rig.hv.mode,
                "tube": "stage" if self.with_stage else ("by hand" if self.plan.segment("insertion") else "not moved"),
                "rate_hz": self.rig.stream_rate_hz, "segments": [self._describe(sp) for sp in self.setpoints],
                "warnings": self.warnings} | ({"tube_tilt": tilt_instruction(self.plan)} if self.tilt_deg else {})

    def _describe(self, sp: Setpoints) -> dict:
        rate = np.abs(np.diff(sp.theta_rad, axis=0)) / np.maximum(np.diff(sp.t_s), 1e-12)[:, None] \
            if len(sp) > 1 else np.zeros((1, sp.theta_rad.shape[1]))
        manual = sp.kind != "sweep" and not self.with_stage
        return {"kind": sp.kind, "jet": sp.jet, "part": list(sp.part), "setpoints": len(sp),
                "duration_s": sp.duration_s, "ticks_min": sp.sent_ticks.min(axis=0).tolist(),
                "ticks_max": sp.sent_ticks.max(axis=0).tolist(),
                "max_bend_rate_deg_s": np.degrees(rate.max(axis=0)).tolist(),
                "pushed_mm": [float(sp.pushed_mm()[0]), float(sp.pushed_mm()[-1])],
                "stage_ticks": None if sp.stage is None else [int(sp.stage_ticks()[0]), int(sp.stage_ticks()[-1])],
                "operator_prompts": len(depth_steps(sp.depth_mm, self.rig.depth_step_mm)) if manual else 0}

    def _manual(self, sp: Setpoints) -> bool:
        return sp.kind in ("insertion", "retraction") and not self.with_stage

    def check_operator(self) -> None:
        """ConfigError when the tube must be moved by hand but nobody can answer the prompts."""
        manual = any(self._manual(sp) for sp in self.setpoints)
        if self.tilt_deg and self.yes:
            raise ConfigError(f"the plan tilts the rigid tube {self.tilt_deg:.1f}° about the entry point and the rig "
                              "cannot tilt it: the operator must set it and confirm, which --yes cannot do; run "
                              "without --yes (or plan again without --tube-tilt-deg)")
        if manual and self.yes:
            raise ConfigError("the tube must be moved by hand at every depth step (no [stage] in the rig, or "
                              "--manual-insertion), which --yes cannot do: run without --yes, add --stay to skip "
                              "the retraction, or --segments sweep")
        if not self.yes and self.prompt is None and self._needs_operator() and not sys.stdin.isatty():
            raise ConfigError(f"the run needs the operator at its prompts ({self._needs_operator()}): run it in a "
                              "terminal, or pass --yes")

    def _needs_operator(self) -> str:
        """What the operator will be asked during the run ('' = nothing)."""
        asks = []
        if self.tilt_deg:
            asks.append("the tube's tilt")
        if any(self._manual(sp) for sp in self.setpoints):
            asks.append("the tube at every depth step")
        if self.with_stage and self.setpoints[0].kind == "insertion":
            asks.append("the tube at its home mark")
        if not self.rig.hv.output and any(sp.jet for sp in self.setpoints):
            asks.append("the high voltage on and off")
        return ", ".join(asks)

    # ---- run -----------------------------------------------------------------------------------
    def run(self, bus: Bus) -> dict:
        """Connect, run every phase; return the summary dict or raise ExecutionAborted."""
        self.check_operator()
        log = RunLog(self.log_path)
        self._log, self._bus = log, bus
        self._st = RunState(t0=time.monotonic())
        self._axes = rig_axes(self.rig, self.with_stage)
        self._c = Cycler(bus, self.rig, self._axes, log, self._st)
        self._op = Operator(self.prompt, self.progress, log, self._c.now)
        self._hv = HvSwitch(self.rig.hv, self._op, self.yes, log, self._c.now)
        self._mover = Mover(self._c, self.rig.tick_maps(self.robot), self.progress)
        log.write(self._start_record(bus))
        for w in self.warnings:
            print(f"espin execute: warning: {w}", file=sys.stderr)
        self.progress.start(sum(sp.duration_s for sp in self.setpoints))
        try:
            self._run_or_stop()
        except StopRun as fault:
            self.progress.clear()
            stop, summary = self._abort(fault)
            log.close()
            raise ExecutionAborted(self._abort_message(stop, summary), exit_code=stop.exit_code, summary=summary) from None
        self.progress.clear()
        summary = self._summary(ok=True, reason="completed")
        log.write(summary)
        log.close()
        return summary

    def _start_record(self, bus: Bus) -> dict:
        return {"event": "start", "utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"),
                "t0_monotonic_s": self._st.t0, "plan": self.plan_path, "robot_sha256": self.robot.sha256,
                "rig": self.rig.source, "port": bus.port, "protocol": bus.protocol, "baud": bus.baud,
                "ids": self.rig.ids, "stage": self.rig.stage.id if self.with_stage else None, "hv": self.rig.hv.mode,
                "rate_hz": self.rig.stream_rate_hz, "phases": [[sp.kind, sp.jet] for sp in self.setpoints],
                "segments": list(dict.fromkeys(sp.kind for sp in self.setpoints if sp.kind != "retraction")),
                "warnings": self.warnings}

    def _run_or_stop(self) -> None:
        """Connect and run every phase; any way this can end early becomes a StopRun."""
        try:
            if self.tilt_deg:  # before anything moves: the push follows the tilted axis
                self._op.tilt_tube(tilt_instruction(self.plan), self.tilt_deg)
            self._connect()
            for sp in self.setpoints:
                self._run_phase(sp)
                self.progress.phase_done(sp.duration_s)
            self._hv.set(False, "the end of the run")
            self._settle(self.setpoints[-1])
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

    def _run_phase(self, sp: Setpoints) -> None:
        self._st.phase = sp.kind
        self._hv.set(sp.jet, f"{sp.kind}, part {sp.part[0]} of {sp.part[1]}")
        if sp.kind != "sweep":
            self._st.tube_moved = True
        if self._manual(sp):
            self._run_prompted(sp)
            return
        s0 = self._retraction_start(sp) if sp.kind == "retraction" and self.with_stage else 0.0
        start = sp.at(s0)
        self._mover.move_slowly(sp.kind, start.sent_ticks + ([start.stage_ticks] if self.with_stage else []))
        self._mover.stream(sp, follow=self.with_stage and sp.kind != "sweep", s0=s0)

    def _settle(self, sp: Setpoints) -> None:
        """After the last phase: wait until every axis holds its last goal (the run ends where the
        plan does, confirmed by the read-back; a prompted phase has settled already)."""
        if self._manual(sp):
            return
        end = sp.at(sp.duration_s)
        self._mover.move_slowly("end", end.sent_ticks + ([end.stage_ticks] if self.with_stage else []))

    # ---- connect, home -------------------------------------------------------------------------------
    def _connect(self) -> None:
        bus, rig = self._bus, self.rig
        present = connect_servos(bus, rig, self._log, self._c.now)
        if self.with_stage:
            pos, trusted = connect_stage(bus, rig, self._log, self._c.now)
            present.append(self._home_or_trust(pos, trusted))
        self._st.present = present
        torque_on(bus, rig, [a.id for a in self._axes])
        self._hv.connect(bus, rig.timeout_s)

    def _home_or_trust(self, pos: int, trusted: bool) -> int:
        """The stage's reading to start from: home it before an insertion (the operator confirms
        the tube at its 0 mark), or trust it when the tube is already in (it must be where the
        first phase starts). StopRun otherwise."""
        st, first = self.rig.stage, self.setpoints[0]
        pushed = float(st.pushed_mm(pos))
        if first.kind == "insertion":
            if trusted and abs(pushed) <= st.tracking_tolerance_mm:
                return pos  # already home, and known
            if trusted and self.yes:
                raise StopRun(f"the insertion stage reads {pushed:.1f} mm, not its home (0 mm): the tube may be in; "
                              "retract first (espin execute PLAN --retract) or run without --yes to home it again",
                              "stage", st.id)
            if not self.yes:
                self._op.home()
            pos = home_stage(self._bus, self.rig)
            self._log.write({"event": "home", "t_s": self._c.now(), "ticks": pos, "mode": st.homing})
            return pos
        if not trusted:
            raise StopRun("the insertion stage lost its position (its torque was off: power-cycled?), and the tube may "
                          "be in; move the tube by hand: espin execute PLAN --retract --manual-insertion", "stage", st.id)
        want = float(first.pushed_mm()[0 if first.kind == "sweep" else -1])
        if first.kind == "sweep" and abs(pushed - want) > st.tracking_tolerance_mm:
            raise StopRun(f"the insertion stage reads {pushed:.1f} mm but the sweep is planned at {want:.1f} mm; insert "
                          "first (espin execute PLAN --segments insertion --stay)", "stage", st.id)
        return pos

    def _retraction_start(self, sp: Setpoints) -> float:
        """Where along the retraction the tube is (the stage's reading): start there, not at the
        insertion's end, so a retraction after an abort takes the tube out from where it stopped."""
        measured = float(self.rig.stage.pushed_mm(self._st.present[len(self.rig.servos)]))  # after the sections
        pushed = sp.pushed_mm()
        i = int(np.argmax(pushed <= measured + self.rig.stage.tracking_tolerance_mm))  # the first point at or behind it
        return float(sp.t_s[i])

    # ---- the tube by hand ------------------------------------------------------------------------------
    def _run_prompted(self, sp: Setpoints) -> None:
        """Manual insertion or retraction: at each depth step ask the operator to move the tube,
        then set the bends for that depth slowly (the bends follow the confirmed depth)."""
        steps = depth_steps(sp.depth_mm, self.rig.depth_step_mm)
        pushed = sp.pushed_mm()
        last = None
        for n, i in enumerate(steps):
            if last is None or abs(pushed[i] - last) > 1e-9:
                self._op.move_tube(float(pushed[i]), last, n + 1, len(steps), retract=sp.kind == "retraction")
            last = float(pushed[i])
            self._mover.move_slowly(sp.kind, sp.sent_ticks[i])

    # ---- stop ------------------------------------------------------------------------------------------
    def _abort(self, stop: StopRun) -> tuple[StopRun, dict]:
        """The safe stop after ``stop``: stage, bends, high voltage, then (a P2 alert) the fault's
        name from the servo; log the abort and the summary. Returns (the stop, named; the summary)."""
        st = self._st
        t_detect = self._c.now()
        action, times, held = "port gone: the servos hold their last goal (torque stays as it was)", {}, None
        if stop.fault != "port_vanished":
            held = list(st.present) if st.present else (list(st.last_sent) if st.last_sent else None)
            if held is not None and len(held) != len(self._axes):
                held = None  # stopped while connecting: not every axis has a position yet
            action, times = command_stop(self._bus, self._axes, held, self._c.goal_field, self._hv,
                                         self.rig.torque_off_on_abort, self._c.now)
        t_stop = self._c.now()
        stop = self._c.monitor.name_alert(self._bus, stop)  # stopped first: the name may take its time
        rec = {"event": "abort", "t_s": round(t_stop, 6), "reason": str(stop), "fault": stop.fault, "servo": stop.servo,
               "phase": st.phase, "last_ok_t_s": st.last_ok_t, "first_fault_t_s": st.first_fault_t,
               "detected_t_s": round(t_detect, 6), "stopped_t_s": round(t_stop, 6), "held_ticks": held,
               "stop_action": action, **times}
        self._log.write(rec)
        summary = self._summary(ok=False, reason=str(stop), fault=stop.fault, stop_action=action,
                                retract=self._retract_command())
        self._log.write(summary)
        return stop, summary

    def _retract_command(self) -> str | None:
        """The command that takes the tube out, when it may be inside."""
        if not (self._st.tube_moved or self.only_retract) or self.plan.segment("insertion") is None:
            return None
        manual = "" if self.with_stage else " --manual-insertion"
        return f"espin execute {self.plan_path or 'PLAN'} --retract{manual}{self.retract_hint}"

    def _abort_message(self, stop: StopRun, summary: dict) -> str:
        msg = f"stopped: {stop}" + ("" if stop.fault == "port_vanished" else f" — {summary['stop_action']}")
        if summary.get("retract"):
            msg += f"; to take the tube out: {summary['retract']}"
        return msg + f"; log {self.log_path}"

    def _summary(self, ok: bool, reason: str, **extra) -> dict:
        st, bus, mon = self._st, self._bus, self._c.monitor
        late = np.asarray(st.late_ms) if st.late_ms else np.zeros(1)
        return {"event": "summary", "ok": ok, "reason": reason, "cycles": st.cycles,
                "stream_cycles": st.stream_cycles, "late_cycles": st.late, "missed_deadlines": st.missed_deadlines,
                "deadline_misses": st.late + st.missed_deadlines,
                "late_ms_p50": round(float(np.percentile(late, 50)), 4), "late_ms_p99": round(float(np.percentile(late, 99)), 4),
                "late_ms_max": round(float(late.max()), 4), "max_tracking_error_ticks": mon.max_err,
                "max_bend_lead_mm": round(st.max_lead_mm, 3) if self.with_stage else None,
                "max_stage_load_pct": round(mon.max_load, 1) if self.with_stage else None,
                "jet_changes": self._hv.changes, "timeouts": mon.timeouts, "checksum_errors": mon.checksum_errors,
                "duration_s": round(self._c.now(), 4), "bus_tx_bytes": bus.stats.tx_bytes,
                "bus_rx_bytes": bus.stats.rx_bytes, "log": None if self.log_path is None else str(self.log_path),
                "warnings": self.warnings, **self._emulator_stalls(), **extra}

    def _emulator_stalls(self) -> dict:
        """For a ``--port sim`` run: when the emulator itself was paused (s since start, ms), which
        explains read-back timeouts on a busy computer; real servos never pause."""
        if self.emulator is None:
            return {}
        return {"emulator_stalls": [[round(t - self._st.t0, 4), round(d * 1e3, 2)] for t, d in self.emulator.stalls]}


def execute(plan: Plan, rig: Rig, robot: Robot, port: str, *, dry_run: bool = False, emulator_hook=None,
            before_connect=None, **options) -> dict:
    """The whole ``espin execute``: check, then (unless ``dry_run``) open ``port`` (``'sim'`` = an
    in-process emulator of the rig: its servos, stage and espin board) and run. ``options`` are
    :class:`RunOptions` fields. ``emulator_hook(emu)`` is called with the in-process emulator before the
    run (tests inject faults through it); ``before_connect()`` once the plan and the operator are
    checked, before the port is opened (the CLI's quick ping). On ``'sim'`` the read-back timeout
    is at least :data:`SIM_TIMEOUT_S`."""
    if port == "sim" and rig.timeout_s < SIM_TIMEOUT_S:
        rig = rig.with_changes(timeout_s=SIM_TIMEOUT_S)
    ex = Executor(plan, rig, robot, **options)
    if dry_run:
        return ex.describe()
    ex.check_operator()  # before an emulator or the port is opened
    if before_connect is not None:
        before_connect()
    emu = None
    if port == "sim":
        emu = _start_emulator(ex, rig)
        port = emu.port
        if emulator_hook is not None:
            emulator_hook(emu)
    try:
        with Bus(port, rig.baud, rig.protocol, timeout_s=rig.timeout_s, retries=1) as bus:
            return ex.run(bus)
    finally:
        if emu is not None:
            emu.stop()


def _start_emulator(ex: Executor, rig: Rig):
    """An in-process emulator of ``rig`` (its servos, stage and espin board), started and set up
    where ``ex``'s first phase begins; kept as ``ex.emulator``."""
    # lazy: the emulator (its thread and pty) only for --port sim runs
    from hw.emulator.emulator import Emulator
    from hw.emulator.sim import prepare_inserted

    ids = rig.ids + ([rig.stage.id] if rig.stage else [])
    emu = Emulator(rig.protocol, ids, rig.baud, board_id=rig.hv.board_id if rig.hv.output else None).start()
    first = ex.setpoints[0]
    if ex.with_stage and first.kind != "insertion":  # a sim run that starts with the tube in
        sections = {servo.id: int(first.sent_ticks[0][k]) for k, servo in enumerate(rig.servos)}
        prepare_inserted(emu, rig.stage.id, int(rig.stage.ticks(first.pushed_mm()[0])), sections)
    ex.emulator = emu
    return emu
