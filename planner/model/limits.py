"""What the robot and its servos allow a motion, and the one check of a plan's motion against it.

``espin check`` and the executor both call :func:`motion_findings` (the executor through
:func:`check_plan_motion`, before any port is opened), so a plan that a rig would refuse is also
a plan that ``espin check`` fails, and for the same reason. What is checked, per segment:

- every number in the knot table is finite (``theta1_rad[17] is not a number``);
- time stamps strictly increase;
- |theta| within each section's bend limit;
- ticks within the servo's range (:mod:`planner.model.servos`) and within the rig's calibrated range when one is given;
- ticks equal the bends under the plan's own calibration block (a hand-edited plan is refused);
- the jet (the high voltage) is never on during an insertion (the ``jet`` column);
- the depth within an insertion stage's travel, when the executor names one;
- the rigid tube's tilt (``tilt_x_rad``/``tilt_y_rad``, :mod:`planner.model.tube_tilt`): the same at
  every knot of every segment (it is set by hand before pushing), within the limit the plan was
  made with (its phantom block's ``tube_tilt_limit_rad``; none: no tilt) and within what the robot
  allows (:data:`~planner.model.tube_tilt.MAX_TUBE_TILT_DEG`).

The recorded poses need no mesh either (:func:`pose_findings`): an insertion's ``base2phantom``
must be the plan's entry frame pushed, rolled and tilted by its ``depth_mm``/``roll_rad``/tilt,
and its ``tip_mm`` the kinematics of its bends in that frame. A plan whose bends were edited with
the ticks kept consistent passes the limits but not this. The executor refuses a plan that fails
any of these (:func:`check_plan_without_mesh`); ``espin check`` reports them all.

Geometry (collision) is not checked here: that is :mod:`planner.world.clearance.certify`'s job.
"""

from __future__ import annotations

import math

import numpy as np

from planner.core.errors import PlanFileError
from planner.model.actuation import TickMap, default_tick_maps
from planner.model.kinematics import Kinematics, base2phantom_batch, kinematics_for
from planner.model.robot import Robot
from planner.model.servos import servo_model
from planner.model.tendon_coupling import section_ticks
from planner.model.tube_tilt import (
    MAX_TUBE_TILT_DEG,
    plan_tilt_limit_rad,
    segment_tilt,
    tilt_angle_rad,
)
from planner.plan import INT_COLUMNS, TILT_COLUMNS, Plan

SERVO_TICK_RANGE = servo_model().tick_range
"""Goal positions the shipped servo model accepts in joint mode, (min, max) ticks."""

POSE_TOL_MM = 1e-4
"""How far a recorded ``tip_mm`` may lie from the kinematics of its knot, mm (JSON round trips
are exact; this is the kinematics' own rounding)."""
FRAME_TOL = 1e-6
"""How far a recorded ``base2phantom`` entry may differ from the one its depth, roll and tilt give."""

TICK_SLACK = 1
"""Ticks a plan's integer columns may differ from its bends under its own calibration (rounding)."""

MAX_SEGMENT_S = 2 * 3600.0
"""Longest a segment may last, s: spinning takes minutes; a segment of hours is a broken clock (and
its setpoints at the stream rate would not fit in memory)."""


def plan_tick_maps(plan: Plan, robot: Robot) -> tuple[TickMap, ...]:
    """The tick maps the plan's ``ticks1/ticks2(/ticks3)`` were made with (its calibration block,
    else the robot's nominal maps), one a section of ``robot``. PlanFileError for an incomplete or
    invalid block."""
    cal = plan.calibration
    if not cal:
        return default_tick_maps(robot)
    names = [f"section{k + 1}" for k in range(robot.n_sections)]
    try:
        return tuple(TickMap(**{k: cal[s][k] for k in ("ticks_per_rad", "zero_ticks", "direction")},
                             backlash_ticks=cal[s].get("backlash_ticks", 0.0)) for s in names)
    except (KeyError, TypeError) as e:
        raise PlanFileError(f"plan file: calibration block is incomplete ({e}); plan again") from None
    except PlanFileError:
        raise
    except Exception as e:  # TickMap's own checks (a ConfigError): a bad value in the file
        raise PlanFileError(f"plan file: calibration block is invalid ({e}); plan again") from None


def _first_bad(values: np.ndarray) -> int | None:
    bad = np.nonzero(~np.isfinite(values.reshape(len(values), -1)).all(axis=1))[0]
    return int(bad[0]) if len(bad) else None


