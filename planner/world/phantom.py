"""Phantom meshes in: read an airway lumen surface, repair what can be repaired, refuse what cannot,
and find where the robot enters.

Formats: STL, OBJ, PLY, OFF (trimesh) and VTK, VTP, VTU (meshio; what 3D Slicer and VMTK export).
A sidecar ``NAME.json`` beside ``NAME.stl`` may give ``units`` ('mm' or 'm'), the ``entry``
{``origin_mm``, ``axis``}, named ``targets`` {name: {``point_mm``, ``normal``}} and ``provenance``;
coordinates in a sidecar are always millimetres in the phantom frame (the names say so), whatever
unit the mesh file uses. Without a sidecar everything is derived:

- units: an adult airway tree spans 100-300 mm, so a mesh 0.05-0.6 units across is in metres
  (scaled by 1000, with a warning);
- components: the largest one is the airway, the others are dropped with a warning;
- defects: vertices merged, degenerate and duplicate faces removed, open boundary loops closed by
  fans (a warning says how many and how wide), normals made consistent and outward;
- entry: segmentations are closed by flat caps wherever they were cut; the trachea is the widest
  terminal branch, so its cap is the largest flat cap. Its centre is ``entry.origin_mm``; the
  inward ``entry.axis`` is fitted through the centres of cross-sections a little way down the
  trachea (the CT cut need not be perpendicular to it). The cap is removed from ``wall``: the
  robot enters through it.

Everything returned is in millimetres in the phantom frame (the mesh file's own frame: LPS for
3D Slicer exports and generated phantoms).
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
from planner.world.wall import Wall

TRIMESH_FORMATS = {".stl", ".obj", ".ply", ".off"}
MESHIO_FORMATS = {".vtk", ".vtp", ".vtu"}
FORMATS = tuple(sorted(TRIMESH_FORMATS | MESHIO_FORMATS))

LOADER_VERSION = 4
"""Bump when the repair or entry detection changes: it is part of the cache key."""

AIRWAY_SPAN_MM = (40.0, 600.0)
"""Largest bounding-box extent of a plausible airway mesh in mm (a lone trachea to a whole tree)."""

REPO_ROOT = Path(__file__).resolve().parents[2]
PHANTOM_DIR = REPO_ROOT / "phantoms"
DEFAULT_PHANTOM = PHANTOM_DIR / "default.stl"
"""The phantom ``espin plan`` uses when none is given."""


@dataclass(frozen=True)
class Entry:
    """Where the robot enters the phantom (the trachea cap)."""

    origin_mm: np.ndarray
    """(3,) centre of the trachea cap, phantom frame, mm."""
    axis: np.ndarray
    """(3,) unit vector pointing into the airway along the trachea."""
    radius_mm: float | None = None
    """Equivalent radius sqrt(area / pi) of the cap, mm (None when given by a sidecar)."""
    source: str = "cap"
    """How it was found: 'sidecar', 'cap' (largest flat cap) or 'tree' (widest terminal branch)."""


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
    """Every flat cap found (``flat_caps`` dicts), or None when loaded from the cache."""

    @functools.cached_property
    def tree(self):
        """The AirwayTree (computed on first use, cached on disk by sha256)."""
        from planner.world.airway import airway_tree

        return airway_tree(self)

    @functools.cached_property
    def wall_geometry(self) -> Wall:
        """The one cleaned, outward-oriented :class:`planner.world.wall.Wall` of ``wall``
        (triangles, pseudo-normals, KD-trees; built on first use): every collision model and SDF
        of this phantom queries it."""
        return Wall.from_surface(self.wall, self.mesh)


# --------------------------------------------------------------------------- reading


def _read_any(path: Path) -> trimesh.Trimesh:
    ext = path.suffix.lower()
    if ext in MESHIO_FORMATS:
        import meshio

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
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:
        raise MeshError(f"cannot read {path.name} as {ext[1:].upper()}: {e}; check the file is a mesh") from e
    if not isinstance(loaded, trimesh.Trimesh):
        raise MeshError(f"{path.name} holds no triangle surface (a point cloud or an empty scene); "
                        "export the segmentation as a closed surface model")
    return loaded


def read_sidecar(mesh_path: str | Path) -> dict | None:
    """The parsed ``NAME.json`` beside ``mesh_path``, or None; MeshError if it is malformed."""
    jp = Path(mesh_path).with_suffix(".json")
    if not jp.is_file():
        return None
    try:
        side = json.loads(jp.read_text())
    except (OSError, ValueError) as e:
        raise MeshError(f"sidecar {jp.name} is not valid JSON ({e}); fix or delete it") from e
    if not isinstance(side, dict):
        raise MeshError(f"sidecar {jp.name} must hold a JSON object, not {type(side).__name__}")
    units = side.get("units")
    if units is not None and units not in ("mm", "m"):
        raise MeshError(f"sidecar {jp.name}: units must be 'mm' or 'm', got {units!r}")
    entry = side.get("entry")
    if entry is not None:
        try:
            o = np.asarray(entry["origin_mm"], float).reshape(3)
            a = np.asarray(entry["axis"], float).reshape(3)
        except (KeyError, TypeError, ValueError) as e:
            raise MeshError(f"sidecar {jp.name}: entry needs origin_mm [x, y, z] and axis [x, y, z]") from e
        if not (np.all(np.isfinite(o)) and np.all(np.isfinite(a)) and np.linalg.norm(a) > 1e-9):
            raise MeshError(f"sidecar {jp.name}: entry origin_mm/axis must be finite and axis non-zero")
    for name, t in (side.get("targets") or {}).items():
        try:
            np.asarray(t["point_mm"], float).reshape(3)
            if "normal" in t and t["normal"] is not None:
                np.asarray(t["normal"], float).reshape(3)
        except (KeyError, TypeError, ValueError) as e:
            raise MeshError(f"sidecar {jp.name}: target {name!r} needs point_mm [x, y, z] (and optional normal)") from e
    return side


def _detect_units(extent: float, declared: str | None, name: str) -> tuple[str, float, list[str]]:
    """(units, scale to mm, warnings) from the largest bbox extent in file units."""
    if declared == "mm":
        return "mm", 1.0, []
    if declared == "m":
        return "m", 1000.0, [f"{name}: units 'm' from the sidecar: scaled by 1000 to mm"]
    lo, hi = AIRWAY_SPAN_MM
    if lo <= extent <= hi:
        return "mm", 1.0, []
    if lo / 1000.0 <= extent <= hi / 1000.0:
        return "m", 1000.0, [f"{name}: spans {extent:.3g} units, an airway tree in metres: scaled by 1000 to mm"]
    raise MeshError(f"{name} spans {extent:.4g} units across: neither an airway in mm ({lo:g}-{hi:g}) nor in m; "
                    "give \"units\" in a sidecar NAME.json")


# --------------------------------------------------------------------------- repair


def _boundary_loops(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """Open boundary loops as vertex index arrays (edges used by exactly one face)."""
    edges = mesh.edges_sorted
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    boundary = uniq[counts == 1]
    if len(boundary) == 0:
        return []
    import networkx as nx

    g = nx.Graph()
    g.add_edges_from(map(tuple, boundary))
    loops = []
    for comp in nx.connected_components(g):
        sub = g.subgraph(comp)
        if all(d == 2 for _, d in sub.degree()) and len(comp) >= 3:
            cyc = [u for u, _ in nx.find_cycle(sub)]
            loops.append(np.asarray(cyc))
    return loops


def _close_loops(mesh: trimesh.Trimesh, loops: list[np.ndarray]) -> trimesh.Trimesh:
    """Close each loop by a fan from its centroid (a flat-ish cap, as Slicer would have made)."""
    verts = [mesh.vertices]
    faces = [mesh.faces]
    n = len(mesh.vertices)
    for loop in loops:
        c = mesh.vertices[loop].mean(0)
        verts.append(c[None])
        faces.append(np.column_stack([loop, np.roll(loop, -1), np.full(len(loop), n)]))
        n += 1
    return trimesh.Trimesh(np.vstack(verts), np.vstack(faces), process=False)


def _repair(mesh: trimesh.Trimesh, name: str) -> tuple[trimesh.Trimesh, list[str]]:
    warns: list[str] = []
    mesh.merge_vertices()
    keep = mesh.nondegenerate_faces()
    uniq = np.zeros(len(mesh.faces), bool)
    uniq[mesh.unique_faces()] = True
    keep &= uniq
    if not np.all(keep):
        warns.append(f"{name}: removed {int((~keep).sum())} degenerate or duplicate faces")
        mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise MeshError(f"{name} has no usable faces (all degenerate); export the surface again")
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        sizes = np.array([p.area for p in parts])
        order = np.argsort(-sizes)
        dropped = int(sum(len(parts[i].faces) for i in order[1:]))
        warns.append(f"{name}: {len(parts)} separate components; kept the airway (largest, "
                     f"{len(parts[order[0]].faces)} faces), dropped {len(parts) - 1} others ({dropped} faces)")
        mesh = parts[order[0]]
    loops = _boundary_loops(mesh)
    if loops:
        spans = [float(np.ptp(mesh.vertices[lp], axis=0).max()) for lp in loops]
        mesh = _close_loops(mesh, loops)
        warns.append(f"{name}: closed {len(loops)} open boundary loop(s) (largest {max(spans):.1f} mm across) with fan caps")
        mesh.merge_vertices()
    trimesh.repair.fix_winding(mesh)
    if not mesh.is_watertight:
        raise MeshError(f"{name} is not a closed surface even after repair (non-manifold edges or holes that are not "
                        "simple loops); fill the holes in Slicer or MeshLab and export again")
    if mesh.volume < 0:
        mesh.invert()
    return mesh, warns


# --------------------------------------------------------------------------- entry


def _smoothed_face_normals(normals: np.ndarray, adj: np.ndarray, area: np.ndarray, iterations: int) -> np.ndarray:
    """Face normals (F, 3) averaged ``iterations`` times with their edge neighbours (area-weighted)."""
    from scipy.sparse import coo_matrix

    n = normals.copy()
    nf = len(n)
    rows = np.concatenate([adj[:, 0], adj[:, 1], np.arange(nf)])
    cols = np.concatenate([adj[:, 1], adj[:, 0], np.arange(nf)])
    A = coo_matrix((area[cols], (rows, cols)), shape=(nf, nf)).tocsr()
    for _ in range(iterations):
        n = A @ n
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return n


def _face_neighbours(adj: np.ndarray, nf: int) -> np.ndarray:
    """(F, 3) edge-neighbour face indices of each face (-1 where a face has fewer)."""
    a = np.concatenate([adj[:, 0], adj[:, 1]])
    b = np.concatenate([adj[:, 1], adj[:, 0]])
    order = np.argsort(a, kind="stable")
    a, b = a[order], b[order]
    slot = np.arange(len(a)) - np.searchsorted(a, a)
    nbr = -np.ones((nf, 3), int)
    ok = slot < 3
    nbr[a[ok], slot[ok]] = b[ok]
    return nbr


def _connected_part(member: np.ndarray, seed: np.ndarray, nbr: np.ndarray) -> np.ndarray:
    """The faces of ``member`` edge-connected (within ``member``) to any face of ``seed``."""
    mset = set(member.tolist())
    todo = [f for f in seed.tolist() if f in mset]
    seen = set(todo)
    while todo:
        f = todo.pop()
        for g in nbr[f]:
            if g >= 0 and g in mset and g not in seen:
                seen.add(g)
                todo.append(g)
    return np.fromiter(seen, int, len(seen))


def flat_caps(mesh: trimesh.Trimesh, min_radius_mm: float = 0.75, plane_tol_mm: float = 0.25,
              tilt_deg: float = 30.0, rim_cos: float = 0.47, max_candidates: int = 400) -> list[dict]:
    """Flat caps of a closed lumen surface, where a segmentation was cut.

    Seeds are patches of faces whose smoothed normals (3 rounds of neighbour averaging, so
    per-vertex noise does not fragment them) agree within 3 deg across each edge. Each seed is
    grown into the plane it lies in: every face within ``plane_tol_mm`` of that plane whose own
    normal is within ``tilt_deg`` of the plane's. It is a cap if it is a disk (no vertex farther
    than 2 equivalent radii sqrt(area / pi) from its centre: flat strips along a wall are not),
    at least ``min_radius_mm`` in equivalent radius, and the wall meets it at an angle: 0.3-1 mm
    inside the lumen beyond its rim the surface runs across the plane (mean |n . normal| below
    ``rim_cos``; measured <= 0.42 at cuts, >= 0.52 at flat spots of a smooth wall, which just
    continue). Returns dicts with ``faces``
    (indices), ``centre_mm`` (3,), ``normal`` (3,) outward unit, ``radius_mm``; largest first.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    adj = np.array(mesh.face_adjacency)
    area = np.array(mesh.area_faces)
    # Plain arrays: trimesh re-hashes its tracked arrays on every attribute access.
    fnorm = np.array(mesh.face_normals)
    tcent = np.array(mesh.triangles_center)
    verts = np.array(mesh.vertices)
    faces = np.array(mesh.faces)
    nf = len(faces)
    # Seeds: flat patches under smoothed normals (noise-proof; finds the big caps) and under the
    # raw ones (smoothing bleeds the rim into a small cap of a few faces).
    seeds = []
    for normals, crease in ((_smoothed_face_normals(fnorm, adj, area, 3), 3.0), (fnorm, 2.0)):
        cos_e = np.einsum("ij,ij->i", normals[adj[:, 0]], normals[adj[:, 1]])
        ok = cos_e > np.cos(np.radians(crease))
        g = coo_matrix((np.ones(int(ok.sum())), (adj[ok, 0], adj[ok, 1])), shape=(nf, nf))
        n_lab, labels = connected_components(g, directed=False)
        sums = np.bincount(labels, weights=area, minlength=n_lab)
        # cheap prefilter, all patches at once: flat ones have area-weighted normals that agree
        res = np.stack([np.bincount(labels, weights=area * fnorm[:, k], minlength=n_lab) for k in range(3)], 1)
        flatness = np.linalg.norm(res, axis=1) / np.maximum(sums, 1e-12)
        order = np.argsort(-sums)
        order = order[(sums[order] >= 0.25 * np.pi * min_radius_mm ** 2) & (flatness[order] > 0.99)][:max_candidates]
        by_label = np.argsort(labels, kind="stable")
        starts = np.searchsorted(labels[by_label], order)
        ends_ = np.searchsorted(labels[by_label], order, side="right")
        seeds += [(float(sums[lab]), by_label[a:b]) for lab, a, b in zip(order, starts, ends_)]
    seeds.sort(key=lambda x: -x[0])
    nbr = _face_neighbours(adj, nf)
    kd = cKDTree(tcent)
    caps: list[dict] = []
    for _area, f in seeds:
        if len(f) < 3:
            continue
        w = area[f]
        centre = (tcent[f] * w[:, None]).sum(0) / w.sum()
        nrm = (fnorm[f] * w[:, None]).sum(0)
        if np.linalg.norm(nrm) < 1e-12:
            continue
        nrm /= np.linalg.norm(nrm)
        if any(np.linalg.norm(c["centre_mm"] - centre) < c["radius_mm"] for c in caps):
            continue  # a piece of a cap already found
        r0 = float(np.sqrt(w.sum() / np.pi))
        for _ in range(2):  # grow into the plane, refit, grow again
            near = np.asarray(kd.query_ball_point(centre, 3.0 * r0 + 2.0))
            d = (tcent[near] - centre) @ nrm
            member = near[(np.abs(d) < plane_tol_mm) & (fnorm[near] @ nrm > np.cos(np.radians(tilt_deg)))]
            member = _connected_part(member, f, nbr)
            if len(member) < 3:
                break
            w = area[member]
            centre = (tcent[member] * w[:, None]).sum(0) / w.sum()
            nrm = (fnorm[member] * w[:, None]).sum(0)
            nrm /= np.linalg.norm(nrm)
            r0 = float(np.sqrt(w.sum() / np.pi))
        else:
            pass
        if len(member) < 3 or r0 < min_radius_mm:
            continue
        if any(np.linalg.norm(c["centre_mm"] - centre) < 0.5 * max(c["radius_mm"], r0) for c in caps):
            continue  # grew into a cap already found
        far = np.linalg.norm(verts[np.unique(faces[member])] - centre, axis=1).max()
        if far > 2.0 * r0:
            continue  # a strip, not a disk
        # the wall just inside the lumen beyond the rim: across the plane for a cut
        near = np.asarray(kd.query_ball_point(centre, 1.6 * r0 + 2.0))
        depth = -(tcent[near] - centre) @ nrm  # into the lumen
        radial = np.linalg.norm((tcent[near] - centre) - np.outer(-depth, nrm), axis=1)
        ring = near[(depth > 0.3) & (depth < 1.0) & (radial > 0.5 * r0)]
        if len(ring) < 3 or float(np.abs(fnorm[ring] @ nrm).mean()) > rim_cos:
            continue
        caps.append({"faces": member, "centre_mm": centre, "normal": nrm, "radius_mm": r0})
    caps.sort(key=lambda c: -c["radius_mm"])
    return caps


