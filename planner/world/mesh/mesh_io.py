"""What a reader returns (:class:`MeshRead`) and the trimesh reader (STL, OBJ, PLY, OFF,
GLB/GLTF; a GLB/GLTF scene is flattened with its node transforms). The registry of every reader
is :mod:`planner.world.mesh.readers`. Every reader error is a one-line MeshError saying what to do.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from planner.core.errors import MeshError


@dataclass
class MeshRead:
    """What a file held: its triangles, and what its header said about the frame."""

    mesh: trimesh.Trimesh
    """Triangles as stored (file units and frame)."""
    frame: str | None = None
    """'LPS' or 'RAS' when the file says (an image header), else None."""
    notes: list = field(default_factory=list)
    """Sentences about what the reader did (meshed a label map, dropped pieces)."""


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


def read_trimesh(path: Path, fmt: str) -> trimesh.Trimesh:
    """The surface of a file trimesh reads (``fmt``: its suffix), as stored; MeshError when it holds none."""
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