def segment_findings(kind: str, knots: dict, robot: Robot, maps: tuple[TickMap, TickMap],
                     tick_ranges=(SERVO_TICK_RANGE, SERVO_TICK_RANGE), depth_range_mm=None) -> list[str]:
    """Every way one segment's knot table breaks a limit (empty: none). ``tick_ranges``: per
    section (min_ticks, max_ticks) the servo may be sent, within the robot's servo range;
    ``depth_range_mm``: (lowest, highest) depth_mm an insertion stage can reach, or None (no
    stage)."""
    out: list[str] = []
    for name, col in knots.items():
        if name in INT_COLUMNS:
            continue
        i = _first_bad(np.asarray(col, float))
        if i is not None:
            out.append(f"{kind} {name}[{i}] is not a number")
    if out:
        return out  # the checks below would only repeat it
    t = np.asarray(knots["t_s"], float)
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        out.append(f"{kind} time stamps do not increase: t_s[{i}] = {t[i]:g} s, t_s[{i + 1}] = {t[i + 1]:g} s")
    elif len(t) and t[-1] - t[0] > MAX_SEGMENT_S:
        out.append(f"{kind} lasts {t[-1] - t[0]:.3g} s (t_s from {t[0]:g} to {t[-1]:g}), more than two hours")
    roll = np.asarray(knots["roll_rad"], float)
    spun = np.nonzero(np.abs(roll) > 2 * math.pi)[0]
    if len(spun):
        i = int(spun[0])
        out.append(f"{kind} roll_rad[{i}] = {roll[i]:g} rad is more than a turn of the tube")
    depth = np.asarray(knots["depth_mm"], float)
    reach = robot.rigid_tube_length_mm + robot.total_length_mm
    far = np.nonzero(np.abs(depth) > reach)[0]
    if len(far):
        i = int(far[0])
        out.append(f"{kind} depth_mm[{i}] = {depth[i]:g} mm is beyond the {robot.rigid_tube_length_mm:g} mm rigid "
                   "tube and the robot on it")
    missing = [f"theta{k + 1}_rad" for k in range(robot.n_sections) if f"theta{k + 1}_rad" not in knots]
    if missing:
        return out + [f"{kind} has no {missing[0]} column: the plan is not for this {robot.n_sections}-section robot"]
    bends = np.column_stack([np.asarray(knots[f"theta{k + 1}_rad"], float) for k in range(robot.n_sections)])
    with np.errstate(invalid="ignore"):  # a NaN bend is named below; its ticks are not compared
        expected = section_ticks(robot, maps, bends)  # each servo winds its section's coupled tendons
    for k, sec in enumerate(robot.sections):
        theta = np.asarray(knots[f"theta{k + 1}_rad"], float)
        over = np.nonzero(np.abs(theta) > sec.bend_limit_rad + 1e-9)[0]
        if len(over):
            i = int(over[0])
            out.append(f"{kind} theta{k + 1}_rad[{i}] is {math.degrees(theta[i]):.2f}°, beyond the "
                       f"±{math.degrees(sec.bend_limit_rad):.1f}° bend limit of {sec.name}")
        ticks = np.asarray(knots[f"ticks{k + 1}"], np.int64)
        servo_lo, servo_hi = robot.servo_model.tick_range
        rig_lo, rig_hi = tick_ranges[k] if k < len(tick_ranges) else (servo_lo, servo_hi)
        lo, hi = max(rig_lo, servo_lo), min(rig_hi, servo_hi)
        outside = np.nonzero((ticks < lo) | (ticks > hi))[0]
        if len(outside):
            i = int(outside[0])
            out.append(f"{kind} ticks{k + 1}[{i}] = {int(ticks[i])} is outside {lo}..{hi}")
        off = np.abs(expected[:, k] - ticks)
        if off.max(initial=0) > TICK_SLACK:
            i = int(np.argmax(off))
            out.append(f"{kind} ticks{k + 1}[{i}] = {int(ticks[i])} does not match theta{k + 1}_rad under the "
                       f"plan's calibration ({int(expected[i, k])} expected)")
    return out + _jet_and_depth_findings(kind, knots, depth_range_mm)


