"""``--port sim`` runs that start with the tube already in: the emulated rig set up as espin leaves
the real one after an insertion with ``--stay`` (so ``espin execute PLAN --retract --port sim``
and a sweep-only run of a phantom plan can be watched with no hardware)."""

from __future__ import annotations

from hw.bus import servo_facts
from hw.emulator.emulator import Emulator
from hw.rig.rig import Rig
from hw.run.setpoints import Setpoints


def prepare_inserted(emu: Emulator, rig: Rig, first: Setpoints) -> None:
    """The emulated stage homed, in multi-turn mode, torque on, holding the tube where ``first``
    (the run's first phase) starts; the sections holding that phase's start pose."""
    st = rig.stage
    target = int(st.ticks(first.pushed_mm()[0]))
    with emu.lock:
        s = emu.servos[st.id]
        if s.protocol == 1:
            s.set("min_position", servo_facts.MAX_TICK)
            s.set("max_position", servo_facts.MAX_TICK)
            s.set("multi_turn_offset", target - int(round(s.position)))
        else:
            s.set("operating_mode", servo_facts.P2_EXTENDED_POSITION_MODE)
            s.set("homing_offset", target - int(round(s.position)))
        s.set("goal_position", target)
        s.set("torque_enable", 1)
        s.update(emu.clock())
        for k, servo in enumerate(rig.servos):
            b = emu.servos[servo.id]
            b.position = float(first.sent_ticks[0][k])
            b.set("goal_position", int(first.sent_ticks[0][k]))
            b.set("torque_enable", 1)
            b.update(emu.clock())
