"""Timed footprint references of the sweep, and the paths they follow on the target plane.

A reference is a rest-to-rest move along a polyline (P, 2) mm in plane coordinates (u, v), timed by a
trapezoidal speed law and sampled at equal knot steps: what trace and points modes track, and
what the plain raster and spiral baselines of fill follow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError
from planner.problems.sweep import Ellipse


def timed_polyline(path_mm: np.ndarray, speed: float, accel: float):
    """Time law of a rest-to-rest move along the polyline ``path_mm (P, 2)``: a trapezoidal speed
    profile (a triangle when the path is too short to reach ``speed``).

    Returns ``(duration_s, profile)``; evaluate arclengths with :func:`s_of_t`.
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


def s_of_t(t, prof):
    """Arclength (mm) reached at times ``t`` (s) of a profile from :func:`timed_polyline`."""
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
            dur, prof = timed_polyline(path, speed, accel)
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
            uv[sel] = _interp_path(path, prof[0], s_of_t(t[sel] - t0, prof))
    return Reference(t, uv, float(t[1] - t[0]))


def nearest_boundary_phi(ellipse: Ellipse, start_uv, n_per_loop: int = 720) -> float:
    """The parameter angle (rad) of the boundary point nearest ``start_uv (2,)`` mm, among
    ``n_per_loop`` equally spaced ones: where a trace joins the ellipse."""
    phi = np.linspace(0, 2 * np.pi, n_per_loop, endpoint=False)
    b = ellipse.boundary(phi)
    return float(phi[int(np.argmin(np.linalg.norm(b - np.asarray(start_uv), axis=1)))])


def trace_path(ellipse: Ellipse, loops: int, start_uv, n_per_loop: int = 720) -> np.ndarray:
    """Polyline (P, 2) mm: straight in from ``start_uv`` to the nearest boundary point, then
    ``loops`` times round the ellipse counter-clockwise. (After the jet-off lead-in, ``start_uv``
    is on the boundary already and the straight part has no length.)"""
    phi0 = nearest_boundary_phi(ellipse, start_uv, n_per_loop)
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



def speed_for_duration(path_mm: np.ndarray, duration_s: float, accel: float) -> float:
    """The cruise speed (mm/s) at which the rest-to-rest move along ``path_mm (P, 2)`` lasts
    ``duration_s``: bisection on a log scale between 1e-3 and 1e3 mm/s, 60 steps, returning the
    faster end (the move lasts at most ``duration_s``)."""
    lo, hi = 1e-3, 1e3
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        dur, _ = timed_polyline(path_mm, mid, accel)
        lo, hi = (mid, hi) if dur > duration_s else (lo, mid)
    return hi
