"""The transcription of the sweep problem (:mod:`planner.problems.sweep`): one CasADi NLP per mode.

Each problem is a ``casadi.Opti`` with ``opti.parameter`` for the data, baked into a Function
(:func:`planner.core.casadi_tools.bake`: built once per mode and knot count, reused,
warm-startable through the initial guess; the solver from :mod:`planner.problems.solver`). The variables are the bend knots ``X = theta (2, K)`` rad
at a fixed spacing ``dt``. Constraints shared by every mode (:func:`_limit_constraints`): the start
pose, bend limits, and the MX-28's speed and acceleration through the motor mapping
(:func:`planner.model.actuation.bend_rate_limit_rad_s`,
:func:`~planner.model.actuation.bend_accel_limit_rad_s2`), at rest before the first knot and after
the last. Speed and acceleration enter as per-step bounds (already multiplied by dt and dt^2), so
one built solver serves any knot spacing.

Integer ticks. The servo holds whole ticks, so each bound is tightened by what rounding to the
nearest tick can add (half a tick on a bend, one tick on a first difference, two on a second
difference; :func:`tightened_bounds`); after solving, the knots are rounded with
:class:`planner.model.actuation.TickMap` and every metric and the limit check use the rounded bends.

- :func:`tracking_nlp`: follow a timed footprint reference (trace, points, the fill baselines);
- :func:`fill_nlp`: choose the path on the deposit itself (fill).
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from planner.core.casadi_tools import bake
from planner.core.errors import ConfigError
from planner.model.deposition import spot_kernel
from planner.problems import solver as solvers
from planner.problems.solver import SolverSettings
from planner.problems.sweep import Limits


def tightened_bounds(limits: Limits, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-section bounds (2,) each for knots ``dt`` s apart that keep the rounded knots inside
    ``limits``: ``(bend rad, bend step rad, second difference rad)``. ConfigError when the knots
    are so close that rounding would take more than half of a limit."""
    # 1 % above the exact rounding bounds, so the solver's own constraint tolerance cannot tip a
    # rounded knot over a limit.
    q = 1.01 * np.asarray(limits.bend_per_tick_rad)
    bend = np.asarray(limits.bend_rad) - 0.5 * q
    rate = limits.rate_rad_s * dt - q
    acc = limits.accel_rad_s2 * dt * dt - 2 * q
    # Rounding may take at most half of each limit; beyond that the knots are too close.
    if np.any(rate <= 0.5 * limits.rate_rad_s * dt) or np.any(acc <= 0.5 * limits.accel_rad_s2 * dt * dt):
        dt_min = max(math.sqrt(4 * q.max() / limits.accel_rad_s2), 2 * q.max() / limits.rate_rad_s)
        raise ConfigError(
            f"knot spacing {dt:.4f} s is too short for whole ticks to respect the servo speed and acceleration "
            f"limits; use a knot spacing of at least {dt_min:.3f} s (--knot-dt-s)"
        )
    return bend, rate, acc


def _limit_constraints(opti: ca.Opti, X, K: int):
    """Parameters and constraints shared by every mode, on the bends ``X (2, K)``; returns the
    parameter handles (plane, start, bend, rate, acc) and the second differences ``d2 (2, K)``."""
    plane = opti.parameter(4, 4)  # plane2base of the target plane
    start = opti.parameter(2)  # bends the sweep starts from, at rest, rad
    bend = opti.parameter(2)  # tightened bend limit, rad
    rate = opti.parameter(2)  # tightened bend step per knot, rad
    acc = opti.parameter(2)  # tightened second difference per knot, rad
    opti.subject_to(X[:, 0] == start)  # the sweep begins where the robot is
    opti.subject_to(opti.bounded(-ca.repmat(bend, 1, K), X, ca.repmat(bend, 1, K)))  # bend limits
    d1 = X[:, 1:] - X[:, :-1]
    opti.subject_to(opti.bounded(-ca.repmat(rate, 1, K - 1), d1, ca.repmat(rate, 1, K - 1)))  # MX-28 speed
    # At rest before the first knot and after the last: pad with copies, bound second differences.
    Xp = ca.horzcat(X[:, 0], X, X[:, -1])
    d2 = Xp[:, 2:] - 2 * Xp[:, 1:-1] + Xp[:, :-2]
    opti.subject_to(opti.bounded(-ca.repmat(acc, 1, K), d2, ca.repmat(acc, 1, K)))  # MX-28 acceleration
    return plane, start, bend, rate, acc, d2


