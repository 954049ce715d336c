"""Stream a certified plan to the servos, watch every cycle, and stop safely on any fault.

What happens, in order (``Executor.run``):

1. **Refuse** a plan that is not certified, or made for another robot than the one the rig was
   calibrated for (plan ``robot.sha256`` vs ``rig.robot_sha256`` vs the loaded robot model).
2. **Goal ticks** come from the plan's bend angles and the *rig's* calibration: for each section
   ``goal = rig.tick_map(k).to_ticks(theta_k)`` on a grid at ``rig.stream_rate_hz`` (bend angles
   interpolated linearly between knots). The plan's own ``ticks1/ticks2`` are only cross-checked:
   if they disagree with the plan's calibration block (or the nominal map when it has none) by
   more than one tick the plan is refused as damaged; if they differ from the rig's ticks (the
   plan was made with another calibration) a warning is logged and the rig's ticks are used.
3. **Limits**: every command (after backlash compensation) is checked before anything moves and
   again just before it is sent: |theta| <= the robot's bend limit, ticks within the rig's
   ``[min_ticks, max_ticks]``, bend rate <= ``max_bend_rate``. A command outside is a fault
   (LimitError), never clamped.
4. **Connect**: ping each ID, check the model number (MX-28: 29 under P1, 30 under P2), refuse
   servos already in a shutdown state, set the servo's own angle limits to the calibrated range,
   the torque cap, the return delay, a slow speed; torque on.
5. **Move slowly** to the start pose of each segment (servo speed = ``start_speed``), watching it.
6. **Stream** at the setpoint time stamps on ``time.monotonic()`` with one SYNC_WRITE per cycle,
   read back with BULK_READ (P1) / SYNC_READ (P2); count deadline misses (later than half a
   period). **Abort** on: tracking error > tolerance, servo error bits (overload, overheating,
   ...), ``max_consecutive_timeouts`` read-backs without answer, ``max_consecutive_checksum_errors``
   corrupted ones, a vanished port, or Ctrl-C. Abort = stop streaming, hold the last present
   position (broadcast SYNC_WRITE, so a dead servo cannot block the stop), torque off if the rig
   says so, one-line reason, non-zero exit (7; 130 for Ctrl-C).
7. **Insertion** segments: the tube is pushed by hand, so the operator is prompted at every
   ``depth_step_mm`` and the bends for that depth are then set slowly; ``yes=True`` streams the
   insertion at its time stamps unattended.

Every cycle is one JSON line in the log (flushed per line, so the file is intact after any abort),
followed by an ``abort`` record if any and a ``summary`` record.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hw import dynamixel as dx
from hw import mx28
from hw.bus import Bus, BusChecksumError, BusTimeout, PortVanished
from hw.rig import Rig
from planner.core.errors import (
    CertificationError,
    ConfigError,
    EspinError,
    HardwareError,
    PlanFileError,
)
from planner.model.actuation import TickMap, default_tick_maps
from planner.model.robot import Robot
from planner.plan import Plan

SEGMENT_KINDS = ("insertion", "sweep")
SPIN_S = 0.0003
"""Busy-wait this long before each cycle's deadline instead of sleeping (wake-up latency)."""


class LimitError(HardwareError):
    """A command lies outside the rig's or the robot's limits (never clamped)."""

    reason = "limit"


class ExecutionAborted(HardwareError):
    """The run stopped before the end; the rig was brought to a safe stop. ``details`` carry the
    summary; ``exit_code`` is 7, or 130 after Ctrl-C."""

    reason = "aborted"

    def __init__(self, message: str, exit_code: int = 7, **details):
        super().__init__(message, **details)
        self.exit_code = exit_code


@dataclass
class Setpoints:
    """The commands of one plan segment on the streaming grid (M setpoints)."""

    kind: str
    """'insertion' or 'sweep'."""
    t_s: np.ndarray
    """(M,) time of each setpoint from the segment start, s."""
    theta_rad: np.ndarray
    """(M, 2) section bends, rad."""
    depth_mm: np.ndarray
    """(M,) insertion depth of the tube, mm."""
    goal_ticks: np.ndarray
    """(M, 2) goal ticks from the rig's tick maps (before backlash compensation)."""
    sent_ticks: np.ndarray | None = None
    """(M, 2) ticks actually sent (goal + backlash compensation); filled by compensate()."""

    def __len__(self) -> int:
        return len(self.t_s)


