"""From a phantom and a target to a certified insertion segment.

``InsertionPlanner`` prepares one phantom once (FCL model, smooth SDF around the routes, the
insertion NLP, how deep the straight rigid tube may go) and then plans any number of targets:

    solve (CasADi NLP, smooth SDF)    ->  resample every 1 mm of depth  ->  certify (exact FCL)
        ^                                                                     |
        +------------- margin raised by the shortfall, at most N times  <-----+

A segment is returned only with an ok certificate; otherwise InfeasibleError/CertificationError
says why.

With ``InsertionSettings.max_tilt_rad > 0`` the rigid tube may pivot about the entry point: the
problem chooses its tilt (planner.problems.insertion_tube), the segment carries it as the constant
knot columns ``tilt_x_rad``/``tilt_y_rad`` with ``base2phantom`` tilted accordingly, and the whole
tilted tube is certified. The straight tube's depth limit is then the deepest of any tilt.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from planner.core.casadi_buffer import Chunked
from planner.core.errors import CertificationError, InfeasibleError
from planner.model.actuation import TickMap, bend_rate_limit_rad_s, default_tick_maps
from planner.model.body import body_model_for
from planner.model.kinematics import base2phantom_batch, entry_frame, kinematics_for, tube2phantom
from planner.model.robot import Robot
from planner.model.tube_tilt import tilt_angle_rad
from planner.plan import Segment
from planner.problems.insertion import (
    ENTRY_SKIP_MM,
    InsertionSettings,
    InsertionTarget,
    Scene,
)
from planner.problems.insertion_nlp import insertion_nlp_for
from planner.problems.insertion_solution import InsertionSolution
from planner.problems.insertion_tube import deepest_tilt
from planner.world.clearance.certify import certify_motion
from planner.world.clearance.collision import CollisionModel
from planner.world.clearance.sdf import build_sdf
from planner.world.targets import ResolvedTarget


@dataclass
class InsertionResult:
    """A certified insertion: the plan segment plus what went into it."""

    segment: Segment
    certificate: dict
    metrics: dict
    solver: dict
    solution: InsertionSolution
    target: ResolvedTarget


class _Clock:
    """Named laps of a stopwatch, s: ``lap(name)`` adds the time since the last lap to ``laps[name]``."""

    def __init__(self):
        self.t0 = self.last = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + now - self.last
        self.last = now

    @property
    def total(self) -> float:
        return self.last - self.t0


def _tube_free_depth_mm(collision, entry2phantom: np.ndarray, robot: Robot, margin_mm: float) -> float:
    """Deepest base depth (mm) at which the straight rigid tube on the z axis of ``entry2phantom``
    (the entry axis, or a tilted tube's frame at the pivot) clears the wall by ``margin_mm`` (exact
    FCL point distances every 0.5 mm along the axis)."""
    a = np.arange(0.0, robot.rigid_tube_length_mm + 1e-9, 0.5)
    pts = entry2phantom[:3, 3] + a[:, None] * entry2phantom[:3, 2]
    clearance = collision.point_signed_distance(pts) - robot.rigid_tube_diameter_mm / 2
    bad = np.nonzero(clearance < margin_mm)[0]
    bad = bad[a[bad] > ENTRY_SKIP_MM]  # the cap rim at the very entry is not a wall contact
    return float(a[bad[0]] - 0.5) if len(bad) else float(a[-1])


class InsertionPlanner:
    """Plans insertions into one phantom. Build once per phantom; call :meth:`plan` per target.

    ``routes``: list of (points_mm (P, 3), radius_mm (P,)) the smooth SDF must cover: every route
    any later target will use (:func:`routes_for` of those targets); without routes the SDF covers
    only a 10 mm ball at the entry. ``nlp`` is the shared insertion NLP of the robot and settings.
    """

    def __init__(self, phantom, robot: Robot, settings: InsertionSettings = InsertionSettings(),
                 routes: list[tuple[np.ndarray, np.ndarray]] | None = None, use_cache: bool = True):
        clock = _Clock()
        self.phantom = phantom
        self.robot = robot
        self.settings = settings
        self.kin = kinematics_for(robot)
        self.entry2phantom = entry_frame(phantom.entry.origin_mm, phantom.entry.axis)
        self.collision = CollisionModel.from_phantom(phantom)
        clock.lap("collision_s")
        if not routes:
            routes = [(np.asarray(phantom.entry.origin_mm, float)[None], np.array([10.0]))]
        pts = np.vstack([r[0] for r in routes])
        rad = np.concatenate([np.maximum(np.asarray(r[1], float), 2.0) for r in routes])
        # The band must hold the whole body, which may sit off the centreline: pad the radius.
        self.sdf = build_sdf(self.collision, phantom.sha256, route_mm=pts, route_radius_mm=rad * 1.2 + 1.0,
                             use_cache=use_cache)
        clock.lap("sdf_s")
        self.tube_free_depth_mm = _tube_free_depth_mm(self.collision, self.entry2phantom, robot, settings.margin_mm)
        self.tube_tilt_rad = (0.0, 0.0)
        """The tilt along which the straight tube goes deepest (``tube_free_depth_mm`` is its depth)."""
        if settings.max_tilt_rad > 0:
            self.tube_free_depth_mm, self.tube_tilt_rad = self._deepest_tube(settings)
        clock.lap("tube_free_s")
        self.nlp = insertion_nlp_for(robot, settings)
        self._tips = Chunked(self.nlp.tip_fn, 64)  # the plan's tip_mm column, any knot count
        body_model_for(self.kin)  # the certificate's capsules, built here rather than in the first plan
        clock.lap("problem_s")
        self.timings = clock.laps
        """Where the preparation's time went, s: collision_s, sdf_s, tube_free_s, problem_s."""
        self.prepare_time_s = clock.total

    def _deepest_tube(self, st: InsertionSettings) -> tuple[float, tuple[float, float]]:
        """(depth_mm, tilt): how deep the straight tube goes tilted within ``st.max_tilt_rad``: the
        deepest direction by the smooth SDF (problems.insertion_tube.deepest_tilt), measured again
        with exact FCL like the untilted one; the entry axis's when that goes as deep."""
        robot = self.robot
        tilt, _ = deepest_tilt(self.sdf, self.entry2phantom, st.max_tilt_rad, robot.rigid_tube_diameter_mm / 2,
                               st.margin_mm, robot.rigid_tube_length_mm)
        tilt = (float(tilt[0]), float(tilt[1]))
        depth = _tube_free_depth_mm(self.collision, tube2phantom(self.entry2phantom, *tilt), robot, st.margin_mm)
        if depth <= self.tube_free_depth_mm:
            return self.tube_free_depth_mm, (0.0, 0.0)
        return depth, tilt

    def scene(self, target: ResolvedTarget) -> Scene:
        return Scene(self.entry2phantom, self.sdf, target.route_points_mm, target.route_radius_mm,
                     tube_free_depth_mm=self.tube_free_depth_mm, tube_tilt_rad=self.tube_tilt_rad)

    def plan(self, target: ResolvedTarget, tick_maps: tuple[TickMap, TickMap] | None = None) -> InsertionResult:
        """Solve, resample, certify; raise the margin and retry if the certificate fails."""
        st = self.settings
        tick_maps = tick_maps or default_tick_maps(self.robot)
        clock = _Clock()
        sol, knots, cert, attempts = self._certified(target, clock)
        elapsed = clock.total
        segment = self._segment(knots, tick_maps, sol.tilt_rad)
        clock.lap("segment_s")
        tip_end = segment.knots["tip_mm"][-1]
        tip_dir = (segment.knots["base2phantom"][-1] @ self.kin.tip_pose(knots["theta1_rad"][-1], knots["theta2_rad"][-1]))[:3, 2]
        metrics = {
            "min_clearance_mm": cert.min_clearance_mm,
            "min_clearance_part": cert.part,
            "depth_mm": float(knots["depth_mm"][-1]),
            "roll_deg": math.degrees(float(knots["roll_rad"][-1])),
            "tip_error_mm": float(np.linalg.norm(tip_end - target.point_mm)),
            "tip_angle_to_branch_deg": math.degrees(math.acos(float(np.clip(tip_dir @ target.direction, -1, 1)))),
            "max_bend_deg": math.degrees(float(np.max(np.abs(np.r_[knots["theta1_rad"], knots["theta2_rad"]])))),
            "duration_s": float(segment.knots["t_s"][-1]),
            "knots": len(segment),
            "plan_time_s": elapsed,
            "tube_free_depth_mm": self.tube_free_depth_mm,
        }
        if sol.tilt_rad is not None:  # only a plan that was allowed to tilt says so (an untilted plan has no tilt fields)
            metrics["tube_tilt_deg"] = math.degrees(float(tilt_angle_rad(*sol.tilt_rad)))
            metrics["tube_tilt_limit_deg"] = math.degrees(st.max_tilt_rad)
        solver = {"status": sol.status, "iterations": sol.iterations, "time_s": elapsed,
                  "solve_time_s": sol.solve_time_s, "attempts": attempts, "optimiser_knots": st.knots,
                  "timings": dict(clock.laps),
                  "method": f"{self.nlp.solver.label}, B-spline SDF, FCL certification"}
        certificate = {**cert.to_dict(), "margin_mm": st.margin_mm}
        return InsertionResult(segment, certificate, metrics, solver, sol, target)

    def _certified(self, target: ResolvedTarget, clock: _Clock):
        """(solution, plan knots, certificate, attempts) of the first solve whose resampled plan
        passes certification, raising the margin by the shortfall after each failure; the time of
        the final-pose problem, the insertion NLP and certification goes to ``clock``."""
        st = self.settings
        # No refusal on the centreline's measured width before trying: the body need not follow
        # the centreline, and RRT-Connect found paths to two targets of a real airway (HuBMAP VH
        # male, B2 and B4) that this check refused; the final-pose problem's diagnosis still
        # names a narrow lumen when no clear pose exists.
        scene = self.scene(target)
        goal = InsertionTarget(target.name, target.point_mm, target.direction)
        margin = st.margin_mm
        attempts = []
        for _attempt in range(st.certify_retries + 1):
            try:
                sol = self.nlp.solve(scene, goal, margin_mm=margin)
            except InfeasibleError as e:
                raise e if not attempts else raised_margin_refusal(e, st.margin_mm, margin, attempts) from e
            clock.laps["final_pose_s"] = clock.laps.get("final_pose_s", 0.0) + sol.stats["final_pose_s"]
            clock.lap("nlp_s")
            clock.laps["nlp_s"] -= sol.stats["final_pose_s"]
            knots = sol.sample(st.plan_step_mm)
            Q = np.column_stack([knots["depth_mm"], knots["roll_rad"], knots["theta1_rad"], knots["theta2_rad"]])
            cert = certify_motion(self.collision, self.kin, Q, self.entry2phantom, margin_mm=st.margin_mm,
                                  tilt_rad=sol.tilt_rad or (0.0, 0.0))
            clock.lap("certify_s")
            attempts.append({"margin_mm": margin, "min_clearance_mm": cert.min_clearance_mm, "ok": cert.ok})
            if cert.ok:
                return sol, knots, cert, attempts
            # The smooth model was optimistic by (margin - found): ask for that much more.
            margin = margin + max(0.1, st.margin_mm - cert.min_clearance_mm + 0.1)
        last = attempts[-1]["margin_mm"]
        raised = f", solved with the margin raised up to {last:.2f} mm for the exact check" if last > st.margin_mm else ""
        raise CertificationError(
            f"no insertion to {target.name} passed exact collision certification after {len(attempts)} solves "
            f"(best clearance {max(a['min_clearance_mm'] for a in attempts):.2f} mm, need {st.margin_mm:.2f} mm "
            f"(the margin asked) at {cert.where()}{raised}); the lumen is too tight for this margin",
            margin_mm=st.margin_mm, raised_margin_mm=last if last > st.margin_mm else None,
        )

    def _segment(self, knots: dict, tick_maps: tuple[TickMap, TickMap], tilt_rad=None) -> Segment:
        """The plan's insertion segment: every column of the contract, times from the push speed
        (and the constant ``tilt_x_rad``/``tilt_y_rad`` of a tube allowed to tilt, ``tilt_rad``)."""
        st = self.settings
        robot = self.robot
        d, roll, t1, t2 = knots["depth_mm"], knots["roll_rad"], knots["theta1_rad"], knots["theta2_rad"]
        # Time: the push at the nominal speed, slowed where a bend change needs longer at the
        # motor's rate limit (it never does with the default rates, but a user's robot may).
        rate = bend_rate_limit_rad_s(robot)
        dt = np.maximum(np.diff(d) / st.insertion_speed_mm_s, np.maximum(np.abs(np.diff(t1)), np.abs(np.diff(t2))) / rate)
        t = np.concatenate([[0.0], np.cumsum(dt)])
        tilt = (0.0, 0.0) if tilt_rad is None else tuple(float(a) for a in tilt_rad)
        # All knots in mapped calls (a Python loop of CasADi calls cost ~0.25 s a plan).
        B = base2phantom_batch(self.entry2phantom, d, roll, *tilt)
        tips = self._tips(np.vstack([d, roll, t1, t2]), tube2phantom(self.entry2phantom, *tilt))[0].T
        columns = {
            "t_s": t, "depth_mm": d, "roll_rad": roll, "theta1_rad": t1, "theta2_rad": t2,
            "ticks1": tick_maps[0].to_ticks(t1), "ticks2": tick_maps[1].to_ticks(t2),
            "tip_mm": tips, "base2phantom": B,
        }
        if tilt_rad is not None:
            columns.update(tilt_x_rad=knots["tilt_x_rad"], tilt_y_rad=knots["tilt_y_rad"])
        return Segment("insertion", columns)


