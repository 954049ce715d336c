"""MX-28 control tables for Protocol 1.0 (model 29) and 2.0 firmware (model 30), from the ROBOTIS
e-manual (MX-28 / MX-28 2.0 pages). Addresses, sizes, access and factory defaults.

Both tables use the same *logical* names for what the executor needs (``goal_position``,
``present_position``, ``min_position``/``max_position`` = CW/CCW angle limits in P1,
``speed`` = moving speed (P1) / profile velocity (P2) ...), so code above this module does not
branch on the protocol for ordinary reads and writes.
"""

from __future__ import annotations

from dataclasses import dataclass

MODEL_NUMBER = {1: 29, 2: 30}
"""Model number the MX-28 reports under each protocol's firmware."""
TICKS_PER_REV = 4096
MAX_TICK = 4095
NO_LOAD_RPM_12V = 55.0
P1_SPEED_RPM_PER_UNIT = 0.114
"""P1 moving speed unit (joint mode); 0 means 'as fast as possible, no speed control'."""
P2_VELOCITY_RPM_PER_UNIT = 0.229
"""P2 velocity / profile velocity unit; profile velocity 0 means 'no limit'."""
RETURN_DELAY_S_PER_UNIT = 2e-6

# Baud rate register values -> bps.
P1_BAUD = {1: 1_000_000, 3: 500_000, 4: 400_000, 7: 250_000, 9: 200_000, 16: 117_647, 34: 57_143,
           103: 19_231, 207: 9_615, 250: 2_250_000, 251: 2_500_000, 252: 3_000_000}
P2_BAUD = {0: 9_600, 1: 57_600, 2: 115_200, 3: 1_000_000, 4: 2_000_000, 5: 3_000_000, 6: 4_000_000,
           7: 4_500_000}


@dataclass(frozen=True)
class Field:
    """One control-table entry."""

    name: str
    """Logical name (shared across protocols where the meaning is the same)."""
    address: int
    """Byte address in the control table."""
    size: int
    """1, 2 or 4 bytes, little endian."""
    access: str
    """'R' or 'RW'."""
    default: int = 0
    """Factory default (power-on value for RAM)."""
    eeprom: bool = False
    """Stored in EEPROM (P2: writable only with torque off)."""
    signed: bool = False
    """Two's complement value."""


def _t(*rows) -> dict[str, Field]:
    return {r[0]: Field(*r) for r in rows}


P1_TABLE = _t(
    # name, address, size, access, default, eeprom
    ("model_number", 0, 2, "R", 29, True),
    ("firmware", 2, 1, "R", 30, True),
    ("id", 3, 1, "RW", 1, True),
    ("baud", 4, 1, "RW", 34, True),
    ("return_delay", 5, 1, "RW", 250, True),
    ("min_position", 6, 2, "RW", 0, True),  # CW angle limit
    ("max_position", 8, 2, "RW", 4095, True),  # CCW angle limit
    ("temperature_limit", 11, 1, "RW", 80, True),
    ("min_voltage", 12, 1, "RW", 60, True),
    ("max_voltage", 13, 1, "RW", 160, True),
    ("max_torque", 14, 2, "RW", 1023, True),
    ("status_return_level", 16, 1, "RW", 2, True),
    ("alarm_led", 17, 1, "RW", 36, True),
    ("shutdown", 18, 1, "RW", 36, True),
    ("multi_turn_offset", 20, 2, "RW", 0, True, True),
    ("resolution_divider", 22, 1, "RW", 1, True),
    ("torque_enable", 24, 1, "RW", 0),
    ("led", 25, 1, "RW", 0),
    ("d_gain", 26, 1, "RW", 0),
    ("i_gain", 27, 1, "RW", 0),
    ("p_gain", 28, 1, "RW", 32),
    ("goal_position", 30, 2, "RW", 0),
    ("speed", 32, 2, "RW", 0),  # moving speed
    ("torque_limit", 34, 2, "RW", 1023),
    ("present_position", 36, 2, "R", 0),
    ("present_speed", 38, 2, "R", 0),
    ("present_load", 40, 2, "R", 0),
    ("present_voltage", 42, 1, "R", 120),
    ("present_temperature", 43, 1, "R", 32),
    ("registered", 44, 1, "R", 0),
    ("moving", 46, 1, "R", 0),
    ("lock", 47, 1, "RW", 0),
    ("punch", 48, 2, "RW", 0),
    ("realtime_tick", 50, 2, "R", 0),
    ("goal_acceleration", 73, 1, "RW", 0),
)

