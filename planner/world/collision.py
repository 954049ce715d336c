"""Exact signed clearance of the robot body (capsules) to the lumen wall, with FCL.

Signed clearance of a capsule (axis segment ``p0 -> p1``, radius ``r``) is ``s(axis) - r`` where
``s`` is the signed distance of the axis segment to the wall: positive when the segment lies inside
the lumen, negative when it lies outside, 0 when it crosses the wall. So clearance is the gap between
the capsule surface and the wall when positive, minus the penetration depth of a capsule whose axis
is still inside, and at most ``-r`` once the axis reaches the wall.

How it is computed, and why this way (python-fcl pitfalls, DESIGN.md):

- The wall (lumen surface without the entry cap) is one FCL ``BVHModel`` (OBB-RSS tree).
- Each capsule is queried as its *axis*: an ``fcl.Capsule`` of radius 0 (a segment) against the
  BVH, with a fresh ``DistanceResult`` per query and ``enable_signed_distance`` on. The radius is
  subtracted afterwards. Capsule-vs-mesh distance is reliable while they are apart; penetration
  depth of a mesh is not, and a radius-0 axis is only ever "touching" the wall when it crosses it.
- python-fcl returns ``nearest_points`` in the BVH-first order whatever the argument order, so
  we never rely on the order: the wall witness is the nearest point on the reported triangle,
  recomputed exactly here, and the axis witness is the nearest point of the segment to it.
- The sign comes from the angle-weighted pseudo-normal (Baerentzen & Aanaes 2005) of the wall
  feature (face, edge or vertex) nearest to the axis witness: for a closed, outward-oriented
  surface, ``dot(x - w, n) < 0`` exactly when x is inside. FCL cannot tell inside from outside of
  a triangle soup by itself.

Witness points: ``body_mm`` on the capsule surface and ``wall_mm`` on the wall, with
``||body_mm - wall_mm|| = |clearance_mm|`` by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np
import trimesh

from planner.core.errors import MeshError
from planner.model.body import Capsules

CHECKER = f"python-fcl {getattr(fcl, '__version__', '?')} capsule-axis vs BVH, pseudo-normal sign"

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


def closest_point_on_segments(p, a, b):
    """Closest points on segments a->b to points p, all (N, 3). Returns (q (N, 3), t (N,) in [0, 1])."""
    ab = b - a
    L2 = np.einsum("ij,ij->i", ab, ab)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(L2 > 0, np.einsum("ij,ij->i", p - a, ab) / np.where(L2 > 0, L2, 1.0), 0.0)
    t = np.clip(t, 0.0, 1.0)
    return a + ab * t[:, None], t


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


class WallGeometry:
    """Triangles of the wall with outward angle-weighted pseudo-normals (for the inside/outside sign).

    ``vertices_mm`` (V, 3), ``faces`` (F, 3); ``face_normals`` (F, 3), ``edge_normals`` (F, 3, 3)
    for the face edges ab, bc, ca, ``vertex_normals`` (V, 3), all unit and pointing out of the lumen.
    """

    def __init__(self, wall: trimesh.Trimesh):
        self.vertices_mm = np.asarray(wall.vertices, float)
        self.faces = np.asarray(wall.faces, np.int64)
        fn = np.asarray(wall.face_normals, float)
        self.face_normals = fn
        # Angle-weighted vertex pseudo-normals.
        angles = np.asarray(wall.face_angles, float)
        vn = np.zeros_like(self.vertices_mm)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], fn * angles[:, k : k + 1])
        self.vertex_normals = _unit(vn)
        # Edge pseudo-normals: sum of the normals of the faces sharing the edge. trimesh orders a
        # face's edges (v0, v1), (v1, v2), (v2, v0) = ab, bc, ca.
        fue = np.asarray(wall.faces_unique_edges, np.int64)
        en = np.zeros((len(wall.edges_unique), 3))
        for k in range(3):
            np.add.at(en, fue[:, k], fn)
        self.edge_normals = _unit(en)[fue]  # (F, 3, 3)

    def triangles(self, tri: np.ndarray):
        v = self.vertices_mm[self.faces[tri]]
        return v[:, 0], v[:, 1], v[:, 2]

    def closest(self, points_mm: np.ndarray, tri: np.ndarray):
        """Closest points (N, 3) on triangles ``tri`` (N,) to ``points_mm`` (N, 3) and the outward
        pseudo-normal (N, 3) of the feature that contains each."""
        a, b, c = self.triangles(tri)
        q, region = closest_point_on_triangles(points_mm, a, b, c)
        n = self.face_normals[tri].copy()
        for code, k in ((VERT_A, 0), (VERT_B, 1), (VERT_C, 2)):
            m = region == code
            n[m] = self.vertex_normals[self.faces[tri[m], k]]
        for code, k in ((EDGE_AB, 0), (EDGE_BC, 1), (EDGE_CA, 2)):
            m = region == code
            n[m] = self.edge_normals[tri[m], k]
        return q, n


def _unit(v):
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _rotation_z_to(u: np.ndarray) -> np.ndarray:
    """(N, 3, 3) rotations taking +z to the unit vectors ``u`` (N, 3) (Rodrigues; any for -z)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, u)
    c = u[:, 2]
    R = np.repeat(np.eye(3)[None], len(u), axis=0)
    K = np.zeros((len(u), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 0] = -v[:, 2], v[:, 1], v[:, 2]
    K[:, 1, 2], K[:, 2, 0], K[:, 2, 1] = -v[:, 0], -v[:, 1], v[:, 0]
    ok = c > -1 + 1e-12
    f = np.where(ok, 1.0 / (1.0 + np.where(ok, c, 0.0)), 0.0)
    R = R + K + (K @ K) * f[:, None, None]
    R[~ok] = np.diag([1.0, -1.0, -1.0])
    return R


@dataclass(frozen=True)
class Clearance:
    """Signed clearance of capsules to the wall (leading shape ``B`` = () or (K,), M capsules)."""

    clearance_mm: np.ndarray
    """(*B, M) signed clearance, positive inside the lumen; +inf for inactive capsules."""
    body_mm: np.ndarray
    """(*B, M, 3) witness on the capsule surface (phantom frame); NaN for inactive capsules."""
    wall_mm: np.ndarray
    """(*B, M, 3) witness on the wall; NaN for inactive capsules."""
    triangle: np.ndarray
    """(*B, M) index into ``CollisionModel.wall.faces`` of the triangle nearest to the capsule
    axis; -1 if inactive."""
    parts: tuple[str, ...]
    """(M,) body part of each capsule."""

    def argmin(self):
        """Index tuple of the smallest clearance (flat over configurations and capsules)."""
        return np.unravel_index(int(np.argmin(self.clearance_mm)), self.clearance_mm.shape)

    @property
    def min_clearance_mm(self) -> float:
        return float(np.min(self.clearance_mm))


class CollisionModel:
    """FCL model of one lumen wall. Queries take and return phantom-frame millimetres.

    ``wall``: the lumen surface without the entry cap (trimesh, mm). ``lumen``: the closed lumen
    (optional) used only to orient the wall's normals outwards; without it the wall's normals are
    taken as they are (oriented outwards when the wall is watertight and of negative volume).
    """

    def __init__(self, wall: trimesh.Trimesh, lumen: trimesh.Trimesh | None = None):
        if wall is None or len(wall.faces) == 0:
            raise MeshError("collision model: the wall mesh has no triangles; pass the lumen surface of a phantom")
        wall = trimesh.Trimesh(np.asarray(wall.vertices, float), np.asarray(wall.faces), process=False)
        # Shared vertices are what make edge and vertex pseudo-normals (the sign) correct: a
        # duplicated vertex turns its edges into boundary edges with a one-sided normal.
        wall.merge_vertices()
        # Zero-area faces have no normal to give a sign; their edges belong to real faces too.
        keep = wall.nondegenerate_faces()
        if not keep.all():
            wall.update_faces(keep)
            wall.remove_unreferenced_vertices()
        if len(wall.faces) == 0:
            raise MeshError("collision model: every wall triangle is degenerate (zero area); check the mesh units and export")
        ref = lumen if lumen is not None else (wall if wall.is_watertight else None)
        if ref is not None and _signed_volume(ref) < 0:
            wall.invert()
        self.wall = wall
        self.geometry = WallGeometry(wall)
        self._bvh = fcl.BVHModel()
        self._bvh.beginModel(len(wall.vertices), len(wall.faces))
        self._bvh.addSubModel(self.geometry.vertices_mm, self.geometry.faces)
        self._bvh.endModel()
        self._wall_obj = fcl.CollisionObject(self._bvh, fcl.Transform())
        self._request = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
        self.entry2phantom: np.ndarray | None = None
        """(4, 4) entry frame when known (from_phantom): the smooth SDF mirrors the field across
        the entry plane, where the wall has its opening."""
        self.queries = 0
        """Number of FCL distance queries made so far (for benchmarks)."""

    @classmethod
    def from_phantom(cls, phantom) -> CollisionModel:
        """From a ``planner.world.phantom.Phantom`` (uses ``.wall`` and the closed ``.mesh``)."""
        model = cls(phantom.wall, getattr(phantom, "mesh", None))
        entry = getattr(phantom, "entry", None)
        if entry is not None:
            from planner.model.kinematics import entry_frame

            model.entry2phantom = entry_frame(entry.origin_mm, entry.axis)
        return model

    # ---- core query --------------------------------------------------------------------
    def _axis_query(self, p0: np.ndarray, p1: np.ndarray):
        """FCL distance of segments p0->p1 (N, 3) to the wall: (triangle (N,), distance (N,))."""
        n = len(p0)
        d = p1 - p0
        L = np.linalg.norm(d, axis=1)
        u = np.where(L[:, None] > 1e-12, d / np.where(L > 1e-12, L, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
        R = _rotation_z_to(u)
        centre = 0.5 * (p0 + p1)
        tri = np.empty(n, np.int64)
        dist = np.empty(n)
        point = fcl.Sphere(0.0)
        for i in range(n):
            geom = fcl.Capsule(0.0, float(L[i])) if L[i] > 1e-9 else point
            obj = fcl.CollisionObject(geom, fcl.Transform(R[i], centre[i]))
            res = fcl.DistanceResult()  # fresh per query: FCL keeps the minimum across calls
            dist[i] = fcl.distance(obj, self._wall_obj, self._request, res)
            tri[i] = res.b1 if res.b1 >= 0 else res.b2
            if tri[i] < 0:  # never seen; indexing with -1 would silently use the last triangle
                raise RuntimeError(f"FCL returned no wall triangle for query {i} (b1={res.b1}, b2={res.b2})")
        self.queries += n
        return tri, dist

    def segment_signed_distance(self, p0_mm: np.ndarray, p1_mm: np.ndarray):
        """Signed distance of segments (N, 3)->(N, 3) to the wall, positive inside the lumen.

        Returns ``(sd_mm (N,), axis_mm (N, 3), wall_mm (N, 3), normal (N, 3), triangle (N,))``:
        the witness on each segment, on the wall, and the wall's outward pseudo-normal there.
        """
        p0 = np.asarray(p0_mm, float).reshape(-1, 3)
        p1 = np.asarray(p1_mm, float).reshape(-1, 3)
        tri, _ = self._axis_query(p0, p1)
        # FCL's BVH finds the nearest triangle; the closest pair segment <-> that triangle is then
        # computed exactly here (GJK witnesses are only ~1e-6 accurate, and python-fcl's
        # nearest_points order does not follow the argument order).
        a, b, c = self.geometry.triangles(tri)
        x, _ = closest_segment_triangle(p0, p1, a, b, c)
        w, n = self.geometry.closest(x, tri)
        gap = x - w
        dist = np.linalg.norm(gap, axis=1)
        side = np.einsum("ij,ij->i", gap, n)
        sd = np.where(side <= 0, dist, -dist)
        return sd, x, w, n, tri

    def clearance(self, caps: Capsules) -> Clearance:
        """Signed clearance of every active capsule of ``caps`` (one configuration or a batch)."""
        shape = caps.radius_mm.shape
        p0 = caps.p0_mm.reshape(-1, 3)
        p1 = caps.p1_mm.reshape(-1, 3)
        r = caps.radius_mm.reshape(-1)
        act = caps.active.reshape(-1)
        out_c = np.full(len(r), np.inf)
        out_b = np.full((len(r), 3), np.nan)
        out_w = np.full((len(r), 3), np.nan)
        out_t = np.full(len(r), -1, np.int64)
        idx = np.flatnonzero(act)
        if len(idx):
            sd, x, w, n, tri = self.segment_signed_distance(p0[idx], p1[idx])
            gap = x - w
            dist = np.linalg.norm(gap, axis=1)
            # Unit vector from the wall witness towards the axis witness; across the wall (dist 0)
            # the outward normal says where "out" is.
            u = np.where(dist[:, None] > 1e-12, gap / np.where(dist > 1e-12, dist, 1.0)[:, None], -n)
            inside = sd >= 0
            # Body witness: the capsule surface point nearest the wall for an axis inside (towards
            # the wall), the farthest-in point for an axis outside (so |body - wall| = |clearance|).
            body = np.where(inside[:, None], x - r[idx, None] * u, x + r[idx, None] * u)
            out_c[idx] = sd - r[idx]
            out_b[idx], out_w[idx], out_t[idx] = body, w, tri
        return Clearance(
            out_c.reshape(shape), out_b.reshape(shape + (3,)), out_w.reshape(shape + (3,)), out_t.reshape(shape), caps.parts
        )

    def point_signed_distance(self, points_mm: np.ndarray) -> np.ndarray:
        """Exact signed distance (N,) of points (N, 3) to the wall, positive inside the lumen."""
        p = np.asarray(points_mm, float).reshape(-1, 3)
        return self.segment_signed_distance(p, p)[0]


def _signed_volume(mesh: trimesh.Trimesh) -> float:
    """Volume by the divergence theorem (negative for inward-facing normals), mm^3."""
    v = np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)
