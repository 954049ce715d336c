"""The safe stop: what the executor sends when a run must end early, in this order.

1. **The stage first**: a broadcast SYNC_WRITE of the stage's goal = where it was last read (so the
   tube stops going in or out).
2. **Then the bends**: one broadcast SYNC_WRITE holding both sections where they were last read
   (broadcast: a muted or dead servo cannot block the stop with a missing reply).
3. **The high voltage off** (output mode), or the operator told to switch it off.
4. Torque off for every axis, only if ``safety.torque_off_on_abort`` says so.

Every command is clamped to the axis's range only as a last resort (the held positions are read
back positions, inside the range already). Returns what was done, for the log and the one-line
message, and the times each step went out.
"""

from __future__ import annotations

from hw.bus.bus import Bus
from hw.errors import PortVanished
from hw.rig.axes import Axis
from planner.core.errors import HardwareError


def _hold(bus: Bus, goal_field, axes: list[Axis], ticks: list[int]) -> None:
    bus.sync_write(goal_field.address, goal_field.size,
                   {a.id: int(min(max(v, a.min_ticks), a.max_ticks)) for a, v in zip(axes, ticks, strict=True)})


def command_stop(bus: Bus, axes: list[Axis], held: list[int] | None, goal_field, hv, torque_off: bool,
                 now) -> tuple[str, dict]:
    """Stop every axis at ``held`` (ticks per axis, stage last) and switch off what must be;
    ``hv`` is the run's :class:`hw.rig.jet_switch.HvSwitch` (or None). Returns (what was done, the
    time of each step, s since the run's start)."""
    times: dict[str, float] = {}
    done: list[str] = []
    try:
        if held is not None and goal_field is not None:
            stage = [(a, v) for a, v in zip(axes, held, strict=True) if a.is_stage]
            if stage:
                _hold(bus, goal_field, [stage[0][0]], [stage[0][1]])
                times["stage_stopped_t_s"] = round(now(), 6)
                done.append(f"stage stopped at {stage[0][1]} ticks")
            bends = [(a, v) for a, v in zip(axes, held, strict=True) if not a.is_stage]
            _hold(bus, goal_field, [a for a, _ in bends], [v for _, v in bends])
            times["bends_held_t_s"] = round(now(), 6)
            done.append(f"holding position {[v for _, v in bends]}" + ("" if torque_off else " with torque on"))
        else:
            done.append("servos hold their last goal")
        if hv is not None and (text := hv.stop()):
            times["hv_t_s"] = round(now(), 6)
            done.append(text)
        if torque_off:
            f = bus.table["torque_enable"]
            bus.sync_write(f.address, f.size, {a.id: 0 for a in axes})
            done.append("torque off")
        return ", ".join(done), times
    except (PortVanished, HardwareError, OSError) as e:
        return f"could not command the stop ({e}); switch the 12 V supply off", times
