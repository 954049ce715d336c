"""Switching the high voltage at the plan's jet phases during a run (rig.toml ``[hv]``, :mod:`hw.rig.hv`).

- manual: the operator is asked "switch the high voltage ON/OFF" and the run waits; with
  ``--yes`` nobody can answer, so the change is only announced on the terminal and logged
  (a rig that must switch unattended uses the output mode);
- output: espin writes the espin board's ``hv_on`` and reads ``hv_state`` back; a board that does
  not confirm is a fault. Connecting sets the pin and the watchdog, and the output off.

Every change is a ``jet`` record in the log: time, on/off, how (prompt, announce, output), where.
In a safe stop :meth:`HvSwitch.stop` switches the output off (or tells the operator to).
"""

from __future__ import annotations

from hw.bus import dynamixel as dx
from hw.bus.bus import Bus
from hw.errors import BusChecksumError, BusTimeout, StopRun
from hw.rig import hv
from hw.rig.hv import HvConfig
from planner.core.errors import HardwareError


class HvSwitch:
    """The high voltage of one run: ``cfg`` from the rig, ``operator`` (:class:`hw.run.operator.Operator`)
    for the manual mode, ``yes`` = unattended, ``log`` and ``now()`` for the records."""

    def __init__(self, cfg: HvConfig, operator, yes: bool, log, now):
        self.cfg, self.operator, self.yes, self.log, self.now = cfg, operator, yes, log, now
        self.on = False
        """What the high voltage is (or was asked to be) now."""
        self.bus: Bus | None = None
        self.changes = 0

    # ---- the board (output mode) ------------------------------------------------------------------
    def connect(self, bus: Bus, timeout_s: float) -> None:
        """Find the espin board, set its pin and watchdog, and the output off (output mode only)."""
        if not self.cfg.output:
            return
        b, kw = self.cfg.board_id, {"timeout_s": max(0.05, timeout_s), "retries": 2}
        try:
            (st,) = bus.transact(b, dx.PING, b"", **kw)
            model = dx.from_le(bus.read(b, 0, 2, **kw))
        except (BusTimeout, BusChecksumError):
            raise StopRun(f"the espin board (ID {b}, the high-voltage output of {self.cfg.mode} mode) does not answer; "
                          "flash the espin sketch (hw/firmware/) or set hv.mode = \"manual\" in rig.toml", "hv") from None
        if model != hv.BOARD_MODEL:
            raise StopRun(f"ID {b} is model {model}, not the espin board ({hv.BOARD_MODEL}); check hv.board_id", "hv")
        bus.write(b, hv.ADDR_WATCHDOG, bytes((self.cfg.watchdog_ms // 10,)), **kw)
        bus.write(b, hv.ADDR_HV_PIN, bytes((self.cfg.pin,)), **kw)
        self.bus = bus
        self._write(False)
        self.log.write({"event": "hv_board", "t_s": self.now(), "id": b, "pin": self.cfg.pin,
                        "watchdog_ms": self.cfg.watchdog_ms})

    def _write(self, on: bool) -> None:
        """Drive the output and read it back; StopRun if the board does not confirm."""
        kw = {"timeout_s": 0.05, "retries": 1}
        b = self.cfg.board_id
        try:
            self.bus.write(b, hv.ADDR_HV_ON, bytes((int(on),)), **kw)
            state = self.bus.read(b, hv.ADDR_HV_STATE, 1, **kw)[0]
        except (BusTimeout, BusChecksumError, HardwareError) as e:
            raise StopRun(f"the espin board did not switch the high voltage {'on' if on else 'off'} ({e})", "hv") from None
        if bool(state) != on:
            raise StopRun(f"the espin board reports the high-voltage output {'on' if state else 'off'} after it was told "
                          f"{'on' if on else 'off'}; check the pin (hv.pin = {self.cfg.pin})", "hv")

    # ---- phases ----------------------------------------------------------------------------------
    def set(self, on: bool, where: str) -> None:
        """Make the high voltage ``on`` (nothing if it is already); ``where``: the phase that begins."""
        if on == self.on:
            return
        if self.cfg.output:
            self._write(on)
            how = "output"
        elif self.yes:
            self.operator.announce(f"switch the high voltage {'ON' if on else 'OFF'} now: "
                                   f"{'the jet phase begins' if on else 'the jet phase is over; next'}: {where} "
                                   "(unattended run: nobody was asked)")
            how = "announce"
        else:
            self.operator.high_voltage(on, where)
            how = "prompt"
        self.on = on
        self.changes += 1
        self.log.write({"event": "jet", "t_s": self.now(), "on": on, "via": how, "where": where})

    def stop(self) -> str:
        """In a safe stop: the output off (output mode), or what the operator must do. Never raises."""
        if self.cfg.output and self.bus is not None:
            try:
                self._write(False)
                self.on = False
                self.log.write({"event": "jet", "t_s": self.now(), "on": False, "via": "output", "where": "safe stop"})
                return "high voltage off"
            except StopRun as e:
                return f"could not switch the high voltage off ({e}): SWITCH IT OFF AT THE SUPPLY"
        return "switch the high voltage OFF" if self.on else ""