def _jet_and_depth_findings(kind: str, knots: dict, depth_range_mm) -> list[str]:
    """The jet on during an insertion; a depth beyond the stage's travel."""
    out = []
    jet = knots.get("jet")
    if jet is not None and kind == "insertion" and np.any(np.asarray(jet, bool)):
        i = int(np.argmax(np.asarray(jet, bool)))
        out.append(f"insertion jet[{i}] is on: the high voltage may be on only during a sweep")
    if depth_range_mm is not None:
        lo, hi = depth_range_mm
        d = np.asarray(knots["depth_mm"], float)
        outside = np.nonzero((d < lo - 1e-9) | (d > hi + 1e-9))[0]
        if len(outside):
            i = int(outside[0])
            out.append(f"{kind} depth_mm[{i}] = {d[i]:.1f} mm is beyond the insertion stage's travel "
                       f"({lo:.1f} .. {hi:.1f} mm of depth)")
    return out


def motion_findings(plan: Plan, robot: Robot, tick_ranges=(SERVO_TICK_RANGE, SERVO_TICK_RANGE),
                    kinds: tuple[str, ...] | None = None, depth_range_mm=None) -> list[str]:
    """Every limit the plan's segments (of ``kinds``, default all) break, one line each;
    ``depth_range_mm`` as in :func:`segment_findings`."""
    if plan.n_sections != robot.n_sections:  # every bend and tick column would be off by a section
        return [f"the plan ({plan.format}) drives {plan.n_sections} bending sections but the robot model "
                f"({robot.source}) has {robot.n_sections}; pass the robot.toml it was made for with --robot"]
    maps = plan_tick_maps(plan, robot)
    out: list[str] = []
    for seg in plan.segments:
        if kinds is None or seg.kind in kinds:
            out += segment_findings(seg.kind, seg.knots, robot, maps, tick_ranges, depth_range_mm)
    return out + tilt_findings(plan, kinds)


def tilt_findings(plan: Plan, kinds: tuple[str, ...] | None = None) -> list[str]:
    """Every way the tube's tilt in the plan's segments (of ``kinds``) breaks a limit: a tilt that
    changes (the rig has no tilt actuator: it is set once by hand), or an angle from the entry axis
    beyond the plan's own ``tube_tilt_limit_rad`` or :data:`MAX_TUBE_TILT_DEG`."""
    out: list[str] = []
    segments = [s for s in plan.segments if kinds is None or s.kind in kinds]
    tilts = []
    for seg in segments:
        for name in TILT_COLUMNS:
            col = np.asarray(seg.knots.get(name, [0.0]), float)
            if not np.all(np.isfinite(col)):
                return out  # segment_findings says so
            if np.ptp(col) > 1e-12:
                i = int(np.argmax(np.abs(col - col[0]) > 1e-12))
                out.append(f"{seg.kind} {name} changes at knot {i} ({col[0]:g} -> {col[i]:g} rad): the tube's tilt is "
                           "set once by hand before pushing and must be the same at every knot")
        tilts.append(segment_tilt(seg.knots))
    if out or not tilts:
        return out
    if any(max(abs(a - b) for a, b in zip(t, tilts[0], strict=True)) > 1e-12 for t in tilts):
        out.append(f"the segments hold different tube tilts ({', '.join(f'{t[0]:g}/{t[1]:g}' for t in tilts)} rad): "
                   "the tilt is set once for the whole plan")
        return out
    angle = float(tilt_angle_rad(*tilts[0]))
    limit = plan_tilt_limit_rad(plan)
    robot_limit = math.radians(MAX_TUBE_TILT_DEG)
    if not math.isfinite(limit) or limit < 0:
        out.append("plan phantom block: tube_tilt_limit_rad is not a non-negative number")
    elif angle > robot_limit + 1e-9:
        out.append(f"the tube is tilted {math.degrees(angle):.2f}° from the entry axis, beyond the "
                   f"{MAX_TUBE_TILT_DEG:g}° the robot allows")
    elif angle > limit + 1e-9:
        out.append(f"the tube is tilted {math.degrees(angle):.2f}° from the entry axis, beyond the plan's own limit "
                   f"of {math.degrees(limit):g}° (tube_tilt_limit_rad)")
    return out


def check_plan_motion(plan: Plan, robot: Robot, tick_ranges=(SERVO_TICK_RANGE, SERVO_TICK_RANGE),
                      kinds: tuple[str, ...] | None = None, depth_range_mm=None) -> None:
    """PlanFileError (exit 4) naming the first limit the plan breaks, and how many in all."""
    found = motion_findings(plan, robot, tick_ranges, kinds, depth_range_mm)
    if found:
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        raise PlanFileError(f"plan file: {found[0]}{more}; plan again with 'espin plan'")


