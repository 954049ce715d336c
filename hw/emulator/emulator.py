"""Dynamixel servos (MX-28 by default) on a pseudo-terminal: the bus the executor talks to when
there is no rig.

:class:`Emulator` opens a pty pair (``os.openpty``); programs open :attr:`Emulator.port` (a
``/dev/pts/N`` path) exactly like ``/dev/ttyACM0``. A background thread decodes instruction
packets (Protocol 1.0 or 2.0) and hands them to the emulated servos
(:mod:`hw.emulator.emulated_servo`: control tables, motion, answers), then writes the answers
back on time:

- timing: an answer is complete after the instruction's wire time (bytes x 10 / baud), the
  servos' delays and its own wire time; the chained replies of BULK_READ/SYNC_READ are delivered
  together when the last is complete, as the OpenCM's USB frames would;
- the baud rate the host set on the tty must match the emulated bus, otherwise the bytes are
  garbage to the servos (no answer), as on a real bus;
- fault injection (:meth:`Emulator.inject`): the servo faults of :mod:`hw.emulator.emulated_servo`
  (``mute``, ``corrupt``, ``overload``, ``overheating``, ``slow``) and the device's: ``vanish``
  (the device disappears: the pty is closed) and ``banner`` (the OpenCM legacy sketch's boot
  text before the next answer).

``python -m hw.emulator`` / ``espin emulator`` print the pty path (``--json``: the port and the
settings as one JSON object) and serve until Ctrl-C or SIGTERM; faults are injected with
``--fault KIND:ID@SECONDS`` or by typing ``mute 2`` / ``stall 3`` / ``clear`` on its stdin.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import signal
import sys
import termios
import threading
import time
import tty

from hw.bus import dynamixel as dx
from hw.emulator.emulated_board import EmulatedBoard
from hw.emulator.emulated_servo import (
    SERVO_FAULTS,
    EmulatedServo,
    ServoFaults,
    answer,
    inject_servo_fault,
)
from planner.core.errors import ConfigError
from planner.model.servos import DEFAULT_SERVO, servo_model

DEVICE_FAULTS = ("vanish", "banner")
"""Faults of the whole device (the OpenCM and its USB link), not of one servo."""
FAULTS = SERVO_FAULTS + DEVICE_FAULTS
POLL_S = 0.002
"""Longest wait for host bytes before the serve loop looks at the clock again, s."""
STALL_S = 0.008
"""A gap in the emulator's own schedule at least this long is recorded as a stall, s."""
OPENCM_BANNER = b"\r\n[DXL Tosser] CM-904 Orders receiver started\r\n"

_BAUD_CONST = {getattr(termios, n): int(n[1:]) for n in dir(termios) if n.startswith("B") and n[1:].isdigit()}


