"""The lumen wall as the world layer queries it: one triangle surface (mm, phantom frame) with
everything the tree extraction, the collision model and the smooth SDF ask of it.

- triangles, their centroids and a centroid KD-tree (ray casting, the SDF's candidate search);
- outward angle-weighted pseudo-normals of faces, edges and vertices (Baerentzen & Aanaes 2005):
  for a closed, outward-oriented surface ``dot(x - w, n) < 0`` exactly when x is inside, where w
  is the nearest wall point and n the pseudo-normal of the feature (face, edge or vertex) holding
  it; FCL cannot tell inside from outside of a triangle soup by itself;
- edge neighbours of every face and the faces of the open rim (the SDF's descent);
- the distance to the nearest vertex and Moller-Trumbore ray casts (the tree's radii and ends).

Every structure is built on first use, so a tree (rays and vertex distances) never pays for
pseudo-normals and a collision model never pays for the vertex KD-tree.
"""

from __future__ import annotations

import functools

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from planner.core.errors import MeshError
from planner.world.geometry.closest import (
    EDGE_AB,
    EDGE_BC,
    EDGE_CA,
    VERT_A,
    VERT_B,
    VERT_C,
    closest_point_on_triangles,
)
from planner.world.geometry.disk_query import DiskQuery
from planner.world.geometry.polyline import unit


