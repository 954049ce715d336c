"""Segmentation label maps in: NIfTI (``.nii``, ``.nii.gz``: TotalSegmentator, ITK-SNAP, AirQuant)
and NRRD (``.nrrd``, and 3D Slicer's ``.seg.nrrd``), meshed into the lumen surface.

1. the airway label is chosen: the only non-zero value; else the ``label`` given (a sidecar's
   ``"label": N``); else, in a ``.seg.nrrd``, the segment named like an airway (airway, trachea,
   bronch...). Several labels and no way to tell: MeshError asking for ``"label"``;
2. the airway is its largest 26-connected component (others dropped, with a warning);
3. the mask, cropped to it, is resampled to an isotropic grid (the finest voxel spacing, at least
   0.5 mm, coarser if the grid would pass 16 M voxels) by trilinear interpolation, smoothed by a
   Gaussian of 0.6 grid steps (so 3 mm CT slices do not leave terraces that would read as caps) and
   meshed by marching cubes at the 0.5 level;
4. vertices are mapped through the image's voxel-to-physical transform (spacing, origin and
   direction): NIfTI's world frame is RAS+ by its convention, NRRD's is its ``space`` field (LPS for
   Slicer). The frame is returned so the names can say which side is the patient's right.

Everything returned is in millimetres in that physical frame.
"""

from __future__ import annotations

import re
from pathlib import Path

import nibabel
import nrrd
import numpy as np
from scipy import ndimage
from skimage.measure import marching_cubes

from planner.core.errors import MeshError

MAX_GRID_VOXELS = 16_000_000
"""The resampled grid stays under this many voxels (memory and time stay bounded)."""
_AIRWAY_NAME = re.compile(r"airway|trachea|bronch", re.IGNORECASE)
_SPACES = {"left-posterior-superior": "LPS", "right-anterior-superior": "RAS", "lps": "LPS", "ras": "RAS"}


def read_label_map(path: Path, fmt: str, label: int | None = None):
    """(vertices (N, 3) mm, faces (F, 3), frame 'LPS'|'RAS'|None, warnings) of the airway surface of
    the label map at ``path`` (``fmt``: its suffix, '.nii', '.nii.gz', '.nrrd' or '.seg.nrrd').
    MeshError, saying what to do, when it cannot be read or holds no airway."""
    if fmt in (".nii", ".nii.gz"):
        data, vox2phys, frame, names = _read_nifti(path)
    else:
        data, vox2phys, frame, names = _read_nrrd(path)
    warns: list[str] = []
    mask = _airway_mask(data, label, names, path.name, warns)
    verts, faces = mesh_mask(mask, vox2phys, path.name, warns)
    return verts, faces, frame, warns


def _read_nifti(path: Path):
    try:
        img = nibabel.load(str(path))
        data = np.asanyarray(img.dataobj)
    except Exception as e:  # nibabel raises many types for damaged files
        raise MeshError(f"cannot read {path.name} as NIfTI: {str(e).splitlines()[0] if str(e) else type(e).__name__}; "
                        "save the label map again") from e
    return np.squeeze(data), np.asarray(img.affine, float), "RAS", {}


def _read_nrrd(path: Path):
    try:
        data, hdr = nrrd.read(str(path))
    except Exception as e:  # pynrrd raises NRRDError, ValueError, OSError ...
        raise MeshError(f"cannot read {path.name} as NRRD: {str(e).splitlines()[0] if str(e) else type(e).__name__}; "
                        "save the segmentation again") from e
    dirs = hdr.get("space directions")
    origin = np.asarray(hdr.get("space origin", np.zeros(3)), float)
    names = {}
    if data.ndim == 4:  # Slicer >= 5 layered segmentation: (layer, i, j, k)
        layer, names = _seg_layer(hdr, data.shape[0])
        data = data[layer]
        dirs = [d for d in dirs if d is not None and np.all(np.isfinite(np.asarray(d, float)))]
    if dirs is None:
        mat = np.diag(np.asarray(hdr.get("spacings", [1.0, 1.0, 1.0]), float))
    else:
        mat = np.asarray(dirs, float)[-3:].T  # columns: the physical step of each voxel axis
    vox2phys = np.eye(4)
    vox2phys[:3, :3], vox2phys[:3, 3] = mat, origin
    space = str(hdr.get("space", "")).lower()
    names = names or _seg_names(hdr)
    return data, vox2phys, _SPACES.get(space), names


