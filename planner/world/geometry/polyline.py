"""Vectors and polylines of the world layer: unit vectors, arc length, smoothing, resampling and
the distance of points to a polyline. Points are (M, 3) in mm, in whatever frame the caller uses.
"""

from __future__ import annotations

import math

import numpy as np


def unit(v) -> np.ndarray:
    """``v`` (3,) scaled to length 1; a zero vector is returned unchanged."""
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def arclength(points: np.ndarray) -> np.ndarray:
    """(M,) cumulative arc length along ``points`` (M, 3), starting at 0, mm."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])


def path_length(points: np.ndarray) -> float:
    """Total arc length of ``points`` (M, 3), mm."""
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def chord_turn_deg(before: np.ndarray, after: np.ndarray, reach_mm: float) -> float:
    """How far a path turns where ``before`` (M, 3) ends and ``after`` (K, 3) begins (at the same
    point): the angle between the chord over the last ``reach_mm`` of ``before`` and the chord
    over the first ``reach_mm`` of ``after`` (each the whole path when shorter), deg; 180 for a
    path of no length."""
    j = np.asarray(before[-1], float)
    back = before[np.linalg.norm(before - j, axis=1) >= reach_mm]
    ahead = after[np.linalg.norm(after - j, axis=1) >= reach_mm]
    a = j - (back[-1] if len(back) else before[0])
    b = (ahead[0] if len(ahead) else after[-1]) - j
    if np.linalg.norm(a) < 1e-9 or np.linalg.norm(b) < 1e-9:
        return 180.0
    return math.degrees(math.acos(float(np.clip(unit(a) @ unit(b), -1.0, 1.0))))


def smooth(p: np.ndarray, window: int) -> np.ndarray:
    """Moving average along a path (M, 3), end points kept fixed, window shrinking at the ends."""
    if window <= 1 or len(p) < 3:
        return p
    out = p.copy()
    half = window // 2
    for i in range(1, len(p) - 1):
        r = min(half, i, len(p) - 1 - i)
        out[i] = p[i - r:i + r + 1].mean(0)
    return out


def resample(p: np.ndarray, step: float) -> np.ndarray:
    """``p`` (M, 3) at equal arc-length steps of at most ``step`` mm, both ends kept."""
    s = arclength(p)
    if s[-1] < 1e-9:
        return p[:1]
    n = max(2, int(math.ceil(s[-1] / step)) + 1)
    t = np.linspace(0, s[-1], n)
    return np.column_stack([np.interp(t, s, p[:, i]) for i in range(3)])


def polyline_distance(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance (N,) from points p (N, 3) to the polyline poly (M, 3)."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    L2 = np.maximum((ab * ab).sum(1), 1e-18)
    t = np.clip(np.einsum("nmk,mk->nm", p[:, None, :] - a[None], ab) / L2, 0, 1)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - q, axis=2).min(1)
