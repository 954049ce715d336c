"""The sweep: bend sequences that move the jet's footprint over a target ellipse.

Problem (issue 5, bench mode). The robot is held straight in a fixture; the jet lands on the plane
``standoff_mm`` ahead (:mod:`planner.model.jet`); the target is an ellipse in plane coordinates (u, v).
Three modes:

- ``trace``: follow the ellipse boundary at a footprint speed, ``loops`` times;
- ``points``: visit listed (u, v) targets, dwelling ``dwell_s`` at each;
- ``fill``: choose the whole path so that the deposit (:mod:`planner.model.deposition`) is as uniform as
  possible inside the ellipse and as little as possible lands outside; an optimisation on the
  deposition itself, not a fixed raster (a raster and a spiral are kept as baselines).

Transcription. One ``casadi.Opti`` problem per mode and knot count, with ``opti.parameter`` for the
data and turned into a Function by ``opti.to_function`` (built once, reused, warm-startable). The
variables are the bend knots ``theta (2, K)`` at a fixed spacing ``dt``. Constraints: bend limits,
the MX-28's speed and acceleration through the motor mapping
(:func:`planner.model.actuation.bend_rate_limit_rad_s`, :func:`~planner.model.actuation.bend_accel_limit_rad_s2`),
starting from the start pose at rest and ending at rest.

Integer ticks. The servo holds whole ticks, so each constraint is tightened by what rounding to
the nearest tick can add (half a tick on a bend, one tick on a first difference, two on a second
difference); after solving, the knots are rounded with :class:`planner.model.actuation.TickMap` and
every metric and the limit check use the rounded bends. ``tick_footprint_mm`` reports how far one
tick moves the footprint: the physical resolution of the rig.

In a phantom (:func:`plan_sweep_in_phantom`) the same problem runs on the tangent plane of a
patch on the airway wall, from the insertion's final pose; the jet is then ray-cast onto the wall
mesh and the body certified collision-free with :mod:`planner.world.certify`.

Start here: ``SweepProblem(robot).solve(SweepSettings(...)) -> SweepResult``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import casadi as ca
import numpy as np

from planner.core.casadi_tools import bake
from planner.core.errors import ConfigError, InfeasibleError
from planner.model.actuation import (
    TickMap,
    bend_accel_limit_rad_s2,
    bend_rate_limit_rad_s,
    default_tick_maps,
)
from planner.model.deposition import (
    DepositionModel,
    Grid,
    deposit_map,
    deposition_metrics,
    spot_kernel,
)
from planner.model.jet import Jet, jet_for, tick_footprint_mm
from planner.model.kinematics import base2phantom_batch
from planner.model.robot import Robot

MODES = ("trace", "fill", "points")


# ---- the target --------------------------------------------------------------------------
@dataclass(frozen=True)
class Ellipse:
    """The target ellipse on the plane, mm and rad.

    The default 40 x 25 mm semi-axes (an 80 x 50 mm ellipse) is the paper's bench target: an
    ellipse drawn on an A4 sheet (297 x 210 mm) 12 cm ahead, small enough to sit well inside the
    sheet with a margin for the deposit's spread, and inside the footprint the +-30 deg bends can
    reach at 120 mm (about +-77 mm in u and +-97 mm in v on the axes).
    """

    a_mm: float = 40.0
    """Semi-axis along u (base x) before rotation, mm."""
    b_mm: float = 25.0
    """Semi-axis along v (base y) before rotation, mm."""
    centre_u_mm: float = 0.0
    """Centre, u, mm (0 = on the straight axis)."""
    centre_v_mm: float = 0.0
    """Centre, v, mm."""
    rotation_rad: float = 0.0
    """Rotation of the a axis from +u towards +v, rad."""

    def __post_init__(self):
        for k in ("a_mm", "b_mm"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"ellipse semi-axis {k} must be a positive number of mm, got {v!r}")
        for k in ("centre_u_mm", "centre_v_mm", "rotation_rad"):
            if not math.isfinite(getattr(self, k)):
                raise ConfigError(f"ellipse {k} must be finite, got {getattr(self, k)!r}")

    @property
    def centre_mm(self) -> np.ndarray:
        return np.array([self.centre_u_mm, self.centre_v_mm])

    @property
    def area_mm2(self) -> float:
        return math.pi * self.a_mm * self.b_mm

    @property
    def perimeter_mm(self) -> float:
        """Ramanujan's second approximation (relative error < 1e-9 for these shapes)."""
        a, b = self.a_mm, self.b_mm
        h = ((a - b) / (a + b)) ** 2
        return math.pi * (a + b) * (1 + 3 * h / (10 + math.sqrt(4 - 3 * h)))

    def _rot(self) -> np.ndarray:
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        return np.array([[c, -s], [s, c]])

    def from_unit(self, xy) -> np.ndarray:
        """Map points ``xy (N, 2)`` of the unit disc onto the ellipse (N, 2) mm."""
        xy = np.atleast_2d(np.asarray(xy, float))
        return self.centre_mm + (xy * [self.a_mm, self.b_mm]) @ self._rot().T

    def to_unit(self, uv_mm) -> np.ndarray:
        """Inverse of :meth:`from_unit`: (N, 2) mm -> (N, 2) unit-disc coordinates."""
        uv = np.atleast_2d(np.asarray(uv_mm, float))
        return ((uv - self.centre_mm) @ self._rot()) / [self.a_mm, self.b_mm]

    def boundary(self, phi_rad) -> np.ndarray:
        """Boundary points (N, 2) mm at parameter angles ``phi_rad (N,)``."""
        phi = np.asarray(phi_rad, float)
        return self.from_unit(np.column_stack([np.cos(phi), np.sin(phi)]))

    def contains(self, uv_mm) -> np.ndarray:
        """(N,) bool, or the grid's shape for (..., 2) input: inside or on the ellipse."""
        uv = np.asarray(uv_mm, float)
        xy = self.to_unit(uv.reshape(-1, 2))
        return (np.sum(xy**2, axis=1) <= 1.0).reshape(uv.shape[:-1])

    def scaled(self, s: float) -> Ellipse:
        return replace(self, a_mm=self.a_mm * s, b_mm=self.b_mm * s)


