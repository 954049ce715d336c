"""The phases of a run: the plan's segments cut at every change of their jet state, and the
retraction, each as the checked :class:`hw.run.setpoints.Setpoints` the executor streams.

A segment whose ``jet`` column goes off -> on -> off (the sweep's jet-off lead-in, then the
trace) becomes phases that each keep one state; a phase ends on the knot where the state changes
and the next starts there, so nothing is skipped and the switch happens between them (the
planner puts the robot at rest there). The **retraction** is the insertion played backwards: its
knots in reverse order, re-timed from 0, the jet off; it ends where the insertion began.
"""

from __future__ import annotations

import numpy as np

from hw.rig.rig import Rig
from hw.run.setpoints import Setpoints, home_depth_mm, resample
from planner.core.errors import PlanFileError
from planner.model.robot import Robot
from planner.model.tendon_coupling import coupling_matrix, is_uncoupled, section_ticks
from planner.plan import Plan, Segment


def jet_runs(jet: np.ndarray) -> list[tuple[int, int, bool]]:
    """(first knot, last knot, state) of each run of equal ``jet`` flags (K,); the last knot of a
    run is the first of the next. The flag of a segment's last knot says nothing (no knot follows)."""
    K = len(jet)
    if K == 1:
        return [(0, 0, bool(jet[0]))]
    flags = np.asarray(jet[:-1], bool)
    starts = [0] + [i for i in range(1, K - 1) if flags[i] != flags[i - 1]]
    ends = starts[1:] + [K - 1]
    return [(a, b, bool(flags[a])) for a, b in zip(starts, ends, strict=True)]


def _phase(kind: str, t, theta, depth, rig: Rig, robot: Robot, home: tuple[float, bool], **kw) -> Setpoints:
    """One phase of knots ``t (K,)``, ``theta (K, n)`` (n sections), ``depth (K,)`` on the stream
    grid; ``home`` = (the depth where the tube's mark reads 0, whether the stage drives the tube)."""
    maps = rig.tick_maps(robot)
    n = theta.shape[1]
    tg, vals = resample(t, np.column_stack([theta, depth]), rig.stream_rate_hz)
    th = vals[:, :n]
    goal = section_ticks(robot, maps, th)  # each servo winds its section's coupled tendons
    return Setpoints(kind, tg, th, vals[:, n], goal, tick_maps=maps, stage=rig.stage if home[1] else None,
                     home_depth_mm=home[0], coupling=None if is_uncoupled(robot) else coupling_matrix(robot), **kw)


def segment_phases(seg: Segment, index: int, rig: Rig, robot: Robot, home: tuple[float, bool]) -> list[Setpoints]:
    """The phases of one plan segment (``home`` as in :func:`_phase`)."""
    kn = seg.knots
    t = np.asarray(kn["t_s"], float)
    theta = seg.bends()
    depth = np.asarray(kn["depth_mm"], float)
    runs = jet_runs(seg.jet)
    return [_phase(seg.kind, t[a:b + 1], theta[a:b + 1], depth[a:b + 1], rig, robot, home, jet=on, segment=index,
                   part=(n + 1, len(runs)), t_offset_s=float(t[a] - t[0]))
            for n, (a, b, on) in enumerate(runs)]


def retraction_phase(plan: Plan, rig: Rig, robot: Robot, home: tuple[float, bool]) -> Setpoints:
    """The insertion backwards: its knots in reverse, re-timed from 0, jet off."""
    index, seg = next(((i, s) for i, s in enumerate(plan.segments) if s.kind == "insertion"), (None, None))
    if seg is None:
        raise PlanFileError("the plan has no insertion segment, so there is nothing to retract")
    kn = seg.knots
    t = np.asarray(kn["t_s"], float)
    theta = seg.bends()[::-1]
    return _phase("retraction", (t[-1] - t)[::-1], theta, np.asarray(kn["depth_mm"], float)[::-1], rig, robot, home,
                  segment=index)


def calibration_warnings(plan: Plan, rig: Rig, robot: Robot, kinds) -> list[str]:
    """A warning per segment and section whose plan ticks differ from the rig's ticks of the same bends."""
    maps = rig.tick_maps(robot)
    out = []
    for seg in plan.segments:
        if seg.kind not in kinds:
            continue
        rig_ticks = section_ticks(robot, maps, seg.bends())
        for k in range(seg.n_sections):
            diff = int(np.max(np.abs(rig_ticks[:, k] - np.asarray(seg.knots[f"ticks{k + 1}"]))))
            if diff > 0:
                out.append(f"{seg.kind} segment: the plan's ticks{k + 1} were made with another calibration "
                           f"(up to {diff} ticks off the rig's); using the rig's calibration of the bend angles")
    return out


def build_phases(plan: Plan, rig: Rig, robot: Robot, kinds, *, with_stage: bool, retract: bool,
                 only_retract: bool = False) -> tuple[list[Setpoints], list[str]]:
    """The run's phases in order and the warnings: the segments of ``kinds`` (none with
    ``only_retract``), then the retraction when ``retract``. The plan is one
    :func:`hw.run.setpoints.check_plan_for_rig` accepted."""
    d0 = home_depth_mm(plan)
    home = (0.0 if d0 is None else d0, with_stage and d0 is not None)
    chosen = [] if only_retract else [(i, s) for i, s in enumerate(plan.segments) if s.kind in kinds]
    if not chosen and not only_retract:
        have = sorted({s.kind for s in plan.segments})
        raise PlanFileError(f"the plan has no {'/'.join(kinds)} segment (it has {', '.join(have)}); change --segments")
    phases = [p for i, s in chosen for p in segment_phases(s, i, rig, robot, home)]
    if retract:
        phases.append(retraction_phase(plan, rig, robot, home))
    return phases, calibration_warnings(plan, rig, robot, kinds if not only_retract else ("insertion",))


def build_setpoints(plan: Plan, rig: Rig, robot: Robot, kinds=("insertion", "sweep")) -> tuple[list[Setpoints], list[str]]:
    """The phases of the segments of ``kinds`` without a stage or a retraction (the bends only)."""
    return build_phases(plan, rig, robot, kinds, with_stage=False, retract=False)
