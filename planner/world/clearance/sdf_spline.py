"""The SDF's tricubic B-spline evaluated in numpy: value, gradient and Hessian of many points in
one vectorised pass.

Why: ``casadi.bspline`` has no SX form, so an NLP that calls it cannot be expanded, and the
solver's exact Hessian would go through the MX B-spline node point by point (measured on the default
phantom's insertion: 13 ms of a 20 ms iteration for 456 body samples). Evaluated here, the value,
gradient and Hessian of all 456 points take about 0.4 ms, and agree with ``casadi.bspline`` to
rounding (tests/test_sdf.py); the optimisers use them through a Taylor model
(:mod:`planner.problems.taylor_nlp`).

The spline: coefficients ``c (nx, ny, nz)`` on nodes ``origin + h * (i, j, k)`` (control points
prefiltered by ``scipy.ndimage.spline_filter``), uniform cubic B-splines centred on the nodes, so
``s(p) = sum_ijk c_ijk B((px - ox) / h - i) B(..) B(..)``, the spline ``casadi.bspline`` builds
from the same coefficients and knots ``origin + h * (i - 2)``. Points must lie in the valid domain
(nodes 1 .. n-2; :class:`planner.world.clearance.sdf.SmoothSDF` clamps them).
"""

from __future__ import annotations

import numpy as np


def _weights(f: np.ndarray):
    """Cubic B-spline weights of the four nodes around fractional positions ``f`` (..., ) in [0, 1]
    and their first and second derivatives in f: three arrays (..., 4)."""
    g = 1.0 - f
    f2 = f * f
    f3 = f2 * f
    w = np.stack([g * g * g / 6, (3 * f3 - 6 * f2 + 4) / 6, (-3 * f3 + 3 * f2 + 3 * f + 1) / 6, f3 / 6], axis=-1)
    dw = np.stack([-0.5 * g * g, 1.5 * f2 - 2 * f, -1.5 * f2 + f + 0.5, 0.5 * f2], axis=-1)
    d2w = np.stack([g, 3 * f - 2, 1 - 3 * f, f], axis=-1)
    return w, dw, d2w


class Tricubic:
    """The tricubic B-spline of coefficients ``coeffs (nx, ny, nz)`` on a grid of spacing
    ``spacing_mm`` whose node (0, 0, 0) is at ``origin_mm (3,)``: :meth:`evaluate` gives value,
    gradient (mm/mm) and Hessian (1/mm) of points (M, 3) in the valid domain."""

    def __init__(self, coeffs: np.ndarray, origin_mm: np.ndarray, spacing_mm: float):
        self.flat = np.ascontiguousarray(coeffs, dtype=np.float64).ravel()
        self.n = np.array(np.shape(coeffs), dtype=np.int64)
        self.origin_mm = np.asarray(origin_mm, float)
        self.h = float(spacing_mm)
        a = np.arange(4)
        # Flat offsets of the 4 x 4 x 4 nodes around a cell (C order), from its lowest corner.
        self._offsets = ((a[:, None, None] * self.n[1] + a[None, :, None]) * self.n[2] + a[None, None, :]).ravel()

    def _cells(self, P: np.ndarray):
        """(coefficients (M, 4, 4, 4) around each point, fractional position (M, 3) in its cell)."""
        u = (P - self.origin_mm) / self.h
        i0 = np.clip(np.floor(u).astype(np.int64), 1, self.n - 3)
        f = u - i0
        base = ((i0[:, 0] - 1) * self.n[1] + (i0[:, 1] - 1)) * self.n[2] + (i0[:, 2] - 1)
        return self.flat[base[:, None] + self._offsets[None, :]].reshape(-1, 4, 4, 4), f

    def value(self, points_mm: np.ndarray) -> np.ndarray:
        """(M,) spline value at points (M, 3)."""
        G, f = self._cells(np.asarray(points_mm, float).reshape(-1, 3))
        w, _, _ = _weights(f)
        m = len(G)
        A = np.matmul(G.reshape(m, 16, 4), w[:, 2, :, None]).reshape(m, 4, 4)  # z contracted
        B = np.matmul(A, w[:, 1, :, None]).reshape(m, 4)  # y
        return np.einsum("ma,ma->m", B, w[:, 0])  # x

    def evaluate(self, points_mm: np.ndarray):
        """(value (M,), gradient (M, 3), Hessian (M, 3, 3)) at points (M, 3)."""
        G, f = self._cells(np.asarray(points_mm, float).reshape(-1, 3))
        w, dw, d2w = _weights(f)
        m = len(G)
        # Per axis the weights of derivative order 0, 1, 2 as columns: (M, 4 nodes, 3 orders).
        W = np.stack([w, dw, d2w], axis=-1)  # (M, 3 axes, 4, 3)
        A = np.matmul(G.reshape(m, 16, 4), W[:, 2])  # (M, 16 = x, y nodes, 3 z orders)
        A = A.reshape(m, 4, 4, 3).transpose(0, 1, 3, 2)  # (M, x, z order, y)
        B = np.matmul(A, W[:, 1][:, None])  # (M, x, z order, y order)
        C = np.matmul(W[:, 0].transpose(0, 2, 1), B.reshape(m, 4, 9)).reshape(m, 3, 3, 3)  # [m, x o, z o, y o]
        s = 1.0 / self.h
        grad = np.stack([C[:, 1, 0, 0], C[:, 0, 0, 1], C[:, 0, 1, 0]], axis=1) * s
        H = np.empty((m, 3, 3))
        H[:, 0, 0], H[:, 1, 1], H[:, 2, 2] = C[:, 2, 0, 0], C[:, 0, 0, 2], C[:, 0, 2, 0]
        H[:, 0, 1] = H[:, 1, 0] = C[:, 1, 0, 1]
        H[:, 0, 2] = H[:, 2, 0] = C[:, 1, 1, 0]
        H[:, 1, 2] = H[:, 2, 1] = C[:, 0, 1, 1]
        return C[:, 0, 0, 0], grad, H * (s * s)
