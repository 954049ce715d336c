"""The one registry of mesh readers: every format espin reads, its suffixes, who reads it.

``READERS`` is the source of the CLI help (``espin plan``, ``phantom info``, ``batch``), of
``espin batch``'s file filter and of the format table of docs/phantoms.md (a test holds the table
to it). A new format
is one :class:`Reader` here (its ``read`` function may live in a module of its own, imported
inside ``read`` when its dependency is heavy). Every reader returns a :class:`MeshRead` in the
file's own units and frame, unrepaired, and raises a one-line MeshError saying what to do.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import trimesh

from planner.world.mesh.mesh_io import MeshRead, read_trimesh


@dataclass(frozen=True)
class Reader:
    """One reader of one family of formats."""

    name: str
    """Who reads it ('trimesh', 'VTK', 'label map')."""
    suffixes: tuple
    """File suffixes, lower case with the dot ('.nii.gz' and '.seg.nrrd' as one)."""
    description: str
    """One line: what such a file holds and how it is read."""
    read: Callable
    """(path, suffix, label: int | None) -> MeshRead."""


def _trimesh(path: Path, fmt: str, label: int | None) -> MeshRead:
    return MeshRead(read_trimesh(path, fmt))


def _vtk(path: Path, fmt: str, label: int | None) -> MeshRead:
    # lazy: VTK costs 0.3 s at import, every espin command would pay it; most runs read STL
    from planner.world.mesh.vtk_io import read_vtk

    v, f = read_vtk(path)
    return MeshRead(trimesh.Trimesh(v, f, process=False))


def _label_map(path: Path, fmt: str, label: int | None) -> MeshRead:
    # lazy: nibabel, pynrrd and scikit-image only for label maps
    from planner.world.mesh.label_map import read_label_map

    v, f, frame, notes = read_label_map(path, fmt, label)
    return MeshRead(trimesh.Trimesh(v, f, process=False), frame, notes)


READERS = (
    Reader("trimesh", (".stl", ".obj", ".ply", ".off", ".glb", ".gltf"),
           "surface meshes: STL (ASCII, binary), OBJ, PLY, OFF, GLB/GLTF (a scene flattened with its node transforms)",
           _trimesh),
    Reader("VTK", (".vtk", ".vtp", ".vtu"),
           "legacy VTK (POLYDATA or UNSTRUCTURED_GRID, ASCII or binary), XML VTP and VTU, by VTK's own readers",
           _vtk),
    Reader("label map", (".nii", ".nii.gz", ".nrrd", ".seg.nrrd"),
           "label maps NIfTI and NRRD (Slicer .seg.nrrd): the airway label meshed by marching cubes in the "
           "image's physical frame", _label_map),
)
"""Every reader, in the order the help lists them."""

_MULTI = tuple(sorted((s for r in READERS for s in r.suffixes if s.count(".") > 1), key=len, reverse=True))


def supported_suffixes() -> tuple:
    """Every suffix any reader reads, sorted."""
    return tuple(sorted(s for r in READERS for s in r.suffixes))


def formats_help() -> str:
    """The suffixes by reader, for a CLI help: 'STL, OBJ, ... (trimesh); VTK, ... (VTK); ...'."""
    return "; ".join(f"{', '.join(s[1:].upper() for s in r.suffixes)} ({r.name})" for r in READERS)


def mesh_format(path: str | Path) -> str:
    """The format suffix of ``path``, lower case: a two-part suffix a reader declares ('.seg.nrrd',
    '.nii.gz') as one, else the last suffix ('' for none)."""
    name = Path(path).name.lower()
    for two in _MULTI:
        if name.endswith(two) and len(name) > len(two):
            return two
    return Path(name).suffix


def mesh_stem(path: str | Path) -> str:
    """The file name without its format suffix (``airway`` for ``airway.nii.gz``)."""
    name = Path(path).name
    return name[: len(name) - len(mesh_format(path))]


def reader_for(path: str | Path) -> Reader | None:
    """The reader of ``path`` by its suffix, None when no reader reads it."""
    fmt = mesh_format(path)
    return next((r for r in READERS if fmt in r.suffixes), None)


def is_mesh_file(path: str | Path) -> bool:
    """Whether ``path`` has a format espin reads (by its name only)."""
    return reader_for(path) is not None


def read_mesh(path: Path, label: int | None = None) -> MeshRead:
    """The triangles of a mesh file or label map, unprocessed (vertices as stored; quads and
    polygons split). ``label``: the airway's value in a multi-label map. MeshError, saying what to
    do, if it holds no triangle surface. Files of no reader's suffix are read by trimesh."""
    reader = reader_for(path) or READERS[0]
    return reader.read(Path(path), mesh_format(path), label)
