"""Segmentation label maps in: NIfTI (``.nii``, ``.nii.gz``: TotalSegmentator, ITK-SNAP, AirQuant)
and NRRD (``.nrrd``, and 3D Slicer's ``.seg.nrrd``), meshed into the lumen surface.

1. the airway label is chosen: the only non-zero value; else the ``label`` given (a sidecar's
   ``"label": N``); else, in a ``.seg.nrrd``, the segment named like an airway (airway, trachea,
   bronch...). Several labels and no way to tell: MeshError asking for ``"label"``;
2. the airway is its largest 26-connected component (others dropped, with a warning), searched
   for in the box of the labelled voxels only (a CT volume is mostly zero; a NIfTI whose values
   are all 0..255 is read a slab at a time into uint8);
3. the mask, cropped to it with 2 voxels around, is resampled to an isotropic grid (the finest
   voxel spacing, at least 0.5 mm, coarser if the grid would pass 16 M voxels) by trilinear
   interpolation (three 1-D passes), smoothed by a Gaussian of 0.6 grid steps (so 3 mm CT slices
   do not leave terraces that would read as caps) and meshed by marching cubes at the 0.5 level;
4. vertices are mapped through the image's voxel-to-physical transform (spacing, origin and
   direction): NIfTI's world frame is RAS+ by its convention, NRRD's is its ``space`` field (LPS for
   Slicer). The frame is returned so the names can say which side is the patient's right.

Everything returned is in millimetres in that physical frame.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass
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


@dataclass(frozen=True)
class AirwayVoxels:
    """The airway of a label map as voxels: its largest 26-connected component, cropped."""

    mask: np.ndarray
    """(nx, ny, nz) bool, the component's bounding box."""
    offset_ijk: np.ndarray
    """(3,) int: the image voxel of ``mask[0, 0, 0]``."""
    vox2phys: np.ndarray
    """(4, 4): image voxel (i, j, k, 1) -> physical mm."""
    image_shape: tuple
    """The whole image's (nx, ny, nz)."""
    frame: str | None
    """'LPS', 'RAS' or None, as the header declares."""
    warnings: list
    """What the reader noted, one sentence each."""


def read_label_map(path: Path, fmt: str, label: int | None = None):
    """(vertices (N, 3) mm, faces (F, 3), frame 'LPS'|'RAS'|None, warnings) of the airway surface of
    the label map at ``path`` (``fmt``: its suffix, '.nii', '.nii.gz', '.nrrd' or '.seg.nrrd').
    MeshError, saying what to do, when it cannot be read or holds no airway."""
    av = read_airway_voxels(path, fmt, label)
    verts, faces = mesh_mask(av.mask, av.vox2phys, path.name, av.warnings, av.offset_ijk, av.image_shape)
    return verts, faces, av.frame, av.warnings


def read_airway_voxels(path: Path, fmt: str, label: int | None = None) -> AirwayVoxels:
    """The airway component of the label map at ``path`` (steps 1-2 above); MeshError as
    :func:`read_label_map`."""
    if fmt in (".nii", ".nii.gz"):
        data, vox2phys, frame, names = _read_nifti(path)
    else:
        data, vox2phys, frame, names = _read_nrrd(path)
    warns: list[str] = []
    mask, offset = _airway_mask(data, label, names, path.name, warns)
    return AirwayVoxels(mask, offset, vox2phys, tuple(data.shape), frame, warns)


def _read_nifti(path: Path):
    try:
        img = nibabel.load(str(path))
        data = _small_labels(path, img.dataobj)
        if data is None:
            data = np.asanyarray(img.dataobj)
    except Exception as e:  # nibabel raises many types for damaged files
        raise MeshError(f"cannot read {path.name} as NIfTI: {str(e).splitlines()[0] if str(e) else type(e).__name__}; "
                        "save the label map again") from e
    return np.squeeze(data), np.asarray(img.affine, float), "RAS", {}