# ---- plan -> setpoints ------------------------------------------------------------------------
def check_plan_for_rig(plan: Plan, rig: Rig, robot: Robot) -> None:
    """Refuse (before any connection) a plan that is uncertified or made for another robot."""
    cert = plan.certificate or {}
    if not cert.get("ok", False):
        raise CertificationError(
            f"the plan is not certified collision-free (checker {cert.get('checker', '?')}: ok = false); "
            "re-plan or run 'espin check PLAN' — espin execute never runs an uncertified plan")
    plan_sha = (plan.robot or {}).get("sha256", "")
    if plan_sha != rig.robot_sha256:
        raise ConfigError(
            f"the plan was made for robot {plan_sha[:12]}, but the rig ({rig.source}) is calibrated for robot "
            f"{rig.robot_sha256[:12]}; re-plan with the rig's robot.toml or pass the matching --rig")
    rig.check_robot(robot)


def _plan_tick_maps(plan: Plan, robot: Robot) -> tuple[TickMap, TickMap]:
    cal = plan.calibration
    if not cal:
        return default_tick_maps(robot)
    try:
        return tuple(TickMap(**{k: cal[s][k] for k in ("ticks_per_rad", "zero_ticks", "direction")},
                             backlash_ticks=cal[s].get("backlash_ticks", 0.0)) for s in ("section1", "section2"))
    except (KeyError, TypeError) as e:
        raise PlanFileError(f"plan calibration block is incomplete ({e}); re-plan") from None


