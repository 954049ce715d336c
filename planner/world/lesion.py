"""A lesion as a clinician gives it: a label map or a mesh in the airway's world frame, or a point.

``--lesion FILE`` reads a label map (NIfTI, NRRD: meshed in its own header's physical frame by
:mod:`planner.world.mesh.label_map`, as an airway is) or a surface mesh, through the one reader
registry (:mod:`planner.world.mesh.readers`); ``--lesion X,Y,Z`` is a point in mm. A file whose
header names another patient frame than the phantom's (RAS against LPS) is turned into the
phantom's frame. Everything here is millimetres in the phantom frame.

The lesion is held as its closed surface (``surface``, None for a point) with its volume, and
answers what the route needs: the distance from any point to the lesion (0 inside it), its
centre, its volume-equivalent diameter and its bounding box. It may lie outside the airway (a
peripheral nodule), touch it, or sit inside a bronchus (an endoluminal tumour).

Refused, with one line: a file that holds no labelled voxel or no surface (MeshError, exit 3); a
lesion that does not come near the airway's bounds (another frame or grid, ConfigError, exit 2);
one larger than a lobe (a lung or lobe mask given by mistake, ConfigError).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage
from scipy.spatial import cKDTree

from planner.core.errors import ConfigError, MeshError
from planner.world.mesh.readers import mesh_format, read_mesh, reader_for

MAX_LESION_VOLUME_ML = 500.0
"""A lesion of more than this volume is refused: it is larger than a lung lobe (~0.5-1.5 L), so
the file is most likely a lung or lobe mask rather than a lesion."""

NEAR_AIRWAY_MM = 80.0
"""A lesion must come within this distance of the airway's bounding box, mm; farther, it is in
another frame or grid than the airway (peripheral nodules lie within ~50 mm of the segmented tree)."""


@dataclass(frozen=True)
class LesionVoxels:
    """The labelled voxels of a label-map lesion."""

    mask: np.ndarray
    """(I, J, K) bool: the lesion's voxels (its largest 26-connected piece)."""
    vox2phantom: np.ndarray
    """(4, 4) voxel index (i, j, k, 1) to the phantom frame, mm."""

    def contains(self, points_mm: np.ndarray) -> np.ndarray:
        """(N,) bool: which points (N, 3) fall in a labelled voxel."""
        ijk = np.rint((np.linalg.inv(self.vox2phantom) @ np.c_[points_mm, np.ones(len(points_mm))].T)[:3].T).astype(int)
        ok = np.all((ijk >= 0) & (ijk < self.mask.shape), axis=1)
        out = np.zeros(len(points_mm), bool)
        out[ok] = self.mask[tuple(ijk[ok].T)]
        return out


