"""The transcription of the insertion problem (:mod:`planner.problems.insertion`) into one CasADi NLP.

Knots. K knots along the push at depths ``d_k = d0 + (d_end - d0) * knot_fractions(K)[k]``: the
start depth ``d0`` has the needle tip ``start_clearance_mm`` behind the entry plane; the final depth
``d_end`` comes from the final-pose problem (:mod:`planner.problems.insertion_final_pose`), which
also warm-starts the bends. With the depths fixed, which body samples are ahead of the entry plane
is known, and enters as a 0/1 mask.

Variables: one tube roll ``v_roll`` (rad) and the bends ``v_theta (n, K)`` (rad), n the robot's
sections (2 or 3; the rows in section order, so a 2-section problem is the same NLP). Parameters:
entry2phantom, the target point and direction, the margin, the knot depths, the inside mask and
the largest bend change between knots, so the problem is built once per robot and settings
(:func:`insertion_nlp_for`) and re-solved for every target of every phantom. Body samples
every ``body_spacing_mm`` of arclength (:func:`body_samples`) are placed in the phantom by
:func:`planner.model.body.centreline_in_phantom_fn`; the clearance model is the scene's
``clearance_fn`` (a smooth SDF, positive inside the lumen), seen through its second-order Taylor
model at every iterate (:mod:`planner.problems.taylor_nlp`: the solver's exact Hessian in SX).

With a tilt allowed (``InsertionSettings.max_tilt_rad > 0``) two more variables ``v_tilt`` (rad),
held over the push like the roll, pivot the tube about the entry point: the body is placed in the
tilted tube's frame, the straight tube from the entry to the base at the final depth (the longest
it is over the push) is kept ``margin`` clear too, and cos(tilt_x) cos(tilt_y) >= cos(max_tilt)
(:mod:`planner.problems.insertion_tube`). Without it the problem has no tilt variables.

The solver and its options come from :mod:`planner.problems.solver` (``solver=``, default
:data:`planner.problems.solver.INSERTION`, its iteration limit ``InsertionSettings.max_iter``).
``solve(..., initial_guess=)`` starts from a given :class:`~planner.problems.insertion_solution.InitialGuess`
(its depths the knot schedule) instead of the final pose's warm start.

When the solver fails from the final pose's warm start, the robot may bend in air before its needle
enters (no rate limit on those intervals) and the final-pose library's gentler poses are tried.

Start here: ``InsertionNLP(robot, settings).solve(scene, target) -> InsertionSolution``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple

import casadi as ca
import numpy as np

from planner.core.casadi_buffer import Buffered
from planner.core.errors import InfeasibleError
from planner.model.body import body_radius_mm, centreline_in_phantom_fn
from planner.model.kinematics import base2phantom, frame_at_arclength, kinematics_for, tube2phantom
from planner.model.robot import Robot
from planner.model.tube_tilt import tilt_angle_rad
from planner.problems import solver as solvers
from planner.problems.insertion import (
    ENTRY_SKIP_MM,
    InsertionSettings,
    InsertionTarget,
    Scene,
    wrap_angle,
)
from planner.problems.insertion_final_pose import FinalPose, FinalPoseNLP, bend_words
from planner.problems.insertion_solution import InitialGuess, InsertionSolution
from planner.problems.insertion_tube import TUBE_POINTS, tilted_frame, tube_axis_points
from planner.problems.solver import SolverSettings
from planner.problems.taylor_nlp import LocalSDF, LocalSDFs, SDFModel, TaylorNLP


def knot_fractions(K: int, late_weight: float = 0.6) -> np.ndarray:
    """(K,) increasing fractions 0..1 of the push at which the optimiser's knots sit: about four
    times denser at the end, where the robot bends into the branch, than at the start, where it
    slides straight down the trachea."""
    u = np.linspace(0.0, 1.0, K)
    return (1 - late_weight) * u + late_weight * (1 - (1 - u) ** 2)


def body_samples(robot: Robot, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Arclengths (N,) mm of the optimiser's body samples, evenly spaced at most ``spacing_mm``
    apart from the base to the needle tip, and the body radius (N,) mm at each."""
    n = max(2, int(math.ceil(robot.total_length_mm / spacing_mm)) + 1)
    s = np.linspace(0.0, robot.total_length_mm, n)
    return s, body_radius_mm(robot, s)


