"""Morphometry of a named airway tree: the numbers a robot designer needs, per branch and per tree.

Per main, lobar and segmental bronchus (:data:`LOBAR`, a segmental bronchus is a child of a lobar
one): its angle from its parent and from the trachea's entry axis, deg, its length and its
diameter (the core's mean, mm), and its direction in the LPS patient frame. Per tree: the
trachea's length, diameter and curvature (the bow of its centreline off the chord, mm, and the turn
between its first and last 20 mm, deg), its tilt to the body axis (the chord against z, deg), how
far a straight rigid tube of the robot's diameter goes down the entry axis (the planner's
``tube_free_depth_mm``: exact FCL distances every 0.5 mm, clear of the wall by the margin) and
within a tilt about the entry point, the carina angle (RMB against LMB), the BI's number of
daughters (3: a trifurcation) and the patient frame with how it was decided.

Only names of ``high`` confidence are measured; the others are counted as dropped. Geometry in mm,
the phantom frame; directions reported in LPS (RAS flipped in x and y).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError
from planner.world.airway.patient_frame import patient_frame
from planner.world.airway.tree import AirwayTree, Branch
from planner.world.clearance.collision import CollisionModel
from planner.world.geometry.polyline import arclength, unit

MAIN = ("RMB", "LMB")
"""The main bronchi."""
LOBAR = ("RUL", "BI", "RML", "RLL", "LUL", "LLL", "Lingula")
"""The lobar bronchi (the BI and the lingula counted with them, as bronchoscopists do)."""
TRUSTED = "high"
"""The confidence level a name must have to feed the statistics."""
ENTRY_SKIP_MM = 5.0
"""Tube points this close to the entry lie on the cap's rim, not in the lumen (as the planner's)."""
TANGENT_MM = 20.0
"""The trachea's turn is taken between the tangents of its first and its last this many mm."""
BRANCH_COLUMNS = ("tree", "branch", "level", "parent", "generation", "confidence", "angle_from_parent_deg",
                  "angle_from_entry_deg", "length_mm", "diameter_mm", "dir_x_lps", "dir_y_lps", "dir_z_lps")
"""The per-branch table's columns."""
TREE_COLUMNS = ("tree", "frame", "frame_how", "trachea_length_mm", "trachea_diameter_mm", "trachea_bow_mm",
                "trachea_turn_deg", "trachea_tilt_deg", "trachea_x_lps", "trachea_y_lps", "trachea_z_lps",
                "bow_x_lps", "bow_y_lps", "bow_z_lps", "straight_reach_mm", "tilted_reach_mm", "reach_tilt_deg",
                "carina_angle_deg", "bi_daughters", "names_measured", "names_dropped", "dropped")
"""The per-tree table's columns."""


@dataclass(frozen=True)
class MorphometrySettings:
    """How the straight tube's reach is measured."""

    tube_diameter_mm: float = 5.0
    """Diameter of the straight rigid tube (the robot's, robot.toml ``rigid_tube_diameter_mm``), mm."""
    margin_mm: float = 0.3
    """Clearance the tube keeps from the wall (the planner's default margin), mm."""
    tilt_deg: float = 10.0
    """The tilted reach is the deepest within this angle of the entry axis, deg (0: not measured)."""
    length_mm: float = 300.0
    """The tube's length: no reach is longer, mm."""

    def __post_init__(self):
        if not 0.0 < float(self.tube_diameter_mm) <= 30.0:
            raise ConfigError(f"tube_diameter_mm must be in (0, 30] mm, got {self.tube_diameter_mm!r}")
        if not 0.0 <= float(self.margin_mm) <= 5.0:
            raise ConfigError(f"margin_mm must be in 0..5 mm, got {self.margin_mm!r}")
        if not 0.0 <= float(self.tilt_deg) <= 30.0:
            raise ConfigError(f"tilt_deg must be in 0..30 deg, got {self.tilt_deg!r}")
        if not 10.0 <= float(self.length_mm) <= 2000.0:
            raise ConfigError(f"length_mm must be in 10..2000 mm, got {self.length_mm!r}")


def level_of(tree: AirwayTree, b: Branch) -> str | None:
    """'trachea', 'main', 'lobar', 'segmental' (a child of a lobar bronchus that is not one
    itself) or None for the rest."""
    if b.parent is None:
        return "trachea"
    if b.name in MAIN:
        return "main"
    if b.name in LOBAR:
        return "lobar"
    return "segmental" if b.parent in LOBAR else None


