"""Bring a rig's servos up for a run: find each one, refuse what is not safe to drive, set the
servo's own limits from the rig, and switch torque on holding where it stands.

Per section servo, in rig order: PING (no answer: wrong ID, baud or protocol, or unpowered), the
model number (an MX-28 is 29 under Protocol 1.0, 30 under 2.0), a shutdown state (overload,
overheating: a person must recover it first), then with torque off (Protocol 2.0 writes EEPROM
only then) the angle limits = the rig's calibrated ``[min_ticks, max_ticks]``, the return delay,
the torque cap, and the goal = the present position. Torque comes on for all servos last.

The insertion stage (:func:`connect_stage`): the same checks, then multi-turn mode (P1: both
angle limits at the top tick; P2: extended position mode). A stage whose torque is still on from an
earlier espin run keeps its position reading (it is *trusted*: espin homed it and it kept power); any
other must be homed (:func:`home_stage`) before it may move the tube.
"""

from __future__ import annotations

from collections.abc import Callable

from hw.bus import dynamixel as dx
from hw.bus import servo_facts
from hw.bus.bus import Bus
from hw.errors import BusTimeout, StopRun
from hw.rig.rig import Rig, ServoConfig
from hw.run.runlog import RunLog

P1_TORQUE_LIMIT_MAX = 1023
"""Protocol 1.0 torque limit register at 100 %."""
P2_GOAL_PWM_MAX = 885
"""Protocol 2.0 goal PWM register at 100 % (the MX-28's PWM limit)."""


def connect_kw(rig: Rig) -> dict:
    """Timeout and retries of the connect-time requests (patient: nothing streams yet)."""
    return {"timeout_s": max(0.05, rig.timeout_s), "retries": 2}


def connect_servos(bus: Bus, rig: Rig, log: RunLog, now: Callable[[], float]) -> list[int]:
    """Connect every servo of ``rig`` on ``bus`` (one ``connect`` record each in ``log``, stamped
    with ``now()`` s), torque still off; return the present positions, ticks. StopRun for a servo
    that cannot be driven; the bus's errors for one that stops answering."""
    kw = connect_kw(rig)
    present = []
    for servo in rig.servos:
        model, firmware = _identify(bus, servo, kw)
        _refuse_shut_down(bus, servo, kw)
        pos = _configure(bus, rig, servo, kw)
        present.append(pos)
        log.write({"event": "connect", "t_s": now(), "id": servo.id, "section": servo.section,
                   "model": model, "firmware": firmware, "present": pos})
    return present


def torque_on(bus: Bus, rig: Rig, ids=None) -> None:
    """Torque on for the servos ``ids`` (default the sections'); each holds the goal connecting set."""
    for i in rig.ids if ids is None else ids:
        bus.write_field(i, "torque_enable", 1, **connect_kw(rig))


def _torque_cap(bus: Bus, rig: Rig, servo_id: int, kw: dict) -> None:
    if bus.protocol == 1:
        bus.write_field(servo_id, "torque_limit", int(round(rig.torque_limit_fraction * P1_TORQUE_LIMIT_MAX)), **kw)
    else:
        bus.write_field(servo_id, "goal_pwm", int(round(rig.torque_limit_fraction * P2_GOAL_PWM_MAX)), **kw)


def _stage_position(bus: Bus, sid: int, kw: dict) -> int:
    """The stage's present position, signed (multi-turn), ticks."""
    raw = bus.read_field(sid, "present_position", **kw)
    return servo_facts.signed16(raw) if bus.protocol == 1 else raw


def _multi_turn(bus: Bus, sid: int, kw: dict) -> bool:
    if bus.protocol == 1:
        return bus.read_field(sid, "min_position", **kw) == bus.read_field(sid, "max_position", **kw) == servo_facts.max_tick()
    return bus.read_field(sid, "operating_mode", **kw) == servo_facts.extended_position_mode()


def connect_stage(bus: Bus, rig: Rig, log: RunLog, now: Callable[[], float]) -> tuple[int, bool]:
    """Connect the insertion stage: (present ticks, trusted). Trusted = torque still on in
    multi-turn mode (its reading is espin's homed one); otherwise it is set up with torque off
    and must be homed. StopRun for a servo that cannot be driven."""
    kw = connect_kw(rig)
    st = rig.stage
    model, firmware = _identify_id(bus, st.id, "the insertion stage", kw)
    _refuse_shut_down_id(bus, st.id, "the insertion stage", kw)
    trusted = bool(bus.read_field(st.id, "torque_enable", **kw)) and _multi_turn(bus, st.id, kw)
    if not trusted:
        bus.write_field(st.id, "torque_enable", 0, **kw)
        if bus.protocol == 1:
            for name in ("min_position", "max_position"):
                bus.write_field(st.id, name, servo_facts.max_tick(), **kw)
        else:
            bus.write_field(st.id, "operating_mode", servo_facts.extended_position_mode(), **kw)
        bus.write_field(st.id, "return_delay", int(round(rig.return_delay_us / 2)), **kw)
    _torque_cap(bus, rig, st.id, kw)
    pos = _stage_position(bus, st.id, kw)
    if trusted:  # hold exactly where it is
        bus.write_field(st.id, "goal_position", pos, **kw)
    log.write({"event": "connect", "t_s": now(), "id": st.id, "section": "stage", "model": model,
               "firmware": firmware, "present": pos, "trusted": trusted})
    return pos, trusted