@dataclass(frozen=True)
class Lesion:
    """A lesion in the phantom frame, mm: points on its boundary, its volume and what it was read from."""

    spec: str
    """What the user gave (a file path or X,Y,Z)."""
    kind: str
    """'label map', 'mesh' or 'point'."""
    boundary_mm: np.ndarray
    """(S, 3) points on the lesion's boundary: the centres of its boundary voxels (label map), its
    vertices at most 0.5 mm apart (mesh), the point itself (point)."""
    pad_mm: float
    """How far the lesion reaches beyond its boundary points, mm (half a voxel for a label map)."""
    volume_mm3: float
    """Volume, mm^3 (voxel count x voxel volume; the enclosed volume of a mesh; 0 for a point)."""
    centre_mm: np.ndarray
    """(3,) centre of its volume (mean voxel centre, centre of mass, or the point)."""
    surface: trimesh.Trimesh | None = None
    """The closed surface of a mesh lesion (None otherwise)."""
    voxels: LesionVoxels | None = None
    """The voxels of a label-map lesion (None otherwise)."""
    notes: tuple = ()
    """What reading it changed or doubted (pieces dropped, a frame turned), one sentence each."""

    @property
    def diameter_mm(self) -> float:
        """Volume-equivalent diameter (the sphere of the same volume), mm."""
        return float(np.cbrt(6.0 * self.volume_mm3 / math.pi))

    @property
    def bounds_mm(self) -> np.ndarray:
        """(2, 3) lowest and highest corner of the lesion's bounding box."""
        b = np.asarray(self.boundary_mm, float)
        return np.vstack([b.min(0) - self.pad_mm, b.max(0) + self.pad_mm])

    @functools.cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self.boundary_mm)

    def distance_mm(self, points_mm) -> np.ndarray:
        """(N,) distance from points (N, 3) to the lesion, mm: 0 inside it; outside, to its nearest
        boundary point less :attr:`pad_mm` (good to the voxel or 0.5 mm vertex spacing)."""
        p = np.atleast_2d(np.asarray(points_mm, float))
        d, _ = self._tree.query(p)
        d = np.maximum(d - self.pad_mm, 0.0)
        return np.where(self.contains(p), 0.0, d)

    def nearest_mm(self, points_mm) -> np.ndarray:
        """(N, 3) the boundary point of the lesion nearest to each of ``points_mm`` (N, 3)."""
        _, i = self._tree.query(np.atleast_2d(np.asarray(points_mm, float)))
        return np.asarray(self.boundary_mm, float)[i]

    def contains(self, points_mm) -> np.ndarray:
        """(N,) bool: which points (N, 3) lie inside the lesion (none for a point lesion)."""
        p = np.atleast_2d(np.asarray(points_mm, float))
        lo, hi = self.bounds_mm
        inside = np.all((p >= lo) & (p <= hi), axis=1)
        if not inside.any() or (self.surface is None and self.voxels is None):
            return np.zeros(len(p), bool)
        if self.voxels is not None:
            inside[inside] = self.voxels.contains(p[inside])
        else:
            inside[inside] = self.surface.contains(p[inside])
        return inside

    def to_dict(self) -> dict:
        """The lesion as the summary and ``--json`` carry it."""
        return {"spec": self.spec, "kind": self.kind, "centre_mm": np.round(self.centre_mm, 3).tolist(),
                "diameter_mm": round(self.diameter_mm, 3), "volume_mm3": round(self.volume_mm3, 3),
                "bounds_mm": np.round(self.bounds_mm, 3).tolist()}


def parse_point(text: str) -> np.ndarray | None:
    """(3,) the point of an ``X,Y,Z`` text (mm; negatives allowed), None when it is not three
    numbers; ConfigError for a non-finite one."""
    parts = text.strip().split(",")
    if len(parts) != 3:
        return None
    try:
        p = np.array([float(v) for v in parts])
    except ValueError:
        return None
    if not np.all(np.isfinite(p)):
        raise ConfigError(f"--lesion {text!r}: the coordinates must be finite numbers (mm)")
    return p


def read_lesion(spec: str, phantom=None) -> Lesion:
    """The lesion ``spec`` (a label map or mesh file, or X,Y,Z in mm), in ``phantom``'s frame
    and checked against its airway when a phantom is given. MeshError / ConfigError, one line."""
    text = str(spec).strip()
    point = parse_point(text)
    if point is not None:
        lesion = Lesion(text, "point", point[None], 0.0, 0.0, point)
    else:
        lesion = _read_file(Path(text), phantom)
    if phantom is not None:
        check_lesion(lesion, phantom)
    return lesion


def _read_file(path: Path, phantom) -> Lesion:
    """The lesion of a label map or mesh file (see :func:`read_lesion`)."""
    if not path.is_file():
        raise ConfigError(f"--lesion {str(path)!r}: no such file; give a label map, a mesh or X,Y,Z in mm "
                          "(use --lesion=X,Y,Z when X is negative)")
    reader = reader_for(path)
    ph_frame = getattr(phantom, "frame", None) if getattr(phantom, "frame_source", "default") != "default" else None
    if reader is not None and reader.name == "label map":
        return _read_label_map(path, ph_frame)
    read = read_mesh(path)  # MeshError (exit 3) when it holds no surface
    surface = trimesh.Trimesh(np.asarray(read.mesh.vertices, float), np.asarray(read.mesh.faces), process=True)
    if len(surface.faces) == 0:
        raise MeshError(f"--lesion {path.name} holds no surface; export the lesion again")
    if not surface.is_watertight:
        surface.fill_holes()
    if surface.volume < 0:
        surface.invert()
    volume = float(abs(surface.volume))
    centre = np.asarray(surface.center_mass if volume > 0 else surface.vertices.mean(0), float)
    v, f = np.asarray(surface.vertices, float), np.asarray(surface.faces)
    if len(f) and float(np.linalg.norm(v[f[:, 0]] - v[f[:, 1]], axis=1).max()) > 0.5:
        v, _ = trimesh.remesh.subdivide_to_size(v, f, max_edge=0.5, max_iter=10)
    return Lesion(str(path), "mesh", np.asarray(v, float), 0.0, volume, centre, surface=surface)