def to_lps(frame: str) -> np.ndarray:
    """(3, 3) from the phantom frame ``frame`` ('LPS' or 'RAS') to LPS."""
    return np.diag([-1.0, -1.0, 1.0]) if frame.upper() == "RAS" else np.eye(3)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """The angle between two (3,) directions, deg."""
    return math.degrees(math.acos(float(np.clip(unit(a) @ unit(b), -1.0, 1.0))))


def branch_rows(tree: AirwayTree, entry_axis: np.ndarray, frame: str, label: str = "") -> tuple[list, list]:
    """(rows, dropped): a :data:`BRANCH_COLUMNS` dict per main, lobar and segmental bronchus of
    ``tree`` named with ``high`` confidence, and the names of those left out for a lower one.
    ``entry_axis`` (3,) unit into the trachea; ``frame`` the phantom's patient frame."""
    rows, dropped = [], []
    m = to_lps(frame)
    for b in tree.branches:
        level = level_of(tree, b)
        if level in (None, "trachea"):
            continue
        if b.confidence_level != TRUSTED:
            dropped.append(b.name)
            continue
        parent = tree.branch(b.parent)
        d = m @ unit(b.direction)
        rows.append({"tree": label, "branch": b.name, "level": level, "parent": b.parent, "generation": b.generation,
                     "confidence": round(float(b.name_confidence), 3),
                     "angle_from_parent_deg": round(angle_deg(b.direction, parent.direction), 2),
                     "angle_from_entry_deg": round(angle_deg(b.direction, entry_axis), 2),
                     "length_mm": round(float(b.length_mm), 2), "diameter_mm": round(2 * float(b.mean_radius_mm), 2),
                     "dir_x_lps": round(float(d[0]), 4), "dir_y_lps": round(float(d[1]), 4),
                     "dir_z_lps": round(float(d[2]), 4)})
    return rows, dropped


def trachea_shape(trachea: Branch, frame: str = "LPS") -> dict:
    """{'trachea_length_mm', 'trachea_diameter_mm', 'trachea_bow_mm' (the centreline's largest
    distance from its chord, entry to carina), 'trachea_turn_deg' (between the tangents of its
    first and last :data:`TANGENT_MM` of core), 'trachea_tilt_deg' (the chord against the body
    axis z), 'trachea_{x,y,z}_lps' (the chord's unit direction down the trachea, LPS) and
    'bow_{x,y,z}_lps' (the unit direction from the chord to the centreline's farthest point, LPS)}
    of the trachea in a phantom of patient frame ``frame``."""
    p = np.asarray(trachea.points_mm, float)
    chord = p[-1] - p[0]
    u = unit(chord)
    off = (p - p[0]) - np.outer((p - p[0]) @ u, u)
    core = p[trachea.core[0]:max(trachea.core[1], trachea.core[0] + 2)]
    s = arclength(core)
    n = min(TANGENT_MM, 0.5 * float(s[-1]))
    first = core[int(np.searchsorted(s, n))] - core[0]
    last = core[-1] - core[int(np.searchsorted(s, s[-1] - n))]
    m = to_lps(frame)
    far = off[int(np.argmax(np.linalg.norm(off, axis=1)))]
    bow = m @ (unit(far) if np.linalg.norm(far) > 1e-9 else np.zeros(3))
    down = m @ u
    return {"trachea_length_mm": round(float(trachea.length_mm), 2),
            "trachea_diameter_mm": round(2 * float(trachea.mean_radius_mm), 2),
            "trachea_bow_mm": round(float(np.linalg.norm(off, axis=1).max()), 2),
            "trachea_turn_deg": round(angle_deg(first, last), 2),
            "trachea_tilt_deg": round(angle_deg(-chord, np.array([0.0, 0.0, 1.0])), 2),
            **{f"trachea_{a}_lps": round(float(v), 4) for a, v in zip("xyz", down)},
            **{f"bow_{a}_lps": round(float(v), 4) for a, v in zip("xyz", bow)}}


