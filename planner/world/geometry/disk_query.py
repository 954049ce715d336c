"""Points near a plane within a ball, found through a uniform grid of cells: the faces a ray fan
in a cross-section plane can hit, the faces a cap lies in.

A KD-tree ball query returns every point of the ball, of which a thin slab keeps a few percent
(a 27 mm ball around a trachea section holds 25k faces of a 350k-face mesh, its 1 mm slab about
one thousand). Here only the cells that the slab and the ball both cut are read, then each point is
tested exactly. Points and distances in mm.
"""

from __future__ import annotations

import numpy as np

MAX_CELLS = 8_000_000
"""The grid's cell size grows until it has at most this many cells (its offsets table is int64)."""


class DiskQuery:
    """The points ``points`` (N, 3) sorted into cubic cells of side ``cell_mm`` (at least; larger
    when the grid would pass :data:`MAX_CELLS`)."""

    def __init__(self, points: np.ndarray, cell_mm: float):
        self.points = np.asarray(points, float)
        lo = self.points.min(0) if len(self.points) else np.zeros(3)
        span = (self.points.max(0) - lo) if len(self.points) else np.zeros(3)
        c = float(cell_mm)
        while np.prod(np.floor(span / c) + 1) > MAX_CELLS:
            c *= 1.5
        self.cell_mm, self.lo = c, lo
        self.shape = (np.floor(span / c) + 1).astype(np.int64)
        key = self._key(np.floor((self.points - lo) / c).astype(np.int64))
        self.order = np.argsort(key, kind="stable")
        self.offsets = np.searchsorted(key[self.order], np.arange(int(np.prod(self.shape)) + 1))

    def _key(self, ijk: np.ndarray) -> np.ndarray:
        return (ijk[..., 0] * self.shape[1] + ijk[..., 1]) * self.shape[2] + ijk[..., 2]

    def in_disk(self, origin: np.ndarray, normal: np.ndarray, radius_mm: float, half_mm: float) -> np.ndarray:
        """Indices (sorted) of the points within ``radius_mm`` of ``origin`` (3,) and within
        ``half_mm`` of the plane through it normal to the unit ``normal`` (3,)."""
        o = np.asarray(origin, float)
        c = self.cell_mm
        i0 = np.maximum(np.floor((o - radius_mm - self.lo) / c).astype(np.int64), 0)
        i1 = np.minimum(np.floor((o + radius_mm - self.lo) / c).astype(np.int64), self.shape - 1)
        if np.any(i1 < i0):
            return np.zeros(0, np.int64)
        ax = [np.arange(a, b + 1) for a, b in zip(i0, i1)]
        ijk = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
        rel = self.lo + (ijk + 0.5) * c - o
        half_diag = 0.5 * np.sqrt(3.0) * c
        cut = (np.abs(rel @ normal) <= half_mm + half_diag) & (np.einsum("ij,ij->i", rel, rel)
                                                               <= (radius_mm + half_diag) ** 2)
        key = self._key(ijk[cut])
        start, stop = self.offsets[key], self.offsets[key + 1]
        n = stop - start
        if not n.sum():
            return np.zeros(0, np.int64)
        run = np.repeat(start - np.cumsum(n) + n, n) + np.arange(int(n.sum()))
        idx = self.order[run]
        d = self.points[idx] - o
        keep = (np.einsum("ij,ij->i", d, d) <= radius_mm * radius_mm) & (np.abs(d @ normal) <= half_mm)
        return np.sort(idx[keep])
