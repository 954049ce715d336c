"""Mesh files in, read as one triangle surface in the file's own units and frame, unrepaired.

- STL (ASCII, binary), OBJ, PLY, OFF, GLB/GLTF: trimesh (a GLB/GLTF scene is flattened with its
  node transforms);
- legacy VTK (POLYDATA or UNSTRUCTURED_GRID, ASCII or binary), XML VTP and VTU: VTK's own readers
  (:mod:`planner.world.mesh.vtk_io`);
- label maps NIfTI (``.nii``, ``.nii.gz``) and NRRD (``.nrrd``, ``.seg.nrrd``): the airway label meshed
  by marching cubes in the image's physical frame (:mod:`planner.world.mesh.label_map`).

Every reader error is a one-line MeshError saying what to do.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from planner.core.errors import MeshError

TRIMESH_FORMATS = {".stl", ".obj", ".ply", ".off", ".glb", ".gltf"}
VTK_FORMATS = {".vtk", ".vtp", ".vtu"}
"""Read by :mod:`planner.world.mesh.vtk_io`."""
LABEL_FORMATS = (".nii", ".nii.gz", ".nrrd", ".seg.nrrd")
"""Label maps, read by :mod:`planner.world.mesh.label_map`."""
FORMATS = tuple(sorted(TRIMESH_FORMATS | VTK_FORMATS | set(LABEL_FORMATS)))
"""Every file extension espin reads (lower case, with the dot; two-part ones like .nii.gz too)."""


@dataclass
class MeshRead:
    """What a file held: its triangles, and what its header said about the frame."""

    mesh: trimesh.Trimesh
    """Triangles as stored (file units and frame)."""
    frame: str | None = None
    """'LPS' or 'RAS' when the file says (an image header), else None."""
    notes: list = field(default_factory=list)
    """Sentences about what the reader did (meshed a label map, dropped pieces)."""


def mesh_format(path: str | Path) -> str:
    """The format suffix of ``path``, lower case: '.seg.nrrd' and '.nii.gz' as one, else the last
    suffix ('' for none)."""
    name = Path(path).name.lower()
    for two in (".seg.nrrd", ".nii.gz"):
        if name.endswith(two) and len(name) > len(two):
            return two
    return Path(name).suffix


def mesh_stem(path: str | Path) -> str:
    """The file name without its format suffix (``airway`` for ``airway.nii.gz``)."""
    name = Path(path).name
    return name[: len(name) - len(mesh_format(path))]


def is_mesh_file(path: str | Path) -> bool:
    """Whether ``path`` has a format espin reads (by its name only)."""
    return mesh_format(path) in FORMATS


def read_mesh(path: Path, label: int | None = None) -> MeshRead:
    """The triangles of a mesh file or label map, unprocessed (vertices as stored; quads and
    polygons split). ``label``: the airway's value in a multi-label map. MeshError, saying what to
    do, if it holds no triangle surface."""
    fmt = mesh_format(path)
    if fmt in VTK_FORMATS:
        # lazy: VTK costs 0.3 s at import, every espin command would pay it; most runs read STL
        from planner.world.mesh.vtk_io import read_vtk

        v, f = read_vtk(path)
        return MeshRead(trimesh.Trimesh(v, f, process=False))
    if fmt in LABEL_FORMATS:
        # lazy: nibabel, pynrrd and scikit-image only for label maps
        from planner.world.mesh.label_map import read_label_map

        v, f, frame, notes = read_label_map(path, fmt, label)
        return MeshRead(trimesh.Trimesh(v, f, process=False), frame, notes)
    return MeshRead(_read_trimesh(path, fmt))


def check_binary_stl(path: Path) -> None:
    """MeshError for a binary STL whose size disagrees with its face count (a cut-off download or
    copy); ASCII STL (which starts with 'solid' and has no count) passes through."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
    if len(head) < 84:
        if not head.lstrip().startswith(b"solid"):
            raise MeshError(f"{path.name} is too short to be a binary STL ({size} bytes); export it again")
        return
    n = int(np.frombuffer(head[80:84], "<u4")[0])
    if size == 84 + 50 * n or head.lstrip().startswith(b"solid"):
        return  # a whole binary STL, or an ASCII one
    raise MeshError(f"truncated binary STL {path.name}: header says {n} faces, file holds {(size - 84) // 50}; "
                    "copy or export it again")


def _read_trimesh(path: Path, fmt: str) -> trimesh.Trimesh:
    if fmt == ".stl":
        check_binary_stl(path)
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for malformed files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise MeshError(f"cannot read {path.name} as {fmt[1:].upper()}: {msg}; check the file is a mesh") from e
    if isinstance(loaded, list):  # some loaders return one mesh per part
        loaded = trimesh.util.concatenate([m for m in loaded if isinstance(m, trimesh.Trimesh)] or [trimesh.Trimesh()])
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"{path.name} holds no triangle surface (a point cloud or an empty scene); "
                        "export the segmentation as a closed surface model")
    return trimesh.Trimesh(np.asarray(loaded.vertices, float), np.asarray(loaded.faces), process=False)
