"""Dynamixel Protocol 1.0 and 2.0 packets: encode, decode, checksum/CRC, byte stuffing, faults.

Pure bytes in, bytes out; no serial I/O here (that is ``hw/bus/bus.py``). Packet layouts (ROBOTIS
e-manual, "Protocol 1.0" and "Protocol 2.0")::

    P1 instruction  FF FF ID LEN INST P1..PN CK        LEN = N + 2, CK = ~(ID+LEN+INST+sum P) & 0xFF
    P1 status       FF FF ID LEN ERR  P1..PN CK
    P2 instruction  FF FF FD 00 ID LEN_L LEN_H INST P.. CRC_L CRC_H   LEN = N + 3 (after stuffing)
    P2 status       FF FF FD 00 ID LEN_L LEN_H 55 ERR P.. CRC_L CRC_H

P2 CRC is CRC-16/BUYPASS (poly 0x8005, init 0, no reflection) over everything before the CRC;
from INST on, every ``FF FF FD`` is sent as ``FF FF FD FD`` (byte stuffing).

:class:`PacketParser` takes any byte stream (including the OpenCM sketch's boot banner or a
corrupted reply) and yields whole, verified packets; bytes that are not part of a valid packet are
counted and skipped, so the reader resynchronises on the next header.
"""

from __future__ import annotations

from dataclasses import dataclass, field

BROADCAST_ID = 0xFE

# Instructions (both protocols unless noted).
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08  # P2
CLEAR = 0x10  # P2
STATUS = 0x55  # P2 status packet instruction byte
SYNC_READ = 0x82  # P2
SYNC_WRITE = 0x83
BULK_READ = 0x92
BULK_WRITE = 0x93  # P2

P1_HEADER = b"\xff\xff"
P2_HEADER = b"\xff\xff\xfd\x00"

# Protocol 1.0 status error bits -> fault names (e-manual, Protocol 1.0 "Status Packet").
P1_ERROR_BITS = {
    0x01: "input_voltage",
    0x02: "angle_limit",
    0x04: "overheating",
    0x08: "range",
    0x10: "checksum",
    0x20: "overload",
    0x40: "instruction",
}
# Protocol 2.0 status error byte: bit 7 = hardware alert, bits 0-6 = an error number.
P2_ALERT = 0x80
P2_ERROR_CODES = {
    0x01: "result_fail",
    0x02: "instruction",
    0x03: "crc",
    0x04: "data_range",
    0x05: "data_length",
    0x06: "data_limit",
    0x07: "access",
}
# Protocol 2.0 Hardware Error Status (address 70) bits.
P2_HARDWARE_ERROR_BITS = {
    0x01: "input_voltage",
    0x04: "overheating",
    0x08: "motor_encoder",
    0x10: "electrical_shock",
    0x20: "overload",
}
# Faults that mean the servo shut its torque off (or will): the executor must stop.
SHUTDOWN_FAULTS = frozenset({"overheating", "overload", "input_voltage", "motor_encoder",
                             "electrical_shock", "hardware_alert"})


def checksum_p1(body: bytes) -> int:
    """P1 checksum of ``body`` = ID, LEN, INST/ERR and parameters (no header)."""
    return (~sum(body)) & 0xFF


def _make_crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes, crc: int = 0) -> int:
    """CRC-16/BUYPASS (poly 0x8005, init 0, MSB first) used by Protocol 2.0; crc16(b"123456789") == 0xFEE8."""
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


HEADER_TAIL = b"\xff\xff\xfd"
"""The byte run that may not appear inside a Protocol 2.0 packet body unstuffed."""


def stuff(data: bytes) -> bytes:
    """P2 byte stuffing: insert 0xFD after every ``FF FF FD`` in ``data`` (INST and parameters).
    The run cannot overlap itself, so a left-to-right replace finds every one."""
    return bytes(data).replace(HEADER_TAIL, HEADER_TAIL + b"\xfd")


def unstuff(data: bytes) -> bytes:
    """Inverse of :func:`stuff`: drop the 0xFD that follows every ``FF FF FD``."""
    return bytes(data).replace(HEADER_TAIL + b"\xfd", HEADER_TAIL)


