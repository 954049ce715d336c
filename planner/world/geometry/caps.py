"""Flat caps: where a segmentation was cut, the lumen surface is closed by a plane. The trachea's
cap is where the robot enters; the others end branches, which the tree anchors there.

A cap is a disk of faces lying in one plane that the wall meets at an angle (a cut), as opposed
to a flat spot or strip of a smooth wall, which the surface just continues across. Everything in
mm on a closed, outward-oriented trimesh.Trimesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from planner.world.geometry.disk_query import DiskQuery


@dataclass(frozen=True)
class _Faces:
    """Plain-array copies of what the cap search reads of a mesh (trimesh re-hashes its tracked
    arrays on every attribute access)."""

    adjacency: np.ndarray
    """(E, 2) pairs of edge-adjacent faces."""
    area: np.ndarray
    """(F,) face areas, mm^2."""
    normal: np.ndarray
    """(F, 3) unit outward face normals."""
    centre: np.ndarray
    """(F, 3) face centroids, mm."""
    vertices: np.ndarray
    """(V, 3) vertices, mm."""
    faces: np.ndarray
    """(F, 3) vertex indices."""
    neighbours: np.ndarray
    """(F, 3) edge-neighbour faces (-1 where fewer)."""
    centre_tree: cKDTree
    """KD-tree of ``centre``."""
    centre_disks: DiskQuery
    """``centre`` in cells: the faces near a plane."""

    @classmethod
    def of(cls, mesh: trimesh.Trimesh) -> _Faces:
        adj = np.array(mesh.face_adjacency)
        faces = np.array(mesh.faces)
        centre = np.array(mesh.triangles_center)
        return cls(adj, np.array(mesh.area_faces), np.array(mesh.face_normals), centre,
                   np.array(mesh.vertices), faces, _face_neighbours(adj, len(faces)), cKDTree(centre),
                   DiskQuery(centre, 3.0))


def flat_caps(mesh: trimesh.Trimesh, min_radius_mm: float = 0.75, plane_tol_mm: float = 0.25,
              tilt_deg: float = 30.0, rim_cos: float = 0.47, max_candidates: int = 400) -> list[dict]:
    """Flat caps of a closed lumen surface, where a segmentation was cut.

    Seeds are patches of faces whose smoothed normals (3 rounds of neighbour averaging, so
    per-vertex noise does not fragment them) agree within 3 deg across each edge. Each seed is
    grown into the plane it lies in: every face within ``plane_tol_mm`` of that plane whose own
    normal is within ``tilt_deg`` of the plane's. It is a cap if it is a disk (no vertex farther
    than 2 equivalent radii sqrt(area / pi) from its centre: flat strips along a wall are not),
    at least ``min_radius_mm`` in equivalent radius, and the wall meets it at an angle: 0.3-1 mm
    inside the lumen beyond its rim the surface runs across the plane (mean |n . normal| below
    ``rim_cos``; measured <= 0.42 at cuts, >= 0.52 at flat spots of a smooth wall, which just
    continue). Returns dicts with ``faces``
    (indices), ``centre_mm`` (3,), ``normal`` (3,) outward unit, ``radius_mm``; largest first.
    """
    fd = _Faces.of(mesh)
    caps: list[dict] = []
    for _area, seed in _seed_patches(fd, min_radius_mm, max_candidates):
        if len(seed) < 3:
            continue
        w = fd.area[seed]
        centre = (fd.centre[seed] * w[:, None]).sum(0) / w.sum()
        nrm = (fd.normal[seed] * w[:, None]).sum(0)
        if np.linalg.norm(nrm) < 1e-12:
            continue
        nrm /= np.linalg.norm(nrm)
        if any(np.linalg.norm(c["centre_mm"] - centre) < c["radius_mm"] for c in caps):
            continue  # a piece of a cap already found
        grown = _grow_into_plane(fd, seed, centre, nrm, float(np.sqrt(w.sum() / np.pi)), plane_tol_mm, tilt_deg)
        if grown is None:
            continue
        member, centre, nrm, r0 = grown
        if r0 < min_radius_mm:
            continue
        if any(np.linalg.norm(c["centre_mm"] - centre) < 0.5 * max(c["radius_mm"], r0) for c in caps):
            continue  # grew into a cap already found
        far = np.linalg.norm(fd.vertices[np.unique(fd.faces[member])] - centre, axis=1).max()
        if far > 2.0 * r0:
            continue  # a strip, not a disk
        if not _wall_runs_across(fd, centre, nrm, r0, rim_cos):
            continue
        caps.append({"faces": member, "centre_mm": centre, "normal": nrm, "radius_mm": r0})
    caps.sort(key=lambda c: -c["radius_mm"])
    return caps


def _seed_patches(fd: _Faces, min_radius_mm: float, max_candidates: int) -> list[tuple[float, np.ndarray]]:
    """(area mm^2, face indices) of the flat patches, largest first: under smoothed normals
    (noise-proof; finds the big caps) and under the raw ones (smoothing bleeds the rim into a
    small cap of a few faces)."""
    adj, area, fnorm = fd.adjacency, fd.area, fd.normal
    nf = len(fd.faces)
    seeds = []
    for normals, crease in ((_smoothed_face_normals(fnorm, adj, area, 3), 3.0), (fnorm, 2.0)):
        cos_e = np.einsum("ij,ij->i", normals[adj[:, 0]], normals[adj[:, 1]])
        ok = cos_e > np.cos(np.radians(crease))
        g = coo_matrix((np.ones(int(ok.sum())), (adj[ok, 0], adj[ok, 1])), shape=(nf, nf))
        n_lab, labels = connected_components(g, directed=False)
        sums = np.bincount(labels, weights=area, minlength=n_lab)
        # cheap prefilter, all patches at once: flat ones have area-weighted normals that agree
        res = np.stack([np.bincount(labels, weights=area * fnorm[:, k], minlength=n_lab) for k in range(3)], 1)
        flatness = np.linalg.norm(res, axis=1) / np.maximum(sums, 1e-12)
        order = np.argsort(-sums)
        order = order[(sums[order] >= 0.25 * np.pi * min_radius_mm ** 2) & (flatness[order] > 0.99)][:max_candidates]
        by_label = np.argsort(labels, kind="stable")
        starts = np.searchsorted(labels[by_label], order)
        ends_ = np.searchsorted(labels[by_label], order, side="right")
        seeds += [(float(sums[lab]), by_label[a:b]) for lab, a, b in zip(order, starts, ends_)]
    seeds.sort(key=lambda x: -x[0])
    return seeds


def _grow_into_plane(fd: _Faces, seed: np.ndarray, centre: np.ndarray, nrm: np.ndarray, r0: float,
                     plane_tol_mm: float, tilt_deg: float):
    """Grow ``seed`` into the plane (``centre``, unit ``nrm``) it lies in, refit, grow again.
    Returns (faces, centre (3,), normal (3,), equivalent radius mm), or None when fewer than 3
    faces are left."""
    for _ in range(2):
        near = fd.centre_disks.in_disk(centre, nrm, 3.0 * r0 + 2.0, plane_tol_mm)
        d = (fd.centre[near] - centre) @ nrm
        member = near[(np.abs(d) < plane_tol_mm) & (fd.normal[near] @ nrm > np.cos(np.radians(tilt_deg)))]
        member = _connected_part(member, seed, fd.neighbours)
        if len(member) < 3:
            return None
        w = fd.area[member]
        centre = (fd.centre[member] * w[:, None]).sum(0) / w.sum()
        nrm = (fd.normal[member] * w[:, None]).sum(0)
        nrm /= np.linalg.norm(nrm)
        r0 = float(np.sqrt(w.sum() / np.pi))
    return member, centre, nrm, r0


def _wall_runs_across(fd: _Faces, centre: np.ndarray, nrm: np.ndarray, r0: float, rim_cos: float) -> bool:
    """Whether the wall just inside the lumen beyond the rim runs across the plane (a cut)."""
    near = np.asarray(fd.centre_tree.query_ball_point(centre, 1.6 * r0 + 2.0))
    depth = -(fd.centre[near] - centre) @ nrm  # into the lumen
    radial = np.linalg.norm((fd.centre[near] - centre) - np.outer(-depth, nrm), axis=1)
    ring = near[(depth > 0.3) & (depth < 1.0) & (radial > 0.5 * r0)]
    return not (len(ring) < 3 or float(np.abs(fd.normal[ring] @ nrm).mean()) > rim_cos)


def _smoothed_face_normals(normals: np.ndarray, adj: np.ndarray, area: np.ndarray, iterations: int) -> np.ndarray:
    """Face normals (F, 3) averaged ``iterations`` times with their edge neighbours (area-weighted)."""
    n = normals.copy()
    nf = len(n)
    rows = np.concatenate([adj[:, 0], adj[:, 1], np.arange(nf)])
    cols = np.concatenate([adj[:, 1], adj[:, 0], np.arange(nf)])
    A = coo_matrix((area[cols], (rows, cols)), shape=(nf, nf)).tocsr()
    for _ in range(iterations):
        n = A @ n
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n


def _face_neighbours(adj: np.ndarray, nf: int) -> np.ndarray:
    """(F, 3) edge-neighbour face indices of each face (-1 where a face has fewer)."""
    a = np.concatenate([adj[:, 0], adj[:, 1]])
    b = np.concatenate([adj[:, 1], adj[:, 0]])
    order = np.argsort(a, kind="stable")
    a, b = a[order], b[order]
    slot = np.arange(len(a)) - np.searchsorted(a, a)
    nbr = -np.ones((nf, 3), int)
    ok = slot < 3
    nbr[a[ok], slot[ok]] = b[ok]
    return nbr


def _connected_part(member: np.ndarray, seed: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """The faces of ``member`` edge-connected (within ``member``) to any face of ``seed``, sorted:
    a breadth-first search a whole front at a time."""
    inside = np.zeros(len(nbr), bool)
    inside[member] = True
    seen = np.zeros(len(nbr), bool)
    front = np.unique(seed[inside[seed]])
    seen[front] = True
    while len(front):
        nb = nbr[front].ravel()
        nb = nb[nb >= 0]
        nb = np.unique(nb[inside[nb] & ~seen[nb]])
        seen[nb] = True
        front = nb
    member = np.unique(member)
    return member[seen[member]]