# ---- settings ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SweepSettings:
    """What the sweep must do. Millimetres, seconds, radians."""

    ellipse: Ellipse = field(default_factory=Ellipse)
    """The target (default: the paper's ellipse on A4, see :class:`Ellipse`)."""
    mode: str = "trace"
    """'trace' (follow the boundary), 'fill' (optimise the deposit inside) or 'points'."""
    standoff_mm: float = 120.0
    """Distance from the straight needle tip to the target plane, mm (paper: 12 cm)."""
    loops: int = 1
    """trace: times round the ellipse; fill: passes (each lasts area / (speed * 2 sigma))."""
    speed_mm_s: float = 10.0
    """trace: footprint speed along the ellipse; points: transit speed; fill: largest footprint
    speed, mm/s."""
    points_mm: tuple = ()
    """points mode: the targets ((u, v), ...) in mm, visited in order."""
    dwell_s: float = 2.0
    """points mode: time spent on each target, s."""
    knot_dt_s: float = 0.05
    """Largest knot spacing for trace and points, s (fill picks its own from the spot size)."""
    ramp_accel_mm_s2: float = 100.0
    """Footprint acceleration of the reference's speed-up and slow-down, mm/s^2."""
    start_theta_rad: tuple = (0.0, 0.0)
    """Bends the sweep starts from, at rest (bench: the straight robot)."""
    overspray_weight: float = 0.5
    """fill: weight of the overspray share against the squared coefficient of variation."""
    fill_cells: int = 0
    """fill: target samples inside the ellipse for the optimiser (0 = from the spot size)."""
    grid_cell_mm: float = 1.0
    """Cell size of the deposition map used for the metrics, mm."""
    deposition: DepositionModel = field(default_factory=DepositionModel)
    """Spot spread and polymer mass rate."""
    plane2base: tuple | None = None
    """Target plane pose (16 numbers, row-major 4 x 4 plane2base) instead of the bench plane; set
    by :func:`plan_sweep_in_phantom` (the wall patch's tangent plane). ``standoff_mm`` then is the
    nominal jet length, which sets the spot size used to plan fill."""

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {'|'.join(MODES)}, got {self.mode!r}")
        if not (math.isfinite(self.standoff_mm) and 1.0 <= self.standoff_mm <= 1000.0):
            raise ConfigError(f"standoff_mm must be in [1, 1000] mm, got {self.standoff_mm!r}")
        if not (isinstance(self.loops, int) and 1 <= self.loops <= 100):
            raise ConfigError(f"loops must be an integer in [1, 100], got {self.loops!r}")
        for k, lo, hi in (("speed_mm_s", 0.1, 500.0), ("dwell_s", 0.0, 600.0), ("knot_dt_s", 0.005, 1.0),
                          ("ramp_accel_mm_s2", 1.0, 1e5), ("overspray_weight", 0.0, 1e3), ("grid_cell_mm", 0.1, 10.0)):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"{k} must be in [{lo}, {hi}], got {v!r}")
        if self.mode == "points":
            pts = np.asarray(self.points_mm, float) if len(self.points_mm) else np.zeros((0, 2))
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0 or not np.all(np.isfinite(pts)):
                raise ConfigError(f"points mode needs at least one (u, v) target in mm, got {self.points_mm!r}")
        if len(self.start_theta_rad) != 2:
            raise ConfigError(f"start_theta_rad must be two bends (rad), got {self.start_theta_rad!r}")
        if self.plane2base is not None:
            P = np.asarray(self.plane2base, float)
            if P.size != 16 or not np.all(np.isfinite(P)) or not np.allclose(P.reshape(4, 4)[:3, :3].T @ P.reshape(4, 4)[:3, :3], np.eye(3), atol=1e-6):
                raise ConfigError("plane2base must be 16 finite numbers forming a rigid 4 x 4 pose")
        if not (isinstance(self.fill_cells, int) and (self.fill_cells == 0 or 20 <= self.fill_cells <= 5000)):
            raise ConfigError(f"fill_cells must be 0 (auto) or in [20, 5000], got {self.fill_cells!r}")


# ---- limits --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Limits:
    """What the servos and the body allow, per section (rad, rad/s, rad/s^2)."""

    bend_rad: tuple[float, float]
    rate_rad_s: float
    accel_rad_s2: float
    bend_per_tick_rad: tuple[float, float]

    @classmethod
    def for_robot(cls, robot: Robot, tick_maps: tuple[TickMap, TickMap]) -> Limits:
        return cls(robot.bend_limits_rad, bend_rate_limit_rad_s(robot), bend_accel_limit_rad_s2(robot),
                   (tick_maps[0].bend_per_tick_rad, tick_maps[1].bend_per_tick_rad))