@dataclass(frozen=True)
class Packet:
    """One decoded packet. For an instruction ``instruction`` is set and ``error`` is None; for a
    status packet ``instruction`` is STATUS (0x55) and ``error`` is the error byte."""

    protocol: int
    """1 or 2."""
    id: int
    """Servo ID 0..253, or BROADCAST_ID."""
    instruction: int
    """Instruction code, or STATUS for a status packet."""
    params: bytes = b""
    """Parameters (unstuffed), without the error byte of a status packet."""
    error: int | None = None
    """Status error byte (status packets only)."""

    @property
    def is_status(self) -> bool:
        return self.error is not None

    def faults(self) -> list[str]:
        """Named faults of a status packet's error byte (empty for no error)."""
        return [] if self.error is None else status_faults(self.protocol, self.error)


def encode_instruction(protocol: int, servo_id: int, instruction: int, params: bytes = b"") -> bytes:
    """Bytes on the wire for an instruction packet."""
    params = bytes(params)
    if protocol == 1:
        body = bytes((servo_id, len(params) + 2, instruction)) + params
        if len(params) + 2 > 0xFF:
            raise ValueError(f"P1 packet too long: {len(params)} parameter bytes (max 253)")
        return P1_HEADER + body + bytes((checksum_p1(body),))
    if protocol == 2:
        payload = stuff(bytes((instruction,)) + params)
        n = len(payload) + 2
        pkt = P2_HEADER + bytes((servo_id, n & 0xFF, n >> 8)) + payload
        crc = crc16(pkt)
        return pkt + bytes((crc & 0xFF, crc >> 8))
    raise ValueError(f"protocol must be 1 or 2, got {protocol!r}")


def encode_status(protocol: int, servo_id: int, error: int, params: bytes = b"") -> bytes:
    """Bytes on the wire for a status packet (what a servo sends back)."""
    params = bytes(params)
    if protocol == 1:
        body = bytes((servo_id, len(params) + 2, error)) + params
        return P1_HEADER + body + bytes((checksum_p1(body),))
    if protocol == 2:
        return encode_instruction(2, servo_id, STATUS, bytes((error,)) + params)
    raise ValueError(f"protocol must be 1 or 2, got {protocol!r}")


def status_faults(protocol: int, error: int) -> list[str]:
    """Fault names in a status error byte. P1: one name per set bit. P2: the error number's name,
    plus 'hardware_alert' when bit 7 is set (read Hardware Error Status to say which)."""
    if protocol == 1:
        return [name for bit, name in P1_ERROR_BITS.items() if error & bit]
    out = []
    if error & P2_ALERT:
        out.append("hardware_alert")
    code = error & 0x7F
    if code:
        out.append(P2_ERROR_CODES.get(code, f"error_{code:#04x}"))
    return out


def hardware_error_faults(value: int) -> list[str]:
    """Fault names of the P2 Hardware Error Status byte (address 70)."""
    return [name for bit, name in P2_HARDWARE_ERROR_BITS.items() if value & bit]


