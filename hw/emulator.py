"""MX-28 servos on a pseudo-terminal: the bus the executor talks to when there is no rig.

:class:`Emulator` opens a pty pair (``os.openpty``); programs open :attr:`Emulator.port` (a
``/dev/pts/N`` path) exactly like ``/dev/ttyACM0``. A background thread decodes instruction
packets (Protocol 1.0 or 2.0) and answers as MX-28s would:

- a control table per servo (``hw/mx28.py``) with factory defaults, EEPROM/RAM access rules,
  angle limits enforced on goal positions (P1 'angle limit' bit / P2 'data limit' error);
- motion: the present position moves towards the goal at the moving speed (P1 moving speed,
  P2 profile velocity; 0 = the 55 rpm no-load speed), only with torque on and a torque limit > 0;
- timing: an answer is complete after the instruction's wire time (bytes x 10 / baud), the return
  delay (2 us per unit, factory 250 = 0.5 ms) and its own wire time; chained replies of
  BULK_READ/SYNC_READ follow each other (delivered together when the last is complete, as the
  OpenCM's USB frames would), and a silent servo breaks the chain like on a real bus;
- status return level 0/1/2; broadcast writes get no answer;
- the baud rate the host set on the tty must match the emulated bus, otherwise the bytes are
  garbage to the servos (no answer), as on a real bus;
- fault injection (:meth:`Emulator.inject`): ``mute`` a servo, ``corrupt`` its answers, set
  ``overload`` or ``overheating`` (shutdown: torque off), ``slow`` answers, ``vanish`` (the
  device disappears: the pty is closed), and ``banner`` (the OpenCM legacy sketch's boot text
  before the next answer).

``python -m hw.emulator`` / ``espin emulator`` print the pty path and serve until Ctrl-C; faults
are injected with ``--fault KIND:ID@SECONDS`` or by typing ``mute 2`` / ``clear`` on its stdin.
"""

from __future__ import annotations

import os
import select
import termios
import threading
import time
import tty
from dataclasses import dataclass

from hw import dynamixel as dx
from hw import mx28

FAULTS = ("mute", "corrupt", "overload", "overheating", "slow", "vanish", "banner")
OPENCM_BANNER = b"\r\n[DXL Tosser] CM-904 Orders receiver started\r\n"

_BAUD_CONST = {getattr(termios, n): int(n[1:]) for n in dir(termios) if n.startswith("B") and n[1:].isdigit()}


@dataclass
class ServoFaults:
    """Injected faults of one emulated servo."""

    mute: bool = False
    """Never answer (a broken cable or a servo with another ID)."""
    corrupt: int = 0
    """Corrupt this many further answers (flip the last byte); -1 = all."""
    slow_s: float = 0.0
    """Extra delay before every answer, s."""


