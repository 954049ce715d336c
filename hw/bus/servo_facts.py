"""The servo facts as the bus uses them: control tables, speed units, multi-turn limits and the
load and position encodings of a servo model. The facts are data (``planner/data/servos/``, read
by :mod:`planner.model.servos`); this module only turns them into register values.

Both protocols' tables use the same *logical* names for what the executor needs
(``goal_position``, ``present_position``, ``min_position``/``max_position`` = CW/CCW angle limits in
P1, ``speed`` = moving speed (P1) / profile velocity (P2) ...), so code above this module does not
branch on the protocol for ordinary reads and writes.
"""

from __future__ import annotations

import math

from planner.model.servos import DEFAULT_SERVO, Field, ServoModel, servo_model

__all__ = ["Field", "SERVO", "ServoModel"]

SERVO = servo_model(DEFAULT_SERVO)
"""The rig's servo model: the two section servos and the insertion stage."""


def table(protocol: int, model: ServoModel = SERVO) -> dict[str, Field]:
    """The control table {logical name: Field} of ``model`` for ``protocol`` (1 or 2)."""
    return model.table(protocol)


def speed_units(protocol: int, motor_rad_s: float, model: ServoModel = SERVO) -> int:
    """Register value for a motor speed limit ``motor_rad_s`` (P1 moving speed / P2 profile
    velocity), at least 1 so that it never means 'unlimited' (0)."""
    rpm = motor_rad_s * 60 / (2 * math.pi)
    f = model.facts(protocol)
    return int(min(f.speed_max_units, max(1, round(rpm / f.speed_rpm_per_unit))))


def speed_ticks_per_s(protocol: int, units: int, model: ServoModel = SERVO) -> float:
    """Ticks/s for a speed register value; 0 = unlimited = the no-load speed at 12 V."""
    unit = model.facts(protocol).speed_rpm_per_unit
    rpm = model.no_load_rpm if units == 0 else min(units * unit, model.no_load_rpm)
    return rpm / 60 * model.ticks_per_rev


# ---- multi-turn (the insertion stage) and load ------------------------------------------------


def max_tick(model: ServoModel = SERVO) -> int:
    """The top of one turn's position range; P1 multi-turn mode sets both angle limits to it."""
    return model.tick_range[1]


def multi_turn_limit_ticks(protocol: int, model: ServoModel = SERVO) -> int:
    """Goals and positions of the multi-turn mode (P1) / extended position mode (P2) lie within
    +-this."""
    extra = model.facts(protocol).extra
    return extra["multi_turn_limit_ticks"] if protocol == 1 else extra["extended_limit_ticks"]


def multi_turn_offset_limit_ticks(model: ServoModel = SERVO) -> int:
    """Protocol 1.0 multi-turn offset register range, +- ticks."""
    return model.facts(1).extra["multi_turn_offset_limit_ticks"]


def extended_position_mode(model: ServoModel = SERVO) -> int:
    """Protocol 2.0 operating mode of multi-turn positioning (extended position)."""
    return model.facts(2).extra["extended_position_mode"]


def load_percent(protocol: int, raw: int) -> float:
    """Present load in % of the maximum torque, signed (+ = CCW / positive direction).
    P1: 0..1023 CCW and 1024..2047 CW (bit 10 = direction), 0.1 % per unit; P2: signed 0.1 %."""
    if protocol == 1:
        return (raw & 0x3FF) / 10.23 * (-1.0 if raw & 0x400 else 1.0)
    return (raw - 0x10000 if raw & 0x8000 else raw) / 10.0


def load_raw(protocol: int, percent: float) -> int:
    """Register value for a signed load ``percent`` (the inverse of :func:`load_percent`)."""
    if protocol == 1:
        v = min(1023, int(round(abs(percent) * 10.23)))
        return v | (0x400 if percent < 0 else 0)
    return int(round(percent * 10)) & 0xFFFF


def signed16(raw: int) -> int:
    """A 2-byte register read as two's complement (P1 multi-turn positions)."""
    return raw - 0x10000 if raw & 0x8000 else raw
