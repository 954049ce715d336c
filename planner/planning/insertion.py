"""From a phantom and a target to a certified insertion segment.

``InsertionPlanner`` prepares one phantom once (FCL model, smooth SDF around the routes, the
insertion NLP, how deep the straight rigid tube may go) and then plans any number of targets:

    solve (CasADi NLP, smooth SDF)    ->  resample every 1 mm of depth  ->  certify (exact FCL)
        ^                                                                     |
        +------------- margin raised by the shortfall, at most N times  <-----+

A segment is returned only with an ok certificate; otherwise InfeasibleError/CertificationError
says why.

A robot of 2 or 3 bending sections is planned by the same NLP (n bends a knot). Where the NLP
fails, the push search (2 sections only) decides a 2-section robot's target: a path, or a refusal
proved at its resolution. A 3-section robot gets no search: its refusal is the optimiser's
``solver_failed``, which says that no complete search was run (:func:`unsearched_refusal`), never
a proof.

With ``InsertionSettings.max_tilt_rad > 0`` the rigid tube may pivot about the entry point: the
problem chooses its tilt (planner.problems.insertion_tube), the segment carries it as the constant
knot columns ``tilt_x_rad``/``tilt_y_rad`` with ``base2phantom`` tilted accordingly, and the whole
tilted tube is certified. The straight tube's depth limit is then the deepest of any tilt.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from planner.core.casadi_buffer import Chunked
from planner.core.errors import CertificationError, ConfigError, InfeasibleError
from planner.model.actuation import TickMap, bend_rate_limit_rad_s, default_tick_maps
from planner.model.body import body_model_for
from planner.model.kinematics import base2phantom_batch, entry_frame, kinematics_for, tube2phantom
from planner.model.robot import Robot
from planner.model.tendon_coupling import section_ticks
from planner.model.tube_tilt import tilt_angle_rad
from planner.plan import Segment, bend_columns
from planner.planning import refusal
from planner.planning.seeds import guess_from_path
from planner.planning.seeds.pose_search import search_final_pose
from planner.planning.seeds.push_search import PushSearch, PushSearchSettings, SDFValues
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


PLANNED_SECTION_COUNTS = (2, 3)
"""Bending sections the insertion NLP plans (n bends a knot)."""

SEARCHED_SECTION_COUNTS = (2,)
"""Bending sections the push search (and the final-pose search, RRT-Connect) covers: only there
does a failed NLP lead to a complete search, and a refusal to a proof."""


def check_plannable(robot: Robot) -> None:
    """ConfigError (one line) unless the insertion planner can plan for ``robot``."""
    if robot.n_sections not in PLANNED_SECTION_COUNTS:
        raise ConfigError(f"the insertion planner plans 2- or 3-section robots; {robot.source} has "
                          f"{robot.n_sections} sections")


class InsertionPlanner:
    """Plans insertions into one phantom. Build once per phantom; call :meth:`plan` per target.

    ``routes``: list of (points_mm (P, 3), radius_mm (P,)) the smooth SDF must cover: every route
    any later target will use (:func:`routes_for` of those targets); without routes the SDF covers
    only a 10 mm ball at the entry. ``nlp`` is the shared insertion NLP of the robot and settings.
    """

    def __init__(self, phantom, robot: Robot, settings: InsertionSettings = InsertionSettings(),
                 routes: list[tuple[np.ndarray, np.ndarray]] | None = None, use_cache: bool = True,
                 search: PushSearchSettings = PushSearchSettings()):
        check_plannable(robot)
        clock = _Clock()
        self.route_names = tuple(getattr(r, "name", "") for r in routes or [])
        """The targets whose routes the smooth SDF covers (what a refusal certificate rebuilds it from)."""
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
        self.search = PushSearch(robot, settings, search) if robot.n_sections in SEARCHED_SECTION_COUNTS else None
        """The push search, run only where the NLP fails (:meth:`_searched`); None for a robot it
        does not cover (3 sections)."""
        self._sdf_sha256 = None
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

    def plan(self, target: ResolvedTarget, tick_maps: tuple[TickMap, ...] | None = None) -> InsertionResult:
        """Solve, resample, certify; raise the margin and retry if the certificate fails."""
        st = self.settings
        tick_maps = tick_maps or default_tick_maps(self.robot)
        clock = _Clock()
        sol, knots, cert, attempts = self._certified(target, clock)
        elapsed = clock.total
        segment = self._segment(knots, tick_maps, sol.tilt_rad)
        clock.lap("segment_s")
        tip_end = segment.knots["tip_mm"][-1]
        bends = bend_columns(knots, self.robot.n_sections).T  # (n, M)
        tip_dir = (segment.knots["base2phantom"][-1] @ self.kin.tip_pose(*bends[:, -1]))[:3, 2]
        metrics = {
            "min_clearance_mm": cert.min_clearance_mm,
            "min_clearance_part": cert.part,
            "depth_mm": float(knots["depth_mm"][-1]),
            "roll_deg": math.degrees(float(knots["roll_rad"][-1])),
            "tip_error_mm": float(np.linalg.norm(tip_end - target.point_mm)),
            "tip_angle_to_branch_deg": math.degrees(math.acos(float(np.clip(tip_dir @ target.direction, -1, 1)))),
            "max_bend_deg": math.degrees(float(np.max(np.abs(bends)))),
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
        if "search" in sol.stats:  # the push search seeded this plan (the NLP alone had failed)
            solver["search"] = sol.stats["search"]
            solver["method"] += ", seeded by the push search" if sol.status != "push_search_path" else \
                ", the push search's path"
        certificate = {**cert.to_dict(), "margin_mm": st.margin_mm}
        return InsertionResult(segment, certificate, metrics, solver, sol, target)

    def _certified(self, target: ResolvedTarget, clock: _Clock):
        """(solution, plan knots, certificate, attempts) of the first solve whose resampled plan
        passes certification, raising the margin by the shortfall after each failure; the time of
        the final-pose problem, the insertion NLP and certification goes to ``clock``. Where the NLP
        fails (no convergence, no clear pose from the library, no certificate) the push search
        takes over (:meth:`_searched`)."""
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
                if e.reason not in SEARCHED_REASONS or self.search is None:
                    raise self._nlp_refusal(target, e, margin, attempts) from e
                clock.lap("nlp_s")
                return self._searched(target, scene, goal, clock, e, attempts)
            clock.laps["final_pose_s"] = clock.laps.get("final_pose_s", 0.0) + sol.stats["final_pose_s"]
            clock.lap("nlp_s")
            clock.laps["nlp_s"] -= sol.stats["final_pose_s"]
            knots, cert = self._certify(sol)
            clock.lap("certify_s")
            attempts.append({"margin_mm": margin, "min_clearance_mm": cert.min_clearance_mm, "ok": cert.ok})
            if cert.ok:
                return sol, knots, cert, attempts
            # The smooth model was optimistic by (margin - found): ask for that much more.
            margin = margin + max(0.1, st.margin_mm - cert.min_clearance_mm + 0.1)
        last = attempts[-1]["margin_mm"]
        raised = f", solved with the margin raised up to {last:.2f} mm for the exact check" if last > st.margin_mm else ""
        failure = CertificationError(
            f"no insertion to {target.name} passed exact collision certification after {len(attempts)} solves "
            f"(best clearance {max(a['min_clearance_mm'] for a in attempts):.2f} mm, need {st.margin_mm:.2f} mm "
            f"(the margin asked) at {cert.where()}{raised}); the lumen is too tight for this margin",
            margin_mm=st.margin_mm, raised_margin_mm=last if last > st.margin_mm else None,
        )
        return self._searched(target, scene, goal, clock, failure, attempts)

    def _nlp_refusal(self, target: ResolvedTarget, e: InfeasibleError, margin: float, attempts: list) -> InfeasibleError:
        """The refusal of the failed solve ``e`` (at ``margin``, after the certified ``attempts``) where
        no search follows: the NLP's own, the raised margin told apart; for a robot the push search
        does not cover, :func:`unsearched_refusal` of it."""
        told = e if not attempts else raised_margin_refusal(e, self.settings.margin_mm, margin, attempts)
        return told if e.reason not in SEARCHED_REASONS else unsearched_refusal(target, self.robot, told)

    def _certify(self, sol: InsertionSolution):
        """(plan knots, certificate) of a solution: resampled every ``plan_step_mm``, certified by FCL."""
        st = self.settings
        knots = sol.sample(st.plan_step_mm)
        Q = np.column_stack([knots["depth_mm"], knots["roll_rad"], bend_columns(knots, self.robot.n_sections)])
        cert = certify_motion(self.collision, self.kin, Q, self.entry2phantom, margin_mm=st.margin_mm,
                              tilt_rad=sol.tilt_rad or (0.0, 0.0))
        return knots, cert

    def _searched(self, target: ResolvedTarget, scene: Scene, goal: InsertionTarget, clock: _Clock,
                  failure: Exception, attempts: list | None = None):
        """Where the NLP failed with ``failure``: the final pose and the push searched at the search's
        resolution. A refusal raises InfeasibleError 'no_clear_pose' / 'no_push_at_resolution' with
        its certificate (``refusal``); a path seeds the NLP, and when that fails the path itself (if
        clear) is smoothed and certified; else 'tight_at_resolution' (or ``failure`` itself after
        failed certificates). A robot the search does not cover (3 sections) gets
        :func:`unsearched_refusal` instead (or ``failure`` itself after failed certificates).
        Returns what :meth:`_certified` returns."""
        if self.search is None:
            raise failure if isinstance(failure, CertificationError) else unsearched_refusal(target, self.robot, failure)
        attempts = list(attempts or [])
        rolls = self.library_rolls(scene, goal)
        pose = None
        if getattr(failure, "reason", "") == "no_clear_pose":
            pose = search_final_pose(self.search, scene, goal, self.settings.margin_mm, rolls)
            clock.lap("search_s")
            if pose.status == "refused":
                raise self._refusal(target, ("pose", "pose", True), pose, failure)
            if pose.status == "clear":
                rolls = [float(pose.q[1])] + rolls
        clear_pose = pose.status == "clear" if pose is not None else True
        found = self.search.run(scene, goal, self.settings.margin_mm, rolls, clear=clear_pose)
        clock.lap("search_s")
        if found.status == "refused":
            raise self._refusal(target, ("pose" if found.no_pose else "push", "push", clear_pose), found, failure)
        for sol in self._from_path(scene, goal, found):
            knots, cert = self._certify(sol)
            clock.lap("certify_s")
            attempts.append({"margin_mm": self.settings.margin_mm, "min_clearance_mm": cert.min_clearance_mm,
                             "ok": cert.ok, "seed": "push_search"})
            if cert.ok:
                sol.stats["search"] = _search_summary(found)
                return sol, knots, cert, attempts
        if isinstance(failure, CertificationError):
            raise failure
        raise InfeasibleError(
            f"target {target.name}: no certified push at resolution {_resolution_words(found.resolution)}: "
            f"{'the search found pushes only within its bounds of the wall' if found.path is not None else 'the search was inconclusive'}"
            f", and the optimiser found none from them ({failure}); try a smaller --margin-mm",
            reason="tight_at_resolution", resolution=found.resolution, search=_search_summary(found),
        )

    def _from_path(self, scene: Scene, goal: InsertionTarget, found):
        """Solutions to certify from the search's path: the NLP started from it, then (a clear path
        only) the path itself, smoothed and as it is. A generator: each is tried in turn."""
        if found.path is None:
            return
        st = self.settings
        tilted = st.max_tilt_rad > 0
        guess = guess_from_path(found.path, st.knots, tilted)
        if tilted:
            guess = replace(guess, tilt_rad=tuple(found.tilt_rad))
        try:
            yield self.nlp.solve(scene, goal, margin_mm=st.margin_mm, initial_guess=guess)
        except InfeasibleError:
            pass
        if found.status == "clear":
            for Q in (_smoothed(found.path), found.path):
                yield _path_solution(Q, found, goal, self, tilted)

    def _refusal(self, target: ResolvedTarget, how: tuple, outcome, failure: Exception) -> InfeasibleError:
        """The InfeasibleError of a refusal at the search's resolution, its certificate under ``refusal``;
        ``how`` (kind, method, clear) as :func:`planner.planning.refusal.certificate` takes them."""
        kind = how[0]
        words = _resolution_words(outcome.resolution)
        bounds = outcome.bounds_mm
        if kind == "pose":
            what = (f"no final pose at resolution {words} clears the wall by the margin (every one that reaches "
                    f"the target comes within the margin by the smooth SDF)")
            reason = "no_clear_pose"
        else:
            what = (f"no push at resolution {words} keeps the body clear of the wall by the margin on its way to a "
                    "clear final pose")
            reason = "no_push_at_resolution"
        return InfeasibleError(
            f"target {target.name}: {what}; the proof covers pushes whose body keeps "
            f"{self.settings.margin_mm + bounds.get('claim_extra_mm', 0.0):.2f} mm from the wall (espin check "
            f"--refusal re-runs it); {str(failure).split('; try')[0]}; try a point nearer the branch's start, a "
            "smaller --margin-mm, or larger bend limits",
            reason=reason, resolution=outcome.resolution, refusal=refusal.certificate(self, target, kind, outcome, how[1], how[2]),
            **_best_miss(failure),
        )

    # ---- what the search and its certificates need ---------------------------------------------
    def search_scene(self, goal) -> Scene:
        """The scene of the push search for ``goal`` (no route: the search does not follow one)."""
        return Scene(self.entry2phantom, self.sdf, np.zeros((0, 3)), np.zeros(0),
                     tube_free_depth_mm=self.tube_free_depth_mm, tube_tilt_rad=self.tube_tilt_rad)

    def library_rolls(self, scene: Scene, goal: InsertionTarget) -> list[float]:
        """The rolls of the final-pose library's best poses for ``goal``, the push search's first."""
        d0 = -self.robot.total_length_mm - self.settings.start_clearance_mm
        # the NLP's own final-pose problem (its library), built once with it
        poses = self.nlp._final_nlp.ranked_poses(scene, goal, self.settings.margin_mm,
                                                    (d0, min(scene.tube_free_depth_mm, 1e4)), scene.clearance_fn)
        return [float(p.roll_rad) for p in poses]

    @property
    def search_sdf_sha256(self) -> str:
        """sha256 of the smooth SDF's coefficients (a refusal certificate names the SDF it was proved on)."""
        if self._sdf_sha256 is None:
            self._sdf_sha256 = SDFValues(self.sdf).digest
        return self._sdf_sha256

    def _segment(self, knots: dict, tick_maps: tuple[TickMap, ...], tilt_rad=None) -> Segment:
        """The plan's insertion segment: every column of the contract (``theta3_rad``/``ticks3`` too
        for a 3-section robot), times from the push speed (and the constant ``tilt_x_rad``/
        ``tilt_y_rad`` of a tube allowed to tilt, ``tilt_rad``)."""
        st = self.settings
        robot = self.robot
        n = robot.n_sections
        d, roll = knots["depth_mm"], knots["roll_rad"]
        bends = bend_columns(knots, n).T  # (n, M)
        # Time: the push at the nominal speed, slowed where a bend change needs longer at the
        # motor's rate limit (it never does with the default rates, but a user's robot may).
        rate = bend_rate_limit_rad_s(robot)
        dt = np.maximum(np.diff(d) / st.insertion_speed_mm_s, np.max(np.abs(np.diff(bends, axis=1)), axis=0) / rate)
        t = np.concatenate([[0.0], np.cumsum(dt)])
        tilt = (0.0, 0.0) if tilt_rad is None else tuple(float(a) for a in tilt_rad)
        # All knots in mapped calls (a Python loop of CasADi calls cost ~0.25 s a plan).
        B = base2phantom_batch(self.entry2phantom, d, roll, *tilt)
        tips = self._tips(np.vstack([d, roll, bends]), tube2phantom(self.entry2phantom, *tilt))[0].T
        ticks = section_ticks(robot, tick_maps, bends.T)  # the servos wind coupled tendons
        columns = {"t_s": t, "depth_mm": d, "roll_rad": roll}
        columns.update({f"theta{k + 1}_rad": knots[f"theta{k + 1}_rad"] for k in range(n)})
        columns.update({f"ticks{k + 1}": ticks[:, k] for k in range(n)})
        columns.update(tip_mm=tips, base2phantom=B)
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