def tip_in_phantom_fn(robot: Robot) -> ca.Function:
    """CasADi Function (q (2 + n,) = (depth_mm, roll_rad, the n bends rad), entry2phantom (4, 4)) ->
    (tip_mm (3,), tip_dir (3,)) in the phantom frame."""
    n = robot.n_sections
    q = ca.SX.sym("q", 2 + n)
    E = ca.SX.sym("entry2phantom", 4, 4)
    T = base2phantom(E, q[0], q[1]) @ frame_at_arclength(robot, robot.total_length_mm, *[q[2 + k] for k in range(n)])
    return ca.Function("tip_in_phantom", [q, E], [T[:3, 3], T[:3, 2]], ["q", "entry2phantom"], ["tip_mm", "tip_dir"])


class InsertionNLP:
    """The insertion NLP for one robot, built once and re-solved for many scenes and targets.

    Parameters of the built problem: entry2phantom, target point and direction, margin, knot
    depths and the inside mask. The clearance model is part of the structure, so build one problem
    per phantom. ``body_fn`` and ``tip_fn`` are the CasADi Functions of the body samples and the
    needle tip in the phantom frame (``tip_fn`` also gives the plan's ``tip_mm`` column).
    """

    def __init__(self, robot: Robot, settings: InsertionSettings = InsertionSettings(),
                 solver: SolverSettings = solvers.INSERTION):
        self.robot = robot
        self.n = robot.n_sections
        """Bends a knot: one a section."""
        self.settings = settings
        self.solver = solver.with_max_iter(settings.max_iter)
        self.kin = kinematics_for(robot)
        self._s_body, r_body = body_samples(robot, settings.body_spacing_mm)
        self._r_body = r_body
        self.tilted = settings.max_tilt_rad > 0
        self._r_tube = robot.rigid_tube_diameter_mm / 2
        self.body_fn = centreline_in_phantom_fn(robot, self._s_body)
        self.tip_fn = tip_in_phantom_fn(robot)
        # The SDF enters through its Taylor model at every iterate (planner.problems.taylor_nlp):
        # the solver gets the exact Hessian, generated in SX, without differentiating the B-spline in
        # MX (that cost 13 of 20 ms an iteration), and the built problem holds nothing of a phantom.
        # A quasi-Newton Hessian fails on the phantoms (declared infeasible).
        self._local_sdf = LocalSDFs()
        self._body_map = self.body_fn.map(settings.knots)
        self._body_numbers = Buffered(self._body_map)  # the same, on numpy arrays
        self._nlp = self._transcribe(r_body)
        self._final_nlp = FinalPoseNLP(robot, self.body_fn, self.tip_fn, r_body, settings)

    # ---- the transcription -------------------------------------------------------------------
    def _transcribe(self, r_body: np.ndarray) -> TaylorNLP:
        """The NLP: parameters (entry2phantom (4, 4), target (3,), direction (3,), margin, depth
        (1, K), inside (1, N*K), step (1, K-1)[, tube_on]), variables (roll[, tilt (2,)], theta (n, K))."""
        st = self.settings
        K = st.knots
        n_body = len(self._s_body)
        opti = ca.Opti()
        # -- parameters (set per solve) --
        # The depth schedule is fixed before this solve (from the final-pose problem): knots run
        # from the start (robot outside) to the final depth. With depth known, which body samples
        # are inside the anatomy (ahead of the entry plane) is known too, and goes in as a 0/1
        # mask: no smooth blend across the entry plane, a much better conditioned NLP.
        p_E = opti.parameter(4, 4)  # entry2phantom
        p_target = opti.parameter(3)  # needle tip goal, phantom frame, mm
        p_dir = opti.parameter(3)  # desired needle direction at the goal
        p_margin = opti.parameter()  # clearance bound, mm
        p_depth = opti.parameter(1, K)  # base depth of each knot, mm
        p_inside = opti.parameter(1, n_body * K)  # 1 where a body sample is ahead of the entry plane
        p_step = opti.parameter(1, K - 1)  # largest bend change between knots, rad (see _steps)
        p_tube_on = opti.parameter() if self.tilted else None  # 1 when the tube reaches past the cap's rim
        n_tube = TUBE_POINTS if self.tilted else 0
        model = SDFModel(opti, n_body * K + n_tube)  # the SDF's Taylor model at the body samples (last parameters)
        # -- decision variables --
        v_roll = opti.variable()  # tube roll for the whole insertion, rad
        v_tilt = opti.variable(2) if self.tilted else None  # tube tilt about the entry point, rad
        v_theta = opti.variable(self.n, K)  # bends at each knot, rad
        frame = tilted_frame(p_E, v_tilt) if self.tilted else p_E  # the tube's frame at the pivot
        Q = ca.vertcat(p_depth, ca.repmat(v_roll, 1, K), v_theta)  # (2 + n, K) configurations
        pts, _ = self._body_map(Q, ca.repmat(frame, 1, K))  # (3, N*K) body samples, phantom frame
        radius = ca.DM(np.tile(r_body, K)).T
        tube = None
        if self.tilted:
            # The straight tube at the final depth: at every earlier knot it is part of this one.
            tube_pts = tube_axis_points(frame, p_depth[0, K - 1])
            values = model.value(ca.horzcat(pts, tube_pts))
            clearance = values[0, :n_body * K] - radius  # (1, N*K), body surface to wall, mm
            tube = (values[0, n_body * K:] - self._r_tube, p_tube_on)  # (1, T) tube surface to wall, mm
            points = ca.horzcat(pts, tube_pts)
        else:
            clearance = model.value(pts) - radius  # (1, N*K), body surface to wall, mm
            points = pts
        dth = v_theta[:, 1:] - v_theta[:, :-1]  # bend change between knots (n, K-1), rad
        d2th = v_theta[:, 2:] - 2 * v_theta[:, 1:-1] + v_theta[:, :-2]  # second differences (n, K-2)
        tip, tip_dir = self.tip_fn(Q[:, -1], frame)  # needle tip and direction at the last knot
        sym = _Symbols(v_theta, v_roll, dth, d2th, clearance, p_inside, p_margin, p_step, tip, tip_dir, p_target, p_dir)
        objective = self._objective(sym)
        self._constrain(opti, sym)
        if self.tilted:
            objective = objective + self._tilt_terms(opti, v_tilt, tube, p_margin)
        opti.minimize(objective)
        return TaylorNLP(opti, model, points, self.solver, "insertion")

    def _tilt_terms(self, opti, v_tilt, tube, p_margin):
        """The tilt's constraints (within ``max_tilt_rad`` of the entry axis; the straight tube
        ``margin`` clear while it reaches past the cap's rim) and its objective terms (a little
        tilt, the tube's clearance hinge like one knot of the body's)."""
        st = self.settings
        tube_clearance, on = tube
        opti.subject_to(ca.cos(v_tilt[0]) * ca.cos(v_tilt[1]) >= math.cos(st.max_tilt_rad))
        opti.subject_to(on * (tube_clearance - p_margin) + (1 - on) * 10.0 >= 0)
        hinge = on * ca.fmax(0, st.comfort_mm - tube_clearance)
        return st.w_tilt * ca.sumsqr(v_tilt) + st.w_clearance / st.knots * ca.sumsqr(hinge)

    def _objective(self, sym: _Symbols):
        """Squared hinge below the comfortable clearance (inside samples only), smooth bends, a
        little effort, and the needle along the target direction at the end."""
        st = self.settings
        hinge = sym.inside * ca.fmax(0, st.comfort_mm - sym.clearance)
        scale = 1.0 / st.knots
        return (
            st.w_clearance * scale * ca.sumsqr(hinge)
            + st.w_smooth1 * ca.sumsqr(sym.dtheta)
            + st.w_smooth2 * ca.sumsqr(sym.d2theta)
            + st.w_effort * scale * ca.sumsqr(sym.theta)
            + st.w_direction * (1 - ca.dot(sym.tip_dir, sym.goal_dir))
        )

    def _constrain(self, opti, sym: _Symbols):
        """Every constraint of the insertion, one line each."""
        st = self.settings
        for k, lim in enumerate(self.robot.bend_limits_rad):
            opti.subject_to(opti.bounded(-lim, sym.theta[k, :], lim))  # section k+1's bend limit
        step = ca.repmat(sym.step, self.n, 1)
        opti.subject_to(opti.bounded(-step, sym.dtheta, step))  # bend change per mm pushed
        # Every body sample inside clears the wall. Samples outside get a constant slack of 10 mm, so
        # their rows are strictly inactive (a 0 >= 0 row would be degenerate and stall the solver).
        opti.subject_to(sym.inside * (sym.clearance - sym.margin) + (1 - sym.inside) * 10.0 >= 0)
        opti.subject_to(ca.sumsqr(sym.tip - sym.goal) <= st.tip_tolerance_mm**2)  # reach the target
        opti.subject_to(sym.theta[:, 0] == 0)  # start straight, outside the anatomy
        if st.fixed_roll_rad is not None:
            opti.subject_to(sym.roll == st.fixed_roll_rad)  # the user fixed the tube's roll

    # ---- solving -------------------------------------------------------------------------------
    def _inside_mask(self, depth_mm: np.ndarray) -> np.ndarray:
        """(1, N*K) 1.0 where a body sample lies ahead of the entry plane at that knot's depth.

        The axial position of a sample is at most depth + arclength (bending only shortens it), so
        a sample counts as inside as soon as it could be; a bent sample just behind the plane is
        then constrained a little early, which is safe. A tube tilted by up to ``max_tilt_rad``
        puts a base behind the entry (depth < 0) only depth cos(max_tilt) behind it.
        """
        d = depth_mm
        if self.tilted:
            d = np.where(d < 0, d * math.cos(self.settings.max_tilt_rad), d)
        ahead = d[:, None] + self._s_body[None, :] > 0.0
        return ahead.astype(float).reshape(1, -1)

    def _warm_bends(self, final: FinalPose, depth_mm: np.ndarray) -> np.ndarray:
        """(n, K) initial bends: straight until the needle nears the target, then a smoothstep
        blend into the final pose's bends."""
        ramp_len = self.robot.total_length_mm
        ramp = np.clip((depth_mm - (final.depth_mm - ramp_len)) / ramp_len, 0.0, 1.0)
        ramp = ramp * ramp * (3 - 2 * ramp)  # smoothstep
        return np.vstack([theta * ramp for theta in final.bends_rad])

    def _steps(self, depth: np.ndarray, free_in_air: bool) -> np.ndarray:
        """(K-1,) largest bend change between knots, rad: ``max_bend_change_deg_per_mm`` times the
        depth step; with ``free_in_air``, the whole bend range where the needle tip is still behind
        the entry plane at the interval's end (the robot bends in air before it enters)."""
        step = math.radians(self.settings.max_bend_change_deg_per_mm) * np.diff(depth)
        if free_in_air:
            outside = depth[1:] + self.robot.total_length_mm <= 0.0
            step = np.where(outside, 2.0 * max(self.robot.bend_limits_rad), step)
        return step

    def _admissible(self, th: np.ndarray, steps: np.ndarray, clearance: np.ndarray, tip: np.ndarray,
                    target: InsertionTarget, margin: float) -> bool:
        """Whether bends (n, K) satisfy every constraint of the problem (``steps`` (K-1,) the
        largest bend change between knots; ``clearance`` the body's, and the tube's when it tilts)."""
        st = self.settings
        lim = np.asarray(self.robot.bend_limits_rad)[:, None]
        rate = steps
        return bool(
            np.all(np.abs(th) <= lim + 1e-9)
            and np.all(np.abs(np.diff(th, axis=1)) <= rate + 1e-7)
            and np.all(np.abs(th[:, 0]) <= 1e-7)
            and np.all(clearance >= margin - 1e-6)
            and np.linalg.norm(tip - target.point_mm) <= st.tip_tolerance_mm + 1e-6
        )

    def solve(self, scene: Scene, target: InsertionTarget, margin_mm: float | None = None,
              initial_guess: InitialGuess | None = None) -> InsertionSolution:
        """Solve for ``target`` in ``scene``. Raises InfeasibleError when no admissible motion exists.

        ``initial_guess``: start from it (its depths become the knot schedule; ValueError when it
        does not fit this problem) and, should the solver fail from there, from the final pose as
        without one."""
        st = self.settings
        if initial_guess is not None:
            initial_guess.check(st.knots, self.tilted, self.n)
        margin = st.margin_mm if margin_mm is None else margin_mm
        d0 = -self.robot.total_length_mm - st.start_clearance_mm
        dmax = min(scene.tube_free_depth_mm, 1e4)
        t0 = time.perf_counter()
        sdf = self._local_sdf(scene.clearance_fn)
        ask = _Request(scene, target, margin, sdf, t0)
        if initial_guess is not None:
            try:
                return self._solve_from(ask, _guess_pose(initial_guess), np.asarray(initial_guess.depth_mm, float),
                                        _Start(guess=initial_guess))
            except InfeasibleError as e:
                if e.reason != "solver_failed":
                    raise
        final = self._final_nlp.solve(scene, target, margin, d0, dmax, sdf)
        ask = _Request(scene, target, margin, sdf, t0, time.perf_counter() - t0)
        depth = d0 + (final.depth_mm - d0) * knot_fractions(st.knots)
        try:
            return self._solve_from(ask, final, depth)
        except InfeasibleError as e:
            if e.reason != "solver_failed":
                raise
            failure = e
        # A target just past the entry may need more bend than the push allows at the rate limit
        # (RRT-Connect, which has no such limit, reached one on a real airway, HuBMAP VH male B2):
        # let the robot bend in air before its needle enters, then try gentler final poses of the
        # library, whose short push needs less bend.
        # At most two more solves: each failing one costs up to max_iter iterations (0.7-2.5 s).
        for alt in [final] + self._final_nlp.alternatives(scene, target, margin, d0, dmax, sdf, count=1):
            depth = d0 + (alt.depth_mm - d0) * knot_fractions(st.knots)
            try:
                return self._solve_from(ask, alt, depth, _Start(free_in_air=True))
            except InfeasibleError as e:
                failure = e
        raise failure

    def solve_from_pose(self, scene: Scene, target: InsertionTarget, final: FinalPose, margin_mm: float,
                        free_in_air: bool = False) -> InsertionSolution:
        """The insertion NLP warm-started from the final pose ``final`` alone (no multi-start, no
        fallback), knots from the start depth to ``final.depth_mm``."""
        d0 = -self.robot.total_length_mm - self.settings.start_clearance_mm
        depth = d0 + (final.depth_mm - d0) * knot_fractions(self.settings.knots)
        ask = _Request(scene, target, margin_mm, self._local_sdf(scene.clearance_fn), time.perf_counter())
        return self._solve_from(ask, final, depth, _Start(free_in_air=free_in_air))

    def _solve_from(self, ask: _Request, final: FinalPose, depth: np.ndarray,
                    start: _Start | None = None) -> InsertionSolution:
        """The insertion NLP from the final pose's warm start (or ``start.guess``), knots at ``depth`` (K,)."""
        start = start or _Start()
        inside = self._inside_mask(depth)
        steps = self._steps(depth, start.free_in_air)
        p = [np.asarray(ask.scene.entry2phantom, float).ravel(order="F"), ask.target.point_mm,
             ask.target.direction, [ask.margin_mm], depth, inside.ravel(), steps]
        g = start.guess
        bends = self._warm_bends(final, depth) if g is None else g.bends_rad
        x0 = [[final.roll_rad], np.asarray(bends, float).ravel(order="F")]
        if self.tilted:
            p.append([1.0 if depth[-1] > ENTRY_SKIP_MM + 1.0 else 0.0])  # the tube reaches past the cap's rim
            x0.insert(1, [final.tilt_x_rad, final.tilt_y_rad])
        x, stats = self._nlp.solve(np.concatenate(p), np.concatenate(x0), ask.sdf)
        out = self._outputs(x, ask.scene, depth, ask.sdf)
        return self._solution(ask, _Knots(depth, steps, inside), final, out, stats)

    def _outputs(self, x: np.ndarray, scene: Scene, depth: np.ndarray, sdf: LocalSDF):
        """(roll, theta (n, K), clearance (1, N*K) mm, tilt (2,) or None, the tube's least
        clearance mm or None) at the solver's answer ``x``."""
        K = self.settings.knots
        roll = float(x[0])
        tilt = x[1:3].copy() if self.tilted else None
        th = x[3:].reshape(self.n, K, order="F") if self.tilted else x[1:].reshape(self.n, K, order="F")
        Q = np.vstack([depth, np.full(K, roll), th])
        frame = scene.entry2phantom if tilt is None else tube2phantom(scene.entry2phantom, *map(float, tilt))
        pts = self._body_numbers(Q, frame)[0]
        v, _, _ = sdf.evaluate(pts.T)
        tube = None
        if tilt is not None and depth[-1] > ENTRY_SKIP_MM + 1.0:
            tube_pts = np.asarray(tube_axis_points(ca.DM(frame), float(depth[-1])))
            tube = float(sdf.evaluate(tube_pts.T)[0].min()) - self._r_tube
        return roll, th, (v - np.tile(self._r_body, K))[None, :], tilt, tube

    def _solution(self, ask: _Request, knots: _Knots, final: FinalPose, out, stats: dict) -> InsertionSolution:
        """The InsertionSolution of the solver's output, or InfeasibleError if it failed and its
        last iterate breaks a constraint."""
        elapsed = time.perf_counter() - ask.t0
        depth, steps, inside = knots
        scene, target, margin = ask.scene, ask.target, ask.margin_mm
        end = solvers.outcome(stats, self.solver)
        status = end.status
        # The roll enters only through its sine and cosine; where nothing fixes it (a straight
        # tube) the solver lets it drift by turns (68 rad seen): report it within (-pi, pi].
        roll = wrap_angle(float(out[0]))
        th = np.asarray(out[1]).reshape(self.n, self.settings.knots)
        clearance = np.asarray(out[2]).ravel()[inside.ravel() > 0]
        tilt, tube = out[3], out[4]
        q_end = np.concatenate([[depth[-1], roll], th[:, -1]])
        frame = scene.entry2phantom if tilt is None else tube2phantom(scene.entry2phantom, *map(float, tilt))
        tip = np.asarray(self.tip_fn(q_end, frame)[0]).ravel()
        if tilt is not None:  # the tube's rows and the tilt's bound are constraints too
            within = math.cos(tilt[0]) * math.cos(tilt[1]) >= math.cos(self.settings.max_tilt_rad) - 1e-9
            clearance = np.append(clearance, tube if tube is not None else np.inf) if within else np.append(clearance, -np.inf)
        if not end.converged and not self._admissible(th, steps, clearance, tip, target, margin):
            raise InfeasibleError(
                f"solver failed ({status}) for target {target.name}: {_final_words(final)} clears the wall by "
                f"{margin:.2f} mm, but no push to it was found that keeps the body clear on the way (typically the "
                "bent sections sweep sideways into the wall as the tube pushes them); try a point nearer the branch's start, a smaller "
                "--margin-mm or another target",
                reason="solver_failed", status=status,
            )
        # An iterate that stopped short of optimal but satisfies every constraint is a usable plan:
        # the FCL certificate, not optimality, is the verdict (the status says it was not optimal).
        return InsertionSolution(
            depth_mm=depth,
            roll_rad=roll,
            theta1_rad=th[0],
            theta2_rad=th[1],
            status=status,
            iterations=end.iterations,
            solve_time_s=elapsed,
            min_sdf_clearance_mm=float(clearance.min()),
            tip_error_mm=float(np.linalg.norm(tip - target.point_mm)),
            stats={"final_pose_iterations": final.iterations, "final_pose_s": ask.t_final_s},
            tilt_rad=None if tilt is None else (float(tilt[0]), float(tilt[1])),
            theta3_rad=th[2] if self.n == 3 else None,
        )


