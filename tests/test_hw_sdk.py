"""ROBOTIS's own dynamixel-sdk as an independent client of our emulator (real pty, no mocks):
if our emulator and our driver shared a misreading of the protocol, the SDK would disagree."""

from __future__ import annotations

import time

import pytest

from hw.emulator.emulator import Emulator

sdk = pytest.importorskip("dynamixel_sdk")


EMULATOR_LATENCY_MS = 100
"""The SDK's packet timeout is twice its USB latency timer plus 2 ms (34 ms at its default 16 ms):
raised to ~200 ms for the emulator, which shares this machine's CPUs and can be paused for tens of
ms (tests/hw_runs.py); a silent servo still times out."""


@pytest.fixture(autouse=True)
def _patient_sdk(monkeypatch):
    monkeypatch.setattr(sdk.port_handler, "LATENCY_TIMER", EMULATOR_LATENCY_MS)


def _retry(call, attempts=3):
    """``call()`` again when the SDK reports a receive timeout (COMM_RX_TIMEOUT): on this shared
    machine the emulator thread can be paused longer than the SDK's packet timeout. Any other
    result, right or wrong, is returned at once, so a wrong answer still fails the test."""
    for _ in range(attempts):
        out = call()
        codes = out if isinstance(out, tuple) else (out,)
        if sdk.COMM_RX_TIMEOUT not in codes:
            return out
    return out


def _open(emu):
    port = sdk.PortHandler(emu.port)
    assert port.openPort() and port.setBaudRate(1_000_000)
    return port, sdk.PacketHandler(float(emu.protocol))


@pytest.mark.parametrize("protocol,model", [(1, 29), (2, 30)])
def test_sdk_ping_reports_the_model(protocol, model):
    with Emulator(protocol, ids=(1, 2), return_delay_us=0) as emu:
        port, ph = _open(emu)
        try:
            assert _retry(lambda: ph.ping(port, 1))[:2] == (model, sdk.COMM_SUCCESS)
            assert _retry(lambda: ph.ping(port, 2))[:2] == (model, sdk.COMM_SUCCESS)
            assert ph.ping(port, 9)[1] == sdk.COMM_RX_TIMEOUT
        finally:
            port.closePort()


def test_sdk_p1_write_read_sync_write_and_bulk_read():
    with Emulator(1, ids=(1, 2), return_delay_us=0) as emu:
        port, ph = _open(emu)
        try:
            for i in (1, 2):
                assert _retry(lambda i=i: ph.write1ByteTxRx(port, i, 24, 1)) == (sdk.COMM_SUCCESS, 0)  # torque enable
                assert _retry(lambda i=i: ph.write2ByteTxRx(port, i, 32, 0)) == (sdk.COMM_SUCCESS, 0)  # full speed
            sw = sdk.GroupSyncWrite(port, ph, 30, 2)
            sw.addParam(1, [0x34, 0x08])  # 2100
            sw.addParam(2, [0xD0, 0x07])  # 2000
            assert sw.txPacket() == sdk.COMM_SUCCESS
            time.sleep(0.05)
            assert _retry(lambda: ph.read2ByteTxRx(port, 1, 36)) == (2100, sdk.COMM_SUCCESS, 0)
            # in 4.1.0 GroupBulkRead.txRxPacket() raises TypeError for P1; bulkReadTx + rxPacket works
            param = [2, 1, 36, 2, 2, 36]  # (len, id, addr) per servo

            def bulk_read():
                assert ph.bulkReadTx(port, param, 3 * 2) == sdk.COMM_SUCCESS
                got = []
                for _ in range(2):
                    rx, result = ph.rxPacket(port)
                    if result == sdk.COMM_RX_TIMEOUT:
                        return sdk.COMM_RX_TIMEOUT  # see _retry
                    assert result == sdk.COMM_SUCCESS
                    got.append((rx[2], rx[5] | (rx[6] << 8)))  # id, present position
                return got

            assert _retry(bulk_read) == [(1, 2100), (2, 2000)]
            # our angle limits: a goal outside them comes back with the angle-limit bit
            assert _retry(lambda: ph.write2ByteTxRx(port, 1, 8, 2200)) == (sdk.COMM_SUCCESS, 0)
            assert _retry(lambda: ph.write2ByteTxRx(port, 1, 30, 2300)) == (sdk.COMM_SUCCESS, 0x02)
        finally:
            port.closePort()


def test_sdk_p2_sync_read_and_hardware_error():
    with Emulator(2, ids=(1, 2), return_delay_us=0) as emu:
        port, ph = _open(emu)
        try:
            for i in (1, 2):
                assert _retry(lambda i=i: ph.write1ByteTxRx(port, i, 64, 1)) == (sdk.COMM_SUCCESS, 0)
            assert _retry(lambda: ph.write4ByteTxRx(port, 2, 116, 1900)) == (sdk.COMM_SUCCESS, 0)
            time.sleep(0.1)
            sr = sdk.GroupSyncRead(port, ph, 132, 4)
            assert sr.addParam(1) and sr.addParam(2)
            assert _retry(sr.txRxPacket) == sdk.COMM_SUCCESS
            assert (sr.getData(1, 132, 4), sr.getData(2, 132, 4)) == (2048, 1900)
            emu.inject("overheating", 1)
            value, result, error = _retry(lambda: ph.read1ByteTxRx(port, 1, 70))
            assert (value, result) == (0x04, sdk.COMM_SUCCESS) and error & 0x80  # alert bit + overheating bit
            assert ph.reboot(port, 1)[0] == sdk.COMM_SUCCESS
            assert _retry(lambda: ph.read1ByteTxRx(port, 1, 70))[:3] == (0, sdk.COMM_SUCCESS, 0)
        finally:
            port.closePort()


@pytest.mark.parametrize("protocol", [1, 2])
def test_sdk_sees_corruption_as_a_bad_packet(protocol):
    """A corrupted answer is COMM_RX_CORRUPT to the SDK (a silent servo would be COMM_RX_TIMEOUT,
    which _retry does not accept as an answer), and the same servo answers cleanly once the
    corruption is cleared."""
    with Emulator(protocol, ids=(1,), return_delay_us=0) as emu:
        port, ph = _open(emu)
        try:
            emu.inject("corrupt", 1, count=-1)
            assert _retry(lambda: ph.read1ByteTxRx(port, 1, 3 if protocol == 1 else 7))[1] == sdk.COMM_RX_CORRUPT
            emu.clear(1)
            assert _retry(lambda: ph.read1ByteTxRx(port, 1, 3 if protocol == 1 else 7))[:2] == (1, sdk.COMM_SUCCESS)
        finally:
            port.closePort()