class EmulatedServo:
    """One MX-28: its control table and its motion. Not thread-safe; the Emulator holds a lock."""

    def __init__(self, servo_id: int, protocol: int, position_ticks: int = 2048):
        self.protocol = protocol
        self.table = mx28.table(protocol)
        self.mem = bytearray(mx28.TABLE_SIZE[protocol])
        for f in self.table.values():
            self._store(f, f.default)
        self._store(self.table["id"], servo_id)
        if protocol == 1:
            self._store(self.table["baud"], 1)  # the rig's servos are set to 1 Mbps
        else:
            self._store(self.table["baud"], 3)
        self.position = float(position_ticks)
        self._store(self.table["goal_position"], position_ticks)
        self._t = time.monotonic()
        self.faults = ServoFaults()
        self.hardware_error = 0  # P2 bits / the P1 error bits it maps to
        self.goal_log: list[tuple[float, int]] = []
        """Every goal position this servo accepted: (monotonic time, ticks)."""
        self.rejected_goals: list[int] = []
        """Goal positions refused because they lay outside the angle limits."""

    # ---- table access --------------------------------------------------------------------
    @property
    def id(self) -> int:
        return self.get("id")

    def _store(self, f: mx28.Field, value: int) -> None:
        self.mem[f.address:f.address + f.size] = dx.le(value, f.size)

    def get(self, name: str) -> int:
        f = self.table[name]
        return dx.from_le(bytes(self.mem[f.address:f.address + f.size]), signed=f.signed)

    def set(self, name: str, value: int) -> None:
        self._store(self.table[name], value)

    # ---- physics --------------------------------------------------------------------------
    def speed_ticks_s(self) -> float:
        return mx28.speed_ticks_per_s(self.protocol, self.get("speed"))

    def update(self, now: float) -> None:
        """Advance the motion to ``now`` (monotonic s)."""
        dt = max(0.0, now - self._t)
        self._t = now
        moving = False
        limit_name = "torque_limit" if self.protocol == 1 else "goal_pwm"
        if self.get("torque_enable") and self.get(limit_name) > 0:
            err = self.get("goal_position") - self.position
            step = self.speed_ticks_s() * dt
            if abs(err) <= step:
                self.position = float(self.get("goal_position"))
            else:
                self.position += step if err > 0 else -step
                moving = True
        self.set("present_position", int(round(self.position)))
        self.set("moving", int(moving))

    def shutdown(self, bit: int) -> None:
        """A shutdown fault: torque off (P1 also drops the torque limit to 0)."""
        self.hardware_error |= bit
        self.set("torque_enable", 0)
        if self.protocol == 1:
            self.set("torque_limit", 0)
        else:
            self.set("hardware_error", self.hardware_error)
        if bit == 0x04:
            self.set("present_temperature", 85)

    def error_byte(self, code: int = 0) -> int:
        """Status error byte: P1 bits (faults | instruction bits); P2 alert bit + error number."""
        if self.protocol == 1:
            return code | self.hardware_error
        return (dx.P2_ALERT if self.hardware_error else 0) | code

    # ---- instructions -----------------------------------------------------------------------
    def read(self, address: int, length: int, now: float) -> tuple[int, bytes]:
        self.update(now)
        if address + length > len(self.mem) or length <= 0:
            return (0x08 if self.protocol == 1 else 0x04), b""
        return 0, bytes(self.mem[address:address + length])

    def write(self, address: int, data: bytes, now: float) -> int:
        """Apply a WRITE; return the error code (P1 bits / P2 number) of the reply."""
        self.update(now)
        p1 = self.protocol == 1
        if address + len(data) > len(self.mem) or not data:
            return 0x08 if p1 else 0x04
        fields = [f for f in self.table.values() if address <= f.address < address + len(data)]
        for f in fields:
            if f.access != "RW":
                return 0x08 if p1 else 0x07
            if not p1 and f.eeprom and self.get("torque_enable"):
                return 0x07  # P2: EEPROM is locked while torque is on
        goal = self.table["goal_position"]
        if any(f.name == "goal_position" for f in fields):
            value = dx.from_le(bytes(data[goal.address - address:goal.address - address + goal.size]), signed=goal.signed)
            lo, hi = self.get("min_position"), self.get("max_position")
            if value < lo or value > hi:
                self.rejected_goals.append(value)
                return 0x02 if p1 else 0x06  # angle limit / data limit: the goal is not taken
            self.goal_log.append((now, value))
        if any(f.name == "torque_enable" for f in fields) and data[self.table["torque_enable"].address - address] \
                and self.hardware_error:
            return 0 if p1 else 0x01  # a shut-down servo does not re-enable (P2: result fail)
        self.mem[address:address + len(data)] = data
        return 0

    def reboot(self) -> None:
        pid = self.id
        pos = self.position
        self.__init__(pid, self.protocol, int(round(pos)))


