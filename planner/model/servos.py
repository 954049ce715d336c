"""Servo facts as data, keyed by model: ``planner/data/servos/<model>.toml`` (tick range, zero,
ticks per turn, speed units, and the control table of each protocol's firmware with its model
number). The planner's tick limits, the nominal tick map, the rig, calibration, streaming and the
emulator read them here; a second servo model is a second data file.

One place maps ticks to the wheel's angle: :attr:`ServoModel.rad_per_tick`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from importlib.resources import files

from planner.core.errors import ConfigError
from planner.core.settings_file import tomllib

DEFAULT_SERVO = "mx28"
"""The servo model of the shipped robot and rig (the data file's stem)."""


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


@dataclass(frozen=True)
class ProtocolFacts:
    """What one protocol's firmware of a servo model reports and takes."""

    model_number: int
    """What the servo answers to a ping under this firmware."""
    table: dict[str, Field]
    """The control table, {logical name: Field}."""
    table_size: int
    """Bytes of control table (last address + size)."""
    speed_rpm_per_unit: float
    """One unit of the speed register (P1 moving speed, P2 profile velocity), rpm."""
    speed_max_units: int
    """Largest value of the speed register."""
    extra: dict[str, int]
    """Protocol-specific numbers (multi-turn limits, operating modes), by their data-file key."""


@dataclass(frozen=True)
class ServoModel:
    """One servo model's facts (see the module docstring)."""

    key: str
    """The data file's stem, e.g. 'mx28'."""
    name: str
    """As the maker writes it, e.g. 'MX-28' (for messages)."""
    ticks_per_rev: int
    """Encoder ticks per turn of the output wheel."""
    tick_range: tuple[int, int]
    """(min, max) position of one turn, ticks."""
    zero_ticks: int
    """The middle of the range: the nominal straight section, ticks."""
    no_load_rpm: float
    """Speed at 12 V with no load: what speed 0 ('no speed control') means, rpm."""
    return_delay_s_per_unit: float
    """One unit of the return-delay register, s."""
    protocols: dict[int, ProtocolFacts]
    """Protocol (1, 2) -> that firmware's facts."""

    @property
    def rad_per_tick(self) -> float:
        """The wheel's angle per tick, rad: the one place ticks map to angle."""
        return 2 * math.pi / self.ticks_per_rev

    @property
    def deg_per_tick(self) -> float:
        return math.degrees(self.rad_per_tick)

    def facts(self, protocol: int) -> ProtocolFacts:
        try:
            return self.protocols[protocol]
        except KeyError:
            raise ValueError(f"protocol must be one of {sorted(self.protocols)}, got {protocol!r}") from None

    def table(self, protocol: int) -> dict[str, Field]:
        """The control table {logical name: Field} for ``protocol``."""
        return self.facts(protocol).table

    def model_numbers(self) -> dict[int, int]:
        """Protocol -> the model number the servo reports under it."""
        return {p: f.model_number for p, f in self.protocols.items()}


def _protocol(d: dict) -> ProtocolFacts:
    fields = {n: Field(n, **v) for n, v in d.pop("table").items()}
    known = ("model_number", "table_size", "speed_rpm_per_unit", "speed_max_units")
    return ProtocolFacts(**{k: d.pop(k) for k in known}, table=fields, extra=d)


@cache
def servo_model(key: str = DEFAULT_SERVO) -> ServoModel:
    """The facts of servo model ``key`` (``planner/data/servos/<key>.toml``)."""
    path = files("planner") / "data" / "servos" / f"{key}.toml"
    if not path.is_file():
        raise ConfigError(f"no servo model {key!r} (no planner/data/servos/{key}.toml)")
    d = tomllib.loads(path.read_text())
    protocols = {int(k.removeprefix("protocol")): _protocol(dict(v))
                 for k, v in d.items() if k.startswith("protocol")}
    return ServoModel(key=key, name=d["name"], ticks_per_rev=d["ticks_per_rev"],
                      tick_range=(d["min_tick"], d["max_tick"]), zero_ticks=d["zero_tick"],
                      no_load_rpm=d["no_load_rpm_12v"], return_delay_s_per_unit=d["return_delay_s_per_unit"],
                      protocols=protocols)
