"""Phantom meshes in: the load pipeline of :mod:`planner.world.mesh.load` composed and cached.

    source -> read -> to_millimetres -> repair -> find_caps -> find_entry   (cached on disk)
    -> Phantom: the wall mesh (without the entry cap), then lazily the airway tree
       (:mod:`planner.world.airway`) and the clearance wall (:mod:`planner.world.clearance`)

Formats: every reader of :data:`planner.world.mesh.readers.READERS`. A sidecar ``NAME.json`` beside
``NAME.stl`` (:mod:`planner.world.mesh.sidecar`) may give the units, the patient frame, the entry,
named targets and provenance. Without a sidecar everything is derived:

- units: an adult airway tree spans 100-300 mm, so a mesh 0.05-0.6 units across is in metres
  (scaled by 1000, with a warning; :mod:`planner.world.mesh.units`);
- components and defects (:mod:`planner.world.mesh.repair`): the largest component is the airway
  (the inner one of a hollow phantom), the others are dropped with a warning; vertices merged,
  degenerate and duplicate faces removed, open boundary loops closed by fans, normals made
  consistent and outward;
- entry (:mod:`planner.world.mesh.entry`): the trachea is the widest, longest, straightest end of
  the tree; its end (flat cap, rough cut, rounded end or open boundary) is ``entry.origin_mm`` and
  ``entry.axis`` runs down the trachea. ``entry=`` (``--entry``) or the sidecar's entry override it;
- frame: 'LPS' (3D Slicer's default and the generator's), unless the sidecar's ``frame`` or an
  image header says 'RAS'. The names (:mod:`planner.world.airway.naming`) check it against the
  anatomy.

However the entry was found, its cap (the faces of the trachea's end in the entry disk) is
removed from ``wall_mesh``: the robot enters through it. Everything returned is in millimetres in
the phantom frame (the mesh file's own frame). The last stage is cached on disk by the file's
sha256 (with its sidecar and the entry override).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from planner.core.cache import cache_path, load_npz, store_npz
from planner.core.hashing import sha256_file, sha256_json
from planner.world.airway.airway import AirwayTree, airway_tree
from planner.world.geometry.wall import Wall
from planner.world.mesh import load
from planner.world.mesh.entry import Entry
from planner.world.mesh.sidecar import sidecar_targets

LOADER_VERSION = 10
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
    wall_mesh: trimesh.Trimesh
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
    lumen_wall: Wall | None = field(default=None, repr=False, compare=False)
    """The one :class:`Wall` of the closed ``mesh`` (entry detection and the tree query it); None
    when made by hand, then the tree builds its own."""

    @functools.cached_property
    def tree(self) -> AirwayTree:
        """The AirwayTree (computed on first use, cached on disk by sha256)."""
        return airway_tree(self, frame=(self.frame, self.frame_source))

    @functools.cached_property
    def wall(self) -> Wall:
        """The one cleaned, outward-oriented :class:`Wall` of ``wall_mesh`` (triangles,
        pseudo-normals, KD-trees; built on first use): every collision model and SDF of this
        phantom queries it."""
        return Wall.from_surface(self.wall_mesh, self.mesh)


def load_phantom(path: str | Path, use_cache: bool = True, entry: tuple | None = None) -> Phantom:
    """Load, repair and validate an airway mesh or label map (and its sidecar), find the entry.

    ``use_cache``: reuse the repaired mesh from ``cache_dir()`` when this exact file (and sidecar,
    and entry) was loaded before. ``entry``: (origin_mm (3,), axis (3,) or None), the ``--entry``
    override (wins over the sidecar's and the detected one). Raises MeshError (one line, saying
    what to do) if it cannot be used.
    """
    src = load.source(path, entry)
    cached = cache_path("mesh", sha256_json({"mesh": src.sha256, "sidecar": src.sidecar, "v": LOADER_VERSION,
                                             "entry": src.entry_override}), ".npz") if use_cache else None
    z = load_npz(cached) if cached is not None else None
    if z is not None:
        try:
            return _phantom(_from_cache(z, src))
        except (KeyError, ValueError):
            pass  # an entry of another layout is rebuilt below
    entered = load.find_entry(load.find_caps(load.repair(load.to_millimetres(load.read(src)))))
    if cached is not None:
        _to_cache(cached, entered)
    return _phantom(entered)


def read_surface(path: Path, side: dict | None = None):
    """The closed surface of a mesh file or label map as the loader first sees it: read, scaled
    to mm, repaired (before any organ-wall reading). Returns (trimesh.Trimesh, warnings, units
    'mm'|'m', open-end caps, the header's frame or None). MeshError, saying what to do, when it
    cannot be used."""
    r = load.repair(load.to_millimetres(load.read(load.Source(Path(path), sha256_file(path), side))))
    return r.mesh, list(r.warnings), r.scaled.units, r.open_ends, r.scaled.read.header_frame


def _phantom(e: load.Entered) -> Phantom:
    """The Phantom of a load's last stage: its wall mesh is the lumen without the entry cap."""
    mask = np.ones(len(e.mesh.faces), bool)
    mask[e.cap_faces] = False
    wall_mesh = trimesh.Trimesh(e.mesh.vertices.copy(), e.mesh.faces[mask], process=False)
    return Phantom(path=e.source.path, sha256=e.source.sha256, units=e.units, mesh=e.mesh, wall_mesh=wall_mesh,
                   entry=e.entry, targets=sidecar_targets(e.source.sidecar), warnings=list(e.warnings),
                   sidecar=e.source.sidecar, cap_faces=np.asarray(e.cap_faces, int), caps=e.caps, frame=e.frame,
                   frame_source=e.frame_source, lumen_wall=e.lumen_wall)


def _to_cache(cached: Path, e: load.Entered) -> None:
    meta = {"units": e.units, "warnings": list(e.warnings), "entry_source": e.entry.source,
            "entry_radius_mm": e.entry.radius_mm, "frame": e.frame, "frame_source": e.frame_source,
            "caps": [{"centre_mm": np.asarray(c["centre_mm"], float).tolist(),
                      "normal": np.asarray(c["normal"], float).tolist(), "radius_mm": float(c["radius_mm"]),
                      **({"open_end": True} if c.get("open_end") else {})} for c in e.caps or []]}
    faces = [np.asarray(c["faces"], np.int64) for c in e.caps or []]
    store_npz(cached, vertices=e.mesh.vertices, faces=e.mesh.faces, cap_faces=np.asarray(e.cap_faces, int),
              origin=e.entry.origin_mm, axis=e.entry.axis, meta=np.array(json.dumps(meta)),
              caps_faces=np.concatenate(faces) if faces else np.zeros(0, np.int64),
              caps_sizes=np.array([len(f) for f in faces], np.int64))


def _from_cache(z: dict, src: load.Source) -> load.Entered:
    meta = json.loads(str(z["meta"]))
    mesh = trimesh.Trimesh(z["vertices"], z["faces"], process=False)
    entry = Entry(origin_mm=z["origin"], axis=z["axis"], radius_mm=meta["entry_radius_mm"], source=meta["entry_source"])
    # the caps travel with the mesh: the tree anchors the same cut ends whether or not it is cached
    faces = np.split(z["caps_faces"], np.cumsum(z["caps_sizes"])[:-1]) if len(z["caps_sizes"]) else []
    caps = [{**c, "faces": f, "centre_mm": np.asarray(c["centre_mm"]), "normal": np.asarray(c["normal"])}
            for c, f in zip(meta["caps"], faces)]
    return load.Entered(src, meta["units"], mesh, caps, entry, np.asarray(z["cap_faces"], int), Wall(mesh),
                        tuple(meta["warnings"]), meta["frame"], meta["frame_source"])