def home_stage(bus: Bus, rig: Rig) -> int:
    """Take where the stage stands as home: write the multi-turn / homing offset so that it reads
    ``stage.home_ticks`` here, hold there, torque on. Returns the new reading (ticks)."""
    kw = connect_kw(rig)
    st = rig.stage
    bus.write_field(st.id, "torque_enable", 0, **kw)
    name = "multi_turn_offset" if bus.protocol == 1 else "homing_offset"
    old = bus.read_field(st.id, name, **kw)
    new = old + (st.home_ticks - _stage_position(bus, st.id, kw))
    if bus.protocol == 1 and abs(new) > servo_facts.multi_turn_offset_limit_ticks():
        raise StopRun(f"the insertion stage's offset {new} needed for home is beyond the MX-28's "
                      f"+-{servo_facts.multi_turn_offset_limit_ticks()}; power-cycle the stage servo and home again", "stage", st.id)
    bus.write_field(st.id, name, new, **kw)
    pos = _stage_position(bus, st.id, kw)
    bus.write_field(st.id, "goal_position", pos, **kw)
    bus.write_field(st.id, "torque_enable", 1, **kw)
    return pos


def _identify(bus: Bus, servo: ServoConfig, kw: dict) -> tuple[int, int]:
    return _identify_id(bus, servo.id, f"servo {servo.id} ({servo.section})", kw)


def _identify_id(bus: Bus, sid: int, name: str, kw: dict) -> tuple[int, int]:
    """(model number, firmware version) of servo ``sid`` (``name`` in messages); StopRun unless
    it answers as an MX-28."""
    expect = servo_facts.SERVO.facts(bus.protocol).model_number
    try:
        model = bus.ping(sid, **kw)
    except BusTimeout:
        hint = ("; a rig without an insertion stage: pass --manual-insertion, or delete [stage] from rig.toml"
                if "stage" in name else "")
        raise StopRun(f"{name} does not answer on {bus.port} at {bus.baud} baud, protocol {bus.protocol}; check power, "
                      f"ID, --baud and --protocol{hint}", "timeout", sid) from None
    if model != expect:
        raise StopRun(f"{name} is model {model}, expected an MX-28 under protocol {bus.protocol} (model {expect}); "
                      "check --protocol or the servo", "model", sid)
    return model, bus.read_field(sid, "firmware", **kw)


def _refuse_shut_down(bus: Bus, servo: ServoConfig, kw: dict) -> None:
    _refuse_shut_down_id(bus, servo.id, f"servo {servo.id} ({servo.section})", kw)


def _refuse_shut_down_id(bus: Bus, sid: int, name: str, kw: dict) -> None:
    """A servo that has shut down (overload, overheating) must be recovered by a person first."""
    if bus.protocol == 2:
        faults = dx.hardware_error_faults(bus.read_field(sid, "hardware_error", **kw))
    else:
        (status,) = bus.transact(sid, dx.PING, b"", **kw)
        faults = [f for f in status.faults() if f in dx.SHUTDOWN_FAULTS]
    if faults:
        raise StopRun(f"{name} reports {', '.join(faults)} before the start; "
                      + ("reboot it (Protocol 2.0) or " if bus.protocol == 2 else "") + "power-cycle it and let it cool",
                      faults[0], sid)


def _configure(bus: Bus, rig: Rig, servo: ServoConfig, kw: dict) -> int:
    """Write the rig's limits to ``servo`` with torque off and hold it where it is; return its
    present position, ticks."""
    bus.write_field(servo.id, "torque_enable", 0, **kw)  # EEPROM (P2) needs torque off
    for name, value in (("min_position", servo.min_ticks), ("max_position", servo.max_ticks),
                        ("return_delay", int(round(rig.return_delay_us / 2)))):
        if bus.read_field(servo.id, name, **kw) != value:  # spare the EEPROM
            bus.write_field(servo.id, name, value, **kw)
    _torque_cap(bus, rig, servo.id, kw)
    pos = bus.read_field(servo.id, "present_position", **kw)
    # hold where it is when torque comes on
    bus.write_field(servo.id, "goal_position", min(max(pos, servo.min_ticks), servo.max_ticks), **kw)
    return pos
