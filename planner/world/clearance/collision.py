"""Exact signed clearance of the robot body (capsules) to the lumen wall, with FCL.

Signed clearance of a capsule (axis segment ``p0 -> p1``, radius ``r``) is ``s(axis) - r`` where
``s`` is the signed distance of the axis segment to the wall: positive when the segment lies inside
the lumen, negative when it lies outside, 0 when it crosses the wall. So clearance is the gap between
the capsule surface and the wall when positive, minus the penetration depth of a capsule whose axis
is still inside, and at most ``-r`` once the axis reaches the wall.

How it is computed, and why this way (python-fcl pitfalls):

- The wall (lumen surface without the entry cap) is one FCL ``BVHModel`` (OBB-RSS tree).
- Each capsule is queried as its *axis*: an ``fcl.Capsule`` of radius 0 (a segment) against the
  BVH, with a fresh ``DistanceResult`` per query and ``enable_signed_distance`` on. The radius is
  subtracted afterwards. Capsule-vs-mesh distance is reliable while they are apart; penetration
  depth of a mesh is not, and a radius-0 axis is only ever "touching" the wall when it crosses it.
- python-fcl returns ``nearest_points`` in the BVH-first order whatever the argument order, so
  we never rely on the order: the wall witness is the nearest point on the reported triangle,
  recomputed exactly here, and the axis witness is the nearest point of the segment to it.
- The sign comes from the angle-weighted pseudo-normal (Baerentzen & Aanaes 2005) of the wall
  feature (face, edge or vertex) nearest to the axis witness (:class:`planner.world.geometry.wall.Wall`):
  for a closed, outward-oriented surface, ``dot(x - w, n) < 0`` exactly when x is inside. FCL
  cannot tell inside from outside of a triangle soup by itself.

Witness points: ``body_mm`` on the capsule surface and ``wall_mm`` on the wall, with
``||body_mm - wall_mm|| = |clearance_mm|`` by construction.
"""

from __future__ import annotations

from dataclasses import dataclass

import fcl
import numpy as np
import trimesh

from planner.model.body import Capsules
from planner.model.kinematics import entry_frame
from planner.world.geometry.closest import closest_segment_triangle
from planner.world.geometry.wall import Wall

CHECKER = f"python-fcl {getattr(fcl, '__version__', '?')} capsule-axis vs BVH, pseudo-normal sign"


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

    ``wall``: a :class:`planner.world.geometry.wall.Wall`, used as it is, or the lumen surface without the
    entry cap (trimesh, mm), cleaned by :meth:`Wall.from_surface`: ``lumen``, the closed lumen
    (optional), is then used only to orient the wall's normals outwards; without it the wall's
    normals are taken as they are (oriented outwards when the wall is watertight and of negative
    volume). Many models may share one Wall: it is never modified.
    """

    def __init__(self, wall: Wall | trimesh.Trimesh, lumen: trimesh.Trimesh | None = None):
        self.wall = wall if isinstance(wall, Wall) else Wall.from_surface(wall, lumen)
        """The wall's triangles and pseudo-normals (:class:`planner.world.geometry.wall.Wall`)."""
        self._bvh = fcl.BVHModel()
        self._bvh.beginModel(len(self.wall.vertices_mm), len(self.wall.faces))
        self._bvh.addSubModel(self.wall.vertices_mm, self.wall.faces)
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
        """From a ``planner.world.phantom.Phantom``: its one cleaned wall (``Phantom.wall``,
        shared with every other model of that phantom) and its entry frame."""
        model = cls(phantom.wall)
        model.entry2phantom = entry_frame(phantom.entry.origin_mm, phantom.entry.axis)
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
        a, b, c = self.wall.triangles(tri)
        x, _ = closest_segment_triangle(p0, p1, a, b, c)
        w, n = self.wall.closest(x, tri)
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