def _read_label_map(path: Path, ph_frame: str | None) -> Lesion:
    """The voxels of a label-map lesion, in the phantom frame ``ph_frame`` (None: the file's own)."""
    # lazy: nibabel and pynrrd only for label maps; the voxel readers are label_map's own, so a
    # lesion is read in the same physical frame as an airway label map
    from planner.world.mesh import label_map

    fmt = mesh_format(path)
    data, vox2phys, frame, _names = (label_map._read_nifti if fmt in (".nii", ".nii.gz") else label_map._read_nrrd)(path)
    if data.ndim == 3 and not np.any(data != 0):
        raise MeshError(f"--lesion {path.name} holds no labelled voxel (all zero); export the lesion label again")
    notes: list[str] = []
    # every labelled voxel is lesion (whatever its value); its largest 26-connected piece is kept
    mask, offset_ijk = label_map._airway_mask((data != 0).astype(np.uint8), None, {}, path.name, notes)
    vox2phys = vox2phys.copy()
    vox2phys[:3, 3] += vox2phys[:3, :3] @ offset_ijk  # the mask is cropped: its voxel 0 is offset_ijk
    if frame and ph_frame and frame != ph_frame:
        vox2phys = np.diag([-1.0, -1.0, 1.0, 1.0]) @ vox2phys  # RAS and LPS differ by the sign of x and y
        notes.append(f"{path.name}: turned from its header's {frame} into the airway's {ph_frame}")
    ijk = np.argwhere(mask)
    inner = ndimage.binary_erosion(mask, structure=np.ones((3, 3, 3), bool), border_value=0)
    edge = np.argwhere(mask & ~inner)
    to_mm = lambda v: v @ vox2phys[:3, :3].T + vox2phys[:3, 3]  # noqa: E731
    spacing = np.linalg.norm(vox2phys[:3, :3], axis=0)
    return Lesion(str(path), "label map", to_mm(edge.astype(float)), 0.5 * float(spacing.mean()),
                  float(len(ijk) * abs(np.linalg.det(vox2phys[:3, :3]))), to_mm(ijk.mean(0)),
                  voxels=LesionVoxels(mask, vox2phys), notes=tuple(n.replace("the airway", "the lesion") for n in notes))


def check_lesion(lesion: Lesion, phantom) -> None:
    """ConfigError (one line) for a lesion larger than a lobe or nowhere near the airway's bounds."""
    name = Path(lesion.spec).name if lesion.kind != "point" else lesion.spec
    if lesion.volume_mm3 > MAX_LESION_VOLUME_ML * 1000.0:
        raise ConfigError(f"--lesion {name}: {lesion.volume_mm3 / 1000.0:.0f} mL ({lesion.diameter_mm:.0f} mm across) "
                          f"is larger than a lung lobe (limit {MAX_LESION_VOLUME_ML:g} mL); give the lesion's own label, "
                          "not a lung or lobe mask")
    lo, hi = np.asarray(phantom.mesh.bounds, float)
    llo, lhi = lesion.bounds_mm
    gap = np.maximum(0.0, np.maximum(lo - lhi, llo - hi))
    if float(np.linalg.norm(gap)) > NEAR_AIRWAY_MM:
        raise ConfigError(
            f"--lesion {name}: its box [{_fmt(llo)}]..[{_fmt(lhi)}] mm lies {float(np.linalg.norm(gap)):.0f} mm from the "
            f"airway's [{_fmt(lo)}]..[{_fmt(hi)}] mm: it is in another frame or grid than {phantom.path.name}; "
            "export both from the same CT")


def _fmt(v) -> str:
    return ", ".join(f"{x:.0f}" for x in v)
