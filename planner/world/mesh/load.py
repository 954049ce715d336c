"""The stages of a phantom load, each a function of the previous stage's value:

    source (file checked, sha256, sidecar) -> read -> to_millimetres -> repair -> find_caps -> find_entry

Every value is in millimetres in the phantom frame (the mesh file's own frame) from
``to_millimetres`` on. ``planner.world.phantom`` composes the stages, caches the last value and
adds what is built lazily (the airway tree, the clearance wall).
"""

from __future__ import annotations

import warnings as _warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from planner.core.errors import MeshError
from planner.core.hashing import sha256_file
from planner.world.geometry.caps import flat_caps
from planner.world.geometry.wall import Wall
from planner.world.mesh.entry import Entry, detect_entry, entry_from_options
from planner.world.mesh.organ_wall import mouth_caps, organ_lumen
from planner.world.mesh.readers import mesh_format, read_mesh, reader_for, supported_suffixes
from planner.world.mesh.repair import repair_mesh
from planner.world.mesh.sidecar import read_sidecar
from planner.world.mesh.units import detect_units

MIN_VOLUME_MM3 = np.pi * 1.0 ** 2 * 10.0
"""A 2 mm x 10 mm tube: a lumen enclosing less is no airway."""


@dataclass(frozen=True)
class Source:
    """A mesh file that exists, is of a supported format and is not empty, with its sidecar."""

    path: Path
    """The mesh file."""
    sha256: str
    """sha256 of the file's bytes."""
    sidecar: dict | None
    """The parsed ``NAME.json`` beside it (None if there is none)."""
    entry_override: tuple | None = None
    """(origin_mm as a list, axis as a list or None), rounded: the ``--entry`` option, or None."""

    @property
    def name(self) -> str:
        return self.path.name


@dataclass(frozen=True)
class Read:
    """The file as read, in its own units."""

    source: Source
    mesh: trimesh.Trimesh
    """The surface as read (a label map meshed by marching cubes), file units."""
    warnings: tuple
    """What the reader noted, one sentence each."""
    header_frame: str | None
    """The patient frame an image header declares ('LPS' or 'RAS'), else None."""


@dataclass(frozen=True)
class Scaled:
    """The surface in millimetres."""

    read: Read
    mesh: trimesh.Trimesh
    """The surface, mm (scaled in place from the read mesh)."""
    units: str
    """'mm' or 'm': the unit the file was found (or declared) to be in."""
    warnings: tuple


@dataclass(frozen=True)
class Repaired:
    """The closed, outward-oriented surface (before any organ-wall reading)."""

    scaled: Scaled
    mesh: trimesh.Trimesh
    """Closed, outward-oriented surface, mm."""
    open_ends: list
    """The fans that closed open boundary loops (``flat_caps``-like dicts)."""
    warnings: tuple


@dataclass(frozen=True)
class Capped:
    """The airway lumen (an organ wall's airway replaces the wall) and its cut ends."""

    repaired: Repaired
    mesh: trimesh.Trimesh
    """The lumen surface, closed and outward, mm."""
    caps: list
    """Every cut end (``flat_caps`` dicts: flat caps and open-end fans, or an organ wall's mouths)."""
    warnings: tuple


@dataclass(frozen=True)
class Entered:
    """The lumen with its entry: the last stage of a load, what the cache stores."""

    source: Source
    units: str
    """'mm' or 'm', as :class:`Scaled`."""
    mesh: trimesh.Trimesh
    """The lumen surface, closed and outward, mm."""
    caps: list
    """As :class:`Capped`."""
    entry: Entry
    """Entry point and inward axis."""
    cap_faces: np.ndarray
    """(K,) indices into ``mesh.faces`` of the entry cap (removed from the wall)."""
    lumen_wall: Wall
    """The one :class:`Wall` of ``mesh`` (entry detection and the airway tree query it)."""
    warnings: tuple
    frame: str
    """'LPS' or 'RAS'."""
    frame_source: str
    """Where ``frame`` came from: 'sidecar', 'header' or 'default'."""