def tube_reach_mm(collision: CollisionModel, origin_mm: np.ndarray, axes: np.ndarray, s: MorphometrySettings) -> np.ndarray:
    """(T,) how deep (mm from ``origin_mm``) the straight tube along each unit row of ``axes``
    (T, 3) stays ``s.margin_mm`` clear of the wall: the last 0.5 mm step before the first contact
    beyond :data:`ENTRY_SKIP_MM`, at most ``s.length_mm``."""
    a = np.arange(0.0, s.length_mm + 1e-9, 0.5)
    axes = np.atleast_2d(np.asarray(axes, float))
    pts = origin_mm[None, None, :] + a[None, :, None] * axes[:, None, :]
    clear = collision.point_signed_distance(pts.reshape(-1, 3)).reshape(len(axes), len(a))
    bad = (clear - s.tube_diameter_mm / 2 < s.margin_mm) & (a[None, :] > ENTRY_SKIP_MM)
    first = np.argmax(bad, axis=1)
    return np.where(bad.any(axis=1), a[first] - 0.5, a[-1])


def tilted_axes(axis: np.ndarray, tilt_rad: float, rings: int = 4) -> np.ndarray:
    """(T, 3) unit directions on ``rings`` cones (8 k directions on ring k) out to ``tilt_rad``
    about ``axis`` (3,), ``axis`` itself first."""
    axis = unit(axis)
    e1 = unit(np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0]))
    e2 = np.cross(axis, e1)
    out = [axis]
    for k in range(1, rings + 1):
        t = tilt_rad * k / rings
        for phi in np.linspace(0.0, 2 * math.pi, 8 * k, endpoint=False):
            out.append(math.cos(t) * axis + math.sin(t) * (math.cos(phi) * e1 + math.sin(phi) * e2))
    return np.asarray(out)


def reach(collision: CollisionModel, origin_mm: np.ndarray, axis: np.ndarray, s: MorphometrySettings) -> dict:
    """{'straight_reach_mm' (on the entry axis), 'tilted_reach_mm' (the deepest within
    ``s.tilt_deg``, a polar grid refined once around the best), 'reach_tilt_deg' (its tilt)}."""
    origin_mm, axis = np.asarray(origin_mm, float), unit(axis)
    straight = float(tube_reach_mm(collision, origin_mm, axis[None], s)[0])
    best, best_axis = straight, axis
    if s.tilt_deg > 0:
        grid = tilted_axes(axis, math.radians(s.tilt_deg))
        depth = tube_reach_mm(collision, origin_mm, grid, s)
        best_axis = grid[int(np.argmax(depth))]
        fine = tilted_axes(best_axis, math.radians(s.tilt_deg) / 4, rings=2)
        fine = fine[[angle_deg(f, axis) <= s.tilt_deg + 1e-9 for f in fine]]
        d2 = tube_reach_mm(collision, origin_mm, fine, s)
        best, best_axis = float(d2.max()), fine[int(np.argmax(d2))]
    return {"straight_reach_mm": round(straight, 2), "tilted_reach_mm": round(max(best, straight), 2),
            "reach_tilt_deg": round(angle_deg(best_axis, axis) if best > straight else 0.0, 2)}


def tree_row(phantom, rows: list, dropped: list, s: MorphometrySettings, label: str = "") -> dict:
    """The :data:`TREE_COLUMNS` dict of a loaded Phantom whose trusted branch ``rows`` and
    ``dropped`` names :func:`branch_rows` gave."""
    tree = phantom.tree
    pf = patient_frame(phantom)
    by = {r["branch"]: r for r in rows}
    carina = (round(angle_deg(tree.branch("RMB").direction, tree.branch("LMB").direction), 2)
              if "RMB" in by and "LMB" in by else None)
    bi = len(tree.branch("BI").children) if "BI" in by else None
    out = {"tree": label, "frame": pf.name, "frame_how": pf.how()}
    out.update(trachea_shape(tree.branches[0], pf.name))
    out.update(reach(CollisionModel.from_phantom(phantom), phantom.entry.origin_mm, phantom.entry.axis, s))
    out.update({"carina_angle_deg": carina, "bi_daughters": bi, "names_measured": len(rows),
                "names_dropped": len(dropped), "dropped": " ".join(dropped)})
    return out


def measure(phantom, settings: MorphometrySettings | None = None, label: str = "") -> tuple[list, dict]:
    """(branch rows, tree row) of a loaded Phantom (:func:`branch_rows`, :func:`tree_row`)."""
    s = settings or MorphometrySettings()
    pf = patient_frame(phantom)
    rows, dropped = branch_rows(phantom.tree, phantom.entry.axis, pf.name, label)
    return rows, tree_row(phantom, rows, dropped, s, label)
