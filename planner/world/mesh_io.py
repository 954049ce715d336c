"""Mesh files in: STL, OBJ, PLY, OFF (trimesh) and VTK, VTP, VTU (meshio; what 3D Slicer and VMTK
export), read as one triangle surface in the file's own units and frame, unrepaired.
"""

from __future__ import annotations

from pathlib import Path

import meshio
import numpy as np
import trimesh

from planner.core.errors import MeshError

TRIMESH_FORMATS = {".stl", ".obj", ".ply", ".off"}
MESHIO_FORMATS = {".vtk", ".vtp", ".vtu"}
FORMATS = tuple(sorted(TRIMESH_FORMATS | MESHIO_FORMATS))
"""Every mesh file extension espin reads (lower case, with the dot)."""


def read_mesh(path: Path) -> trimesh.Trimesh:
    """The triangles of a mesh file, unprocessed (vertices as stored; quads and polygons split
    into fans). MeshError, saying what to do, if it holds no triangle surface."""
    if path.suffix.lower() in MESHIO_FORMATS:
        return _read_meshio(path)
    return _read_trimesh(path)


def _read_meshio(path: Path) -> trimesh.Trimesh:
    ext = path.suffix.lower()
    try:
        m = meshio.read(str(path))
    except Exception as e:  # meshio raises many types for malformed files
        raise MeshError(f"cannot read {path.name} as {ext[1:].upper()}: {e}; export it again from Slicer/VMTK") from e
    tris = []
    kinds = []
    for block in m.cells:
        kinds.append(block.type)
        c = np.asarray(block.data)
        if block.type == "triangle":
            tris.append(c)
        elif block.type == "quad":
            tris.extend([c[:, [0, 1, 2]], c[:, [0, 2, 3]]])
        elif block.type == "polygon" and c.ndim == 2 and c.shape[1] >= 3:
            tris.extend([c[:, [0, i, i + 1]] for i in range(1, c.shape[1] - 1)])
    if not tris:
        if len(m.points) == 0:
            raise MeshError(f"{path.name} is empty (no points, no faces); export the airway surface again")
        raise MeshError(f"{path.name} is not a surface (cells: {', '.join(sorted(set(kinds))) or 'none'}); "
                        "export the segmentation as a closed surface model")
    return trimesh.Trimesh(np.asarray(m.points, float)[:, :3], np.vstack(tris), process=False)


def _read_trimesh(path: Path) -> trimesh.Trimesh:
    ext = path.suffix.lower()
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:
        raise MeshError(f"cannot read {path.name} as {ext[1:].upper()}: {e}; check the file is a mesh") from e
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{path.name} holds no triangle surface (a point cloud or an empty scene); "
                        "export the segmentation as a closed surface model")
    return loaded
