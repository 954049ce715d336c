"""From a plan the rig accepts to the setpoints the executor sends, and the checks of each one.

1. **Accept** (:func:`check_plan_for_rig`, before any port is opened): the plan is certified, its
   certificate's digest (when it has one; ``espin execute`` requires it) matches its content, it
   was made for the robot the rig was calibrated for, and it passes every check of the one plan
   checker that needs no mesh, :func:`planner.model.limits.check_plan_without_mesh` (checks
   ``espin check`` makes too): finite numbers, increasing times, bend limits, ticks in the servo's
   range and equal to the bends under the plan's own calibration, the jet off during insertions,
   (with an insertion stage) every depth within the stage's travel, and every insertion's
   ``base2phantom`` and ``tip_mm`` equal to what its depth, roll, tilt and bends give. A plan that
   fails one is a PlanFileError (exit 4).
2. **Phases** (:mod:`hw.run.phases`): each segment is cut where its ``jet`` column changes, and the
   retraction is the insertion reversed; each phase becomes a :class:`Setpoints` whose bends,
   interpolated linearly between knots on a grid of ``rig.stream_rate_hz``, are goal ticks
   through the *rig's* calibration (``rig.tick_map(k).to_ticks(phi_k)``, phi the wheel bends of
   the coupled tendons, :mod:`planner.model.tendon_coupling`; phi = theta for the paper's robot), and whose depth is
   the stage's ticks. The plan's own ``ticks1/ticks2`` are only compared: made with another
   calibration, they give a warning and the rig's ticks are used.
3. **Backlash** (:func:`compensate_backlash`): the ticks sent land on the goal from either side.
4. **Check the setpoints** (:func:`check_setpoints` before anything moves, :func:`check_goal` right
   before each write): ticks within the rig's ``[min_ticks, max_ticks]`` and the stage's travel,
   bends within the robot's limits, bend rate <= ``max_bend_rate``, tube speed <= the stage's
   ``max_speed_mm_s``. A setpoint outside is a LimitError (exit 7), never clamped.
5. **Between grid points** (:meth:`Setpoints.at`): the executor sends the goal of the current
   time, interpolated on the checked grid, so it always lies between two checked setpoints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hw.errors import LimitError
from hw.rig.rig import Rig
from hw.rig.stage import StageConfig
from planner.core.errors import CertificationError, ConfigError, PlanFileError
from planner.model.limits import check_plan_without_mesh
from planner.model.robot import Robot
from planner.plan import Plan, check_digest, digest_state

SEGMENT_KINDS = ("insertion", "sweep")
"""Segment kinds the executor runs, in plan order."""


@dataclass(frozen=True)
class Goal:
    """What one cycle sends: the bends (2,) rad, the depth mm, the goal and sent ticks (2,) of the
    sections, and the stage's ticks (None without a stage)."""

    theta_rad: np.ndarray
    depth_mm: float
    goal_ticks: list[int]
    sent_ticks: list[int]
    stage_ticks: int | None


