"""Synthetic organ-wall airway models (what anatomical atlases and CCF reference organs look like):
the inside of the surface is tissue, with the lumen a cavity open at the top, or solid tubes. Built
on a voxel grid from signed distances and meshed by marching cubes, mm, +z superior (LPS)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy import ndimage
from skimage.measure import marching_cubes

from planner.world.geometry.voxels import voxelize_interior


def _mesh(inside: np.ndarray, lo: np.ndarray, h: float) -> trimesh.Trimesh:
    """The closed, outward surface of a voxel set (node (i, j, k) at lo + h (i, j, k)), mm."""
    v, f, _n, _v = marching_cubes(np.pad(ndimage.gaussian_filter(inside.astype(np.float32), 0.6), 1), 0.5)
    m = trimesh.Trimesh((v - 1.0) * h + lo, f, process=True)
    if m.volume < 0:
        m.invert()
    return m


def _capsule_sdf(p: np.ndarray, a: np.ndarray, b: np.ndarray, r: float) -> np.ndarray:
    """Signed distance (..., ) of points p (..., 3) to the segment a-b grown by r (negative inside)."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(p - (a + t[..., None] * ab), axis=-1) - r


@dataclass(frozen=True)
class CupModel:
    """A trachea drawn as a tissue wall around an open cup, on two solid main bronchi."""

    mesh: trimesh.Trimesh
    """The organ surface (closed, outward), mm."""
    mouth_mm: np.ndarray
    """(3,) centre of the cup's opening (where the robot enters)."""
    carina_mm: np.ndarray
    """(3,) where the bronchi leave the trachea's axis."""
    cavity_radius_mm: float
    right_tip_mm: np.ndarray
    """(3,) end of the right main bronchus's axis (shorter, wider, steeper; towards -x)."""
    left_tip_mm: np.ndarray


def cup_model(cavity_radius_mm: float = 8.0, wall_mm: float = 3.0, trachea_mm: float = 110.0,
              pitch_mm: float = 0.5) -> CupModel:
    """An organ-wall trachea (a thick-walled tube along z, open at the top, closed by a floor at
    the carina) on two solid main bronchi: the right 25 mm long, 7 mm radius, 25 deg off the
    axis towards -x (the patient's right in LPS); the left 50 mm, 5.5 mm, 45 deg towards +x."""
    R, w = cavity_radius_mm, wall_mm
    carina = np.zeros(3)
    top = np.array([0.0, 0.0, trachea_mm])
    right_dir = np.array([-np.sin(np.radians(25)), 0.0, -np.cos(np.radians(25))])
    left_dir = np.array([np.sin(np.radians(45)), 0.0, -np.cos(np.radians(45))])
    rt, lt = carina + 25.0 * right_dir, carina + 50.0 * left_dir
    h = pitch_mm
    lo = np.array([-45.0, -20.0, -45.0])
    hi = np.array([45.0, 20.0, trachea_mm + 2.0])
    ax = [np.arange(lo[i], hi[i] + h, h) for i in range(3)]
    p = np.stack(np.meshgrid(*ax, indexing="ij"), -1)
    # the organ: the trachea's outer tube (down to the floor below the carina) and the bronchi
    outer = np.minimum(_capsule_sdf(p, carina + np.array([0, 0, 0.5 * R]), top + np.array([0, 0, 50.0]), R + w),
                       np.minimum(_capsule_sdf(p, carina + 5.0 * right_dir, rt, 7.0),
                                  _capsule_sdf(p, carina + 5.0 * left_dir, lt, 5.5)))
    outer = np.maximum(outer, p[..., 2] - trachea_mm)  # cut at the top
    cavity = np.maximum(_capsule_sdf(p, carina + np.array([0, 0, R + 2.0]), top + np.array([0, 0, 50.0]), R),
                        p[..., 2] - trachea_mm - 5.0)
    # flat ends of the bronchi (a segmentation's cuts)
    outer = np.maximum(outer, np.where(p[..., 0] < 0, (p - rt) @ right_dir, (p - lt) @ left_dir))
    inside = (outer < 0) & ~(cavity < 0)
    return CupModel(_mesh(inside, lo, h), top, carina, R, rt, lt)


def organ_wall_of(lumen: trimesh.Trimesh, entry_mm: np.ndarray, entry_axis: np.ndarray, wall_mm: float = 2.5,
                  pitch_mm: float = 0.6) -> trimesh.Trimesh:
    """The organ-wall model of a lumen surface: a tissue shell ``wall_mm`` thick around it
    (closed over its distal ends), open at the entry (the shell cut away beyond the entry plane,
    ``entry_axis`` pointing into the lumen), meshed as one closed surface, mm."""
    h = pitch_mm
    inside, lo = voxelize_interior(lumen, h, margin_mm=wall_mm + 3 * h)
    shell = (ndimage.distance_transform_edt(~inside, sampling=h) <= wall_mm) & ~inside
    idx = np.indices(inside.shape).reshape(3, -1).T
    beyond = ((lo + h * idx - np.asarray(entry_mm, float)) @ -np.asarray(entry_axis, float)) > -0.5 * h
    shell &= ~beyond.reshape(inside.shape)
    return _mesh(shell, lo, h)