class Emulator:
    """MX-28 servos ``ids`` speaking ``protocol`` on a new pseudo-terminal at ``baud``.

    Use as a context manager or call :meth:`start` / :meth:`stop`. ``return_delay_us`` sets every
    servo's return delay (None keeps the factory 500 us). Thread-safe :meth:`inject`/:meth:`clear`."""

    def __init__(self, protocol: int = 1, ids=(1, 2), baud: int = 1_000_000, return_delay_us: float | None = None,
                 position_ticks: int = 2048, realtime: bool = True):
        if protocol not in (1, 2):
            raise ValueError(f"protocol must be 1 or 2, got {protocol!r}")
        self.protocol = protocol
        self.baud = int(baud)
        self.realtime = realtime
        self.servos = {i: EmulatedServo(i, protocol, position_ticks) for i in ids}
        if return_delay_us is not None:
            for s in self.servos.values():
                s.set("return_delay", int(round(return_delay_us / 2)))
        self.lock = threading.RLock()
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        attrs = termios.tcgetattr(self._slave)
        code = next((c for c, b in _BAUD_CONST.items() if b == self.baud), None)
        if code is not None:
            attrs[4] = attrs[5] = code
            termios.tcsetattr(self._slave, termios.TCSANOW, attrs)
        self.port = os.ttyname(self._slave)
        self.parser = dx.PacketParser(protocol)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._banner_pending = False
        self.vanished = False
        self.packets_in = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.wrong_baud_bytes = 0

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
            raise ValueError(f"unknown fault {fault!r}; choose from {', '.join(FAULTS)}")
        with self.lock:
            if fault == "vanish":
                self.vanished = True
                self._close_fds()
                return
            if fault == "banner":
                self._banner_pending = True
                return
            targets = list(self.servos.values()) if servo_id is None else [self.servos[servo_id]]
            for s in targets:
                if fault == "mute":
                    s.faults.mute = True
                elif fault == "corrupt":
                    s.faults.corrupt = int(kw.get("count", -1))
                elif fault == "slow":
                    s.faults.slow_s = float(kw.get("delay_s", 0.05))
                elif fault == "overload":
                    s.shutdown(0x20)
                elif fault == "overheating":
                    s.shutdown(0x04)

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

    def _serve(self) -> None:
        while True:
            stopping = self._stop.is_set()
            fd = self._master
            if fd < 0:
                return
            try:
                # when asked to stop, still take what the host already wrote (its last command,
                # e.g. the executor's hold-position broadcast), then leave
                ready, _, _ = select.select([fd], [], [], 0.0 if stopping else 0.05)
                if not ready:
                    if stopping:
                        return
                    continue
                data = os.read(fd, 4096)
            except OSError:
                if self.vanished or stopping:
                    return
                time.sleep(0.005)  # no host has the slave open yet (EIO); wait for one
                continue
            t_rx = time.monotonic()
            self.bytes_in += len(data)
            host = self._host_baud()
            if host is not None and host != self.baud:
                self.wrong_baud_bytes += len(data)  # framing errors on a real bus: nobody answers
                continue
            for pkt in self.parser.feed(data):
                self.packets_in += 1
                self._handle(pkt, t_rx)

    def _byte_s(self) -> float:
        return 10.0 / self.baud

    def _handle(self, pkt: dx.Packet, t_rx: float) -> None:
        with self.lock:
            replies = self._execute(pkt, t_rx)
            if self._banner_pending and replies:
                replies.insert(0, (0.0, OPENCM_BANNER, None))
                self._banner_pending = False
        # the instruction was on the wire for len * 10 / baud; the pty delivered it at once
        t = t_rx + self._byte_s() * len(dx.encode_instruction(self.protocol, pkt.id, pkt.instruction, pkt.params))
        for delay, data, _servo in replies:
            t += delay + self._byte_s() * len(data)
        if not replies:
            return
        # one write when the last answer of the chain would be complete: the host needs all of them
        # before it acts, and the OpenCM's USB frames batch the bytes anyway; one wake-up per
        # request keeps the emulator's timing steady on a busy machine
        if self.realtime:
            wait = t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        data = b"".join(d for _, d, _ in replies)
        with self.lock:
            if self._master < 0:
                return
            try:
                os.write(self._master, data)
                self.bytes_out += len(data)
            except OSError:
                return

    def _status(self, servo: EmulatedServo, code: int, params: bytes = b"") -> tuple[float, bytes, EmulatedServo] | None:
        """One answer of ``servo`` (None if muted), after its return delay and any injected delay."""
        if servo.faults.mute:
            return None
        data = dx.encode_status(self.protocol, servo.id, servo.error_byte(code), params)
        if servo.faults.corrupt:
            data = data[:-1] + bytes(((data[-1] ^ 0x5A),))
            if servo.faults.corrupt > 0:
                servo.faults.corrupt -= 1
        delay = servo.get("return_delay") * mx28.RETURN_DELAY_S_PER_UNIT + servo.faults.slow_s
        return delay, data, servo

    def _execute(self, pkt: dx.Packet, now: float) -> list:
        p1 = self.protocol == 1
        inst = pkt.instruction
        srl_name = "status_return_level"
        out = []

        def answer(servo, code=0, params=b"", level=2):
            if pkt.id == dx.BROADCAST_ID and inst != dx.PING:
                return
            if servo.get(srl_name) < level and inst != dx.PING:
                return
            r = self._status(servo, code, params)
            if r is not None:
                out.append(r)

        if inst in (dx.SYNC_WRITE, dx.BULK_READ, dx.SYNC_READ, dx.BULK_WRITE):
            return self._execute_group(pkt, now)
        targets = list(self.servos.values()) if pkt.id == dx.BROADCAST_ID else \
            ([self.servos[pkt.id]] if pkt.id in self.servos else [])
        for s in sorted(targets, key=lambda s: s.id):
            prm = pkt.params
            if inst == dx.PING:
                extra = b"" if p1 else dx.le(s.get("model_number"), 2) + dx.le(s.get("firmware"), 1)
                r = self._status(s, 0, extra)
                if r is not None:
                    out.append(r)
            elif inst == dx.READ:
                if p1 and len(prm) == 2:
                    addr, n = prm[0], prm[1]
                elif not p1 and len(prm) == 4:
                    addr, n = dx.from_le(prm[:2]), dx.from_le(prm[2:])
                else:
                    answer(s, 0x40 if p1 else 0x05, level=1)
                    continue
                code, data = s.read(addr, n, now)
                answer(s, code, data, level=1)
            elif inst == dx.WRITE:
                if len(prm) < (2 if p1 else 3):
                    answer(s, 0x40 if p1 else 0x05)
                    continue
                addr, data = (prm[0], prm[1:]) if p1 else (dx.from_le(prm[:2]), prm[2:])
                answer(s, s.write(addr, data, now))
            elif inst == dx.REBOOT and not p1:
                s.reboot()
                answer(s, 0)
            else:
                answer(s, 0x40 if p1 else 0x02)
        return out

    def _execute_group(self, pkt: dx.Packet, now: float) -> list:
        p1 = self.protocol == 1
        prm = pkt.params
        out = []
        if pkt.instruction == dx.SYNC_WRITE:
            if p1:
                addr, size, body = prm[0], prm[1], prm[2:]
            else:
                addr, size, body = dx.from_le(prm[:2]), dx.from_le(prm[2:4]), prm[4:]
            for k in range(0, len(body) - size, size + 1):
                sid = body[k]
                if sid in self.servos:
                    self.servos[sid].write(addr, body[k + 1:k + 1 + size], now)
            return out
        if pkt.instruction == dx.BULK_READ and p1:
            items = [(prm[k + 1], prm[k + 2], prm[k]) for k in range(1, len(prm) - 2, 3)]
        elif pkt.instruction == dx.SYNC_READ and not p1:
            addr, n = dx.from_le(prm[:2]), dx.from_le(prm[2:4])
            items = [(sid, addr, n) for sid in prm[4:]]
        else:
            return out  # P2 BULK_READ/BULK_WRITE are not used by espin
        for sid, addr, n in items:
            s = self.servos.get(sid)
            if s is None:
                break  # nobody answers for this ID, and the servos after it wait for it forever
            code, data = s.read(addr, n, now)
            r = self._status(s, code, data)
            if r is None:
                break  # a silent servo breaks the reply chain, as on a real bus
            out.append(r)
        return out


