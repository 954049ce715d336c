"""From a plan the rig accepts to the setpoints the executor sends, and the checks of each one.

1. **Accept** (:func:`check_plan_for_rig`, before any port is opened): the plan is certified, made
   for the robot the rig was calibrated for, and its motion keeps every limit of the one plan
   checker, :func:`planner.model.limits.check_plan_motion` (the check ``espin check`` makes):
   finite numbers, increasing times, bend limits, ticks in 0..4095 and equal to the bends under
   the plan's own calibration. A plan that breaks one is a PlanFileError (exit 4).
2. **Resample** (:func:`build_setpoints`): the bend angles, interpolated linearly between knots on
   a grid of ``rig.stream_rate_hz``, become goal ticks through the *rig's* calibration
   (``rig.tick_map(k).to_ticks(theta_k)``). The plan's own ``ticks1/ticks2`` are only compared:
   made with another calibration, they give a warning and the rig's ticks are used.
3. **Backlash** (:func:`compensate_backlash`): the ticks sent land on the goal from either side.
4. **Check the setpoints** (:func:`check_setpoints` before anything moves, :func:`check_goal` right
   before each write): ticks within the rig's ``[min_ticks, max_ticks]``, bends within the
   robot's limits, bend rate <= ``max_bend_rate``. A setpoint outside is a LimitError (exit 7),
   never clamped. These use the rig's calibration, which the plan checker does not know.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hw.errors import LimitError
from hw.rig import Rig
from planner.core.errors import CertificationError, ConfigError, PlanFileError
from planner.model.limits import check_plan_motion
from planner.model.robot import Robot
from planner.plan import Plan

SEGMENT_KINDS = ("insertion", "sweep")
"""Segment kinds the executor runs, in plan order."""


@dataclass
class Setpoints:
    """The setpoints of one plan segment on the streaming grid (M setpoints)."""

    kind: str
    """'insertion' or 'sweep'."""
    t_s: np.ndarray
    """(M,) time of each setpoint from the segment start, s."""
    theta_rad: np.ndarray
    """(M, 2) section bends, rad."""
    depth_mm: np.ndarray
    """(M,) insertion depth of the tube, mm."""
    goal_ticks: np.ndarray
    """(M, 2) goal ticks from the rig's tick maps (before backlash compensation)."""
    sent_ticks: np.ndarray | None = None
    """(M, 2) ticks actually sent (goal + backlash compensation); filled by apply_backlash()."""

    def __len__(self) -> int:
        return len(self.t_s)


# ---- plan -> setpoints ------------------------------------------------------------------------
def check_plan_for_rig(plan: Plan, rig: Rig, robot: Robot, kinds=SEGMENT_KINDS) -> None:
    """Refuse (before any connection) a plan that is uncertified, made for another robot, or
    whose segments of ``kinds`` break a limit of the robot or the servos (PlanFileError)."""
    cert = plan.certificate or {}
    if not cert.get("ok", False):
        raise CertificationError(
            f"the plan is not certified collision-free (checker {cert.get('checker', '?')}: ok = false); "
            "re-plan or run 'espin check PLAN' — espin execute never runs an uncertified plan")
    plan_sha = (plan.robot or {}).get("sha256", "")
    if plan_sha != rig.robot_sha256:
        raise ConfigError(
            f"the plan was made for robot {plan_sha[:12]}, but the rig ({rig.source}) is calibrated for robot "
            f"{rig.robot_sha256[:12]}; re-plan with the rig's robot.toml or pass the matching --rig")
    rig.check_robot(robot)
    # the plan's own ticks are checked against 0..4095 only: they may come from another
    # calibration; the rig's range is checked on the rig's setpoints (check_setpoints)
    check_plan_motion(plan, robot, kinds=tuple(kinds))


