"""Dynamixel packets against the e-manual's vectors, round trips and the resynchronising parser."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.bus import dynamixel as dx
from hw.bus import servo_facts


def test_p1_manual_write_vector():
    # e-manual Protocol 1.0: WRITE to ID 1, address 0x0C (12), data 0x64 0xAA
    assert dx.encode_instruction(1, 1, dx.WRITE, bytes([0x0C, 0x64, 0xAA])) == bytes.fromhex("FF FF 01 05 03 0C 64 AA DC")


def test_p1_manual_read_vector():
    # e-manual Protocol 1.0 example: READ the internal temperature (address 0x2B, 1 byte) of ID 1
    assert dx.encode_instruction(1, 1, dx.READ, bytes([0x2B, 0x01])) == bytes.fromhex("FF FF 01 04 02 2B 01 CC")


def test_crc16_check_value():
    assert dx.crc16(b"123456789") == 0xFEE8


def test_p2_manual_ping_vector():
    # e-manual Protocol 2.0: PING ID 1 -> FF FF FD 00 01 03 00 01 19 4E
    assert dx.encode_instruction(2, 1, dx.PING) == bytes.fromhex("FF FF FD 00 01 03 00 01 19 4E")


def test_p2_manual_status_vector():
    # e-manual Protocol 2.0: PING status of ID 1, model 1030 (0x0406), firmware 0x26
    want = bytes.fromhex("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D")
    assert dx.encode_status(2, 1, 0, bytes([0x06, 0x04, 0x26])) == want
    (p,) = dx.PacketParser(2).feed(want)
    assert p.is_status and p.id == 1 and p.error == 0 and p.params == bytes([0x06, 0x04, 0x26])


def test_byte_stuffing_example():
    assert dx.stuff(b"\x03\xff\xff\xfd\x01") == b"\x03\xff\xff\xfd\xfd\x01"
    assert dx.unstuff(b"\x03\xff\xff\xfd\xfd\x01") == b"\x03\xff\xff\xfd\x01"


HEADER_BYTES = st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 0x01]), max_size=64).map(bytes)
"""Byte strings made of the header's own bytes: FF FF FD 00 turns up in most of them."""


@settings(max_examples=300, deadline=None)
@given(HEADER_BYTES)
def test_stuffing_round_trip_and_no_header_inside(data):
    s = dx.stuff(data)
    assert dx.unstuff(s) == data
    assert dx.P2_HEADER not in s  # no header can start inside a stuffed body
    # every FF FF FD is followed by the stuffing byte, and exactly one was added per run
    assert all(s[i + 3:i + 4] == b"\xfd" for i in range(len(s) - 2) if s[i:i + 3] == dx.HEADER_TAIL)
    assert len(s) - len(data) == data.count(dx.HEADER_TAIL)


@settings(max_examples=300, deadline=None)
@given(sid=st.integers(0, 252), inst=st.sampled_from([dx.WRITE, dx.SYNC_WRITE]), params=HEADER_BYTES)
def test_p2_packet_body_holds_no_header_and_parses_back(sid, inst, params):
    """In a whole P2 packet the header appears only at the start of the stuffed part (the CRC,
    the last two bytes, is outside the stuffing), and the parser gives the parameters back."""
    pkt = dx.encode_instruction(2, sid, inst, params)
    assert pkt.find(dx.P2_HEADER, 1, len(pkt) - 2) == -1
    (p,) = dx.PacketParser(2).feed(pkt)
    assert (p.id, p.instruction, p.params) == (sid, inst, params)


@settings(max_examples=200, deadline=None)
@given(protocol=st.sampled_from([1, 2]), sid=st.integers(0, 252), inst=st.sampled_from([1, 2, 3, 0x83]),
       params=st.binary(max_size=40), garbage=st.binary(max_size=30))
