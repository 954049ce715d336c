"""Insertion planning: the bend sequence that carries the robot through the airway to a target.

The problem (stated here, solved with CasADi Opti + IPOPT):

- The rigid tube is pushed along the entry axis (the paper pushes it by hand), so the plan is
  indexed by depth: K knots at depths d_k = d_start + k / (K - 1) * (d_end - d_start), with the final
  depth ``d_end`` a decision variable. The tube's roll about its axis is one variable for the
  whole insertion (set once before pushing; it can be fixed instead).
- At every knot the two section bends (theta1_k, theta2_k) are free within the bend limits, change
  by at most ``max_bend_change_deg_per_mm`` per mm of insertion, and keep every body sample at
  least ``margin_mm`` from the wall (smooth B-spline SDF of the lumen; FCL certifies afterwards).
- At the last knot the needle tip is within ``tip_tolerance_mm`` of the target.
- Objective: a squared hinge below a comfortable clearance, smooth bends (first and second
  differences), a little tendon effort, and the needle pointing along the target direction.

The optimiser sees a subsampled body; the verdict is always FCL's, on the dense 1 mm plan
(``planner.world.certify``). If certification fails the margin is raised and the problem solved again.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from planner.core.casadi_tools import bake, expandable
from planner.core.errors import ConfigError, InfeasibleError
from planner.model.kinematics import base2entry, base2phantom, frame_at_arclength, kinematics_for
from planner.model.robot import Robot


@dataclass(frozen=True)
class InsertionSettings:
    """Settings of the insertion problem. mm, rad, s."""

    margin_mm: float = 0.3
    """Hard lower bound on the clearance of every body part (optimiser and certificate)."""
    comfort_mm: float = 1.5
    """Clearance below which the objective starts to push the body away from the wall."""
    knots: int = 24
    """Optimiser knots along the insertion (the plan file is resampled every ``plan_step_mm``)."""
    plan_step_mm: float = 1.0
    """Depth step of the plan file's knots."""
    tip_tolerance_mm: float = 1.0
    """Largest distance of the final needle tip from the target."""
    max_bend_change_deg_per_mm: float = 4.0
    """Largest change of either bend per mm of insertion."""
    insertion_speed_mm_s: float = 2.0
    """Nominal pushing speed, used for the plan's time stamps."""
    body_spacing_mm: float = 4.0
    """Spacing of the body samples the optimiser sees (the certificate uses the exact capsules)."""
    fixed_roll_rad: float | None = None
    """Fix the tube's roll to this value (rad); None lets the optimiser choose it."""
    start_clearance_mm: float = 1.0
    """The first knot puts the needle tip this far behind the entry plane (robot outside)."""
    w_clearance: float = 10.0
    w_smooth1: float = 20.0
    w_smooth2: float = 200.0
    w_effort: float = 0.05
    w_direction: float = 2.0
    max_iter: int = 400
    certify_retries: int = 3
    """How often the margin is raised and the problem re-solved after a failed certificate."""

    def __post_init__(self):
        checks = {
            "margin_mm": (self.margin_mm, 0.0, 10.0),
            "comfort_mm": (self.comfort_mm, self.margin_mm, 50.0),
            "knots": (self.knots, 4, 2000),
            "plan_step_mm": (self.plan_step_mm, 0.05, 20.0),
            "tip_tolerance_mm": (self.tip_tolerance_mm, 0.01, 50.0),
            "max_bend_change_deg_per_mm": (self.max_bend_change_deg_per_mm, 0.01, 90.0),
            "insertion_speed_mm_s": (self.insertion_speed_mm_s, 0.01, 100.0),
            "body_spacing_mm": (self.body_spacing_mm, 0.2, 20.0),
        }
        for name, (v, lo, hi) in checks.items():
            if not (lo <= v <= hi):
                raise ConfigError(f"insertion setting {name} = {v!r} is outside [{lo}, {hi}]")


