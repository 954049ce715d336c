"""pyserial transport for a Dynamixel bus: open the port with a clear one-line error, send
instruction packets, collect status packets with a deadline, retry a bounded number of times.

Everything the user can get wrong at the port (no such device, already open elsewhere, not in the
``dialout`` group, wrong baud or protocol) is a :class:`PortError` naming the port and what to do.
Communication failures are :class:`BusTimeout` (no or partial answer), :class:`BusChecksumError`
(an answer arrived but did not verify) and :class:`PortVanished` (the device disappeared, e.g. USB
unplugged); they live in :mod:`hw.errors`. pyserial is imported here, where it is used.
:func:`probe` finds the baud rate and protocol at which the servos answer.
"""

from __future__ import annotations

import errno
import os
import select
import termios
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import serial

from hw.bus import dynamixel as dx
from hw.bus import servo_facts
from hw.errors import BusChecksumError, BusTimeout, PortError, PortVanished
from planner.core.errors import ConfigError, HardwareError


class FtdiLatencyWarning(UserWarning):
    """An FTDI adapter with its default 16 ms latency timer: every read-back costs >= 16 ms."""


USB_SERIAL_SYSFS = Path("/sys/bus/usb-serial/devices")
"""Where Linux lists USB-serial adapters (FTDI: ``ttyUSB*/latency_timer``)."""


def ftdi_latency_ms(port: str, sysfs: Path | None = None) -> int | None:
    """The latency timer (ms) of an FTDI USB-serial adapter behind ``port``, or None if the port
    is not one (``<sysfs>/<tty name>/latency_timer``, default USB_SERIAL_SYSFS)."""
    try:
        name = Path(os.path.realpath(port)).name
    except OSError:
        return None
    f = Path(sysfs or USB_SERIAL_SYSFS) / name / "latency_timer"
    try:
        return int(f.read_text().strip())
    except (OSError, ValueError):
        return None


def open_error(port: str, e: Exception) -> PortError:
    """The one-line PortError for pyserial's failure ``e`` to open ``port`` (it carries the OS
    errno: EBUSY/a lock = busy, EACCES = permission, ENOENT = missing)."""
    eno = getattr(e, "errno", None)
    text = str(e)
    if eno == errno.EBUSY or "lock" in text.lower() or "busy" in text.lower():
        return PortError(f"serial port {port} is busy (another program has it open: close the Arduino "
                         "serial monitor, Dynamixel Wizard or another espin)", port=port)
    if eno == errno.EACCES or "permission" in text.lower():
        return PortError(f"no permission to open {port}; add yourself to the 'dialout' group "
                         "(sudo usermod -aG dialout $USER, then log in again)", port=port)
    if eno == errno.ENOENT:
        return PortError(f"serial port {port} does not exist; check the cable", port=port)
    return PortError(f"cannot open serial port {port}: {text}", port=port)


def _open_serial(port: str, baud: int):
    p = Path(port)
    if not p.exists():
        raise PortError(f"serial port {port} does not exist; check the cable and `ls /dev/ttyACM* /dev/ttyUSB*`, "
                        "or use --port sim for the emulator", port=port)
    if not os.access(port, os.R_OK | os.W_OK):
        raise PortError(f"no permission to open {port}; add yourself to the 'dialout' group "
                        "(sudo usermod -aG dialout $USER, then log in again)", port=port)
    try:
        # exclusive=True takes an flock so two espin processes never share one bus
        ser = serial.Serial(port, baudrate=baud, timeout=0, write_timeout=0.5, exclusive=True)
    except serial.SerialException as e:
        raise open_error(port, e) from None
    except (ValueError, OSError) as e:
        raise PortError(f"cannot open serial port {port} at {baud} baud: {e}", port=port) from None
    return ser


@dataclass
class BusStats:
    """Counters of one bus session."""

    tx_bytes: int = 0
    rx_bytes: int = 0
    packets_sent: int = 0
    timeouts: int = 0
    checksum_errors: int = 0
    retries: int = 0