def main(argv=None) -> int:
    """``python -m hw.emulator [--protocol 1|2] [--ids 1,2] [--baud B] [--return-delay-us US]``."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m hw.emulator", description="MX-28 emulator on a pty")
    add_emulator_arguments(ap)
    return run_emulator_cli(ap.parse_args(argv))


def add_emulator_arguments(ap) -> None:
    ap.add_argument("--protocol", type=int, choices=(1, 2), default=1, help="Dynamixel protocol (default 1)")
    ap.add_argument("--ids", default="1,2", help="servo IDs, comma-separated (default 1,2)")
    ap.add_argument("--baud", type=int, default=1_000_000, help="bus baud rate (default 1000000)")
    ap.add_argument("--return-delay-us", type=float, default=None,
                    help="return delay of every servo, us (default: the factory 500 us)")
    ap.add_argument("--fault", action="append", default=[], metavar="KIND:ID@SECONDS",
                    help=f"inject a fault after SECONDS (KIND: {', '.join(FAULTS)}; ID optional), e.g. mute:1@5")
    ap.add_argument("--for-s", type=float, default=None, help="stop after this many seconds (default: until Ctrl-C)")


def _parse_fault(text: str) -> tuple[str, int | None, float]:
    kind, _, when = text.partition("@")
    kind, _, sid = kind.partition(":")
    if kind not in FAULTS:
        raise ValueError(f"--fault {text!r}: unknown fault {kind!r}; choose from {', '.join(FAULTS)}")
    try:
        return kind, (int(sid) if sid else None), (float(when) if when else 0.0)
    except ValueError:
        raise ValueError(f"--fault {text!r}: expected KIND:ID@SECONDS, e.g. mute:1@5") from None


def run_emulator_cli(args) -> int:
    import sys

    try:
        ids = tuple(int(x) for x in str(args.ids).split(",") if x.strip())
    except ValueError:
        print(f"--ids {args.ids!r}: expected integers like 1,2", file=sys.stderr)
        return 2
    import signal

    faults = [_parse_fault(f) for f in args.fault]
    # SIGTERM (kill, a closing terminal) stops it like Ctrl-C; also when started in the
    # background, where the shell ignores SIGINT
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    emu = Emulator(args.protocol, ids, args.baud, args.return_delay_us).start()
    print(emu.port, flush=True)
    print(f"MX-28 emulator: protocol {args.protocol}, IDs {list(ids)}, {args.baud} baud on {emu.port}; "
          "Ctrl-C to stop", file=sys.stderr, flush=True)
    t0 = time.monotonic()

    def console():
        # type 'mute 2', 'overload 1', 'clear', 'vanish' ... in the emulator's terminal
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
            except (ValueError, KeyError) as e:
                print(f"? {e}; commands: {', '.join(FAULTS)} [ID], clear [ID]", file=sys.stderr, flush=True)

    if sys.stdin is not None and not sys.stdin.closed:
        threading.Thread(target=console, daemon=True).start()
    try:
        pending = sorted(faults, key=lambda f: f[2])
        while args.for_s is None or time.monotonic() - t0 < args.for_s:
            now = time.monotonic() - t0
            while pending and pending[0][2] <= now:
                kind, sid, _ = pending.pop(0)
                emu.inject(kind, sid)
                print(f"injected {kind}" + (f" into servo {sid}" if sid else ""), file=sys.stderr, flush=True)
            time.sleep(0.02)
    except KeyboardInterrupt:
        pass
    finally:
        emu.stop()
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
