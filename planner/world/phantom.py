"""Phantom meshes in: read an airway lumen surface, repair what can be repaired, refuse what cannot,
and find where the robot enters.

Formats (:mod:`planner.world.mesh.mesh_io`): STL, OBJ, PLY, OFF, GLB/GLTF, VTK, VTP, VTU, and label maps
(NIfTI, NRRD, Slicer .seg.nrrd) meshed by marching cubes. A sidecar ``NAME.json`` beside
``NAME.stl`` (:mod:`planner.world.mesh.sidecar`) may give the units, the patient frame, the entry, named
targets and provenance. Without a sidecar everything is derived:

- units: an adult airway tree spans 100-300 mm, so a mesh 0.05-0.6 units across is in metres
  (scaled by 1000, with a warning; :mod:`planner.world.mesh.units`);
- components and defects (:mod:`planner.world.mesh.repair`): the largest component is the airway (the
  inner one of a hollow phantom), the others are dropped with a warning; vertices merged,
  degenerate and duplicate faces removed, open boundary loops closed by fans, normals made
  consistent and outward;
- entry (:mod:`planner.world.mesh.entry`): the trachea is the widest, longest, straightest end of the
  tree; its end (flat cap, rough cut, rounded end or open boundary) is ``entry.origin_mm`` and
  ``entry.axis`` runs down the trachea. ``entry=`` (``--entry``) or the sidecar's entry override it;
- frame: 'LPS' (3D Slicer's default and the generator's), unless the sidecar's ``frame`` or an
  image header says 'RAS'. The names (:mod:`planner.world.airway.naming`) check it against the anatomy.

However the entry was found, its cap (the faces of the trachea's end in the entry disk) is
removed from ``wall``: the robot enters through it. Everything returned is in millimetres in the
phantom frame (the mesh file's own frame). The repaired mesh is cached on disk by the file's
sha256 (with its sidecar and the entry override).
"""

from __future__ import annotations

import functools
import json
import warnings as _warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from planner.core.cache import cache_path, load_npz, store_npz
from planner.core.errors import MeshError
from planner.core.hashing import sha256_file, sha256_json
from planner.world.airway.airway import AirwayTree, airway_tree
from planner.world.geometry.caps import flat_caps
from planner.world.mesh.entry import Entry, detect_entry, entry_from_options
from planner.world.mesh.mesh_io import FORMATS, mesh_format, read_mesh
from planner.world.mesh.organ_wall import mouth_caps, organ_lumen
from planner.world.mesh.repair import repair_mesh
from planner.world.mesh.sidecar import read_sidecar, sidecar_targets
from planner.world.mesh.units import detect_units
from planner.world.geometry.wall import Wall

LOADER_VERSION = 7
"""Bump when the repair or entry detection changes: it is part of the cache key."""

REPO_ROOT = Path(__file__).resolve().parents[2]
PHANTOM_DIR = REPO_ROOT / "phantoms"
DEFAULT_PHANTOM = PHANTOM_DIR / "default.stl"
"""The phantom ``espin plan`` uses when none is given."""


@dataclass(frozen=True)
class Phantom:
    """A loaded, repaired airway phantom. All geometry in mm, phantom frame."""

    path: Path
    """The mesh file."""
    sha256: str
    """sha256 of the mesh file's bytes (the key of every cache)."""
    units: str
    """'mm' or 'm': the unit the file was found (or declared) to be in."""
    mesh: trimesh.Trimesh
    """Closed, outward-oriented lumen surface, mm."""
    wall: trimesh.Trimesh
    """The lumen surface without the entry cap (what the robot must not touch), mm."""
    entry: Entry
    """Entry point and inward axis."""
    targets: dict
    """name -> {'point_mm': (3,), 'normal': (3,) unit, pointing into the lumen}; from the sidecar."""
    warnings: list = field(default_factory=list)
    """What the loader changed or doubted, one sentence each."""
    sidecar: dict | None = None
    """The parsed sidecar (None if there was none)."""
    cap_faces: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    """Indices into ``mesh.faces`` of the entry cap."""
    caps: list | None = None
    """Every cut end found (``flat_caps`` dicts: the flat caps and the fans of open ends; an
    organ-wall model's mouths), also when loaded from the cache; None only when not known."""
    frame: str = "LPS"
    """Patient frame of the coordinates: 'LPS' (+x left, +y posterior, +z superior) or 'RAS'."""
    frame_source: str = "default"
    """Where ``frame`` came from: 'sidecar', 'header' (an image's) or 'default'."""

    @functools.cached_property
    def tree(self) -> AirwayTree:
        """The AirwayTree (computed on first use, cached on disk by sha256)."""
        return airway_tree(self, frame=(self.frame, self.frame_source))

    @functools.cached_property
    def wall_geometry(self) -> Wall:
        """The one cleaned, outward-oriented :class:`planner.world.geometry.wall.Wall` of ``wall``
        (triangles, pseudo-normals, KD-trees; built on first use): every collision model and SDF
        of this phantom queries it."""
        return Wall.from_surface(self.wall, self.mesh)


