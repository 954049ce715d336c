"""Where the robot enters the phantom: the trachea's cap and the inward axis along the trachea.

Segmentations are closed by flat caps wherever they were cut; the trachea is the widest terminal
branch, so its cap is the largest flat cap. Its centre is the entry origin; the inward axis is
fitted through the centres of cross-sections a little way down the trachea (the CT cut need not
be perpendicular to it). A mesh with no flat cap at all enters at the end of the widest terminal
branch of its airway tree. Everything in mm, phantom frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.intersections import mesh_plane

from planner.core.errors import MeshError
from planner.world.airway import build_tree
from planner.world.caps import flat_caps
from planner.world.polyline import unit


@dataclass(frozen=True)
class Entry:
    """Where the robot enters the phantom (the trachea cap)."""

    origin_mm: np.ndarray
    """(3,) centre of the trachea cap, phantom frame, mm."""
    axis: np.ndarray
    """(3,) unit vector pointing into the airway along the trachea."""
    radius_mm: float | None = None
    """Equivalent radius sqrt(area / pi) of the cap, mm (None when given by a sidecar)."""
    source: str = "cap"
    """How it was found: 'sidecar', 'cap' (largest flat cap) or 'tree' (widest terminal branch)."""


def _section_centre(mesh: trimesh.Trimesh, origin: np.ndarray, axis: np.ndarray, depth: float,
                    radius: float) -> np.ndarray | None:
    """Centroid of the cross-section of the lumen at ``depth`` mm along ``axis`` (curve-length
    weighted), using only the loop within 2 radii of the axis; None if the plane misses."""
    p0 = origin + depth * axis
    lines = mesh_plane(mesh, axis, p0)
    if len(lines) == 0:
        return None
    mid = lines.mean(1)
    off = mid - p0
    off -= np.outer(off @ axis, axis)
    near = np.linalg.norm(off, axis=1) < 2.0 * radius
    if near.sum() < 6:
        return None
    seg_len = np.linalg.norm(lines[near, 1] - lines[near, 0], axis=1)
    return (mid[near] * seg_len[:, None]).sum(0) / seg_len.sum()


def detect_entry(mesh: trimesh.Trimesh, caps: list[dict] | None = None) -> tuple[Entry, np.ndarray]:
    """The trachea cap (the largest flat cap) and the inward axis along the trachea.
    Returns (Entry, cap face indices). MeshError if the mesh has no flat cap at all."""
    caps = flat_caps(mesh) if caps is None else caps
    if not caps:
        raise MeshError("no flat cap found where the trachea was cut; give the entry (origin_mm, axis) in a sidecar NAME.json")
    cap = caps[0]
    origin = cap["centre_mm"]
    axis = -cap["normal"]
    r = cap["radius_mm"]
    # Fit the trachea's axis through section centres 1-3 cap radii down: the cut plane may be tilted.
    centres = [origin]
    for k in (1.0, 1.5, 2.0, 2.5, 3.0):
        c = _section_centre(mesh, origin, axis, k * r, r)
        if c is not None:
            centres.append(c)
    if len(centres) >= 3:
        pts = np.asarray(centres)
        _, _, vt = np.linalg.svd(pts - pts.mean(0))
        d = vt[0] if vt[0] @ axis > 0 else -vt[0]
        if d @ axis > np.cos(np.radians(45)):  # trust the fit unless the sections went astray
            axis = d
    return Entry(origin_mm=origin, axis=axis / np.linalg.norm(axis), radius_mm=r, source="cap"), cap["faces"]


def entry_from_tree(mesh: trimesh.Trimesh) -> Entry:
    """Entry for a mesh with no flat cap: the end of the widest terminal branch, axis into it."""
    tree = build_tree(mesh)
    t = tree.branches[0]
    return Entry(origin_mm=t.points_mm[0], axis=unit(t.points_mm[min(len(t.points_mm) - 1, 10)] - t.points_mm[0]),
                 radius_mm=float(t.mean_radius_mm), source="tree")
