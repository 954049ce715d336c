"""Closest points between points, segments and triangles, vectorised over rows (all mm).

The exact primitives under the collision model, the wall's pseudo-normal sign and the SDF's exact
distances (Ericson, Real-Time Collision Detection, 5.1.5 and 5.1.9).
"""

from __future__ import annotations

import numpy as np

# Region codes of closest_point_on_triangles.
FACE, VERT_A, VERT_B, VERT_C, EDGE_AB, EDGE_BC, EDGE_CA = range(7)


def closest_point_on_triangles(p, a, b, c):
    """Closest points on triangles to points, vectorised (Ericson, Real-Time Collision Detection 5.1.5).

    ``p, a, b, c`` (N, 3) mm. Returns ``(q (N, 3), region (N,) int)`` with region one of
    FACE, VERT_A/B/C, EDGE_AB/BC/CA: the feature of the triangle that contains q.
    """
    p, a, b, c = (np.asarray(x, float) for x in (p, a, b, c))
    ab, ac, ap = b - a, c - a, p - a
    d1 = np.einsum("ij,ij->i", ab, ap)
    d2 = np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3 = np.einsum("ij,ij->i", ab, bp)
    d4 = np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5 = np.einsum("ij,ij->i", ab, cp)
    d6 = np.einsum("ij,ij->i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    n = len(p)
    q = np.empty((n, 3))
    region = np.full(n, -1, dtype=np.int8)
    done = np.zeros(n, bool)

    def put(mask, value, code):
        m = mask & ~done
        q[m] = value[m] if np.ndim(value) == 2 else value
        region[m] = code
        done[m] = True

    put((d1 <= 0) & (d2 <= 0), a, VERT_A)
    put((d3 >= 0) & (d4 <= d3), b, VERT_B)
    put((d6 >= 0) & (d5 <= d6), c, VERT_C)
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.where(d1 - d3 != 0, d1 / (d1 - d3), 0.0)
        put((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + v[:, None] * ab, EDGE_AB)
        w = np.where(d2 - d6 != 0, d2 / (d2 - d6), 0.0)
        put((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + w[:, None] * ac, EDGE_CA)
        w = np.where((d4 - d3) + (d5 - d6) != 0, (d4 - d3) / ((d4 - d3) + (d5 - d6)), 0.0)
        put((va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0), b + w[:, None] * (c - b), EDGE_BC)
        denom = va + vb + vc
        denom = np.where(denom != 0, denom, 1.0)
        v = vb / denom
        w = vc / denom
        put(np.ones(n, bool), a + ab * v[:, None] + ac * w[:, None], FACE)
    return q, region


def closest_segments(p1, q1, p2, q2):
    """Closest points between segments p1->q1 and p2->q2, all (N, 3) (Ericson 5.1.9).

    Returns (c1 (N, 3), c2 (N, 3)): c1 on the first segment, c2 on the second.
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("ij,ij->i", d1, d1)
    e = np.einsum("ij,ij->i", d2, d2)
    f = np.einsum("ij,ij->i", d2, r)
    c = np.einsum("ij,ij->i", d1, r)
    b = np.einsum("ij,ij->i", d1, d2)
    eps = 1e-18
    denom = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(denom > eps, np.clip((b * f - c * e) / np.where(denom > eps, denom, 1.0), 0, 1), 0.0)
        s = np.where(a > eps, s, 0.0)
        t = np.where(e > eps, (b * s + f) / np.where(e > eps, e, 1.0), 0.0)
        # t outside [0, 1]: clamp it and recompute s for the clamped t.
        t_c = np.clip(t, 0.0, 1.0)
        s_c = np.where(a > eps, np.clip((t_c * b - c) / np.where(a > eps, a, 1.0), 0, 1), 0.0)
    redo = (t < 0) | (t > 1)
    s = np.where(redo, s_c, s)
    t = t_c
    return p1 + d1 * s[:, None], p2 + d2 * t[:, None]


def closest_segment_triangle(p0, p1, a, b, c):
    """Closest points between segments p0->p1 and triangles (a, b, c), all (N, 3), exactly.

    The minimum is attained at a segment end point vs the triangle, at the segment vs a triangle
    edge, or (distance 0) where the segment pierces the triangle. Returns (x on segment (N, 3),
    w on triangle (N, 3)).
    """
    cands_x, cands_w = [], []
    for e in (p0, p1):
        w, _ = closest_point_on_triangles(e, a, b, c)
        cands_x.append(e)
        cands_w.append(w)
    for u, v in ((a, b), (b, c), (c, a)):
        x, w = closest_segments(p0, p1, u, v)
        cands_x.append(x)
        cands_w.append(w)
    # Piercing: the segment crosses the triangle's plane inside the triangle.
    nrm = np.cross(b - a, c - a)
    s0 = np.einsum("ij,ij->i", p0 - a, nrm)
    s1 = np.einsum("ij,ij->i", p1 - a, nrm)
    cross = (s0 * s1 < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(cross, s0 / np.where(cross, s0 - s1, 1.0), 0.0)
    hit = p0 + (p1 - p0) * t[:, None]
    w, region = closest_point_on_triangles(hit, a, b, c)
    pierce = cross & (np.linalg.norm(w - hit, axis=1) <= 1e-12 * (1 + np.linalg.norm(hit, axis=1)))
    cands_x.append(np.where(pierce[:, None], hit, p0))
    cands_w.append(np.where(pierce[:, None], hit, cands_w[0]))
    X = np.stack(cands_x)  # (C, N, 3)
    W = np.stack(cands_w)
    k = np.argmin(np.linalg.norm(X - W, axis=2), axis=0)
    i = np.arange(X.shape[1])
    return X[k, i], W[k, i]