@dataclass(frozen=True)
class Scene:
    """What the insertion problem needs of a phantom, in the phantom frame (mm).

    ``clearance_fn`` maps points (3, N) to the signed distance to the lumen wall (1, N), positive
    inside; it must accept CasADi MX symbols (a B-spline SDF). ``route_points_mm`` (P, 3) and
    ``route_radius_mm`` (P,) are the airway centreline from the entry to the target (warm start and
    diagnosis).
    """

    entry2phantom: np.ndarray
    clearance_fn: ca.Function
    route_points_mm: np.ndarray
    route_radius_mm: np.ndarray
    tube_free_depth_mm: float = math.inf
    """Deepest base depth at which the straight rigid tube still clears the wall by the margin."""

    @property
    def entry_origin(self) -> np.ndarray:
        return self.entry2phantom[:3, 3]

    @property
    def entry_axis(self) -> np.ndarray:
        return self.entry2phantom[:3, 2]


@dataclass(frozen=True)
class InsertionTarget:
    """Where the needle tip must end (phantom frame)."""

    name: str
    point_mm: np.ndarray
    direction: np.ndarray
    """Unit vector the needle should point along at the end (the branch direction)."""


@dataclass
class InsertionSolution:
    """Optimiser knots (K,) each: depth_mm, theta1_rad, theta2_rad; one roll_rad."""

    depth_mm: np.ndarray
    roll_rad: float
    theta1_rad: np.ndarray
    theta2_rad: np.ndarray
    status: str
    iterations: int
    solve_time_s: float
    min_sdf_clearance_mm: float
    tip_error_mm: float
    stats: dict = field(default_factory=dict)

    def sample(self, step_mm: float) -> dict[str, np.ndarray]:
        """Resample the knots every ``step_mm`` of depth (linear in depth): columns (M,)."""
        d0, d1 = float(self.depth_mm[0]), float(self.depth_mm[-1])
        n = max(2, int(math.ceil((d1 - d0) / step_mm)) + 1)
        d = np.linspace(d0, d1, n)
        return {
            "depth_mm": d,
            "roll_rad": np.full(n, self.roll_rad),
            "theta1_rad": np.interp(d, self.depth_mm, self.theta1_rad),
            "theta2_rad": np.interp(d, self.depth_mm, self.theta2_rad),
        }