def test_parser_round_trip_after_garbage(protocol, sid, inst, params, garbage):
    pkt = dx.encode_instruction(protocol, sid, inst, params)
    parser = dx.PacketParser(protocol)
    got = parser.feed(garbage + pkt)
    assert got, "the packet after the garbage must be found"
    p = got[-1]
    assert (p.id, p.instruction, p.params) == (sid, inst, params)


@pytest.mark.parametrize("protocol", [1, 2])
def test_parser_resyncs_after_banner_and_corrupted_packet(protocol):
    good = dx.encode_status(protocol, 2, 0, b"\x10\x08")
    bad = bytearray(dx.encode_status(protocol, 1, 0, b"\x00\x08"))
    bad[-1] ^= 0xFF
    banner = b"\r\n[DXL Tosser] CM-904 Orders receiver started\r\n"
    parser = dx.PacketParser(protocol)
    out = parser.feed(banner + bytes(bad) + good)
    assert [(dx.as_status(p).id, dx.as_status(p).params) for p in out] == [(2, b"\x10\x08")]
    assert parser.bad_packets >= 1 and parser.garbage_bytes >= len(banner)


@pytest.mark.parametrize("protocol", [1, 2])
def test_parser_handles_byte_by_byte_arrival(protocol):
    data = dx.encode_status(protocol, 1, 0, b"\xff\xff\xfd\x05") * 3
    parser = dx.PacketParser(protocol)
    out = []
    for b in data:
        out += parser.feed(bytes([b]))
    assert len(out) == 3 and all(dx.as_status(p).params == b"\xff\xff\xfd\x05" for p in out)


def test_p1_error_bits_are_named():
    assert dx.status_faults(1, 0x24) == ["overheating", "overload"]
    assert dx.status_faults(1, 0x7F) == ["input_voltage", "angle_limit", "overheating", "range", "checksum",
                                          "overload", "instruction"]
    assert dx.status_faults(1, 0) == []


def test_p2_error_byte_and_hardware_status_are_named():
    assert dx.status_faults(2, 0x80) == ["hardware_alert"]
    assert dx.status_faults(2, 0x86) == ["hardware_alert", "data_limit"]
    assert dx.hardware_error_faults(0x24) == ["overheating", "overload"]


def test_sync_write_and_bulk_read_lengths_match_the_manual():
    # P1 SYNC_WRITE LEN = (L + 1) * N + 4; BULK_READ LEN = 3N + 3
    sw = dx.encode_instruction(1, dx.BROADCAST_ID, dx.SYNC_WRITE, dx.sync_write_params(1, 30, 2, {1: 2048, 2: 100}))
    assert sw[3] == (2 + 1) * 2 + 4
    br = dx.encode_instruction(1, dx.BROADCAST_ID, dx.BULK_READ, dx.bulk_read_params_p1([(1, 36, 2), (2, 36, 2)]))
    assert br[3] == 3 * 2 + 3


def test_the_mx28_control_table_addresses_are_the_e_manuals():
    p1, p2 = servo_facts.table(1), servo_facts.table(2)
    assert [p1[n].address for n in ("torque_enable", "goal_position", "speed", "torque_limit", "present_position",
                                     "min_position", "max_position", "return_delay")] == [24, 30, 32, 34, 36, 6, 8, 5]
    assert [p2[n].address for n in ("torque_enable", "hardware_error", "speed", "goal_position", "present_position",
                                     "min_position", "max_position")] == [64, 70, 112, 116, 132, 52, 48]
    assert servo_facts.SERVO.model_numbers() == {1: 29, 2: 30}
    for t in (p1, p2):  # no two fields overlap
        spans = sorted((f.address, f.address + f.size) for f in t.values())
        assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:], strict=False))


def test_speed_units_never_mean_unlimited():
    assert servo_facts.speed_units(1, 0.0) == 1 and servo_facts.speed_units(2, 1e-9) == 1
    assert servo_facts.speed_ticks_per_s(1, 0) == pytest.approx(55 / 60 * 4096)
    assert servo_facts.speed_ticks_per_s(1, 100) == pytest.approx(11.4 / 60 * 4096)