def load_phantom(path: str | Path, use_cache: bool = True, entry: tuple | None = None) -> Phantom:
    """Load, repair and validate an airway mesh or label map (and its sidecar), find the entry.

    ``use_cache``: reuse the repaired mesh from ``cache_dir()`` when this exact file (and sidecar,
    and entry) was loaded before. ``entry``: (origin_mm (3,), axis (3,) or None), the ``--entry``
    override (wins over the sidecar's and the detected one). Raises MeshError (one line, saying
    what to do) if it cannot be used.
    """
    path = Path(path)
    _check_file(path)
    sha = sha256_file(path)
    side = read_sidecar(path)
    override = None if entry is None else (np.asarray(entry[0], float).round(6).tolist(),
                                           None if entry[1] is None else np.asarray(entry[1], float).round(9).tolist())
    cached = cache_path("mesh", sha256_json({"mesh": sha, "sidecar": side, "v": LOADER_VERSION,
                                             "entry": override}), ".npz") if use_cache else None
    z = load_npz(cached) if cached is not None else None
    if z is not None:
        try:
            return _from_cache(z, path, sha, side)
        except (KeyError, ValueError):
            pass  # an entry of another layout is rebuilt below
    ph = _load_fresh(path, sha, side, override)
    if cached is not None:
        _to_cache(cached, ph)
    return ph


def _check_file(path: Path) -> None:
    """MeshError unless ``path`` is a non-empty file of a supported format."""
    if not path.is_file():
        raise MeshError(f"no such mesh file: {path}")
    ext = mesh_format(path)
    if ext not in FORMATS:
        raise MeshError(f"{path.name}: unsupported mesh format {ext or '(none)'}; use one of {', '.join(FORMATS)}")
    if path.stat().st_size == 0:
        raise MeshError(f"{path.name} is empty (0 bytes); export the airway surface again")


def _load_fresh(path: Path, sha: str, side: dict | None, override=None) -> Phantom:
    """Read, scale to mm, repair and check the mesh, find its caps and entry."""
    name = path.name
    mesh, warns, units, open_ends, frame = read_surface(path, side)
    mouths = []
    with np.errstate(all="ignore"):  # a flat sheet has zero volume: trimesh divides by it
        if mesh.is_watertight and mesh.volume > 0:
            lumen, more, mouths = organ_lumen(mesh, name)
            if lumen is not None:  # an organ wall: its airway, a surface of our making, replaces it
                mesh, _, _ = repair_mesh(lumen, name)
                warns += more
        volume = float(mesh.volume)
    min_volume = np.pi * 1.0 ** 2 * 10.0  # a 2 mm x 10 mm tube: anything smaller is no airway
    if not volume >= min_volume:
        raise MeshError(f"{name} encloses no lumen ({volume:.3g} mm^3 after repair); it must be a closed airway surface")
    # a derived airway's only cuts are its mouths; a lumen's are found on it
    caps = mouth_caps(mesh, mouths) if mouths else _with_open_ends(flat_caps(mesh), open_ends)
    entry, cap_faces = _find_entry(mesh, side, caps, name, warns, override)
    frame, frame_source = _frame(side, frame)
    ph = _assemble(path, sha, units, mesh, entry, cap_faces, side, warns, caps, frame, frame_source)
    return ph


