"""The last knot alone: can the needle tip reach the target, clear of the wall? And if not, why?

A small NLP in one configuration ``q = (depth_mm, roll_rad, theta1_rad, theta2_rad)`` (2 + n,
with ``theta3_rad`` for a 3-section robot; and, when the tube may tilt, ``tilt_x_rad, tilt_y_rad``
last: q (4 + n,), the straight tube from the entry to the base kept clear of the wall too,
:mod:`planner.problems.insertion_tube`), solved from
several starts before the full insertion (:mod:`planner.problems.insertion_nlp`): its answer is the
final depth of the push and the warm start of the bends. When no start reaches the target clear of
the wall, the same problem, with the walls switched off and the bend limits relaxed, tells the
user which of "the rigid tube stops first", "beyond the bend limits", "out of reach", "the lumen is
too narrow" or "no clear pose" it is (:class:`planner.core.errors.InfeasibleError` ``reason``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from planner.core.casadi_buffer import Buffered
from planner.core.errors import InfeasibleError
from planner.model.kinematics import kinematics_for, tube2phantom
from planner.model.needle_turn import max_needle_turn_rad
from planner.model.robot import Robot
from planner.problems import solver as solvers
from planner.problems.final_pose_library import FinalPoseLibrary, distinct
from planner.problems.insertion import (
    ENTRY_SKIP_MM,
    InsertionSettings,
    InsertionTarget,
    Scene,
    check_route_width,
    wrap_angle,
)
from planner.problems.insertion_tube import (
    TUBE_POINTS,
    library_tilts,
    tilted_frame,
    tube_axis_points,
    tube_depths,
)
from planner.problems.solver import SolverSettings
from planner.problems.taylor_nlp import LocalSDF, SDFModel, TaylorNLP


@dataclass(frozen=True)
class FinalPose:
    """The final configuration of the push (mm, rad) and the solver iterations spent finding it."""

    depth_mm: float
    roll_rad: float
    theta1_rad: float
    theta2_rad: float
    iterations: int
    tilt_x_rad: float = 0.0
    """The tube's tilt about the entry point (0 when it may not tilt)."""
    tilt_y_rad: float = 0.0
    theta3_rad: float | None = None
    """The third section's bend, rad (None for a 2-section robot)."""

    @property
    def bends_rad(self) -> tuple[float, ...]:
        """(theta1_rad, theta2_rad(, theta3_rad)): one bend a section."""
        return (self.theta1_rad, self.theta2_rad) + (() if self.theta3_rad is None else (self.theta3_rad,))


@dataclass(frozen=True)
class PoseQuery:
    """One final-pose question: reach ``target`` in ``scene`` with every body point ``margin_mm``
    clear of the wall of ``sdf``, the base between ``d0_mm`` and ``dmax_mm`` deep, the bends within
    ``limits_rad`` (n,) (relaxed to diagnose how much bend a target needs)."""

    scene: Scene
    target: InsertionTarget
    margin_mm: float
    d0_mm: float
    dmax_mm: float
    sdf: LocalSDF
    limits_rad: np.ndarray


def _pose(q: np.ndarray, iterations: int, n_sections: int = 2) -> FinalPose:
    """A FinalPose of q (2 + n,) or (4 + n,) (n = ``n_sections``), its roll within (-pi, pi]."""
    roll = wrap_angle(q[1])
    nq = 2 + n_sections
    tilt = (float(q[nq]), float(q[nq + 1])) if len(q) == nq + 2 else (0.0, 0.0)
    return FinalPose(q[0], roll, q[2], q[3], iterations, *tilt, theta3_rad=q[4] if n_sections == 3 else None)