@dataclass
class Setpoints:
    """The setpoints of one phase of the run (M setpoints at the stream rate): a stretch of one
    plan segment with one jet state, or the retraction."""

    kind: str
    """'insertion', 'sweep' or 'retraction'."""
    t_s: np.ndarray
    """(M,) time of each setpoint from the phase's start, s."""
    theta_rad: np.ndarray
    """(M, n) section bends, rad (n = 2 or 3 sections)."""
    depth_mm: np.ndarray
    """(M,) insertion depth of the tube (the plan's depth_mm), mm."""
    goal_ticks: np.ndarray
    """(M, n) goal ticks from the rig's tick maps (before backlash compensation)."""
    sent_ticks: np.ndarray | None = None
    """(M, n) ticks actually sent (goal + backlash compensation); filled by apply_backlash()."""
    jet: bool = False
    """Whether the jet (high voltage) is on during this phase."""
    segment: int = 0
    """Index of the plan segment it comes from."""
    part: tuple[int, int] = (1, 1)
    """(n, of): the phase's place among its segment's phases."""
    t_offset_s: float = 0.0
    """Where the phase starts in its segment's time, s."""
    tick_maps: tuple | None = None
    """The rig's TickMaps of the sections (what :meth:`at` rounds the interpolated bends with)."""
    stage: StageConfig | None = None
    """The insertion stage, or None (the stage is not driven in this run)."""
    home_depth_mm: float = 0.0
    """The depth at which the stage is home (its tube mark reads 0), mm."""
    coupling: np.ndarray | None = None
    """(n, n) the robot's tendon coupling C (planner.model.tendon_coupling): a servo's map takes
    the wheel bend C @ theta; None: each servo alone."""

    def __len__(self) -> int:
        return len(self.t_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def pushed_mm(self) -> np.ndarray:
        """(M,) how far ahead of home the tube is at each setpoint, mm (what its mark reads)."""
        return self.depth_mm - self.home_depth_mm

    def stage_ticks(self) -> np.ndarray | None:
        """(M,) the stage's goal ticks, or None."""
        return None if self.stage is None else self.stage.ticks(self.pushed_mm())

    def index_at(self, s: float) -> tuple[int, float]:
        """(k, a): ``s`` lies a of the way from setpoint k to k + 1 (a = 0 at a grid point)."""
        t = self.t_s
        if s <= t[0] or len(t) == 1:
            return 0, 0.0
        if s >= t[-1]:
            return len(t) - 1, 0.0
        k = int(np.searchsorted(t, s, side="right") - 1)
        return k, float((s - t[k]) / (t[k + 1] - t[k]))

    def at(self, s: float) -> Goal:
        """The goal at ``s`` s into the phase, interpolated between the two checked setpoints
        around it: the bends and the depth linearly, rounded to ticks by the same maps (monotone,
        so the ticks lie between their neighbours'), with the backlash compensation of the move
        towards the next setpoint. At a grid point it is exactly that setpoint."""
        k, a = self.index_at(s)
        if a == 0.0:
            stage = None if self.stage is None else int(self.stage.ticks(self.depth_mm[k] - self.home_depth_mm))
            return Goal(self.theta_rad[k], float(self.depth_mm[k]), [int(v) for v in self.goal_ticks[k]],
                        [int(v) for v in self.sent_ticks[k]], stage)
        theta = self.theta_rad[k] + a * (self.theta_rad[k + 1] - self.theta_rad[k])
        depth = float(self.depth_mm[k] + a * (self.depth_mm[k + 1] - self.depth_mm[k]))
        phi = theta if self.coupling is None else self.coupling @ theta
        goal = [int(m.to_ticks(x)) for m, x in zip(self.tick_maps, phi, strict=True)]
        comp = self.sent_ticks[k + 1] - self.goal_ticks[k + 1]
        stage = None if self.stage is None else int(self.stage.ticks(depth - self.home_depth_mm))
        return Goal(theta, depth, goal, [int(g + c) for g, c in zip(goal, comp, strict=True)], stage)


# ---- accepting a plan ----------------------------------------------------------------------------
def home_depth_mm(plan: Plan) -> float | None:
    """The depth at which the tube's mark reads 0: the plan's first insertion depth (None: no insertion)."""
    seg = plan.segment("insertion")
    return None if seg is None else float(seg.knots["depth_mm"][0])


def check_plan_for_rig(plan: Plan, rig: Rig, robot: Robot, kinds=SEGMENT_KINDS, with_stage: bool = False,
                       require_digest: bool = False, name: str = "PLAN") -> None:
    """Refuse (before any connection) a plan that is uncertified, made for another robot, whose
    segments of ``kinds`` break a limit of the robot, the servos or (``with_stage``) the stage's
    travel, whose insertion's poses disagree with the kinematics, or that was changed after
    certification (a digest that does not match; ``require_digest``: or none at all, as for a
    plan file ``name``). PlanFileError (exit 4) or CertificationError (exit 6): the specific
    finding first, the digest last."""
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
    travel = None
    home = home_depth_mm(plan)
    if with_stage and home is not None:
        travel = (home + rig.stage.min_mm, home + rig.stage.max_mm)
    # the plan's own ticks are checked against the servo's range only: they may come from another
    # calibration; the rig's range is checked on the rig's setpoints (check_setpoints)
    check_plan_without_mesh(plan, robot, kinds=tuple(kinds), depth_range_mm=travel)
    if require_digest or digest_state(plan) == "mismatch":
        check_digest(plan, name)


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
    """Fill ``sent_ticks`` of each phase in run order: each starts where the previous one
    ended, the first from the zero pose (which sets the sign of the first compensation)."""
    start = [s.zero_ticks for s in rig.servos]
    for sp in setpoints:
        sp.sent_ticks = np.stack([compensate_backlash(sp.goal_ticks[:, k], rig.servos[k].backlash_ticks, start[k])
                                  for k in range(len(rig.servos))], axis=1)
        start = list(sp.goal_ticks[-1])


# ---- limits of the setpoints ----------------------------------------------------------------------
def check_setpoints(sp: Setpoints, rig: Rig, robot: Robot) -> None:
    """LimitError naming the first setpoint of ``sp`` outside a limit: bend limit, tick range,
    bend rate, the stage's travel and speed. Checks ``sp.sent_ticks`` (what goes on the wire) when set."""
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
            _check_rate(sp, sp.theta_rad[:, k], rig.max_bend_rate_rad_s, f"bends {servo.section}", "deg/s",
                        math.degrees, f"max_bend_rate {math.degrees(rig.max_bend_rate_rad_s):.1f} deg/s", rig)
    if sp.stage is not None:
        _check_stage(sp, rig)


def _check_rate(sp: Setpoints, x: np.ndarray, limit: float, what: str, unit: str, shown, name: str, rig: Rig) -> None:
    rate = np.abs(np.diff(x)) / np.maximum(np.diff(sp.t_s), 1e-12)
    fast = np.nonzero(rate > limit * (1 + 1e-6) + 1e-9)[0]
    if len(fast):
        i = int(fast[0])
        raise LimitError(f"{sp.kind} at t = {sp.t_s[i]:.3f} s {what} at {shown(rate[i]):.1f} {unit}, faster than "
                         f"{name} of {rig.source}; re-plan slower")


def _check_stage(sp: Setpoints, rig: Rig) -> None:
    st = rig.stage
    lo, hi = st.ticks_range
    ticks = sp.stage_ticks()
    bad = np.nonzero((ticks < lo) | (ticks > hi))[0]
    if len(bad):
        i = int(bad[0])
        raise LimitError(f"{sp.kind} at t = {sp.t_s[i]:.3f} s would push the tube to {float(st.pushed_mm(ticks[i])):.1f} mm, "
                         f"outside the stage's travel {st.min_mm:g}..{st.max_mm:g} mm of {rig.source}; nothing was sent")
    if len(sp) > 1:
        _check_rate(sp, sp.depth_mm, st.max_speed_mm_s, "moves the tube", "mm/s", float,
                    f"the stage's max_speed_mm_s {st.max_speed_mm_s:g} mm/s", rig)


def check_goal(ticks, rig: Rig, stage_ticks: int | None = None) -> None:
    """The last-moment check of one goal (ticks per section, and the stage's) right before it is sent."""
    for t, servo in zip(ticks, rig.servos, strict=False):
        if not servo.min_ticks <= int(t) <= servo.max_ticks:
            raise LimitError(f"refusing to send {int(t)} ticks to {servo.section} (id {servo.id}): outside "
                             f"[{servo.min_ticks}, {servo.max_ticks}]", section=servo.section)
    if stage_ticks is not None:
        lo, hi = rig.stage.ticks_range
        if not lo <= int(stage_ticks) <= hi:
            raise LimitError(f"refusing to send {int(stage_ticks)} ticks to the insertion stage (id {rig.stage.id}): "
                             f"outside its travel [{lo}, {hi}]")


def depth_steps(depth_mm, step_mm: float) -> list[int]:
    """Setpoint indices where the operator is asked to move the tube: the first, every one
    ``step_mm`` or more past the previous step, and the last."""
    steps = [0]
    for i in range(1, len(depth_mm)):
        if abs(depth_mm[i] - depth_mm[steps[-1]]) >= step_mm - 1e-9:
            steps.append(i)
    if steps[-1] != len(depth_mm) - 1:
        steps.append(len(depth_mm) - 1)
    return steps
