"""Where the robot enters the phantom: the trachea's end and the inward axis along the trachea.

The trachea is found by anatomy (:mod:`planner.world.mesh.ends`: the widest, longest, straightest end
of the tree), then its end is located whatever shape it has:

- a flat cap (a CT cut, Slicer's Plane Cut + Fill Holes, an open end closed by a fan) near that
  end: its centre;
- otherwise (a rough cut, a rounded blind end): the point on the trachea's axis where the lumen
  stops being a full tube, i.e. where rays across the axis first come back shorter than 0.8
  trachea radii, or the wall straight ahead is reached.

The inward axis is the line from the entry to the trachea's centreline just above the carina: the
rigid tube is straight and a real trachea curves, so this is the line it can follow deepest (a
CT cut need not be perpendicular to it either). An entry given without an axis gets the line
through cross-section centres down the trachea. The *entry cap* is what the robot passes through, however the entry was
found (detected, sidecar, ``--entry``): the faces of the trachea's end within the entry disk (the
trachea's radius around the axis, at or outside the entry plane). Everything in mm, phantom frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from trimesh.intersections import mesh_plane

from planner.core.errors import ConfigError, MeshError
from planner.world.geometry.polyline import unit
from planner.world.geometry.wall import Wall
from planner.world.mesh.ends import AirwayEnd, airway_ends

PLANE_TOL_MM = 0.5
"""Faces up to this far inside the entry plane still belong to the entry cap (a rough cut)."""


@dataclass(frozen=True)
class Entry:
    """Where the robot enters the phantom (the trachea's end)."""

    origin_mm: np.ndarray
    """(3,) centre of the trachea's end, phantom frame, mm."""
    axis: np.ndarray
    """(3,) unit vector pointing into the airway along the trachea."""
    radius_mm: float | None = None
    """Radius of the entry disk (the trachea's lumen radius at its end), mm; None when unknown."""
    source: str = "cap"
    """How it was found: 'sidecar', 'option' (--entry), 'cap' (flat cap at the trachea's end), 'end'
    (rough or rounded end of the trachea) or 'tree' (no skeleton: widest end)."""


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


def fit_axis(mesh: trimesh.Trimesh, origin: np.ndarray, axis: np.ndarray, radius: float) -> np.ndarray:
    """The trachea's inward axis: a line through the section centres 1-3 radii down from
    ``origin`` along the first guess ``axis``; the guess when the sections go astray."""
    guess = unit(axis)
    axis = guess
    for _ in range(3):  # sections normal to a wrong guess are ellipses: refit on the fitted axis
        d = _axis_through_sections(mesh, origin, axis, radius)
        if d is None or d @ guess < np.cos(np.radians(45)):  # the sections went astray
            break
        if d @ axis > np.cos(np.radians(0.5)):
            return d
        axis = d
    return axis


def _axis_through_sections(mesh, origin: np.ndarray, axis: np.ndarray, radius: float) -> np.ndarray | None:
    """(3,) unit line direction through ``origin`` and the section centres 1-3 radii down."""
    centres = [origin]
    for k in (1.0, 1.5, 2.0, 2.5, 3.0):
        c = _section_centre(mesh, origin, axis, k * radius, radius)
        if c is not None:
            centres.append(c)
    if len(centres) < 3:
        return None
    pts = np.asarray(centres)
    d = np.linalg.svd(pts - pts.mean(0))[2][0]
    return unit(d if d @ axis > 0 else -d)


def lumen_radius(wall: Wall, point: np.ndarray, axis: np.ndarray, rays: int = 12) -> float:
    """Median distance from ``point`` to the wall along ``rays`` directions across ``axis``, mm
    (inf when most rays escape)."""
    a = unit(axis)
    reach = 4.0 * float(wall.vertex_distance(point[None])[0]) + 20.0
    return float(np.median(wall.cast(point, _across(a, rays), reach, a)))


def _across(axis: np.ndarray, rays: int) -> np.ndarray:
    """(rays, 3) unit directions evenly around the unit ``axis``, at right angles to it."""
    u = unit(np.cross(axis, [1.0, 0, 0] if abs(axis[0]) < 0.9 else [0, 1.0, 0]))
    v = np.cross(axis, u)
    ang = 2 * np.pi * np.arange(rays) / rays
    return np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v


def detect_entry(mesh: trimesh.Trimesh, caps: list[dict], wall: Wall | None = None,
                 ends: list[AirwayEnd] | None = None) -> tuple[Entry, np.ndarray, AirwayEnd | None]:
    """The trachea's end by anatomy and its entry cap. Returns (Entry, cap face indices, the
    trachea's AirwayEnd or None when the lumen has no skeleton). MeshError if nothing is found."""
    wall = wall or Wall(mesh)
    ends = airway_ends(mesh, caps, wall) if ends is None else ends
    if not ends:
        if not caps:
            raise MeshError("no trachea found: the lumen has neither a skeleton with ends nor a flat cap; "
                            "give the entry with --entry X,Y,Z or in a sidecar NAME.json")
        cap = caps[0]
        axis = fit_axis(mesh, cap["centre_mm"], -cap["normal"], cap["radius_mm"])
        return Entry(cap["centre_mm"], axis, cap["radius_mm"], "cap"), cap["faces"], None
    end = ends[0]
    a0 = end.inward
    cap = _cap_at_end(end, caps, a0)
    # The entry cap is opened in the frame of the tube's axis, the entry's: the plane the robot
    # passes through (and the smooth SDF mirrors across) is normal to it, not to the fitted tangent
    # (10 deg apart on LIDC-IDRI 0066), else faces crossing that plane near the axis stay in the wall.
    if cap is not None:
        origin, r = cap["centre_mm"], float(cap["radius_mm"])
        axis = fit_axis(mesh, origin, -np.asarray(cap["normal"]), r)
        r_lumen = lumen_radius(wall, origin + axis * r, axis)
        faces = np.asarray(cap["faces"], int)
        if np.isfinite(r_lumen) and r < 0.85 * r_lumen:
            # only part of a rough cap is flat: centre it on the trachea's axis, open all of it
            origin, r = _on_axis(mesh, origin, axis, cap["normal"], r_lumen), r_lumen
            axis = _tube_axis(origin, end, fit_axis(mesh, origin, axis, r))
            faces = np.union1d(faces, entry_cap_faces(mesh, origin, axis, r))
            return Entry(origin, axis, r, "cap"), faces, end
        return Entry(origin, _tube_axis(origin, end, axis), r, "cap"), faces, end
    origin, r = _end_of_tube(wall, end, a0)
    axis = _tube_axis(origin, end, fit_axis(mesh, origin, a0, r))
    # the walk out ran along the skeleton's end, which a rough or oblique end bends off the lumen's
    # middle (a patient's origin sat 2.2 mm from the wall in a 7.6 mm lumen, so no tube could
    # enter): also try the origin on the line through the sections below, in the entry plane, and
    # keep whichever leaves the tube more room over its first millimetres
    centred = _on_axis(mesh, origin, axis, -axis, r)
    centred_axis = _tube_axis(centred, end, fit_axis(mesh, centred, axis, r))
    if _room_mm(wall, centred, centred_axis) > _room_mm(wall, origin, axis):
        origin, axis = centred, centred_axis
    return Entry(origin, axis, r, "end"), entry_cap_faces(mesh, origin, axis, r), end


def _room_mm(wall: Wall, origin: np.ndarray, axis: np.ndarray) -> float:
    """The least distance from the axis to the wall across it, 1-5 mm inside the entry, mm: how wide
    a straight tube entering there may be."""
    a = unit(axis)
    dirs = _across(a, 24)
    return min(float(np.min(wall.cast(origin + d * a, dirs, 60.0, a))) for d in (1.0, 2.0, 3.0, 5.0))


def _tube_axis(origin: np.ndarray, end: AirwayEnd, fitted: np.ndarray) -> np.ndarray:
    """The axis the rigid tube should follow: from the entry to the trachea's centreline 1.5
    radii above the carina. A real trachea curves (its first centimetres can lean 10 deg more than
    the rest), and the tube is straight: the local tangent at the cut would drive it into the wall
    half-way down. ``fitted`` (the tangent fitted at the end) is kept when the chord disagrees by
    more than 30 deg (a skeleton gone astray)."""
    p = end.points_mm
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    k = int(np.searchsorted(s, max(s[-1] - 1.5 * end.radius_mm, 0.5 * s[-1])))
    chord = p[min(k, len(p) - 1)] - origin
    if np.linalg.norm(chord) < 3.0 * end.radius_mm:
        return fitted
    chord = unit(chord)
    return chord if chord @ fitted > np.cos(np.radians(30.0)) else fitted


def _cap_at_end(end: AirwayEnd, caps: list[dict], inward: np.ndarray) -> dict | None:
    """The flat cap that closes this end: centre ahead of the skeleton end (within 3 radii
    outwards, 1 radius inwards), within one radius of its axis, facing outwards; the largest."""
    r = end.radius_mm
    best = None
    for c in caps:
        d = np.asarray(c["centre_mm"]) - end.tip_mm
        along = -float(d @ inward)
        radial = float(np.linalg.norm(d + along * inward))
        if -r <= along <= 3.0 * r + 2.0 and radial <= max(r, 2.0) and -np.asarray(c["normal"]) @ inward > 0.5 \
                and c["radius_mm"] >= 0.4 * r and (best is None or c["radius_mm"] > best["radius_mm"]):
            best = c
    return best


def _on_axis(mesh, origin: np.ndarray, axis: np.ndarray, normal: np.ndarray, radius: float) -> np.ndarray:
    """Where the line through the section centres 1-3 radii down meets the cap plane
    (``origin``, outward ``normal``)."""
    centres = [c for k in (1.0, 1.5, 2.0, 2.5, 3.0)
               if (c := _section_centre(mesh, origin, axis, k * radius, radius)) is not None]
    if len(centres) < 2:
        return origin
    pts = np.asarray(centres)
    mid = pts.mean(0)
    d = unit(np.linalg.svd(pts - mid)[2][0])
    den = float(d @ normal)
    if abs(den) < 1e-6:
        return origin
    return mid + d * float((origin - mid) @ normal) / den


def _end_of_tube(wall: Wall, end: AirwayEnd, inward: np.ndarray) -> tuple[np.ndarray, float]:
    """(origin (3,), radius mm) of a trachea end with no flat cap: walking outwards along the axis
    from one radius inside the skeleton end, the first point where the lumen is no longer a full
    tube (radius < 0.8 of the trachea's) or the wall ahead is within 0.5 mm."""
    out = -unit(inward)
    start = end.tip_mm + inward * end.radius_mm
    r_ref = lumen_radius(wall, start, inward)
    r_ref = r_ref if np.isfinite(r_ref) else end.radius_mm
    hit = wall.cast(start, out[None], 10.0 * r_ref + 20.0)[0]
    reach = float(hit) if np.isfinite(hit) else 3.0 * r_ref
    t = 0.0
    step = max(0.25, 0.05 * r_ref)
    while t + step < reach - PLANE_TOL_MM:
        r_t = lumen_radius(wall, start + (t + step) * out, inward)
        if not r_t >= 0.8 * r_ref:
            break
        t += step
    return start + t * out, r_ref


def entry_cap_faces(mesh: trimesh.Trimesh, origin: np.ndarray, axis: np.ndarray, radius: float) -> np.ndarray:
    """Face indices of the trachea's end within the entry disk: centroids at most
    ``PLANE_TOL_MM`` inside the entry plane (or anywhere outside it, up to 3 radii) and within
    ``radius`` + 1 mm of the axis. This is what the robot passes through."""
    c = np.asarray(mesh.triangles_center)
    a = unit(axis)
    d = c - np.asarray(origin, float)
    along = d @ a
    radial = np.linalg.norm(d - np.outer(along, a), axis=1)
    sel = (along <= PLANE_TOL_MM) & (along >= -3.0 * radius - 2.0) & (radial <= radius + 1.0)
    return np.nonzero(sel)[0]


def entry_from_options(mesh: trimesh.Trimesh, wall: Wall, origin: np.ndarray, axis: np.ndarray | None,
                       caps: list[dict], source: str) -> tuple[Entry, np.ndarray]:
    """The Entry and entry cap for an origin (and optional axis) given by a sidecar or ``--entry``.
    A flat cap at the origin is the cap; otherwise the faces in the entry disk. Without an axis,
    the first guess points from the origin to the middle of the lumen nearby; it is then fitted."""
    origin = np.asarray(origin, float)
    cap = _cap_near(origin, caps)
    if axis is None:
        guess = -np.asarray(cap["normal"]) if cap is not None else _towards_lumen(mesh, origin)
    else:
        guess = unit(axis)
    probe = origin + guess * 5.0
    r = lumen_radius(wall, probe, guess)
    r = float(cap["radius_mm"]) if cap is not None else (r if np.isfinite(r) else 8.0)
    a = fit_axis(mesh, origin, guess, r) if axis is None else unit(axis)
    faces = np.asarray(cap["faces"], int) if cap is not None else entry_cap_faces(mesh, origin, a, r)
    return Entry(origin, a, r, source), faces


def _cap_near(origin: np.ndarray, caps: list[dict]) -> dict | None:
    """The flat cap nearest ``origin`` (within its radius, at least 2 mm), else None."""
    best = None
    for c in caps:
        d = float(np.linalg.norm(np.asarray(c["centre_mm"]) - origin))
        if d <= max(2.0, c["radius_mm"]) and (best is None or d < best[0]):
            best = (d, c)
    return best[1] if best else None


def _towards_lumen(mesh: trimesh.Trimesh, origin: np.ndarray) -> np.ndarray:
    """(3,) unit: from ``origin`` towards the centroid of the surface within 40 mm (inwards at an
    end of the tree)."""
    v = np.asarray(mesh.vertices)
    near = v[np.linalg.norm(v - origin, axis=1) < 40.0]
    if len(near) < 10:
        raise MeshError("the --entry origin is not near the airway surface; give a point on the trachea's end (mm)")
    return unit(near.mean(0) - origin)


def parse_entry(text: str) -> tuple[np.ndarray, np.ndarray | None]:
    """``X,Y,Z`` or ``X,Y,Z:AX,AY,AZ`` (mm, phantom frame; the axis points into the airway, any
    length) -> (origin (3,), unit axis (3,) or None). ConfigError saying the form otherwise."""
    where, _, towards = str(text).strip().partition(":")
    try:
        o = np.array([float(v) for v in where.split(",")])
        a = None if not towards.strip() else np.array([float(v) for v in towards.split(",")])
    except ValueError:
        o, a = np.zeros(0), None
    if o.shape != (3,) or (a is not None and a.shape != (3,)) or not np.all(np.isfinite(o)) \
            or (a is not None and not (np.all(np.isfinite(a)) and np.linalg.norm(a) > 1e-9)):
        raise ConfigError(f"--entry {text!r}: give X,Y,Z (mm, the centre of the trachea's end) and optionally "
                          ":AX,AY,AZ (the direction into the trachea), e.g. --entry -12.5,160,-480:0,0.1,-1")
    return o, None if a is None else a / np.linalg.norm(a)
