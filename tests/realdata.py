"""Real airway data for the test_real_* modules, and the degraded copies of a mesh that real
exports look like, in one place.

Real files are found by a path relative to a real-airways folder (``"lidc-idri-0066/airway.stl"``):
first among the small, openly licensed files bundled in ``tests/data/`` (each with its README and
LICENSE), else in the folder named by the ``ESPIN_REAL_DATA`` environment variable (laid out the
same way: ``lidc-idri-0066/``, ``hubmap-vh-male/``, ``med-mpd-lidc/``). A test whose file is in
neither is skipped, saying so."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray, vtk_to_numpy
from vtkmodules.vtkCommonCore import vtkPoints
from vtkmodules.vtkCommonDataModel import vtkCellArray, vtkPolyData
from vtkmodules.vtkFiltersCore import vtkQuadricDecimation

from planner.world.geometry.caps import flat_caps
from planner.world.mesh.readers import read_mesh
from planner.world.mesh.repair import boundary_loops

REPO = Path(__file__).resolve().parent.parent

BUNDLED = REPO / "tests" / "data"
"""The real data shipped with the repository (small files under open licences)."""

ENV = "ESPIN_REAL_DATA"
"""The environment variable naming a real-airways folder for the files not bundled."""


def find_real_file(relative: str) -> Path | None:
    """The real file at ``relative`` (e.g. ``"hubmap-vh-male/trachea_mainbronchi.stl"``): the
    bundled one, else the one under ``$ESPIN_REAL_DATA``, else None."""
    bundled = BUNDLED / relative
    if bundled.is_file():
        return bundled
    folder = os.environ.get(ENV)
    if folder and (Path(folder) / relative).is_file():
        return Path(folder) / relative
    return None


def skip_reason(relative: str) -> str:
    """Why a test needing ``relative`` is skipped when :func:`find_real_file` finds nothing."""
    where = f"${ENV} ({os.environ[ENV]})" if os.environ.get(ENV) else f"${ENV} (unset)"
    return (f"real airway data {relative} is not bundled in tests/data and not in {where}: "
            f"set {ENV} to a real-airways folder that has it")


def real_file(relative: str) -> Path:
    """The real file at ``relative``; the test is skipped, saying why, when there is none."""
    found = find_real_file(relative)
    if found is None:
        pytest.skip(skip_reason(relative))
    return found


LIDC_STL = "lidc-idri-0066/airway.stl"
"""The LIDC-IDRI 0066 label map meshed by marching cubes (160k faces, 8 MB: not bundled)."""

LIDC_LABEL = "lidc-idri-0066/airway_label.nii.gz"
"""The LIDC-IDRI 0066 airway label map (bundled)."""

HUBMAP = "hubmap-vh-male"
"""The HuBMAP VH male trachea and main bronchi (bundled)."""


@functools.cache
def _lidc_surface() -> trimesh.Trimesh:
    return read_mesh(real_file(LIDC_LABEL)).mesh


def lidc_mesh() -> trimesh.Trimesh:
    """A copy of the LIDC-IDRI 0066 airway surface meshed from the bundled label map as espin
    meshes label maps (about 160k faces, NIfTI world frame RAS, mm): the surface of ``airway.stl``,
    read once per process."""
    return _lidc_surface().copy()


def polydata(mesh: trimesh.Trimesh) -> vtkPolyData:
    """A VTK PolyData of a trimesh (for VTK's writers and filters)."""
    pd = vtkPolyData()
    pts = vtkPoints()
    pts.SetData(numpy_to_vtk(np.ascontiguousarray(mesh.vertices, float), deep=True))
    pd.SetPoints(pts)
    cells = vtkCellArray()
    cells.SetData(3, numpy_to_vtkIdTypeArray(np.ascontiguousarray(mesh.faces.ravel(), np.int64), deep=True))
    pd.SetPolys(cells)
    return pd


def decimate(mesh: trimesh.Trimesh, faces: int) -> trimesh.Trimesh:
    """Quadric decimation (VTK) to about ``faces`` faces, as exporters' "reduce" options do."""
    d = vtkQuadricDecimation()
    d.SetInputData(polydata(mesh))
    d.SetTargetReduction(1.0 - faces / len(mesh.faces))
    d.Update()
    out = d.GetOutput()
    v = vtk_to_numpy(out.GetPoints().GetData()).astype(float)
    f = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).reshape(-1, 3)
    return trimesh.Trimesh(v, f, process=True)


def trachea_cap(mesh: trimesh.Trimesh) -> dict:
    """The largest flat cap (the trachea's, on the real meshes cut flat at the top)."""
    return flat_caps(mesh)[0]