def resample(t_s: np.ndarray, values: np.ndarray, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of ``values`` (K, D) at knot times ``t_s`` (K,) on a grid of
    ``1 / rate_hz`` from t_s[0], always ending on the last knot. Returns (t (M,), values (M, D))."""
    t = np.asarray(t_s, float)
    if len(t) == 1:
        return t - t[0], np.asarray(values, float).reshape(1, -1)
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise PlanFileError(f"plan knot times must increase: t_s[{i}] = {t[i]} >= t_s[{i + 1}] = {t[i + 1]}")
    grid = np.arange(t[0], t[-1], 1.0 / rate_hz)
    if len(grid) == 0 or t[-1] - grid[-1] > 1e-9:
        grid = np.append(grid, t[-1])
    v = np.asarray(values, float)
    out = np.stack([np.interp(grid, t, v[:, j]) for j in range(v.shape[1])], axis=1)
    return grid - t[0], out


def _calibration_warnings(kind: str, knots: dict, theta: np.ndarray, maps) -> list[str]:
    """A warning per section whose plan ticks differ from the rig's ticks of the same bends."""
    out = []
    for k in range(2):
        diff = int(np.max(np.abs(maps[k].to_ticks(theta[:, k]) - np.asarray(knots[f"ticks{k + 1}"]))))
        if diff > 0:
            out.append(f"{kind} segment: the plan's ticks{k + 1} were made with another calibration "
                       f"(up to {diff} ticks off the rig's); using the rig's calibration of the bend angles")
    return out


def build_setpoints(plan: Plan, rig: Rig, robot: Robot, kinds=SEGMENT_KINDS) -> tuple[list[Setpoints], list[str]]:
    """Setpoints of the plan's segments whose kind is in ``kinds``, and warnings (list of lines).
    The plan is one :func:`check_plan_for_rig` accepted."""
    maps = rig.tick_maps(robot)
    chosen = [s for s in plan.segments if s.kind in kinds]
    if not chosen:
        have = sorted({s.kind for s in plan.segments})
        raise PlanFileError(f"the plan has no {'/'.join(kinds)} segment (it has {', '.join(have)}); "
                            "change --segments")
    out, warnings = [], []
    for seg in chosen:
        kn = seg.knots
        theta = np.stack([np.asarray(kn["theta1_rad"], float), np.asarray(kn["theta2_rad"], float)], axis=1)
        warnings += _calibration_warnings(seg.kind, kn, theta, maps)
        t, vals = resample(kn["t_s"], np.column_stack([theta, np.asarray(kn["depth_mm"], float)]), rig.stream_rate_hz)
        th = vals[:, :2]
        goal = np.stack([maps[k].to_ticks(th[:, k]) for k in range(2)], axis=1)
        out.append(Setpoints(seg.kind, t, th, vals[:, 2], goal))
    return out, warnings


# ---- backlash -----------------------------------------------------------------------------------
def compensate_backlash(goal_ticks: np.ndarray, backlash_ticks: float, start_ticks: float | None = None) -> np.ndarray:
    """Ticks to send (M,) for goals (M,) of one servo: add +b/2 while the goal moves up and -b/2
    while it moves down (the sign is kept through pauses), so the output lands on the goal from
    either side. ``start_ticks``: where the servo is before the first goal (sets the first sign)."""
    g = np.asarray(goal_ticks, np.int64)
    if backlash_ticks <= 0 or len(g) == 0:
        return g.copy()
    half = int(round(backlash_ticks / 2))
    sign = np.zeros(len(g), np.int64)
    prev = 1 if start_ticks is None or g[0] >= start_ticks else -1
    d = np.diff(g, prepend=g[0] if start_ticks is None else int(round(start_ticks)))
    for i, di in enumerate(d):
        if di > 0:
            prev = 1
        elif di < 0:
            prev = -1
        sign[i] = prev
    return g + sign * half


def apply_backlash(setpoints: list[Setpoints], rig: Rig) -> None:
    """Fill ``sent_ticks`` of each segment in run order: each starts where the previous one
    ended, the first from the zero pose (which sets the sign of the first compensation)."""
    start = [s.zero_ticks for s in rig.servos]
    for sp in setpoints:
        sp.sent_ticks = np.stack([compensate_backlash(sp.goal_ticks[:, k], rig.servos[k].backlash_ticks, start[k])
                                  for k in range(2)], axis=1)
        start = list(sp.goal_ticks[-1])


# ---- limits of the setpoints ----------------------------------------------------------------------
def check_setpoints(sp: Setpoints, rig: Rig, robot: Robot) -> None:
    """LimitError naming the first setpoint of ``sp`` outside a limit: bend limit, tick range,
    bend rate. Checks ``sp.sent_ticks`` (what goes on the wire) when set."""
    sent = sp.goal_ticks if sp.sent_ticks is None else sp.sent_ticks
    for k, servo in enumerate(rig.servos):
        lim = robot.sections[k].bend_limit_rad
        # the plan's knots were checked; the setpoints are checked again because they are what
        # is sent (a setpoint builder need not only interpolate knots)
        over = np.nonzero(np.abs(sp.theta_rad[:, k]) > lim + 1e-9)[0]
        if len(over):
            i = int(over[0])
            raise LimitError(f"{sp.kind} at t = {sp.t_s[i]:.3f} s commands {servo.section} to "
                             f"{math.degrees(sp.theta_rad[i, k]):.2f} deg, beyond its bend limit "
                             f"±{math.degrees(lim):.1f} deg; nothing was sent — re-plan", section=servo.section)
        bad = np.nonzero((sent[:, k] < servo.min_ticks) | (sent[:, k] > servo.max_ticks))[0]
        if len(bad):
            i = int(bad[0])
            raise LimitError(f"{sp.kind} at t = {sp.t_s[i]:.3f} s commands {servo.section} (id {servo.id}) to "
                             f"{int(sent[i, k])} ticks, outside [{servo.min_ticks}, {servo.max_ticks}] of {rig.source}; "
                             "nothing was sent — re-plan or recalibrate", section=servo.section)
        if len(sp) > 1:
            _check_bend_rate(sp, k, rig)


def _check_bend_rate(sp: Setpoints, k: int, rig: Rig) -> None:
    servo = rig.servos[k]
    rate = np.abs(np.diff(sp.theta_rad[:, k])) / np.maximum(np.diff(sp.t_s), 1e-12)
    fast = np.nonzero(rate > rig.max_bend_rate_rad_s * (1 + 1e-6) + 1e-9)[0]
    if len(fast):
        i = int(fast[0])
        raise LimitError(f"{sp.kind} at t = {sp.t_s[i]:.3f} s bends {servo.section} at "
                         f"{math.degrees(rate[i]):.1f} deg/s, faster than max_bend_rate "
                         f"{math.degrees(rig.max_bend_rate_rad_s):.1f} deg/s of {rig.source}; re-plan slower",
                         section=servo.section)


def check_goal(ticks, rig: Rig) -> None:
    """The last-moment check of one goal (ticks per servo) right before it is sent."""
    for t, servo in zip(ticks, rig.servos, strict=False):
        if not servo.min_ticks <= int(t) <= servo.max_ticks:
            raise LimitError(f"refusing to send {int(t)} ticks to {servo.section} (id {servo.id}): outside "
                             f"[{servo.min_ticks}, {servo.max_ticks}]", section=servo.section)


def summarize_setpoints(sp: Setpoints, rig: Rig, prompted: bool) -> dict:
    """What ``sp`` would send (one segment of the ``--dry-run`` result); ``prompted``: the
    operator is asked at each depth step of an insertion."""
    rate = np.abs(np.diff(sp.theta_rad, axis=0)) / np.maximum(np.diff(sp.t_s), 1e-12)[:, None] if len(sp) > 1 else np.zeros((1, 2))
    return {"kind": sp.kind, "setpoints": len(sp), "duration_s": float(sp.t_s[-1]),
            "ticks_min": sp.sent_ticks.min(axis=0).tolist(), "ticks_max": sp.sent_ticks.max(axis=0).tolist(),
            "max_bend_rate_deg_s": np.degrees(rate.max(axis=0)).tolist(),
            "depth_mm": [float(sp.depth_mm[0]), float(sp.depth_mm[-1])],
            "operator_prompts": len(depth_steps(sp.depth_mm, rig.depth_step_mm))
            if sp.kind == "insertion" and prompted else 0}


# ---- insertion ------------------------------------------------------------------------------------
def depth_steps(depth_mm, step_mm: float) -> list[int]:
    """Setpoint indices where the operator is asked to advance the tube: the first, every one
    ``step_mm`` or more past the previous step, and the last."""
    steps = [0]
    for i in range(1, len(depth_mm)):
        if abs(depth_mm[i] - depth_mm[steps[-1]]) >= step_mm - 1e-9:
            steps.append(i)
    if steps[-1] != len(depth_mm) - 1:
        steps.append(len(depth_mm) - 1)
    return steps
