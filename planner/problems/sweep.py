"""The sweep problem, stated: bend sequences that move the jet's footprint over a target ellipse.

The robot's base is held still (in the bench fixture, or at the end of an insertion); the jet lands
on a target plane (:mod:`planner.model.jet`): the plane ``standoff_mm`` ahead of the straight needle
at the bench, or a wall patch's tangent plane in a phantom. The target is an ellipse in plane
coordinates (u, v). Three modes:

- ``trace``: follow the ellipse boundary at a footprint speed, ``loops`` times;
- ``points``: visit listed (u, v) targets, dwelling ``dwell_s`` at each;
- ``fill``: choose the whole path so that the deposit (:mod:`planner.model.deposition`) is as uniform as
  possible inside the ellipse and as little as possible lands outside; an optimisation on the
  deposition itself, not a fixed raster (a raster and a spiral are kept as baselines).

Every knot respects the bend limits and the MX-28's speed and acceleration (:class:`Limits`, through
the motor mapping of :mod:`planner.model.actuation`), starting from the start pose at rest and
ending at rest, after rounding to whole servo ticks (:func:`limit_violations` checks it).

Where the parts live (statement, method, result kept apart):

- here: :class:`Ellipse`, :class:`SweepSettings`, :class:`Limits` and :func:`limit_violations`;
- :mod:`planner.problems.sweep_paths`: timed footprint references and the paths they follow;
- :mod:`planner.problems.sweep_nlp`: the transcription, one ``casadi.Opti`` problem per mode;
- :mod:`planner.problems.sweep_problem`: :class:`~planner.problems.sweep_problem.SweepProblem`, which
  checks the target is reachable, solves, rounds to ticks and measures;
- :mod:`planner.problems.sweep_result`: the result, :class:`~planner.problems.sweep_result.SweepResult`;
- in a phantom, :mod:`planner.planning.phantom_sweep` ray-casts the jet on the wall mesh and
  certifies the body with FCL (this package sees no mesh).

Start here: ``SweepProblem(robot).solve(SweepSettings(...)) -> SweepResult``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from planner.core.errors import ConfigError
from planner.model.actuation import TickMap, bend_accel_limit_rad_s2, bend_rate_limit_rad_s
from planner.model.deposition import DepositionModel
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
    lead_in_rate_rad_s: float = math.radians(60.0)
    """Largest bend rate of the jet-off lead-in, rad/s, on top of the servos' own limit: the
    lead-in is otherwise as fast as the limits allow, and the shipped rig runs nothing faster
    than 90 deg/s (rig.toml ``limits.max_bend_rate_deg_s``)."""
    plane2base: tuple | None = None
    """Target plane pose (16 numbers, row-major 4 x 4 plane2base) instead of the bench plane; set
    by :func:`planner.planning.phantom_sweep.plan_sweep_in_phantom` (the wall patch's tangent plane). ``standoff_mm`` then is the
    nominal jet length, which sets the spot size used to plan fill."""

    def __post_init__(self):
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {'|'.join(MODES)}, got {self.mode!r}")
        if not (math.isfinite(self.standoff_mm) and 1.0 <= self.standoff_mm <= 1000.0):
            raise ConfigError(f"standoff_mm must be in [1, 1000] mm, got {self.standoff_mm!r}")
        if not (isinstance(self.loops, int) and 1 <= self.loops <= 100):
            raise ConfigError(f"loops must be an integer in [1, 100], got {self.loops!r}")
        for k, lo, hi in (("speed_mm_s", 0.1, 500.0), ("dwell_s", 0.0, 600.0), ("knot_dt_s", 0.005, 1.0),
                          ("ramp_accel_mm_s2", 1.0, 1e5), ("overspray_weight", 0.0, 1e3), ("grid_cell_mm", 0.1, 10.0),
                          ("lead_in_rate_rad_s", 1e-3, 100.0)):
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
    """Bend limit of each section, rad (the bends stay within +-bend_rad)."""
    rate_rad_s: float
    """Largest bend rate, rad/s (the MX-28's speed through the motor mapping, or a rig's cap)."""
    accel_rad_s2: float
    """Largest bend acceleration, rad/s^2."""
    bend_per_tick_rad: tuple[float, float]
    """Bend of one servo tick in each section, rad (the rounding step)."""

    @classmethod
    def for_robot(cls, robot: Robot, tick_maps: tuple[TickMap, TickMap]) -> Limits:
        """The robot's bend limits and MX-28 rate and acceleration, with the tick maps' resolution."""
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