def without_faces(mesh: trimesh.Trimesh, faces: np.ndarray) -> trimesh.Trimesh:
    keep = np.ones(len(mesh.faces), bool)
    keep[faces] = False
    out = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=False)
    out.remove_unreferenced_vertices()
    return out


def open_end(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The trachea's cap removed: an open, uncapped end (VMTK, a surface clipped without capping)."""
    return without_faces(mesh, trachea_cap(mesh)["faces"])


def fan_cap(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The trachea's cap re-made of few large triangles: its rim loop thinned to 12 vertices and
    closed by a fan, whose long triangles meet the wall's small ones (a hand-made Fill Holes)."""
    m = open_end(mesh)
    loop = max(boundary_loops(m), key=len)
    c = m.vertices[loop].mean(0)
    keep = loop[np.linspace(0, len(loop), 13).astype(int)[:-1]]
    faces = []
    n = len(m.vertices)
    # the rim stays as it was (every loop vertex is used), the cap's interior is 12 big triangles
    for a, b in zip(keep, np.roll(keep, -1)):
        ia, ib = int(np.nonzero(loop == a)[0][0]), int(np.nonzero(loop == b)[0][0])
        seg = loop[ia:ib + 1] if ib > ia else np.concatenate([loop[ia:], loop[:ib + 1]])
        faces += [[seg[k], seg[k + 1], b] for k in range(len(seg) - 2)]
        faces.append([a, b, n])
    return trimesh.Trimesh(np.vstack([m.vertices, c]), np.vstack([m.faces, faces]), process=True)


def rough_cap(mesh: trimesh.Trimesh, rng: np.random.Generator, amplitude_mm: float = 0.6) -> trimesh.Trimesh:
    """The trachea's cap made rough: its interior vertices jittered along the cap normal by up to
    ``amplitude_mm`` (a cut smoothed by the segmentation, a hand-trimmed phantom): not flat any more."""
    cap = trachea_cap(mesh)
    m = mesh.copy()
    verts = np.unique(m.faces[cap["faces"]])
    rim = np.unique(m.faces[np.setdiff1d(np.arange(len(m.faces)), cap["faces"])])
    inner = np.setdiff1d(verts, rim)
    v = m.vertices.copy()
    v[inner] += np.outer(rng.uniform(-amplitude_mm, amplitude_mm, len(inner)), cap["normal"])
    m.vertices = v
    return m


def tilted_cut(mesh: trimesh.Trimesh, tilt_deg: float = 20.0, depth_mm: float = 0.0) -> trimesh.Trimesh:
    """The trachea cut again through its cap's centre (``depth_mm`` below it) by a plane tilted
    ``tilt_deg`` and left open (the loader closes it): faces beyond the plane removed, the rim's
    vertices moved onto it."""
    cap = trachea_cap(mesh)
    n = np.asarray(cap["normal"])
    t = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    t /= np.linalg.norm(t)
    a = np.radians(tilt_deg)
    normal = np.cos(a) * n + np.sin(a) * t  # outward of the new cut
    origin = cap["centre_mm"] - depth_mm * n
    near = np.linalg.norm(mesh.vertices - cap["centre_mm"], axis=1) < 3.0 * cap["radius_mm"] + depth_mm
    beyond = ((mesh.vertices - origin) @ normal > 0) & near
    m = without_faces(mesh, np.nonzero(beyond[mesh.faces].any(1))[0])
    v = m.vertices.copy()
    for loop in boundary_loops(m):
        if np.linalg.norm(v[loop].mean(0) - origin) < 2.0 * cap["radius_mm"]:
            v[loop] -= np.outer((v[loop] - origin) @ normal, normal)
    m.vertices = v
    return m


def hollow(mesh: trimesh.Trimesh, wall_mm: float = 2.0) -> trimesh.Trimesh:
    """A printed or cast phantom: the lumen (faces pointing into it) and an outer surface
    ``wall_mm`` outside it, in one file."""
    inner = mesh.copy()
    inner.invert()
    outer = mesh.copy()
    outer.vertices = outer.vertices + wall_mm * outer.vertex_normals
    return trimesh.util.concatenate([inner, outer])


def noisy(mesh: trimesh.Trimesh, rng: np.random.Generator, sigma_mm: float = 0.1) -> trimesh.Trimesh:
    m = mesh.copy()
    m.vertices = m.vertices + rng.normal(scale=sigma_mm, size=m.vertices.shape)
    return m


RAS2LPS = np.diag([-1.0, -1.0, 1.0, 1.0])
"""The same patient in the other frame: a rotation by 180 deg about the superior axis."""
