"""Emulated servos (MX-28 by default), without any I/O: each one's control table, motion and
injected faults, and the status packets a chain of them sends back for an instruction packet.

- a control table per servo (the model's, :mod:`planner.model.servos`) with factory defaults, EEPROM/RAM access rules,
  angle limits enforced on goal positions (P1 'angle limit' bit / P2 'data limit' error);
- motion: the present position moves towards the goal at the moving speed (P1 moving speed,
  P2 profile velocity; 0 = the model's no-load speed), only with torque on and a torque limit > 0;
  present speed and present load follow (a free move costs FREE_LOAD_PERCENT of the torque);
- multi-turn mode (P1: both angle limits at the top tick; P2: extended position mode) for the
  insertion stage: signed goals within the model's multi-turn limit, the multi-turn / homing offset added
  to every position the servo reports and takes;
- answers: status return level 0/1/2; broadcast instructions get no answer (PING always
  does); chained replies of BULK_READ/SYNC_READ come in request order and a silent servo breaks
  the chain, as on a real bus; each answer comes after the servo's return delay (MX-28: 2 us per
  unit, factory 250 = 0.5 ms) and any injected delay;
- servo faults (:func:`inject_servo_fault`): ``mute``, ``corrupt`` its answers, ``slow``
  answers, ``overload`` or ``overheating`` (shutdown: torque off), ``stall`` (an obstruction:
  the axis stops where it is and its load rises to the torque limit), ``drag`` (it moves at a
  fraction of its speed, as against friction).

The pty server that feeds packets in and writes answers out on time is :mod:`hw.emulator.emulator`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from hw.bus import dynamixel as dx
from hw.bus import servo_facts

SERVO_FAULTS = ("mute", "corrupt", "overload", "overheating", "slow", "stall", "drag")
"""Faults injected into one servo (or every servo)."""

P1_OVERLOAD, P1_OVERHEATING = 0x20, 0x04
"""P1 status error bits (also the P2 hardware error bits) of the two shutdown faults."""
FREE_LOAD_PERCENT = 8.0
"""Load of a free move (friction), % of the maximum torque."""

Reply = tuple[float, bytes]
"""One status packet on the wire: (delay after the previous byte on the bus, s; its bytes)."""


@dataclass
class ServoFaults:
    """Injected faults of one emulated servo."""

    mute: bool = False
    """Never answer (a broken cable or a servo with another ID)."""
    corrupt: int = 0
    """Corrupt this many further answers (flip the last byte); -1 = all."""
    slow_s: float = 0.0
    """Extra delay before every answer, s."""
    stall: bool = False
    """The axis is blocked where it stands (its load rises to the torque limit)."""
    drag: float = 1.0
    """The axis moves at this fraction of its speed (a heavy load, friction); 1 = free."""


class EmulatedServo:
    """One servo of ``model``: its control table and its motion, answering with the model number
    of that model's ``protocol`` firmware. Not thread-safe; the Emulator holds a lock."""

    def __init__(self, servo_id: int, protocol: int, position_ticks: int | None = None, now: float | None = None,
                 model: servo_facts.ServoModel = servo_facts.SERVO):
        """``position_ticks``: where it stands at power-on (default the model's zero); ``now``: the
        emulator clock's time at power-on, s (default ``time.monotonic()``)."""
        self.protocol = protocol
        self.model = model
        self.table = model.table(protocol)
        self.mem = bytearray(model.facts(protocol).table_size)
        if position_ticks is None:
            position_ticks = model.zero_ticks
        for f in self.table.values():
            self._store(f, f.default)
        self._store(self.table["id"], servo_id)
        if protocol == 1:
            self._store(self.table["baud"], 1)  # the rig's servos are set to 1 Mbps
        else:
            self._store(self.table["baud"], 3)
        self.position = float(position_ticks)
        self._store(self.table["goal_position"], position_ticks)
        self._t = time.monotonic() if now is None else now
        self.faults = ServoFaults()
        self.hardware_error = 0  # P2 bits / the P1 error bits it maps to
        self.goal_log: list[tuple[float, int]] = []
        """Every goal position this servo accepted: (emulator clock s when its packet arrived, ticks)."""
        self.rejected_goals: list[int] = []
        """Goal positions refused because they lay outside the angle limits."""

    # ---- table access --------------------------------------------------------------------
    @property
    def id(self) -> int:
        return self.get("id")

    def _store(self, f: servo_facts.Field, value: int) -> None:
        self.mem[f.address:f.address + f.size] = dx.le(value, f.size)

    def get(self, name: str) -> int:
        f = self.table[name]
        return dx.from_le(bytes(self.mem[f.address:f.address + f.size]), signed=f.signed)

    def set(self, name: str, value: int) -> None:
        self._store(self.table[name], value)

    # ---- physics --------------------------------------------------------------------------
    def speed_ticks_s(self) -> float:
        return servo_facts.speed_ticks_per_s(self.protocol, self.get("speed"), self.model)

    @property
    def multi_turn(self) -> bool:
        """P1: both angle limits at the top tick; P2: extended position mode."""
        if self.protocol == 1:
            return self.get("min_position") == self.get("max_position") == servo_facts.max_tick(self.model)
        return self.get("operating_mode") == servo_facts.extended_position_mode(self.model)

    @property
    def offset(self) -> int:
        """Added to the actual position in everything the servo reports and takes, ticks."""
        if self.protocol == 1:
            return self.get("multi_turn_offset") if self.multi_turn else 0
        return self.get("homing_offset")

    def goal(self) -> int:
        """The goal register in the reported frame (signed in multi-turn mode)."""
        g = self.get("goal_position")
        return servo_facts.signed16(g) if self.protocol == 1 and self.multi_turn else g

    def goal_range(self) -> tuple[int, int]:
        """Goals this servo takes (others get the angle-limit / data-limit error)."""
        if not self.multi_turn:
            return self.get("min_position"), self.get("max_position")
        lim = servo_facts.multi_turn_limit_ticks(self.protocol, self.model)
        return -lim, lim

    def _torque_cap_percent(self) -> float:
        if self.protocol == 1:
            return 100.0 * self.get("torque_limit") / 1023
        return 100.0 * self.get("goal_pwm") / 885

    def update(self, now: float) -> None:
        """Advance the motion to ``now`` (emulator clock, s) and refresh position, speed, load."""
        dt = max(0.0, now - self._t)
        self._t = now
        moving, velocity, load = False, 0.0, 0.0
        if self.get("torque_enable") and self._torque_cap_percent() > 0:
            err = (self.goal() - self.offset) - self.position
            if self.faults.stall and abs(err) > 0.5:  # blocked: it pushes with all it may, and stays
                moving, load = True, float(np.sign(err)) * self._torque_cap_percent()
            else:
                step = self.speed_ticks_s() * self.faults.drag * dt
                if abs(err) <= step:
                    self.position += err
                else:
                    self.position += step if err > 0 else -step
                    moving, velocity = True, float(np.sign(err)) * self.speed_ticks_s() * self.faults.drag
                    load = float(np.sign(err)) * min(FREE_LOAD_PERCENT, self._torque_cap_percent())
        self.set("present_position", int(round(self.position)) + self.offset)
        self.set("moving", int(moving))
        self.set("present_load", servo_facts.load_raw(self.protocol, load))
        rpm = velocity * 60 / self.model.ticks_per_rev
        unit = self.model.facts(self.protocol).speed_rpm_per_unit
        if self.protocol == 1:
            units = min(1023, int(round(abs(rpm) / unit)))
            self.set("present_speed", units | (0x400 if rpm < 0 else 0))
        else:
            self.set("present_velocity", int(round(rpm / unit)))

    def shutdown(self, bit: int) -> None:
        """A shutdown fault: torque off (P1 also drops the torque limit to 0)."""
        self.hardware_error |= bit
        self.set("torque_enable", 0)
        if self.protocol == 1:
            self.set("torque_limit", 0)
        else:
            self.set("hardware_error", self.hardware_error)
        if bit == P1_OVERHEATING:
            self.set("present_temperature", 85)

    def error_byte(self, code: int = 0) -> int:
        """Status error byte: P1 bits (faults | instruction bits); P2 alert bit + error number."""
        if self.protocol == 1:
            return code | self.hardware_error
        return (dx.P2_ALERT if self.hardware_error else 0) | code

    def status(self, code: int, params: bytes = b"") -> Reply | None:
        """This servo's answer with error ``code`` (None if muted), after its return delay and
        any injected delay; an injected corruption flips its last byte."""
        if self.faults.mute:
            return None
        data = dx.encode_status(self.protocol, self.id, self.error_byte(code), params)
        if self.faults.corrupt:
            data = data[:-1] + bytes(((data[-1] ^ 0x5A),))
            if self.faults.corrupt > 0:
                self.faults.corrupt -= 1
        delay = self.get("return_delay") * self.model.return_delay_s_per_unit + self.faults.slow_s
        return delay, data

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
            raw = bytes(data[goal.address - address:goal.address - address + goal.size])
            value = dx.from_le(raw, signed=goal.signed or self.multi_turn)
            lo, hi = self.goal_range()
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
        self.__init__(pid, self.protocol, int(round(pos)), self._t)