class Wall:
    """One triangle surface: ``vertices_mm`` (V, 3), ``faces`` (F, 3), and queries on them.

    ``surface`` is the trimesh.Trimesh it was built from (not modified; trimesh gives the face
    normals, angles and unique edges). Use :meth:`from_surface` for a wall the pseudo-normals must
    be right on (shared vertices, no zero-area faces, normals outward).
    """

    def __init__(self, surface: trimesh.Trimesh):
        self.surface = surface
        self.vertices_mm = np.asarray(surface.vertices, float)
        self.faces = np.asarray(surface.faces, np.int64)

    @classmethod
    def from_surface(cls, surface: trimesh.Trimesh, lumen: trimesh.Trimesh | None = None) -> Wall:
        """A cleaned copy of ``surface`` (the lumen surface without the entry cap, mm).

        ``lumen``: the closed lumen (optional), used only to orient the wall's normals outwards;
        without it the wall's normals are taken as they are (oriented outwards when the wall is
        watertight and of negative volume). MeshError when no usable triangle is left.
        """
        if surface is None or len(surface.faces) == 0:
            raise MeshError("collision model: the wall mesh has no triangles; pass the lumen surface of a phantom")
        clean = trimesh.Trimesh(np.asarray(surface.vertices, float), np.asarray(surface.faces), process=False)
        # Shared vertices are what make edge and vertex pseudo-normals (the sign) correct: a
        # duplicated vertex turns its edges into boundary edges with a one-sided normal.
        clean.merge_vertices()
        # Zero-area faces have no normal to give a sign; their edges belong to real faces too.
        keep = clean.nondegenerate_faces()
        if not keep.all():
            clean.update_faces(keep)
            clean.remove_unreferenced_vertices()
        if len(clean.faces) == 0:
            raise MeshError("collision model: every wall triangle is degenerate (zero area); check the mesh units and export")
        ref = lumen if lumen is not None else (clean if clean.is_watertight else None)
        if ref is not None and signed_volume(ref) < 0:
            clean.invert()
        return cls(clean)

    # ---- triangles and their centroids -------------------------------------------------
    @functools.cached_property
    def triangles_mm(self) -> np.ndarray:
        """(F, 3, 3) corner points of every face."""
        return self.vertices_mm[self.faces]

    def triangles(self, tri: np.ndarray):
        """Corners ``(a, b, c)``, each (N, 3), of the faces ``tri`` (N,)."""
        v = self.vertices_mm[self.faces[tri]]
        return v[:, 0], v[:, 1], v[:, 2]

    @functools.cached_property
    def centroids_mm(self) -> np.ndarray:
        """(F, 3) face centroids."""
        return self.triangles_mm.mean(1)

    @functools.cached_property
    def triangle_reach_mm(self) -> float:
        """Largest centroid-to-corner distance of any face, mm: a face whose centroid is farther
        than d + this from a point is farther than d from it."""
        return float(np.linalg.norm(self.triangles_mm - self.centroids_mm[:, None], axis=2).max())

    @functools.cached_property
    def centroid_tree(self) -> cKDTree:
        """KD-tree of the face centroids."""
        return cKDTree(self.centroids_mm)

    @functools.cached_property
    def centroid_disks(self) -> DiskQuery:
        """The face centroids in cells of a few triangle sizes: the faces a plane's ray fan can hit."""
        return DiskQuery(self.centroids_mm, max(4.0 * self.triangle_reach_mm, 3.0))

    @functools.cached_property
    def _edges(self):
        """(v0, e1, e2), each (F, 3): first corner and the two edges from it (Moller-Trumbore)."""
        tri = self.triangles_mm
        return tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]

    # ---- pseudo-normals (the inside/outside sign) ------------------------------------------
    @functools.cached_property
    def face_normals(self) -> np.ndarray:
        """(F, 3) unit outward face normals."""
        return np.asarray(self.surface.face_normals, float)

    @functools.cached_property
    def vertex_normals(self) -> np.ndarray:
        """(V, 3) angle-weighted vertex pseudo-normals, unit, outward."""
        fn = self.face_normals
        angles = np.asarray(self.surface.face_angles, float)
        vn = np.zeros_like(self.vertices_mm)
        for k in range(3):
            np.add.at(vn, self.faces[:, k], fn * angles[:, k : k + 1])
        return _unit_rows(vn)

    @functools.cached_property
    def edge_normals(self) -> np.ndarray:
        """(F, 3, 3) edge pseudo-normals of each face's edges ab, bc, ca, unit, outward: the sum
        of the normals of the faces sharing the edge."""
        # trimesh orders a face's edges (v0, v1), (v1, v2), (v2, v0) = ab, bc, ca.
        fue = np.asarray(self.surface.faces_unique_edges, np.int64)
        en = np.zeros((len(self.surface.edges_unique), 3))
        for k in range(3):
            np.add.at(en, fue[:, k], self.face_normals)
        return _unit_rows(en)[fue]

    def closest(self, points_mm: np.ndarray, tri: np.ndarray):
        """Closest points (N, 3) on faces ``tri`` (N,) to ``points_mm`` (N, 3) and the outward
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

    # ---- neighbours and the open rim -------------------------------------------------------
    @functools.cached_property
    def edge_neighbours(self) -> np.ndarray:
        """(F, 3) the face across each edge ab, bc, ca of every face (the face itself across an
        open boundary edge)."""
        F = len(self.faces)
        fue = np.asarray(self.surface.faces_unique_edges, np.int64).ravel()
        fid = np.repeat(np.arange(F), 3)
        order = np.argsort(fue, kind="stable")
        e_sorted, f_sorted = fue[order], fid[order]
        nbr = np.repeat(np.arange(F)[:, None], 3, axis=1)
        same = e_sorted[1:] == e_sorted[:-1]
        a, b = f_sorted[:-1][same], f_sorted[1:][same]
        slot = order  # position k of a face's edge: order index mod 3
        sa, sb = slot[:-1][same] % 3, slot[1:][same] % 3
        nbr[a, sa] = b
        nbr[b, sb] = a
        return nbr

    @functools.cached_property
    def rim_faces(self) -> np.ndarray:
        """Indices of the faces on the open boundary (the entry rim)."""
        F = len(self.faces)
        return np.flatnonzero(np.any(self.edge_neighbours == np.arange(F)[:, None], axis=1))

    @functools.cached_property
    def rim_tree(self) -> cKDTree | None:
        """KD-tree of the rim faces' centroids (None for a closed surface)."""
        rim = self.rim_faces
        return cKDTree(self.centroids_mm[rim]) if len(rim) else None

    # ---- distances and rays (the tree's radii and branch ends) ------------------------------
    @functools.cached_property
    def vertex_tree(self) -> cKDTree:
        """KD-tree of the vertices."""
        return cKDTree(self.vertices_mm)

    def vertex_distance(self, pts: np.ndarray) -> np.ndarray:
        """Distance (N,) from points (N, 3) to the nearest vertex, mm: the surface is nearer by
        at most the vertex spacing."""
        d, _ = self.vertex_tree.query(pts)
        return d

    def cast(self, origin: np.ndarray, dirs: np.ndarray, reach_mm: float, plane_normal=None) -> np.ndarray:
        """Distance (k,) along unit rays ``dirs`` (k, 3) from ``origin`` (3,) to the first wall hit
        within ``reach_mm`` (inf if none). Moller-Trumbore against the triangles near the origin
        only: trimesh's ray engine tests every triangle in each ray's bounding box, which for long
        diagonal rays is most of the mesh. With ``plane_normal`` (all rays in the plane through
        ``origin`` normal to it) only the triangles crossing that plane are tested."""
        if plane_normal is not None:
            idx = self.centroid_disks.in_disk(origin, plane_normal, reach_mm + self.triangle_reach_mm,
                                              self.triangle_reach_mm)
        else:
            idx = np.asarray(self.centroid_tree.query_ball_point(origin, reach_mm + self.triangle_reach_mm), np.int64)
        if not len(idx):
            return np.full(len(dirs), np.inf)
        v0, e1, e2 = (x[idx] for x in self._edges)
        P = np.cross(dirs[:, None, :], e2[None])  # (k, m, 3)
        det = np.einsum("mj,kmj->km", e1, P)
        T = origin - v0
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = np.einsum("mj,kmj->km", T, P) * inv
            Q = np.cross(T, e1)
            v = np.einsum("kj,mj->km", dirs, Q) * inv
            t = np.einsum("mj,mj->m", e2, Q)[None] * inv
            ok = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9) & (t <= reach_mm)
        t = np.where(ok, t, np.inf)
        return t.min(1)

    def ray(self, origin: np.ndarray, direction: np.ndarray):
        """First wall hit (point (3,), inward normal (3,)) along a ray, or None."""
        direction = unit(direction)
        reach = 4.0 * float(self.vertex_distance(origin[None])[0]) + 5.0
        t = float(self.cast(np.asarray(origin, float), direction[None], reach)[0])
        if not np.isfinite(t):
            loc, _ri, ti = self.surface.ray.intersects_location(origin[None], direction[None], multiple_hits=False)
            if len(loc) == 0:
                return None
            return loc[0], -self.surface.face_normals[ti[0]]
        hit = origin + t * direction
        v0, e1, e2 = self._edges
        _, f = self.centroid_tree.query(hit, k=min(8, len(v0)))
        f = np.atleast_1d(f)
        # the face hit: the nearby one whose plane contains the point
        n = np.cross(e1[f], e2[f])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        k = int(np.argmin(np.abs(np.einsum("ij,ij->i", hit - v0[f], n))))
        return hit, -n[k]


def _unit_rows(v: np.ndarray) -> np.ndarray:
    """Rows of ``v`` (..., 3) scaled to length 1 (zero rows stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def signed_volume(mesh: trimesh.Trimesh) -> float:
    """Volume by the divergence theorem (negative for inward-facing normals), mm^3."""
    v = np.asarray(mesh.vertices, float)[np.asarray(mesh.faces)]
    return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)
