"""Junctions moved to where the branches' tube axes meet.

Inside a bifurcation the lumen is no tube and thinning puts the junction, and the first
millimetres of each daughter, wherever the blob's medial axis runs (several mm off at a wide
carina). Each daughter's core axis (its first ``fit_mm``), extended backwards, passes close to the
parent's core axis extended forwards: the midpoint of their closest approach, averaged over the
daughters, is the junction. The parent then ends and the daughters start there, straight from/to
their cores. The radius statistics were taken before and stay; ``core`` is re-indexed.
"""

from __future__ import annotations

import numpy as np

from planner.world.airway.sections import cross_sections
from planner.world.geometry.polyline import path_length, resample, unit
from planner.world.geometry.wall import Wall


def refine_junctions(branches: list, wall: Wall, h: float, fit_mm: float = 6.0) -> None:
    """Move each junction of the branch dicts (:mod:`planner.world.airway.branches`) to the meeting
    point of the tube axes, in place; ``h`` is the point spacing, mm."""
    by = {b["key"]: b for b in branches}
    kids: dict = {}
    for b in branches:
        if b["parent"] is not None:
            kids.setdefault(b["parent"], []).append(b["key"])
    n_fit = max(2, int(round(fit_mm / h)))
    for pk, cks in kids.items():
        p = by[pk]
        J = _meeting_point(p, [by[ck] for ck in cks], n_fit, h)
        if J is None:
            continue
        P = p["points_mm"]
        r_j = float(wall.vertex_distance(P[-1:])[0])
        if np.linalg.norm(J - P[-1]) > 1.5 * max(r_j, h):
            continue  # the fit went astray: keep the skeleton's junction
        _end_parent_at(p, J, wall, h)
        for ck in cks:
            _start_child_at(by[ck], J, wall, h)


def _meeting_point(p: dict, children: list[dict], n_fit: int, h: float) -> np.ndarray | None:
    """(3,) mean closest-approach midpoint of the parent's core axis (its last ``n_fit`` points)
    and each child's (its first ``n_fit``), or None when no pair of axes meets where it should."""
    P, (i0, i1) = p["points_mm"], p["axis_core"]
    seg = P[max(i0, i1 - n_fit):i1]
    if len(seg) < 2:
        return None
    pd, pa = unit(seg[-1] - seg[0]), seg[-1]
    js = []
    for c in children:
        C, (j0, j1) = c["points_mm"], c["axis_core"]
        segc = C[j0:min(j1, j0 + n_fit)]
        if len(segc) < 2:
            continue
        cd, ca = unit(segc[-1] - segc[0]), segc[0]
        b_ = float(pd @ cd)
        den = 1.0 - b_ * b_
        if den < 1e-3:
            continue  # parallel axes: no meeting point
        w0 = pa - ca
        d_, e_ = float(pd @ w0), float(cd @ w0)
        s_ = (b_ * e_ - d_) / den
        t_ = (e_ - b_ * d_) / den
        if t_ > 0.0 or s_ < -2.0 * h:
            continue  # the axes meet beyond the daughter's core start or behind the parent's core
        js.append(0.5 * (pa + s_ * pd + ca + t_ * cd))
    return np.mean(js, axis=0) if js else None


def _end_parent_at(p: dict, J: np.ndarray, wall: Wall, h: float) -> None:
    """The parent runs straight from the end of its axis core to the junction ``J``."""
    P, i1 = p["points_mm"], p["axis_core"][1]
    tail = resample(np.vstack([P[i1 - 1], J]), h)[1:]
    newP = np.vstack([P[:i1], tail])
    p["radius_mm"] = np.concatenate([p["radius_mm"][:i1], cross_sections(wall, np.vstack([P[i1 - 1], tail]))[1][1:]])
    p["points_mm"] = newP
    p["length_mm"] = path_length(newP)
    m = len(newP)
    p["core"] = (min(p["core"][0], m - 2), min(p["core"][1], m))


def _start_child_at(c: dict, J: np.ndarray, wall: Wall, h: float) -> None:
    """The child runs straight from the junction ``J`` to the start of its axis core."""
    C, j0 = c["points_mm"], max(c["axis_core"][0], 1)
    head = resample(np.vstack([J, C[j0]]), h)[:-1]
    newC = np.vstack([head, C[j0:]])
    r_head = cross_sections(wall, np.vstack([head, C[j0]]))[1][:-1]
    c["radius_mm"] = np.concatenate([r_head, c["radius_mm"][j0:]])
    c["points_mm"] = newC
    shift = len(head) - j0
    # statistics core: same points where they survive, never before the new straight head
    k0, k1 = c["core"]
    k0, k1 = max(k0 + shift, len(head)), k1 + shift
    if k1 - k0 < 2:
        k0, k1 = len(head), min(len(newC), len(head) + max(2, k1 - k0))
    c["core"] = (k0, k1)
    c["axis_core"] = (c["axis_core"][0] + shift, c["axis_core"][1] + shift)
    c["length_mm"] = path_length(newC)