P2_TABLE = _t(
    ("model_number", 0, 2, "R", 30, True),
    ("model_information", 2, 4, "R", 0, True),
    ("firmware", 6, 1, "R", 45, True),
    ("id", 7, 1, "RW", 1, True),
    ("baud", 8, 1, "RW", 1, True),
    ("return_delay", 9, 1, "RW", 250, True),
    ("drive_mode", 10, 1, "RW", 0, True),
    ("operating_mode", 11, 1, "RW", 3, True),
    ("secondary_id", 12, 1, "RW", 255, True),
    ("protocol_type", 13, 1, "RW", 2, True),
    ("homing_offset", 20, 4, "RW", 0, True, True),
    ("moving_threshold", 24, 4, "RW", 10, True),
    ("temperature_limit", 31, 1, "RW", 80, True),
    ("max_voltage", 32, 2, "RW", 160, True),
    ("min_voltage", 34, 2, "RW", 95, True),
    ("pwm_limit", 36, 2, "RW", 885, True),
    ("acceleration_limit", 40, 4, "RW", 32767, True),
    ("velocity_limit", 44, 4, "RW", 230, True),
    ("max_position", 48, 4, "RW", 4095, True),
    ("min_position", 52, 4, "RW", 0, True),
    ("shutdown", 63, 1, "RW", 52, True),
    ("torque_enable", 64, 1, "RW", 0),
    ("led", 65, 1, "RW", 0),
    ("status_return_level", 68, 1, "RW", 2),
    ("registered_instruction", 69, 1, "R", 0),
    ("hardware_error", 70, 1, "R", 0),
    ("velocity_i_gain", 76, 2, "RW", 1920),
    ("velocity_p_gain", 78, 2, "RW", 100),
    ("position_d_gain", 80, 2, "RW", 0),
    ("position_i_gain", 82, 2, "RW", 0),
    ("position_p_gain", 84, 2, "RW", 850),
    ("bus_watchdog", 98, 1, "RW", 0),
    ("goal_pwm", 100, 2, "RW", 885),  # the torque cap of P2 (there is no 'torque limit')
    ("goal_velocity", 104, 4, "RW", 0, False, True),
    ("profile_acceleration", 108, 4, "RW", 0),
    ("speed", 112, 4, "RW", 0),  # profile velocity
    ("goal_position", 116, 4, "RW", 0, False, True),
    ("realtime_tick", 120, 2, "R", 0),
    ("moving", 122, 1, "R", 0),
    ("moving_status", 123, 1, "R", 0),
    ("present_pwm", 124, 2, "R", 0, False, True),
    ("present_load", 126, 2, "R", 0, False, True),
    ("present_velocity", 128, 4, "R", 0, False, True),
    ("present_position", 132, 4, "R", 0, False, True),
    ("present_voltage", 144, 2, "R", 120),
    ("present_temperature", 146, 1, "R", 32),
)

TABLES = {1: P1_TABLE, 2: P2_TABLE}
TABLE_SIZE = {1: 74, 2: 147}
"""Bytes of control table the emulator keeps (last address + size)."""


def table(protocol: int) -> dict[str, Field]:
    """The control table {logical name: Field} for ``protocol`` (1 or 2)."""
    try:
        return TABLES[protocol]
    except KeyError:
        raise ValueError(f"protocol must be 1 or 2, got {protocol!r}") from None


def speed_units(protocol: int, motor_rad_s: float) -> int:
    """Register value for a motor speed limit ``motor_rad_s`` (P1 moving speed / P2 profile
    velocity), at least 1 so that it never means 'unlimited' (0)."""
    rpm = motor_rad_s * 60 / (2 * 3.141592653589793)
    unit = P1_SPEED_RPM_PER_UNIT if protocol == 1 else P2_VELOCITY_RPM_PER_UNIT
    hi = 1023 if protocol == 1 else 32767
    return int(min(hi, max(1, round(rpm / unit))))


def speed_ticks_per_s(protocol: int, units: int) -> float:
    """Ticks/s for a speed register value; 0 = unlimited = the no-load speed at 12 V."""
    unit = P1_SPEED_RPM_PER_UNIT if protocol == 1 else P2_VELOCITY_RPM_PER_UNIT
    rpm = NO_LOAD_RPM_12V if units == 0 else min(units * unit, NO_LOAD_RPM_12V)
    return rpm / 60 * TICKS_PER_REV


def baud_code(protocol: int, bps: int) -> int | None:
    """Baud register value for ``bps`` (None if the MX-28 has no such rate)."""
    codes = P1_BAUD if protocol == 1 else P2_BAUD
    return next((c for c, b in codes.items() if abs(b - bps) <= 0.03 * bps), None)


# ---- multi-turn (the insertion stage) and load ------------------------------------------------
MULTI_TURN_LIMIT_TICKS = 28672
"""Protocol 1.0 multi-turn mode (both angle limits 4095): goals and positions within +-this."""
P1_MULTI_TURN_OFFSET_LIMIT = 24576
"""Protocol 1.0 multi-turn offset register range, +- ticks."""
P2_POSITION_MODE = 3
P2_EXTENDED_POSITION_MODE = 4
"""Protocol 2.0 operating modes: position (one turn) and extended position (multi-turn)."""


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