def _section_centre(mesh: trimesh.Trimesh, origin: np.ndarray, axis: np.ndarray, depth: float,
                    radius: float) -> np.ndarray | None:
    """Centroid of the cross-section of the lumen at ``depth`` mm along ``axis`` (curve-length
    weighted), using only the loop within 2 radii of the axis; None if the plane misses."""
    from trimesh.intersections import mesh_plane

    p0 = origin + depth * axis
    lines = mesh_plane(mesh, axis, p0)
    if len(lines) == 0:
        return None
    mid = lines.mean(1)
    off = mid - p0
    off -= np.outer(off @ axis, axis)
    near = np.linalg.norm(off, axis=1) < 2.0 * radius
    if near.sum() < 6:
        return None
    seg_len = np.linalg.norm(lines[near, 1] - lines[near, 0], axis=1)
    return (mid[near] * seg_len[:, None]).sum(0) / seg_len.sum()


def detect_entry(mesh: trimesh.Trimesh, caps: list[dict] | None = None) -> tuple[Entry, np.ndarray]:
    """The trachea cap (the largest flat cap) and the inward axis along the trachea.
    Returns (Entry, cap face indices). MeshError if the mesh has no flat cap at all."""
    caps = flat_caps(mesh) if caps is None else caps
    if not caps:
        raise MeshError("no flat cap found where the trachea was cut; give the entry (origin_mm, axis) in a sidecar NAME.json")
    cap = caps[0]
    origin = cap["centre_mm"]
    axis = -cap["normal"]
    r = cap["radius_mm"]
    # Fit the trachea's axis through section centres 1-3 cap radii down: the cut plane may be tilted.
    centres = [origin]
    for k in (1.0, 1.5, 2.0, 2.5, 3.0):
        c = _section_centre(mesh, origin, axis, k * r, r)
        if c is not None:
            centres.append(c)
    if len(centres) >= 3:
        pts = np.asarray(centres)
        _, _, vt = np.linalg.svd(pts - pts.mean(0))
        d = vt[0] if vt[0] @ axis > 0 else -vt[0]
        if d @ axis > np.cos(np.radians(45)):  # trust the fit unless the sections went astray
            axis = d
    return Entry(origin_mm=origin, axis=axis / np.linalg.norm(axis), radius_mm=r, source="cap"), cap["faces"]


