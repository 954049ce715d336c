"""Repair of a lumen surface as read: what can be repaired is, with a warning each; what cannot
is refused (MeshError, saying what to do).

- vertices merged, degenerate and duplicate faces removed;
- components: the largest one is the airway, the others are dropped;
- open boundary loops closed by fans (a warning says how many and how wide);
- normals made consistent and outward.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import trimesh

from planner.core.errors import MeshError


def repair_mesh(mesh: trimesh.Trimesh, name: str) -> tuple[trimesh.Trimesh, list[str]]:
    """(closed, outward-oriented mesh, warnings); ``mesh`` may be modified, ``name`` is the file
    name for messages."""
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
    if loops:
        spans = [float(np.ptp(mesh.vertices[lp], axis=0).max()) for lp in loops]
        mesh = close_loops(mesh, loops)
        warns.append(f"{name}: closed {len(loops)} open boundary loop(s) (largest {max(spans):.1f} mm across) with fan caps")
        mesh.merge_vertices()
    trimesh.repair.fix_winding(mesh)
    if not mesh.is_watertight:
        raise MeshError(f"{name} is not a closed surface even after repair (non-manifold edges or holes that are not "
                        "simple loops); fill the holes in Slicer or MeshLab and export again")
    if mesh.volume < 0:
        mesh.invert()
    return mesh, warns


def _largest_component(mesh: trimesh.Trimesh, name: str, warns: list[str]) -> trimesh.Trimesh:
    """The component of largest area (the airway); a warning when others are dropped."""
    parts = mesh.split(only_watertight=False)
    if len(parts) <= 1:
        return mesh
    sizes = np.array([p.area for p in parts])
    order = np.argsort(-sizes)
    dropped = int(sum(len(parts[i].faces) for i in order[1:]))
    warns.append(f"{name}: {len(parts)} separate components; kept the airway (largest, "
                 f"{len(parts[order[0]].faces)} faces), dropped {len(parts) - 1} others ({dropped} faces)")
    return parts[order[0]]


def boundary_loops(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """Open boundary loops as vertex index arrays (edges used by exactly one face)."""
    edges = mesh.edges_sorted
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = uniq[counts == 1]
    if len(boundary) == 0:
        return []
    g = nx.Graph()
    g.add_edges_from(map(tuple, boundary))
    loops = []
    for comp in nx.connected_components(g):
        sub = g.subgraph(comp)
        if all(d == 2 for _, d in sub.degree()) and len(comp) >= 3:
            cyc = [u for u, _ in nx.find_cycle(sub)]
            loops.append(np.asarray(cyc))
    return loops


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
