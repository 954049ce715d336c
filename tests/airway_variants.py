"""Airway trees with the defects real segmentations have near the trachea's cut, drawn by the
phantom generator (planner.world.generator) with extra pieces joined into the lumen: a larynx (a
wide, irregular chamber above a narrowing, the glottis, cut at the top of the scan), a blob (a
lump on the trachea's wall near the cut) and an island (a piece of lumen not connected to the
tree). Meshes in the generator's LPS mm, closed, without a sidecar (espin must find the entry and
the root on its own)."""

from __future__ import annotations

import numpy as np
import trimesh

from planner.world.generator.anatomy import DrawnBranch, draw_tree
from planner.world.generator.lumen_mesh import mesh_from_sdf, sdf_grid
from planner.world.geometry.polyline import unit

SEED = 3
"""The drawn tree every variant starts from."""

PITCH_MM = 0.9
"""Marching-cubes pitch (the generator's default)."""


def clean_branches(seed: int = SEED, generations: int = 3) -> list[DrawnBranch]:
    """The drawn tree (parents first, trachea cap centre at the origin, trachea towards -z)."""
    return draw_tree(seed, generations)


def _piece(name: str, parent: str | None, pts, rad, u, round_end: bool = True) -> DrawnBranch:
    """A piece of lumen; ``round_end``: ends blind and round (the generator cuts a childless
    branch flat, like a segmentation's cut end)."""
    return DrawnBranch(name, parent, 1, np.asarray(pts, float), np.asarray(rad, float), np.asarray(u, float),
                       children=["(round end)"] if round_end else [])


def with_larynx(branches: list[DrawnBranch], chamber_mm: float = 28.0, glottis_mm: float = 12.0,
                pouches_below_cut_mm: float = 7.0) -> list[DrawnBranch]:
    """``branches`` with a larynx above the trachea's cut: the trachea continues ``glottis_mm`` up
    into a narrowing (the glottis, 0.45 of its radius) and above it a chamber 1.5 times as wide and
    ``chamber_mm`` long, cut flat at the top, with a recess to one side (a ventricle) and two
    pouches to both sides ``pouches_below_cut_mm`` below the cut (the piriform sinuses, where a
    segmentation of the neck reaches them). Without the rooting through lumps, the tree was rooted
    on a pouch 7 mm below the entry and the real trachea named LMB (what the patient scan showed)."""
    t = branches[0]
    r = float(t.radius_mm[0])
    up = -unit(t.points_mm[1] - t.points_mm[0])
    side = unit(np.cross(up, [0.0, 1.0, 0.0]))
    s = np.linspace(0.0, glottis_mm + chamber_mm, 60)
    # radius profile from the trachea's cut upwards: r, narrowing to 0.45 r, widening to 1.5 r
    prof = np.interp(s, [0.0, 0.45 * glottis_mm, glottis_mm, glottis_mm + 6.0, glottis_mm + chamber_mm],
                     [r, 0.45 * r, 0.6 * r, 1.5 * r, 1.5 * r])
    pts = t.points_mm[0] + s[::-1, None] * up  # from the top of the scan down to the trachea
    larynx = _piece("Larynx", None, pts, prof[::-1], side)
    t.parent = "Larynx"
    larynx.children = [t.name]
    mid = t.points_mm[0] + (glottis_mm + 0.6 * chamber_mm) * up
    pieces = [_piece("Recess", "Larynx", [mid, mid + 1.6 * r * side], [0.7 * r, 0.55 * r], up)]
    at = pts[0] - pouches_below_cut_mm * up
    for k, sign in enumerate((1.0, -1.0)):
        pieces.append(_piece(f"Pouch{k}", "Larynx", [at, at + sign * 1.9 * r * side - 3.0 * up], [0.7 * r, 0.6 * r], up))
    larynx.children += [b.name for b in pieces]
    return [larynx, *branches, *pieces]


def with_blob(branches: list[DrawnBranch], below_cut_mm: float = 12.0, radius_scale: float = 0.6) -> list[DrawnBranch]:
    """``branches`` with a lump on the trachea's wall ``below_cut_mm`` below the cut: a round
    pouch of ``radius_scale`` trachea radii bulging out of one side."""
    t = branches[0]
    r = float(t.radius_mm[0])
    down = unit(t.points_mm[1] - t.points_mm[0])
    side = unit(np.cross(down, [0.0, 1.0, 0.0]))
    at = t.points_mm[0] + below_cut_mm * down
    blob = _piece("Blob", t.name, [at + 0.6 * r * side, at + (0.6 * r + 1.2 * radius_scale * r) * side],
                  [radius_scale * r, radius_scale * r], down)
    t.children.append("Blob")
    return [*branches, blob]


def with_island(branches: list[DrawnBranch], gap_mm: float = 6.0) -> list[DrawnBranch]:
    """``branches`` with a piece of lumen ``gap_mm`` beside the trachea near its cut, not joined
    to it (a vessel or an air pocket the segmentation kept)."""
    t = branches[0]
    r = float(t.radius_mm[0])
    down = unit(t.points_mm[1] - t.points_mm[0])
    side = unit(np.cross(down, [0.0, 1.0, 0.0]))
    at = t.points_mm[0] + 15.0 * down + (r + gap_mm + 0.5 * r) * side
    island = _piece("Island", t.name, [at, at + 25.0 * down], [0.5 * r, 0.5 * r], side, round_end=False)
    return [*branches, island]


def mesh_of(branches: list[DrawnBranch], pitch_mm: float = PITCH_MM) -> trimesh.Trimesh:
    """The lumen surface of ``branches`` (pieces with a parent are joined smoothly, an island is
    a separate shell: its parent is named but it is not among the parent's children)."""
    islands = [b for b in branches if b.parent is not None
               and not any(b.name in p.children for p in branches)]
    joined = [b for b in branches if b not in islands]
    sdf, lo = sdf_grid(joined, pitch_mm, 0.45)
    mesh = mesh_from_sdf(sdf, lo, pitch_mm)
    for b in islands:
        s, lo2 = sdf_grid([_piece(b.name, None, b.points_mm, b.radius_mm, b.plane_u, round_end=False)], pitch_mm, 0.45)
        mesh = trimesh.util.concatenate([mesh, mesh_from_sdf(s, lo2, pitch_mm)])
    return mesh


def cut_above(mesh: trimesh.Trimesh, origin_mm, up) -> trimesh.Trimesh:
    """``mesh`` cut by the plane through ``origin_mm`` (3,) with normal ``up`` (3,): the faces
    beyond it removed, the rim left open on the plane (the loader closes it, as it closes a
    surface clipped without capping)."""
    n = unit(up)
    o = np.asarray(origin_mm, float)
    beyond = (mesh.vertices - o) @ n > 0
    keep = ~beyond[mesh.faces].any(1)
    m = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    m.remove_unreferenced_vertices()
    v = m.vertices.copy()
    edges = m.edges_sorted
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    rim = np.unique(uniq[count == 1])
    v[rim] -= np.outer((v[rim] - o) @ n, n)
    m.vertices = v
    return m