def _cap_faces_at(mesh: trimesh.Trimesh, origin: np.ndarray, caps: list[dict]) -> np.ndarray:
    """Faces of the flat cap nearest a sidecar entry origin (within its radius), else none."""
    best = None
    for c in caps:
        d = np.linalg.norm(c["centre_mm"] - origin)
        if d <= max(2.0, c["radius_mm"]) and (best is None or d < best[0]):
            best = (d, c)
    return best[1]["faces"] if best else np.zeros(0, int)


# --------------------------------------------------------------------------- public API


def load_phantom(path: str | Path, use_cache: bool = True) -> Phantom:
    """Load, repair and validate an airway mesh (and its sidecar), find the entry.

    ``use_cache``: reuse the repaired mesh from ``cache_dir()`` when this exact file (and sidecar)
    was loaded before. Raises MeshError (one line, saying what to do) if it cannot be used.
    """
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"no such mesh file: {path}")
    ext = path.suffix.lower()
    if ext not in TRIMESH_FORMATS | MESHIO_FORMATS:
        raise MeshError(f"{path.name}: unsupported mesh format {ext or '(none)'}; use one of {', '.join(FORMATS)}")
    if path.stat().st_size == 0:
        raise MeshError(f"{path.name} is empty (0 bytes); export the airway surface again")
    sha = sha256_file(path)
    side = read_sidecar(path)
    cached = cache_path("mesh", sha256_json({"mesh": sha, "sidecar": side, "v": LOADER_VERSION}), ".npz") \
        if use_cache else None
    entry = load_npz(cached) if cached is not None else None
    if entry is not None:
        try:
            return _from_cache(entry, path, sha, side)
        except (KeyError, ValueError):
            pass  # an entry of another layout is rebuilt below
    name = path.name
    with _warnings.catch_warnings():
        _warnings.simplefilter("ignore")
        mesh = _read_any(path)
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise MeshError(f"{name} is empty (no faces); export the airway surface again")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MeshError(f"{name} has non-finite vertex coordinates; export it again")
    extent = float(np.ptp(mesh.vertices, axis=0).max())
    units, scale, warns = _detect_units(extent, side.get("units") if side else None, name)
    if scale != 1.0:
        mesh.apply_scale(scale)
    with np.errstate(all="ignore"):  # a flat sheet has zero volume: trimesh divides by it
        mesh, more = _repair(mesh, name)
        volume = float(mesh.volume)
    warns += more
    min_volume = np.pi * 1.0 ** 2 * 10.0  # a 2 mm x 10 mm tube: anything smaller is no airway
    if not volume >= min_volume:
        raise MeshError(f"{name} encloses no lumen ({volume:.3g} mm^3 after repair); it must be a closed airway surface")
    caps = flat_caps(mesh)
    if side and side.get("entry"):
        o = np.asarray(side["entry"]["origin_mm"], float)
        a = np.asarray(side["entry"]["axis"], float)
        entry = Entry(origin_mm=o, axis=a / np.linalg.norm(a), source="sidecar")
        cap_faces = _cap_faces_at(mesh, o, caps)
    elif caps:
        entry, cap_faces = detect_entry(mesh, caps)
    else:
        from planner.world.airway import entry_from_tree

        entry = entry_from_tree(mesh)
        cap_faces = np.zeros(0, int)
        warns.append(f"{name}: no flat cap found; entry placed at the end of the widest terminal branch")
    ph = _assemble(path, sha, units, mesh, entry, cap_faces, side, warns, caps)
    if cached is not None:
        _to_cache(cached, ph)
    return ph