SEARCHED_REASONS = ("solver_failed", "no_clear_pose")
"""The NLP's failures after which the push search runs (and after failed certificates)."""


def unsearched_refusal(target: ResolvedTarget, robot: Robot, failure: Exception) -> InfeasibleError:
    """The refusal where the NLP failed (``failure``) for a robot the push search does not cover:
    reason ``solver_failed`` (an optimiser's miss, not a proof), saying that no complete search
    was run; the NLP's own reason as ``nlp_reason``, its closest miss and any raised margin kept."""
    said = str(failure).split("; try")[0]
    margins = {k: v for k, v in (getattr(failure, "details", None) or {}).items() if k in ("margin_mm", "raised_margin_mm")}
    return InfeasibleError(
        f"target {target.name}: the optimiser found no insertion for this {robot.n_sections}-section robot ({said}); "
        f"no complete search was run (the push search covers {' and '.join(map(str, SEARCHED_SECTION_COUNTS))}-section "
        "robots only), so this is no proof that none exists; try a point nearer the branch's start or a smaller --margin-mm",
        reason="solver_failed", nlp_reason=getattr(failure, "reason", "error"), searched=False, **_best_miss(failure),
        **margins,
    )


def _best_miss(failure: Exception) -> dict:
    """The optimiser's closest miss from ``failure``'s details (best_clearance_mm, best_tip_error_mm,
    the turn angles), kept on a refusal so --json says how near the best pose came."""
    keep = ("best_clearance_mm", "best_tip_error_mm", "turn_deg", "max_turn_deg")
    return {k: v for k, v in (getattr(failure, "details", None) or {}).items() if k in keep}