class Bus:
    """One open Dynamixel bus. ``protocol`` 1 or 2; ``timeout_s`` per transaction; ``retries``
    extra attempts for replies that time out or fail their checksum (writes without a reply are
    never repeated).

    Methods raise BusTimeout / BusChecksumError / PortVanished; they return status packets whose
    ``error`` byte the caller interprets (``Packet.faults()``)."""

    def __init__(self, port: str, baud: int = 1_000_000, protocol: int = 1, timeout_s: float = 0.02,
                 retries: int = 1, warn_latency: bool = True):
        if protocol not in (1, 2):
            raise ConfigError(f"--protocol must be 1 or 2, got {protocol!r}")
        if not (timeout_s > 0):
            raise ConfigError(f"the bus timeout must be > 0 s, got {timeout_s!r}")
        if retries < 0:
            raise ConfigError(f"the bus retries must be >= 0, got {retries!r}")
        self.port = port
        self.baud = int(baud)
        self.protocol = protocol
        self.timeout_s = timeout_s
        self.retries = retries
        self.stats = BusStats()
        self.parser = dx.PacketParser(protocol)
        self._ser = _open_serial(port, self.baud)
        self._fd = self._ser.fileno()
        self._flush_next = True
        self.latency_timer_ms = ftdi_latency_ms(port)
        if warn_latency and self.latency_timer_ms is not None and self.latency_timer_ms >= 16:
            warnings.warn(
                f"{port} is an FTDI adapter with a {self.latency_timer_ms} ms latency timer: read-back will run "
                f"at <= {1000 // (2 * self.latency_timer_ms)} Hz; set it to 1 ms: "
                f"echo 1 | sudo tee /sys/bus/usb-serial/devices/{Path(os.path.realpath(port)).name}/latency_timer",
                FtdiLatencyWarning, stacklevel=2)

    # ---- context / lifetime ----------------------------------------------------------------
    def close(self) -> None:
        try:
            self._ser.close()
        except Exception:  # closing a vanished device may fail; there is nothing left to do
            pass

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def table(self) -> dict[str, servo_facts.Field]:
        return servo_facts.table(self.protocol)

    # ---- raw I/O -----------------------------------------------------------------------------
    def _vanished(self, e: Exception) -> PortVanished:
        return PortVanished(f"serial port {self.port} vanished ({e}); check the USB cable and the 12 V supply",
                            port=self.port)

    def discard_input(self) -> None:
        """Drop whatever has arrived and not been read (late answers to earlier requests) before
        the next request goes out."""
        self._flush_next = True

    def send(self, servo_id: int, instruction: int, params: bytes = b"", prefix: bytes = b"") -> int:
        """Write one instruction packet, after the whole packets ``prefix`` (sent in the same
        write: one USB transfer to the OpenCM instead of two); return the bytes written."""
        pkt = prefix + dx.encode_instruction(self.protocol, servo_id, instruction, params)
        try:
            if self._flush_next:
                # drop late answers to an earlier, timed-out request before asking again
                termios.tcflush(self._fd, termios.TCIFLUSH)
                self._flush_next = False
            view = memoryview(pkt)
            while view:
                n = os.write(self._fd, view)
                view = view[n:]
        except (OSError, termios.error) as e:
            raise self._vanished(e) from None
        self.parser.reset()
        self.stats.tx_bytes += len(pkt)
        self.stats.packets_sent += 1 + bool(prefix)
        return len(pkt)

    def receive(self, count: int, timeout_s: float | None = None, expect_id: int | None = None) -> list[dx.Packet]:
        """Collect ``count`` status packets (from ``expect_id`` only, unless None/broadcast) before
        the deadline; BusTimeout/BusChecksumError otherwise. Returned in arrival order."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout
        got: list[dx.Packet] = []
        bad0 = self.parser.bad_packets
        while True:
            # after the deadline, one last look without waiting: if this process was not scheduled
            # for a while, the answer may be sitting in the buffer already
            remaining = max(0.0, deadline - time.monotonic())
            # select + os.read on the descriptor: pyserial's read() would reconfigure the tty
            # (tcsetattr) every time its timeout changes, which costs more than the packet
            try:
                ready, _, _ = select.select([self._fd], [], [], remaining)
                if not ready:
                    if remaining <= 0:
                        break
                    continue
                chunk = os.read(self._fd, 4096)
            except OSError as e:
                raise self._vanished(e) from None
            if not chunk:  # readable but empty: the other end is gone
                raise self._vanished(OSError(errno.EIO, "end of file"))
            self.stats.rx_bytes += len(chunk)
            for p in self.parser.feed(chunk):
                p = dx.as_status(p)
                if expect_id in (None, dx.BROADCAST_ID) or p.id == expect_id:
                    got.append(p)
            if len(got) >= count:
                # more than asked for: an earlier, timed-out request's answer came with this one;
                # the latest are the answers to this request
                return got[-count:]
            if remaining <= 0:
                break
            if self.parser.bad_packets > bad0:
                # a corrupted answer: give the rest of the chain a moment, not the whole timeout
                deadline = min(deadline, time.monotonic() + 0.002 + 200 * 10 / self.baud)
        self._flush_next = True
        if self.parser.bad_packets > bad0:
            self.stats.checksum_errors += 1
            raise BusChecksumError(f"{self.port}: corrupted answer ({self.parser.bad_packets - bad0} packet(s) failed "
                                   f"the {'checksum' if self.protocol == 1 else 'CRC'}); check cabling and termination",
                                   port=self.port)
        self.stats.timeouts += 1
        raise BusTimeout(f"{self.port}: no answer within {1000 * timeout:.0f} ms "
                         f"(got {len(got)} of {count} status packets)", port=self.port, received=len(got))

    def transact(self, servo_id: int, instruction: int, params: bytes = b"", replies: int = 1,
                 timeout_s: float | None = None, retries: int | None = None, prefix: bytes = b"") -> list[dx.Packet]:
        """Send (after the packets ``prefix``, in the same write) and collect ``replies`` status
        packets, retrying on timeout/checksum up to ``retries`` (default ``self.retries``) times.
        Raises the last error."""
        tries = self.retries if retries is None else retries
        for attempt in range(tries + 1):
            self.send(servo_id, instruction, params, prefix)
            if replies == 0:
                return []
            try:
                return self.receive(replies, timeout_s, expect_id=servo_id)
            except (BusTimeout, BusChecksumError):
                if attempt == tries:
                    raise
                self.stats.retries += 1
        raise AssertionError("unreachable")  # pragma: no cover

    # ---- instructions -------------------------------------------------------------------------
    def ping(self, servo_id: int, **kw) -> int:
        """PING; return the model number (P2 carries it in the reply, P1 needs a READ)."""
        (st,) = self.transact(servo_id, dx.PING, b"", **kw)
        if self.protocol == 2 and len(st.params) >= 3:
            return dx.from_le(st.params[:2])
        return dx.from_le(self.read(servo_id, 0, 2, **kw))

    def read(self, servo_id: int, address: int, length: int, **kw) -> bytes:
        (st,) = self.transact(servo_id, dx.READ, dx.read_params(self.protocol, address, length), **kw)
        self._check_status(st)
        if len(st.params) != length:
            raise BusChecksumError(f"{self.port}: servo {servo_id} returned {len(st.params)} bytes for a {length}-byte read")
        return st.params

    def write(self, servo_id: int, address: int, data: bytes, **kw) -> dx.Packet:
        (st,) = self.transact(servo_id, dx.WRITE, dx.write_params(self.protocol, address, data), **kw)
        self._check_status(st)
        return st

    def read_field(self, servo_id: int, name: str, **kw) -> int:
        f = self.table[name]
        return dx.from_le(self.read(servo_id, f.address, f.size, **kw), signed=f.signed)

    def write_field(self, servo_id: int, name: str, value: int, **kw) -> dx.Packet:
        f = self.table[name]
        if f.access != "RW":
            raise ValueError(f"{name} is read-only")
        return self.write(servo_id, f.address, dx.le(value, f.size), **kw)

    def sync_write(self, address: int, size: int, values: dict[int, int]) -> int:
        """SYNC_WRITE (broadcast, no reply); return the packet length in bytes."""
        return self.send(dx.BROADCAST_ID, dx.SYNC_WRITE, dx.sync_write_params(self.protocol, address, size, values))

    def read_many(self, address: int, length: int, ids: list[int], timeout_s: float | None = None,
                  retries: int | None = None) -> list[dx.Packet]:
        """One read of the same field from several servos: BULK_READ (P1) or SYNC_READ (P2).
        Returns one status packet per ID, in ``ids`` order (BusTimeout if any is missing)."""
        if self.protocol == 1:
            params = dx.bulk_read_params_p1([(i, address, length) for i in ids])
            inst = dx.BULK_READ
        else:
            params = dx.sync_read_params_p2(address, length, ids)
            inst = dx.SYNC_READ
        got = self.transact(dx.BROADCAST_ID, inst, params, replies=len(ids), timeout_s=timeout_s, retries=retries)
        by_id = {p.id: p for p in got}
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise BusTimeout(f"{self.port}: servo(s) {missing} did not answer the read", port=self.port)
        return [by_id[i] for i in ids]

    def read_items(self, items: list[tuple[int, int, int]], timeout_s: float | None = None,
                   retries: int | None = None, prefix: bytes = b"") -> list[dx.Packet]:
        """One read of several servos, each its own ``(id, address, length)``: BULK_READ (P1, any
        address per servo) or SYNC_READ (P2, which needs the same address and length for all),
        sent after the packets ``prefix`` (e.g. the cycle's SYNC_WRITE) in one write.
        One status packet per item, in ``items`` order (BusTimeout if any is missing)."""
        if self.protocol == 1:
            params, inst = dx.bulk_read_params_p1(items), dx.BULK_READ
        else:
            if len({(a, n) for _, a, n in items}) != 1:
                raise ValueError("Protocol 2.0 SYNC_READ reads the same address and length of every servo")
            params, inst = dx.sync_read_params_p2(items[0][1], items[0][2], [i for i, _, _ in items]), dx.SYNC_READ
        ids = [i for i, _, _ in items]
        got = self.transact(dx.BROADCAST_ID, inst, params, replies=len(ids), timeout_s=timeout_s, retries=retries,
                            prefix=prefix)
        by_id = {p.id: p for p in got}
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise BusTimeout(f"{self.port}: servo(s) {missing} did not answer the read", port=self.port)
        return [by_id[i] for i in ids]

    def sync_write_packet(self, address: int, size: int, values: dict[int, int]) -> bytes:
        """The bytes of a SYNC_WRITE (to send as another request's ``prefix``)."""
        return dx.encode_instruction(self.protocol, dx.BROADCAST_ID, dx.SYNC_WRITE,
                                     dx.sync_write_params(self.protocol, address, size, values))

    def reboot(self, servo_id: int) -> None:
        if self.protocol != 2:
            raise PortError("REBOOT exists only in Protocol 2.0; power-cycle a Protocol 1.0 servo")
        self.transact(servo_id, dx.REBOOT, b"")

    def _check_status(self, st: dx.Packet) -> None:
        # instruction-level errors (range, angle limit, access...) mean the request was refused;
        # shutdown states (overload, overheating, P2 alert) ride along on every status and are
        # the caller's to judge (Packet.faults())
        faults = [f for f in st.faults() if f not in dx.SHUTDOWN_FAULTS]
        if faults:
            raise HardwareError(f"servo {st.id} refused the request: {', '.join(faults)}", servo=st.id, faults=faults)


def probe(port: str, ids: list[int], bauds: list[int], protocols: list[int], timeout_s: float = 0.02) -> tuple[int, int]:
    """Find the (baud, protocol) at which every servo in ``ids`` answers a PING.

    Raises PortError naming every combination tried when none works (wrong baud or protocol,
    servos unpowered, or the OpenCM running another sketch)."""
    tried = []
    for protocol in protocols:
        for baud in bauds:
            tried.append(f"P{protocol}@{baud}")
            with Bus(port, baud, protocol, timeout_s=timeout_s, retries=0, warn_latency=False) as bus:
                try:
                    for i in ids:
                        bus.transact(i, dx.PING)
                except (BusTimeout, BusChecksumError):
                    continue
                return baud, protocol
    raise PortError(f"no servo {ids} answered on {port} (tried {', '.join(tried)}); check the 12 V supply, "
                    "the --baud and --protocol options, and that the OpenCM runs the espin pass-through sketch",
                    port=port, tried=tried)