def tracking_nlp(footprint_fn: ca.Function, K: int, solver: SolverSettings = solvers.TRACKING) -> ca.Function:
    """Tracking over K knots: Function (reference (2, K) mm, smoothing weight, plane2base (4, 4),
    start (2,), bend (2,), rate (2,), acc (2,), X0 (2, K)) -> X (2, K) rad.

    ``footprint_fn`` is the jet's (theta (2,), plane2base) -> (footprint_mm (2,), dir, jet_length_mm)."""
    opti = ca.Opti()
    X = opti.variable(2, K)  # bends at each knot, rad
    R = opti.parameter(2, K)  # footprint reference, plane coordinates, mm
    wsmooth = opti.parameter()  # weight of the bend second differences, mm^2/rad^2
    plane, start, bend, rate, acc, d2 = _limit_constraints(opti, X, K)
    F, _, _ = footprint_fn.map(K)(X, plane)
    # Squared footprint error (mm^2) plus a small penalty on bend jerkiness.
    opti.minimize(ca.sumsqr(F - R) + wsmooth * ca.sumsqr(d2))
    return bake(opti, "track", [R, wsmooth, plane, start, bend, rate, acc, X], [X], solver.opti_args())


def _fill_density_fn(K: int, C: int) -> ca.Function:
    """(footprints (2, K), dirs (3, K), jet lengths (1, K), mass shares (1, K), cells (2, C),
    tan_half) -> (1, C) density per unit mass at the cells, 1/mm^2.

    One knot's spot on all C samples, summed over the K knots by map's reduction (a compact graph:
    building it is fast and its derivatives are cheap)."""
    tan_half_sym = ca.SX.sym("tan_half")  # tan(alpha) / 2: sigma = jet_length * this
    f, d, s, w = ca.SX.sym("f", 2), ca.SX.sym("d", 3), ca.SX.sym("s"), ca.SX.sym("w")
    cells = ca.SX.sym("cells", 2, C)
    sig = s * tan_half_sym
    one = ca.Function("spot", [f, d, s, w, cells, tan_half_sym],
                      [w * spot_kernel(cells[0, :] - f[0], cells[1, :] - f[1], d[0], d[1], d[2], sig, ca.exp)])
    return one.map("fill_density", "serial", K, [4, 5], [0])


def fill_nlp(footprint_fn: ca.Function, K: int, C: int, solver: SolverSettings = solvers.FILL) -> ca.Function:
    """Fill over K knots and C target samples: Function (cells (2, C) mm, mass shares (1, K),
    cell share, tan_half, overspray weight, smoothing weight, largest footprint step mm,
    plane2base (4, 4), start (2,), bend (2,), rate (2,), acc (2,), X0 (2, K)) -> X (2, K) rad.

    Minimises the squared coefficient of variation of the deposit over the samples plus the
    weighted overspray share (the mass landing off the samples' area)."""
    dens = _fill_density_fn(K, C)
    opti = ca.Opti()
    X = opti.variable(2, K)  # bends at each knot, rad
    cells_p = opti.parameter(2, C)  # target samples inside the ellipse, mm
    wts = opti.parameter(1, K)  # mass per knot share (trapezoid), sums to 1
    cell_area = opti.parameter()  # share of the unit mass one sample stands for: area / C
    tan_half = opti.parameter()  # tan(cone half-angle) / 2
    w_over = opti.parameter()  # weight of the overspray share
    wsmooth = opti.parameter()  # weight of the bend second differences
    step_max = opti.parameter()  # largest footprint move per knot step, mm
    plane, start, bend, rate, acc, d2 = _limit_constraints(opti, X, K)
    F, D, S = footprint_fn.map(K)(X, plane)
    rho = dens(F, D, S, wts, cells_p, tan_half)  # (1, C) density per unit mass, 1/mm^2
    mean = ca.sum2(rho) / C
    cv2 = ca.sumsqr(rho - mean) / C / (mean * mean)
    overspray = 1 - ca.sum2(rho) * cell_area
    dF = F[:, 1:] - F[:, :-1]
    opti.subject_to(ca.sum1(dF * dF) <= step_max**2)  # footprint speed, so knots sample the path
    opti.minimize(cv2 + w_over * overspray + wsmooth * ca.sumsqr(d2))
    return bake(
        opti, "fill", [cells_p, wts, cell_area, tan_half, w_over, wsmooth, step_max,
                       plane, start, bend, rate, acc, X], [X], solver.opti_args())