def plan_entry2phantom(plan: Plan) -> np.ndarray:
    """(4, 4) the entry frame in the phantom's frame the plan was made with (identity without a
    phantom block or its ``entry2phantom``)."""
    ph = plan.phantom or {}
    return np.asarray(ph.get("entry2phantom", np.eye(4).ravel()), float).reshape(4, 4)


def _tips_mm(base2phantom: np.ndarray, knots: dict, kin: Kinematics) -> np.ndarray:
    """(K, 3) the tip in the phantom's frame at each knot: the kinematics of its bends
    (``theta1_rad``, ``theta2_rad``[, ``theta3_rad``] of ``knots``) in its frame."""
    bends = zip(*[knots[f"theta{k + 1}_rad"] for k in range(kin.robot.n_sections)], strict=True)
    return np.stack([(Bk @ np.append(kin.tip(*th)[0], 1.0))[:3] for Bk, th in zip(base2phantom, bends, strict=True)])


def insertion_poses(knots: dict, entry2phantom: np.ndarray, kin: Kinematics) -> tuple[np.ndarray, np.ndarray]:
    """What an insertion's knot table must record: (base2phantom (K, 4, 4) from ``depth_mm``,
    ``roll_rad`` and the tilt columns in ``entry2phantom``, tip_mm (K, 3) in the phantom's frame
    from the bends)."""
    B = base2phantom_batch(entry2phantom, knots["depth_mm"], knots["roll_rad"], *segment_tilt(knots))
    return B, _tips_mm(B, knots, kin)


def pose_findings(knots: dict, entry2phantom: np.ndarray, kin: Kinematics) -> list[str]:
    """An insertion's ``base2phantom`` against its depth, roll and tilt in ``entry2phantom``, and
    its ``tip_mm`` against the kinematics (empty: both agree)."""
    findings = []
    tilt = segment_tilt(knots)
    # base2phantom must be the entry frame tilted, pushed and rolled: the body anyone recomputes
    # from it is then the body certified
    B = base2phantom_batch(entry2phantom, knots["depth_mm"], knots["roll_rad"], *tilt)
    if np.max(np.abs(B - knots["base2phantom"])) > FRAME_TOL:
        findings.append("insertion: base2phantom does not match depth_mm/roll_rad" +
                        ("/tilt_x_rad/tilt_y_rad" if any(tilt) else ""))
    # the tip from the recorded frames: a wrong frame is named above, not twice
    tips = _tips_mm(knots["base2phantom"], knots, kin)
    err = np.linalg.norm(tips - knots["tip_mm"], axis=1)
    if err.max(initial=0.0) > POSE_TOL_MM:
        i = int(np.argmax(err))
        findings.append(f"insertion: tip_mm disagrees with the kinematics by up to {err[i]:.4f} mm (knot {i})")
    return findings


def plan_pose_findings(plan: Plan, robot: Robot) -> list[str]:
    """:func:`pose_findings` of every insertion segment of ``plan`` whose numbers are finite."""
    out: list[str] = []
    for seg in plan.segments:
        if seg.kind == "insertion" and all(np.all(np.isfinite(np.asarray(v, float))) for v in seg.knots.values()):
            out += pose_findings(seg.knots, plan_entry2phantom(plan), kinematics_for(robot))
    return out


def check_plan_without_mesh(plan: Plan, robot: Robot, tick_ranges=(SERVO_TICK_RANGE, SERVO_TICK_RANGE),
                            kinds: tuple[str, ...] | None = None, depth_range_mm=None) -> None:
    """Every check of a plan that needs no mesh, as the executor makes them before any port is
    opened: the limits of the segments of ``kinds`` (:func:`motion_findings`) and the poses of
    every insertion (:func:`plan_pose_findings`). PlanFileError (exit 4) naming the first."""
    found = motion_findings(plan, robot, tick_ranges, kinds, depth_range_mm)
    found = found or plan_pose_findings(plan, robot)  # a file breaking a limit may not even be a motion
    if found:
        more = f" (and {len(found) - 1} more)" if len(found) > 1 else ""
        raise PlanFileError(f"plan file: {found[0]}{more}; run 'espin check' on it, or plan again with 'espin plan'")
