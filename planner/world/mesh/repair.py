"""Repair of a lumen surface as read: what can be repaired is, with a warning each; what cannot
is refused (MeshError, saying what to do).

- vertices merged, degenerate and duplicate faces removed;
- components: the largest one is the airway, the others are dropped; but a hollow phantom (a
  printed or cast wall exported with its outer surface around the lumen) keeps the inner surface,
  the lumen, whatever its size;
- open boundary loops closed by fans (a warning says how many and how wide); the fans are
  returned as caps, since an open end is where a segmentation stopped;
- normals made consistent and outward.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from planner.core.errors import MeshError


def repair_mesh(mesh: trimesh.Trimesh, name: str) -> tuple[trimesh.Trimesh, list[str], list[dict]]:
    """(closed, outward-oriented mesh, warnings, open-end caps); ``mesh`` may be modified, ``name``
    is the file name for messages. Each open-end cap is a ``flat_caps``-style dict (``faces``,
    ``centre_mm``, ``normal`` outward, ``radius_mm``) of the fan that closed an open loop."""
    warns: list[str] = []
    mesh.merge_vertices()
    keep = mesh.nondegenerate_faces()
    uniq = np.zeros(len(mesh.faces), bool)
    uniq[mesh.unique_faces()] = True
    keep &= uniq
    if not np.all(keep):
        warns.append(f"{name}: removed {int((~keep).sum())} degenerate or duplicate faces")
        mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise MeshError(f"{name} has no usable faces (all degenerate); export the surface again")
    mesh = _largest_component(mesh, name, warns)
    loops = boundary_loops(mesh)
    fans = []
    if loops:
        spans = [float(np.ptp(mesh.vertices[lp], axis=0).max()) for lp in loops]
        n0 = len(mesh.faces)
        mesh = close_loops(mesh, loops)
        for lp in loops:  # close_loops appends one fan of len(loop) faces per loop, in order
            fans.append(np.arange(n0, n0 + len(lp)))
            n0 += len(lp)
        warns.append(f"{name}: closed {len(loops)} open boundary loop(s) (largest {max(spans):.1f} mm across) with fan caps")
        mesh.merge_vertices()
    trimesh.repair.fix_winding(mesh)
    if not mesh.is_watertight:
        raise MeshError(f"{name} is not a closed surface even after repair (non-manifold edges or holes that are not "
                        "simple loops); fill the holes in Slicer or MeshLab and export again")
    if mesh.volume < 0:
        mesh.invert()
    # a fresh mesh: normals read from the file (an STL's, stale after fix_winding or invert on an
    # inside-out export) must not outlive the winding they no longer match
    mesh = trimesh.Trimesh(np.array(mesh.vertices), np.array(mesh.faces), process=False)
    return mesh, warns, [_fan_cap(mesh, f) for f in fans]


def _fan_cap(mesh: trimesh.Trimesh, faces: np.ndarray) -> dict:
    """The cap dict of a closing fan (outward normal, equivalent radius sqrt(area / pi))."""
    area = mesh.area_faces[faces]
    centre = (mesh.triangles_center[faces] * area[:, None]).sum(0) / max(area.sum(), 1e-12)
    n = (mesh.face_normals[faces] * area[:, None]).sum(0)
    return {"faces": faces, "centre_mm": centre, "normal": n / max(np.linalg.norm(n), 1e-12),
            "radius_mm": float(np.sqrt(area.sum() / np.pi)), "open_end": True}


def _largest_component(mesh: trimesh.Trimesh, name: str, warns: list[str]) -> trimesh.Trimesh:
    """The component of largest area (the airway), or the lumen inside it when it is the outer
    wall of a hollow phantom; a warning when others are dropped."""
    if edge_components(mesh.faces) <= 1:
        return mesh  # what split would say, without copying the mesh into its one part
    parts = mesh.split(only_watertight=False)
    if len(parts) <= 1:
        return mesh
    sizes = np.array([p.area for p in parts])
    order = np.argsort(-sizes)
    keep = order[0]
    inner = _inner_surface(parts, order)
    if inner is not None:
        keep = inner
        warns.append(f"{name}: a hollow phantom (an outer wall around the lumen): kept the inner, lumen surface "
                     f"({len(parts[inner].faces)} faces), dropped the outer wall ({len(parts[order[0]].faces)} faces)")
    dropped = int(sum(len(parts[i].faces) for i in order if i != keep))
    warns.append(f"{name}: {len(parts)} separate components; kept the airway ({len(parts[keep].faces)} faces), "
                 f"dropped {len(parts) - 1} others ({dropped} faces)")
    return parts[keep]


def _inner_surface(parts: list, order: np.ndarray) -> int | None:
    """Index of the largest component that lies inside the largest one (a hollow phantom's lumen:
    at least a fifth of its area, every sampled vertex inside the outer surface), else None."""
    outer = parts[order[0]]
    if not outer.is_watertight:
        return None
    for i in order[1:]:
        p = parts[i]
        if p.area < 0.2 * outer.area:
            break
        if not np.all(p.bounds[0] >= outer.bounds[0]) or not np.all(p.bounds[1] <= outer.bounds[1]):
            continue
        sample = p.vertices[np.linspace(0, len(p.vertices) - 1, min(64, len(p.vertices))).astype(int)]
        if np.all(outer.contains(sample)):
            return int(i)
    return None


def boundary_loops(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """Open boundary loops as vertex index arrays (edges used by exactly one face)."""
    key, nv = _edge_keys(mesh.faces)
    uniq, counts = np.unique(key, return_counts=True)
    lone = uniq[counts == 1]  # sorted keys: the edges in the lexicographic order of (low, high)
    if len(lone) == 0:
        return []
    boundary = np.column_stack([lone // nv, lone % nv])
    g = nx.Graph()
    g.add_edges_from(map(tuple, boundary))
    loops = []
    for comp in nx.connected_components(g):
        sub = g.subgraph(comp)
        if all(d == 2 for _, d in sub.degree()) and len(comp) >= 3:
            cyc = [u for u, _ in nx.find_cycle(sub)]
            loops.append(np.asarray(cyc))
    return loops


def _edge_keys(faces: np.ndarray) -> tuple[np.ndarray, int]:
    """((3F,) int64 key low * V + high of every face's edges ab, bc, ca, in that order; V)."""
    f = np.asarray(faces, np.int64)
    nv = int(f.max()) + 1 if len(f) else 1
    a = f[:, [0, 1, 2]].ravel()
    b = f[:, [1, 2, 0]].ravel()
    return np.minimum(a, b) * nv + np.maximum(a, b), nv


def edge_components(faces: np.ndarray) -> int:
    """How many pieces the faces (F, 3) form when faces sharing an edge of exactly two faces
    are joined (trimesh's ``split``, counted through a face-edge graph without building meshes)."""
    if len(faces) == 0:
        return 0
    key, _nv = _edge_keys(faces)
    uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    nf = len(faces)
    shared = counts[inv] == 2
    face = np.repeat(np.arange(nf), 3)[shared]
    g = coo_matrix((np.ones(len(face), np.int8), (face, nf + inv[shared])), shape=(nf + len(uniq),) * 2)
    n, labels = connected_components(g, directed=False)
    return len(np.unique(labels[:nf]))


def close_loops(mesh: trimesh.Trimesh, loops: list[np.ndarray]) -> trimesh.Trimesh:
    """Close each loop by a fan from its centroid (a flat-ish cap, as Slicer would have made)."""
    verts = [mesh.vertices]
    faces = [mesh.faces]
    n = len(mesh.vertices)
    for loop in loops:
        c = mesh.vertices[loop].mean(0)
        verts.append(c[None])
        faces.append(np.column_stack([loop, np.roll(loop, -1), np.full(len(loop), n)]))
        n += 1
    return trimesh.Trimesh(np.vstack(verts), np.vstack(faces), process=False)
