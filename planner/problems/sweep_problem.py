"""Solving the sweep problem: reachability, references, the NLPs, whole ticks and the deposit.

:class:`SweepProblem` holds one robot's jet, tick maps and limits. For a :class:`~planner.problems.sweep.SweepSettings`
it checks the target lies inside the reachable footprint, builds the mode's reference
(:mod:`planner.problems.sweep_paths`), solves the mode's NLP (:mod:`planner.problems.sweep_nlp`,
built on first use and cached), rounds the knots to whole ticks and measures what the servos will
actually do: footprints, limit violations, the deposit and its metrics
(:class:`~planner.problems.sweep_result.SweepResult`). ``tick_footprint_mm`` reports how far one tick
moves the footprint: the physical resolution of the rig.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import casadi as ca
import numpy as np

from planner.core.errors import ConfigError, InfeasibleError
from planner.model.actuation import TickMap, default_tick_maps
from planner.model.deposition import Grid, deposit_map, deposition_metrics
from planner.model.jet import Jet, jet_for, tick_footprint_mm
from planner.model.robot import Robot
from planner.model.tendon_coupling import held_bends, section_ticks, wheel_bends
from planner.problems import solver as solvers
from planner.problems.sweep import Ellipse, Limits, SweepSettings, limit_violations
from planner.problems.sweep_lead_in import LeadIn, join_lead_in, plan_lead_in
from planner.problems.sweep_nlp import fill_nlp, tightened_bounds, tracking_nlp
from planner.problems.sweep_paths import (
    Reference,
    knot_count,
    moves_reference,
    nearest_boundary_phi,
    raster_path,
    speed_for_duration,
    spiral_path,
    trace_path,
    vogel_disc,
)
from planner.problems.sweep_result import SweepResult


class SweepProblem:
    """Sweeps on a target plane (the bench plane, or a wall patch's tangent plane) for one robot
    and one pair of tick maps. Solvers are built on first use per (mode, knot count, target
    samples) and reused; pass ``warm_start=`` a previous result of the same shape to start from it."""

    def __init__(self, robot: Robot, tick_maps: tuple[TickMap, TickMap] | None = None,
                 max_bend_rate_rad_s: float | None = None):
        """``tick_maps``: the calibration to round to (default: nominal); ``max_bend_rate_rad_s``:
        a rig's own cap on the bend rate, applied on top of the MX-28's (rad/s)."""
        self.robot = robot
        self.jet: Jet = jet_for(robot)
        self.tick_maps = tuple(tick_maps) if tick_maps is not None else default_tick_maps(robot)
        self.limits = Limits.for_robot(robot, self.tick_maps)
        if max_bend_rate_rad_s is not None:
            if not max_bend_rate_rad_s > 0:
                raise ConfigError(f"max_bend_rate_rad_s must be > 0, got {max_bend_rate_rad_s!r}")
            self.limits = replace(self.limits, rate_rad_s=min(self.limits.rate_rad_s, float(max_bend_rate_rad_s)))
        self._solvers: dict[tuple, ca.Function] = {}

    def _tracking_solver(self, K: int) -> ca.Function:
        key = ("track", K)
        if key not in self._solvers:
            self._solvers[key] = tracking_nlp(self.jet.footprint_fn, K)
        return self._solvers[key]

    def _fill_solver(self, K: int, C: int) -> ca.Function:
        key = ("fill", K, C)
        if key not in self._solvers:
            self._solvers[key] = fill_nlp(self.jet.footprint_fn, K, C)
        return self._solvers[key]

    # -- the target plane ----------------------------------------------------------------------
    def plane(self, settings: SweepSettings) -> np.ndarray:
        """plane2base (4, 4) of the target plane: ``settings.plane2base`` or the bench plane."""
        if settings.plane2base is not None:
            return np.asarray(settings.plane2base, float).reshape(4, 4)
        return self.jet.plane(settings.standoff_mm)

    def inverse(self, settings: SweepSettings, uv_mm) -> tuple[np.ndarray, np.ndarray]:
        """Bends (N, 2) for footprints ``uv_mm (N, 2)`` on the target plane, and residuals (N,) mm."""
        if settings.plane2base is None:
            return self.jet.bend_for_footprint(uv_mm, settings.standoff_mm)
        return self.jet.bend_for_footprint(uv_mm, self.plane(settings), theta0_rad=settings.start_theta_rad)

    def start_footprint_mm(self, settings: SweepSettings) -> np.ndarray:
        """(2,) footprint of the start bends on the target plane, mm."""
        uv, _, _ = self.jet.footprint(np.asarray(settings.start_theta_rad, float)[None, :], self.plane(settings))
        return uv[0]

    def _footprint_gain(self, settings: SweepSettings) -> float:
        """How far the footprint moves per radian of bend at the start pose (largest column norm
        of the footprint Jacobian), mm/rad: scales the smoothing weights."""
        J = self.jet.jacobian(np.asarray(settings.start_theta_rad, float)[None, :], self.plane(settings))[0]
        return max(np.linalg.norm(J, axis=0))

    # -- reachability --------------------------------------------------------------------------
    def _reachable_bend(self) -> np.ndarray:
        """(2,) largest bends a rounded knot may have: the bend limits less half a tick, rad."""
        return np.asarray(self.limits.bend_rad) - 0.5 * np.asarray(self.limits.bend_per_tick_rad)

    def ellipse_fits(self, ellipse: Ellipse, settings: SweepSettings, n: int = 180) -> bool:
        """Whether the whole ellipse lies inside the reachable footprint (bend limits less half a
        tick). Its boundary is enough: the map from the bend box is one-to-one and the box convex."""
        bend = self._reachable_bend()
        phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
        pts = ellipse.boundary(phi)
        th, res = self.inverse(settings, pts)
        return bool(np.all(res < 1e-6) and np.all(np.abs(th) <= bend))

    def largest_reachable_scale(self, ellipse: Ellipse, settings: SweepSettings) -> float:
        """The largest factor s for which ``ellipse.scaled(s)`` lies inside the reachable footprint,
        by bisection to 1e-5; 0 if even its centre is out of reach."""

        def fits(s):
            return self.ellipse_fits(ellipse.scaled(max(s, 1e-9)), settings)

        if not fits(0.0):
            return 0.0
        lo, hi = 0.0, 1.0
        while fits(hi):
            lo, hi = hi, hi * 2
            if hi > 1e4:
                return lo
        while hi - lo > 1e-5 * hi:
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if fits(mid) else (lo, mid)
        return lo

    def check_target(self, settings: SweepSettings) -> None:
        """InfeasibleError(reason='unreachable') naming the largest reachable size if the ellipse (or
        a listed point) lies beyond the bend limits at this standoff."""
        if settings.mode == "points":
            self._check_points(settings)
            return
        e = settings.ellipse
        if self.ellipse_fits(e, settings):
            return
        s = self.largest_reachable_scale(e, settings)
        if s < 1.0:
            raise InfeasibleError(
                f"ellipse {e.a_mm:g} x {e.b_mm:g} mm (semi-axes) at centre ({e.centre_u_mm:g}, {e.centre_v_mm:g}) mm "
                f"is larger than the reachable footprint at standoff {settings.standoff_mm:g} mm; the largest "
                f"reachable with this centre, shape and rotation is {e.a_mm * s:.1f} x {e.b_mm * s:.1f} mm",
                reason="unreachable", largest_a_mm=round(e.a_mm * s, 2), largest_b_mm=round(e.b_mm * s, 2),
            )

    def _check_points(self, settings: SweepSettings) -> None:
        """InfeasibleError(reason='unreachable') naming the first listed point beyond the bend limits."""
        pts = np.asarray(settings.points_mm, float)
        bend = self._reachable_bend()
        th, res = self.inverse(settings, pts)
        bad = (res > 1e-6) | np.any(np.abs(th) > bend, axis=1)
        if bad.any():
            u, v = pts[int(np.argmax(bad))]
            axes, _, _ = self.jet.footprint([[0.0, bend[1]], [bend[0], 0.0]], self.plane(settings))
            raise InfeasibleError(
                f"target point ({u:.1f}, {v:.1f}) mm is beyond the reachable footprint at standoff "
                f"{settings.standoff_mm:g} mm (the bend limits reach {axes[0, 0]:.1f} mm in u and "
                f"{axes[1, 1]:.1f} mm in v on the axes); move it inwards or reduce --standoff-mm",
                reason="unreachable",
            )

    # -- references and fill's timing -------------------------------------------------------------
    def reference(self, settings: SweepSettings, path: str | None = None) -> Reference:
        """The timed footprint reference of a trace or points sweep, or of a baseline
        (``path='raster'|'spiral'``, which take fill's duration and spread the path over it)."""
        start = self.start_footprint_mm(settings)
        acc = settings.ramp_accel_mm_s2
        if path in ("raster", "spiral"):
            spacing = self.fill_spacing_mm(settings)
            poly = raster_path(settings.ellipse, spacing, start) if path == "raster" else spiral_path(settings.ellipse, spacing, start)
            # Same duration as fill: the cruise speed that makes the rest-to-rest move last as long.
            speed = speed_for_duration(poly, self.fill_duration_s(settings), acc)
            return moves_reference([(poly, 0.0)], speed, acc, settings.knot_dt_s)
        if settings.mode == "trace":
            poly = trace_path(settings.ellipse, settings.loops, start)
            return moves_reference([(poly, 0.0)], settings.speed_mm_s, acc, settings.knot_dt_s)
        if settings.mode == "points":
            legs, here = [], start
            for p in np.asarray(settings.points_mm, float):
                legs.append((np.vstack([here, p]), settings.dwell_s))
                here = p
            return moves_reference(legs, settings.speed_mm_s, acc, settings.knot_dt_s)
        raise ConfigError("fill has no reference path; use solve()")

    def fill_spacing_mm(self, settings: SweepSettings) -> float:
        """Pass spacing that defines fill's duration: the spot's 2-sigma width at the standoff."""
        return 2 * settings.deposition.sigma_mm(settings.standoff_mm)

    def fill_duration_s(self, settings: SweepSettings) -> float:
        """fill lasts ``loops`` passes, each the time a raster of pass spacing 2 sigma would take
        over the ellipse's area at ``speed_mm_s``."""
        return settings.loops * settings.ellipse.area_mm2 / (settings.speed_mm_s * self.fill_spacing_mm(settings))

    def fill_dt_max_s(self, settings: SweepSettings) -> float:
        """Knot spacing for fill: the footprint moves at most sigma / 2 between knots."""
        return 0.5 * settings.deposition.sigma_mm(settings.standoff_mm) / settings.speed_mm_s

    # -- solving ---------------------------------------------------------------------------------
    def track(self, settings: SweepSettings, ref: Reference, warm_start: SweepResult | None = None) -> SweepResult:
        """Follow ``ref`` as closely as the limits and whole ticks allow."""
        K = len(ref.t_s)
        th0, res = self.inverse(settings, ref.uv_mm)
        if np.any(res > 1e-6) or np.any(np.abs(th0) > np.asarray(self.limits.bend_rad)):
            raise InfeasibleError("the reference path leaves the reachable footprint; move the target inwards",
                                  reason="unreachable")
        th0[0] = settings.start_theta_rad
        warm = None if warm_start is None else warm_start.jet_on_continuous_rad
        if warm is not None and warm.shape == th0.shape:
            th0 = warm
        bend, rate, acc = tightened_bounds(self.limits, ref.dt_s)
        g = self._footprint_gain(settings)
        solver = self._tracking_solver(K)
        t0 = time.perf_counter()
        X = solver(ref.uv_mm.T, 0.1 * g * g, self.plane(settings), np.asarray(settings.start_theta_rad, float),
                   bend, rate, acc, th0.T)
        t_solve = time.perf_counter() - t0
        return self._finish(settings, ref.t_s, np.asarray(X).T, ref.uv_mm, solver.stats(), t_solve)

    def _fill_cells(self, settings: SweepSettings) -> np.ndarray:
        """(C, 2) target samples of fill spread evenly over the ellipse, mm: ``fill_cells`` or
        about one per (0.6 sigma)^2, in steps of 50 between 100 and 800."""
        sig = settings.deposition.sigma_mm(settings.standoff_mm)
        C = settings.fill_cells or int(min(800, max(100, 50 * math.ceil(settings.ellipse.area_mm2 / (0.6 * sig) ** 2 / 50))))
        return settings.ellipse.from_unit(vogel_disc(C))

    def solve_fill(self, settings: SweepSettings, warm_start: SweepResult | None = None) -> SweepResult:
        """Optimise the path on the deposit: minimise CV^2 inside + w * overspray share."""
        T = self.fill_duration_s(settings)
        K = knot_count(T, self.fill_dt_max_s(settings))
        t = np.linspace(0.0, T, K)
        dt = float(t[1] - t[0])
        sig = settings.deposition.sigma_mm(settings.standoff_mm)
        cells = self._fill_cells(settings)
        C = len(cells)
        wts = np.full(K, 1.0 / (K - 1))  # trapezoid mass shares of the knots
        wts[[0, -1]] *= 0.5
        warm = None if warm_start is None else warm_start.jet_on_continuous_rad
        if warm is not None and warm.shape == (K, 2):
            th0 = warm
        else:
            # Start from the plain spiral of the same duration, tracked within the limits.
            th0 = self.track(settings, self.reference(settings, "spiral")).theta_continuous_rad
            if th0.shape != (K, 2):
                th0 = np.column_stack([np.interp(t, np.linspace(0, T, len(th0)), th0[:, i]) for i in range(2)])
        bend, rate, acc = tightened_bounds(self.limits, dt)
        solver = self._fill_solver(K, C)
        g = self._footprint_gain(settings)
        t0 = time.perf_counter()
        X = solver(cells.T, wts[None, :], settings.ellipse.area_mm2 / C, math.tan(settings.deposition.cone_half_angle_rad) / 2,
                   settings.overspray_weight, 1e-3 * g * g / (sig * sig), settings.speed_mm_s * dt,
                   self.plane(settings), np.asarray(settings.start_theta_rad, float), bend, rate, acc, th0.T)
        t_solve = time.perf_counter() - t0
        return self._finish(settings, t, np.asarray(X).T, None, solver.stats(), t_solve)

    def solve(self, settings: SweepSettings, warm_start: SweepResult | None = None) -> SweepResult:
        """Check the target is reachable, plan the jet-off lead-in, solve the mode's jet-on part
        from its end, round to ticks, measure (the jet-on knots) and join the two."""
        self.check_target(settings)
        lead, main_settings = self.lead_in(settings)
        main = self.solve_main(main_settings, warm_start)
        return self.join(settings, lead, main)

    def solve_main(self, settings: SweepSettings, warm_start: SweepResult | None = None) -> SweepResult:
        """The jet-on part alone, from ``settings.start_theta_rad`` at rest (no lead-in)."""
        if settings.mode == "fill":
            return self.solve_fill(settings, warm_start)
        return self.track(settings, self.reference(settings), warm_start)

    def lead_in_target_mm(self, settings: SweepSettings) -> np.ndarray | None:
        """(2,) where the jet goes on, mm on the target plane, or None (it is on from the start):
        trace: the boundary point nearest the start footprint; points: the first point; fill: the
        ellipse's centre when the start footprint lies outside the ellipse."""
        start = self.start_footprint_mm(settings)
        if settings.mode == "trace":
            return settings.ellipse.boundary([nearest_boundary_phi(settings.ellipse, start)])[0]
        if settings.mode == "points":
            return np.asarray(settings.points_mm[0], float)
        return None if settings.ellipse.contains(start[None, :])[0] else settings.ellipse.centre_mm

    def lead_in(self, settings: SweepSettings, dt_s: float | None = None) -> tuple[LeadIn | None, SweepSettings]:
        """The time-optimal jet-off lead-in of ``settings`` (on knots ``dt_s`` apart, default the
        mode's largest knot spacing) and the settings of the jet-on part that starts at its end."""
        target = self.lead_in_target_mm(settings)
        if target is None:
            return None, settings
        th, _ = self.inverse(settings, target[None, :])
        dt = dt_s or (self.fill_dt_max_s(settings) if settings.mode == "fill" else settings.knot_dt_s)
        lead = plan_lead_in(settings.start_theta_rad, th[0], self._lead_in_limits(settings), self.tick_maps, dt,
                            self.robot)
        if lead is None:
            return None, settings
        return lead, replace(settings, start_theta_rad=lead.end_theta_rad)

    def _lead_in_limits(self, settings: SweepSettings) -> Limits:
        return replace(self.limits, rate_rad_s=min(self.limits.rate_rad_s, settings.lead_in_rate_rad_s))

    def join(self, settings: SweepSettings, lead: LeadIn | None, main: SweepResult) -> SweepResult:
        """``lead`` then ``main`` as one result (:func:`planner.problems.sweep_lead_in.join_lead_in`);
        the lead-in is re-sampled at the jet-on part's knot spacing first (same end pose)."""
        if lead is not None and len(main.t_s) > 1:
            dt = float(main.t_s[1] - main.t_s[0])
            target = self.inverse(settings, self.lead_in_target_mm(settings)[None, :])[0][0]
            lead = plan_lead_in(settings.start_theta_rad, target, self._lead_in_limits(settings), self.tick_maps, dt,
                                self.robot)
        return join_lead_in(settings, lead, main, self.limits, lambda th: self.jet.footprint(th, self.plane(settings))[0])

    # -- rounding and metrics ------------------------------------------------------------------
    def quantise(self, theta_rad) -> tuple[np.ndarray, np.ndarray]:
        """``(ticks (K, 2) int64, theta_held_rad (K, 2))`` for continuous bends (K, 2)."""
        th = np.asarray(theta_rad, float)
        ticks = section_ticks(self.robot, self.tick_maps, th)
        return ticks, held_bends(self.robot, self.tick_maps, ticks)

    def tick_limit_error_mm(self, settings: SweepSettings, ref_uv_mm) -> np.ndarray:
        """(K,) the smallest footprint error any whole-tick pose can have for each reference point:
        the exact inverse bends rounded down or up in each section, best of the four."""
        th, _ = self.inverse(settings, ref_uv_mm)
        phi = wheel_bends(self.robot, th)  # what each servo's ticks round
        best = np.full(len(th), np.inf)
        for c1 in (np.floor, np.ceil):
            for c2 in (np.floor, np.ceil):
                ticks = []
                for i, c in enumerate((c1, c2)):
                    m = self.tick_maps[i]
                    ticks.append(m.zero_ticks + c(m.direction * phi[:, i] * m.ticks_per_rad) * m.direction)
                held = held_bends(self.robot, self.tick_maps, np.column_stack(ticks))
                uv, _, _ = self.jet.footprint(held, self.plane(settings))
                best = np.minimum(best, np.linalg.norm(uv - ref_uv_mm, axis=1))
        return best

    def deposit(self, settings: SweepSettings, t_s, theta_rad):
        """Deposition map of the executed motion: the held bends ``theta_rad (K, 2)`` at ``t_s``,
        moving linearly between knots (sub-sampled so the footprint steps <= sigma / 4).
        Returns ``(grid, density_g_m2 (nv, nu), DepositionMetrics)``."""
        model = settings.deposition
        sig = model.sigma_mm(settings.standoff_mm)
        th = np.asarray(theta_rad, float)
        uv_k, _, _ = self.jet.footprint(th, self.plane(settings))
        step = np.linalg.norm(np.diff(uv_k, axis=0), axis=1).max() if len(th) > 1 else 0.0
        sub = int(min(50, max(1, math.ceil(step / (0.25 * sig)))))
        t = np.asarray(t_s, float)
        ts = np.linspace(t[0], t[-1], (len(t) - 1) * sub + 1) if len(t) > 1 else t
        ths = np.column_stack([np.interp(ts, t, th[:, i]) for i in range(2)])
        uv, d, s = self.jet.footprint(ths, self.plane(settings))
        dts = np.full(len(ts), (ts[1] - ts[0]) if len(ts) > 1 else 1.0)
        if len(ts) > 1:
            dts[[0, -1]] *= 0.5
        e = settings.ellipse
        box = e.from_unit(np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]))
        pts = np.vstack([box, uv])
        margin = 4 * sig / max(d[:, 2].min(), 0.5)
        grid = Grid.around(pts.min(0) - margin, pts.max(0) + margin, settings.grid_cell_mm)
        rho = deposit_map(grid, uv, d, s, dts, model)
        U, V = grid.mesh()
        inside = e.contains(np.stack([U, V], axis=-1))
        emitted = model.mass_rate_g_s * float(t[-1] - t[0]) if len(t) > 1 else model.mass_rate_g_s
        return grid, rho, deposition_metrics(rho, inside, grid.cell_area_mm2, emitted)

    def _finish(self, settings, t_s, theta_cont, ref_uv, stats, t_solve) -> SweepResult:
        """Round the solver's bends ``theta_cont (K, 2)`` to ticks and measure them; InfeasibleError
        when the solver failed outright."""
        end = solvers.outcome(stats, solvers.TRACKING if ref_uv is not None else solvers.FILL)
        solver = {"status": end.status, "success": end.success, "iterations": end.iterations, "time_s": float(t_solve)}
        ticks, held = self.quantise(theta_cont)
        uv, _, _ = self.jet.footprint(held, self.plane(settings))
        viol = limit_violations(t_s, held, self.limits, settings.start_theta_rad)
        grid, rho, dep = self.deposit(settings, t_s, held)
        metrics = self._metrics(settings, t_s, held, uv, ref_uv, dep)
        if not end.converged and end.verdict != solvers.ITERATION_LIMIT:
            raise InfeasibleError(f"the sweep solver failed ({solver['status']}); try a lower --speed-mm-s or a smaller ellipse",
                                  reason="solver")
        return SweepResult(settings, np.asarray(t_s, float), held, ticks, uv, ref_uv, np.asarray(theta_cont),
                           grid, rho, metrics, solver, viol, self.limits)

    def _metrics(self, settings, t_s, held, uv, ref_uv, dep) -> dict:
        """The sweep's plan metrics of the held bends (K, 2), their footprints (K, 2) mm, the
        reference (K, 2) mm or None (fill) and the deposit's DepositionMetrics."""
        dt = float(t_s[1] - t_s[0])
        rate = np.abs(np.diff(held, axis=0)).max() / dt if len(held) > 1 else 0.0
        metrics = {
            "tracking_rms_mm": None, "tracking_max_mm": None, "tracking_limit_rms_mm": None,
            "coverage": dep.coverage, "uniformity_cv": dep.uniformity_cv, "overspray": dep.overspray,
            "duration_s": float(t_s[-1] - t_s[0]),
            "max_bend_rate_deg_s": math.degrees(rate),
            "tick_footprint_mm": tick_footprint_mm(self.jet, held, self.plane(settings), self.limits.bend_per_tick_rad),
            "mean_density_g_m2": dep.mean_density_g_m2,
            "polymer_mass_g": dep.emitted_mass_g,
            "knots": int(len(t_s)),
        }
        if ref_uv is not None:
            err = np.linalg.norm(uv - ref_uv, axis=1)
            metrics["tracking_rms_mm"] = float(np.sqrt(np.mean(err**2)))
            metrics["tracking_max_mm"] = float(err.max())
            metrics["tracking_limit_rms_mm"] = float(np.sqrt(np.mean(self.tick_limit_error_mm(settings, ref_uv) ** 2)))
        return metrics
