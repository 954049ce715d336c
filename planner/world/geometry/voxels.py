"""The interior of a closed lumen surface on a regular voxel grid, by ray parity along z.

Exact for a closed mesh, vectorised over (triangle, grid column) pairs; the grid is offset by an
irrational fraction of the pitch so no ray runs through a vertex or edge.
"""

from __future__ import annotations

import numpy as np

from planner.core.errors import MeshError


def voxelize_interior(mesh, pitch_mm: float, max_voxels: int = 120_000_000,
                      margin_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Interior of a closed surface on a regular grid by ray parity along +z.

    Returns ``(inside (nx, ny, nz) bool, lo_mm (3,))``: voxel (i, j, k) has its centre at
    ``lo_mm + pitch_mm * (i, j, k)``. Cost ~ faces + voxels; exact for a watertight mesh.
    """
    h = float(pitch_mm)
    b = np.asarray(mesh.bounds, float) + np.array([[-1.0], [1.0]]) * float(margin_mm)
    # Irrational sub-voxel offsets keep rays off vertices and edges of grid-made meshes.
    lo = b[0] - 2 * h + h * np.array([0.1234567, 0.2345671, 0.0])
    shape = (np.ceil((b[1] - lo) / h).astype(int) + 3)
    if int(np.prod(shape)) > max_voxels:
        raise MeshError(f"the mesh needs a {shape[0]}x{shape[1]}x{shape[2]} voxel grid at {h} mm; "
                        "use a coarser pitch or crop the segmentation")
    tri = np.asarray(mesh.triangles, float)
    xy = tri[:, :, :2]
    i0 = np.ceil((xy.min(1) - lo[:2]) / h).astype(np.int64)
    i1 = np.floor((xy.max(1) - lo[:2]) / h).astype(np.int64)
    nx = np.maximum(i1[:, 0] - i0[:, 0] + 1, 0)
    ny = np.maximum(i1[:, 1] - i0[:, 1] + 1, 0)
    cnt = nx * ny
    t = np.repeat(np.arange(len(tri)), cnt)  # one row per (triangle, candidate column) pair
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ix = i0[t, 0] + k // ny[t]
    iy = i0[t, 1] + k % ny[t]
    a, bb, c = tri[t, 0], tri[t, 1], tri[t, 2]
    v0x, v0y = bb[:, 0] - a[:, 0], bb[:, 1] - a[:, 1]
    v1x, v1y = c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
    wx, wy = lo[0] + ix * h - a[:, 0], lo[1] + iy * h - a[:, 1]
    den = v0x * v1y - v1x * v0y
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (wx * v1y - v1x * wy) / den
        v = (v0x * wy - wx * v0y) / den
    with np.errstate(invalid="ignore"):  # NaN from den == 0 is masked by den != 0
        ok = (den != 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
    z = a[ok, 2] + u[ok] * (bb[ok, 2] - a[ok, 2]) + v[ok] * (c[ok, 2] - a[ok, 2])
    kz = np.clip(np.ceil((z - lo[2]) / h).astype(np.int64), 0, shape[2] - 1)
    flat = (ix[ok] * shape[1] + iy[ok]) * shape[2] + kz
    # Each crossing toggles inside/outside for every voxel above it: parity of a running count.
    # Only the parity of each voxel's crossings counts: a uint8 grid, not an int64 bincount.
    uniq, n = np.unique(flat, return_counts=True)
    acc = np.zeros(int(np.prod(shape)), np.uint8)
    acc[uniq[(n & 1) == 1]] = 1
    acc = np.cumsum(acc.reshape(shape), axis=2, dtype=np.uint8)
    acc &= 1
    inside = acc.view(bool)
    return inside, lo
