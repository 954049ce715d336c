"""Airway models that are organ walls or solid organs, not lumens: anatomical atlases and CCF
reference organs (HuBMAP's trachea and main bronchi) draw the airway as tissue. The inside of
their surface is the wall of the trachea, with the lumen as a cavity open at the larynx (an open
cup), or a bronchus drawn as a solid tube; a lumen segmentation's inside is air.

Detection, from the geometry only: in the principal frame of the closed surface (its long axis
first), voxelise its inside; a lumen's sections across the long axis are discs, an organ wall's
are rings, a tissue wall enclosing a hole. Sustained rings, a cavity at least
:data:`MIN_CAVITY_MM` across over at least :data:`MIN_RUN_MM` and two cavity diameters of the
long axis, make the model an organ wall; anything less is a lumen and is left as it is.

Derivation of the airway, on the same voxels:

- the cavity: what the model holds with its mouth plugged (a cup's whole cavity, every closed
  branch whatever its direction), and the holes enclosed by tissue in the sections across each
  of the three principal axes (a hollow branch open at its end, at right angles to the long
  axis, is a ring across its own);
- the solid tubes: the tissue farther than a wall's thickness from the cavity, in long-axis
  section pieces that touch no cavity (a bronchus drawn solid); a piece that touches one is
  the wall of a tube, whole or cut obliquely, and the tissue closing a cavity's end is wall too;
- the airway is the largest connected piece of cavity + solid tubes, smoothed and meshed by
  marching cubes in the mesh's own frame; its only cuts are its mouths (:func:`mouth_caps`).

Everything in mm, in the mesh's frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from skimage.measure import marching_cubes

from planner.world.geometry.voxels import voxelize_interior

MIN_CAVITY_MM = 2.0
"""A hole in a section is a cavity when it is at least this wide (equivalent diameter): the
narrowest airway worth following; voxel slivers inside a solid are smaller."""
MIN_RUN_MM = 15.0
"""Rings must run at least this long (and two cavity diameters) along the long axis: a tube's
lumen, not a pit or a fold of a lumen surface."""
SMOOTH_MM = 1.5
"""Gaussian (sigma, mm) on the derived airway before meshing, three voxels of the 0.5 mm grid
such models are voxelised on: it rounds the terraced, faceted ends of solid tubes, so the
skeleton ends where the tube does (at 1.0 mm the left main bronchus's end moved 7 mm between
degraded copies of the HuBMAP model, at 1.5 and 2.0 mm under 2 mm), and shrinks a 12 mm
bronchus by sigma^2 / 2R ~ 0.2 mm. The price: cut ends under ~3 mm radius round off too, so a
whole-tree organ model keeps its branches to the lobar bronchi and segmental stubs merge into
them."""
VOXEL_BUDGET = 4_000_000
"""The detection grid's bound: the pitch grows on large meshes (a whole tree gets ~1 mm)."""
MIN_PITCH_MM = 0.5
"""The finest detection grid: a 1.5 mm wall is three voxels across."""


@dataclass(frozen=True)
class OrganWall:
    """What the sections showed (all mm)."""

    ring_run_mm: float
    """Length of the longest run of ring sections along the long axis."""
    cavity_diameter_mm: float
    """Median equivalent diameter of the cavity over that run."""
    wall_mm: float
    """Median wall thickness over that run (twice the largest inscribed half-width)."""
    open_ends: tuple
    """(first, last): whether each end of the run opens to the outside (a cup's mouth) rather
    than being closed by tissue (its floor)."""
    pitch_mm: float
    """Voxel size of the sections."""
    run: tuple
    """(first, last) section indices of the run along the long axis."""


