"""Procedural bronchus phantoms: a seeded airway tree from published morphometry, meshed as one
smooth, watertight lumen surface with flat caps where a segmentation would have been cut.

Anatomy (see /work/shared/reference/airway-morphometry.md): Weibel (1963) and Horsfield (1994)
diameters and lengths per generation, carinal angle 60 ± 8 deg with the right main bronchus
steeper, shorter and wider than the left, branching angles 28-39 deg, successive bifurcation
planes rotated by about 90 deg. Every number varies with the seed.

Geometry: each branch is a gently curved, slightly tapering tube (a chain of round cones); the
tubes are joined by a polynomial smooth minimum of their signed distances (which rounds each
carina like real tissue), the trachea and the distal ends are cut by planes (flat caps, like a 3D
Slicer export) and the zero level set is meshed by marching cubes (scikit-image).

Frame: LPS millimetres (x to the patient's left, y posterior, z superior); the trachea runs
towards -z and its cap centre is at ``origin_mm`` (default the origin).

The sidecar dict carries the ground truth: every branch's centreline ``points_mm`` (M, 3) from
its parent junction to its tip, ``radius_mm`` (M,), the entry, named targets and provenance.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from planner.core.atomic import atomic_write_bytes, atomic_write_json
from planner.core.hashing import sha256_bytes

SIDECAR_FORMAT = "espin.phantom/1"
GENERATOR_VERSION = 1

# (diameter_mm, length_mm, branching_angle_deg) per generation: means of Weibel and Horsfield
# (Tu, Inthavong & Ahmadi, Tables 3.2-3.3). Generation 0 (trachea) and 1 (main bronchi) are
# drawn separately below because left and right differ.
MORPHOMETRY = {
    2: (8.4, 17.0, 35.0),
    3: (5.85, 8.0, 28.0),
    4: (4.45, 10.8, 35.0),
    5: (3.55, 9.4, 39.0),
    6: (2.85, 7.8, 34.0),
    7: (2.3, 6.6, 36.0),
}

# Anatomical names of the first generations: parent -> (upper/first child, lower/second child).
# The "upper" child is the one whose direction points more superiorly (+z).
CHILD_NAMES = {
    "RMB": ("RUL", "BI"),
    "LMB": ("LUL", "LLL"),
    "RUL": ("RUL_apical", "RUL_anterior"),
    "BI": ("RML", "RLL"),
    "LUL": ("LUL_upper", "Lingula"),
    "LLL": ("LLL_superior", "LLL_basal"),
}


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

    def __post_init__(self):
        if not isinstance(self.generations, (int, np.integer)) or not 0 <= self.generations <= 7:
            raise ValueError(f"generations must be an integer 0..7, got {self.generations!r}")
        if not 0.1 <= float(self.pitch_mm) <= 3.0:
            raise ValueError(f"pitch_mm must be in 0.1..3.0 mm, got {self.pitch_mm!r}")
        if not 0.0 <= float(self.variation) <= 3.0:
            raise ValueError(f"variation must be in 0..3, got {self.variation!r}")
        if not 0.0 <= float(self.blend) <= 1.5:
            raise ValueError(f"blend must be in 0..1.5, got {self.blend!r}")
        if len(self.origin_mm) != 3 or not all(math.isfinite(float(v)) for v in self.origin_mm):
            raise ValueError(f"origin_mm must be three finite numbers, got {self.origin_mm!r}")
        if not 0.5 <= float(self.distal_length_scale) <= 4.0:
            raise ValueError(f"distal_length_scale must be in 0.5..4, got {self.distal_length_scale!r}")
        if not 0.0 <= float(self.trachea_extra_mm) <= 200.0:
            raise ValueError(f"trachea_extra_mm must be in 0..200 mm, got {self.trachea_extra_mm!r}")


@dataclass
class _Branch:
    name: str
    parent: str | None
    generation: int
    points_mm: np.ndarray  # (M, 3) centreline from the parent junction to the tip
    radius_mm: np.ndarray  # (M,)
    plane_u: np.ndarray  # (3,) unit, in the plane of this branch's own bifurcation
    children: list = field(default_factory=list)

    @property
    def direction(self) -> np.ndarray:
        d = self.points_mm[-1] - self.points_mm[0]
        return d / np.linalg.norm(d)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.diff(self.points_mm, axis=0), axis=1).sum())


def _unit(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def _rotate(v: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation of v (3,) about unit ``axis`` by ``angle_rad``."""
    axis = _unit(axis)
    return (v * math.cos(angle_rad) + np.cross(axis, v) * math.sin(angle_rad)
            + axis * np.dot(axis, v) * (1 - math.cos(angle_rad)))


