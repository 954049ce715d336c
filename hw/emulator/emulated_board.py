"""The espin sketch's own Dynamixel device on the OpenCM 9.04, emulated: the high-voltage output.

Same control table as the sketch (``hw/firmware/espin_passthrough``; addresses in :mod:`hw.rig.hv`):
PING, READ and WRITE at its ID, under either protocol; broadcasts and group instructions are the
servos' business and it ignores them. The output follows ``hv_on`` only while a valid pin is set
and the host keeps talking: after ``watchdog`` x 10 ms without any packet it switches off by
itself. :attr:`EmulatedBoard.hv_log` records every change of the driven output, (emulator clock
s, on), for the tests.
"""

from __future__ import annotations

from hw.bus import dynamixel as dx
from hw.emulator.emulated_servo import Reply, ServoFaults
from hw.rig import hv


class EmulatedBoard:
    """The OpenCM's HV output device. Not thread-safe; the Emulator holds a lock."""

    def __init__(self, board_id: int, protocol: int, now: float):
        self.protocol = protocol
        self.mem = bytearray(hv.BOARD_TABLE_SIZE)
        self.mem[0:2] = dx.le(hv.BOARD_MODEL, 2)
        self.mem[2] = hv.BOARD_FIRMWARE
        self.mem[3] = board_id
        self.mem[hv.ADDR_HV_PIN] = 255
        self.mem[hv.ADDR_WATCHDOG] = 50
        self.faults = ServoFaults()
        self.last_host_t = now
        self.hv_log: list[tuple[float, bool]] = []
        """Every change of the driven output: (emulator clock s, on)."""

    @property
    def id(self) -> int:
        return self.mem[3]

    def get(self, name: str) -> int:
        """Only what the shared answer code asks of a device: its status return level (always 2),
        its model number and firmware (PING under P2)."""
        return {"status_return_level": 2, "model_number": hv.BOARD_MODEL, "firmware": hv.BOARD_FIRMWARE}[name]

    # ---- the output ---------------------------------------------------------------------------
    def heard(self, now: float) -> None:
        """The host sent a packet (to anyone) at ``now``: the watchdog starts again."""
        self.update(now)
        self.last_host_t = now

    def update(self, now: float) -> None:
        """The driven output at ``now``: hv_on, a valid pin, and the host heard within the watchdog."""
        wd = self.mem[hv.ADDR_WATCHDOG] * 0.01
        on = bool(self.mem[hv.ADDR_HV_ON]) and self.mem[hv.ADDR_HV_PIN] in hv.ALLOWED_PINS
        if on and wd > 0 and now - self.last_host_t > wd:
            self.mem[hv.ADDR_HV_ON] = 0  # the sketch clears the request too: the host must ask again
            on, now = False, self.last_host_t + wd
        if bool(self.mem[hv.ADDR_HV_STATE]) != on:
            self.mem[hv.ADDR_HV_STATE] = int(on)
            self.hv_log.append((now, on))

    @property
    def hv_on(self) -> bool:
        return bool(self.mem[hv.ADDR_HV_STATE])

    # ---- instructions ---------------------------------------------------------------------------
    def read(self, address: int, length: int, now: float) -> tuple[int, bytes]:
        self.update(now)
        if length <= 0 or address + length > len(self.mem):
            return (0x08 if self.protocol == 1 else 0x04), b""
        return 0, bytes(self.mem[address:address + length])

    def write(self, address: int, data: bytes, now: float) -> int:
        """WRITE: only hv_pin (an allowed pin or 255), hv_on (0/1) and the watchdog are writable."""
        self.update(now)
        p1 = self.protocol == 1
        for i, b in enumerate(bytes(data)):
            a = address + i
            if a not in (hv.ADDR_HV_PIN, hv.ADDR_HV_ON, hv.ADDR_WATCHDOG):
                return 0x08 if p1 else 0x07  # range / access
            if (a == hv.ADDR_HV_PIN and b != 255 and b not in hv.ALLOWED_PINS) or (a == hv.ADDR_HV_ON and b > 1):
                return 0x08 if p1 else 0x06  # range / data limit
        self.mem[address:address + len(data)] = data
        self.update(now)
        return 0

    def status(self, code: int, params: bytes = b"") -> Reply | None:
        if self.faults.mute:
            return None
        return 0.0, dx.encode_status(self.protocol, self.id, code, params)

    def reboot(self) -> None:
        pass
