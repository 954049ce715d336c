"""Fit each section's zero, gain, direction and backlash from (ticks, measured bend) pairs.

Model of one section (ticks commanded, theta the bend measured with a protractor)::

    theta = direction * (ticks - s * b / 2 - zero) / ticks_per_rad

where ``s`` = +1 when the pose was approached with increasing ticks and -1 with decreasing ticks,
and ``b`` the backlash (dead band) in ticks. It is linear in (1, ticks, s): ordinary least squares
on ``theta = a * ticks + c + d * s`` gives ``ticks_per_rad = 1/|a|``, ``direction = sign(a)``,
``zero = -c/a`` and ``b = -2 d/a``. The backlash is identifiable only when both approach
directions occur; otherwise it is reported as not measured and set to 0. The executor adds
``s * b / 2`` to every goal (``hw.run.setpoints.compensate_backlash``), the inverse of this model.

``gain`` in rig.toml is ``ticks_per_rad`` over the nominal ``(r_t / r_w) * ticks_per_rev / (2 pi)``.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hw.rig.rig import SECTIONS, Rig, ServoConfig
from planner.core.errors import ConfigError
from planner.model.robot import Robot


@dataclass(frozen=True)
class SectionFit:
    """Calibration of one section."""

    section: str
    """'section1' or 'section2'."""
    zero_ticks: int
    """Ticks with the section straight (rounded)."""
    direction: int
    """+1 if increasing ticks bends towards +theta."""
    ticks_per_rad: float
    """Fitted ticks per radian of bend (> 0)."""
    gain: float
    """ticks_per_rad / nominal ticks_per_rad."""
    backlash_ticks: float
    """Fitted dead band, ticks (0 when not measured)."""
    backlash_measured: bool
    """True when both approach directions were in the data."""
    rms_deg: float
    """RMS of the bend residuals, degrees."""
    n: int
    """Number of pairs used."""
    backlash_fit_ticks: float = 0.0
    """The least-squares backlash before clipping at 0 (negative: the pairs' order or approach
    column is probably wrong)."""

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def approach_signs(ticks) -> np.ndarray:
    """+1/-1 per sample: the direction the commanded ticks moved to reach it (the first sample
    takes the sign of the first move; pauses keep the previous sign)."""
    t = np.asarray(ticks, float)
    d = np.sign(np.diff(t))
    s = np.empty(len(t))
    first = next((x for x in d if x != 0), 1.0)
    s[0] = first
    for i, x in enumerate(d, start=1):
        s[i] = x if x != 0 else s[i - 1]
    return s


def fit_section(section: str, ticks, bend_rad, nominal_ticks_per_rad: float, approach=None) -> SectionFit:
    """Least-squares fit of one section from pairs ``ticks`` (N,) and measured ``bend_rad`` (N,).
    ``approach`` (N,) of +1/-1 overrides the directions inferred from the order of the ticks."""
    t = np.asarray(ticks, float)
    th = np.asarray(bend_rad, float)
    if t.shape != th.shape or t.ndim != 1:
        raise ConfigError(f"{section}: ticks and bend angles must be two equal-length lists")
    if len(t) < 3:
        raise ConfigError(f"{section}: need at least 3 (ticks, bend) pairs to fit zero and gain, got {len(t)}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(th))):
        raise ConfigError(f"{section}: ticks and bend angles must be finite numbers")
    if np.ptp(t) < 5:
        raise ConfigError(f"{section}: the ticks span only {np.ptp(t):.0f}; bend the section over its range")
    s = approach_signs(t) if approach is None else np.asarray(approach, float)
    both = bool(np.any(s > 0) and np.any(s < 0)) and len(t) >= 4
    cols = [np.ones_like(t), t] + ([s] if both else [])
    A = np.stack(cols, axis=1)
    coef, *_ = np.linalg.lstsq(A, th, rcond=None)
    c, a = coef[0], coef[1]
    d = coef[2] if both else 0.0
    if abs(a) < 1e-12:
        raise ConfigError(f"{section}: the measured bend does not change with the ticks; check the pairs")
    tpr = 1.0 / abs(a)
    gain = tpr / nominal_ticks_per_rad
    if not 0.2 <= gain <= 5.0:
        raise ConfigError(f"{section}: the fit gives {tpr:.1f} ticks/rad, {gain:.2f} x the nominal "
                          f"{nominal_ticks_per_rad:.1f}; check the units (degrees) and the pairs")
    zero = -c / a
    raw = -2.0 * d / a if both else 0.0
    backlash = max(0.0, raw)
    rms = float(np.sqrt(np.mean((A @ coef - th) ** 2)))
    return SectionFit(section, int(round(zero)), 1 if a > 0 else -1, float(tpr), float(gain), float(backlash),
                      both, math.degrees(rms), len(t), float(raw))


def read_pairs_csv(path: str | Path) -> dict[str, tuple[list[float], list[float], list[float] | None]]:
    """CSV with a header ``section,ticks,bend_deg[,approach]`` -> {section: (ticks, bend_rad, approach)}."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"calibration CSV not found: {p}")
    out: dict[str, list] = {}
    with open(p, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows or not {"section", "ticks", "bend_deg"} <= set(rows[0]):
        raise ConfigError(f"{p}: needs a header 'section,ticks,bend_deg' (optional 'approach' = +1/-1)")
    for n, r in enumerate(rows, start=2):
        sec = r["section"].strip()
        if sec not in SECTIONS:
            raise ConfigError(f"{p}:{n}: section must be section1 or section2 (or section3), got {sec!r}")
        try:
            tk, deg = float(r["ticks"]), float(r["bend_deg"])
            ap = float(r["approach"]) if r.get("approach") not in (None, "") else None
        except ValueError:
            raise ConfigError(f"{p}:{n}: ticks and bend_deg must be numbers, got {r['ticks']!r}, {r['bend_deg']!r}") from None
        out.setdefault(sec, [[], [], []])
        out[sec][0].append(tk)
        out[sec][1].append(math.radians(deg))
        out[sec][2].append(ap)
    return {k: (v[0], v[1], None if any(a is None for a in v[2]) else v[2]) for k, v in out.items()}


def parse_pair_line(line: str) -> tuple[float, float] | None:
    """'2100 15.5' or '2100, 15.5' -> (ticks, bend_deg); '' -> None; ConfigError otherwise."""
    text = line.replace(",", " ").split()
    if not text:
        return None
    try:
        if len(text) != 2:
            raise ValueError
        return float(text[0]), float(text[1])
    except ValueError:
        raise ConfigError(f"expected 'TICKS BEND_DEG' (two numbers), got {line.strip()!r}") from None


def calibrated_rig(rig: Rig, robot: Robot, fits: dict[str, SectionFit]) -> Rig:
    """``rig`` with the fitted sections replaced, tick limits set to the robot's bend limits plus
    half the backlash (so compensated goals fit), and the robot hash of ``robot``."""
    servos = []
    tick_lo, tick_hi = robot.servo_model.tick_range
    for k, servo in enumerate(rig.servos):
        f = fits.get(servo.section)
        if f is None:
            servos.append(servo)
            continue
        span = robot.sections[k].bend_limit_rad * f.ticks_per_rad + f.backlash_ticks / 2
        lo = max(tick_lo, int(math.floor(f.zero_ticks - span)) - 1)
        hi = min(tick_hi, int(math.ceil(f.zero_ticks + span)) + 1)
        servos.append(ServoConfig(servo.section, servo.id, f.zero_ticks, f.direction, round(f.gain, 6),
                                  round(f.backlash_ticks, 3), lo, hi))
    return rig.with_changes(servos=tuple(servos), robot_sha256=robot.sha256)
