"""The OpenCM sketch (hw/firmware/espin_passthrough) compiled on the host with a shim of the few
Arduino calls it makes (tests/firmware/): its packet handling against the packets of
hw/bus/dynamixel.py and the answers of the emulated board (hw/emulator/emulated_board.py). This
checks the sketch's logic (pass-through, the board's table, the watchdog); the board's UARTs, USB and
direction pin can only be checked on an OpenCM."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from hw.bus import dynamixel as dx
from hw.emulator.emulated_board import EmulatedBoard
from hw.emulator.emulated_servo import answer
from hw.rig import hv

HERE = Path(__file__).parent / "firmware"
pytestmark = pytest.mark.skipif(shutil.which("g++") is None, reason="needs g++ to compile the sketch on the host")


@pytest.fixture(scope="module")
def sketch(tmp_path_factory):
    exe = tmp_path_factory.mktemp("fw") / "harness"
    subprocess.run(["g++", "-std=c++17", "-Wall", "-Werror", "-o", str(exe), str(HERE / "harness.cpp")], check=True,
                   capture_output=True)
    return exe


class Board:
    """The compiled sketch, fed one command at a time."""

    def __init__(self, exe):
        self.p = subprocess.Popen([str(exe)], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def send(self, cmd: str) -> tuple[bytes, bytes, list[int]]:
        """(bytes to USB, bytes to the servo bus, pins driven HIGH) after ``cmd``."""
        self.p.stdin.write(cmd + "\n")
        self.p.stdin.flush()
        u, s, pins = (self.p.stdout.readline().split() for _ in range(3))
        return bytes.fromhex(u[1] if len(u) > 1 else ""), bytes.fromhex(s[1] if len(s) > 1 else ""), [int(x) for x in pins[1:]]

    def host(self, pkt: bytes):
        return self.send("H " + pkt.hex())

    def close(self):
        self.p.stdin.close()
        self.p.wait(timeout=5)


def _emulated_reply(protocol: int, pkt: bytes, board: EmulatedBoard, now: float) -> bytes:
    (p,) = dx.PacketParser(protocol).feed(pkt)
    return b"".join(d for _, d in answer({board.id: board}, protocol, p, now))


@pytest.mark.parametrize("protocol", [1, 2])
def test_the_sketch_answers_for_the_board_as_the_emulator_does(sketch, protocol):
    b = Board(sketch)
    emu = EmulatedBoard(200, protocol, 0.0)
    try:
        for inst, params in ((dx.PING, b""), (dx.READ, dx.read_params(protocol, 0, 4)),
                             (dx.WRITE, dx.write_params(protocol, hv.ADDR_HV_PIN, b"\x09")),
                             (dx.WRITE, dx.write_params(protocol, hv.ADDR_HV_ON, b"\x01")),
                             (dx.READ, dx.read_params(protocol, hv.ADDR_HV_STATE, 1)),
                             (dx.WRITE, dx.write_params(protocol, hv.ADDR_HV_PIN, b"\x1c")),  # pin 28: refused
                             (dx.WRITE, dx.write_params(protocol, 0, b"\x01"))):  # the model number: read-only
            pkt = dx.encode_instruction(protocol, 200, inst, params)
            usb, bus, pins = b.host(pkt)
            assert usb == _emulated_reply(protocol, pkt, emu, 0.0) and bus == b""  # answered here, not forwarded
        assert pins == [9]  # the HV output is driven
    finally:
        b.close()


def test_the_sketch_passes_servo_traffic_through_and_the_watchdog_drops_the_output(sketch):
    b = Board(sketch)
    try:
        for cmd in (dx.write_params(1, hv.ADDR_HV_PIN, b"\x09"), dx.write_params(1, hv.ADDR_HV_ON, b"\x01")):
            b.host(dx.encode_instruction(1, 200, dx.WRITE, cmd))
        sync = dx.encode_instruction(1, dx.BROADCAST_ID, dx.SYNC_WRITE, dx.sync_write_params(1, 30, 2, {1: 2048, 3: -500}))
        usb, bus, pins = b.host(sync)
        assert usb == b"" and bus == sync and pins == [9]  # unchanged to the servos
        status = dx.encode_status(1, 3, 0, b"\x0c\xfe")
        usb, bus, _ = b.send("B " + status.hex())
        assert usb == status and bus == b""  # and their answers unchanged to the host
        assert b.send("T 400")[2] == [9]  # 400 ms of silence: still on
        assert b.send("T 200")[2] == []  # 600 ms: off by itself
        usb, _, _ = b.host(dx.encode_instruction(1, 200, dx.READ, dx.read_params(1, hv.ADDR_HV_ON, 3)))
        assert dx.as_status(dx.PacketParser(1).feed(usb)[0]).params == bytes((0, 50, 0))  # hv_on cleared too
        bad = bytearray(dx.encode_instruction(1, 200, dx.PING))
        bad[-1] ^= 0xFF  # a corrupted packet is not the board's to answer
        usb, bus, _ = b.host(bytes(bad))
        assert usb == b"" and bus == bytes(bad)
    finally:
        b.close()