class Route(NamedTuple):
    """A route the smooth SDF must cover: centreline points (P, 3) mm, lumen radius (P,) mm, and the
    target it leads to (its name, as ``--target`` resolves it)."""

    points_mm: np.ndarray
    radius_mm: np.ndarray
    name: str = ""


def routes_for(targets: list[ResolvedTarget]) -> list[Route]:
    """The routes the smooth SDF must cover for ``targets``."""
    return [Route(t.route_points_mm, t.route_radius_mm, t.name) for t in targets]


def _resolution_words(res: dict) -> str:
    """'1° bends, 0.25 mm depth, rolls every 5°' (and tilts)."""
    out = f"{res['bend_step_deg']:g}° bends, {res['depth_step_mm']:g} mm depth, rolls every {res['roll_step_deg']:g}°"
    return out + (f", tilts every {res['tilt_step_deg']:g}°" if "tilt_step_deg" in res else "")


def _search_summary(found) -> dict:
    """What a plan or a row says of the push search: its answer, resolution, counts and time."""
    return {"status": found.status, "resolution": found.resolution, "orientations": found.orientations,
            "states": found.states, "time_s": round(found.time_s, 4), "frontier_sha256": found.frontier_sha256}


def _smoothed(Q: np.ndarray, width: int = 9) -> np.ndarray:
    """The lattice path ``Q`` (M, 4) with its bends averaged over ``width`` rows (a convex
    combination of rate-limited rows stays rate-limited; the ends are held)."""
    if len(Q) < width + 2:
        return Q
    out = Q.copy()
    k = np.ones(width) / width
    for c in (2, 3):
        pad = np.r_[np.full(width // 2, Q[0, c]), Q[:, c], np.full(width // 2, Q[-1, c])]
        out[1:-1, c] = np.convolve(pad, k, mode="valid")[1:-1]
    return out


def _path_solution(Q: np.ndarray, found, goal: InsertionTarget, owner, tilted: bool) -> InsertionSolution:
    """The search's path ``Q`` (M, 4) as an InsertionSolution (its rows the knots)."""
    frame = tube2phantom(owner.entry2phantom, *found.tilt_rad) if tilted else owner.entry2phantom
    tip = np.asarray(owner.nlp.tip_fn(Q[-1], frame)[0]).ravel()
    return InsertionSolution(
        depth_mm=Q[:, 0].copy(), roll_rad=float(Q[0, 1]), theta1_rad=Q[:, 2].copy(), theta2_rad=Q[:, 3].copy(),
        status="push_search_path", iterations=0, solve_time_s=found.time_s, min_sdf_clearance_mm=math.nan,
        tip_error_mm=float(np.linalg.norm(tip - goal.point_mm)), stats={"final_pose_iterations": 0, "final_pose_s": 0.0},
        tilt_rad=tuple(found.tilt_rad) if tilted else None)
