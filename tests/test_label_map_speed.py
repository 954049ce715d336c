"""The fast label-map path (a slab reader into uint8, the airway component searched in the box
of the labelled voxels, separable trilinear resampling) meshes what the whole-volume path
meshes, gives the same tree on the LIDC-IDRI 0066 label map, and keeps its memory bounded by the
image in uint8 plus the airway's box (tracemalloc, not the clock)."""

from __future__ import annotations

import gzip
import tracemalloc

import nibabel
import numpy as np
import pytest
from realdata import LIDC_LABEL, real_file
from scipy import ndimage
from skimage.measure import marching_cubes

from planner.core.cache import using_cache_dir
from planner.world.mesh import label_map
from planner.world.phantom import load_phantom


def _whole_volume_mesh(path):
    """The label map meshed the plain way: the volume as nibabel gives it, its components labelled
    over the whole image, the crop resampled by ndimage.affine_transform."""
    img = nibabel.load(str(path))
    mask = np.squeeze(np.asanyarray(img.dataobj)) != 0
    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), bool))
    if n > 1:
        mask = lab == int(np.argmax(np.bincount(lab.ravel())[1:])) + 1
    vox2phys = np.asarray(img.affine, float)
    spacing = np.linalg.norm(vox2phys[:3, :3], axis=0)
    idx = np.argwhere(mask)
    lo, hi = np.maximum(idx.min(0) - 2, 0), np.minimum(idx.max(0) + 3, mask.shape)
    crop = np.pad(mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].astype(np.float32), 2)
    lo = lo - 2
    pitch = max(float(spacing.min()), 0.5, float(np.cbrt(np.prod(np.asarray(crop.shape) * spacing)
                                                         / label_map.MAX_GRID_VOXELS)))
    step = pitch / spacing
    shape = np.maximum(np.floor((np.asarray(crop.shape) - 1) / step).astype(int) + 1, 2)
    fine = ndimage.affine_transform(crop, step, output_shape=tuple(shape), order=1, mode="constant")
    fine = np.pad(ndimage.gaussian_filter(fine, 0.6), 1)
    verts, faces, _n, _v = marching_cubes(fine, 0.5)
    phys = (lo + (verts - 1.0) * step) @ vox2phys[:3, :3].T + vox2phys[:3, 3]
    return phys, faces, idx.min(0), idx.max(0) + 1


@pytest.fixture(scope="module")
def lidc(tmp_path_factory):
    """(label map path, its whole-volume mesh as (verts, faces, box lo, box hi), a PLY of that
    mesh) of the LIDC-IDRI 0066 label map."""
    import trimesh

    path = real_file(LIDC_LABEL)
    ref = _whole_volume_mesh(path)
    ply = tmp_path_factory.mktemp("label") / "whole_volume.ply"
    trimesh.Trimesh(ref[0], ref[1], process=False).export(ply)  # float64 vertices
    ply.with_suffix(".json").write_text('{"frame": "RAS"}')  # what the NIfTI header says
    return path, ref, ply


def test_resampling_by_three_1d_passes_is_trilinear():
    a = np.random.default_rng(3).random((19, 23, 11)).astype(np.float32)
    for step in ([1.2, 0.7, 0.45], [0.5, 1.0, 2.2]):
        step = np.asarray(step)
        shape = tuple(np.maximum(np.floor((np.asarray(a.shape) - 1) / step).astype(int) + 1, 2))
        want = ndimage.affine_transform(a, step, output_shape=shape, order=1, mode="constant")
        np.testing.assert_allclose(label_map.resample_linear(a, step, shape), want, atol=1e-6)


def test_the_slab_reader_reads_what_nibabel_reads(tmp_path):
    vol = np.zeros((7, 5, 9), np.int16)
    vol[2:5, 1:4, 3:8] = 3
    vol[0, 0, 0] = 200
    affine = np.diag([0.5, 0.6, 0.7, 1.0])
    for name in ("a.nii", "a.nii.gz"):
        nibabel.save(nibabel.Nifti1Image(vol, affine), str(tmp_path / name))
        img = nibabel.load(str(tmp_path / name))
        got = label_map._small_labels(tmp_path / name, img.dataobj)
        assert got.dtype == np.uint8 and np.array_equal(got, vol)
    raw = (tmp_path / "a.nii.gz").read_bytes()
    plain = gzip.decompress(raw)
    two = tmp_path / "two_members.nii.gz"  # what some writers produce: the file in two gzip members
    two.write_bytes(gzip.compress(plain[:1000]) + gzip.compress(plain[1000:]))
    assert np.array_equal(label_map._small_labels(two, nibabel.load(str(two)).dataobj), vol)
    vol[0, 0, 0] = 300  # a value that does not fit uint8: the caller reads the plain way
    nibabel.save(nibabel.Nifti1Image(vol, affine), str(tmp_path / "big.nii.gz"))
    assert label_map._small_labels(tmp_path / "big.nii.gz", nibabel.load(str(tmp_path / "big.nii.gz")).dataobj) is None
    d, _a, _f, _n = label_map._read_nifti(tmp_path / "big.nii.gz")
    assert d.dtype == np.int16 and np.array_equal(d, vol)


def test_the_fast_path_meshes_what_the_whole_volume_path_meshes(lidc):
    path, (verts, faces, _lo, _hi), _ply = lidc
    v, f, frame, _w = label_map.read_label_map(path, ".nii.gz")
    assert frame == "RAS" and np.array_equal(f, faces)
    np.testing.assert_allclose(v, verts, atol=1e-3)  # float32 against float64 interpolation


def test_the_fast_path_gives_the_whole_volume_tree(lidc, tmp_path):
    path, _ref, ply = lidc
    with using_cache_dir(tmp_path / "cache"):
        a, b = load_phantom(ply), load_phantom(path)
        ta, tb = a.tree, b.tree
    assert ta.names() == tb.names()
    assert np.linalg.norm(a.entry.origin_mm - b.entry.origin_mm) < 0.5
    for x, y in zip(ta.branches, tb.branches):
        assert abs(x.length_mm - y.length_mm) <= 0.03 * x.length_mm + 0.1, x.name


def test_the_airway_voxels_stay_within_the_image_in_uint8_and_the_airway_box(lidc):
    """Memory without a clock: the traced peak of reading the airway voxels is bounded by one byte
    per image voxel plus a few bytes per voxel of the labelled box, and the crop is that box."""
    path, (_v, _f, lo, hi), _ply = lidc
    n_image = int(np.prod(nibabel.load(str(path)).shape))
    box = int(np.prod(hi - lo))
    tracemalloc.start()
    try:
        av = label_map.read_airway_voxels(path, ".nii.gz")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert av.mask.shape == tuple(hi - lo) and np.array_equal(av.offset_ijk, lo)
    assert peak < n_image + 10 * box + 2_000_000, (peak, n_image, box)
