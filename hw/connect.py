"""Bring a rig's servos up for a run: find each one, refuse what is not safe to drive, set the
servo's own limits from the rig, and switch torque on holding where it stands.

Per servo, in rig order: PING (no answer: wrong ID, baud or protocol, or unpowered), the model
number (an MX-28 is 29 under Protocol 1.0, 30 under 2.0), a shutdown state (overload,
overheating: a person must recover it first), then with torque off (Protocol 2.0 writes EEPROM
only then) the angle limits = the rig's calibrated ``[min_ticks, max_ticks]``, the return delay,
the torque cap, and the goal = the present position. Torque comes on for all servos last.
"""

from __future__ import annotations

from collections.abc import Callable

from hw import dynamixel as dx
from hw import mx28
from hw.bus import Bus
from hw.errors import BusTimeout, StopRun
from hw.rig import Rig, ServoConfig
from hw.runlog import RunLog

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


def torque_on(bus: Bus, rig: Rig) -> None:
    """Torque on for every servo of ``rig`` (each holds the goal :func:`connect_servos` set)."""
    for servo in rig.servos:
        bus.write_field(servo.id, "torque_enable", 1, **connect_kw(rig))


def _identify(bus: Bus, servo: ServoConfig, kw: dict) -> tuple[int, int]:
    """(model number, firmware version) of ``servo``; StopRun unless it answers as an MX-28."""
    expect = mx28.MODEL_NUMBER[bus.protocol]
    try:
        model = bus.ping(servo.id, **kw)
    except BusTimeout:
        raise StopRun(f"servo {servo.id} ({servo.section}) does not answer on {bus.port} at {bus.baud} baud, "
                      f"protocol {bus.protocol}; check power, ID, --baud and --protocol", "timeout", servo.id) from None
    if model != expect:
        raise StopRun(f"servo {servo.id} ({servo.section}) is model {model}, expected an MX-28 under protocol "
                      f"{bus.protocol} (model {expect}); check --protocol or the servo", "model", servo.id)
    return model, bus.read_field(servo.id, "firmware", **kw)


def _refuse_shut_down(bus: Bus, servo: ServoConfig, kw: dict) -> None:
    """A servo that has shut down (overload, overheating) must be recovered by a person first."""
    if bus.protocol == 2:
        faults = dx.hardware_error_faults(bus.read_field(servo.id, "hardware_error", **kw))
    else:
        (status,) = bus.transact(servo.id, dx.PING, b"", **kw)
        faults = [f for f in status.faults() if f in dx.SHUTDOWN_FAULTS]
    if faults:
        raise StopRun(f"servo {servo.id} ({servo.section}) reports {', '.join(faults)} before the start; "
                      + ("reboot it (Protocol 2.0) or " if bus.protocol == 2 else "") + "power-cycle it and let it cool",
                      faults[0], servo.id)


def _configure(bus: Bus, rig: Rig, servo: ServoConfig, kw: dict) -> int:
    """Write the rig's limits to ``servo`` with torque off and hold it where it is; return its
    present position, ticks."""
    bus.write_field(servo.id, "torque_enable", 0, **kw)  # EEPROM (P2) needs torque off
    for name, value in (("min_position", servo.min_ticks), ("max_position", servo.max_ticks),
                        ("return_delay", int(round(rig.return_delay_us / 2)))):
        if bus.read_field(servo.id, name, **kw) != value:  # spare the EEPROM
            bus.write_field(servo.id, name, value, **kw)
    if bus.protocol == 1:
        bus.write_field(servo.id, "torque_limit", int(round(rig.torque_limit_fraction * P1_TORQUE_LIMIT_MAX)), **kw)
    else:
        bus.write_field(servo.id, "goal_pwm", int(round(rig.torque_limit_fraction * P2_GOAL_PWM_MAX)), **kw)
    pos = bus.read_field(servo.id, "present_position", **kw)
    # hold where it is when torque comes on
    bus.write_field(servo.id, "goal_position", min(max(pos, servo.min_ticks), servo.max_ticks), **kw)
    return pos