def limit_violations(t_s, theta_rad, limits: Limits, start_theta_rad=None, rtol: float = 1e-9) -> list[str]:
    """Every way the knots ``theta_rad (K, 2)`` at times ``t_s (K,)`` break the limits (empty = ok).

    The robot is at rest at ``start_theta_rad`` (default: the first knot) before the first knot and
    at rest at the last knot afterwards, so the first and last accelerations count too.
    """
    th = np.asarray(theta_rad, float)
    t = np.asarray(t_s, float)
    out = []
    lim = np.asarray(limits.bend_rad)
    over = np.abs(th) > lim * (1 + rtol)
    if over.any():
        k, i = np.argwhere(over)[0]
        out.append(f"bend {i + 1} at knot {k} is {math.degrees(th[k, i]):.2f} deg, beyond +-{math.degrees(lim[i]):.1f} deg")
    if len(th) < 2:
        return out
    dt = np.diff(t)
    if np.any(dt <= 0):
        out.append("knot times are not increasing")
        return out
    rate = np.abs(np.diff(th, axis=0)) / dt[:, None]
    if rate.max() > limits.rate_rad_s * (1 + rtol):
        out.append(f"bend rate {math.degrees(rate.max()):.1f} deg/s exceeds {math.degrees(limits.rate_rad_s):.1f} deg/s")
    start = th[0] if start_theta_rad is None else np.asarray(start_theta_rad, float)
    pad = np.vstack([start, th, th[-1]])
    tp = np.concatenate([[t[0] - dt[0]], t, [t[-1] + dt[-1]]])
    vel = np.diff(pad, axis=0) / np.diff(tp)[:, None]
    acc = np.abs(np.diff(vel, axis=0)) / (0.5 * (tp[2:] - tp[:-2]))[:, None]
    if acc.max() > limits.accel_rad_s2 * (1 + rtol):
        out.append(f"bend acceleration {math.degrees(acc.max()):.0f} deg/s^2 exceeds {math.degrees(limits.accel_rad_s2):.0f} deg/s^2")
    return out


# ---- references ----------------------------------------------------------------------------
def _timed_polyline(path_mm: np.ndarray, speed: float, accel: float):
    """Time law of a rest-to-rest move along the polyline ``path_mm (P, 2)``: a trapezoidal speed
    profile (a triangle when the path is too short to reach ``speed``).

    Returns ``(duration_s, profile)``; evaluate arclengths with :func:`_s_of_t`.
    """
    seg = np.linalg.norm(np.diff(path_mm, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(s_knots[-1])
    t_ramp = speed / accel
    if accel * t_ramp**2 >= length:
        t_ramp = math.sqrt(length / accel)
        v_top = accel * t_ramp
        duration = 2 * t_ramp
    else:
        v_top = speed
        duration = 2 * t_ramp + (length - accel * t_ramp**2) / speed
    return duration, (s_knots, length, t_ramp, v_top, accel, duration)


def _s_of_t(t, prof):
    """Arclength (mm) reached at times ``t`` (s) of a profile from :func:`_timed_polyline`."""
    s_knots, length, t_ramp, v_top, accel, duration = prof
    t = np.clip(t, 0.0, duration)
    s = np.where(t < t_ramp, 0.5 * accel * t**2,
                 np.where(t > duration - t_ramp, length - 0.5 * accel * (duration - t) ** 2,
                          0.5 * accel * t_ramp**2 + v_top * (t - t_ramp)))
    return np.clip(s, 0.0, length)


def _interp_path(path_mm, s_knots, s):
    return np.column_stack([np.interp(s, s_knots, path_mm[:, 0]), np.interp(s, s_knots, path_mm[:, 1])])


@dataclass(frozen=True)
class Reference:
    """A timed footprint reference: ``t_s (K,)``, ``uv_mm (K, 2)``, equal steps ``dt_s``."""

    t_s: np.ndarray
    uv_mm: np.ndarray
    dt_s: float


def knot_count(duration_s: float, dt_max_s: float) -> int:
    """Knots for ``duration_s`` with equal steps of at most ``dt_max_s`` (and as close to it as
    possible: shorter steps would only tighten the whole-tick margins)."""
    return max(1, math.ceil(duration_s / dt_max_s - 1e-9)) + 1


def moves_reference(legs: list[tuple[np.ndarray, float]], speed: float, accel: float, dt_max: float) -> Reference:
    """Chain of rest-to-rest moves: each leg is (polyline (P, 2) mm, dwell after it in s)."""
    pieces = []
    total = 0.0
    for path, dwell in legs:
        path = np.asarray(path, float)
        if len(path) >= 2 and np.linalg.norm(np.diff(path, axis=0), axis=1).sum() > 1e-9:
            dur, prof = _timed_polyline(path, speed, accel)
        else:
            dur, prof = 0.0, None
        pieces.append((total, dur, path, prof))
        total += dur + dwell
    if total <= 0:
        raise ConfigError("the sweep would last 0 s (no motion and no dwell); give --dwell-s > 0 or targets apart")
    K = knot_count(total, dt_max)
    t = np.linspace(0.0, total, K)
    uv = np.empty((K, 2))
    # Each knot belongs to the last piece that started at or before it.
    starts = np.array([p[0] for p in pieces])
    which = np.searchsorted(starts, t + 1e-12, side="right") - 1
    for j, (t0, _dur, path, prof) in enumerate(pieces):
        sel = which == j
        if not sel.any():
            continue
        if prof is None:
            uv[sel] = path[-1]
        else:
            uv[sel] = _interp_path(path, prof[0], _s_of_t(t[sel] - t0, prof))
    return Reference(t, uv, float(t[1] - t[0]))


def trace_path(ellipse: Ellipse, loops: int, start_uv, n_per_loop: int = 720) -> np.ndarray:
    """Polyline (P, 2) mm: straight in from ``start_uv`` to the nearest boundary point, then
    ``loops`` times round the ellipse counter-clockwise."""
    phi = np.linspace(0, 2 * np.pi, n_per_loop, endpoint=False)
    b = ellipse.boundary(phi)
    phi0 = phi[int(np.argmin(np.linalg.norm(b - np.asarray(start_uv), axis=1)))]
    loop = ellipse.boundary(phi0 + np.linspace(0, 2 * np.pi * loops, n_per_loop * loops + 1))
    return np.vstack([np.asarray(start_uv, float)[None, :], loop])


def spiral_path(ellipse: Ellipse, spacing_mm: float, start_uv, n: int = 4000) -> np.ndarray:
    """Plain baseline: an Archimedean spiral in the ellipse's unit disc from the centre out to the
    boundary, ring spacing ``spacing_mm`` along the minor axis; preceded by the way in from
    ``start_uv``."""
    turns = max(1.0, min(ellipse.a_mm, ellipse.b_mm) / spacing_mm)
    phi = np.linspace(0.0, 2 * np.pi * turns, n)
    r = phi / phi[-1]
    path = ellipse.from_unit(np.column_stack([r * np.cos(phi), r * np.sin(phi)]))
    return np.vstack([np.asarray(start_uv, float)[None, :], path])


def raster_path(ellipse: Ellipse, spacing_mm: float, start_uv) -> np.ndarray:
    """Plain baseline: boustrophedon lines along the ellipse's a axis, ``spacing_mm`` apart, each
    spanning the ellipse; preceded by the way in from ``start_uv``."""
    n = max(1, int(round(2 * ellipse.b_mm / spacing_mm)))
    ys = (np.arange(n) + 0.5) / n * 2 - 1  # unit-disc rows, centred in their strips
    pts = []
    for i, y in enumerate(ys):
        x = math.sqrt(max(0.0, 1 - y * y))
        row = [(-x, y), (x, y)] if i % 2 == 0 else [(x, y), (-x, y)]
        pts += row
    path = ellipse.from_unit(np.array(pts))
    return np.vstack([np.asarray(start_uv, float)[None, :], path])


def vogel_disc(n: int) -> np.ndarray:
    """(n, 2) points spread evenly over the unit disc (sunflower pattern), each standing for an
    equal area pi / n."""
    k = np.arange(n) + 0.5
    r = np.sqrt(k / n)
    phi = k * math.pi * (3 - math.sqrt(5))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi)])


