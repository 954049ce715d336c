"""The airway tree: centrelines with the lumen radius along them, as named branches.

Method (one pass, a few seconds for a whole segmentation, cached on disk by mesh sha256):

1. voxelise the interior of the closed lumen surface by ray parity along z
   (:mod:`planner.world.geometry.voxels`);
2. thin the voxel set to a one-voxel skeleton, every cut end anchored, and turn it into a graph
   of key nodes joined by voxel paths (:mod:`planner.world.geometry.skeleton`);
3. prune spurs (a leaf whose tip sticks out less than ``spur_mm`` beyond the lumen radius at its
   junction is a bump of the wall, not an airway), break loops by a shortest-path tree from the
   entry (:mod:`planner.world.geometry.topology`);
4. smooth each branch's voxel path, extend the trachea back to the entry and each leaf forward to
   the wall it ends at (skeletons stop about one radius short of an end), re-centre it and measure
   its radius by cross-sections (:mod:`planner.world.airway.branches`), and move each junction to where
   the tube axes meet (:mod:`planner.world.airway.junctions`);
5. name the branches: from the sidecar's ground truth when there is one (each found branch takes
   the name of the ground-truth centreline it runs along), else by anatomy and the patient frame:
   Trachea, RMB, LMB, RUL, BI, RML, RLL, LUL, LLL, ... (:mod:`planner.world.airway.naming`,
   :mod:`planner.world.airway.lobar_names`); and check the trachea is an adult's (13-25 mm across,
   90-150 mm long), with a warning naming the numbers when it is not.

The result is an :class:`planner.world.airway.tree.AirwayTree`; all geometry in mm, phantom frame.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from planner.core.cache import cache_path, load_json, store_json
from planner.core.errors import MeshError
from planner.core.hashing import settings_fields, sha256_json
from planner.world.airway.branches import Paths, make_branches
from planner.world.airway.junctions import refine_junctions
from planner.world.airway.lobar_names import trachea_warnings
from planner.world.airway.naming import name_branches
from planner.world.airway.tree import AIRWAY_VERSION, AirwayTree, Branch, TreeSettings
from planner.world.geometry.caps import flat_caps
from planner.world.geometry.polyline import chord_turn_deg, resample, smooth, unit
from planner.world.geometry.skeleton import anchored_skeleton, segments, skeleton_graph
from planner.world.geometry.topology import SkeletonGrid, tree_edges
from planner.world.geometry.voxels import voxelize_interior
from planner.world.geometry.wall import Wall


def build_tree(mesh, entry_origin_mm=None, entry_axis=None, ground_truth: dict | None = None,
               settings: TreeSettings | None = None, caps: list | None = None,
               frame: tuple = ("LPS", "default"), wall: Wall | None = None) -> AirwayTree:
    """Extract the AirwayTree of a closed lumen surface ``mesh`` (trimesh, mm).

    ``entry_origin_mm`` (3,) picks the root (the skeleton end nearest it); without it the root is
    the end of the widest terminal branch. ``entry_axis`` (3,) is the trachea's direction if its
    core is too short to fit one. ``caps``: the mesh's ``flat_caps`` and ``wall``: its
    :class:`Wall`, if already known.
    ``ground_truth`` (the sidecar's ``ground_truth``) names the branches; without it they get
    anatomical names from the geometry and ``frame`` ((frame, where from): the patient frame).
    Raises MeshError if no tree can be found.
    """
    s = settings or TreeSettings()
    warns: list[str] = []
    # Caps under 1 mm equivalent radius may be flat spots of the wall; the thin branches real
    # ones would end are long for their width, so thinning keeps them without an anchor.
    caps = flat_caps(mesh) if caps is None else caps
    caps = [c for c in caps if c["radius_mm"] >= 1.0]
    rcap = max([c["radius_mm"] for c in caps], default=0.0)
    s = _bounded_pitch(mesh, s, rcap)
    h = float(s.pitch_mm)
    inside, lo = voxelize_interior(mesh, h, s.max_voxels, margin_mm=rcap + 3 * h)
    if inside.sum() < 27:
        raise MeshError(f"the lumen holds fewer than 27 voxels of {h} mm: no airway to follow")
    g = skeleton_graph(anchored_skeleton(inside, lo, h, caps))
    if g.number_of_nodes() < 2:
        raise MeshError("the lumen has no centreline (its skeleton is a point); is it an airway?")
    S, node_vox = segments(g)
    node_pos = {k: lo + h * np.mean(np.asarray(v, float), axis=0) for k, v in node_vox.items()}
    wall = wall if wall is not None else Wall(mesh)
    anchored = _cap_ends(S, node_pos, caps, h)
    root = _root(S, node_pos, entry_origin_mm, wall, lo, h)
    edges = tree_edges(SkeletonGrid(S, node_vox, node_pos, h, lo), wall.vertex_distance, root, s.spur_mm, warns,
                       keep=anchored)
    if not edges:
        raise MeshError("the airway skeleton has a single end; the mesh is not a tube-like airway")
    _trachea_to_carina(edges, root, SkeletonGrid(S, node_vox, node_pos, h, lo), wall, warns)
    raw, raw_by_key, kids = _smoothed_paths(edges, root, node_pos, lo, h, s.smooth_window)
    # The root's own edge is the trachea: the root leaf is its start.
    if len(kids.get(root, [])) != 1:
        warns.append("the entry end of the skeleton branches immediately; the first branch is taken as the trachea")
    branches = make_branches(Paths(raw, raw_by_key, kids, root), wall, entry_origin_mm, entry_axis, h, anchored)
    refine_junctions(branches, wall, h)
    branches, warns2 = name_branches(branches, ground_truth, *frame)
    warns += warns2 + trachea_warnings(next(b for b in branches if b["parent"] is None))
    targets = _target_points(branches, wall)
    # Parent-first order, then right before left and by name: stable listings for the same tree.
    branches.sort(key=lambda b: (b["generation"], 0 if b["name"].startswith("R") else 1, b["name"]))
    final = [Branch(**{k: v for k, v in b.items() if k not in ("key", "axis_core")}) for b in branches]
    eo = final[0].points_mm[0]
    return AirwayTree(branches=final, entry_origin_mm=np.asarray(eo), settings=s, warnings=warns,
                      target_points=targets)


def _bounded_pitch(mesh, s: TreeSettings, rcap: float) -> TreeSettings:
    """``s``, with a coarser pitch when the grid around ``mesh`` (with the cap tails' margin
    ``rcap``) would exceed ``s.target_voxels`` voxels."""
    h = float(s.pitch_mm)
    ext = np.asarray(mesh.extents, float) + 2 * (rcap + 3 * h) + 3 * h
    if float(np.prod(ext / h)) > s.target_voxels:
        h = float(np.cbrt(np.prod(ext) / s.target_voxels))
        s = dataclasses.replace(s, pitch_mm=round(h, 4))
    return s


def _cap_ends(S, node_pos: dict, caps: list[dict], h: float) -> dict:
    """{skeleton end key: its flat cap}. One skeleton end per cap is the branch's end (the one
    nearest the cap centre); other ends near the cap are forks of the thinning and face the usual
    spur test."""
    anchored = {}
    for c in caps:
        near = [(float(np.linalg.norm(node_pos[n] - c["centre_mm"])), n) for n in S.nodes if S.degree(n) == 1]
        near = [x for x in near if x[0] < c["radius_mm"] + 2 * h]
        if near:
            anchored[min(near)[1]] = c
    return anchored


def _root(S, node_pos: dict, entry_origin_mm, wall: Wall, lo: np.ndarray, h: float):
    """The skeleton end the tree starts at: the one nearest the entry when it is known, else the
    trachea's, the end whose segment is widest (median wall distance along it)."""
    leaves = [n for n in S.nodes if S.degree(n) == 1]
    if not leaves:
        raise MeshError("the airway skeleton has no ends (only loops); the segmentation may be a closed blob")
    if entry_origin_mm is not None:
        eo = np.asarray(entry_origin_mm, float)
        return min(leaves, key=lambda n: np.linalg.norm(node_pos[n] - eo))

    def width(n):
        (_, _, data), = list(S.edges(n, data=True))[:1]
        pts = lo + h * np.asarray(data["path"], float)
        return float(np.median(wall.vertex_distance(pts)))

    return max(leaves, key=width)


