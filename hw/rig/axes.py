"""The servos a run drives, as axes: the two bending sections and, when it is used, the insertion
stage; and what one read-back of them asks and decodes.

Every cycle reads all axes at once. Protocol 1.0: one BULK_READ, the sections' present position
(address 36, 2 bytes) and the stage's position, speed and load (36..41, 6 bytes; its position is
signed in multi-turn mode). Protocol 2.0: one SYNC_READ, which reads the same bytes of every
servo: the present position (132, 4 bytes), or with a stage present load + velocity + position
(126..135, 10 bytes) of all of them.
"""

from __future__ import annotations

from dataclasses import dataclass

from hw.bus import dynamixel as dx
from hw.bus import servo_facts
from hw.rig.rig import Rig


@dataclass(frozen=True)
class Axis:
    """One driven servo."""

    name: str
    """'section1', 'section2' or 'stage' (for messages and the log)."""
    id: int
    """Dynamixel ID."""
    min_ticks: int
    """Lowest goal ever sent (the servo's own angle limit for a section; the travel for the stage)."""
    max_ticks: int
    """Highest goal ever sent."""
    tolerance_ticks: int
    """Largest tracking error (beyond what the speed cap explains) before the run stops."""
    load_limit_percent: float | None = None
    """Largest |present load|, % of the maximum torque (None: not watched)."""

    @property
    def is_stage(self) -> bool:
        return self.name == "stage"


def rig_axes(rig: Rig, with_stage: bool) -> list[Axis]:
    """The sections' axes, then the stage's if ``with_stage`` (the rig must have one)."""
    axes = [Axis(s.section, s.id, s.min_ticks, s.max_ticks, rig.tracking_tolerance_ticks) for s in rig.servos]
    if with_stage:
        st = rig.stage
        lo, hi = st.ticks_range
        axes.append(Axis("stage", st.id, lo, hi, st.tolerance_ticks, st.load_limit_percent))
    return axes


def read_items(axes: list[Axis], protocol: int) -> list[tuple[int, int, int]]:
    """(id, address, length) of each axis's read-back (see the module docstring)."""
    if protocol == 1:
        return [(a.id, 36, 6 if a.is_stage else 2) for a in axes]
    if any(a.is_stage for a in axes):
        return [(a.id, 126, 10) for a in axes]
    return [(a.id, 132, 4) for a in axes]


def decode(axes: list[Axis], protocol: int, packets: list[dx.Packet]) -> tuple[list[int], list[float | None]]:
    """Present positions (ticks) and loads (% of max torque, None where not read) of ``packets``,
    one per axis in order."""
    pos, load = [], []
    for a, p in zip(axes, packets, strict=True):
        b = p.params
        if protocol == 1:
            raw = dx.from_le(b[0:2])
            pos.append(servo_facts.signed16(raw) if a.is_stage else raw)
            load.append(servo_facts.load_percent(1, dx.from_le(b[4:6])) if len(b) >= 6 else None)
        elif len(b) == 10:
            load.append(servo_facts.load_percent(2, dx.from_le(b[0:2])))
            pos.append(dx.from_le(b[6:10], signed=True))
        else:
            pos.append(dx.from_le(b[0:4], signed=True))
            load.append(None)
    return pos, load