class _Symbols(NamedTuple):
    """The insertion NLP's symbols that its objective and constraints read."""

    theta: ca.MX
    """(n, K) bends, rad (variables)."""
    roll: ca.MX
    """The tube's roll, rad (variable)."""
    dtheta: ca.MX
    """(n, K-1) bend changes between knots, rad."""
    d2theta: ca.MX
    """(n, K-2) second differences of the bends, rad."""
    clearance: ca.MX
    """(1, N*K) body surface to wall, mm."""
    inside: ca.MX
    """(1, N*K) 1 where a body sample is ahead of the entry plane (parameter)."""
    margin: ca.MX
    """The clearance bound, mm (parameter)."""
    step: ca.MX
    """(1, K-1) largest bend change between knots, rad (parameter)."""
    tip: ca.MX
    """(3,) the needle tip at the last knot, phantom frame, mm."""
    tip_dir: ca.MX
    """(3,) the needle direction at the last knot."""
    goal: ca.MX
    """(3,) the target point, phantom frame, mm (parameter)."""
    goal_dir: ca.MX
    """(3,) the target direction (parameter)."""


@dataclass(frozen=True)
class _Request:
    """One solve's question: reach ``target`` in ``scene`` ``margin_mm`` clear of ``sdf``; the clock
    started at ``t0`` (perf_counter, s), ``t_final_s`` spent in the final-pose problem."""

    scene: Scene
    target: InsertionTarget
    margin_mm: float
    sdf: LocalSDF
    t0: float
    t_final_s: float = 0.0


