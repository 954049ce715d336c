"""Procedural bronchus phantoms: a seeded airway tree from published morphometry, meshed as one
smooth, watertight lumen surface with flat caps where a segmentation would have been cut, and the
sidecar that records its ground truth.

The tree is drawn by :mod:`planner.world.generator.anatomy` (Weibel 1963, Horsfield 1994; every number
varies with the seed) and meshed by :mod:`planner.world.generator.lumen_mesh` (smooth union of tapered
tubes, plane cuts, marching cubes).

Frame: LPS millimetres (x to the patient's left, y posterior, z superior); the trachea runs
towards -z and its cap centre is at ``origin_mm`` (default the origin).

The sidecar dict carries the ground truth: every branch's centreline ``points_mm`` (M, 3) from
its parent junction to its tip, ``radius_mm`` (M,), the entry, named targets and provenance.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from planner.core.atomic import atomic_write_bytes, atomic_write_json
from planner.core.errors import ConfigError
from planner.core.hashing import sha256_bytes
from planner.world.generator.anatomy import DrawnBranch, draw_tree
from planner.world.generator.calibrated import draw_calibrated_tree
from planner.world.generator.calibration import SHIPPED_ANATOMY, load_anatomy
from planner.world.generator.lumen_mesh import mesh_from_sdf, sdf_grid
from planner.world.geometry.polyline import arclength, unit
from planner.world.mesh.sidecar import sidecar_path

SIDECAR_FORMAT = "espin.phantom/1"
ANATOMIES = ("weibel", "calibrated")
"""The generator's sources of anatomy (``GeneratorSettings.anatomy``)."""
MORPHOMETRY_SOURCES = {
    "weibel": "Weibel 1963 / Horsfield 1994 (Tu et al. Tables 3.2-3.3); carinal angle 60+-8 deg",
    "calibrated": "generations 0-3 calibrated on six patient CT trees (planner/data/generator_anatomy.toml), "
                  "deeper ones Weibel 1963 / Horsfield 1994",
}
GENERATOR_VERSION = 1