LUMP_RADII = 2.5
"""A side piece of the trachea whose skeleton is at most this many lumen radii long (all its
branches together) is a lump of the wall (a blob, a recess of the larynx), not a branch..."""
LUMP_VOLUME = 0.1
"""...and so is a longer blind pouch (no branches) holding at most this fraction of the lumen
volume of the tube that continues (a recess of a larynx beside the whole bronchial tree)."""
THROUGH_DEG = 40.0
"""The trachea runs on through such a junction when the tube beyond turns less than this, deg."""


def _trachea_to_carina(edges: dict, root, grid: SkeletonGrid, wall: Wall, warns: list) -> None:
    """Extend the root's edge (the trachea) in place through every junction where the only
    branch that is not a lump of the wall (:data:`LUMP_RADII`, :data:`LUMP_VOLUME`) continues
    the tube (:data:`THROUGH_DEG`), so that the trachea runs from the entry through a larynx,
    its glottis and any blob near the cut down to the carina, the first junction of two real
    branches; the lumps are left out of the tree (said in ``warns``)."""
    kids: dict = {}
    for c, (p, _path) in edges.items():
        kids.setdefault(p, []).append(c)
    if len(kids.get(root, [])) != 1:
        return
    lo, h = grid.lo, grid.h
    mm = {}  # edge key -> its points, mm (computed on demand)

    def pts(c):
        if c not in mm:
            mm[c] = lo + h * np.asarray(edges[c][1], float)
        return mm[c]

    sizes: dict = {}

    def size(c):  # (skeleton length mm, lumen volume mm^3) of the subtree below edge c
        if c not in sizes:
            p = pts(c)
            seg = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
            r = float(np.median(wall.vertex_distance(p))) if len(p) else 0.0
            sub = [size(k) for k in kids.get(c, [])]
            sizes[c] = (seg + sum(a for a, _ in sub), seg * np.pi * r * r + sum(v for _, v in sub))
        return sizes[c]

    lumps = 0
    trunk = kids[root][0]
    while len(kids.get(trunk, [])) >= 2:
        junction = grid.node_pos[trunk]
        r = float(wall.vertex_distance(junction[None])[0])
        arms = {k: size(k) for k in kids[trunk]}
        main = max(arms, key=lambda k: arms[k][1])
        side = [k for k in arms if k != main]
        # a lump: short (however it branched inside), or one blind pouch small beside the tree beyond;
        # a link shorter than the radius to another junction is the same wide junction: the turn
        # is judged there
        link = kids.get(main) and float(np.linalg.norm(np.diff(pts(main), axis=0), axis=1).sum()) < r
        if any(arms[k][0] > LUMP_RADII * r and (kids.get(k) or arms[k][1] > LUMP_VOLUME * arms[main][1])
               for k in side) or (not link and chord_turn_deg(pts(trunk), pts(main), 2.0 * r) > THROUGH_DEG):
            break
        path = list(edges[trunk][1]) + list(edges[main][1])[1:]
        for k in side:
            _drop_subtree(edges, kids, k)
        del edges[trunk]
        edges[main] = (root, path)
        mm.pop(main, None)
        kids[root] = [main]
        lumps += len(side)
        trunk = main
    if lumps:
        warns.append(f"{lumps} lump(s) of the wall beside the trachea (a blob near the cut, a recess of the larynx) "
                     "are not branches: left out of the tree")


