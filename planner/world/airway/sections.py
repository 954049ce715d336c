"""Cross-sections of the lumen along a centreline: rays cast in the normal plane re-centre the
centreline and measure its radius (the tree's radii; built on :meth:`Wall.cast`)."""

from __future__ import annotations

import math

import numpy as np

from planner.world.geometry.polyline import arclength
from planner.world.geometry.wall import Wall


def cross_sections(wall: Wall, pts: np.ndarray, step_mm: float = 1.0, pairs: int = 3):
    """Re-centre a centreline and measure its lumen radius from rays cast perpendicular to it.

    At points about ``step_mm`` apart, ``pairs`` pairs of opposite rays in the normal plane hit
    the wall at d+ and d-: the half chord (d+ + d-) / 2 is the local radius (first-order blind to
    an off-centre start) and (d+ - d-) / 2 along each ray is how far the centre is off. Returns
    (points_mm (M, 3) re-centred, radius_mm (M,) median half chord), interpolated in between.
    """
    M = len(pts)
    if M < 2:
        d = wall.vertex_distance(pts)
        return pts, d
    tang = np.gradient(pts, axis=0)
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
    s = arclength(pts)
    idx = np.unique(np.round(np.linspace(0, M - 1, max(2, int(math.ceil(s[-1] / step_mm)) + 1))).astype(int))
    t = tang[idx]
    dirs = _normal_rays(t, pairs)  # (n, pairs, 3)
    D = np.concatenate([dirs, -dirs], axis=1)  # (n, 2 * pairs, 3)
    near = wall.vertex_distance(pts[idx])
    # near a cap the nearest wall is the cap itself: reach for the side walls anyway
    near = np.maximum(near, np.median(near))
    dist = np.stack([wall.cast(pts[i], D[j], 3.0 * near[j] + 2.0, t[j]) for j, i in enumerate(idx)])
    dist = dist.reshape(len(idx), 2, pairs)
    with np.errstate(invalid="ignore"):  # inf - inf where both rays escaped: masked below
        half = 0.5 * (dist[:, 0] + dist[:, 1])
        off = 0.5 * (dist[:, 0] - dist[:, 1])
    finite = np.all(np.isfinite(dist), axis=(1, 2))
    rad = np.where(finite, np.median(np.where(np.isfinite(half), half, 0), axis=1), np.nan)
    shift = (2.0 / pairs) * np.einsum("np,npk->nk", np.where(np.isfinite(off), off, 0), dirs)
    # Near junctions a ray escapes into a child branch: do not trust big shifts there.
    bad = ~finite | (np.linalg.norm(shift, axis=1) > 0.5 * np.nan_to_num(rad, nan=0.0))
    shift[bad] = 0.0
    if np.all(np.isnan(rad)):
        return pts, wall.vertex_distance(pts)
    ok = ~np.isnan(rad)
    r_all = np.interp(s, s[idx][ok], rad[ok])
    sh = np.column_stack([np.interp(s, s[idx], shift[:, k]) for k in range(3)])
    return pts + sh, r_all


def _normal_rays(tangents: np.ndarray, pairs: int) -> np.ndarray:
    """(n, pairs, 3) unit directions at angles pi * k / pairs in the planes normal to the unit
    ``tangents`` (n, 3)."""
    t = tangents
    a = np.where(np.abs(t[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    u = np.cross(t, a)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(t, u)
    ang = np.pi * np.arange(pairs) / pairs
    return np.cos(ang)[None, :, None] * u[:, None] + np.sin(ang)[None, :, None] * v[:, None]