def _centreline(start, direction, length_mm, bend_mm, bend_dir, n=None) -> np.ndarray:
    """A gently curved centreline (M, 3): quadratic Bezier from ``start`` along ``direction``,
    its middle pushed sideways by ``bend_mm`` along ``bend_dir`` (perpendicular to direction)."""
    n = n or max(4, int(math.ceil(length_mm / 0.5)) + 1)
    p0 = np.asarray(start, float)
    p2 = p0 + direction * length_mm
    p1 = 0.5 * (p0 + p2) + 2.0 * bend_mm * bend_dir  # Bezier midpoint offset = bend_mm
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t ** 2 * p2


def _draw_tree(seed: int, s: GeneratorSettings) -> list[_Branch]:
    """The seeded branch list (parents before children), in LPS mm with the cap at the origin."""
    rs = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB70C]))
    v = float(s.variation)

    def jitter(mean, sd, lo, hi):
        return float(np.clip(mean + v * sd * rs.standard_normal(), lo, hi))

    # Trachea: diameter 13-25 mm on radiographs (men), length 10-13 cm; it descends slightly
    # posteriorly (+y in LPS).
    d0 = jitter(17.5, 1.6, 13.0, 23.0)
    l0 = jitter(115.0, 8.0, 95.0, 135.0) + float(s.trachea_extra_mm)
    tilt = math.radians(jitter(6.0, 3.0, 0.0, 14.0))
    dir0 = _unit([0.0, math.sin(tilt), -math.cos(tilt)])
    side = _unit(np.cross(dir0, [0.0, 1.0, 0.0]))  # ~ +x (patient left), in the coronal plane
    pts0 = _centreline(np.zeros(3), dir0, l0, jitter(0.0, 1.5, -4, 4), side)
    taper0 = jitter(0.95, 0.02, 0.9, 1.0)
    trachea = _Branch("Trachea", None, 0, pts0, np.linspace(d0 / 2, d0 / 2 * taper0, len(pts0)), side)
    branches = [trachea]
    if s.generations == 0:
        return branches

    # Main bronchi: carinal angle 60 +- 8 deg; the right (-x in LPS) is steeper (closer to the
    # trachea's axis), shorter and wider than the left.
    carina = math.radians(jitter(60.0, 7.8, 45.0, 78.0))
    right_share = jitter(0.40, 0.05, 0.30, 0.48)
    plane_n = _unit(np.cross(dir0, side))  # normal of the first (coronal) bifurcation plane
    main = [
        ("RMB", -carina * right_share, jitter(12.2 * 1.08, 0.8, 10.0, 15.5), jitter(30.0, 3.5, 22.0, 37.0)),
        ("LMB", carina * (1 - right_share), jitter(12.2 * 0.94, 0.8, 9.0, 14.0), jitter(47.0, 3.5, 39.0, 56.0)),
    ]
    _narrow_into_junction(trachea, 0.5 * max(m[2] for m in main))
    for name, ang, dia, length in main:
        d = _rotate(dir0, plane_n, ang)  # ang < 0 turns towards -x (patient right in LPS)
        _add_child(branches, trachea, name, d, dia, length, rs, v, s.generations, float(s.distal_length_scale))
    return branches