def inject_servo_fault(servo: EmulatedServo, fault: str, **kw) -> None:
    """Inject ``fault`` (one of SERVO_FAULTS) into ``servo``. ``corrupt`` takes ``count``
    (default -1 = every answer); ``slow`` takes ``delay_s`` (default 0.05); ``drag`` takes
    ``fraction`` of the speed left (default 0.3)."""
    if fault == "mute":
        servo.faults.mute = True
    elif fault == "corrupt":
        servo.faults.corrupt = int(kw.get("count", -1))
    elif fault == "slow":
        servo.faults.slow_s = float(kw.get("delay_s", 0.05))
    elif fault == "overload":
        servo.shutdown(P1_OVERLOAD)
    elif fault == "overheating":
        servo.shutdown(P1_OVERHEATING)
    elif fault == "stall":
        servo.faults.stall = True
    elif fault == "drag":
        servo.faults.drag = float(kw.get("fraction", 0.3))


# ---- a chain of servos answering one packet ------------------------------------------------------
def answer(servos: dict[int, EmulatedServo], protocol: int, pkt: dx.Packet, now: float) -> list[Reply]:
    """The status packets ``servos`` (by ID) send back for instruction ``pkt`` received at
    ``now`` (monotonic s), in wire order; the instruction takes effect on them."""
    if pkt.instruction in (dx.SYNC_WRITE, dx.BULK_READ, dx.SYNC_READ, dx.BULK_WRITE):
        return _answer_group(servos, protocol, pkt, now)
    targets = list(servos.values()) if pkt.id == dx.BROADCAST_ID else ([servos[pkt.id]] if pkt.id in servos else [])
    out = []
    for s in sorted(targets, key=lambda s: s.id):
        r = _answer_one(s, pkt, now)
        if r is not None:
            out.append(r)
    return out