def _open_pty(baud: int) -> tuple[int, int, str]:
    """A raw pty pair at ``baud`` (when termios has that rate): (master fd, slave fd, slave path)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    attrs = termios.tcgetattr(slave)
    code = next((c for c, b in _BAUD_CONST.items() if b == baud), None)
    if code is not None:
        attrs[4] = attrs[5] = code
        termios.tcsetattr(slave, termios.TCSANOW, attrs)
    return master, slave, os.ttyname(slave)


class Emulator:
    """Servos ``ids`` of model ``servo`` (``planner/data/servos/<servo>.toml``: its tables and
    model number) speaking ``protocol`` on a new pseudo-terminal at ``baud``, standing at the
    model's zero.

    Use as a context manager or call :meth:`start` / :meth:`stop`. ``return_delay_us`` sets every
    servo's return delay (None keeps the factory 500 us). Thread-safe :meth:`inject`/:meth:`clear`.

    ``clock`` is the servos' time (s; default ``time.monotonic``): their motion, and the time
    stamps of :attr:`EmulatedServo.goal_log`. A test that passes its own clock decides how far the
    servos have moved, whatever the machine's load. The wire timing of the answers always runs on
    the real monotonic clock.

    :attr:`stalls` lists every time the emulator itself was not run on time: (monotonic start s,
    length s) of each gap of at least STALL_S between its wake-ups, or of an answer written that
    much after it was due. A read-back that timed out during one is the machine's doing, not the
    bus's; tests use it as the proof that allows a re-run."""

    def __init__(self, protocol: int = 1, ids=(1, 2), baud: int = 1_000_000, return_delay_us: float | None = None,
                 servo: str = DEFAULT_SERVO, realtime: bool = True, clock=time.monotonic, board_id: int | None = None):
        if protocol not in (1, 2):
            raise ConfigError(f"protocol must be 1 or 2, got {protocol!r}")
        self.protocol = protocol
        self.baud = int(baud)
        self.realtime = realtime
        self.clock = clock
        model = servo_model(servo)
        self.servos = {i: EmulatedServo(i, protocol, now=clock(), model=model) for i in ids}
        self.board = EmulatedBoard(board_id, protocol, clock()) if board_id is not None else None
        """The espin sketch's own device (the high-voltage output), or None."""
        if return_delay_us is not None:
            for s in self.servos.values():
                s.set("return_delay", int(round(return_delay_us / 2)))
        self.lock = threading.RLock()
        self._master, self._slave, self.port = _open_pty(self.baud)
        self.parser = dx.PacketParser(protocol)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._banner_pending = False
        self.vanished = False
        self.packets_in = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.wrong_baud_bytes = 0
        self.stalls: list[tuple[float, float]] = []

    # ---- lifetime --------------------------------------------------------------------------------
    def start(self) -> Emulator:
        self._thread = threading.Thread(target=self._serve, name=f"mx28-emulator-{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2)
        self._close_fds()

    def __enter__(self) -> Emulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _close_fds(self) -> None:
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = -1

    # ---- fault injection ---------------------------------------------------------------------------
    def inject(self, fault: str, servo_id: int | None = None, **kw) -> None:
        """Inject ``fault`` (one of FAULTS) into servo ``servo_id`` (all servos if None).

        ``corrupt`` takes ``count`` (default -1 = every answer); ``slow`` takes ``delay_s``
        (default 0.05). ``vanish`` and ``banner`` concern the whole device."""
        if fault not in FAULTS:
            raise ConfigError(f"unknown fault {fault!r}; choose from {', '.join(FAULTS)}")
        with self.lock:
            if fault == "vanish":
                self.vanished = True
                self._close_fds()
                return
            if fault == "banner":
                self._banner_pending = True
                return
            for s in list(self.servos.values()) if servo_id is None else [self.servos[servo_id]]:
                inject_servo_fault(s, fault, **kw)

    def clear(self, servo_id: int | None = None) -> None:
        """Remove injected communication faults (mute/corrupt/slow); shutdown faults need a
        REBOOT (P2) or a power cycle (P1: call :meth:`power_cycle`)."""
        with self.lock:
            for s in (self.servos.values() if servo_id is None else [self.servos[servo_id]]):
                s.faults = ServoFaults()

    def power_cycle(self) -> None:
        with self.lock:
            for s in self.servos.values():
                s.reboot()

    # ---- the bus -----------------------------------------------------------------------------------
    def _host_baud(self) -> int | None:
        try:
            return _BAUD_CONST.get(termios.tcgetattr(self._slave)[4])
        except (termios.error, OSError):
            return None

    def _note_gap(self, since: float, expected_s: float) -> float:
        """Record a stall if more than ``expected_s`` + STALL_S passed since ``since``; return now."""
        now = time.monotonic()
        if now - since - expected_s >= STALL_S:
            self.stalls.append((since + expected_s, now - since - expected_s))
        return now

    def _serve(self) -> None:
        awake = time.monotonic()
        while True:
            stopping = self._stop.is_set()
            fd = self._master
            if fd < 0:
                return
            try:
                # when asked to stop, still take what the host already wrote (its last command,
                # e.g. the executor's hold-position broadcast), then leave; otherwise wake up
                # every POLL_S so that a pause of this thread shows as a gap (a stall)
                wait = 0.0 if stopping else POLL_S
                ready, _, _ = select.select([fd], [], [], wait)
                awake = self._note_gap(awake, wait if not ready else 0.0)
                if not ready:
                    if stopping:
                        return
                    continue
                data = os.read(fd, 4096)
            except OSError:
                if self.vanished or stopping:
                    return
                time.sleep(0.005)  # no host has the slave open yet (EIO); wait for one
                awake = time.monotonic()
                continue
            t_rx = self.clock()
            self.bytes_in += len(data)
            host = self._host_baud()
            if host is not None and host != self.baud:
                self.wrong_baud_bytes += len(data)  # framing errors on a real bus: nobody answers
                continue
            bus_free = time.monotonic()  # packets that came in one write follow each other on the bus
            for pkt in self.parser.feed(data):
                self.packets_in += 1
                bus_free = self._handle(pkt, t_rx, max(bus_free, time.monotonic()))
            awake = time.monotonic()

    def _byte_s(self) -> float:
        return 10.0 / self.baud

    def _handle(self, pkt: dx.Packet, t_rx: float, t_wall: float) -> float:
        """Answer ``pkt``, received at ``t_rx`` on the servos' clock, on the bus from ``t_wall`` on
        the real one; return when the bus is free again (real clock)."""
        with self.lock:
            devices = self.servos
            if self.board is not None:
                self.board.heard(t_rx)
                devices = {**self.servos, self.board.id: self.board}
            replies = answer(devices, self.protocol, pkt, t_rx)
            if self._banner_pending and replies:
                replies.insert(0, (0.0, OPENCM_BANNER))
                self._banner_pending = False
        # the instruction was on the wire for len * 10 / baud; the pty delivered it at once
        t = t_wall + self._byte_s() * len(dx.encode_instruction(self.protocol, pkt.id, pkt.instruction, pkt.params))
        if not replies:
            return t
        for delay, data in replies:
            t += delay + self._byte_s() * len(data)
        # one write when the last answer of the chain would be complete: the host needs all of them
        # before it acts, and the OpenCM's USB frames batch the bytes anyway; one wake-up per
        # request keeps the emulator's timing steady on a busy machine
        if self.realtime:
            wait = t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        data = b"".join(d for _, d in replies)
        with self.lock:
            if self._master < 0:
                return t
            try:
                os.write(self._master, data)
                self.bytes_out += len(data)
            except OSError:
                return t
        if self.realtime:
            self._note_gap(t, 0.0)  # the answer went out late: this thread was not run on time
        return t


# ---- the command line (python -m hw.emulator, espin emulator) ------------------------------------
def main(argv=None) -> int:
    """``python -m hw.emulator [--protocol 1|2] [--ids 1,2,3] [--baud B] [--json] ...``."""
    ap = argparse.ArgumentParser(prog="python -m hw.emulator", description="MX-28 emulator on a pty")
    add_emulator_arguments(ap)
    try:
        return run_emulator_cli(ap.parse_args(argv))
    except ConfigError as e:  # a user error: one line, no traceback
        print(f"python -m hw.emulator: error: {e}", file=sys.stderr)
        return e.exit_code


def add_emulator_arguments(ap) -> None:
    ap.add_argument("--protocol", type=int, choices=(1, 2), default=1, help="Dynamixel protocol (default 1)")
    ap.add_argument("--ids", default="1,2,3",
                    help="servo IDs, comma-separated (default 1,2,3: the two sections and the insertion stage; "
                         "1,2,4,3 for hw/data/rig-3section.toml)")
    ap.add_argument("--board-id", type=int, default=200,
                    help="ID of the espin sketch's own device, the high-voltage output (default 200; -1: none)")
    ap.add_argument("--baud", type=int, default=1_000_000, help="bus baud rate (default 1000000)")
    ap.add_argument("--return-delay-us", type=float, default=None,
                    help="return delay of every servo, us (default: the factory 500 us)")
    ap.add_argument("--fault", action="append", default=[], metavar="KIND:ID@SECONDS",
                    help=f"inject a fault after SECONDS (KIND: {', '.join(FAULTS)}; ID optional), e.g. mute:1@5")
    ap.add_argument("--for-s", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")
    ap.add_argument("--json", action="store_true",
                    help="print the port and the settings as one JSON object (instead of the bare port path)")


def _parse_fault(text: str) -> tuple[str, int | None, float]:
    """``KIND[:ID][@SECONDS]`` -> (kind, servo ID or None = all, seconds after the start)."""
    kind, _, when = text.partition("@")
    kind, _, sid = kind.partition(":")
    if kind not in FAULTS:
        raise ConfigError(f"--fault {text!r}: unknown fault {kind!r}; choose from {', '.join(FAULTS)}")
    try:
        return kind, (int(sid) if sid else None), (float(when) if when else 0.0)
    except ValueError:
        raise ConfigError(f"--fault {text!r}: expected KIND:ID@SECONDS, e.g. mute:1@5") from None


def _ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--ids {text!r}: expected integers like 1,2,3") from None
    if not ids or any(not 0 <= i <= 252 for i in ids) or len(set(ids)) != len(ids):
        raise ConfigError(f"--ids {text!r}: expected distinct IDs in 0..252, like 1,2,3")
    return ids


def run_emulator_cli(args) -> int:
    """Serve until SIGINT (Ctrl-C), SIGTERM or ``args.for_s``: the port (or, with ``--json``, one
    JSON object) on stdout, news on stderr; exit 0 after a clean stop."""
    ids = _ids(args.ids)
    faults = [_parse_fault(f) for f in args.fault]
    board = args.board_id if args.board_id >= 0 else None
    if board is not None and board in ids:
        raise ConfigError(f"--board-id {board} is also a servo ID; choose another (or -1 for none)")
    stop = threading.Event()
    # SIGINT and SIGTERM (kill, a closing terminal; in the background the shell ignores SIGINT)
    # both end the serve loop; the emulator then closes its pty and says so
    old = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    emu = Emulator(args.protocol, ids, args.baud, args.return_delay_us, board_id=board).start()
    try:
        info = {"port": emu.port, "protocol": args.protocol, "ids": list(ids), "board_id": board, "baud": args.baud,
                "return_delay_us": args.return_delay_us, "faults": args.fault, "pid": os.getpid()}
        print(json.dumps(info) if args.json else emu.port, flush=True)
        print(f"MX-28 emulator: protocol {args.protocol}, IDs {list(ids)}" + (f", espin board {board}" if board else "")
              + f", {args.baud} baud on {emu.port}; Ctrl-C to stop", file=sys.stderr, flush=True)
        if sys.stdin is not None and not sys.stdin.closed:
            threading.Thread(target=_console, args=(emu,), daemon=True).start()
        _inject_on_time(emu, faults, args.for_s, stop)
    finally:
        emu.stop()
        for sig, handler in old.items():
            signal.signal(sig, handler)
    print("MX-28 emulator stopped", file=sys.stderr, flush=True)
    return 0


def _console(emu: Emulator) -> None:
    """Type 'mute 2', 'stall 3', 'clear', 'vanish' ... in the emulator's terminal."""
    for line in sys.stdin:
        words = line.split()
        if not words:
            continue
        try:
            if words[0] == "clear":
                emu.clear(int(words[1]) if len(words) > 1 else None)
            else:
                emu.inject(words[0], int(words[1]) if len(words) > 1 else None)
            print(f"ok: {line.strip()}", file=sys.stderr, flush=True)
        except (ConfigError, ValueError, KeyError) as e:
            print(f"? {e}; commands: {', '.join(FAULTS)} [ID], clear [ID]", file=sys.stderr, flush=True)


def _inject_on_time(emu: Emulator, faults: list[tuple[str, int | None, float]], for_s: float | None,
                    stop: threading.Event) -> None:
    """Inject each of ``faults`` at its time; return after ``for_s`` s (None: never) or on ``stop``."""
    t0 = time.monotonic()
    pending = sorted(faults, key=lambda f: f[2])
    while not stop.is_set() and (for_s is None or time.monotonic() - t0 < for_s):
        now = time.monotonic() - t0
        while pending and pending[0][2] <= now:
            kind, sid, _ = pending.pop(0)
            emu.inject(kind, sid)
            print(f"injected {kind}" + (f" into servo {sid}" if sid else ""), file=sys.stderr, flush=True)
        stop.wait(0.02)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