def _principal_frame(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    """(rows (3, 3): the principal axes of the enclosed volume, longest first, a rotation;
    centre (3,) mm). Points go to the frame as ``(p - centre) @ rows.T``."""
    rows = np.array(mesh.principal_inertia_vectors, float)  # smallest moment (long axis) first
    if np.linalg.det(rows) < 0:
        rows[2] = -rows[2]
    return rows, np.asarray(mesh.center_mass, float)


def _plane_structure(axis: int, connected: bool) -> np.ndarray:
    """(3, 3, 3) structuring element joining neighbours within the planes across ``axis`` only:
    4-connected (``connected`` False: the background, so a ring with a diagonal gap still
    encloses) or 8-connected (True: the tissue)."""
    plane = np.ones((3, 3), bool) if connected else ndimage.generate_binary_structure(2, 1)
    s = np.zeros((3, 3, 3), bool)
    idx = [slice(None)] * 3
    idx[axis] = 1
    s[tuple(idx)] = plane
    return s


def section_cavities(tissue: np.ndarray, axis: int, pitch_mm: float) -> np.ndarray:
    """(same shape) bool: the holes of the tissue in each section across ``axis`` (voxels
    outside the tissue that the tissue encloses in that plane) at least :data:`MIN_CAVITY_MM`
    across."""
    holes = ndimage.binary_fill_holes(tissue, structure=_plane_structure(axis, False)) & ~tissue
    lab, n = ndimage.label(holes, structure=_plane_structure(axis, False))
    if n == 0:
        return holes
    area = np.bincount(lab.ravel())[1:] * pitch_mm ** 2
    big = np.concatenate([[False], 2.0 * np.sqrt(area / np.pi) >= MIN_CAVITY_MM])
    return big[lab]


def _ring_run(cav: np.ndarray, pitch_mm: float) -> tuple[int, int]:
    """[first, last] section index (along axis 0) of the longest run of sections holding a
    cavity (gaps of up to two sections bridged); (0, -1) when none."""
    has = cav.reshape(len(cav), -1).any(1)
    idx = np.nonzero(has)[0]
    if len(idx) == 0:
        return 0, -1
    breaks = np.nonzero(np.diff(idx) > 3)[0]
    starts = np.concatenate([[idx[0]], idx[breaks + 1]])
    ends = np.concatenate([idx[breaks], [idx[-1]]])
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def detect_organ_wall(tissue: np.ndarray, pitch_mm: float) -> tuple[OrganWall | None, np.ndarray]:
    """(OrganWall or None for a lumen, the long-axis section cavities (same shape)) of the
    voxelised inside ``tissue`` (long axis first) at ``pitch_mm``."""
    cav = section_cavities(tissue, 0, pitch_mm)
    first, last = _ring_run(cav, pitch_mm)
    if last < first:
        return None, cav
    run = cav[first:last + 1]
    areas = run.reshape(len(run), -1).sum(1) * pitch_mm ** 2
    diameter = float(np.median(2.0 * np.sqrt(areas[areas > 0] / np.pi)))
    length = (last - first + 1) * pitch_mm
    if length < max(MIN_RUN_MM, 2.0 * diameter):
        return None, cav
    thickness_mm = _wall_thickness(tissue[first:last + 1], run, pitch_mm)
    opened = tuple(_opens(tissue, cav[end], end + step) for end, step in ((first, -2), (last, 2)))
    return OrganWall(length, diameter, thickness_mm, opened, pitch_mm, (first, last)), cav


def _opens(tissue: np.ndarray, footprint: np.ndarray, beyond: int) -> bool:
    """Whether the cavity ``footprint`` (a section's cavity) meets open space at section
    ``beyond`` (less than half of it is tissue there), rather than a floor of tissue."""
    beyond = int(np.clip(beyond, 0, len(tissue) - 1))
    return bool(tissue[beyond][footprint].mean() < 0.5)


def _section_edt(mask: np.ndarray, axis: int, pitch_mm: float) -> np.ndarray:
    """Distance (mm) from each voxel of ``mask`` to the nearest voxel outside it within its own
    section across ``axis`` (a 2-D distance transform of every section at once: the step along
    ``axis`` is made too long to ever be the nearest)."""
    sampling = [pitch_mm] * 3
    sampling[axis] = 1e6
    return ndimage.distance_transform_edt(mask, sampling=sampling)


def _wall_thickness(tissue: np.ndarray, cav: np.ndarray, pitch_mm: float) -> float:
    """Median over sections of the thickness of the tissue around the cavity (section pieces
    touching a cavity), mm: twice its largest inscribed half-width."""
    edt = _section_edt(tissue, 0, pitch_mm)
    lab, n = ndimage.label(tissue, structure=_plane_structure(0, True))
    near = ndimage.binary_dilation(cav, structure=_plane_structure(0, True)) & tissue
    rings = np.unique(lab[near])
    rings = rings[rings > 0]
    if len(rings) == 0:
        return 0.0
    # the distance transform reaches the nearest outside voxel's centre, half a voxel beyond
    # the surface on either side: a wall of t voxels has 2 * max = t + 1 voxel
    return float(2.0 * np.median(ndimage.maximum(edt, lab, rings)) - pitch_mm)


def derive_airway(tissue: np.ndarray, cav_main: np.ndarray, found: OrganWall) -> np.ndarray:
    """(same shape) bool: the airway of an organ-wall model (``tissue``: its voxelised inside,
    long axis first; ``cav_main``: the long-axis section cavities): the cavity (what the cup
    holds, and the section cavities across all three axes), and the solid tubes: the tissue
    farther than ``found.wall_mm`` from the cavity in long-axis section pieces that touch no
    cavity (a piece that does is a tube's wall, whole or cut obliquely; the tissue closing a
    blind end is wall), their pinholes filled; its ends shaped (:func:`_shape_ends`); the
    largest 26-connected piece."""
    h = found.pitch_mm
    cavity = cav_main | section_cavities(tissue, 1, h) | section_cavities(tissue, 2, h) \
        | _held_by_cup(tissue, cav_main, found)
    cavity = _thick_pieces(cavity & ~tissue, 0.5 * MIN_CAVITY_MM, h)
    lab, n = ndimage.label(tissue, structure=_plane_structure(0, True))
    walled = np.zeros(n + 1, bool)
    walled[np.unique(lab[ndimage.binary_dilation(cavity) & tissue])] = True
    near = ndimage.distance_transform_edt(~cavity, sampling=h) <= found.wall_mm
    solid = ~walled[lab] & tissue & ~near
    solid = ndimage.binary_fill_holes(solid, structure=_plane_structure(0, False))
    airway = _shape_ends(cavity | solid, tissue, cav_main, found)
    lab3, n3 = ndimage.label(airway, structure=np.ones((3, 3, 3), bool))
    if n3 > 1:
        airway = lab3 == int(np.argmax(np.bincount(lab3.ravel())[1:])) + 1
    return airway


def _thick_pieces(mask: np.ndarray, radius_mm: float, pitch_mm: float) -> np.ndarray:
    """``mask`` without its 26-connected pieces that hold no ball of ``radius_mm`` (a hole in one
    section of a blocky end is a sliver, not a lumen)."""
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    if n == 0:
        return mask
    inscribed = np.asarray(ndimage.maximum(ndimage.distance_transform_edt(mask, sampling=pitch_mm), lab,
                                           np.arange(1, n + 1)))
    return np.concatenate([[False], inscribed >= radius_mm + 0.5 * pitch_mm])[lab]


def _held_by_cup(tissue: np.ndarray, cav: np.ndarray, found: OrganWall) -> np.ndarray:
    """(same shape) bool: what the model would hold with its mouths plugged (a plug of the
    mouth's lip, one section beyond it): the whole cavity of a cup, its branches too whatever
    their direction, as long as their ends are closed (sections find those that are open)."""
    plugged = tissue.copy()
    for end, step, is_open in ((found.run[0], -1, found.open_ends[0]), (found.run[1], 1, found.open_ends[1])):
        if is_open and 0 <= end + step < len(tissue):
            plugged[end + step] |= _mouth_lip(tissue, cav, end, found)
    return ndimage.binary_fill_holes(plugged) & ~plugged


def _shape_ends(airway: np.ndarray, tissue: np.ndarray, cav: np.ndarray, found: OrganWall) -> np.ndarray:
    """``airway`` with the ends of the ring run shaped as a lumen's would be.

    - A mouth (an open end) is cut flat at the last whole ring, within the tube's outline and a
      wall around it (where a rim cut obliquely leaves half-rings, sideways sections would add a
      ragged lip).
    - A floor (a closed end with solid tubes beyond it: a cup's bottom on the bronchi) is
      bridged: near it, the tissue that a closing by a ball one wall wide would add joins the
      airway. That opens the floor between the cavity and the tubes and rounds the ledge the
      wall would leave over them (a flat ledge one wall wide reads as a cut end), and it never
      reaches outside the tissue.
    """
    h = found.pitch_mm
    out = airway.copy()
    grow = max(1, int(np.ceil(found.wall_mm / h)))
    tip = max(1, int(np.ceil(0.5 * found.cavity_diameter_mm / h)))
    for end, step, is_open in ((found.run[0], -1, found.open_ends[0]), (found.run[1], 1, found.open_ends[1])):
        if is_open:
            lip = _mouth_lip(tissue, cav, end, found)
            for i in range(end + step, -1 if step < 0 else len(out), step):
                out[i] &= ~lip
            continue
        a, b = sorted((end - step * (tip + grow), end + step * 3 * grow))
        a, b = max(a, 0), min(b + 1, len(out))
        c, d = sorted((end + step, end + step * 2 * grow))
        if not (airway[max(c, 0):d + 1] & tissue[max(c, 0):d + 1]).any():
            continue  # a blind end: no solid tube beyond the floor to open into
        out[a:b] |= _closing(airway[a:b], found.wall_mm, h) & tissue[a:b]
    return out


def _mouth_lip(tissue: np.ndarray, cav: np.ndarray, end: int, found: OrganWall) -> np.ndarray:
    """(section shape) bool: the outline of the tube at the mouth section ``end`` (tissue and
    cavity, filled) grown by a wall: what lies beyond the mouth there is cut off."""
    plane = ndimage.generate_binary_structure(2, 1)
    outline = ndimage.binary_fill_holes(tissue[end] | cav[end], structure=plane)
    return ndimage.binary_dilation(outline, structure=plane, iterations=max(1, int(np.ceil(found.wall_mm / found.pitch_mm))))


def smooth_airway(airway: np.ndarray, tissue: np.ndarray, cav: np.ndarray, found: OrganWall) -> np.ndarray:
    """(same shape) float32 in [0, 1]: ``airway`` smoothed by a Gaussian of :data:`SMOOTH_MM`
    (its surface is the 0.5 level), each mouth kept a flat cut: the tube is mirrored beyond the
    mouth before smoothing and cut there after, so only the rest is rounded (a flat end is what
    the entry is found by)."""
    h = found.pitch_mm
    k = int(np.ceil(3.0 * SMOOTH_MM / h)) + 1
    ext = np.pad(airway, ((k, k), (0, 0), (0, 0)))
    mouths = [(end + k, step, _mouth_lip(tissue, cav, end, found))
              for end, step, is_open in ((found.run[0], -1, found.open_ends[0]), (found.run[1], 1, found.open_ends[1]))
              if is_open]
    for e, step, lip in mouths:
        for j in range(1, k + 1):
            ext[e + step * j] = (ext[e + step * j] & ~lip) | (ext[e - step * (j - 1)] & lip)
    out = ndimage.gaussian_filter(ext.astype(np.float32), SMOOTH_MM / h)
    for e, step, lip in mouths:
        # the cut: a shallow ramp through the 0.5 level half-way past the mouth section, so every
        # voxel edge across it meets the level on that plane (a step to 0 would move the crossing
        # with the smoothed value, terracing the cap); it only ever lowers the field
        beyond = (np.arange(len(out)) - (e + 0.5 * step)) * step
        ramp = (0.5 - 0.1 * beyond).astype(np.float32)
        out[:, lip] = np.minimum(out[:, lip], ramp[:, None])
    return out[k:-k]


def mesh_field(field: np.ndarray, vox2phys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) mm, faces (F, 3)) of the 0.5 level of ``field`` (voxel (i, j, k) at
    ``vox2phys @ (i, j, k, 1)``) by marching cubes on its own grid: a closed surface. (Not on a
    coarser one: marching cubes bevels a crease across one cell, and a mouth's rim bevelled
    0.7 mm deep no longer reads as a cut end.)"""
    verts, faces, _n, _v = marching_cubes(np.pad(field, 1), 0.5)
    return (verts - 1.0) @ vox2phys[:3, :3].T + vox2phys[:3, 3], faces.astype(np.int64)


def _closing(mask: np.ndarray, radius_mm: float, pitch_mm: float) -> np.ndarray:
    """Morphological closing of ``mask`` by a ball of ``radius_mm`` (by two distance transforms:
    a ball's dilation and erosion without its O(r^3) structuring element)."""
    pad = int(np.ceil(radius_mm / pitch_mm)) + 1
    m = np.pad(mask, pad)
    grown = ndimage.distance_transform_edt(~m, sampling=pitch_mm) <= radius_mm
    closed = ndimage.distance_transform_edt(grown, sampling=pitch_mm) > radius_mm
    return closed[pad:-pad, pad:-pad, pad:-pad]


@dataclass(frozen=True)
class OrganSections:
    """The voxels an organ-wall model was read on (long axis first) and what was derived."""

    tissue: np.ndarray
    """(nx, ny, nz) bool: the inside of the model's surface."""
    cavity: np.ndarray
    """(nx, ny, nz) bool: the long-axis section cavities (the rings' holes)."""
    airway: np.ndarray
    """(nx, ny, nz) bool: the derived airway (:func:`derive_airway`)."""
    found: OrganWall
    """What the sections showed."""
    vox2phys: np.ndarray
    """(4, 4): voxel (i, j, k, 1) to the mesh's frame, mm."""


def organ_sections(mesh: trimesh.Trimesh) -> OrganSections | None:
    """The voxel analysis of a closed surface ``mesh`` (mm) in its principal frame, with the
    derived airway when it is an organ wall; None for a lumen."""
    rows, centre = _principal_frame(mesh)
    local = trimesh.Trimesh((np.asarray(mesh.vertices) - centre) @ rows.T, mesh.faces, process=False)
    ext = np.asarray(local.extents, float)
    h = max(MIN_PITCH_MM, float(np.cbrt(np.prod(ext + 4.0) / VOXEL_BUDGET)))
    tissue, lo = voxelize_interior(local, h, margin_mm=2 * h)
    found, cav = detect_organ_wall(tissue, h)
    if found is None:
        return None
    vox2phys = np.eye(4)
    vox2phys[:3, :3] = h * rows.T
    vox2phys[:3, 3] = rows.T @ lo + centre
    airway = derive_airway(tissue, cav, found)
    if airway.sum() < 27:  # rings of slivers only: nothing to follow, leave the surface as it is
        return None
    return OrganSections(tissue, cav, airway, found, vox2phys)


def organ_lumen(mesh: trimesh.Trimesh, name: str) -> tuple[trimesh.Trimesh | None, list[str], list]:
    """(the derived airway surface, one warning, its mouths) when the closed surface ``mesh``
    (mm) is an organ wall or a solid organ with a cavity along its long axis; (None, [], []) for
    a lumen. The airway comes back closed, in ``mesh``'s frame, mm (not yet repaired or
    oriented). Each mouth is (point (3,), outward unit normal (3,)) of the plane it was cut in:
    the surface's only cut (:func:`mouth_caps`)."""
    sec = organ_sections(mesh)
    if sec is None:
        return None, [], []
    found, h = sec.found, sec.found.pitch_mm
    verts, faces = mesh_field(smooth_airway(sec.airway, sec.tissue, sec.cavity, found), sec.vox2phys)
    solid_ml = float((sec.airway & sec.tissue).sum()) * h ** 3 / 1000.0
    cavity_ml = float((sec.airway & ~sec.tissue).sum()) * h ** 3 / 1000.0
    ends = ["closed at both ends", "open at one end (a cup)", "open at both ends"][sum(found.open_ends)]
    what = "its cavity" + (f" ({cavity_ml:.1f} mL) and its solid tubes ({solid_ml:.1f} mL)" if solid_ml >= 0.05 else "")
    axis = sec.vox2phys[:3, 0] / h
    mouths = [(sec.vox2phys[:3, :3] @ [end + 0.5 * step, 0.0, 0.0] + sec.vox2phys[:3, 3], step * axis)
              for end, step, is_open in ((found.run[0], -1, found.open_ends[0]), (found.run[1], 1, found.open_ends[1]))
              if is_open]
    return trimesh.Trimesh(verts, faces, process=True), [
        f"{name}: an organ-wall model, not a lumen: its sections along the long axis are rings over "
        f"{found.ring_run_mm:.0f} mm (a {found.wall_mm:.1f} mm tissue wall around a {found.cavity_diameter_mm:.0f} mm "
        f"cavity, {ends}); the airway is {what}, meshed at {h:.2f} mm ({len(faces)} faces)"], mouths


def mouth_caps(mesh: trimesh.Trimesh, mouths: list) -> list[dict]:
    """The caps of a derived airway surface ``mesh`` (mm): for each mouth (point (3,), outward
    unit normal (3,)), its faces on that plane (within 0.25 mm, facing out within 30 deg, the
    largest edge-connected patch), as :func:`planner.world.geometry.caps.flat_caps` dicts; largest first.
    These are the surface's only cuts: the ends of its solid tubes were rounded by the smoothing,
    and a facet of a blocky end taken for a cut would anchor a skeleton end and fork the branch."""
    centre_f = np.asarray(mesh.triangles_center)
    normal_f = np.asarray(mesh.face_normals)
    area_f = np.asarray(mesh.area_faces)
    caps = []
    for point, normal in mouths:
        n = np.asarray(normal, float) / np.linalg.norm(normal)
        on = (np.abs((centre_f - point) @ n) < 0.25) & (normal_f @ n > np.cos(np.radians(30.0)))
        idx = np.nonzero(on)[0]
        if len(idx) < 3:
            continue
        sub = mesh.submesh([idx], append=True, only_watertight=False)
        parts = trimesh.graph.connected_components(sub.face_adjacency, nodes=np.arange(len(idx)))
        faces = idx[max(parts, key=lambda p: area_f[idx[p]].sum())]
        w = area_f[faces]
        caps.append({"faces": np.sort(faces), "centre_mm": (centre_f[faces] * w[:, None]).sum(0) / w.sum(),
                     "normal": n, "radius_mm": float(np.sqrt(w.sum() / np.pi))})
    return sorted(caps, key=lambda c: -c["radius_mm"])