def read_surface(path: Path, side: dict | None = None):
    """The closed surface of a mesh file or label map as the loader first sees it: read, scaled
    to mm, repaired (before any organ-wall reading). Returns (trimesh.Trimesh, warnings, units
    'mm'|'m', open-end caps, the header's frame or None). MeshError, saying what to do, when it
    cannot be used."""
    name = Path(path).name
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore")
        read = read_mesh(Path(path), label=(side or {}).get("label"))
    mesh, warns = read.mesh, list(read.notes)
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise MeshError(f"{name} is empty (no faces); export the airway surface again")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MeshError(f"{name} has non-finite vertex coordinates; export it again")
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    units, scale, more = detect_units(extent, side.get("units") if side else None, name)
    warns += more
    if scale != 1.0:
        mesh.apply_scale(scale)
    with np.errstate(all="ignore"):  # a flat sheet has zero volume: trimesh divides by it
        mesh, more, open_ends = repair_mesh(mesh, name)
    return mesh, warns + more, units, open_ends, read.frame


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


def _find_entry(mesh: trimesh.Trimesh, side: dict | None, caps: list[dict], name: str,
                warns: list[str], override=None) -> tuple[Entry, np.ndarray]:
    """(Entry, its cap's face indices): the --entry override, else the sidecar's entry, else the
    trachea's end found by anatomy (with a warning when it is not a flat cap)."""
    wall = Wall(mesh)
    if override is not None:
        return entry_from_options(mesh, wall, override[0], override[1], caps, "option")
    if side and side.get("entry"):
        e = side["entry"]
        return entry_from_options(mesh, wall, e["origin_mm"], e.get("axis"), caps, "sidecar")
    entry, faces, _end = detect_entry(mesh, caps, wall)
    if entry.source == "end":
        warns.append(f"{name}: the trachea's end is not a flat cap (a rough cut, a rounded or an open end): the entry "
                     f"is where its lumen stops being a full tube, {len(faces)} faces opened there")
    return entry, faces


def _assemble(path, sha, units, mesh, entry, cap_faces, side, warns, caps=None, frame="LPS",
              frame_source="default") -> Phantom:
    mask = np.ones(len(mesh.faces), bool)
    mask[cap_faces] = False
    wall = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces[mask], process=False)
    return Phantom(path=path, sha256=sha, units=units, mesh=mesh, wall=wall, entry=entry,
                   targets=sidecar_targets(side), warnings=list(warns), sidecar=side,
                   cap_faces=np.asarray(cap_faces, int), caps=caps, frame=frame, frame_source=frame_source)


def _to_cache(cached: Path, ph: Phantom) -> None:
    meta = {"units": ph.units, "warnings": ph.warnings, "entry_source": ph.entry.source,
            "entry_radius_mm": ph.entry.radius_mm, "frame": ph.frame, "frame_source": ph.frame_source,
            "caps": [{"centre_mm": np.asarray(c["centre_mm"], float).tolist(),
                      "normal": np.asarray(c["normal"], float).tolist(), "radius_mm": float(c["radius_mm"]),
                      **({"open_end": True} if c.get("open_end") else {})} for c in ph.caps or []]}
    faces = [np.asarray(c["faces"], np.int64) for c in ph.caps or []]
    store_npz(cached, vertices=ph.mesh.vertices, faces=ph.mesh.faces, cap_faces=ph.cap_faces,
              origin=ph.entry.origin_mm, axis=ph.entry.axis, meta=np.array(json.dumps(meta)),
              caps_faces=np.concatenate(faces) if faces else np.zeros(0, np.int64),
              caps_sizes=np.array([len(f) for f in faces], np.int64))


def _from_cache(z: dict, path: Path, sha: str, side: dict | None) -> Phantom:
    meta = json.loads(str(z["meta"]))
    mesh = trimesh.Trimesh(z["vertices"], z["faces"], process=False)
    entry = Entry(origin_mm=z["origin"], axis=z["axis"], radius_mm=meta["entry_radius_mm"], source=meta["entry_source"])
    # the caps travel with the mesh: the tree anchors the same cut ends whether or not it is cached
    faces = np.split(z["caps_faces"], np.cumsum(z["caps_sizes"])[:-1]) if len(z["caps_sizes"]) else []
    caps = [{**c, "faces": f, "centre_mm": np.asarray(c["centre_mm"]), "normal": np.asarray(c["normal"])}
            for c, f in zip(meta["caps"], faces)]
    return _assemble(path, sha, meta["units"], mesh, entry, z["cap_faces"], side, meta["warnings"], caps=caps,
                     frame=meta["frame"], frame_source=meta["frame_source"])
