"""VTK files in, with VTK's own readers: legacy ``.vtk`` (POLYDATA or UNSTRUCTURED_GRID, ASCII or
binary, as 3D Slicer and VMTK write them) and the XML ``.vtp`` (PolyData) and ``.vtu``
(UnstructuredGrid) of ParaView and Slicer.

Only surfaces are accepted: polygons and triangle strips are split into triangles; a file whose
cells are volumes (tetrahedra, hexahedra), lines or points only is refused (MeshError), since its
outer boundary is not an airway lumen. Coordinates as stored (the file's units and frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkCommonCore import vtkObject
from vtkmodules.vtkCommonDataModel import vtkCellTypes, vtkPolyData
from vtkmodules.vtkFiltersCore import vtkTriangleFilter
from vtkmodules.vtkFiltersGeometry import vtkGeometryFilter
from vtkmodules.vtkIOLegacy import vtkDataSetReader
from vtkmodules.vtkIOXML import vtkXMLPolyDataReader, vtkXMLUnstructuredGridReader

from planner.core.errors import MeshError

_SURFACE_CELLS = {1: "vertex", 2: "poly_vertex", 3: "line", 4: "polyline", 5: "triangle", 6: "triangle_strip",
                  7: "polygon", 8: "pixel", 9: "quad"}
_VOLUME_CELLS = {10: "tetra", 11: "voxel", 12: "hexahedron", 13: "wedge", 14: "pyramid", 24: "quadratic_tetra"}


def read_vtk(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (N, 3) float, faces (F, 3) int) of the surface in a VTK file. MeshError (one line,
    saying what to do) for a file VTK cannot read, an empty one, or one that holds no surface."""
    ext = path.suffix.lower()
    vtkObject.GlobalWarningDisplayOff()  # VTK prints its own errors to stderr: we raise ours instead
    reader = {".vtk": vtkDataSetReader, ".vtp": vtkXMLPolyDataReader, ".vtu": vtkXMLUnstructuredGridReader}[ext]()
    reader.SetFileName(str(path))
    reader.Update()
    data = reader.GetOutputDataObject(0)
    if data is None or not hasattr(data, "GetNumberOfPoints") or _failed(reader):
        raise MeshError(f"cannot read {path.name} as {ext[1:].upper()} (VTK found no valid dataset in it); "
                        "export it again from Slicer/VMTK/ParaView")
    kinds = _cell_kinds(data)
    if data.GetNumberOfPoints() == 0 or not kinds:
        # the file has bytes (empty files are refused before): VTK could not parse them
        raise MeshError(f"cannot read {path.name} as {ext[1:].upper()}: VTK found {data.GetNumberOfPoints()} points "
                        f"and no cells (a damaged, truncated or non-VTK file); export it again")
    if not kinds & {"triangle", "triangle_strip", "polygon", "pixel", "quad"}:
        raise MeshError(f"{path.name} is not a surface (cells: {', '.join(sorted(kinds)) or 'none'}); "
                        "export the segmentation as a closed surface model")
    if not isinstance(data, vtkPolyData):
        geo = vtkGeometryFilter()  # an UnstructuredGrid of 2D cells: the same cells as PolyData
        geo.SetInputData(data)
        geo.Update()
        data = geo.GetOutput()
    tri = vtkTriangleFilter()  # polygons, quads and strips -> triangles; lines and vertices dropped
    tri.SetInputData(data)
    tri.PassLinesOff()
    tri.PassVertsOff()
    tri.Update()
    out = tri.GetOutput()
    pts = vtk_to_numpy(out.GetPoints().GetData()).astype(float)
    conn = vtk_to_numpy(out.GetPolys().GetConnectivityArray()).astype(np.int64)
    return pts[:, :3], conn.reshape(-1, 3)


def _failed(reader) -> bool:
    """Whether the reader reported an error (legacy and XML readers report it differently)."""
    code = reader.GetErrorCode() if hasattr(reader, "GetErrorCode") else 0
    return bool(code)


def _cell_kinds(data) -> set[str]:
    """Names of the cell types present in a vtkDataSet."""
    types = vtkCellTypes()
    data.GetCellTypes(types)
    ids = {types.GetCellType(i) for i in range(types.GetNumberOfTypes())}
    return {_SURFACE_CELLS.get(t) or _VOLUME_CELLS.get(t) or f"type {t}" for t in ids}