# ---- results -------------------------------------------------------------------------------
@dataclass
class SweepResult:
    """A solved sweep, after rounding to ticks.

    Knot tables (K knots, equal steps): ``t_s (K,)``, ``theta_rad (K, 2)`` = the bends the servos
    will hold (after rounding), ``ticks (K, 2)`` int, ``footprint_mm (K, 2)`` of the rounded bends,
    ``reference_mm (K, 2)`` or None (fill), ``theta_continuous_rad (K, 2)`` the solver's bends.
    ``density_g_m2 (nv, nu)`` on ``grid``; ``metrics`` and ``solver`` as they go into the plan.
    """

    settings: SweepSettings
    t_s: np.ndarray
    theta_rad: np.ndarray
    ticks: np.ndarray
    footprint_mm: np.ndarray
    reference_mm: np.ndarray | None
    theta_continuous_rad: np.ndarray
    grid: Grid
    density_g_m2: np.ndarray
    metrics: dict
    solver: dict
    violations: list[str]
    """Limit violations of the held knots (empty for every result :meth:`SweepProblem.solve` returns
    without error in normal use; the plan is certified only if it is empty)."""
    limits: Limits
    """The limits the knots were checked against."""


# ---- the problem ---------------------------------------------------------------------------
class SweepProblem:
    """Sweeps on a target plane (the bench plane, or a wall patch's tangent plane) for one robot
    and one pair of tick maps. ``rate`` and ``acc`` enter the problems as per-step bounds (already
    multiplied by dt and dt^2), so one built solver serves any knot spacing. Solvers are built on first use per
    (mode, knot count, target samples) and reused; pass ``warm_start=`` a previous result of the
    same shape to start from it."""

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

    # -- margins that keep the rounded knots inside the limits --
    def _tightened(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # 1 % above the exact rounding bounds, so IPOPT's own constraint tolerance cannot tip a
        # rounded knot over a limit.
        q = 1.01 * np.asarray(self.limits.bend_per_tick_rad)
        bend = np.asarray(self.limits.bend_rad) - 0.5 * q
        rate = self.limits.rate_rad_s * dt - q
        acc = self.limits.accel_rad_s2 * dt * dt - 2 * q
        # Rounding may take at most half of each limit; beyond that the knots are too close.
        if np.any(rate <= 0.5 * self.limits.rate_rad_s * dt) or np.any(acc <= 0.5 * self.limits.accel_rad_s2 * dt * dt):
            dt_min = max(math.sqrt(4 * q.max() / self.limits.accel_rad_s2), 2 * q.max() / self.limits.rate_rad_s)
            raise ConfigError(
                f"knot spacing {dt:.4f} s is too short for whole ticks to respect the servo speed and acceleration "
                f"limits; use a knot spacing of at least {dt_min:.3f} s (--knot-dt-s)"
            )
        return bend, rate, acc

    def _common(self, opti: ca.Opti, X, K: int):
        """Parameters and constraints shared by every mode; returns the parameter handles."""
        plane = opti.parameter(4, 4)  # plane2base of the target plane
        start = opti.parameter(2)
        bend = opti.parameter(2)
        rate = opti.parameter(2)
        acc = opti.parameter(2)
        opti.subject_to(X[:, 0] == start)  # the sweep begins where the robot is
        opti.subject_to(opti.bounded(-ca.repmat(bend, 1, K), X, ca.repmat(bend, 1, K)))  # bend limits
        d1 = X[:, 1:] - X[:, :-1]
        opti.subject_to(opti.bounded(-ca.repmat(rate, 1, K - 1), d1, ca.repmat(rate, 1, K - 1)))  # MX-28 speed
        # At rest before the first knot and after the last: pad with copies, bound second differences.
        Xp = ca.horzcat(X[:, 0], X, X[:, -1])
        d2 = Xp[:, 2:] - 2 * Xp[:, 1:-1] + Xp[:, :-2]
        opti.subject_to(opti.bounded(-ca.repmat(acc, 1, K), d2, ca.repmat(acc, 1, K)))  # MX-28 acceleration
        return plane, start, bend, rate, acc, d2

    def _tracking_solver(self, K: int) -> ca.Function:
        key = ("track", K)
        if key not in self._solvers:
            opti = ca.Opti()
            X = opti.variable(2, K)
            R = opti.parameter(2, K)
            wsmooth = opti.parameter()
            plane, start, bend, rate, acc, d2 = self._common(opti, X, K)
            F, _, _ = self.jet.footprint_fn.map(K)(X, plane)
            # Squared footprint error (mm^2) plus a small penalty on bend jerkiness.
            opti.minimize(ca.sumsqr(F - R) + wsmooth * ca.sumsqr(d2))
            self._solvers[key] = bake(opti, "track", [R, wsmooth, plane, start, bend, rate, acc, X], [X])
        return self._solvers[key]

    def _fill_solver(self, K: int, C: int) -> ca.Function:
        key = ("fill", K, C)
        if key not in self._solvers:
            # One knot's spot on all C samples, summed over the K knots by map's reduction (a compact
            # graph: building it is fast and its derivatives are cheap).
            tan_half_sym = ca.SX.sym("tan_half")  # tan(alpha) / 2: sigma = jet_length * this
            f, d, s, w = ca.SX.sym("f", 2), ca.SX.sym("d", 3), ca.SX.sym("s"), ca.SX.sym("w")
            cells = ca.SX.sym("cells", 2, C)
            sig = s * tan_half_sym
            one = ca.Function("spot", [f, d, s, w, cells, tan_half_sym],
                              [w * spot_kernel(cells[0, :] - f[0], cells[1, :] - f[1], d[0], d[1], d[2], sig, ca.exp)])
            dens = one.map("fill_density", "serial", K, [4, 5], [0])

            opti = ca.Opti()
            X = opti.variable(2, K)
            cells_p = opti.parameter(2, C)
            wts = opti.parameter(1, K)  # mass per knot share (trapezoid), sums to 1
            cell_area = opti.parameter()  # share of the unit mass one sample stands for: area / C
            tan_half = opti.parameter()
            w_over = opti.parameter()
            wsmooth = opti.parameter()
            step_max = opti.parameter()  # largest footprint move per knot step, mm
            plane, start, bend, rate, acc, d2 = self._common(opti, X, K)
            F, D, S = self.jet.footprint_fn.map(K)(X, plane)
            rho = dens(F, D, S, wts, cells_p, tan_half)  # (1, C) density per unit mass, 1/mm^2
            mean = ca.sum2(rho) / C
            cv2 = ca.sumsqr(rho - mean) / C / (mean * mean)
            overspray = 1 - ca.sum2(rho) * cell_area
            dF = F[:, 1:] - F[:, :-1]
            opti.subject_to(ca.sum1(dF * dF) <= step_max**2)  # footprint speed, so knots sample the path
            opti.minimize(cv2 + w_over * overspray + wsmooth * ca.sumsqr(d2))
            self._solvers[key] = bake(
                opti, "fill", [cells_p, wts, cell_area, tan_half, w_over, wsmooth, step_max,
                               plane, start, bend, rate, acc, X], [X],
                {"max_iter": 300, "tol": 1e-6, "acceptable_tol": 1e-4, "acceptable_iter": 5,
                 "hessian_approximation": "limited-memory"})
        return self._solvers[key]

    # -- public ------------------------------------------------------------------------------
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
        uv, _, _ = self.jet.footprint(np.asarray(settings.start_theta_rad, float)[None, :], self.plane(settings))
        return uv[0]

    def ellipse_fits(self, ellipse: Ellipse, settings: SweepSettings, n: int = 180) -> bool:
        """Whether the whole ellipse lies inside the reachable footprint (bend limits less half a
        tick). Its boundary is enough: the map from the bend box is one-to-one and the box convex."""
        bend = np.asarray(self.limits.bend_rad) - 0.5 * np.asarray(self.limits.bend_per_tick_rad)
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
        e = settings.ellipse
        if settings.mode == "points":
            pts = np.asarray(settings.points_mm, float)
            bend = np.asarray(self.limits.bend_rad) - 0.5 * np.asarray(self.limits.bend_per_tick_rad)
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
            return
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

    def reference(self, settings: SweepSettings, path: str | None = None) -> Reference:
        """The timed footprint reference of a trace or points sweep, or of a baseline
        (``path='raster'|'spiral'``, which take fill's duration and spread the path over it)."""
        start = self.start_footprint_mm(settings)
        acc = settings.ramp_accel_mm_s2
        if path in ("raster", "spiral"):
            T = self.fill_duration_s(settings)
            spacing = self.fill_spacing_mm(settings)
            poly = raster_path(settings.ellipse, spacing, start) if path == "raster" else spiral_path(settings.ellipse, spacing, start)
            # Same duration as fill: find the cruise speed that makes the rest-to-rest move last T.
            lo, hi = 1e-3, 1e3
            for _ in range(60):
                mid = math.sqrt(lo * hi)
                dur, _ = _timed_polyline(poly, mid, acc)
                lo, hi = (mid, hi) if dur > T else (lo, mid)
            return moves_reference([(poly, 0.0)], hi, acc, settings.knot_dt_s)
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

    def track(self, settings: SweepSettings, ref: Reference, warm_start: SweepResult | None = None) -> SweepResult:
        """Follow ``ref`` as closely as the limits and whole ticks allow."""
        K = len(ref.t_s)
        th0, res = self.inverse(settings, ref.uv_mm)
        if np.any(res > 1e-6) or np.any(np.abs(th0) > np.asarray(self.limits.bend_rad)):
            raise InfeasibleError("the reference path leaves the reachable footprint; move the target inwards",
                                  reason="unreachable")
        th0[0] = settings.start_theta_rad
        if warm_start is not None and warm_start.theta_continuous_rad.shape == th0.shape:
            th0 = warm_start.theta_continuous_rad
        bend, rate, acc = self._tightened(ref.dt_s)
        g = max(np.linalg.norm(self.jet.jacobian(np.asarray(settings.start_theta_rad, float)[None, :], self.plane(settings))[0], axis=0))
        solver = self._tracking_solver(K)
        t0 = time.perf_counter()
        X = solver(ref.uv_mm.T, 0.1 * g * g, self.plane(settings), np.asarray(settings.start_theta_rad, float),
                   bend, rate, acc, th0.T)
        t_solve = time.perf_counter() - t0
        return self._finish(settings, ref.t_s, np.asarray(X).T, ref.uv_mm, solver.stats(), t_solve)

    def solve_fill(self, settings: SweepSettings, warm_start: SweepResult | None = None) -> SweepResult:
        """Optimise the path on the deposit: minimise CV^2 inside + w * overspray share."""
        T = self.fill_duration_s(settings)
        K = knot_count(T, self.fill_dt_max_s(settings))
        t = np.linspace(0.0, T, K)
        dt = float(t[1] - t[0])
        sig = settings.deposition.sigma_mm(settings.standoff_mm)
        C = settings.fill_cells or int(min(800, max(100, 50 * math.ceil(settings.ellipse.area_mm2 / (0.6 * sig) ** 2 / 50))))
        cells = settings.ellipse.from_unit(vogel_disc(C))
        wts = np.full(K, 1.0 / (K - 1))
        wts[[0, -1]] *= 0.5
        if warm_start is not None and warm_start.theta_continuous_rad.shape == (K, 2):
            th0 = warm_start.theta_continuous_rad
        else:
            # Start from the plain spiral of the same duration, tracked within the limits.
            th0 = self.track(settings, self.reference(settings, "spiral")).theta_continuous_rad
            if th0.shape != (K, 2):
                th0 = np.column_stack([np.interp(t, np.linspace(0, T, len(th0)), th0[:, i]) for i in range(2)])
        bend, rate, acc = self._tightened(dt)
        solver = self._fill_solver(K, C)
        g = max(np.linalg.norm(self.jet.jacobian(np.asarray(settings.start_theta_rad, float)[None, :], self.plane(settings))[0], axis=0))
        t0 = time.perf_counter()
        X = solver(cells.T, wts[None, :], settings.ellipse.area_mm2 / C, math.tan(settings.deposition.cone_half_angle_rad) / 2,
                   settings.overspray_weight, 1e-3 * g * g / (sig * sig), settings.speed_mm_s * dt,
                   self.plane(settings), np.asarray(settings.start_theta_rad, float), bend, rate, acc, th0.T)
        t_solve = time.perf_counter() - t0
        return self._finish(settings, t, np.asarray(X).T, None, solver.stats(), t_solve)

    def solve(self, settings: SweepSettings, warm_start: SweepResult | None = None) -> SweepResult:
        """Check the target is reachable, solve the mode, round to ticks, measure."""
        self.check_target(settings)
        if settings.mode == "fill":
            return self.solve_fill(settings, warm_start)
        return self.track(settings, self.reference(settings), warm_start)

    # -- rounding and metrics ------------------------------------------------------------------
    def quantise(self, theta_rad) -> tuple[np.ndarray, np.ndarray]:
        """``(ticks (K, 2) int64, theta_held_rad (K, 2))`` for continuous bends (K, 2)."""
        th = np.asarray(theta_rad, float)
        ticks = np.column_stack([self.tick_maps[i].to_ticks(th[:, i]) for i in range(2)])
        held = np.column_stack([self.tick_maps[i].to_bend(ticks[:, i]) for i in range(2)])
        return ticks, held

    def tick_limit_error_mm(self, settings: SweepSettings, ref_uv_mm) -> np.ndarray:
        """(K,) the smallest footprint error any whole-tick pose can have for each reference point:
        the exact inverse bends rounded down or up in each section, best of the four."""
        th, _ = self.inverse(settings, ref_uv_mm)
        best = np.full(len(th), np.inf)
        for c1 in (np.floor, np.ceil):
            for c2 in (np.floor, np.ceil):
                ticks = []
                for i, c in enumerate((c1, c2)):
                    m = self.tick_maps[i]
                    ticks.append(m.zero_ticks + c(m.direction * th[:, i] * m.ticks_per_rad) * m.direction)
                held = np.column_stack([self.tick_maps[i].to_bend(ticks[i]) for i in range(2)])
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
        ticks, held = self.quantise(theta_cont)
        uv, _, _ = self.jet.footprint(held, self.plane(settings))
        viol = limit_violations(t_s, held, self.limits, settings.start_theta_rad)
        grid, rho, dep = self.deposit(settings, t_s, held)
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
        solver = {
            "status": stats.get("return_status", "unknown"),
            "success": bool(stats.get("success", False)),
            "iterations": int(stats.get("iter_count", -1)),
            "time_s": float(t_solve),
        }
        if not solver["success"] and solver["status"] not in ("Solved_To_Acceptable_Level", "Maximum_Iterations_Exceeded"):
            raise InfeasibleError(f"the sweep solver failed ({solver['status']}); try a lower --speed-mm-s or a smaller ellipse",
                                  reason="solver")
        return SweepResult(settings, np.asarray(t_s, float), held, ticks, uv, ref_uv, np.asarray(theta_cont),
                           grid, rho, metrics, solver, viol, self.limits)


# ---- in-phantom mode -----------------------------------------------------------------------
@dataclass(frozen=True)
class WallPatch:
    """The target on the airway wall: an ellipse on the wall's tangent plane at ``centre_mm``.

    Phantom frame, mm. The patch plane's z axis is ``normal`` (into the lumen, towards the robot);
    its u axis is ``u_axis`` made tangent (default: the phantom axis least aligned with the
    normal), v = z x u. Semi-axis ``a_mm`` lies along u, ``b_mm`` along v.
    """

    centre_mm: tuple
    """(3,) a point on the wall, phantom frame, mm."""
    normal: tuple
    """(3,) unit wall normal pointing into the lumen."""
    a_mm: float = 3.0
    """Semi-axis along u, mm."""
    b_mm: float = 2.0
    """Semi-axis along v, mm."""
    u_axis: tuple | None = None
    """Direction of the a axis (projected onto the plane); None = automatic."""

    def __post_init__(self):
        c, n = np.asarray(self.centre_mm, float), np.asarray(self.normal, float)
        if c.shape != (3,) or n.shape != (3,) or not (np.all(np.isfinite(c)) and np.all(np.isfinite(n))):
            raise ConfigError(f"wall patch centre and normal must be 3 finite numbers each, got {self.centre_mm!r}, {self.normal!r}")
        if np.linalg.norm(n) < 1e-9:
            raise ConfigError("wall patch normal must not be zero")
        Ellipse(self.a_mm, self.b_mm)  # same checks as the bench ellipse

    @classmethod
    def from_target(cls, phantom, name: str, a_mm: float = 3.0, b_mm: float = 2.0) -> WallPatch:
        """The patch centred on a named sidecar target ({'point_mm', 'normal'}) of ``phantom``."""
        if name not in phantom.targets:
            raise ConfigError(f"target {name!r} is not in the phantom's sidecar; known: {', '.join(sorted(phantom.targets)) or 'none'}")
        t = phantom.targets[name]
        return cls(tuple(np.asarray(t["point_mm"], float)), tuple(np.asarray(t["normal"], float)), a_mm, b_mm)

    def plane2phantom(self) -> np.ndarray:
        """(4, 4) pose of the patch plane (origin at the centre, z along the normal)."""
        z = np.asarray(self.normal, float)
        z = z / np.linalg.norm(z)
        if self.u_axis is not None:
            ref = np.asarray(self.u_axis, float)
        else:
            ref = np.eye(3)[int(np.argmin(np.abs(z)))]
        x = ref - z * (ref @ z)
        if np.linalg.norm(x) < 1e-9:
            raise ConfigError("wall patch u_axis is parallel to the normal; give a direction along the wall")
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, np.asarray(self.centre_mm, float)
        return T


@dataclass
class PhantomSweep:
    """A sweep planned in a phantom: the bench-style result on the patch's tangent plane, the
    jet ray-cast onto the wall mesh, and the FCL certificate of the body over the whole motion.

    ``q (K, 4)`` = (depth_mm, roll_rad, theta1_rad, theta2_rad) held bends from whole ticks;
    ``hits_mm (K, 3)`` where each knot's jet meets the wall (phantom frame);
    ``footprint_mm (K, 2)`` those hits in patch-plane coordinates; ``certificate`` as in the plan
    contract (from :func:`planner.world.certify.certify_motion`); ``metrics`` = the tangent-plane
    deposit metrics, tracking recomputed from the ray-cast hits (trace and points: the aim on the
    plane is corrected by the hits and re-solved), ``raycast_gap_max_mm`` (largest distance
    between a wall hit and its tangent-plane footprint) and ``min_clearance_mm``.
    """

    result: SweepResult
    q: np.ndarray
    hits_mm: np.ndarray
    footprint_mm: np.ndarray
    plane2phantom: np.ndarray
    certificate: dict
    metrics: dict



def plan_sweep_in_phantom(robot: Robot, phantom, entry2phantom, start_q, patch: WallPatch,
                          settings: SweepSettings | None = None, *, tick_maps=None, margin_mm: float = 0.0,
                          collision_model=None, max_gap_mm: float | None = None) -> PhantomSweep:
    """Plan a sweep over a wall patch from the insertion's final pose and certify it.

    - ``phantom``: a :class:`planner.world.phantom.Phantom` (its ``wall`` is ray-cast and certified against);
    - ``entry2phantom (4, 4)``: the entry frame of the insertion;
    - ``start_q (4,)``: the insertion's final (depth_mm, roll_rad, theta1_rad, theta2_rad); depth and
      roll are held through the sweep, the bends start there at rest;
    - ``patch``: the target; ``settings``: mode, speed, loops, ... (its ellipse, start pose, plane and
      standoff are replaced from the patch and the pose; default SweepSettings());
    - ``margin_mm``: clearance the certificate requires; ``collision_model``: a prebuilt
      :class:`planner.world.collision.CollisionModel` (default: built from the phantom);
    - ``max_gap_mm``: how far a knot's wall hit may lie from its tangent-plane footprint before the
      jet counts as landing elsewhere (default: max(2 mm, the smaller semi-axis)).

    Raises InfeasibleError (reason 'jet_misses', 'unreachable', 'jet_blocked') or
    CertificationError (the body would touch the wall), each with one line saying why.
    """
    from planner.core.errors import CertificationError
    from planner.world.certify import certify_motion
    from planner.world.collision import CollisionModel

    q0 = np.asarray(start_q, float)
    if q0.shape != (4,) or not np.all(np.isfinite(q0)):
        raise ConfigError(f"start_q must be (depth_mm, roll_rad, theta1_rad, theta2_rad), got {start_q!r}")
    settings = settings or SweepSettings()
    E = np.asarray(entry2phantom, float)
    B = base2phantom_batch(E, q0[0], q0[1])[0]
    P_ph = patch.plane2phantom()
    plane2base = np.linalg.inv(B) @ P_ph
    jet = jet_for(robot)
    uv0, d0, s0 = jet.footprint(q0[None, 2:], plane2base)
    d_plane = (plane2base[:3, :3].T @ d0[0])[2]
    if not (s0[0] > 0 and d_plane < -0.2):
        raise InfeasibleError(
            f"from the final pose the jet does not point at the patch (flight {s0[0]:.1f} mm, "
            f"{math.degrees(math.acos(max(-1.0, min(1.0, -d_plane)))):.0f} deg from its normal); choose a target "
            f"the needle faces", reason="jet_misses")
    settings = replace(settings, ellipse=Ellipse(patch.a_mm, patch.b_mm), plane2base=tuple(plane2base.ravel()),
                       start_theta_rad=(float(q0[2]), float(q0[3])), standoff_mm=float(min(1000.0, max(1.0, s0[0]))))
    problem = SweepProblem(robot, tick_maps)
    result = problem.solve(settings)
    limit = max_gap_mm if max_gap_mm is not None else max(2.0, min(patch.a_mm, patch.b_mm))

    def cast(res: SweepResult):
        """Wall hits (K, 3), their patch coordinates (K, 2) and gap to the plane footprint (K,)."""
        K = len(res.t_s)
        tips, dirs = np.empty((K, 3)), np.empty((K, 3))
        for k in range(K):
            p, d = jet.kin.tip(*res.theta_rad[k])
            tips[k], dirs[k] = B[:3, :3] @ p + B[:3, 3], B[:3, :3] @ d
        loc, idx_ray, _ = phantom.wall.ray.intersects_location(tips, dirs, multiple_hits=False)
        hits = np.full((K, 3), np.nan)
        hits[idx_ray] = loc
        plane_pts = (P_ph @ np.column_stack([res.footprint_mm, np.zeros(K), np.ones(K)]).T).T[:, :3]
        gap = np.linalg.norm(hits - plane_pts, axis=1)
        bad = ~np.isfinite(gap) | (gap > limit)
        if bad.any():
            k = int(np.argmax(bad))
            where = "nowhere on the wall" if not np.isfinite(gap[k]) else f"{gap[k]:.1f} mm off the patch plane"
            raise InfeasibleError(f"at knot {k} (t = {res.t_s[k]:.2f} s) the jet lands {where}: something is in the "
                                  f"way or the wall is not flat over the patch; choose a smaller patch", reason="jet_blocked")
        return hits, ((hits - P_ph[:3, 3]) @ P_ph[:3, :3])[:, :2], gap

    hits, fp, gap = cast(result)
    reference = result.reference_mm
    if reference is not None:
        # The optimiser aims on the tangent plane; the wall curves away from it. Shift the aim by
        # where the ray-cast hits actually landed and re-solve, while that helps (2-3 rounds).
        def rms(f):
            return float(np.sqrt(np.mean(np.sum((f - reference) ** 2, axis=1))))

        aim = reference.copy()
        for _ in range(3):
            aim = aim - (fp - reference)
            ref = Reference(result.t_s, aim, float(result.t_s[1] - result.t_s[0]))
            cand = problem.track(settings, ref, warm_start=result)
            c_hits, c_fp, c_gap = cast(cand)
            if rms(c_fp) >= rms(fp) - 1e-6:
                break
            result, hits, fp, gap = cand, c_hits, c_fp, c_gap
    if result.violations:
        raise InfeasibleError(f"the rounded sweep breaks a limit ({result.violations[0]})", reason="limits")
    K = len(result.t_s)
    q = np.column_stack([np.full(K, q0[0]), np.full(K, q0[1]), result.theta_rad])
    model = collision_model or CollisionModel.from_phantom(phantom)
    cert = certify_motion(model, jet.kin, q, E, margin_mm=margin_mm)
    if not cert.ok:
        raise CertificationError(
            f"the body comes within {cert.min_clearance_mm:.2f} mm of the wall during the sweep (needs {margin_mm:g} mm) at "
            f"{cert.where()}; choose a smaller patch or a pose with more room")
    metrics = dict(result.metrics)
    if reference is not None:
        err = np.linalg.norm(fp - reference, axis=1)
        metrics["tracking_rms_mm"] = float(np.sqrt(np.mean(err**2)))
        metrics["tracking_max_mm"] = float(err.max())
        metrics["tracking_limit_rms_mm"] = None  # the whole-tick limit is a plane notion; see the plane value
    metrics["raycast_gap_max_mm"] = float(gap.max())
    metrics["min_clearance_mm"] = float(cert.min_clearance_mm)
    result.reference_mm = reference
    return PhantomSweep(result, q, hits, fp, P_ph, cert.to_dict(), metrics)