class FinalPoseNLP:
    """The final-pose NLP for one robot and clearance model, built once.

    ``sdf`` the signed distance of the lumen (:class:`~planner.problems.taylor_nlp.LocalSDF`);
    ``body_fn`` and ``tip_fn`` are the insertion's CasADi Functions (q (2 + n,), entry2phantom
    (4, 4)) -> (points_mm (3, N), axial_mm (1, N)) and -> (tip_mm (3,), tip_dir (3,)), phantom
    frame (n the robot's sections); ``r_body (N,)`` the body radius at each point, mm. With
    ``st.max_tilt_rad > 0`` the configuration is q (4 + n,): the tube's tilt last, the tube itself
    constrained like the body.
    """

    def __init__(self, robot: Robot, body_fn: ca.Function, tip_fn: ca.Function, r_body: np.ndarray,
                 st: InsertionSettings, solver: SolverSettings = solvers.FINAL_POSE):
        self.robot = robot
        self.n = robot.n_sections
        """Bends of the configuration: q = (depth, roll, the n bends[, tilt_x, tilt_y])."""
        self.nq = 2 + self.n
        """The configuration's entries before the tilt."""
        self.solver = solver
        self.tip_fn = tip_fn
        self.tol = st.tip_tolerance_mm
        self.body_fn = body_fn
        self._body = Buffered(body_fn)
        self.r_body = np.asarray(r_body, float)
        self.settings = st
        self.tilted = st.max_tilt_rad > 0
        self.r_tube = robot.rigid_tube_diameter_mm / 2
        self._nlp = self._transcribe(body_fn, st)
        self.library = FinalPoseLibrary(robot, kinematics_for(robot).tip_fn, body_fn,
                                        lambda v, axial: self._clearance(v, axial, np.exp))

    def _transcribe(self, body_fn, st: InsertionSettings) -> TaylorNLP:
        """The NLP: parameters (entry2phantom, target, direction, margin, d0, dmax, limits (n,),
        use_walls), variable q (2 + n,) (or (4 + n,) with the tube's tilt)."""
        nq = self.nq
        opti = ca.Opti()
        p_E = opti.parameter(4, 4)  # entry2phantom
        p_target = opti.parameter(3)  # needle tip goal, phantom frame, mm
        p_dir = opti.parameter(3)  # desired needle direction at the goal
        p_margin = opti.parameter()  # clearance bound, mm
        p_d0 = opti.parameter()  # start depth of the push (robot outside), mm
        p_dmax = opti.parameter()  # deepest base depth the straight rigid tube allows, mm
        p_limit = opti.parameter(self.n)  # bend limits, rad (relaxed to diagnose how much is needed)
        p_use_walls = opti.parameter()  # 1: clearance constraints on, 0: off
        n_tube = TUBE_POINTS if self.tilted else 0
        model = SDFModel(opti, len(self.r_body) + n_tube)  # the SDF's Taylor model (last parameters)
        q = opti.variable(nq + 2 if self.tilted else nq)  # depth_mm, roll_rad, the bends[, tilt_x, tilt_y]
        frame = tilted_frame(p_E, q[nq:nq + 2]) if self.tilted else p_E  # the tube's frame at the pivot
        pts, axial = body_fn(q[:nq], frame)
        if self.tilted:
            # Ahead of the entry plane is the anatomy's: measured along the entry axis, not the tube's.
            axial = p_E[:3, 2].T @ (pts - ca.repmat(p_E[:3, 3], 1, pts.shape[1]))
            tube = tube_axis_points(frame, q[0])  # the straight tube at this depth, (3, T)
            values = model.value(ca.horzcat(pts, tube))
            # Only a tube that reaches past the cap's rim is constrained (a smooth switch, as the body's).
            w_tube = 1.0 / (1.0 + ca.exp(-(q[0] - ENTRY_SKIP_MM - 1.0) / 0.25))
            tube_clear = w_tube * (values[0, len(self.r_body):] - self.r_tube) + (1 - w_tube) * 50.0
            clearance = ca.horzcat(self._clearance(values[0, :len(self.r_body)], axial), tube_clear)
            points = ca.horzcat(pts, tube)
        else:
            clearance = self._clearance(model.value(pts), axial)
            points = pts
        tip, tip_dir = self.tip_fn(q[:nq], frame)
        objective = (100 * ca.sumsqr(tip - p_target) + st.w_direction * (1 - ca.dot(tip_dir, p_dir))
                     + 0.01 * ca.sumsqr(q[2:nq]) + 0.1 * ca.sumsqr(ca.fmax(0, st.comfort_mm - clearance)))
        if self.tilted:
            objective = objective + st.w_tilt * ca.sumsqr(q[nq:nq + 2])
            # Within the limit of the entry axis: cos(angle) = cos(tilt_x) cos(tilt_y).
            opti.subject_to(ca.cos(q[nq]) * ca.cos(q[nq + 1]) >= math.cos(st.max_tilt_rad))
        opti.minimize(objective)
        opti.subject_to(opti.bounded(-p_limit, q[2:nq], p_limit))  # bend limits (possibly relaxed)
        opti.subject_to(p_use_walls * (clearance - p_margin) >= 0)  # every body point clears the wall
        opti.subject_to(q[0] >= p_d0 + 1.0)  # at least 1 mm pushed beyond the start
        opti.subject_to(q[0] <= p_dmax)  # no deeper than the straight rigid tube allows
        if st.fixed_roll_rad is not None:
            opti.subject_to(q[1] == st.fixed_roll_rad)  # the user fixed the tube's roll
        return TaylorNLP(opti, model, points, self.solver, "final_pose")

    def _clearance(self, sdf, axial, exp=ca.exp):
        """(1, N) clearance of the body points from their SDF values (1, N) and axial coordinates
        (1, N), symbols (or numbers with ``exp=np.exp``): a smooth 0..1 weight of "ahead of the
        entry plane"; points behind it get 50 mm."""
        w_in = 1.0 / (1.0 + exp(-(axial - 0.5) / 0.25))
        return w_in * (sdf - self.r_body[None, :]) + (1 - w_in) * 50.0

    def frame(self, scene: Scene, q: np.ndarray) -> np.ndarray:
        """(4, 4) the tube's frame at the pivot for configuration ``q`` (2 + n,) or (4 + n,) (the
        entry frame without a tilt)."""
        nq = self.nq
        return tube2phantom(scene.entry2phantom, float(q[nq]), float(q[nq + 1])) if len(q) == nq + 2 \
            else scene.entry2phantom

    def _least_clearance(self, scene: Scene, q: np.ndarray, sdf: LocalSDF) -> float:
        """The smallest clearance (mm) of the problem's body points, and of the tube when it tilts."""
        frame = self.frame(scene, q)
        pts, axial = self._body(q[:self.nq], frame)
        if not self.tilted:
            v, _, _ = sdf.evaluate(pts.T)
            return float(np.min(self._clearance(v[None, :], axial, np.exp)))
        axial = scene.entry_axis @ (pts - scene.entry_origin[:, None])
        v, _, _ = sdf.evaluate(pts.T)
        least = float(np.min(self._clearance(v[None, :], axial[None, :], np.exp)))
        if q[0] > ENTRY_SKIP_MM + 1.0:
            tube = np.asarray(tube_axis_points(ca.DM(frame), float(q[0])))
            vt, _, _ = sdf.evaluate(tube.T)
            least = min(least, float(np.min(vt)) - self.r_tube)
        return least

    def _run(self, ask: PoseQuery, walls: bool, q0):
        """One solve from ``q0`` (2 + n,) (or (4 + n,)): (q, smallest clearance mm, iterations)."""
        p = np.concatenate([np.asarray(ask.scene.entry2phantom, float).ravel(order="F"), ask.target.point_mm,
                            ask.target.direction, [ask.margin_mm, ask.d0_mm, ask.dmax_mm], ask.limits_rad,
                            [1.0 if walls else 0.0]])
        q, stats = self._nlp.solve(p, q0, ask.sdf)
        return q, self._least_clearance(ask.scene, q, ask.sdf), int(stats.get("iter_count", 0))

    def solve(self, scene: Scene, target: InsertionTarget, margin: float, d0: float, dmax: float,
              sdf: LocalSDF) -> FinalPose:
        """The final pose reaching ``target`` with every body point ``margin`` mm from the wall of
        ``sdf``, the base between ``d0`` and ``dmax`` mm deep; InfeasibleError saying why when there
        is none."""
        ask = self.query(scene, target, margin, (d0, dmax), sdf)
        q, err, cl, iters = self._best(ask, walls=True)
        if err > self.tol or cl < margin - 1e-3:
            self._diagnose(ask, (q, err, cl))
        return _pose(q, iters, self.n)

    def query(self, scene: Scene, target: InsertionTarget, margin: float, depth_range_mm: tuple[float, float],
              sdf: LocalSDF) -> PoseQuery:
        """The :class:`PoseQuery` of these arguments, within the robot's bend limits."""
        d0, dmax = depth_range_mm
        return PoseQuery(scene, target, margin, d0, dmax, sdf, np.array(self.robot.bend_limits_rad))

    def alternatives(self, scene: Scene, target: InsertionTarget, margin: float, d0: float, dmax: float,
                     sdf: LocalSDF, count: int = 3) -> list[FinalPose]:
        """Other clear final poses of the library, the least bent first: where the insertion from
        the best final pose fails (a strong bend cannot be reached within the rate limit over a
        short push), a gentler one may not. Each has the tip on the target (or within 0.9 x the
        tolerance) and every body point ``margin`` mm clear by ``sdf``."""
        if self.settings.fixed_roll_rad is not None:
            return []
        ask = self.query(scene, target, margin, (d0, dmax), sdf)
        Q = self._candidates(ask, target.point_mm, d0 + 1.0, dmax)
        Q, least, _ = self.library.rank(scene, target, Q, sdf, margin, self.settings)
        Q = Q[least >= margin]
        Q = Q[np.argsort(np.max(np.abs(Q[:, 2:self.nq]), axis=1), kind="stable")]
        return [_pose(q, 0, self.n) for q in distinct(Q, count)]

    def ranked_poses(self, scene: Scene, target: InsertionTarget, margin: float, depth_range_mm: tuple[float, float],
                     sdf: LocalSDF, count: int = 6) -> list[FinalPose]:
        """The library's ``count`` best distinct poses with the tip on the target, clear or not (the
        clearest first among those that are not): the rolls and tilts a search over the push tries
        first. Empty with a fixed roll."""
        if self.settings.fixed_roll_rad is not None:
            return []
        d0, dmax = depth_range_mm
        ask = self.query(scene, target, margin, (d0, dmax), sdf)
        Q = self._candidates(ask, target.point_mm, d0 + 1.0, dmax)
        Q, _, _ = self.library.rank(scene, target, Q, sdf, margin, self.settings)
        return [_pose(q, 0, self.n) for q in distinct(Q, count)]

    def _candidates(self, ask: PoseQuery, point_mm, lo: float, hi: float) -> np.ndarray:
        """The library's candidates with the tip on ``point_mm``: (C, 2 + n), or (C, 4 + n) over the tilts of
        :func:`~planner.problems.insertion_tube.library_tilts`, each no deeper than its tube allows."""
        if not self.tilted:
            return self.library.candidates(ask.scene, point_mm, lo, hi)
        tilts = library_tilts(ask.scene, ask.target, self.settings.max_tilt_rad)
        deepest, _ = tube_depths(ask.sdf, ask.scene.entry2phantom, tilts, self.r_tube, ask.margin_mm,
                                 self.robot.rigid_tube_length_mm)
        return self.library.candidates_tilted(ask.scene, point_mm, lo, np.minimum(hi, deepest), tilts)

    def _starts(self, ask: PoseQuery, walls: bool) -> list[np.ndarray]:
        """Initial configurations (2 + n,) (or (4 + n,)) of the multi-start, in the order they are tried:
        the best distinct clear poses of the library (:mod:`planner.problems.final_pose_library`)
        when the walls count, then the fixed guesses (only the library's when it has no clear pose)."""
        scene, target, d0, dmax = ask.scene, ask.target, ask.d0_mm, ask.dmax_mm
        starts, clear = self._library_starts(ask) if walls else ([], False)
        if walls and self.settings.fixed_roll_rad is None and not clear:
            # No clear pose in the whole library: its least bad poses only (the NLP may still clear
            # one within the tolerance), or, with no pose at all, straight to the diagnosis. The
            # fixed guesses never found what the library missed on the 60 shipped targets (same
            # verdicts, 37 -> 11 s of CPU for all of them: most targets are unreachable).
            return starts
        # Initial depth: the target's distance along the entry axis minus the robot length.
        axial = float((target.point_mm - scene.entry_origin) @ scene.entry_axis)
        d_init = float(np.clip(axial - self.robot.total_length_mm * 0.9, d0 + 1.0, dmax))
        local = np.linalg.inv(scene.entry2phantom) @ np.append(target.point_mm, 1.0)
        roll_guess = math.atan2(-local[0], local[1])  # roll that puts +y (section 1 "up") towards it
        # Four rolls with nearly straight bends, then the same rolls with both sections bent hard
        # (a pose at the bend limits is a different basin: found by RRT-Connect on a phantom where
        # the gentle starts all ended against the wall), and deeper.
        big = 0.8 * float(np.min(ask.limits_rad))
        guesses = [(0.0, 0.05, 0.0), (math.pi / 2, 0.05, 0.0), (-math.pi / 2, 0.05, 0.0), (math.pi, 0.05, 0.0),
                   (0.0, big, 10.0), (math.pi / 2, big, 10.0), (-math.pi / 2, big, 10.0), (math.pi, big, 10.0)]
        tilt = list(scene.tube_tilt_rad) if self.tilted else []  # the tube that goes deepest
        return starts + [np.array([min(d_init + deeper, dmax), roll_guess + droll] + [bend] * self.n + tilt)
                         for droll, bend, deeper in guesses]

    def _library_starts(self, ask: PoseQuery, count: int = 3):
        """(the ``count`` best distinct library poses (2 + n,) (or (4 + n,)), whether the best is clear): the
        tip on the target; if none is clear, the tip anywhere on a shell at 0.9 x the tolerance
        around it (a pose there is still admissible). Empty with a fixed roll (the library chooses
        the roll)."""
        if self.settings.fixed_roll_rad is not None:
            return [], False
        scene, target, margin, sdf = ask.scene, ask.target, ask.margin_mm, ask.sdf
        lo, hi = ask.d0_mm + 1.0, ask.dmax_mm
        Q = self._candidates(ask, target.point_mm, lo, hi)
        Q, least, _ = self.library.rank(scene, target, Q, sdf, margin, self.settings)
        if not len(Q) or least[0] < margin:
            # Nothing clear with the tip exactly on the target: points of the tolerance ball too.
            R = scene.entry2phantom[:3, :3]
            local = np.linalg.solve(scene.entry2phantom, np.append(target.point_mm, 1.0))[:3]
            radial = np.array([local[0], local[1], 0.0]) / max(np.hypot(local[0], local[1]), 1e-9)
            # The entry frame's axes, and towards / away from the entry axis (a target at the edge
            # of the reach is reached 0.9 tolerance nearer the axis).
            dirs = np.vstack([np.eye(3), -np.eye(3), radial, -radial])
            shell = [target.point_mm + 0.9 * self.tol * (R @ e) for e in dirs]
            Q = np.vstack([Q] + [self._candidates(ask, p, lo, hi) for p in shell])
            Q, least, _ = self.library.rank(scene, target, Q, sdf, margin, self.settings)
        return distinct(Q, count), bool(len(Q)) and bool(least[0] >= margin)

    def _best(self, ask: PoseQuery, walls: bool):
        """Best of the multi-start: ``(q (2 + n,) or (4 + n,), tip error mm, smallest clearance mm,
        iterations)``, preferring poses clear of the wall (when ``walls``), then the smallest tip
        error; stops at the first start that meets both."""
        best = None
        iters = 0
        for q0 in self._starts(ask, walls):
            q, cl, n = self._run(ask, walls, q0)
            iters += n
            tip, _ = self.tip_fn(q[:self.nq], self.frame(ask.scene, q))
            err = float(np.linalg.norm(np.asarray(tip).ravel() - ask.target.point_mm))
            ok_walls = (not walls) or cl >= ask.margin_mm - 1e-3
            key = (not ok_walls, err)
            if best is None or key < best[0]:
                best = (key, q, err, cl)
            if ok_walls and err <= self.tol:
                break
        if best is None:  # no start at all: nothing reaches the target (the diagnosis says why)
            return np.full(self.nq + 2 if self.tilted else self.nq, np.nan), math.inf, -math.inf, iters
        return best[1], best[2], best[3], iters

    def _diagnose(self, ask: PoseQuery, best=None):
        """Raise the InfeasibleError that says why the final pose cannot be reached (``best``: the
        multi-start's best pose with the walls, (q, tip error mm, least clearance mm))."""
        # 1. A centreline narrower than the robot says it first (it is no refusal before trying:
        # the body need not follow the centreline, so a target is always tried).
        scene, target, margin, limits = ask.scene, ask.target, ask.margin_mm, ask.limits_rad
        check_route_width(scene, self.robot, margin)
        # 2. Ignoring the walls, is the target within the bend limits at all?
        q_free, err_free, _, _ = self._best(ask, walls=False)
        if err_free > self.tol:
            self._raise_out_of_reach(ask, q_free, err_free)
        # 3. Reachable without walls but not with them: no clear pose. A branch that turns more
        # than the needle can is entered only with the body pressed against the carina.
        reach = math.degrees(max_needle_turn_rad(self.robot, limits))
        turn = math.degrees(math.acos(float(np.clip(target.direction @ scene.entry_axis, -1.0, 1.0))))
        tilt = math.degrees(self.settings.max_tilt_rad)
        # A tilted tube turns the needle that much further (the tilt and the bends add up at most).
        also = f" (and the tube's tilt {tilt:.0f}° more)" if self.tilted else ""
        raise InfeasibleError(
            f"target {target.name}: every final pose that reaches it comes closer than {margin:.2f} mm to the wall"
            f"{self._best_words(best, margin, limits)}; the airway there turns {turn:.1f}° from the tube's axis and "
            f"the {_SECTION_WORDS[self.n]} sections turn the needle at most {reach:.1f}°{also}; try a point nearer the branch's start, "
            "a smaller --margin-mm, or larger bend limits",
            reason="no_clear_pose", turn_deg=turn, max_turn_deg=reach + (tilt if self.tilted else 0.0),
            **self._best_numbers(best),
        )

    def _best_words(self, best, margin: float, limits) -> str:
        """' (the best: 0.12 mm from the wall, bent 27.4° and 18.1° of ±30°)': what the closest
        miss of the multi-start looked like, or '' when no start reached anywhere near."""
        if best is None or not np.all(np.isfinite(best[0])) or not math.isfinite(best[2]):
            return ""
        q, err, cl = best
        bends = bend_words(q[2:self.nq])
        near = f"{cl:.2f} mm from the wall" if cl < margin - 1e-3 else f"clear, but the needle {err:.1f} mm from the goal"
        return f" (the best: {near}, bent {bends} of ±{math.degrees(float(np.max(limits))):.0f}°)"

    @staticmethod
    def _best_numbers(best) -> dict:
        """The best miss as error fields: best_clearance_mm, best_tip_error_mm (nothing without one)."""
        if best is None or not math.isfinite(best[2]) or not math.isfinite(best[1]):
            return {}
        return {"best_clearance_mm": float(best[2]), "best_tip_error_mm": float(best[1])}

    def _raise_out_of_reach(self, ask: PoseQuery, q_free, err_free):
        """The target is missed even without walls: say whether the rigid tube, the bend limits or
        the robot's length is what stops it."""
        # How much bend would it need? Relax the limits to the joints' geometric range.
        target, dmax, limits = ask.target, ask.dmax_mm, ask.limits_rad
        wide = np.full(self.n, math.radians(89.0))
        q_wide, err_wide, _, _ = self._best(replace(ask, limits_rad=wide), walls=False)
        need = math.degrees(max(abs(float(v)) for v in q_wide[2:self.nq]))
        if math.isfinite(dmax) and dmax < 1e3 and q_free[0] >= dmax - 0.5:
            # The base is pushed as deep as the straight tube allows: the tube is what stops us.
            how = (f"from there it needs {need:.0f}° of bend (limit ±{math.degrees(limits.max()):.0f}°)"
                   if err_wide <= self.tol else f"from there the needle stays {err_free:.1f} mm short")
            tilted = f" (tilted as far as {math.degrees(self.settings.max_tilt_rad):g}° about the entry)" \
                if self.tilted else ""
            raise InfeasibleError(
                f"target {target.name} is unreachable: the rigid tube{tilted} meets the wall at depth {dmax:.1f} mm "
                f"before the target, and {how}",
                reason="rigid_tube", depth_mm=dmax, needed_bend_deg=need,
            )
        if err_wide <= self.tol:
            raise InfeasibleError(
                f"target {target.name} is unreachable within the bend limits ±{math.degrees(limits.max()):.0f}°: "
                f"it needs {need:.0f}°",
                reason="bend_limit", needed_bend_deg=need,
            )
        raise InfeasibleError(
            f"target {target.name} is out of the robot's reach even with its bend limits relaxed to "
            f"±{math.degrees(wide[0]):.0f}° (the joints' geometric range; closest tip approach {err_wide:.1f} mm)",
            reason="out_of_reach", distance_mm=err_wide,
        )


_SECTION_WORDS = {2: "two", 3: "three"}


def bend_words(bends_rad) -> str:
    """'27.4° and 18.1°' (or '27.4°, 18.1° and 3.0°'): the magnitudes of the bends (n,) rad."""
    words = [f"{math.degrees(abs(float(v))):.1f}°" for v in bends_rad]
    return ", ".join(words[:-1]) + " and " + words[-1]