def source(path: str | Path, entry: tuple | None = None) -> Source:
    """The checked file with its sidecar and the rounded ``entry`` override ((origin_mm (3,),
    axis (3,) or None) or None). MeshError unless it is a non-empty file of a supported format."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"no such mesh file: {path}")
    if reader_for(path) is None:
        ext = mesh_format(path)
        raise MeshError(f"{path.name}: unsupported mesh format {ext or '(none)'}; "
                        f"use one of {', '.join(supported_suffixes())}")
    if path.stat().st_size == 0:
        raise MeshError(f"{path.name} is empty (0 bytes); export the airway surface again")
    override = None if entry is None else (np.asarray(entry[0], float).round(6).tolist(),
                                           None if entry[1] is None else np.asarray(entry[1], float).round(9).tolist())
    return Source(path, sha256_file(path), read_sidecar(path), override)


def read(src: Source) -> Read:
    """Read the file (a label map by its sidecar's ``label``); MeshError when it has no usable surface."""
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore")
        got = read_mesh(src.path, label=(src.sidecar or {}).get("label"))
    mesh = got.mesh
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise MeshError(f"{src.name} is empty (no faces); export the airway surface again")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MeshError(f"{src.name} has non-finite vertex coordinates; export it again")
    return Read(src, mesh, tuple(got.notes), got.frame)


def to_millimetres(r: Read) -> Scaled:
    """Scale to mm: the sidecar's ``units``, else found from the extent (:mod:`units`)."""
    extent = float(np.ptp(r.mesh.vertices, axis=0).max())
    side = r.source.sidecar
    units, scale, more = detect_units(extent, side.get("units") if side else None, r.source.name)
    if scale != 1.0:
        r.mesh.apply_scale(scale)
    return Scaled(r, r.mesh, units, r.warnings + tuple(more))


def repair(s: Scaled) -> Repaired:
    """Components, defects and open ends repaired (:mod:`repair`)."""
    with np.errstate(all="ignore"):  # a flat sheet has zero volume: trimesh divides by it
        mesh, more, open_ends = repair_mesh(s.mesh, s.read.source.name)
    return Repaired(s, mesh, open_ends, s.warnings + tuple(more))


def find_caps(r: Repaired) -> Capped:
    """The airway lumen and its cut ends: an organ wall's airway (a surface of our making) with its
    mouths, else the repaired surface with its flat caps and open ends. MeshError when it encloses
    no lumen."""
    name = r.scaled.read.source.name
    mesh, warns, mouths = r.mesh, r.warnings, []
    with np.errstate(all="ignore"):  # a flat sheet has zero volume: trimesh divides by it
        if mesh.is_watertight and mesh.volume > 0:
            lumen, more, mouths = organ_lumen(mesh, name)
            if lumen is not None:
                mesh, _, _ = repair_mesh(lumen, name)
                warns += tuple(more)
        volume = float(mesh.volume)
    if not volume >= MIN_VOLUME_MM3:
        raise MeshError(f"{name} encloses no lumen ({volume:.3g} mm^3 after repair); it must be a closed airway surface")
    # a derived airway's only cuts are its mouths; a lumen's are found on it
    caps = mouth_caps(mesh, mouths) if mouths else _with_open_ends(flat_caps(mesh), r.open_ends)
    return Capped(r, mesh, caps, warns)


def find_entry(c: Capped) -> Entered:
    """The entry: the ``--entry`` override, else the sidecar's, else the trachea's end found by
    anatomy (with a warning when it is not a flat cap); and the patient frame."""
    scaled = c.repaired.scaled
    src, wall, warns = scaled.read.source, Wall(c.mesh), c.warnings
    side = src.sidecar
    if src.entry_override is not None:
        entry, faces = entry_from_options(c.mesh, wall, *src.entry_override, c.caps, "option")
    elif side and side.get("entry"):
        e = side["entry"]
        entry, faces = entry_from_options(c.mesh, wall, e["origin_mm"], e.get("axis"), c.caps, "sidecar")
    else:
        entry, faces, _end = detect_entry(c.mesh, c.caps, wall)
        if entry.source == "end":
            warns += (f"{src.name}: the trachea's end is not a flat cap (a rough cut, a rounded or an open end): the "
                      f"entry is where its lumen stops being a full tube, {len(faces)} faces opened there",)
    frame, frame_source = _frame(side, scaled.read.header_frame)
    return Entered(src, scaled.units, c.mesh, c.caps, entry, np.asarray(faces, int), wall, warns, frame, frame_source)


def _with_open_ends(caps: list[dict], open_ends: list[dict]) -> list[dict]:
    """The flat caps plus the fans of open ends that flat_caps did not find (an open end is where
    a segmentation stopped, flat or not), largest first."""
    extra = [o for o in open_ends if o["radius_mm"] >= 0.75
             and not any(np.linalg.norm(c["centre_mm"] - o["centre_mm"]) < c["radius_mm"] for c in caps)]
    return sorted(caps + extra, key=lambda c: -c["radius_mm"])


def _frame(side: dict | None, header: str | None) -> tuple[str, str]:
    """(frame, where from): the sidecar's, else the image header's, else LPS by default."""
    if side and side.get("frame"):
        return str(side["frame"]).upper(), "sidecar"
    if header:
        return header, "header"
    return "LPS", "default"
