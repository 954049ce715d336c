"""The straight rigid tube of a tilted insertion: where its axis runs, how deep it may go, which
tilts the final-pose problem starts from.

With ``InsertionSettings.max_tilt_rad > 0`` the tube pivots about the entry origin
(``planner.model.kinematics.tilt_rotation``): its axis is the line through the entry point along
the z axis of ``tube2phantom = entry2phantom @ tilt_rotation(tilt_x, tilt_y)``, and the tube
occupies that line from the entry (the pivot, where it crosses the entry plane) to the base. Over
one push the depth only grows and the tilt is held, so the tube is longest at the final depth: its
clearance there is the tube's clearance over the whole insertion. The problems see it through
:data:`TUBE_POINTS` samples of its axis from :data:`ENTRY_SKIP_MM` (the cap's rim at the very
entry is no wall contact, as for the untilted tube's depth limit) to the base, kept
``margin + tube radius`` inside the lumen by the same smooth SDF as the body. FCL certifies the
whole tube afterwards (planner.world.clearance.certify), as for the untilted tube.

The depth limit along a tilted axis (:func:`tube_depths`) and the deepest tilt within the limit
(:func:`deepest_tilt`) are measured on the smooth SDF, all directions in one numpy pass: they only
choose starts and bounds; the planner measures the deepest one again with FCL.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from planner.model.kinematics import tilt_rotation, tube2phantom
from planner.model.tube_tilt import tilt_angle_rad, tilt_from_axis
from planner.problems.insertion import ENTRY_SKIP_MM, InsertionTarget, Scene
from planner.problems.taylor_nlp import LocalSDF

TUBE_POINTS = 48
"""Samples of the tube's axis the problems constrain (from ENTRY_SKIP_MM to the base: 2 mm apart
at 100 mm of depth)."""


def tube_fractions(n: int = TUBE_POINTS) -> np.ndarray:
    """(n,) fractions 0..1 of the way from ENTRY_SKIP_MM to the base at which the tube is sampled."""
    return np.linspace(0.0, 1.0, n)


def tilted_frame(entry2phantom, tilt):
    """(4, 4) CasADi ``entry2phantom @ tilt_rotation(tilt[0], tilt[1])`` (symbols or numbers)."""
    return entry2phantom @ tilt_rotation(tilt[0], tilt[1])


def tube_axis_points(frame, depth_mm, n: int = TUBE_POINTS):
    """(3, n) CasADi points of the tube's axis from ENTRY_SKIP_MM to ``depth_mm`` (a symbol or a
    number), ``frame`` the tilted tube's (4, 4) frame at the pivot."""
    u = ENTRY_SKIP_MM + ca.DM(tube_fractions(n)).T * (depth_mm - ENTRY_SKIP_MM)  # (1, n)
    return ca.repmat(frame[:3, 3], 1, n) + frame[:3, 2] @ u


def tube_depths(sdf: LocalSDF, entry2phantom: np.ndarray, tilts: np.ndarray, radius_mm: float, margin_mm: float,
                length_mm: float, step_mm: float = 1.0) -> np.ndarray:
    """(T,) deepest base depth, mm, at which the straight tube of radius ``radius_mm`` along each
    tilt (T, 2) clears the smooth SDF's wall by ``margin_mm`` (beyond ENTRY_SKIP_MM), at most
    ``length_mm``; a second value (T,) in [0, 0.9): the least clearance above the margin up to that
    depth (clipped), which ranks equally deep tilts by how much room they leave."""
    tilts = np.atleast_2d(np.asarray(tilts, float))
    E = np.asarray(entry2phantom, float)
    frames = np.stack([tube2phantom(E, tx, ty) for tx, ty in tilts])  # (T, 4, 4)
    u = np.arange(ENTRY_SKIP_MM, length_mm + 1e-9, step_mm)
    T, U = len(tilts), len(u)
    depth = np.full(T, float(length_mm))
    room = np.full(T, 0.9)
    open_ = np.ones(T, bool)
    for start in range(0, U, 50):  # 50 mm at a time: most tilts meet the wall early
        uu = u[start:start + 50]
        idx = np.nonzero(open_)[0]
        if not len(idx):
            break
        pts = frames[idx, None, :3, 3] + uu[None, :, None] * frames[idx, None, :3, 2]  # (t, n, 3)
        v, _, _ = sdf.evaluate(pts.reshape(-1, 3))
        c = v.reshape(len(idx), len(uu)) - radius_mm - margin_mm
        bad = c < 0
        hit = bad.any(axis=1)
        first = np.argmax(bad, axis=1)
        for row, k in enumerate(idx):
            upto = first[row] if hit[row] else len(uu)
            if upto:
                room[k] = min(room[k], float(np.clip(c[row, :upto].min(), 0.0, 0.9)))
            if hit[row]:
                depth[k] = max(0.0, float(uu[first[row]] - step_mm))
                open_[k] = False
    return np.stack([depth, room])