def _seg_names(hdr: dict) -> dict:
    """{label value: segment name} of a .seg.nrrd header (empty for a plain NRRD)."""
    out = {}
    for k, v in hdr.items():
        m = re.fullmatch(r"Segment(\d+)_Name", k)
        if m:
            out[int(hdr.get(f"Segment{m.group(1)}_LabelValue", int(m.group(1)) + 1))] = str(v)
    return out


def _seg_layer(hdr: dict, n_layers: int) -> tuple[int, dict]:
    """(layer index, {label: name} on it) of the airway segment of a layered .seg.nrrd."""
    names = {}
    best = 0
    for k, v in hdr.items():
        m = re.fullmatch(r"Segment(\d+)_Name", k)
        if m and _AIRWAY_NAME.search(str(v)):
            best = int(hdr.get(f"Segment{m.group(1)}_Layer", 0))
    for k, v in hdr.items():
        m = re.fullmatch(r"Segment(\d+)_Name", k)
        if m and int(hdr.get(f"Segment{m.group(1)}_Layer", 0)) == best:
            names[int(hdr.get(f"Segment{m.group(1)}_LabelValue", 1))] = str(v)
    return min(best, n_layers - 1), names


def _airway_mask(data: np.ndarray, label: int | None, names: dict, name: str, warns: list) -> np.ndarray:
    """Boolean mask of the airway's largest 26-connected component."""
    if data.ndim != 3:
        raise MeshError(f"{name} is a {data.ndim}-D image, not a 3-D label map; export the segmentation as a volume")
    values = np.unique(data[data != 0]) if data.size else np.zeros(0)
    if len(values) == 0:
        raise MeshError(f"{name} holds no labelled voxel (all zero); export the airway segmentation again")
    if label is None and len(values) > 1:
        named = [v for v, n in names.items() if _AIRWAY_NAME.search(n) and v in values]
        if not named:
            raise MeshError(f"{name} has {len(values)} labels ({', '.join(f'{v:g}' for v in values[:8])}"
                            f"{', ...' if len(values) > 8 else ''}); say which is the airway with "
                            "{\"label\": N} in a sidecar NAME.json")
        label = named[0]
    mask = data != 0 if label is None else data == label
    if not mask.any():
        raise MeshError(f"{name} has no voxel of label {label}; labels present: {', '.join(f'{v:g}' for v in values[:8])}")
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    if n > 1:
        sizes = np.bincount(lab.ravel())[1:]
        keep = int(np.argmax(sizes)) + 1
        warns.append(f"{name}: {n} separate labelled pieces; kept the airway (largest, {int(sizes.max())} voxels), "
                     f"dropped {n - 1} others ({int(sizes.sum() - sizes.max())} voxels)")
        mask = lab == keep
    return mask


def mesh_mask(mask: np.ndarray, vox2phys: np.ndarray, name: str, warns: list) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface (vertices (N, 3) physical mm, faces (F, 3)) of a boolean voxel
    ``mask`` whose voxel (i, j, k) sits at ``vox2phys @ (i, j, k, 1)`` (a (4, 4) transform)."""
    spacing = np.linalg.norm(vox2phys[:3, :3], axis=0)
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise MeshError(f"{name} has a degenerate voxel spacing {spacing.tolist()}; fix the image header")
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(0) - 2, 0)
    hi = np.minimum(idx.max(0) + 3, mask.shape)
    crop = np.pad(mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32), 2)
    lo = lo - 2
    extent_mm = np.asarray(crop.shape) * spacing
    pitch = max(float(spacing.min()), 0.5, float(np.cbrt(np.prod(extent_mm) / MAX_GRID_VOXELS)))
    step = pitch / spacing  # input voxels per output voxel, per axis
    shape = np.maximum(np.floor((np.asarray(crop.shape) - 1) / step).astype(int) + 1, 2)
    fine = ndimage.affine_transform(crop, step, output_shape=tuple(shape), order=1, mode="constant")
    fine = ndimage.gaussian_filter(fine, 0.6)
    fine = np.pad(fine, 1)  # closed surface even where the label touches the image border
    if fine.max() <= 0.5:
        raise MeshError(f"{name}: the airway label is too thin to mesh at {pitch:.2f} mm; check the segmentation")
    verts, faces, _n, _v = marching_cubes(fine, 0.5)
    ijk = lo + (verts - 1.0) * step
    phys = ijk @ vox2phys[:3, :3].T + vox2phys[:3, 3]
    warns.append(f"{name}: label map meshed by marching cubes at {pitch:.2f} mm ({len(faces)} faces)")
    return phys, faces.astype(np.int64)