def _reply(servo: EmulatedServo, pkt: dx.Packet, code: int, params: bytes = b"", level: int = 2) -> Reply | None:
    """``servo``'s answer to ``pkt`` unless it is a broadcast or its status return level is below
    ``level`` (1: READ answers, 2: every instruction)."""
    if pkt.id == dx.BROADCAST_ID or servo.get("status_return_level") < level:
        return None
    return servo.status(code, params)


def _answer_one(s: EmulatedServo, pkt: dx.Packet, now: float) -> Reply | None:
    """One servo's answer to PING, READ, WRITE, REBOOT (P2) or anything else (an error)."""
    p1 = s.protocol == 1
    inst, prm = pkt.instruction, pkt.params
    if inst == dx.PING:  # PING answers whatever the status return level, even a broadcast
        return s.status(0, b"" if p1 else dx.le(s.get("model_number"), 2) + dx.le(s.get("firmware"), 1))
    if inst == dx.READ:
        if p1 and len(prm) == 2:
            addr, n = prm[0], prm[1]
        elif not p1 and len(prm) == 4:
            addr, n = dx.from_le(prm[:2]), dx.from_le(prm[2:])
        else:
            return _reply(s, pkt, 0x40 if p1 else 0x05, level=1)
        code, data = s.read(addr, n, now)
        return _reply(s, pkt, code, data, level=1)
    if inst == dx.WRITE:
        if len(prm) < (2 if p1 else 3):
            return _reply(s, pkt, 0x40 if p1 else 0x05)
        addr, data = (prm[0], prm[1:]) if p1 else (dx.from_le(prm[:2]), prm[2:])
        return _reply(s, pkt, s.write(addr, data, now))
    if inst == dx.REBOOT and not p1:
        s.reboot()
        return _reply(s, pkt, 0)
    return _reply(s, pkt, 0x40 if p1 else 0x02)


def _answer_group(servos: dict[int, EmulatedServo], protocol: int, pkt: dx.Packet, now: float) -> list[Reply]:
    """SYNC_WRITE (no answer), and the chained answers of BULK_READ (P1) / SYNC_READ (P2)."""
    p1 = protocol == 1
    prm = pkt.params
    if pkt.instruction == dx.SYNC_WRITE:
        if p1:
            addr, size, body = prm[0], prm[1], prm[2:]
        else:
            addr, size, body = dx.from_le(prm[:2]), dx.from_le(prm[2:4]), prm[4:]
        for k in range(0, len(body) - size, size + 1):
            sid = body[k]
            if sid in servos:
                servos[sid].write(addr, body[k + 1:k + 1 + size], now)
        return []
    if pkt.instruction == dx.BULK_READ and p1:
        items = [(prm[k + 1], prm[k + 2], prm[k]) for k in range(1, len(prm) - 2, 3)]
    elif pkt.instruction == dx.SYNC_READ and not p1:
        addr, n = dx.from_le(prm[:2]), dx.from_le(prm[2:4])
        items = [(sid, addr, n) for sid in prm[4:]]
    else:
        return []  # P2 BULK_READ/BULK_WRITE are not used by espin
    out = []
    for sid, addr, n in items:
        s = servos.get(sid)
        if s is None:
            break  # nobody answers for this ID, and the servos after it wait for it forever
        code, data = s.read(addr, n, now)
        r = s.status(code, data)
        if r is None:
            break  # a silent servo breaks the reply chain, as on a real bus
        out.append(r)
    return out