def _targets_from(side: dict | None) -> dict:
    out = {}
    for name, t in ((side or {}).get("targets") or {}).items():
        n = t.get("normal")
        n = None if n is None else np.asarray(n, float) / max(np.linalg.norm(n), 1e-12)
        out[name] = {"point_mm": np.asarray(t["point_mm"], float), "normal": n}
    return out


def _assemble(path, sha, units, mesh, entry, cap_faces, side, warns, caps=None) -> Phantom:
    mask = np.ones(len(mesh.faces), bool)
    mask[cap_faces] = False
    wall = trimesh.Trimesh(mesh.vertices.copy(), mesh.faces[mask], process=False)
    return Phantom(path=path, sha256=sha, units=units, mesh=mesh, wall=wall, entry=entry,
                   targets=_targets_from(side), warnings=list(warns), sidecar=side,
                   cap_faces=np.asarray(cap_faces, int), caps=caps)


def _to_cache(cached: Path, ph: Phantom) -> None:
    meta = {"units": ph.units, "warnings": ph.warnings, "entry_source": ph.entry.source,
            "entry_radius_mm": ph.entry.radius_mm}
    store_npz(cached, vertices=ph.mesh.vertices, faces=ph.mesh.faces, cap_faces=ph.cap_faces,
              origin=ph.entry.origin_mm, axis=ph.entry.axis, meta=np.array(json.dumps(meta)))


def _from_cache(z: dict, path: Path, sha: str, side: dict | None) -> Phantom:
    meta = json.loads(str(z["meta"]))
    mesh = trimesh.Trimesh(z["vertices"], z["faces"], process=False)
    entry = Entry(origin_mm=z["origin"], axis=z["axis"], radius_mm=meta["entry_radius_mm"], source=meta["entry_source"])
    return _assemble(path, sha, meta["units"], mesh, entry, z["cap_faces"], side, meta["warnings"])