def _small_labels(path: Path, proxy) -> np.ndarray | None:
    """The voxels of a NIfTI label map as uint8, read a slab at a time from the (gzipped) file, when
    every value is an integer 0..255 stored unscaled (a label map almost always is); else None.
    A 512 x 512 x 500 int16 map then costs 131 MB instead of 262 MB (or 1 GB as float64)."""
    dtype = np.dtype(proxy.dtype)
    if dtype.kind not in "iu" or proxy.slope != 1 or proxy.inter != 0 or getattr(proxy, "order", "F") != "F":
        return None
    shape = tuple(int(n) for n in proxy.shape)
    total = int(np.prod(shape))
    out = np.empty(total, np.uint8)
    pos, carry = 0, b""
    for chunk in _raw_chunks(path, int(proxy.offset)):
        buf = carry + chunk
        n = min(len(buf) // dtype.itemsize, total - pos)
        vals = np.frombuffer(buf, dtype, n)
        if n and (int(vals.min()) < 0 or int(vals.max()) > 255):
            return None
        out[pos:pos + n] = vals
        pos, carry = pos + n, buf[n * dtype.itemsize:]
        if pos == total:
            return out.reshape(shape, order="F")
    raise ValueError(f"the file ends after {pos} of its {total} voxels")


def _raw_chunks(path: Path, offset: int, size: int = 1 << 22):
    """The bytes of ``path`` (gunzipped when it is gzip; every member of a multi-member gzip) from
    byte ``offset`` on, in chunks of at most about ``size`` bytes."""
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
        f.seek(0)
        if not gz:
            f.seek(offset)
            while chunk := f.read(size):
                yield chunk
            return
        skip, d, tail = offset, zlib.decompressobj(31), b""
        while True:
            tail = tail or f.read(size // 16)
            chunk = d.decompress(tail, size) if tail else d.flush()
            tail = d.unconsumed_tail if tail else None
            if d.eof:  # the next gzip member, if any, is in unused_data
                tail, d = d.unused_data + (tail or b""), zlib.decompressobj(31)
            cut = min(skip, len(chunk))
            chunk, skip = chunk[cut:], skip - cut
            if chunk:
                yield chunk
            if tail is None:
                return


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


def _airway_mask(data: np.ndarray, label: int | None, names: dict, name: str,
                 warns: list) -> tuple[np.ndarray, np.ndarray]:
    """(boolean mask of the airway's largest 26-connected component, cropped to its bounding box;
    (3,) voxel index of the crop's first voxel in ``data``). Only the box of the labelled voxels is
    searched: a whole CT volume is mostly zero."""
    if data.ndim != 3:
        raise MeshError(f"{name} is a {data.ndim}-D image, not a 3-D label map; export the segmentation as a volume")
    box = nonzero_box(data)
    if box is None:
        raise MeshError(f"{name} holds no labelled voxel (all zero); export the airway segmentation again")
    sub = data[box]
    values = np.unique(sub[sub != 0])
    if label is None and len(values) > 1:
        named = [v for v, n in names.items() if _AIRWAY_NAME.search(n) and v in values]
        if not named:
            raise MeshError(f"{name} has {len(values)} labels ({', '.join(f'{v:g}' for v in values[:8])}"
                            f"{', ...' if len(values) > 8 else ''}); say which is the airway with "
                            "{\"label\": N} in a sidecar NAME.json")
        label = named[0]
    mask = sub != 0 if label is None else sub == label
    del sub
    if not mask.any():
        raise MeshError(f"{name} has no voxel of label {label}; labels present: {', '.join(f'{v:g}' for v in values[:8])}")
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    keep = 1
    if n > 1:
        sizes = np.bincount(lab.ravel())[1:]
        keep = int(np.argmax(sizes)) + 1
        warns.append(f"{name}: {n} separate labelled pieces; kept the airway (largest, {int(sizes.max())} voxels), "
                     f"dropped {n - 1} others ({int(sizes.sum() - sizes.max())} voxels)")
    piece = ndimage.find_objects(lab, max_label=keep)[keep - 1]
    mask = lab[piece] == keep
    return mask, np.array([b.start for b in box]) + [p.start for p in piece]


def nonzero_box(a: np.ndarray) -> tuple | None:
    """The tuple of slices of the smallest box holding every non-zero voxel of the 3-D ``a``
    (None when there is none), from two projections: no full-size index array."""
    xy = np.any(a, axis=2)
    z = np.flatnonzero(np.any(a, axis=(0, 1)))
    if len(z) == 0:
        return None
    x, y = np.flatnonzero(np.any(xy, axis=1)), np.flatnonzero(np.any(xy, axis=0))
    return slice(x[0], x[-1] + 1), slice(y[0], y[-1] + 1), slice(z[0], z[-1] + 1)


def resample_linear(a: np.ndarray, step: np.ndarray, shape: tuple) -> np.ndarray:
    """Trilinear resampling of the 3-D float32 ``a`` at the points ``step * (i, j, k)`` for
    ``(i, j, k) < shape`` (all inside ``a``): ``ndimage.affine_transform(a, step, output_shape=shape,
    order=1)`` done as three 1-D interpolations (trilinear is their product), the axes that
    shrink first: a few array passes instead of eight weighted reads per output voxel."""
    for ax in np.argsort(-np.asarray(step, float)):
        x = np.arange(shape[ax]) * float(step[ax])
        i0 = np.clip(np.floor(x).astype(np.int64), 0, a.shape[ax] - 2)
        f = (x - i0).astype(np.float32).reshape([-1 if k == ax else 1 for k in range(3)])
        a0 = np.take(a, i0, axis=ax)
        a1 = np.take(a, i0 + 1, axis=ax)
        a1 -= a0
        a1 *= f
        a0 += a1
        a = a0
    return a


def mesh_mask(mask: np.ndarray, vox2phys: np.ndarray, name: str, warns: list, offset_ijk: np.ndarray | None = None,
              image_shape: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Marching-cubes surface (vertices (N, 3) physical mm, faces (F, 3)) of a boolean voxel
    ``mask`` whose voxel (i, j, k) is the voxel ``offset_ijk + (i, j, k)`` of an image of
    ``image_shape`` (a crop of it; default: the mask is the whole image), at
    ``vox2phys @ (i, j, k, 1)`` (a (4, 4) transform). The label's box is meshed with 2 voxels of
    the image around it (where the image has them) and 2 of zeros."""
    spacing = np.linalg.norm(vox2phys[:3, :3], axis=0)
    if not np.all(np.isfinite(spacing)) or np.any(spacing <= 0):
        raise MeshError(f"{name} has a degenerate voxel spacing {spacing.tolist()}; fix the image header")
    box = nonzero_box(mask)
    if box is None:
        raise MeshError(f"{name}: the airway label is empty; check the segmentation")
    off = np.zeros(3, np.int64) if offset_ijk is None else np.asarray(offset_ijk, np.int64)
    full = np.asarray(mask.shape if image_shape is None else image_shape)
    start, stop = off + [b.start for b in box], off + [b.stop for b in box]
    lo, hi = np.maximum(start - 2, 0), np.minimum(stop + 2, full)
    tight = mask[box].astype(np.float32)
    crop = np.pad(tight, [(a + 2, b + 2) for a, b in zip(start - lo, hi - stop)])
    del tight
    lo = lo - 2
    extent_mm = np.asarray(crop.shape) * spacing
    pitch = max(float(spacing.min()), 0.5, float(np.cbrt(np.prod(extent_mm) / MAX_GRID_VOXELS)))
    step = pitch / spacing  # input voxels per output voxel, per axis
    shape = np.maximum(np.floor((np.asarray(crop.shape) - 1) / step).astype(int) + 1, 2)
    fine = resample_linear(crop, step, tuple(shape))
    del crop
    fine = ndimage.gaussian_filter(fine, 0.6)
    fine = np.pad(fine, 1)  # closed surface even where the label touches the image border
    if fine.max() <= 0.5:
        raise MeshError(f"{name}: the airway label is too thin to mesh at {pitch:.2f} mm; check the segmentation")
    verts, faces, _n, _v = marching_cubes(fine, 0.5)
    del fine
    ijk = lo + (verts - 1.0) * step
    phys = ijk @ vox2phys[:3, :3].T + vox2phys[:3, 3]
    warns.append(f"{name}: label map meshed by marching cubes at {pitch:.2f} mm ({len(faces)} faces)")
    return phys, faces.astype(np.int64)