def _add_child(branches, parent, name, direction, dia_mm, length_mm, rs, v, max_gen, distal_scale=1.0):
    """Append the branch ``name`` and, recursively, its descendants."""
    gen = parent.generation + 1
    # Bifurcation plane of this branch's own children: rotated ~90 deg from the parent's plane.
    n_parent = np.cross(parent.direction, parent.plane_u)
    u = n_parent - np.dot(n_parent, direction) * direction
    if np.linalg.norm(u) < 1e-6:
        u = parent.plane_u - np.dot(parent.plane_u, direction) * direction
    u = _rotate(_unit(u), direction, math.radians(v * 12.0 * rs.standard_normal()))
    bend_dir = _unit(np.cross(direction, u))
    pts = _centreline(parent.points_mm[-1], direction, length_mm,
                      v * 0.04 * length_mm * rs.standard_normal(), bend_dir)
    taper = float(np.clip(0.96 + v * 0.02 * rs.standard_normal(), 0.9, 1.0))
    br = _Branch(name, parent.name, gen, pts, np.linspace(dia_mm / 2, dia_mm / 2 * taper, len(pts)), u)
    parent.children.append(name)
    branches.append(br)
    if gen >= max_gen:
        return
    g = gen + 1
    mean_d, mean_l, mean_angle = MORPHOMETRY[g]
    # Asymmetric dichotomy: the major daughter continues closer to the parent's axis.
    major_share = float(np.clip(0.42 + v * 0.06 * rs.standard_normal(), 0.3, 0.5))
    total = math.radians(2 * float(np.clip(mean_angle + v * 5.0 * rs.standard_normal(), 20.0, 50.0)))
    kids = []
    for sign, share in ((1.0, major_share), (-1.0, 1.0 - major_share)):
        d = _unit(_rotate(direction, np.cross(direction, u), sign * total * share))
        dia = float(np.clip(mean_d * (1.0 + v * 0.07 * rs.standard_normal()), 0.75 * mean_d, 1.25 * mean_d))
        if share < 0.5:
            dia *= 1.04  # the straighter daughter is the wider one
        length = float(np.clip(mean_l * (1.0 + v * 0.12 * rs.standard_normal()), 0.7 * mean_l, 1.4 * mean_l))
        if g >= 4:
            length *= distal_scale
        kids.append((d, dia, length))
    # Name by anatomy: the daughter pointing more superiorly is the "upper" one.
    kids.sort(key=lambda k: -k[0][2])
    names = CHILD_NAMES.get(name, (f"{name}.1", f"{name}.2"))
    _narrow_into_junction(br, 0.5 * max(k[1] for k in kids))
    for (d, dia, length), child in zip(kids, names):
        _add_child(branches, br, child, d, dia, length, rs, v, max_gen, distal_scale)


def _narrow_into_junction(br: _Branch, r_child_mm: float) -> None:
    """Let a parent narrow over its last ~radius towards its wider daughter (x 1.1), as bronchi do
    at a flow divider; without it the parent's round end bulges past the daughters' origins."""
    r_end = 1.1 * r_child_mm
    if r_end >= br.radius_mm[-1]:
        return
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(br.points_mm, axis=0), axis=1))])
    zone = min(0.35 * s[-1], float(br.radius_mm[-1]))
    w = np.clip((s - (s[-1] - zone)) / zone, 0.0, 1.0)
    w = w * w * (3 - 2 * w)  # smoothstep: no kink where the narrowing starts
    br.radius_mm = br.radius_mm * (1 - w) + r_end * w


# --------------------------------------------------------------------------- signed distance


def _tube_sdf(p: np.ndarray, pts: np.ndarray, rad: np.ndarray) -> np.ndarray:
    """Signed distance (N,) of points p (N, 3) to a chain of round cones through ``pts`` (M, 3)
    with radii ``rad`` (M,) (negative inside; exact enough near the surface for small tapers)."""
    out = np.full(len(p), np.inf)
    # A handful of chords is plenty: the branches bend by a few per cent of their length.
    idx = np.unique(np.linspace(0, len(pts) - 1, min(len(pts), 7)).round().astype(int))
    for i0, i1 in zip(idx[:-1], idx[1:]):
        a, b = pts[i0], pts[i1]
        ab = b - a
        t = np.clip(((p - a) @ ab) / (ab @ ab), 0.0, 1.0)
        d = np.linalg.norm(p - (a + t[:, None] * ab), axis=1) - (rad[i0] + t * (rad[i1] - rad[i0]))
        np.minimum(out, d, out=out)
    return out


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (Quilez): equals min(a, b) where |a - b| >= k."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _sdf_grid(branches: list[_Branch], s: GeneratorSettings):
    """Sample the lumen's signed distance on a regular grid; returns (sdf (nx, ny, nz), lo (3,))."""
    h = float(s.pitch_mm)
    all_pts = np.vstack([b.points_mm for b in branches])
    rmax = max(float(b.radius_mm.max()) for b in branches)
    lo = all_pts.min(0) - rmax - 3 * h
    hi = all_pts.max(0) + rmax + 3 * h
    shape = tuple(int(n) for n in np.ceil((hi - lo) / h).astype(int) + 1)
    sdf = np.full(shape, 1e3, dtype=np.float64)
    for br in branches:
        pts, rad = br.points_mm, br.radius_mm
        k = float(s.blend) * float(rad.min())
        margin = float(rad.max()) + k + 2 * h
        i0 = np.maximum(np.floor((pts.min(0) - margin - lo) / h).astype(int), 0)
        i1 = np.minimum(np.ceil((pts.max(0) + margin - lo) / h).astype(int) + 1, shape)
        ax = [lo[i] + h * np.arange(i0[i], i1[i]) for i in range(3)]
        X, Y, Z = np.meshgrid(*ax, indexing="ij")
        p = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
        if br.parent is None:
            # The trachea continues above its cut: extend the tube, then cut it with the cap plane.
            ext = pts[0] - 2 * rad[0] * br.direction
            d = _tube_sdf(p, np.vstack([ext, pts]), np.concatenate([[rad[0]], rad]))
            d = np.maximum(d, (pts[0] - p) @ _unit(pts[1] - pts[0]))
        else:
            d = _tube_sdf(p, pts, rad)
        if not br.children:
            # Distal segmentation cut: a flat cap at the tip, perpendicular to the end tangent.
            d = np.maximum(d, (p - pts[-1]) @ _unit(pts[-1] - pts[-2]))
        block = sdf[i0[0]:i1[0], i0[1]:i1[1], i0[2]:i1[2]]
        block[...] = _smin(block.ravel(), d, k if br.parent is not None else 0.0).reshape(block.shape)
    return sdf, lo


