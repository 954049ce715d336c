"""The electrospinning high voltage: switched by the operator at espin's prompts, or by a digital
output of the OpenCM 9.04 that the espin sketch drives.

rig.toml ``[hv]``:

- ``mode = "manual"`` (default): at every change of the plan's ``jet`` column espin pauses and
  asks "switch the high voltage ON" / "OFF" (with ``--yes`` it only announces the change);
- ``mode = "output"``: the espin sketch answers as a small Dynamixel device of its own
  (``board_id``, default 200) whose control table drives one OpenCM pin (``pin``) into the HV
  supply's enable input (through an opto-coupler or relay: see docs/rig.md). espin writes the
  pin, switches it at the phase changes, reads every change back, and switches it off first thing
  in a safe stop. The sketch switches it off by itself when the host has been silent for
  ``watchdog_ms`` (a crashed or unplugged computer cannot leave the jet on).

The board's control table (the same in the sketch, hw/firmware/, and the emulator,
hw/emulator/emulated_board.py), one byte each unless said:

    0  model number (2, R) = BOARD_MODEL      2  firmware (R)      3  ID (R)
    10 hv_pin (RW, 255 = none)                11 hv_on (RW, 0/1)
    12 watchdog, 10 ms units (RW, 0 = off)    13 hv_state (R): the pin as driven now
"""

from __future__ import annotations

from dataclasses import dataclass

from planner.core.errors import ConfigError

HV_MODES = ("manual", "output")
BOARD_MODEL = 9040
"""Model number the espin sketch's own device reports (the OpenCM 9.04)."""
BOARD_FIRMWARE = 1
ADDR_HV_PIN, ADDR_HV_ON, ADDR_WATCHDOG, ADDR_HV_STATE = 10, 11, 12, 13
BOARD_TABLE_SIZE = 14
ALLOWED_PINS = tuple(range(2, 14))
"""OpenCM 9.04 header pins the sketch lets the host use as the HV output (D2..D13)."""


@dataclass(frozen=True)
class HvConfig:
    """rig.toml ``[hv]``: how the high voltage is switched."""

    mode: str = "manual"
    """'manual' (the operator, at espin's prompts) or 'output' (an OpenCM pin)."""
    board_id: int = 200
    """Dynamixel ID of the espin sketch's own device (mode 'output')."""
    pin: int = 9
    """OpenCM pin wired to the HV supply's enable input (mode 'output'), one of D2..D13."""
    watchdog_ms: int = 500
    """The sketch switches the output off after this long without a packet from the host, ms (0 = never)."""

    def __post_init__(self):
        if self.mode not in HV_MODES:
            raise ConfigError(f"rig.toml: 'hv.mode' = {self.mode!r}: choose from {', '.join(HV_MODES)}")
        if not isinstance(self.board_id, int) or not 0 <= self.board_id <= 252:
            raise ConfigError(f"rig.toml: 'hv.board_id' = {self.board_id!r} must be an integer in [0, 252]")
        if self.pin not in ALLOWED_PINS:
            raise ConfigError(f"rig.toml: 'hv.pin' = {self.pin!r} must be one of the OpenCM pins "
                              f"{ALLOWED_PINS[0]}..{ALLOWED_PINS[-1]} the espin sketch allows")
        if not isinstance(self.watchdog_ms, int) or not (self.watchdog_ms == 0 or 50 <= self.watchdog_ms <= 2550):
            raise ConfigError(f"rig.toml: 'hv.watchdog_ms' = {self.watchdog_ms!r} must be 0 (off) or 50..2550")

    @property
    def output(self) -> bool:
        return self.mode == "output"


def hv_from_dict(d: dict) -> HvConfig:
    """The [hv] table of rig.toml (ConfigError naming a bad key)."""
    unknown = sorted(set(d) - set(HvConfig.__dataclass_fields__))
    if unknown:
        raise ConfigError(f"rig.toml: unknown key(s) in [hv]: {', '.join(unknown)}; known: mode, board_id, pin, watchdog_ms")
    kw = dict(d)
    for k in ("board_id", "pin", "watchdog_ms"):
        if k in kw and (isinstance(kw[k], bool) or not isinstance(kw[k], int)):
            raise ConfigError(f"rig.toml: 'hv.{k}' must be an integer, got {kw[k]!r}")
    if "mode" in kw:
        kw["mode"] = str(kw["mode"])
    return HvConfig(**kw)


def hv_to_toml(h: HvConfig) -> list[str]:
    return ["[hv]", f'mode = "{h.mode}"', f"board_id = {h.board_id}", f"pin = {h.pin}", f"watchdog_ms = {h.watchdog_ms}"]
