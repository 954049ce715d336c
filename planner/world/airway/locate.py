"""Which branch is this point in? The query behind ``espin phantom info --locate`` and the
landmark tests.

A point is in the branch whose centreline segment is nearest, with the junctions respected:
every branch is a tube of its measured radius around its centreline, and when the point lies
inside one or more of these tubes (near a junction the parent's and the children's overlap) the
branch it is deepest in (the smallest distance / radius) holds it; outside every tube, the
nearest centreline does. Whether the point is inside the lumen at all is the lumen surface's
answer (a point outside it says so). Points and distances in mm, in the phantom frame (the
file's own coordinates: what a CT viewer shows for a label map, the mesh's for a surface).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError


@dataclass(frozen=True)
class Located:
    """Where one point is in the tree."""

    point_mm: np.ndarray
    """(3,) the point asked, phantom frame, mm."""
    branch: str
    """The name of the branch holding it."""
    confidence: float
    """That name's confidence, 0..1."""
    confidence_level: str
    """'high', 'medium' or 'low'."""
    distance_to_centreline_mm: float
    """Distance from the point to that branch's centreline, mm."""
    radius_mm: float
    """The branch's lumen radius at the nearest centreline point, mm."""
    inside_lumen: bool
    """Whether the point lies inside the lumen surface."""

    def to_dict(self) -> dict:
        return {"point_mm": [round(float(v), 3) for v in self.point_mm], "branch": self.branch,
                "confidence": round(float(self.confidence), 3), "confidence_level": self.confidence_level,
                "distance_to_centreline_mm": round(float(self.distance_to_centreline_mm), 3),
                "radius_mm": round(float(self.radius_mm), 3), "inside_lumen": bool(self.inside_lumen)}


def nearest_on_polyline(p: np.ndarray, poly: np.ndarray) -> tuple[float, int, float]:
    """(distance mm, segment index i, fraction t in 0..1 along poly[i] -> poly[i + 1]) of the
    point of the polyline ``poly`` (M, 3) nearest the point ``p`` (3,)."""
    if len(poly) < 2:
        return float(np.linalg.norm(p - poly[0])), 0, 0.0
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("mk,mk->m", p - a, ab) / np.maximum((ab * ab).sum(1), 1e-18), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
    i = int(np.argmin(d))
    return float(d[i]), i, float(t[i])


def tube_distances(tree, p: np.ndarray) -> list[tuple[float, float, object]]:
    """[(distance to the centreline mm, radius there mm, Branch)] of every branch for point ``p``."""
    out = []
    for b in tree.branches:
        d, i, t = nearest_on_polyline(p, b.points_mm)
        r = float(b.radius_mm[i] if len(b.radius_mm) < 2 else (1 - t) * b.radius_mm[i] + t * b.radius_mm[i + 1])
        out.append((d, max(r, 1e-6), b))
    return out


def branch_at(tree, point_mm) -> tuple[object, float, float]:
    """(Branch, distance to its centreline mm, its radius there mm) holding ``point_mm`` (3,):
    the tube it is deepest in, else the nearest centreline."""
    p = np.asarray(point_mm, float)
    cands = tube_distances(tree, p)
    inside = [c for c in cands if c[0] <= c[1]]
    d, r, b = min(inside, key=lambda c: c[0] / c[1]) if inside else min(cands, key=lambda c: c[0])
    return b, d, r


def locate(phantom, points_mm) -> list[Located]:
    """Where each of ``points_mm`` (N, 3), phantom frame, mm, is in ``phantom``'s tree."""
    pts = np.atleast_2d(np.asarray(points_mm, float))
    inside = phantom.mesh.contains(pts) if len(pts) else np.zeros(0, bool)
    out = []
    for p, ins in zip(pts, inside):
        b, d, r = branch_at(phantom.tree, p)
        out.append(Located(point_mm=p, branch=b.name, confidence=float(b.name_confidence),
                           confidence_level=b.confidence_level, distance_to_centreline_mm=d, radius_mm=r,
                           inside_lumen=bool(ins)))
    return out


def parse_point(text: str) -> np.ndarray:
    """``X,Y,Z`` (mm) as (3,); ConfigError saying what is wrong."""
    try:
        p = np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ConfigError(f"--locate {text!r}: a point is three numbers X,Y,Z in mm, e.g. --locate=-12.5,130,-140") \
            from None
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ConfigError(f"--locate {text!r}: a point is three finite numbers X,Y,Z in mm, e.g. --locate=-12.5,130,-140")
    return p
