"""Lumen meshes with known geometry for the collision, SDF and certification tests (and benchmarks).

``tube_mesh`` sweeps a circle (a regular polygon of ``sections`` sides) along a centreline with
rotation-minimising frames and closes both ends with flat caps, like a segmentation export. The
entry cap (at the first centreline point) is left out of the wall, as ``planner.world.phantom`` does.
Distances to a polygonal tube differ from the round tube's by at most the facet sagitta
``radius * (1 - cos(pi / sections))``; tests use that as their tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from planner.model.kinematics import entry_frame


@dataclass(frozen=True)
class Lumen:
    mesh: trimesh.Trimesh
    """Closed lumen (with both caps), outward normals, mm."""
    wall: trimesh.Trimesh
    """The lumen surface without the entry cap."""
    centreline_mm: np.ndarray
    """(P, 3) centreline, entry first."""
    radius_mm: float
    sections: int
    entry2phantom: np.ndarray
    """(4, 4) entry frame at the first centreline point, z into the lumen."""

    @property
    def facet_mm(self) -> float:
        """Largest distance between the polygonal and the round tube surface."""
        return self.radius_mm * (1 - np.cos(np.pi / self.sections))


def tube_mesh(centreline_mm: np.ndarray, radius_mm: float, sections: int = 96) -> Lumen:
    c = np.asarray(centreline_mm, float)
    t = np.gradient(c, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    # Rotation-minimising frames by the double reflection method (Wang et al. 2008).
    ref = np.array([1.0, 0, 0]) if abs(t[0, 0]) < 0.9 else np.array([0, 1.0, 0])
    r = ref - t[0] * (ref @ t[0])
    r /= np.linalg.norm(r)
    frames = [r]
    for i in range(len(c) - 1):
        v1 = c[i + 1] - c[i]
        c1 = v1 @ v1
        rL = r - (2 / c1) * (v1 @ r) * v1
        tL = t[i] - (2 / c1) * (v1 @ t[i]) * v1
        v2 = t[i + 1] - tL
        c2 = v2 @ v2
        r = rL - (2 / c2) * (v2 @ rL) * v2 if c2 > 1e-20 else rL
        frames.append(r)
    R = np.array(frames)
    S = np.cross(t, R)
    ang = np.linspace(0, 2 * np.pi, sections, endpoint=False)
    ring = np.cos(ang)[None, :, None] * R[:, None] + np.sin(ang)[None, :, None] * S[:, None]
    verts = (c[:, None] + radius_mm * ring).reshape(-1, 3)
    n, m = len(c), sections
    faces = []
    for i in range(n - 1):
        for j in range(m):
            a, b = i * m + j, i * m + (j + 1) % m
            a2, b2 = a + m, b + m
            faces += [[a, b, b2], [a, b2, a2]]
    side = np.array(faces)
    start = len(verts)
    end = start + 1
    verts = np.vstack([verts, c[0], c[-1]])
    cap0 = np.array([[start, (j + 1) % m, j] for j in range(m)])
    last = (n - 1) * m
    cap1 = np.array([[end, last + j, last + (j + 1) % m] for j in range(m)])
    closed = trimesh.Trimesh(verts, np.vstack([side, cap0, cap1]), process=False)
    if closed.volume < 0:
        closed.invert()
        side = side[:, ::-1]
    wall_faces = np.vstack([side, closed.faces[len(side) + m :]])
    wall = trimesh.Trimesh(verts, wall_faces, process=False)
    wall.remove_unreferenced_vertices()
    E = entry_frame(c[0], t[0])
    return Lumen(closed, wall, c, float(radius_mm), sections, E)


def straight_lumen(radius_mm: float = 6.0, length_mm: float = 160.0, sections: int = 128, step_mm: float = 2.0) -> Lumen:
    """A straight closed cylinder along +z from the origin (entry) to ``length_mm``."""
    z = np.linspace(0, length_mm, int(round(length_mm / step_mm)) + 1)
    return tube_mesh(np.c_[np.zeros_like(z), np.zeros_like(z), z], radius_mm, sections)


def bent_lumen(radius_mm: float = 6.0, straight_mm: float = 60.0, bend_radius_mm: float = 45.0,
               bend_deg: float = 70.0, tail_mm: float = 20.0, sections: int = 96, step_mm: float = 1.0) -> Lumen:
    """Straight along +z, then a torus section turning towards +y, then a straight tail."""
    b = np.radians(bend_deg)
    n_arc = max(int(np.ceil(bend_radius_mm * b / step_mm)), 2)
    phi = np.linspace(0, b, n_arc + 1)[1:]
    arc = np.c_[np.zeros_like(phi), bend_radius_mm * (1 - np.cos(phi)), straight_mm + bend_radius_mm * np.sin(phi)]
    d = np.array([0, np.sin(b), np.cos(b)])
    n_tail = max(int(np.ceil(tail_mm / step_mm)), 1)
    tail = arc[-1] + np.outer(np.linspace(0, tail_mm, n_tail + 1)[1:], d)
    z0 = np.linspace(0, straight_mm, int(np.ceil(straight_mm / step_mm)) + 1)
    first = np.c_[np.zeros_like(z0), np.zeros_like(z0), z0]
    return tube_mesh(np.vstack([first, arc, tail]), radius_mm, sections)