def raised_margin_refusal(e: InfeasibleError, asked_mm: float, raised_mm: float, attempts: list[dict]) -> InfeasibleError:
    """The refusal ``e`` of a solve with the margin raised for the exact check (to ``raised_mm``
    after the solves in ``attempts`` failed it) told as such: the margin the user asked
    (``asked_mm``) and the raised one, apart, in the words and as ``margin_mm`` and
    ``raised_margin_mm``."""
    raised = f"{raised_mm:.2f} mm"
    said = (f"{raised} (the margin raised for the exact check after solve {len(attempts)} came "
            f"{attempts[-1]['min_clearance_mm']:.2f} mm from the wall; {asked_mm:.2f} mm asked)")
    text = str(e)
    # the solver's own words quote the margin it was given: say which one that is
    text = text.replace(raised, said, 1) if raised in text else f"{text} (margin {asked_mm:.2f} mm asked, raised to {raised} for the exact check)"
    return InfeasibleError(text, e.reason, **{**e.details, "margin_mm": float(asked_mm), "raised_margin_mm": float(raised_mm)})


def routes_for(targets: list[ResolvedTarget]) -> list[tuple[np.ndarray, np.ndarray]]:
    """The routes the smooth SDF must cover for ``targets``."""
    return [(t.route_points_mm, t.route_radius_mm) for t in targets]

