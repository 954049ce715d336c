"""``--port sim`` runs that start with the tube already in: the emulated rig set up as espin leaves
the real one after an insertion with ``--stay`` (so ``espin execute PLAN --retract --port sim``
and a sweep-only run of a phantom plan can be watched with no hardware)."""

from __future__ import annotations

from hw.bus import servo_facts
from hw.emulator.emulator import Emulator


def prepare_inserted(emu: Emulator, stage_id: int, stage_ticks: int, section_ticks: dict[int, int]) -> None:
    """The emulated stage ``stage_id`` homed, in multi-turn mode, torque on, holding the tube at
    ``stage_ticks``; each section servo {id: ticks} holding that pose (the first phase's start)."""
    with emu.lock:
        s = emu.servos[stage_id]
        if s.protocol == 1:
            s.set("min_position", servo_facts.max_tick(s.model))
            s.set("max_position", servo_facts.max_tick(s.model))
            s.set("multi_turn_offset", stage_ticks - int(round(s.position)))
        else:
            s.set("operating_mode", servo_facts.extended_position_mode(s.model))
            s.set("homing_offset", stage_ticks - int(round(s.position)))
        s.set("goal_position", stage_ticks)
        s.set("torque_enable", 1)
        s.update(emu.clock())
        for sid, ticks in section_ticks.items():
            b = emu.servos[sid]
            b.position = float(ticks)
            b.set("goal_position", int(ticks))
            b.set("torque_enable", 1)
            b.update(emu.clock())
