"""``espin calibrate --step``: espin moves each axis through a list of ticks, waits at each one for
the measurement (the operator's protractor or scale reading, or a camera's CSV row), and fits.

Sections: from the straight pose up to ``+range`` in ``step`` increments, down to ``-range``, back
to straight, so that both approach directions occur and the backlash is measured
(:func:`hw.calibration.calibrate.fit_section`). The stage: from home out to ``travel`` and back, the tube's
mark read at each step; the fit is the same line, ``pushed_mm = a * ticks + c + d * s``, which gives
``mm_per_rev = ticks_per_rev |a|``, the direction and the backlash (:func:`fit_stage`).

Every goal is checked against the axis's stepping range before it is sent, and each step waits
until the servo reads the goal (within a tick) or gives up with a fault.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from hw.bus import servo_facts
from hw.calibration.calibrate import approach_signs
from hw.errors import StopRun
from hw.rig.rig import Rig
from hw.run.connect import connect_kw, connect_servos, connect_stage, home_stage, torque_on
from hw.run.runlog import RunLog
from planner.core.errors import ConfigError
from planner.model.robot import Robot

SETTLE_TIMEOUT_S = 10.0
"""Longest wait for an axis to reach a step's goal, s."""


def section_steps(zero: int, ticks_per_rad: float, range_deg: float, step_deg: float) -> list[int]:
    """Ticks: 0, +step .. +range, .. -range, .. 0 degrees of bend (up, down, back)."""
    if not (0 < step_deg <= range_deg <= 45):
        raise ConfigError(f"need 0 < --step-deg <= --range-deg <= 45, got {step_deg}, {range_deg}")
    n = int(math.floor(range_deg / step_deg + 1e-9))
    up = [k * step_deg for k in range(n + 1)]
    degs = up + [d for d in reversed(up[:-1])] + [-d for d in up[1:]] + [-d for d in reversed(up[:-1])]
    return [int(zero + round(math.radians(d) * ticks_per_rad)) for d in degs]


def stage_steps(home: int, mm_per_tick: float, travel_mm: float, step_mm: float) -> list[int]:
    """Ticks: home, out to ``travel_mm`` in ``step_mm`` steps and back."""
    if not (0 < step_mm <= travel_mm):
        raise ConfigError(f"need 0 < --step-mm <= --travel-mm, got {step_mm}, {travel_mm}")
    n = int(math.floor(travel_mm / step_mm + 1e-9))
    mm = [k * step_mm for k in range(n + 1)]
    return [int(home + round(x / mm_per_tick)) for x in mm + mm[-2::-1]]


@dataclass(frozen=True)
class StageFit:
    """The stage's calibration from (ticks, mark reading) pairs."""

    mm_per_rev: float
    direction: int
    backlash_mm: float
    rms_mm: float
    n: int

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def fit_stage(ticks, pushed_mm, nominal_mm_per_rev: float) -> StageFit:
    """Least squares of ``pushed = a ticks + c + d s`` (s the approach direction): mm per rev,
    direction, backlash (0 when the stage moved one way only); ConfigError for a fit far from
    the nominal lead (a typing or unit mistake)."""
    t, y = np.asarray(ticks, float), np.asarray(pushed_mm, float)
    if len(t) < 3 or np.ptp(t) < 100:
        raise ConfigError("stage: need at least 3 readings over more than 100 ticks to fit the mm per revolution")
    s = approach_signs(t)
    both = bool(np.any(s > 0) and np.any(s < 0))
    A = np.column_stack([np.ones_like(t), t] + ([s] if both else []))
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    a = coef[1]
    mm_per_rev = abs(a) * servo_facts.SERVO.ticks_per_rev
    if not 0.2 * nominal_mm_per_rev <= mm_per_rev <= 5 * nominal_mm_per_rev:
        raise ConfigError(f"stage: the fit gives {mm_per_rev:.2f} mm per revolution, far from rig.toml's "
                          f"{nominal_mm_per_rev:g}; check the readings (mm) and their order")
    backlash = max(0.0, -2.0 * coef[2] * np.sign(a)) if both else 0.0
    rms = float(np.sqrt(np.mean((A @ coef - y) ** 2)))
    return StageFit(float(mm_per_rev), 1 if a > 0 else -1, float(backlash), rms, len(t))


