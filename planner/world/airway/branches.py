"""Branches from the tree's voxel paths: each path extended to where the branch really starts and
ends (the entry, a cut cap, or the blind wall ahead), re-centred and measured by cross-sections,
and summarised over its core (the tube away from both junctions).

A branch here is a dict (the fields of :class:`planner.world.airway.tree.Branch` plus ``key``, the
skeleton key node, and ``axis_core``, the range used for the junction fit); names come later.
All points in mm, phantom frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.world.airway.sections import cross_sections
from planner.world.geometry.polyline import arclength, path_length, resample, unit
from planner.world.geometry.wall import Wall


def core(pts, rad_start, rad_end, extra=0.5):
    """[i0, i1) of points farther than the junction radius (+extra) from both ends."""
    s = arclength(pts)
    i0 = int(np.searchsorted(s, rad_start + extra if rad_start > 0 else 0.0))
    i1 = int(np.searchsorted(s, s[-1] - (rad_end + extra if rad_end > 0 else 0.0), side="right"))
    if i1 - i0 < 2:
        m = len(pts)
        i0, i1 = m // 3, max(m // 3 + 1, (2 * m) // 3)
    return i0, max(i1, i0 + 1)


@dataclass(frozen=True)
class Paths:
    """The smoothed centreline paths of a skeleton tree."""

    order: list
    """Child keys, parents first."""
    by_key: dict
    """Key -> (parent key, points (M, 3) mm)."""
    kids: dict
    """Key -> child keys."""
    root: object
    """The root key."""


def make_branches(paths: Paths, wall: Wall, entry_origin, entry_axis, h: float, cap_of=None) -> list[dict]:
    """Branch dicts, parents first, from the smoothed voxel ``paths``.

    ``entry_origin`` (3,) or None; ``entry_axis`` (3,) or None; ``h``: point spacing, mm;
    ``cap_of``: leaf key -> its flat cap.
    """
    raw, raw_by_key, kids, root = paths.order, paths.by_key, paths.kids, paths.root
    cap_of = cap_of or {}
    junction_r = _junction_radii(raw, raw_by_key, kids, wall)
    out = []
    by_key = {}
    for c in raw:
        p, pts = raw_by_key[c]
        is_root = p == root
        is_leaf = not kids.get(c)
        if is_root and entry_origin is not None:
            pts = _from_entry(pts, np.asarray(entry_origin, float), wall, h)
        if is_leaf and c in cap_of:
            pts = _to_cap(pts, cap_of[c], h)
        elif is_leaf:
            pts = _to_blind_end(pts, wall, h)
        pts, rad = cross_sections(wall, pts)
        parent = None if is_root else by_key[p]
        if parent is not None:
            pts[0] = parent["points_mm"][-1]  # children start exactly where their parent ends
        r0 = 0.0 if is_root else junction_r.get(p, 0.0)
        r1 = 0.0 if is_leaf else junction_r.get(c, 0.0)
        axis_core, (i0, i1) = _core_ranges(pts, rad, r0, r1, parent, is_leaf)
        d = _core_direction(pts, i0, i1, entry_axis if is_root else None)
        rc = rad[i0:i1]
        b = {
            "key": c, "name": None, "parent": None if is_root else parent["key"],
            "generation": 0 if is_root else parent["generation"] + 1,
            "points_mm": pts, "radius_mm": rad,
            "length_mm": path_length(pts),
            "min_radius_mm": float(rc.min()), "mean_radius_mm": float(rc.mean()),
            "direction": d,
            "branching_angle_rad": None if is_root else float(np.arccos(np.clip(d @ parent["direction"], -1, 1))),
            "children": tuple(kids.get(c, [])), "core": (int(i0), int(i1)),
            "axis_core": (int(axis_core[0]), int(axis_core[1])),
        }
        by_key[c] = b
        out.append(b)
    return out


def _junction_radii(raw, raw_by_key, kids, wall: Wall) -> dict:
    """key -> wall distance at the junction (or entry) the key node stands for, mm."""
    junction_r = {}
    for c in raw:
        p, pts = raw_by_key[c]
        junction_r.setdefault(p, float(wall.vertex_distance(pts[:1])[0]))
        if kids.get(c):
            junction_r[c] = float(wall.vertex_distance(pts[-1:])[0])
    return junction_r


def _from_entry(pts: np.ndarray, entry_origin: np.ndarray, wall: Wall, h: float) -> np.ndarray:
    """The trachea reaching back to the entry: the skeleton stops ~1 radius short of the cap.
    Near the cap the skeleton wanders (the cap is a plane, not a tube): drop the first tracheal
    radius of it and run straight from the cap centre instead."""
    r_in = float(wall.vertex_distance(pts[len(pts) // 2:len(pts) // 2 + 1])[0])
    far = np.nonzero(np.linalg.norm(pts - entry_origin, axis=1) > r_in)[0]
    pts = pts[far[0]:] if len(far) else pts[-1:]
    return np.vstack([resample(np.vstack([entry_origin, pts[0]]), h)[:-1], pts])


def _to_cap(pts: np.ndarray, cap: dict, h: float) -> np.ndarray:
    """A cut end: as at the entry, the skeleton wanders near the cap; end straight at its centre."""
    cc = np.asarray(cap["centre_mm"], float)
    near = np.nonzero(np.linalg.norm(pts - cc, axis=1) <= 0.75 * cap["radius_mm"])[0]
    if len(near) and near[0] > 1:
        pts = pts[:near[0]]
    return np.vstack([pts, resample(np.vstack([pts[-1], cc]), h)[1:]])


def _to_blind_end(pts: np.ndarray, wall: Wall, h: float) -> np.ndarray:
    """Reach forward to the wall the branch ends at (a blind end), along its last 3 mm."""
    k = min(len(pts) - 1, max(2, int(round(3.0 / h))))
    d = unit(pts[-1] - pts[-1 - k])
    hit = wall.ray(pts[-1], d)
    if hit is not None and np.linalg.norm(hit[0] - pts[-1]) > h:
        ext = resample(np.vstack([pts[-1], hit[0]]), h)[1:]
        pts = np.vstack([pts, ext[:-1] if len(ext) > 1 else ext])
    return pts


def _core_ranges(pts, rad, r0: float, r1: float, parent: dict | None, is_leaf: bool):
    """(axis_core, core): index ranges [i0, i1) of ``pts`` for the junction fit and for the
    statistics. ``r0``, ``r1``: junction radii at the start and end (0 at the entry / a leaf)."""
    is_root = parent is None
    # For the axis, stay out of the whole bifurcation zone: about one parent radius past the
    # junction (the skeleton's junction can sit deep in it, where the nearest wall is the
    # carina ridge, close by).
    axis_core = core(pts, 0.0 if is_root else max(r0, parent["mean_radius_mm"]),
                     0.0 if is_leaf else max(r1, float(np.median(rad))))
    i0, i1 = core(pts, r0, r1)
    s = arclength(pts)
    if is_root:
        # the stretch next to the entry cap is measured to the cap itself: skip one radius there
        i0 = max(i0, int(np.searchsorted(s, float(np.median(rad)))))
    if is_leaf:
        # the last half millimetre runs into the cap's rim; and a short terminal stub is a tube
        # only in its distal half (the proximal half is still the bifurcation)
        i1 = min(i1, int(np.searchsorted(s, s[-1] - 0.5, side="right")))
        if not is_root:
            i0 = max(i0, min(int(np.searchsorted(s, 0.5 * s[-1])), i1 - 2))
    if i1 - i0 < 2:
        m = len(pts)
        i0, i1 = m // 3, max(m // 3 + 2, (2 * m) // 3)
        i1 = min(i1, m)
    return axis_core, (i0, i1)


def _core_direction(pts: np.ndarray, i0: int, i1: int, entry_axis=None) -> np.ndarray:
    """(3,) unit principal direction of ``pts[i0:i1]``, pointing towards the tip; the
    ``entry_axis`` (given for the trachea only) when the core is too short to fit."""
    core_pts = pts[i0:i1]
    if len(core_pts) >= 2:
        _, _, vt = np.linalg.svd(core_pts - core_pts.mean(0))
        d = vt[0]
    else:
        d = pts[-1] - pts[0]
    d = unit(d)
    if d @ (pts[-1] - pts[0]) < 0:
        d = -d
    if entry_axis is not None and len(core_pts) < 2:
        d = unit(entry_axis)
    return d
