"""Canonical insertion scenes with closed-form signed distance (tests share these builders).

Each lumen is a union of straight tubes around a polyline (phantom frame, mm); its signed
distance, positive inside, is max_i (R_i - dist(p, segment_i)): exact for one tube, and exact
away from the junctions for several.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from planner.problems.insertion import Scene


def tube_union_sdf(points_mm: np.ndarray, radii_mm) -> ca.Function:
    """casadi.Function p (3, 1) -> signed distance (1, 1) for tubes around the polyline segments
    ``points_mm`` (P, 3) with radius ``radii_mm`` (P-1,) each; call it with (3, N) to map."""
    p = ca.SX.sym("p", 3)
    vals = []
    for a, b, r in zip(points_mm[:-1], points_mm[1:], np.broadcast_to(radii_mm, (len(points_mm) - 1,))):
        ab = b - a
        t = ca.fmin(1, ca.fmax(0, ca.dot(p - a, ab) / float(ab @ ab)))
        # sqrt(d^2 + 1) instead of d: smooth on the axis (a distance cone has unbounded curvature
        # there), and never larger than the true clearance (0.06 mm low at the wall of an 8 mm tube).
        d = ca.sqrt(ca.sumsqr(p - (a + t * ab)) + 1.0)
        vals.append(r - d)
    out = vals[0]
    for v in vals[1:]:
        out = ca.fmax(out, v)
    return ca.Function("tube_sdf", [p], [out])


def straight_scene(radius_mm: float = 9.0, length_mm: float = 200.0) -> Scene:
    pts = np.array([[0, 0, 0.0], [0, 0, length_mm]])
    E = np.eye(4)
    route = np.linspace(pts[0], pts[1], 50)
    return Scene(E, tube_union_sdf(pts, radius_mm), route, np.full(len(route), radius_mm))


def bent_scene(trachea_mm=100.0, bend_deg=35.0, branch_mm=60.0, r_trachea=8.0, r_branch=5.5, direction=(1.0, 0.0)):
    """A straight trachea along +z, then a branch turning by ``bend_deg`` towards ``direction`` (x, y)."""
    dx, dy = np.asarray(direction, float) / np.linalg.norm(direction)
    b = math.radians(bend_deg)
    p0 = np.array([0, 0, 0.0])
    p1 = np.array([0, 0, trachea_mm])
    p2 = p1 + branch_mm * np.array([dx * math.sin(b), dy * math.sin(b), math.cos(b)])
    pts = np.array([p0, p1, p2])
    route = np.vstack([np.linspace(p0, p1, 40), np.linspace(p1, p2, 30)[1:]])
    radius = np.concatenate([np.full(40, r_trachea), np.full(29, r_branch)])
    return Scene(np.eye(4), tube_union_sdf(pts, [r_trachea, r_branch]), route, radius), pts