def _polar_tilts(limit_rad: float, rings: int, centre=(0.0, 0.0), radius_rad: float | None = None) -> np.ndarray:
    """(T, 2) tilts on concentric rings (8 k directions on ring k) around ``centre`` out to
    ``radius_rad`` (default ``limit_rad``), the centre included, kept within ``limit_rad`` of the
    entry axis."""
    radius = limit_rad if radius_rad is None else radius_rad
    out = [np.asarray(centre, float)]
    for k in range(1, rings + 1):
        a = np.linspace(0.0, 2 * math.pi, 8 * k, endpoint=False)
        r = radius * k / rings
        out.append(np.column_stack([centre[0] + r * np.cos(a), centre[1] + r * np.sin(a)]))
    T = np.vstack(out)
    return T[tilt_angle_rad(T[:, 0], T[:, 1]) <= limit_rad + 1e-12]


def deepest_tilt(sdf: LocalSDF, entry2phantom: np.ndarray, limit_rad: float, radius_mm: float, margin_mm: float,
                 length_mm: float) -> tuple[np.ndarray, float]:
    """((tilt_x_rad, tilt_y_rad), depth_mm): the tilt within ``limit_rad`` of the entry axis along
    which the straight tube goes deepest by the smooth SDF (:func:`tube_depths`; ties to the one
    with the most room), from a polar grid of 81 directions refined on a finer one around the best."""
    best_tilt, best = np.zeros(2), -math.inf
    grid = _polar_tilts(limit_rad, 4)
    for _ in range(2):
        depth, room = tube_depths(sdf, entry2phantom, grid, radius_mm, margin_mm, length_mm)
        score = depth + room
        i = int(np.argmax(score))
        if score[i] > best + 1e-9:
            best, best_tilt = float(score[i]), grid[i]
        grid = _polar_tilts(limit_rad, 2, centre=tuple(best_tilt), radius_rad=limit_rad / 4)
    depth, _ = tube_depths(sdf, entry2phantom, best_tilt[None], radius_mm, margin_mm, length_mm)
    return best_tilt, float(depth[0])


def tilt_toward(entry2phantom: np.ndarray, direction: np.ndarray, angle_rad: float) -> np.ndarray | None:
    """(2,) the tilt that leans the tube by ``angle_rad`` towards the part of ``direction`` (3,)
    (phantom frame) across the entry axis; None when ``direction`` runs along the axis."""
    R = np.asarray(entry2phantom, float)[:3, :3]
    d = R.T @ np.asarray(direction, float)
    lateral = np.hypot(d[0], d[1])
    if lateral < 1e-6:
        return None
    s = math.sin(angle_rad)
    return np.array(tilt_from_axis([s * d[0] / lateral, s * d[1] / lateral, math.cos(angle_rad)]))


def library_tilts(scene: Scene, target: InsertionTarget, limit_rad: float) -> np.ndarray:
    """(T, 2) tilts the final-pose library tries: none, the deepest (the scene's), and leaning
    half and all the way towards the target's branch direction and towards the target point
    (distinct ones, none beyond ``limit_rad``)."""
    out = [np.zeros(2), np.asarray(scene.tube_tilt_rad, float)]
    toward_point = target.point_mm - scene.entry_origin
    for direction in (target.direction, toward_point):
        for frac in (0.5, 1.0):
            t = tilt_toward(scene.entry2phantom, direction, frac * limit_rad)
            if t is not None:
                out.append(t)
    kept: list[np.ndarray] = []
    for t in out:
        if tilt_angle_rad(t[0], t[1]) <= limit_rad + 1e-9 and all(np.max(np.abs(t - k)) > math.radians(0.25) for k in kept):
            kept.append(t)
    return np.array(kept)