def _body_samples(robot: Robot, spacing_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Arclengths (N,) of the optimiser's body samples and their body radius (N,)."""
    n = max(2, int(math.ceil(robot.total_length_mm / spacing_mm)) + 1)
    s = np.linspace(0.0, robot.total_length_mm, n)
    r = np.where(s <= robot.body_length_mm + 1e-9, robot.radius_mm, robot.needle_diameter_mm / 2)
    return s, r


def body_in_phantom_fn(robot: Robot, arclengths_mm: np.ndarray) -> ca.Function:
    """CasADi Function (q (4,) = [depth_mm, roll_rad, theta1_rad, theta2_rad], entry2phantom (4, 4))
    -> (points_mm (3, N) in the phantom frame, axial_mm (1, N) along the entry axis)."""
    q = ca.SX.sym("q", 4)
    E = ca.SX.sym("entry2phantom", 4, 4)
    B = base2entry(q[0], q[1])
    pts, axial = [], []
    for s in arclengths_mm:
        p_base = frame_at_arclength(robot, float(s), q[2], q[3])[:, 3]
        p_entry = B @ p_base
        axial.append(p_entry[2])
        pts.append((E @ p_entry)[:3])
    return ca.Function("body_in_phantom", [q, E], [ca.horzcat(*pts), ca.horzcat(*axial)], ["q", "entry2phantom"], ["points_mm", "axial_mm"])


def tip_in_phantom_fn(robot: Robot) -> ca.Function:
    """CasADi Function (q (4,), entry2phantom (4, 4)) -> (tip_mm (3,), tip_dir (3,)) in the phantom frame."""
    q = ca.SX.sym("q", 4)
    E = ca.SX.sym("entry2phantom", 4, 4)
    T = base2phantom(E, q[0], q[1]) @ frame_at_arclength(robot, robot.total_length_mm, q[2], q[3])
    return ca.Function("tip_in_phantom", [q, E], [T[:3, 3], T[:3, 2]], ["q", "entry2phantom"], ["tip_mm", "tip_dir"])


class InsertionProblem:
    """The insertion NLP for one robot, built once and re-solved for many scenes and targets.

    Parameters of the built problem: entry2phantom, target point and direction, margin, start
    depth. The clearance model is part of the structure, so build one problem per phantom.
    """

    def __init__(self, robot: Robot, clearance_fn: ca.Function, settings: InsertionSettings = InsertionSettings()):
        self.robot = robot
        self.settings = settings
        self.kin = kinematics_for(robot)
        st = settings
        K = st.knots
        s_body, r_body = _body_samples(robot, st.body_spacing_mm)
        self.body_fn = body_in_phantom_fn(robot, s_body)
        self.tip_fn = tip_in_phantom_fn(robot)
        n_body = len(s_body)
        lim1, lim2 = robot.bend_limits_rad
        opti = ca.Opti()
        self.opti = opti
        self._s_body = s_body
        self.expand = expandable(clearance_fn)
        # Exact Hessian: a quasi-Newton (limited-memory) one was tried and fails on the phantoms
        # (declared infeasible), though the exact one costs most of an iteration with the MX
        # B-spline (measured 2.5 of 4.4 s).
        self._hessian = {}
        # -- parameters (set per solve) --
        # The depth schedule is fixed before this solve (from the final-pose problem): knots are
        # evenly spaced from the start (robot outside) to the final depth. With depth known, which
        # body samples are inside the anatomy (ahead of the entry plane) is known too, and goes in
        # as a 0/1 mask: no smooth blend across the entry plane, a much better conditioned NLP.
        self.p_E = opti.parameter(4, 4)  # entry2phantom
        self.p_target = opti.parameter(3)  # needle tip goal, phantom frame, mm
        self.p_dir = opti.parameter(3)  # desired needle direction at the goal
        self.p_margin = opti.parameter()  # clearance bound, mm
        self.p_depth = opti.parameter(1, K)  # base depth of each knot, mm
        self.p_inside = opti.parameter(1, n_body * K)  # 1 where a body sample is ahead of the entry plane
        # -- decision variables --
        self.v_roll = opti.variable()  # tube roll for the whole insertion, rad
        self.v_theta = opti.variable(2, K)  # bends at each knot, rad
        Q = ca.vertcat(self.p_depth, ca.repmat(self.v_roll, 1, K), self.v_theta)  # (4, K)
        pts, _ = self.body_fn.map(K)(Q, ca.repmat(self.p_E, 1, K))  # (3, N*K)
        radius = ca.DM(np.tile(r_body, K)).T
        clearance = clearance_fn(pts) - radius  # (1, N*K), body surface to wall, mm
        self.clearance = clearance
        dd = self.p_depth[1:] - self.p_depth[:-1]  # depth step between knots (1, K-1), mm
        dth = self.v_theta[:, 1:] - self.v_theta[:, :-1]
        d2th = self.v_theta[:, 2:] - 2 * self.v_theta[:, 1:-1] + self.v_theta[:, :-2]
        tip, tip_dir = self.tip_fn(Q[:, -1], self.p_E)
        hinge = self.p_inside * ca.fmax(0, st.comfort_mm - clearance)
        scale = 1.0 / K
        J = (
            st.w_clearance * scale * ca.sumsqr(hinge)
            + st.w_smooth1 * ca.sumsqr(dth)
            + st.w_smooth2 * ca.sumsqr(d2th)
            + st.w_effort * scale * ca.sumsqr(self.v_theta)
            + st.w_direction * (1 - ca.dot(tip_dir, self.p_dir))
        )
        opti.minimize(J)
        opti.subject_to(opti.bounded(-lim1, self.v_theta[0, :], lim1))  # section-1 bend limit
        opti.subject_to(opti.bounded(-lim2, self.v_theta[1, :], lim2))  # section-2 bend limit
        rate = math.radians(st.max_bend_change_deg_per_mm)
        step = ca.repmat(rate * dd, 2, 1)
        opti.subject_to(opti.bounded(-step, dth, step))  # bend change per mm pushed
        # Every body sample inside clears the wall. Samples outside get a constant slack of 10 mm, so
        # their rows are strictly inactive (a 0 >= 0 row would be degenerate and stall IPOPT).
        opti.subject_to(self.p_inside * (clearance - self.p_margin) + (1 - self.p_inside) * 10.0 >= 0)
        opti.subject_to(ca.sumsqr(tip - self.p_target) <= st.tip_tolerance_mm**2)  # reach the target
        opti.subject_to(self.v_theta[:, 0] == 0)  # start straight, outside the anatomy
        if st.fixed_roll_rad is not None:
            opti.subject_to(self.v_roll == st.fixed_roll_rad)
        self._fn = bake(
            opti, "insertion",
            [self.p_E, self.p_target, self.p_dir, self.p_margin, self.p_depth, self.p_inside, self.v_roll, self.v_theta],
            [self.v_roll, self.v_theta, self.clearance],
            {"max_iter": st.max_iter, "tol": 1e-6, "acceptable_tol": 1e-4, **self._hessian},
            self.expand,
        )
        self._final_problem = _FinalPoseProblem(robot, clearance_fn, self.body_fn, self.tip_fn, s_body, r_body, settings)

    def _admissible(self, th: np.ndarray, depth: np.ndarray, clearance: np.ndarray, tip: np.ndarray,
                    target: InsertionTarget, margin: float) -> bool:
        """Whether bends (2, K) at ``depth`` (K,) satisfy every constraint of the problem."""
        st = self.settings
        lim = np.asarray(self.robot.bend_limits_rad)[:, None]
        rate = math.radians(st.max_bend_change_deg_per_mm) * np.diff(depth)
        return bool(
            np.all(np.abs(th) <= lim + 1e-9)
            and np.all(np.abs(np.diff(th, axis=1)) <= rate + 1e-7)
            and np.all(np.abs(th[:, 0]) <= 1e-7)
            and np.all(clearance >= margin - 1e-6)
            and np.linalg.norm(tip - target.point_mm) <= st.tip_tolerance_mm + 1e-6
        )

    def _inside_mask(self, depth_mm: np.ndarray) -> np.ndarray:
        """(1, N*K) 1.0 where a body sample lies ahead of the entry plane at that knot's depth.

        The axial position of a sample is at most depth + arclength (bending only shortens it), so
        a sample counts as inside as soon as it could be; a bent sample just behind the plane is
        then constrained a little early, which is safe.
        """
        ahead = depth_mm[:, None] + self._s_body[None, :] > 0.0
        return ahead.astype(float).reshape(1, -1)

    def solve(self, scene: Scene, target: InsertionTarget, margin_mm: float | None = None) -> InsertionSolution:
        """Solve for ``target`` in ``scene``. Raises InfeasibleError when no admissible motion exists."""
        st = self.settings
        margin = st.margin_mm if margin_mm is None else margin_mm
        robot = self.robot
        d0 = -robot.total_length_mm - st.start_clearance_mm
        dmax = min(scene.tube_free_depth_mm, 1e4)
        t0 = time.perf_counter()
        final = self._final_problem.solve(scene, target, margin, d0, dmax)
        K = st.knots
        depth = d0 + (final["depth_mm"] - d0) * knot_fractions(K)
        inside = self._inside_mask(depth)
        # Warm start: straight until the needle nears the target, then blend into the final bends.
        ramp_len = robot.total_length_mm
        ramp = np.clip((depth - (final["depth_mm"] - ramp_len)) / ramp_len, 0.0, 1.0)
        ramp = ramp * ramp * (3 - 2 * ramp)  # smoothstep
        theta0 = np.vstack([final["theta1_rad"] * ramp, final["theta2_rad"] * ramp])
        out = self._fn(scene.entry2phantom, target.point_mm, target.direction, margin, depth, inside,
                       final["roll_rad"], theta0)
        stats = self._fn.stats()
        status = stats.get("return_status", "unknown")
        elapsed = time.perf_counter() - t0
        roll = float(out[0])
        th = np.asarray(out[1]).reshape(2, K)
        clearance = np.asarray(out[2]).ravel()[inside.ravel() > 0]
        q_end = np.array([depth[-1], roll, th[0, -1], th[1, -1]])
        tip, _ = self.tip_fn(q_end, scene.entry2phantom)
        converged = stats.get("success", False) or status == "Solved_To_Acceptable_Level"
        if not converged and not self._admissible(th, depth, clearance, np.asarray(tip).ravel(), target, margin):
            raise InfeasibleError(
                f"solver failed ({status}) for target {target.name}; try a smaller --margin-mm or another target",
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
            iterations=int(stats.get("iter_count", -1)),
            solve_time_s=elapsed,
            min_sdf_clearance_mm=float(clearance.min()),
            tip_error_mm=float(np.linalg.norm(np.asarray(tip).ravel() - target.point_mm)),
            stats={"final_pose_iterations": final["iterations"]},
        )


class _FinalPoseProblem:
    """The small NLP for the last knot alone: can the tip reach the target, clear of the wall?

    Solved first (multi-start over roll) to tell "unreachable within the bend limits" from other
    failures, and to warm-start the full problem.
    """

    def __init__(self, robot, clearance_fn, body_fn, tip_fn, s_body, r_body, st: InsertionSettings):
        self.robot = robot
        self.tip_fn = tip_fn
        opti = ca.Opti()
        self.opti = opti
        self.p_E = opti.parameter(4, 4)
        self.p_target = opti.parameter(3)
        self.p_dir = opti.parameter(3)
        self.p_margin = opti.parameter()
        self.p_d0 = opti.parameter()
        self.p_dmax = opti.parameter()
        self.p_limit = opti.parameter(2)  # bend limits, rad (relaxed to diagnose how much is needed)
        self.p_use_walls = opti.parameter()  # 1: clearance constraints on, 0: off
        self.q = opti.variable(4)
        pts, axial = body_fn(self.q, self.p_E)
        w_in = 1.0 / (1.0 + ca.exp(-(axial - 0.5) / 0.25))
        clearance = w_in * (clearance_fn(pts) - ca.DM(r_body).T) + (1 - w_in) * 50.0
        self.clearance = clearance
        tip, tip_dir = tip_fn(self.q, self.p_E)
        opti.minimize(100 * ca.sumsqr(tip - self.p_target) + st.w_direction * (1 - ca.dot(tip_dir, self.p_dir))
                      + 0.01 * ca.sumsqr(self.q[2:]) + 0.1 * ca.sumsqr(ca.fmax(0, st.comfort_mm - clearance)))
        opti.subject_to(opti.bounded(-self.p_limit, self.q[2:], self.p_limit))
        opti.subject_to(self.p_use_walls * (clearance - self.p_margin) >= 0)
        opti.subject_to(self.q[0] >= self.p_d0 + 1.0)
        opti.subject_to(self.q[0] <= self.p_dmax)
        if st.fixed_roll_rad is not None:
            opti.subject_to(self.q[1] == st.fixed_roll_rad)
        self.tol = st.tip_tolerance_mm
        self._fn = bake(
            opti, "final_pose",
            [self.p_E, self.p_target, self.p_dir, self.p_margin, self.p_d0, self.p_dmax, self.p_limit,
             self.p_use_walls, self.q],
            [self.q, ca.mmin(self.clearance)],
            {"max_iter": 300, "tol": 1e-8},
            expandable(clearance_fn),
        )

    def _best(self, scene, target, margin, d0, dmax, limits, walls: bool):
        # Initial depth: the target's distance along the entry axis minus the robot length.
        axial = float((target.point_mm - scene.entry_origin) @ scene.entry_axis)
        d_init = float(np.clip(axial - self.robot.total_length_mm * 0.9, d0 + 1.0, dmax))
        local = np.linalg.inv(scene.entry2phantom) @ np.append(target.point_mm, 1.0)
        roll_guess = math.atan2(-local[0], local[1])  # roll that puts +y (section 1 "up") towards it
        best = None
        iters = 0
        # Starts: four rolls with nearly straight bends, then the same rolls with both sections
        # bent hard (a pose at the bend limits is a different basin: found by RRT-Connect on a
        # phantom where the gentle starts all ended against the wall), and deeper.
        big = 0.8 * float(np.min(limits))
        starts = [(0.0, 0.05, 0.0), (math.pi / 2, 0.05, 0.0), (-math.pi / 2, 0.05, 0.0), (math.pi, 0.05, 0.0),
                  (0.0, big, 10.0), (math.pi / 2, big, 10.0), (-math.pi / 2, big, 10.0), (math.pi, big, 10.0)]
        for droll, bend, deeper in starts:
            q0 = [min(d_init + deeper, dmax), roll_guess + droll, bend, bend]
            out = self._fn(scene.entry2phantom, target.point_mm, target.direction, margin, d0, dmax,
                           limits, 1.0 if walls else 0.0, q0)
            iters += int(self._fn.stats().get("iter_count", 0))
            q = np.asarray(out[0]).ravel()
            tip, _ = self.tip_fn(q, scene.entry2phantom)
            err = float(np.linalg.norm(np.asarray(tip).ravel() - target.point_mm))
            cl = float(out[1])
            ok_walls = (not walls) or cl >= margin - 1e-3
            key = (not ok_walls, err)
            if best is None or key < best[0]:
                best = (key, q, err, cl)
            if ok_walls and err <= self.tol:
                break
        return best[1], best[2], best[3], iters

    def solve(self, scene, target, margin, d0, dmax) -> dict:
        robot = self.robot
        limits = np.array(robot.bend_limits_rad)
        q, err, cl, iters = self._best(scene, target, margin, d0, dmax, limits, walls=True)
        if err > self.tol or cl < margin - 1e-3:
            self._diagnose(scene, target, margin, d0, dmax, limits, err)
        return {"depth_mm": q[0], "roll_rad": q[1], "theta1_rad": q[2], "theta2_rad": q[3], "iterations": iters}

    def _diagnose(self, scene, target, margin, d0, dmax, limits, err):
        """Raise the InfeasibleError that says why the final pose cannot be reached."""
        # 1. Ignoring the walls, is the target within the bend limits at all?
        q_free, err_free, _, _ = self._best(scene, target, margin, d0, dmax, limits, walls=False)
        if err_free > self.tol:
            # How much bend would it need? Relax the limits to the joints' geometric range.
            wide = np.full(2, math.radians(89.0))
            q_wide, err_wide, _, _ = self._best(scene, target, margin, d0, dmax, wide, walls=False)
            need = math.degrees(max(abs(q_wide[2]), abs(q_wide[3])))
            if math.isfinite(dmax) and dmax < 1e3 and q_free[0] >= dmax - 0.5:
                # The base is pushed as deep as the straight tube allows: the tube is what stops us.
                how = (f"from there it needs {need:.0f}° of bend (limit ±{math.degrees(limits.max()):.0f}°)"
                       if err_wide <= self.tol else f"from there the needle stays {err_free:.1f} mm short")
                raise InfeasibleError(
                    f"target {target.name} is unreachable: the rigid tube meets the wall at depth {dmax:.1f} mm "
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
                f"target {target.name} is out of the robot's reach even with {math.degrees(wide[0]):.0f}° bends "
                f"(closest tip approach {err_wide:.1f} mm)",
                reason="out_of_reach", distance_mm=err_wide,
            )
        # 2. Reachable without walls but not with them: the lumen is too tight somewhere.
        check_route_width(scene, self.robot, margin)
        # The needle can turn at most acos(cos(l1) cos(l2)) away from the tube's axis (both
        # sections at their limits in perpendicular planes); a branch that turns more is entered
        # only with the body pressed against the carina.
        l1, l2 = limits
        reach = math.degrees(math.acos(math.cos(l1) * math.cos(l2)))
        turn = math.degrees(math.acos(float(np.clip(target.direction @ scene.entry_axis, -1.0, 1.0))))
        raise InfeasibleError(
            f"target {target.name}: every final pose that reaches it comes closer than {margin:.2f} mm to the wall; "
            f"the airway there turns {turn:.0f}° from the tube's axis and the two sections turn the needle at most "
            f"{reach:.0f}°; try a point nearer the branch's start, a smaller --margin-mm, or larger bend limits",
            reason="no_clear_pose", turn_deg=turn, max_turn_deg=reach,
        )


def knot_fractions(K: int, late_weight: float = 0.6) -> np.ndarray:
    """(K,) increasing fractions 0..1 of the push at which the optimiser's knots sit: about four
    times denser at the end, where the robot bends into the branch, than at the start, where it
    slides straight down the trachea."""
    u = np.linspace(0.0, 1.0, K)
    return (1 - late_weight) * u + late_weight * (1 - (1 - u) ** 2)


ENTRY_SKIP_MM = 5.0
"""Route points this close to the entry lie on the cap's rim, not in the lumen: not checked for width."""


def check_route_width(scene: Scene, robot: Robot, margin_mm: float) -> None:
    """Refuse when the centreline to the target is narrower than the robot anywhere past the
    entry cap's rim (InfeasibleError 'lumen_narrow' naming the first narrow point)."""
    pts, rad = scene.route_points_mm, scene.route_radius_mm
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    bad = np.nonzero((s > ENTRY_SKIP_MM) & (rad < robot.radius_mm + margin_mm))[0]
    if len(bad):
        p, r = pts[bad[0]], float(rad[bad[0]])
        raise InfeasibleError(
            f"the lumen is narrower than the robot at [{p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}] mm "
            f"(radius {r:.2f} mm < robot radius {robot.radius_mm:.2f} mm + margin {margin_mm:.2f} mm)",
            reason="lumen_narrow", point_mm=p.tolist(), radius_mm=r,
        )