def resample(t_s: np.ndarray, values: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of ``values`` (K, D) at knot times ``t_s`` (K,) on a grid of
    ``1 / rate_hz`` from t_s[0], always ending on the last knot. Returns (t (M,), values (M, D))."""
    t = np.asarray(t_s, float)
    if len(t) == 1:
        return t - t[0], np.asarray(values, float).reshape(1, -1)
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise PlanFileError(f"plan knot times must increase: t_s[{i}] = {t[i]} >= t_s[{i + 1}] = {t[i + 1]}")
    grid = np.arange(t[0], t[-1], 1.0 / rate_hz)
    if len(grid) == 0 or t[-1] - grid[-1] > 1e-9:
        grid = np.append(grid, t[-1])
    v = np.asarray(values, float)
    out = np.stack([np.interp(grid, t, v[:, j]) for j in range(v.shape[1])], axis=1)
    return grid - t[0], out


def build_setpoints(plan: Plan, rig: Rig, robot: Robot, kinds=SEGMENT_KINDS) -> tuple[list[Setpoints], list[str]]:
    """Setpoints of the plan's segments whose kind is in ``kinds``, and warnings (list of lines)."""
    maps = rig.tick_maps(robot)
    plan_maps = _plan_tick_maps(plan, robot)
    warnings: list[str] = []
    out = []
    chosen = [s for s in plan.segments if s.kind in kinds]
    if not chosen:
        have = sorted({s.kind for s in plan.segments})
        raise PlanFileError(f"the plan has no {'/'.join(kinds)} segment (it has {', '.join(have)}); "
                            "change --segments")
    for seg in chosen:
        kn = seg.knots
        theta = np.stack([np.asarray(kn["theta1_rad"], float), np.asarray(kn["theta2_rad"], float)], axis=1)
        if not np.all(np.isfinite(theta)):
            raise PlanFileError(f"{seg.kind} segment has non-finite bend angles; re-plan")
        plan_ticks = np.stack([np.asarray(kn["ticks1"]), np.asarray(kn["ticks2"])], axis=1)
        for k in range(2):
            expect = plan_maps[k].to_ticks(theta[:, k])
            bad = int(np.max(np.abs(expect - plan_ticks[:, k])))
            if bad > 1:
                raise PlanFileError(
                    f"{seg.kind} segment: ticks{k + 1} disagree with the plan's own calibration by up to {bad} ticks; "
                    "the plan file is inconsistent (edited by hand?): re-plan")
            rig_ticks = maps[k].to_ticks(theta[:, k])
            diff = int(np.max(np.abs(rig_ticks - plan_ticks[:, k])))
            if diff > 0:
                warnings.append(f"{seg.kind} segment: the plan's ticks{k + 1} were made with another calibration "
                                f"(up to {diff} ticks off the rig's); using the rig's calibration of the bend angles")
        t, vals = resample(kn["t_s"], np.column_stack([theta, np.asarray(kn["depth_mm"], float)]), rig.stream_rate_hz)
        th = vals[:, :2]
        goal = np.stack([maps[k].to_ticks(th[:, k]) for k in range(2)], axis=1)
        out.append(Setpoints(seg.kind, t, th, vals[:, 2], goal))
    return out, warnings


def compensate_backlash(goal_ticks: np.ndarray, backlash_ticks: float, start_ticks: float | None = None) -> np.ndarray:
    """Ticks to send (M,) for goals (M,) of one servo: add +b/2 while the goal moves up and -b/2
    while it moves down (the sign is kept through pauses), so the output lands on the goal from
    either side. ``start_ticks``: where the servo is before the first goal (sets the first sign)."""
    g = np.asarray(goal_ticks, np.int64)
    if backlash_ticks <= 0 or len(g) == 0:
        return g.copy()
    half = int(round(backlash_ticks / 2))
    sign = np.zeros(len(g), np.int64)
    prev = 1 if start_ticks is None or g[0] >= start_ticks else -1
    d = np.diff(g, prepend=g[0] if start_ticks is None else int(round(start_ticks)))
    for i, di in enumerate(d):
        if di > 0:
            prev = 1
        elif di < 0:
            prev = -1
        sign[i] = prev
    return g + sign * half


def check_commands(sp: Setpoints, rig: Rig, robot: Robot) -> None:
    """LimitError naming the first command of ``sp`` outside a limit: bend limit, tick range,
    bend rate. Checks ``sp.sent_ticks`` (what goes on the wire) when set."""
    sent = sp.goal_ticks if sp.sent_ticks is None else sp.sent_ticks
    for k, servo in enumerate(rig.servos):
        lim = robot.sections[k].bend_limit_rad
        over = np.nonzero(np.abs(sp.theta_rad[:, k]) > lim + 1e-9)[0]
        if len(over):
            i = int(over[0])
            raise LimitError(f"{sp.kind} at t = {sp.t_s[i]:.3f} s commands {servo.section} to "
                             f"{math.degrees(sp.theta_rad[i, k]):.2f} deg, beyond its bend limit "
                             f"±{math.degrees(lim):.1f} deg; nothing was sent — re-plan", section=servo.section)
        bad = np.nonzero((sent[:, k] < servo.min_ticks) | (sent[:, k] > servo.max_ticks))[0]
        if len(bad):
            i = int(bad[0])
            raise LimitError(f"{sp.kind} at t = {sp.t_s[i]:.3f} s commands {servo.section} (id {servo.id}) to "
                             f"{int(sent[i, k])} ticks, outside [{servo.min_ticks}, {servo.max_ticks}] of {rig.source}; "
                             "nothing was sent — re-plan or recalibrate", section=servo.section)
        if len(sp) > 1:
            rate = np.abs(np.diff(sp.theta_rad[:, k])) / np.maximum(np.diff(sp.t_s), 1e-12)
            fast = np.nonzero(rate > rig.max_bend_rate_rad_s * (1 + 1e-6) + 1e-9)[0]
            if len(fast):
                i = int(fast[0])
                raise LimitError(f"{sp.kind} at t = {sp.t_s[i]:.3f} s bends {servo.section} at "
                                 f"{math.degrees(rate[i]):.1f} deg/s, faster than max_bend_rate "
                                 f"{math.degrees(rig.max_bend_rate_rad_s):.1f} deg/s of {rig.source}; re-plan slower",
                                 section=servo.section)


def depth_steps(depth_mm, step_mm: float) -> list[int]:
    """Setpoint indices where the operator is asked to advance the tube: the first, every one
    ``step_mm`` or more past the previous step, and the last."""
    steps = [0]
    for i in range(1, len(depth_mm)):
        if abs(depth_mm[i] - depth_mm[steps[-1]]) >= step_mm - 1e-9:
            steps.append(i)
    if steps[-1] != len(depth_mm) - 1:
        steps.append(len(depth_mm) - 1)
    return steps


def check_one(ticks, rig: Rig) -> None:
    """The last-moment check of one command (ticks per servo) right before it is sent."""
    for t, servo in zip(ticks, rig.servos, strict=False):
        if not servo.min_ticks <= int(t) <= servo.max_ticks:
            raise LimitError(f"refusing to send {int(t)} ticks to {servo.section} (id {servo.id}): outside "
                             f"[{servo.min_ticks}, {servo.max_ticks}]", section=servo.section)


# ---- the log -------------------------------------------------------------------------------------
class RunLog:
    """JSON-lines log, one object per line, flushed per line (intact after any abort)."""

    def __init__(self, path: str | Path | None):
        self.path = Path(path) if path is not None else None
        self._f = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "w", encoding="utf-8")

    def write(self, record: dict) -> None:
        if self._f is None:
            return
        self._f.write(json.dumps(record, separators=(",", ":"), allow_nan=False) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            try:
                os.fsync(self._f.fileno())
            except OSError:
                pass
            self._f.close()
            self._f = None


def default_log_path(plan_path: str | Path | None) -> Path:
    stem = Path(plan_path).stem if plan_path else "plan"
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return Path("results") / "execute" / f"{stem}-{stamp}.jsonl"


def read_log(path: str | Path) -> list[dict]:
    """All records of a log (raises ValueError on a damaged line)."""
    return [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]


# ---- the executor ----------------------------------------------------------------------------------
class _Stop(Exception):
    """Internal: a fault that ends the run. ``fault`` is a short name, ``servo`` an ID or None."""

    def __init__(self, message: str, fault: str, servo: int | None = None, exit_code: int = 7):
        super().__init__(message)
        self.fault = fault
        self.servo = servo
        self.exit_code = exit_code


@dataclass
class _State:
    t0: float = 0.0
    cycles: int = 0
    misses: int = 0
    skipped: int = 0
    late_ms: list = field(default_factory=list)
    max_err: int = 0
    timeouts_in_row: int = 0
    tracking_in_row: int = 0
    probation: bool = False
    checksum_in_row: int = 0
    timeouts: int = 0
    checksum_errors: int = 0
    last_ok_t: float | None = None
    first_fault_t: float | None = None
    present: list | None = None
    last_sent: list | None = None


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
        check_plan_for_rig(plan, rig, robot)
        self.setpoints, self.warnings = build_setpoints(plan, rig, robot, self.segments)
        if rig.insertion_stage_id is not None:
            self.warnings.append(f"insertion stage servo {rig.insertion_stage_id} is named in {rig.source} but espin "
                                 "does not drive it yet: push the tube by hand at the prompts")
        # Check every command before anything moves; start from the zero pose for the first sign.
        start = [s.zero_ticks for s in rig.servos]
        for sp in self.setpoints:
            sp.sent_ticks = np.stack([compensate_backlash(sp.goal_ticks[:, k], rig.servos[k].backlash_ticks, start[k])
                                      for k in range(2)], axis=1)
            check_commands(sp, rig, robot)
            start = list(sp.goal_ticks[-1])

    # ---- summaries ------------------------------------------------------------------------
    def describe(self) -> dict:
        """What would be sent (the ``--dry-run`` result)."""
        segs = []
        for sp in self.setpoints:
            rate = np.abs(np.diff(sp.theta_rad, axis=0)) / np.maximum(np.diff(sp.t_s), 1e-12)[:, None] if len(sp) > 1 else np.zeros((1, 2))
            segs.append({"kind": sp.kind, "setpoints": len(sp), "duration_s": float(sp.t_s[-1]),
                         "ticks_min": sp.sent_ticks.min(axis=0).tolist(), "ticks_max": sp.sent_ticks.max(axis=0).tolist(),
                         "max_bend_rate_deg_s": np.degrees(rate.max(axis=0)).tolist(),
                         "depth_mm": [float(sp.depth_mm[0]), float(sp.depth_mm[-1])],
                         "operator_prompts": len(depth_steps(sp.depth_mm, self.rig.depth_step_mm))
                         if sp.kind == "insertion" and not self.yes else 0})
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
        st = _State(t0=time.monotonic())
        self._log, self._st, self._bus = log, st, bus
        log.write({"event": "start", "utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"),
                   "plan": self.plan_path, "robot_sha256": self.robot.sha256, "rig": self.rig.source,
                   "port": bus.port, "protocol": bus.protocol, "baud": bus.baud, "ids": self.rig.ids,
                   "rate_hz": self.rig.stream_rate_hz, "segments": [sp.kind for sp in self.setpoints],
                   "warnings": self.warnings})
        for w in self.warnings:
            print(f"espin execute: warning: {w}", file=sys.stderr)
        try:
            try:
                self._connect()
                for sp in self.setpoints:
                    if sp.kind == "insertion" and not self.yes:
                        self._run_prompted(sp)
                    else:
                        self._move_slowly(sp.kind, sp.sent_ticks[0])
                        self._stream(sp)
            except KeyboardInterrupt:
                raise _Stop("interrupted by the operator (Ctrl-C)", "interrupt", exit_code=130) from None
            except LimitError as e:
                raise _Stop(str(e), "limit") from None
            except PortVanished as e:
                raise _Stop(str(e), "port_vanished") from None
            except HardwareError as e:  # connect-time problems (model, refused writes, no answer)
                raise _Stop(str(e), getattr(e, "reason", "hardware")) from None
            except _Stop:
                raise
            except Exception as e:  # a bug must still end in the safe stop and a whole log
                raise _Stop(f"internal error {type(e).__name__}: {e} (please report it with the log)", "internal") from e
        except _Stop as stop:
            summary = self._abort(stop)
            log.close()
            raise ExecutionAborted(f"stopped: {stop}" + ("" if stop.fault == "port_vanished" else
                                   f" — {summary['stop_action']}") + f"; log {self.log_path}",
                                   exit_code=stop.exit_code, summary=summary) from None
        summary = self._summary(ok=True, reason="completed")
        log.write(summary)
        log.close()
        return summary

    def _now(self) -> float:
        return time.monotonic() - self._st.t0

    # ---- connect ------------------------------------------------------------------------------
    def _connect(self) -> None:
        bus, rig = self._bus, self.rig
        tbl = bus.table
        expect = mx28.MODEL_NUMBER[bus.protocol]
        kw = {"timeout_s": max(0.05, rig.timeout_s), "retries": 2}
        present = []
        for servo in rig.servos:
            try:
                model = bus.ping(servo.id, **kw)
            except BusTimeout:
                raise _Stop(f"servo {servo.id} ({servo.section}) does not answer on {bus.port} at {bus.baud} baud, "
                            f"protocol {bus.protocol}; check power, ID, --baud and --protocol", "timeout", servo.id) from None
            if model != expect:
                raise _Stop(f"servo {servo.id} ({servo.section}) is model {model}, expected an MX-28 under protocol "
                            f"{bus.protocol} (model {expect}); check --protocol or the servo", "model", servo.id)
            fw = bus.read_field(servo.id, "firmware", **kw)
            # a servo that has shut down (overload, overheating) must be recovered by a person first
            faults = self._servo_faults(servo.id, kw)
            if faults:
                raise _Stop(f"servo {servo.id} ({servo.section}) reports {', '.join(faults)} before the start; "
                            + ("reboot it (Protocol 2.0) or " if bus.protocol == 2 else "") + "power-cycle it and let it cool",
                            faults[0], servo.id)
            bus.write_field(servo.id, "torque_enable", 0, **kw)  # EEPROM (P2) needs torque off
            for name, value in (("min_position", servo.min_ticks), ("max_position", servo.max_ticks),
                                ("return_delay", int(round(rig.return_delay_us / 2)))):
                if bus.read_field(servo.id, name, **kw) != value:  # spare the EEPROM
                    bus.write_field(servo.id, name, value, **kw)
            if bus.protocol == 1:
                bus.write_field(servo.id, "torque_limit", int(round(rig.torque_limit_fraction * 1023)), **kw)
            else:
                bus.write_field(servo.id, "goal_pwm", int(round(rig.torque_limit_fraction * 885)), **kw)
            pos = bus.read_field(servo.id, "present_position", **kw)
            # hold where it is when torque comes on
            bus.write_field(servo.id, "goal_position", min(max(pos, servo.min_ticks), servo.max_ticks), **kw)
            present.append(pos)
            self._log.write({"event": "connect", "t_s": self._now(), "id": servo.id, "section": servo.section,
                             "model": model, "firmware": fw, "present": pos})
        self._st.present = present
        for servo in rig.servos:
            bus.write_field(servo.id, "torque_enable", 1, **kw)
        goal = tbl["goal_position"]
        self._goal_field = goal
        self._pos_field = tbl["present_position"]

    def _servo_faults(self, servo_id: int, kw) -> list[str]:
        if self._bus.protocol == 2:
            return dx.hardware_error_faults(self._bus.read_field(servo_id, "hardware_error", **kw))
        (stp,) = self._bus.transact(servo_id, dx.PING, b"", **kw)
        return [f for f in stp.faults() if f in dx.SHUTDOWN_FAULTS]

    def _set_speed(self, bend_rate_rad_s: float) -> None:
        """Servo-side speed cap for a section bend rate (both servos, one broadcast)."""
        maps = self.rig.tick_maps(self.robot)
        values = {}
        for servo, m in zip(self.rig.servos, maps, strict=False):
            motor_rad_s = bend_rate_rad_s * m.ticks_per_rad * 2 * math.pi / mx28.TICKS_PER_REV
            values[servo.id] = mx28.speed_units(self._bus.protocol, motor_rad_s)
        f = self._bus.table["speed"]
        self._bus.sync_write(f.address, f.size, values)

    # ---- one cycle -------------------------------------------------------------------------------
    def _cycle(self, phase: str, k: int, plan_t: float | None, goal, sent, late_ms: float | None,
               tracking_ref=None, write: bool = True, depth_mm: float | None = None) -> list[int] | None:
        """Send ``sent`` (if write), read back, check faults and (when ``tracking_ref`` =
        (ticks, allowance) is given) max(0, |present - ticks| - allowance) against the tolerance;
        log one line; return present (or None)."""
        st, bus, rig = self._st, self._bus, self.rig
        if write:
            check_one(sent, rig)
            bus.sync_write(self._goal_field.address, self._goal_field.size,
                           {s.id: int(v) for s, v in zip(rig.servos, sent, strict=False)})
            st.last_sent = [int(v) for v in sent]
        present, faults, stale = None, [], False
        try:
            pkts = bus.read_many(self._pos_field.address, self._pos_field.size, rig.ids,
                                 timeout_s=rig.timeout_s, retries=0)
            present = [dx.from_le(p.params, signed=self._pos_field.signed) for p in pkts]
            if st.timeouts_in_row or st.checksum_in_row:
                if st.probation:  # the second good answer in a row: the bus is trusted again
                    st.timeouts_in_row = st.checksum_in_row = 0
                    st.probation = False
                else:
                    # the first answer after a miss may be a late answer to the earlier request
                    # (a servo answering too slowly): do not trust its position, do not reset
                    # the miss count
                    st.probation = True
                    stale = True
            for p in pkts:
                fl = p.faults()
                if fl:
                    faults.append({"id": p.id, "faults": fl})
        except BusTimeout as e:
            st.timeouts += 1
            st.timeouts_in_row += 1
            st.probation = False
            faults.append({"fault": "timeout", "message": str(e)})
        except BusChecksumError as e:
            st.checksum_errors += 1
            st.checksum_in_row += 1
            st.probation = False
            faults.append({"fault": "checksum", "message": str(e)})
        now = self._now()
        err = None
        if present is not None and not stale:
            st.present = present
            if tracking_ref is not None:
                ref, allowance = tracking_ref
                # |present - the command the servo has had a cycle for|, less what the servo could
                # not yet cover at its speed cap (after a skipped stretch the step is larger)
                err = [max(0, abs(int(a) - int(b)) - int(c)) for a, b, c in zip(present, ref, allowance, strict=False)]
        if err is not None and max(err) > rig.tracking_tolerance_ticks:
            faults.append({"fault": "tracking", "err_ticks": max(err)})
        rec = {"event": "cycle", "phase": phase, "k": k, "t_s": round(now, 6),
               "plan_t_s": None if plan_t is None else round(float(plan_t), 6),
               "late_ms": None if late_ms is None else round(late_ms, 3),
               "goal": [int(v) for v in goal], "sent": [int(v) for v in sent], "present": present,
               "err_ticks": err, "faults": faults, **({"stale_suspect": True} if stale else {}),
               **({} if depth_mm is None else {"depth_mm": round(float(depth_mm), 3)})}
        self._log.write(rec)
        st.cycles += 1
        if faults and st.first_fault_t is None:
            st.first_fault_t = now
        # decide
        for f in faults:
            if "id" in f:
                names = f["faults"]
                if "hardware_alert" in names and bus.protocol == 2:
                    try:
                        hw = bus.read_field(f["id"], "hardware_error", timeout_s=rig.timeout_s, retries=2)
                        names = dx.hardware_error_faults(hw) or names
                    except (BusTimeout, BusChecksumError):
                        pass
                sec = next(s.section for s in rig.servos if s.id == f["id"])
                raise _Stop(f"servo {f['id']} ({sec}) reports {', '.join(names)}", names[0], f["id"])
        timed_out = any(f.get("fault") == "timeout" for f in faults)
        corrupted = any(f.get("fault") == "checksum" for f in faults)
        if timed_out and st.timeouts_in_row >= rig.max_consecutive_timeouts:
            raise _Stop(f"{st.timeouts_in_row} read-backs without an answer in time ({faults[-1]['message']}); "
                        "a servo is unpowered, disconnected or answering too slowly", "timeout")
        if corrupted and st.checksum_in_row >= rig.max_consecutive_checksum_errors:
            raise _Stop(f"{st.checksum_in_row} corrupted read-backs in a row; check the bus cable, connectors and "
                        "termination", "checksum")
        if err is not None:
            worst = max(err)
            st.max_err = max(st.max_err, worst)
            # two cycles in a row: a jammed tendon stays off, a single late answer does not
            st.tracking_in_row = st.tracking_in_row + 1 if worst > rig.tracking_tolerance_ticks else 0
            if st.tracking_in_row >= 2:
                j = int(np.argmax(err))
                s = rig.servos[j]
                raise _Stop(f"tracking error of {s.section} (id {s.id}) is {worst} ticks > tolerance "
                            f"{rig.tracking_tolerance_ticks} (commanded {st.last_sent[j]}, present {present[j]}); "
                            "the tendon may be jammed or the load too high", "tracking", s.id)
        if not faults and not stale:
            st.last_ok_t = now
            st.first_fault_t = None  # a fault streak ended; the next one starts afresh
        return present

    # ---- motions ------------------------------------------------------------------------------------
    def _move_slowly(self, phase_kind: str, target_ticks) -> None:
        """Move to ``target_ticks`` (per servo) at the start speed and wait until there."""
        rig = self.rig
        target = [int(v) for v in target_ticks]
        check_one(target, rig)
        cur = self._st.present or target
        maps = rig.tick_maps(self.robot)
        dist_rad = max(abs(t - c) / m.ticks_per_rad for t, c, m in zip(target, cur, maps, strict=False))
        self._set_speed(rig.start_speed_rad_s)
        budget = 2.0 * dist_rad / rig.start_speed_rad_s + 1.0
        t_end = time.monotonic() + budget
        period = 1.0 / 50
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
                raise _Stop(f"did not reach the start pose {target} within {budget:.1f} s (present {present}); "
                            "the tendon may be jammed", "approach")
            time.sleep(period)
        self._set_speed(rig.max_bend_rate_rad_s)

    def _stream(self, sp: Setpoints) -> None:
        st = self._st
        period = 1.0 / self.rig.stream_rate_hz
        t_start = time.monotonic()
        prev_sent = sp.sent_ticks[0]
        # where a servo moving at the speed cap towards each goal in turn would be: the reference
        # for the tracking error (after a skipped stretch the goal jumps and the servo needs time)
        expect = sp.sent_ticks[0].astype(float)
        t_prev = time.monotonic()
        maps = self.rig.tick_maps(self.robot)
        # ticks/s per servo: the speed register actually written by _set_speed (rounded units)
        cap = np.array([mx28.speed_ticks_per_s(self._bus.protocol, mx28.speed_units(
            self._bus.protocol, self.rig.max_bend_rate_rad_s * m.ticks_per_rad * 2 * math.pi / mx28.TICKS_PER_REV))
            for m in maps])
        n = len(sp)
        k = 0
        while k < n:
            deadline = t_start + float(sp.t_s[k])
            wait = deadline - time.monotonic()
            if wait > SPIN_S:
                time.sleep(wait - SPIN_S)
            while time.monotonic() < deadline:
                pass  # the last SPIN_S: a sleeping process wakes up late, a spinning one is there
            now = time.monotonic()
            # after a stall (the OS did not run us), skip the setpoints already past instead of
            # replaying them back to back: the motion stays on time and the servo's speed cap
            # (max_bend_rate) bounds the step
            skip = k
            while skip + 1 < n and t_start + float(sp.t_s[skip + 1]) <= now:
                skip += 1
            if skip > k:
                st.misses += skip - k
                st.skipped += skip - k
                k = skip
                deadline = t_start + float(sp.t_s[k])
            late = now - deadline
            st.late_ms.append(late * 1e3)
            if late > period / 2:
                st.misses += 1
            t_send = time.monotonic()
            reach = cap * (t_send - t_prev)
            expect = expect + np.clip(prev_sent - expect, -reach, reach)
            self._cycle(sp.kind, k, sp.t_s[k], sp.goal_ticks[k], sp.sent_ticks[k], late * 1e3,
                        tracking_ref=(np.rint(expect).astype(int), (1, 1)),
                        depth_mm=sp.depth_mm[k] if sp.kind == "insertion" else None)
            prev_sent = sp.sent_ticks[k]
            t_prev = t_send
            k += 1

    def _run_prompted(self, sp: Setpoints) -> None:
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
                    raise _Stop(f"stopped by the operator at insertion step {n + 1}/{len(steps)} ({depth:.1f} mm)",
                                "operator")
            last_depth = depth
            self._move_slowly("insertion", sp.sent_ticks[i])

    # ---- stop ------------------------------------------------------------------------------------------
    def _abort(self, stop: _Stop) -> dict:
        st, bus, rig = self._st, self._bus, self.rig
        t_detect = self._now()
        action = "port gone: the servos hold their last goal (torque stays as it was)"
        held = None
        if stop.fault != "port_vanished":
            held = list(st.present) if st.present else (list(st.last_sent) if st.last_sent else None)
            try:
                if held is not None and getattr(self, "_goal_field", None) is not None:
                    # broadcast: a muted or dead servo cannot block the stop with a missing reply
                    bus.sync_write(self._goal_field.address, self._goal_field.size,
                                   {s.id: int(min(max(v, s.min_ticks), s.max_ticks)) for s, v in zip(rig.servos, held, strict=False)})
                if rig.torque_off_on_abort:
                    f = bus.table["torque_enable"]
                    bus.sync_write(f.address, f.size, {s.id: 0 for s in rig.servos})
                    action = "torque off"
                else:
                    action = f"holding position {held} with torque on" if held is not None else "servos hold their last goal"
            except (PortVanished, HardwareError, OSError) as e:
                action = f"could not command the stop ({e}); switch the 12 V supply off"
        t_stop = self._now()
        rec = {"event": "abort", "t_s": round(t_stop, 6), "reason": str(stop), "fault": stop.fault, "servo": stop.servo,
               "last_ok_t_s": st.last_ok_t, "first_fault_t_s": st.first_fault_t, "detected_t_s": round(t_detect, 6),
               "stopped_t_s": round(t_stop, 6), "held_ticks": held, "stop_action": action}
        self._log.write(rec)
        summary = self._summary(ok=False, reason=str(stop), fault=stop.fault, stop_action=action)
        self._log.write(summary)
        return summary

    def _summary(self, ok: bool, reason: str, **extra) -> dict:
        st, bus = self._st, self._bus
        late = np.asarray(st.late_ms) if st.late_ms else np.zeros(1)
        return {"event": "summary", "ok": ok, "reason": reason, "cycles": st.cycles,
                "stream_cycles": len(st.late_ms), "deadline_misses": st.misses, "skipped_setpoints": st.skipped,
                "late_ms_p50": round(float(np.percentile(late, 50)), 4), "late_ms_p99": round(float(np.percentile(late, 99)), 4),
                "late_ms_max": round(float(late.max()), 4), "max_tracking_error_ticks": st.max_err,
                "timeouts": st.timeouts, "checksum_errors": st.checksum_errors, "duration_s": round(self._now(), 4),
                "bus_tx_bytes": bus.stats.tx_bytes, "bus_rx_bytes": bus.stats.rx_bytes,
                "log": None if self.log_path is None else str(self.log_path), "warnings": self.warnings, **extra}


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
        from hw.emulator import Emulator

        emu = Emulator(rig.protocol, rig.ids, rig.baud).start()
        port = emu.port
        if emulator_hook is not None:
            emulator_hook(emu)
    try:
        with Bus(port, rig.baud, rig.protocol, timeout_s=rig.timeout_s, retries=1) as bus:
            return ex.run(bus)
    except EspinError:
        raise
    finally:
        if emu is not None:
            emu.stop()
