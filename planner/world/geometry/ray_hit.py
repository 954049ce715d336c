"""The first face of a mesh that each of a few rays hits, without building a spatial index.

trimesh's ray queries build an r-tree of every triangle on their first call (about a second for a
100 k-face airway wall) and then test the faces whose boxes a ray crosses. For a few rays (the
sweep's aim and its knots' jets) it is faster to keep, for each ray, the faces whose centroid lies
within the face's own reach (largest centroid-to-vertex distance) of the ray's line, a superset
of the faces the line crosses, and to test those. The test is trimesh's own arithmetic
(``trimesh.ray.ray_triangle.ray_triangle_id``): the ray meets each face's plane, the point is in
the face by barycentric coordinates within ``trimesh.constants.tol.zero``, hits up to 1e-6 mm
behind the origin count, and the nearest hit wins; so points and faces are those trimesh returns.
"""

from __future__ import annotations

import numpy as np
import trimesh
from trimesh import intersections
from trimesh import triangles as triangle_ops
from trimesh.constants import tol

CHUNK = 4_000_000
"""Most (ray, face) pairs screened at once (a few arrays of this many floats)."""


def first_ray_hits(mesh: trimesh.Trimesh, origins_mm, directions) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The first hit of each ray from ``origins_mm`` (K, 3) along ``directions`` (K, 3) on ``mesh``
    (mesh frame): (points (H, 3) mm, ray index (H,), face index (H,)) for the H <= K rays that hit,
    in ray order; the form of trimesh's ``intersects_location(..., multiple_hits=False)``."""
    tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)
    O = np.asarray(origins_mm, dtype=np.float64).reshape(-1, 3)
    D = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    centre = tri.mean(axis=1)
    reach = np.linalg.norm(tri - centre[:, None, :], axis=2).max(axis=1) * (1 + 1e-9) + 1e-6
    out = [], [], []
    step = max(1, CHUNK // max(1, len(tri)))
    for k0 in range(0, len(O), step):
        for k, faces in _candidates(centre, reach, O[k0:k0 + step], D[k0:k0 + step], k0):
            hit = _nearest(tri, normals, O[k], D[k], faces)
            if hit is not None:
                out[0].append(hit[0])
                out[1].append(k)
                out[2].append(hit[1])
    if not out[1]:
        return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.array(out[0]), np.array(out[1], np.int64), np.array(out[2], np.int64)


def first_ray_hit(mesh: trimesh.Trimesh, origin_mm, direction) -> tuple[np.ndarray, int] | None:
    """The first hit of one ray: (point (3,) mm, face index), or None when it hits no face."""
    points, _, faces = first_ray_hits(mesh, np.reshape(origin_mm, (1, 3)), np.reshape(direction, (1, 3)))
    return (points[0], int(faces[0])) if len(faces) else None


def _candidates(centre, reach, O, D, k0):
    """Per ray of the chunk (index k0 + i): (i, faces whose centroid is within reach of its line),
    by the squared distance |c - o|^2 - ((c - o).u)^2 summed coordinate by coordinate."""
    u = D / np.linalg.norm(D, axis=1, keepdims=True)
    along = np.zeros((len(O), len(centre)))
    dist2 = np.zeros_like(along)
    for j in range(3):
        rel = centre[None, :, j] - O[:, j, None]  # (k, F)
        along += rel * u[:, j, None]
        dist2 += rel * rel
    near = dist2 - along * along <= (reach * reach)[None, :]
    for i in range(len(O)):
        yield k0 + i, np.flatnonzero(near[i])


def _nearest(tri, normals, o, d, faces) -> tuple[np.ndarray, int] | None:
    """trimesh's test of one ray against ``faces``: the nearest hit (point, face) or None."""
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
    return location[k], int(faces[k])