class CameraCsv:
    """Measurements appended by a camera tool to ``path``: rows ``axis,step,value`` (degrees for
    a section, mm for the stage), waited for up to ``timeout_s`` each."""

    def __init__(self, path: str | Path, timeout_s: float = 60.0, poll_s: float = 0.1):
        self.path, self.timeout_s, self.poll_s = Path(path), timeout_s, poll_s

    def _rows(self) -> dict:
        if not self.path.is_file():
            return {}
        with open(self.path, newline="") as f:
            rows = list(csv.DictReader(f))
        if rows and not {"axis", "step", "value"} <= set(rows[0]):
            raise ConfigError(f"{self.path}: needs a header 'axis,step,value'")
        try:
            return {(r["axis"].strip(), int(r["step"])): float(r["value"]) for r in rows}
        except ValueError:
            raise ConfigError(f"{self.path}: step must be an integer and value a number in every row") from None

    def __call__(self, axis: str, step: int, of: int, ticks: int) -> float:
        t_end = time.monotonic() + self.timeout_s
        while True:
            got = self._rows().get((axis, step))
            if got is not None:
                return got
            if time.monotonic() > t_end:
                raise StopRun(f"no measurement for {axis} step {step} in {self.path} within {self.timeout_s:g} s", "camera")
            time.sleep(self.poll_s)


def _stepping_rig(rig: Rig, robot: Robot, plans: dict) -> Rig:
    """``rig`` with each section's angle limits widened to its stepping range (plus a margin)."""
    servos = []
    for s in rig.servos:
        ticks = plans.get(s.section)
        if ticks:
            lo, hi = max(0, min(ticks) - 8), min(servo_facts.max_tick(), max(ticks) + 8)
            s = replace(s, min_ticks=min(lo, s.zero_ticks - 1), max_ticks=max(hi, s.zero_ticks + 1))
        servos.append(s)
    return rig.with_changes(servos=tuple(servos))


def _go(bus, sid: int, goal: int, lo: int, hi: int, signed: bool) -> int:
    """Send ``goal`` (checked within [lo, hi]) and wait until the servo reads it; its reading."""
    if not lo <= goal <= hi:
        raise StopRun(f"calibration step {goal} ticks of servo {sid} is outside [{lo}, {hi}]", "limit", sid)
    kw = {"timeout_s": 0.1, "retries": 2}
    bus.write_field(sid, "goal_position", goal, **kw)
    t_end = time.monotonic() + SETTLE_TIMEOUT_S
    while True:
        raw = bus.read_field(sid, "present_position", **kw)
        pos = servo_facts.signed16(raw) if signed and bus.protocol == 1 else raw
        if abs(pos - goal) <= 1:
            return pos
        if time.monotonic() > t_end:
            raise StopRun(f"servo {sid} did not reach {goal} ticks within {SETTLE_TIMEOUT_S:g} s (at {pos})", "approach", sid)
        time.sleep(0.02)


def run_steps(bus, rig: Rig, robot: Robot, plans: dict, measure, log: RunLog | None = None, before_home=None) -> dict:
    """Step every axis of ``plans`` {'section1'|'section2'|'stage': [ticks]} in turn and
    ``measure(axis, step, of, ticks) -> value`` at each; returns {axis: (ticks, values)}. The
    stage is homed first where it stands (``before_home()`` is called before: the operator puts
    the tube at its 0 mark), so its steps count from its mark's 0."""
    log = log or RunLog(path=None)
    t0 = time.monotonic()
    rig = _stepping_rig(rig, robot, plans)
    connect_servos(bus, rig, log, lambda: time.monotonic() - t0)
    ids = list(rig.ids)
    torque_on(bus, rig, ids)
    if "stage" in plans:
        connect_stage(bus, rig, log, lambda: time.monotonic() - t0)
        if before_home is not None:
            before_home()
        home_stage(bus, rig)
    out = {}
    for axis, ticks in plans.items():
        if axis == "stage":
            sid, (lo, hi), signed = rig.stage.id, rig.stage.ticks_range, True
        else:
            servo = next(s for s in rig.servos if s.section == axis)
            sid, lo, hi, signed = servo.id, servo.min_ticks, servo.max_ticks, False
        # sections at ~10 rpm of the wheel (a step of a few degrees of bend takes a few 10 ms), the
        # stage at its own top speed
        motor = rig.stage.motor_rad_s(rig.stage.max_speed_mm_s) if axis == "stage" else 1.0
        bus.write_field(sid, "speed", servo_facts.speed_units(bus.protocol, motor), **connect_kw(rig))
        values = []
        for n, goal in enumerate(ticks):
            _go(bus, sid, goal, lo, hi, signed)
            values.append(float(measure(axis, n + 1, len(ticks), goal)))
            log.write({"event": "step", "axis": axis, "step": n + 1, "ticks": goal, "value": values[-1]})
        out[axis] = (list(ticks), values)
    return out


def calibrated_stage(rig: Rig, fit: StageFit) -> Rig:
    """``rig`` with the stage's lead, direction and backlash from ``fit``."""
    return rig.with_changes(stage=replace(rig.stage, mm_per_rev=round(fit.mm_per_rev, 6), direction=fit.direction,
                                          backlash_mm=round(fit.backlash_mm, 4)))