@dataclass(frozen=True)
class GeneratorSettings:
    """How a phantom is drawn and meshed."""

    generations: int = 3
    """Deepest generation meshed (0 = trachea only, 3 = segmental bronchi, at most 7)."""
    pitch_mm: float = 0.9
    """Marching-cubes grid spacing, mm. Smaller gives a finer (larger) mesh."""
    variation: float = 1.0
    """Scale of the seeded anatomical variation (0 = the mean anatomy, 1 = published spread)."""
    blend: float = 0.45
    """Smooth-union width at each junction as a fraction of the child radius (carina rounding)."""
    origin_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where the trachea cap centre lands, LPS mm (segmentations keep scanner coordinates)."""
    trachea_extra_mm: float = 0.0
    """Extra trachea length above the morphometric one, mm (e.g. a cut just below the larynx)."""
    distal_length_scale: float = 1.0
    """Length multiplier for generations >= 4 (inflated lungs / a segmentation reaching the pleura)."""
    anatomy: str = "weibel"
    """Where the tree's numbers come from: 'weibel' (published morphometry, the paper-like teaching
    phantom ``phantoms/default.stl``) or 'calibrated' (medians and spreads measured on six patient CT
    trees, ``planner/data/generator_anatomy.toml``; the shipped cohort)."""

    def __post_init__(self):
        if not isinstance(self.generations, (int, np.integer)) or not 0 <= self.generations <= 7:
            raise ConfigError(f"generations must be an integer 0..7, got {self.generations!r}")
        if not 0.1 <= float(self.pitch_mm) <= 3.0:
            raise ConfigError(f"pitch_mm must be in 0.1..3.0 mm, got {self.pitch_mm!r}")
        if not 0.0 <= float(self.variation) <= 3.0:
            raise ConfigError(f"variation must be in 0..3, got {self.variation!r}")
        if not 0.0 <= float(self.blend) <= 1.5:
            raise ConfigError(f"blend must be in 0..1.5, got {self.blend!r}")
        if len(self.origin_mm) != 3 or not all(math.isfinite(float(v)) for v in self.origin_mm):
            raise ConfigError(f"origin_mm must be three finite numbers, got {self.origin_mm!r}")
        if not 0.5 <= float(self.distal_length_scale) <= 4.0:
            raise ConfigError(f"distal_length_scale must be in 0.5..4, got {self.distal_length_scale!r}")
        if self.anatomy not in ANATOMIES:
            raise ConfigError(f"anatomy must be one of {', '.join(ANATOMIES)}, got {self.anatomy!r}")
        if not 0.0 <= float(self.trachea_extra_mm) <= 200.0:
            raise ConfigError(f"trachea_extra_mm must be in 0..200 mm, got {self.trachea_extra_mm!r}")


def generate_phantom(seed: int, generations: int = 3, settings: GeneratorSettings | None = None,
                     **overrides) -> tuple[trimesh.Trimesh, dict]:
    """Draw the airway tree for ``seed`` and mesh it.

    Returns ``(mesh, sidecar)``: ``mesh`` a closed, outward-oriented trimesh.Trimesh in LPS mm
    whose trachea cap centre is at ``settings.origin_mm``; ``sidecar`` the JSON-ready dict written
    beside it (format ``espin.phantom/1``) with ``units``, ``frame``, ``entry``
    {``origin_mm``, ``axis`` (unit, inward)}, ``targets`` {name: {``point_mm``, ``normal``}},
    ``ground_truth`` {``branches``: [...]} and ``provenance``. Same seed and settings, same mesh.
    Other keyword arguments override fields of GeneratorSettings (pitch_mm, variation, ...).
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    base = settings or GeneratorSettings()
    fields = {f: getattr(base, f) for f in base.__dataclass_fields__}
    fields.update(overrides)
    fields["generations"] = generations
    s = GeneratorSettings(**fields)
    if s.anatomy == "calibrated":
        branches = draw_calibrated_tree(int(seed), s.generations, load_anatomy(), s.variation, s.trachea_extra_mm,
                                        s.distal_length_scale)
    else:
        branches = draw_tree(int(seed), s.generations, s.variation, s.trachea_extra_mm, s.distal_length_scale)
    sdf, lo = sdf_grid(branches, s.pitch_mm, s.blend)
    mesh = mesh_from_sdf(sdf, lo, float(s.pitch_mm))
    offset = np.asarray(s.origin_mm, float)
    mesh.apply_translation(offset)
    for b in branches:
        b.points_mm = b.points_mm + offset
    entry_axis = _entry_axis(branches[0], s.anatomy)
    sidecar = {
        "format": SIDECAR_FORMAT,
        "units": "mm",
        "frame": "LPS",
        "entry": {"origin_mm": offset.tolist(), "axis": entry_axis.tolist()},
        "targets": _targets(mesh, branches),
        "ground_truth": {"branches": [_branch_json(b) for b in branches]},
        "provenance": {
            "generator": "planner.world.generator.generator",
            "generator_version": GENERATOR_VERSION,
            "seed": int(seed),
            "settings": {f: (list(getattr(s, f)) if isinstance(getattr(s, f), tuple) else getattr(s, f))
                         for f in s.__dataclass_fields__},
            "morphometry": MORPHOMETRY_SOURCES[s.anatomy],
            **({"anatomy_sha256": sha256_bytes(SHIPPED_ANATOMY.read_bytes())} if s.anatomy == "calibrated" else {}),
            "command": f"espin phantom generate --seed {int(seed)} --generations {s.generations}"
                       + (f" --anatomy {s.anatomy}" if s.anatomy != "weibel" else ""),
        },
    }
    return mesh, sidecar


def _entry_axis(trachea: DrawnBranch, anatomy: str) -> np.ndarray:
    """(3,) unit inward axis of the sidecar's entry. A calibrated trachea curves, so it gets the
    axis the entry detection gives a real one (:mod:`planner.world.mesh.entry`): from the cap
    centre to the centreline 1.5 radii above the carina, the line a straight tube follows
    deepest; the Weibel trachea (nearly straight) keeps its first tangent."""
    p = trachea.points_mm
    if len(p) < 3:
        return trachea.direction
    if anatomy != "calibrated":
        return unit(p[1] - p[0])
    s = arclength(p)
    k = int(np.searchsorted(s, max(s[-1] - 1.5 * float(trachea.radius_mm[-1]), 0.5 * s[-1])))
    return unit(p[min(k, len(p) - 1)] - p[0])