@dataclass(frozen=True)
class _Start:
    """How a solve starts: ``guess`` (the given initial guess, or None for the final pose's warm
    start) and ``free_in_air`` (no rate limit while the needle is behind the entry plane)."""

    guess: InitialGuess | None = None
    free_in_air: bool = False


class _Knots(NamedTuple):
    """The knot schedule of one solve: depth (K,) mm, largest bend steps (K-1,) rad, inside mask (1, N*K)."""

    depth: np.ndarray
    steps: np.ndarray
    inside: np.ndarray


def _guess_pose(guess: InitialGuess) -> FinalPose:
    """The final pose of an initial guess (its last knot; no iterations spent on it)."""
    tilt = guess.tilt_rad or (0.0, 0.0)
    third = None if guess.theta3_rad is None else float(guess.theta3_rad[-1])
    return FinalPose(float(guess.depth_mm[-1]), float(guess.roll_rad), float(guess.theta1_rad[-1]),
                     float(guess.theta2_rad[-1]), 0, float(tilt[0]), float(tilt[1]), third)


@lru_cache(maxsize=4)
def insertion_nlp_for(robot: Robot, settings: InsertionSettings) -> InsertionNLP:
    """The (cached) InsertionNLP of a robot and settings: nothing of a phantom is in it, so one
    build (about 0.5 s) serves every phantom of a process (a batch worker's, a benchmark's)."""
    return InsertionNLP(robot, settings)


def _final_words(final: FinalPose) -> str:
    """'the final pose (base at 66.9 mm, bent 39.3° and 36.0°, the tube tilted 5.3°)'."""
    tilt = math.degrees(float(tilt_angle_rad(final.tilt_x_rad, final.tilt_y_rad)))
    tilted = f", the tube tilted {tilt:.1f}°" if tilt > 0.05 else ""
    return f"the final pose (base at {final.depth_mm:.1f} mm, bent {bend_words(final.bends_rad)}{tilted})"
