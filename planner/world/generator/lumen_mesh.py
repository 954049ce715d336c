"""The lumen of a drawn airway tree as one smooth, watertight surface.

Each branch is a chain of round cones along its centreline; the tubes are joined by a polynomial
smooth minimum of their signed distances (which rounds each carina like real tissue), the trachea
and the distal ends are cut by planes (flat caps, like a 3D Slicer export) and the zero level set
is meshed by marching cubes (scikit-image). All in mm.
"""

from __future__ import annotations

import numpy as np
import trimesh
from skimage.measure import marching_cubes

from planner.world.generator.anatomy import DrawnBranch
from planner.world.geometry.polyline import unit


def _tube_sdf(p: np.ndarray, pts: np.ndarray, rad: np.ndarray) -> np.ndarray:
    """Signed distance (N,) of points p (N, 3) to a chain of round cones through ``pts`` (M, 3)
    with radii ``rad`` (M,) (negative inside; exact enough near the surface for small tapers)."""
    out = np.full(len(p), np.inf)
    # A handful of chords is plenty: the branches bend by a few per cent of their length.
    idx = np.unique(np.linspace(0, len(pts) - 1, min(len(pts), 7)).round().astype(int))
    for i0, i1 in zip(idx[:-1], idx[1:]):
        a, b = pts[i0], pts[i1]
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - (rad[i0] + t * (rad[i1] - rad[i0]))
        np.minimum(out, d, out=out)
    return out


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (Quilez): equals min(a, b) where |a - b| >= k."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def sdf_grid(branches: list[DrawnBranch], pitch_mm: float, blend: float):
    """Sample the lumen's signed distance (negative inside) on a regular grid of spacing
    ``pitch_mm``, each child joined to the rest by a smooth union ``blend`` x its radius wide.
    Returns (sdf (nx, ny, nz), lo (3,) mm: the position of node (0, 0, 0))."""
    h = float(pitch_mm)
    all_pts = np.vstack([b.points_mm for b in branches])
    rmax = max(float(b.radius_mm.max()) for b in branches)
    lo = all_pts.min(0) - rmax - 3 * h
    hi = all_pts.max(0) + rmax + 3 * h
    shape = tuple(int(n) for n in np.ceil((hi - lo) / h).astype(int) + 1)
    sdf = np.full(shape, 1e3, dtype=np.float64)
    for br in branches:
        pts, rad = br.points_mm, br.radius_mm
        k = float(blend) * float(rad.min())
        margin = float(rad.max()) + k + 2 * h
        i0 = np.maximum(np.floor((pts.min(0) - margin - lo) / h).astype(int), 0)
        i1 = np.minimum(np.ceil((pts.max(0) + margin - lo) / h).astype(int) + 1, shape)
        ax = [lo[i] + h * np.arange(i0[i], i1[i]) for i in range(3)]
        X, Y, Z = np.meshgrid(*ax, indexing="ij")
        p = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
        if br.parent is None:
            # The trachea continues above its cut: extend the tube, then cut it with the cap plane.
            ext = pts[0] - 2 * rad[0] * br.direction
            d = _tube_sdf(p, np.vstack([ext, pts]), np.concatenate([[rad[0]], rad]))
            d = np.maximum(d, (pts[0] - p) @ unit(pts[1] - pts[0]))
        else:
            d = _tube_sdf(p, pts, rad)
        if not br.children:
            # Distal segmentation cut: a flat cap at the tip, perpendicular to the end tangent.
            d = np.maximum(d, (p - pts[-1]) @ unit(pts[-1] - pts[-2]))
        block = sdf[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
        block[...] = _smin(block.ravel(), d, k if br.parent is not None else 0.0).reshape(block.shape)
    return sdf, lo


def mesh_from_sdf(sdf: np.ndarray, lo: np.ndarray, h: float) -> trimesh.Trimesh:
    """The zero level set of ``sdf`` (grid spacing ``h``, node 0 at ``lo``) by marching cubes:
    a closed trimesh.Trimesh with outward normals, mm."""
    verts, faces, _n, _v = marching_cubes(sdf, level=0.0, spacing=(h, h, h))
    mesh = trimesh.Trimesh(verts + lo, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()  # marching cubes' winding depends on the sign convention: make normals outward
    return mesh