def _drop_subtree(edges: dict, kids: dict, c) -> None:
    """Remove edge ``c`` and every edge below it from ``edges`` (and ``kids``)."""
    stack = [c]
    while stack:
        k = stack.pop()
        stack.extend(kids.pop(k, []))
        edges.pop(k, None)


def _smoothed_paths(edges: dict, root, node_pos: dict, lo: np.ndarray, h: float, window: int):
    """Each edge's voxel path in mm, from its parent key node to its child's, smoothed and
    resampled to ``h``, breadth first from the root. Returns (child keys in that order,
    {key: (parent key, points (M, 3))}, {key: child keys})."""
    kids = {}
    for c, (p, _path) in edges.items():
        kids.setdefault(p, []).append(c)
    raw = []
    order = [c for c in kids.get(root, [])]
    raw_by_key = {}
    while order:
        c = order.pop(0)
        p, path = edges[c]
        pts = lo + h * np.asarray(path, float)
        pts[0] = node_pos[p]
        pts[-1] = node_pos[c]
        pts = resample(smooth(pts, window), h)
        raw_by_key[c] = (p, pts)
        raw.append(c)
        order.extend(kids.get(c, []))
    return raw, raw_by_key, kids


def _target_points(branches: list[dict], wall: Wall) -> dict:
    """{name: {'point_mm', 'normal'}}: for each branch of generation <= 3, the wall point straight
    ahead of its core's end and the inward normal there (where the ray hits)."""
    targets = {}
    for b in branches:
        if b["generation"] > 3:
            continue
        i = max(b["core"][1] - 1, 0)
        d = unit(b["points_mm"][-1] - b["points_mm"][i]) if len(b["points_mm"]) - 1 > i else b["direction"]
        hit = wall.ray(b["points_mm"][i], d) if np.linalg.norm(d) > 0 else None
        if hit is not None:
            targets[b["name"]] = {"point_mm": hit[0], "normal": hit[1]}
    return targets


def tree_cache_key(phantom, settings: TreeSettings, frame: tuple = ("LPS", "default")) -> str:
    """The disk-cache key of ``phantom``'s tree: its mesh (sha256), the tree code's version, the
    settings' fields (by name and value, as every settings key), the entry, ground truth, units and
    ``frame``."""
    return sha256_json({
        "mesh": phantom.sha256, "v": AIRWAY_VERSION, "settings": settings_fields(settings),
        "entry": np.round(phantom.entry.origin_mm, 6).tolist(), "gt": (phantom.sidecar or {}).get("ground_truth"),
        "units": phantom.units, "frame": list(frame), "axis": np.round(phantom.entry.axis, 6).tolist()})


def airway_tree(phantom, settings: TreeSettings | None = None, use_cache: bool = True,
                frame: tuple = ("LPS", "default")) -> AirwayTree:
    """The tree of a loaded Phantom, from the disk cache when this mesh (by sha256) was seen;
    ``frame``: (patient frame, where it came from) for the names."""
    s = settings or TreeSettings()
    gt = (phantom.sidecar or {}).get("ground_truth")
    cp = cache_path("tree", tree_cache_key(phantom, s, frame), ".json")
    cached = load_json(cp) if use_cache else None
    if cached is not None:
        try:
            return AirwayTree.from_json(cached, s)
        except (ValueError, KeyError, TypeError):
            pass  # an entry of another layout is rebuilt below
    tree = build_tree(phantom.mesh, phantom.entry.origin_mm, phantom.entry.axis, gt, s, caps=phantom.caps, frame=frame,
                      wall=phantom.lumen_wall)
    if use_cache:
        store_json(cp, tree.to_json())
    return tree