def _mesh_from_sdf(sdf: np.ndarray, lo: np.ndarray, h: float) -> trimesh.Trimesh:
    from skimage.measure import marching_cubes

    verts, faces, _n, _v = marching_cubes(sdf, level=0.0, spacing=(h, h, h))
    mesh = trimesh.Trimesh(verts + lo, faces, process=True)
    if mesh.volume < 0:
        mesh.invert()  # marching cubes' winding depends on the sign convention: make normals outward
    return mesh


# --------------------------------------------------------------------------- public API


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
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    base = settings or GeneratorSettings()
    fields = {f: getattr(base, f) for f in base.__dataclass_fields__}
    fields.update(overrides)
    fields["generations"] = generations
    s = GeneratorSettings(**fields)
    branches = _draw_tree(int(seed), s)
    sdf, lo = _sdf_grid(branches, s)
    mesh = _mesh_from_sdf(sdf, lo, float(s.pitch_mm))
    offset = np.asarray(s.origin_mm, float)
    mesh.apply_translation(offset)
    for b in branches:
        b.points_mm = b.points_mm + offset
    entry_axis = branches[0].direction if len(branches[0].points_mm) < 3 else _unit(
        branches[0].points_mm[1] - branches[0].points_mm[0])
    sidecar = {
        "format": SIDECAR_FORMAT,
        "units": "mm",
        "frame": "LPS",
        "entry": {"origin_mm": offset.tolist(), "axis": entry_axis.tolist()},
        "targets": _targets(mesh, branches),
        "ground_truth": {"branches": [_branch_json(b) for b in branches]},
        "provenance": {
            "generator": "planner.world.generator",
            "generator_version": GENERATOR_VERSION,
            "seed": int(seed),
            "settings": {f: (list(getattr(s, f)) if isinstance(getattr(s, f), tuple) else getattr(s, f))
                         for f in s.__dataclass_fields__},
            "morphometry": "Weibel 1963 / Horsfield 1994 (Tu et al. Tables 3.2-3.3); carinal angle 60+-8 deg",
            "command": f"espin phantom generate --seed {int(seed)} --generations {s.generations}",
        },
    }
    return mesh, sidecar


def _branch_json(b: _Branch) -> dict:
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


def _targets(mesh: trimesh.Trimesh, branches: list[_Branch], max_generation: int = 3) -> dict:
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
        cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(b.points_mm, axis=0), axis=1))])
        i = int(np.searchsorted(cum, cum[-1] - back))
        i = min(max(i, 0), len(b.points_mm) - 2)
        origins.append(b.points_mm[i])
        dirs.append(_unit(b.points_mm[-1] - b.points_mm[i]))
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


def sidecar_path(mesh_path: str | Path) -> Path:
    """``NAME.json`` beside ``NAME.stl`` (any mesh extension)."""
    return Path(mesh_path).with_suffix(".json")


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