# ---- parameter builders -----------------------------------------------------------------
def le(value: int, size: int) -> bytes:
    """Little-endian unsigned bytes of ``value`` (two's complement for negatives)."""
    return int(value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def from_le(data: bytes, signed: bool = False) -> int:
    return int.from_bytes(data, "little", signed=signed)


def read_params(protocol: int, address: int, length: int) -> bytes:
    return bytes((address, length)) if protocol == 1 else le(address, 2) + le(length, 2)


def write_params(protocol: int, address: int, data: bytes) -> bytes:
    return (bytes((address,)) if protocol == 1 else le(address, 2)) + bytes(data)


def sync_write_params(protocol: int, address: int, size: int, values: dict[int, int]) -> bytes:
    """SYNC_WRITE parameters writing ``values`` {id: value} (``size`` bytes each) at ``address``."""
    head = bytes((address, size)) if protocol == 1 else le(address, 2) + le(size, 2)
    return head + b"".join(bytes((i,)) + le(v, size) for i, v in values.items())


def bulk_read_params_p1(items: list[tuple[int, int, int]]) -> bytes:
    """P1 BULK_READ parameters for ``items`` [(id, address, length)]: 0x00 then (len, id, addr)..."""
    return b"\x00" + b"".join(bytes((n, i, a)) for i, a, n in items)


def sync_read_params_p2(address: int, length: int, ids: list[int]) -> bytes:
    return le(address, 2) + le(length, 2) + bytes(ids)


# ---- stream parser --------------------------------------------------------------------------
@dataclass
class PacketParser:
    """Incremental decoder: :meth:`feed` bytes, get verified packets; garbage is skipped.

    ``garbage_bytes`` counts bytes dropped while hunting for a header (e.g. the OpenCM banner),
    ``bad_packets`` counts headers whose checksum/CRC or length did not verify (each costs one
    byte of resync, so a corrupted packet never swallows the good one after it)."""

    protocol: int
    buffer: bytearray = field(default_factory=bytearray)
    garbage_bytes: int = 0
    bad_packets: int = 0

    def __post_init__(self):
        if self.protocol not in (1, 2):
            raise ValueError(f"protocol must be 1 or 2, got {self.protocol!r}")

    def reset(self) -> None:
        self.buffer.clear()

    def feed(self, data: bytes) -> list[Packet]:
        self.buffer += data
        out = []
        while True:
            pkt = self._next()
            if pkt is None:
                return out
            out.append(pkt)

    def _skip(self, n: int) -> None:
        self.garbage_bytes += n
        del self.buffer[:n]

    def _next(self) -> Packet | None:
        header = P1_HEADER if self.protocol == 1 else P2_HEADER
        buf = self.buffer
        while True:
            i = buf.find(header)
            if i < 0:
                # keep a possible partial header at the end
                keep = 0
                for k in range(len(header) - 1, 0, -1):
                    if buf.endswith(header[:k]):
                        keep = k
                        break
                if len(buf) > keep:
                    self._skip(len(buf) - keep)
                return None
            if i:
                self._skip(i)
            pkt, used = self._try(buf)
            if used == 0:
                # Incomplete. Garbage that happens to look like a header (e.g. FF FF 00 FF) would
                # make us wait for a length that never comes: if a complete, valid packet starts
                # later in the buffer, the candidate was noise.
                j = buf.find(header, 1)
                while j > 0:
                    later, n = self._try(buf[j:])
                    if later is not None and n > 0:
                        self.bad_packets += 1
                        self._skip(j)
                        break
                    j = buf.find(header, j + 1)
                else:
                    return None  # wait for more bytes
                continue
            if pkt is None:
                self.bad_packets += 1
                self._skip(1)
                continue
            del buf[:used]
            return pkt

    def _try(self, buf) -> tuple[Packet | None, int]:
        """(packet, bytes used) for a header at buf[0]; (None, 0) incomplete; (None, -1) invalid."""
        return self._try_p1(buf) if self.protocol == 1 else self._try_p2(buf)

    def _try_p1(self, buf) -> tuple[Packet | None, int]:
        if len(buf) < 4:
            return None, 0
        if buf[2] == 0xFF:  # FF FF FF ...: the first FF is noise
            return None, -1
        length = buf[3]
        if length < 2:
            return None, -1
        total = 4 + length
        if len(buf) < total:
            return None, 0
        body = bytes(buf[2:total - 1])
        if checksum_p1(body) != buf[total - 1]:
            return None, -1
        sid, _, code = body[0], body[1], body[2]
        # A P1 packet does not say whether it is an instruction or a status; the reader knows.
        return Packet(1, sid, code, body[3:]), total

    def _try_p2(self, buf) -> tuple[Packet | None, int]:
        if len(buf) < 7:
            return None, 0
        length = buf[5] | (buf[6] << 8)
        if length < 3 or length > 1024:
            return None, -1
        total = 7 + length
        if len(buf) < total:
            return None, 0
        raw = bytes(buf[:total])
        if crc16(raw[:-2]) != (raw[-2] | (raw[-1] << 8)):
            return None, -1
        payload = unstuff(raw[7:-2])
        sid, inst = raw[4], payload[0]
        if inst == STATUS:
            if len(payload) < 2:
                return None, -1
            return Packet(2, sid, STATUS, payload[2:], payload[1]), total
        return Packet(2, sid, inst, payload[1:]), total


def as_status(pkt: Packet) -> Packet:
    """Reinterpret a P1 packet read from the bus as a status packet (its third byte is ERR)."""
    if pkt.protocol == 2 or pkt.error is not None:
        return pkt
    return Packet(1, pkt.id, STATUS, pkt.params, pkt.instruction)

