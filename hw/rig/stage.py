"""The motorised insertion stage: a third MX-28 in multi-turn mode pushing the rigid tube through a
lead screw or a rack, and the conversions between its ticks and the tube's depth.

Coordinates. The plan's ``depth_mm`` is where the robot's base is along the entry axis; the
stage knows only how far it has pushed the tube since *home*, the position in which the tube's
mark reads 0 (the needle at the entry, where an insertion starts: the plan's first insertion
depth). So ``pushed_mm = depth_mm - home_depth_mm`` and::

    ticks = home_ticks + direction * round(pushed_mm * ticks_per_rev / mm_per_rev)

Homing (``homing = "mark"``): the operator sets the tube at its home mark and espin writes the
servo's multi-turn offset (P1, address 20) / homing offset (P2, address 20) so that the servo
reads ``home_ticks`` there; the reading stays valid while the servo keeps power and torque,
which is how a later ``espin execute --retract`` can trust it. After a power cycle (torque off)
the stage must be homed again.

A slip of the tube in its clamp does not show on the servo's encoder: the executor detects a
stage that stops following its goal (tracking error) or pushes too hard (load), not a slip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hw.bus import servo_facts
from planner.core.errors import ConfigError

HOMING_MODES = ("mark",)
"""How the stage finds home: 'mark' = the operator sets the tube at its 0 mark and confirms."""


@dataclass(frozen=True)
class StageConfig:
    """The insertion stage of rig.toml ``[stage]``. Lengths mm, speeds mm/s."""

    id: int = 3
    """Dynamixel ID of the stage's MX-28 (multi-turn mode)."""
    mm_per_rev: float = 40.0
    """Tube advance per servo revolution (lead screw lead, or the pinion's circumference), mm."""
    direction: int = 1
    """+1 if increasing ticks push the tube in, else -1."""
    home_ticks: int = 0
    """What the servo reads at home once homed (espin writes the offset), ticks."""
    min_mm: float = -5.0
    """Travel limit behind home (pushed mm; negative = the tube further out than its 0 mark)."""
    max_mm: float = 200.0
    """Travel limit ahead of home, pushed mm."""
    max_speed_mm_s: float = 10.0
    """Fastest tube speed the executor commands (also the servo's speed cap), mm/s."""
    tracking_tolerance_mm: float = 1.0
    """Largest |measured - commanded| depth (beyond what the speed cap explains) before the run stops, mm."""
    load_limit_percent: float = 40.0
    """Largest |present load| before the run stops (stalled or obstructed), % of the maximum torque."""
    homing: str = "mark"
    """How home is found (see :data:`HOMING_MODES`)."""
    backlash_mm: float = 0.0
    """Dead band on reversal, mm (measured by ``espin calibrate --step``; reported, not compensated)."""

    def __post_init__(self):
        w = "rig.toml: 'stage."
        if not isinstance(self.id, int) or isinstance(self.id, bool) or not 0 <= self.id <= 252:
            raise ConfigError(f"{w}id' = {self.id!r} must be an integer in [0, 252]")
        if self.direction not in (1, -1):
            raise ConfigError(f"{w}direction' = {self.direction!r} must be +1 or -1")
        if self.homing not in HOMING_MODES:
            raise ConfigError(f"{w}homing' = {self.homing!r}: choose from {', '.join(HOMING_MODES)}")
        for key, v, lo, hi in (("mm_per_rev", self.mm_per_rev, 0.5, 500.0), ("max_speed_mm_s", self.max_speed_mm_s, 0.1, 200.0),
                               ("tracking_tolerance_mm", self.tracking_tolerance_mm, 0.05, 50.0),
                               ("load_limit_percent", self.load_limit_percent, 1.0, 100.0),
                               ("backlash_mm", self.backlash_mm, 0.0, 10.0)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"{w}{key}' = {v!r} is outside the allowed range [{lo}, {hi}]")
        if not (math.isfinite(self.min_mm) and math.isfinite(self.max_mm) and self.min_mm <= 0 < self.max_mm):
            raise ConfigError(f"{w}min_mm' and 'max_mm' need min_mm <= 0 < max_mm (home is 0), got {self.min_mm}, {self.max_mm}")
        lo, hi = self.ticks_range
        lim = servo_facts.multi_turn_limit_ticks(1)  # the narrower of the two protocols' ranges
        if lo < -lim or hi > lim:
            raise ConfigError(f"rig.toml: [stage] the travel {self.min_mm:g}..{self.max_mm:g} mm at {self.mm_per_rev:g} mm/rev needs "
                              f"ticks {lo}..{hi}, beyond the {servo_facts.SERVO.name}'s multi-turn range +-{lim}; "
                              "shorten the travel, move home_ticks, or use a coarser lead")

    # ---- conversions --------------------------------------------------------------------------
    @property
    def mm_per_tick(self) -> float:
        return self.mm_per_rev / servo_facts.SERVO.ticks_per_rev

    def ticks(self, pushed_mm) -> np.ndarray:
        """Integer servo ticks (int64, same shape) for ``pushed_mm`` ahead of home."""
        return (self.home_ticks + self.direction * np.rint(np.asarray(pushed_mm, float) / self.mm_per_tick)).astype(np.int64)

    def pushed_mm(self, ticks) -> np.ndarray:
        """How far ahead of home (mm) the tube is at servo ``ticks``."""
        return self.direction * (np.asarray(ticks, float) - self.home_ticks) * self.mm_per_tick

    @property
    def ticks_range(self) -> tuple[int, int]:
        """(lowest, highest) ticks of the travel limits."""
        a, b = int(self.ticks(self.min_mm)), int(self.ticks(self.max_mm))
        return min(a, b), max(a, b)

    @property
    def tolerance_ticks(self) -> int:
        return max(1, int(math.ceil(self.tracking_tolerance_mm / self.mm_per_tick)))

    def motor_rad_s(self, speed_mm_s: float) -> float:
        """Servo shaft speed for a tube speed, rad/s."""
        return speed_mm_s / self.mm_per_rev * 2 * math.pi