def _branch_json(b: DrawnBranch) -> dict:
    return {
        "name": b.name,
        "parent": b.parent,
        "generation": b.generation,
        "length_mm": round(b.length_mm, 4),
        "radius_mm_mean": round(float(b.radius_mm.mean()), 4),
        "direction": np.round(b.direction, 6).tolist(),
        "children": list(b.children),
        "points_mm": np.round(b.points_mm, 4).tolist(),
        "radius_mm": np.round(b.radius_mm, 4).tolist(),
    }


def _targets(mesh: trimesh.Trimesh, branches: list[DrawnBranch], max_generation: int = 3) -> dict:
    """Named wall targets: for each branch of generation <= 3, the wall point straight ahead of its
    end (the carina of its bifurcation, or its distal cap), with the inward surface normal."""
    out = {}
    sel = [b for b in branches if b.generation <= max_generation]
    if not sel:
        return out
    origins, dirs = [], []
    for b in sel:
        # Start inside the branch, one radius before its end, looking along the end tangent.
        back = min(float(b.radius_mm[-1]), 0.5 * b.length_mm)
        cum = arclength(b.points_mm)
        i = int(np.searchsorted(cum, cum[-1] - back))
        i = min(max(i, 0), len(b.points_mm) - 2)
        origins.append(b.points_mm[i])
        dirs.append(unit(b.points_mm[-1] - b.points_mm[i]))
    loc, ray_idx, tri_idx = mesh.ray.intersects_location(np.array(origins), np.array(dirs), multiple_hits=False)
    for p, r, t in zip(loc, ray_idx, tri_idx):
        out[sel[r].name] = {
            "point_mm": np.round(p, 4).tolist(),
            "normal": np.round(-mesh.face_normals[t], 6).tolist(),
            "branch": sel[r].name,
            "generation": sel[r].generation,
            "diameter_mm": round(2 * float(sel[r].radius_mm.min()), 3),
        }
    return {b.name: out[b.name] for b in sel if b.name in out}


def write_phantom(path: str | Path, mesh: trimesh.Trimesh, sidecar: dict) -> tuple[Path, Path]:
    """Write ``mesh`` (format from the extension, binary STL by default) and its sidecar
    ``NAME.json``, each atomically. The sidecar records the mesh file's sha256."""
    path = Path(path)
    ext = path.suffix.lower().lstrip(".") or "stl"
    data = mesh.export(file_type=ext)
    if isinstance(data, str):
        data = data.encode("utf-8")
    side = dict(sidecar)
    side["mesh_file"] = path.name
    side["mesh_sha256"] = sha256_bytes(data)
    json.dumps(side, allow_nan=False)  # fail before writing anything if the sidecar is not JSON
    atomic_write_bytes(path, data)
    jp = atomic_write_json(sidecar_path(path), side)
    return path, jp


def slicer_export_mesh(seed: int = 101, target_faces: int = 75_000) -> tuple[trimesh.Trimesh, dict]:
    """A realistic stand-in for a 3D Slicer airway export, for benchmarks and batch tests: a deep
    (6-generation) tree with a long trachea, closed and capped, in LPS scanner coordinates
    (offset like a CT volume), about ``target_faces`` faces and ~ 185 x 110 x 260 mm.
    The pitch is picked from a first coarse pass so the face count lands near the target."""
    kw = dict(variation=1.0, origin_mm=(-12.5, 160.0, -480.0), trachea_extra_mm=15.0, distal_length_scale=2.3)
    probe, _ = generate_phantom(seed, 6, pitch_mm=1.2, **kw)
    # Marching-cubes face count scales as 1 / pitch^2 at fixed surface area.
    pitch = 1.2 * math.sqrt(len(probe.faces) / float(target_faces))
    return generate_phantom(seed, 6, pitch_mm=float(np.clip(pitch, 0.3, 2.0)), **kw)
