"""Tendon, motor and tick mapping for one section (the antagonistic pair on one motor wheel).

Bending a constant-length section by theta pulls the tendon at radius r_t by r_t * theta and
releases its antagonist by the same amount, so a single wheel of radius r_w turned by
phi = (r_t / r_w) * theta drives both. The servo reports phi in ticks (``ticks_per_rev`` per turn,
a fact of its model, :mod:`planner.model.servos`):

    ticks = zero_ticks + direction * round(gain * (r_t / r_w) * theta * ticks_per_rev / (2 pi))

:meth:`TickMap.for_robot` is the one place that formula is written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError
from planner.model.robot import Robot
from planner.model.servos import servo_model


def tendon_displacement_mm(robot: Robot, theta_rad):
    """Pull (mm) of the tendon on the positive side for a section bend ``theta_rad``; the antagonist
    is released by the same amount. Works elementwise on arrays."""
    return robot.tendon_radius_mm * np.asarray(theta_rad, float)


def motor_angle_rad(robot: Robot, theta_rad):
    """Wheel rotation (rad) that produces a section bend ``theta_rad``: phi = (r_t / r_w) theta."""
    return (robot.tendon_radius_mm / robot.wheel_radius_mm) * np.asarray(theta_rad, float)


def bend_rate_limit_rad_s(robot: Robot) -> float:
    """Largest section bend rate (rad/s) the motor's no-load speed allows."""
    return robot.motor_max_speed_rad_s * robot.wheel_radius_mm / robot.tendon_radius_mm


def bend_accel_limit_rad_s2(robot: Robot) -> float:
    return robot.motor_max_accel_rad_s2 * robot.wheel_radius_mm / robot.tendon_radius_mm


@dataclass(frozen=True)
class TickMap:
    """Bend angle (rad) <-> integer servo ticks for one section, after calibration."""

    ticks_per_rad: float
    """Ticks per radian of section bend, before the direction sign (> 0)."""
    zero_ticks: int = servo_model().zero_ticks
    """Servo reading with the section straight (default: the middle of the shipped servo's range)."""
    direction: int = 1
    """+1 if increasing ticks bends the section towards +theta, else -1."""
    backlash_ticks: float = 0.0
    """Dead band on reversal, ticks (compensated by the executor, not here)."""

    def __post_init__(self):
        if not (self.ticks_per_rad > 0 and math.isfinite(self.ticks_per_rad)):
            raise ConfigError(f"ticks_per_rad must be a positive number, got {self.ticks_per_rad!r}")
        if self.direction not in (1, -1):
            raise ConfigError(f"direction must be +1 or -1, got {self.direction!r}")

    @classmethod
    def for_robot(cls, robot: Robot, zero_ticks: int | None = None, direction: int = 1, gain: float = 1.0,
                  backlash_ticks: float = 0.0, wheel_radius_mm: float | None = None) -> TickMap:
        """The nominal map from the robot's tendon and wheel radii (``wheel_radius_mm``: a rig's
        measured one instead), scaled by a calibrated ``gain``; ``zero_ticks`` defaults to the
        middle of the robot's servo range."""
        r_w = robot.wheel_radius_mm if wheel_radius_mm is None else wheel_radius_mm
        zero = robot.servo_model.zero_ticks if zero_ticks is None else zero_ticks
        tpr = gain * (robot.tendon_radius_mm / r_w) * robot.ticks_per_rev / (2 * math.pi)
        return cls(ticks_per_rad=tpr, zero_ticks=int(zero), direction=int(direction), backlash_ticks=backlash_ticks)

    @property
    def bend_per_tick_rad(self) -> float:
        """Bend resolution of one tick, rad."""
        return 1.0 / self.ticks_per_rad

    def to_ticks(self, theta_rad) -> np.ndarray:
        """Integer ticks (int64 array, same shape) for bends ``theta_rad``; rounds to nearest."""
        t = np.asarray(theta_rad, float)
        return (self.zero_ticks + self.direction * np.rint(t * self.ticks_per_rad)).astype(np.int64)

    def to_bend(self, ticks) -> np.ndarray:
        """Bend (rad) for servo ``ticks`` (array-like)."""
        return self.direction * (np.asarray(ticks, float) - self.zero_ticks) / self.ticks_per_rad

    def quantise(self, theta_rad) -> np.ndarray:
        """The bend the servo will actually hold for a commanded ``theta_rad`` (after rounding)."""
        return self.to_bend(self.to_ticks(theta_rad))

    def to_dict(self) -> dict:
        return {"ticks_per_rad": self.ticks_per_rad, "zero_ticks": self.zero_ticks,
                "direction": self.direction, "backlash_ticks": self.backlash_ticks}


def default_tick_maps(robot: Robot) -> tuple[TickMap, ...]:
    """Nominal tick maps for every section (the servo's zero, positive direction), used by the
    planner when no rig calibration is given: one a section (2 or 3)."""
    return tuple(TickMap.for_robot(robot) for _ in robot.sections)