def mm_text(x: float) -> str:
    """'26' for 26.0, '26.5' for 26.5: what a person reads off a scale."""
    r = round(float(x), 1)
    return f"{r:.0f}" if abs(r - round(r)) < 1e-9 else f"{r:.1f}"


def stage_from_dict(d: dict) -> StageConfig:
    """The [stage] table of rig.toml (ConfigError naming a bad key)."""
    known = {f for f in StageConfig.__dataclass_fields__}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ConfigError(f"rig.toml: unknown key(s) in [stage]: {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    kw = {}
    for k, v in d.items():
        default = getattr(StageConfig, k)
        if isinstance(default, str):
            kw[k] = str(v)
        elif isinstance(default, int) and not isinstance(v, bool) and isinstance(v, (int, float)) and int(v) == v:
            kw[k] = int(v)
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            kw[k] = float(v) if isinstance(default, float) else v
        else:
            raise ConfigError(f"rig.toml: 'stage.{k}' must be a number, got {v!r}")
    return StageConfig(**kw)


def stage_to_toml(s: StageConfig) -> list[str]:
    """The [stage] table's lines (read back by :func:`stage_from_dict` to an equal StageConfig)."""
    return ["[stage]", f"id = {s.id}", f"mm_per_rev = {float(s.mm_per_rev)!r}", f"direction = {s.direction}",
            f"home_ticks = {s.home_ticks}", f"min_mm = {float(s.min_mm)!r}", f"max_mm = {float(s.max_mm)!r}",
            f"max_speed_mm_s = {float(s.max_speed_mm_s)!r}", f"tracking_tolerance_mm = {float(s.tracking_tolerance_mm)!r}",
            f"load_limit_percent = {float(s.load_limit_percent)!r}", f'homing = "{s.homing}"',
            f"backlash_mm = {float(s.backlash_mm)!r}"]
