"""The first face of a mesh that each of a few rays hits, without building a spatial index.

trimesh's ray queries build an r-tree of every triangle on their first call (about a second for a
100 k-face airway wall) and then test the faces whose boxes a ray crosses. For a few rays (the
sweep's aim and its knots' jets) it is faster to group the faces by the grid cell of their
centroid, give each group a sphere that holds its faces, and test, for each ray, the faces of the
groups whose sphere it meets, nearest group first, until the best hit lies before the groups left.
The test is
trimesh's own arithmetic (``trimesh.ray.ray_triangle.ray_triangle_id``): the ray meets each face's plane, the point is in
the face by barycentric coordinates within ``trimesh.constants.tol.zero``, hits up to 1e-6 mm
behind the origin count, and the nearest hit wins; so points and faces are those trimesh returns.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh import intersections
from trimesh import triangles as triangle_ops
from trimesh.constants import tol

CELL_MM = 4.0
"""Edge of the grid cells that group faces into blocks for the screen, mm."""
SCREEN_SLACK_MM = 1e-3
"""How much wider than its faces' reach a block is screened, mm (rounding room, and the 1e-6 behind
the origin that still counts as a hit; the exact test decides)."""
BLOCKS_AT_ONCE = 4
"""Blocks whose faces one exact test takes together (nearest first)."""


class RayCaster:
    """The first hits of rays on one ``mesh`` (trimesh.Trimesh, its frame), its face blocks built
    once (about 10 ms for 40 k faces) for every batch of rays cast on it."""

    def __init__(self, mesh: trimesh.Trimesh):
        self.tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
        self.normals = np.asarray(mesh.face_normals, dtype=np.float64)  # (F, 3)
        self.blocks = _Blocks(self.tri)

    def first_hits(self, origins_mm, directions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The first hit of each ray from ``origins_mm`` (K, 3) along ``directions`` (K, 3):
        (points (H, 3) mm, ray index (H,), face index (H,)) for the H <= K rays that hit, in ray
        order; the form of trimesh's ``intersects_location(..., multiple_hits=False)``."""
        origins = np.asarray(origins_mm, dtype=np.float64).reshape(-1, 3)
        dirs = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        out = [], [], []
        for k in range(len(origins)):
            hit = self._first(origins[k], dirs[k])
            if hit is not None:
                out[0].append(hit[0])
                out[1].append(k)
                out[2].append(hit[1])
        if not out[1]:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.array(out[0]), np.array(out[1], np.int64), np.array(out[2], np.int64)


    def _first(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, int, float] | None:
        """The nearest hit of one ray (point, face, distance in units of |d|), testing its blocks
        nearest first and stopping once the best hit lies before every block left: a hit at
        distance t is in a block whose sphere the ray enters by t."""
        blocks, enter_mm = self.blocks.near(o, d)
        scale = float(np.linalg.norm(d))
        best = None
        for g in range(0, len(blocks), BLOCKS_AT_ONCE):
            if best is not None and best[2] / scale < enter_mm[g]:
                break
            hit = _nearest(self.tri, self.normals, o, d, self.blocks.faces(blocks[g:g + BLOCKS_AT_ONCE]))
            if hit is not None and (best is None or hit[2] < best[2]):
                best = hit
        return best


def first_ray_hits(mesh: trimesh.Trimesh, origins_mm, directions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:meth:`RayCaster.first_hits` on ``mesh`` for one batch of rays."""
    return RayCaster(mesh).first_hits(origins_mm, directions)


def first_ray_hit(mesh: trimesh.Trimesh, origin_mm, direction) -> tuple[np.ndarray, int] | None:
    """The first hit of one ray: (point (3,) mm, face index), or None when it hits no face."""
    points, _, faces = first_ray_hits(mesh, np.reshape(origin_mm, (1, 3)), np.reshape(direction, (1, 3)))
    return (points[0], int(faces[0])) if len(faces) else None


class _Blocks:
    """The faces of ``tri`` (F, 3, 3) grouped by the grid cell (:data:`CELL_MM`) of their centroid,
    each block with a sphere that holds all its faces: a line that crosses a face crosses its
    block's sphere, so the faces of the blocks a line's distance admits are a superset of the faces
    it crosses."""

    def __init__(self, tri: np.ndarray):
        if len(tri) == 0:  # nothing to hit
            self.order = self.start = self.stop = np.zeros(0, np.int64)
            self.centre, self.radius = np.zeros((0, 3)), np.zeros(0)
            return
        centre = tri.mean(axis=1)  # (F, 3)
        reach = np.linalg.norm(tri - centre[:, None, :], axis=2).max(axis=1)  # (F,) centroid to farthest vertex
        cell = np.floor((centre - centre.min(axis=0)) / CELL_MM).astype(np.int64)
        key = np.ravel_multi_index(cell.T, cell.max(axis=0) + 1)
        self.order = np.argsort(key, kind="stable")  # faces, block by block
        _, self.start, counts = np.unique(key[self.order], return_index=True, return_counts=True)
        self.stop = self.start + counts
        sorted_centre = centre[self.order]
        self.centre = np.add.reduceat(sorted_centre, self.start, axis=0) / counts[:, None]  # (B, 3)
        spread = np.linalg.norm(sorted_centre - np.repeat(self.centre, counts, axis=0), axis=1) + reach[self.order]
        self.radius = np.maximum.reduceat(spread, self.start) + SCREEN_SLACK_MM  # (B,)

    def near(self, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The blocks whose sphere the ray from ``o`` along ``d`` meets (the part of its line
        ahead, or within SCREEN_SLACK_MM behind), ordered by where the ray may first enter them,
        and those entry bounds (mm along the ray)."""
        u = d / np.linalg.norm(d)
        rel = self.centre - o
        along = rel @ u
        dist2 = np.einsum("ij,ij->i", rel, rel) - along * along
        met = np.flatnonzero((dist2 <= self.radius * self.radius) & (along + self.radius >= -SCREEN_SLACK_MM))
        enter = along[met] - self.radius[met]
        order = np.argsort(enter, kind="stable")
        return met[order], enter[order]

    def faces(self, blocks: np.ndarray) -> np.ndarray:
        """The faces of ``blocks``."""
        if len(blocks) == 0:
            return np.zeros(0, np.int64)
        return np.concatenate([self.order[self.start[b]:self.stop[b]] for b in blocks])


def _nearest(tri, normals, o, d, faces) -> tuple[np.ndarray, int, float] | None:
    """trimesh's test of one ray against ``faces``: the nearest hit (point, face, distance in
    units of |d|) or None."""
    if len(faces) == 0:
        return None
    n = len(faces)
    location, valid = intersections.planes_lines(
        plane_origins=tri[faces, 0, :], plane_normals=normals[faces],
        line_origins=np.repeat(o[None], n, axis=0), line_directions=np.repeat(d[None], n, axis=0))
    if not valid.any():
        return None
    faces = faces[valid]
    bary = triangle_ops.points_to_barycentric(tri[faces], location)
    inside = ((bary > -tol.zero).all(axis=1)) & ((bary < 1 + tol.zero).all(axis=1))
    faces, location = faces[inside], location[inside]
    distance = (location - o) @ d
    ahead = distance > -1e-6
    if not ahead.any():
        return None
    faces, location, distance = faces[ahead], location[ahead], distance[ahead]
    k = int(distance.argmin())
    return location[k], int(faces[k]), float(distance[k])
