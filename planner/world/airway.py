"""The airway tree: centrelines with the lumen radius along them, as named branches.

Method (one pass, a few seconds for a whole segmentation, cached on disk by mesh sha256):

1. voxelise the interior of the closed lumen surface by ray parity along z (exact for a closed
   mesh, vectorised over triangle-column pairs; the grid is offset by an irrational fraction of the
   pitch so no ray runs through a vertex or edge);
2. thin the voxel set to a one-voxel skeleton (scikit-image, Lee 1994);
3. turn the skeleton into a graph (networkx), merge adjacent junction voxels, prune spurs (a leaf
   whose tip sticks out less than ``spur_mm`` beyond the lumen radius at its junction is a bump of
   the wall, not an airway), break loops by a shortest-path tree from the entry;
4. smooth each branch's voxel path and measure the radius at each point as the distance to the
   wall (nearest surface point); extend the trachea back to the entry and each leaf forward to
   the wall it ends at (skeletons stop about one radius short of an end);
5. name the branches: from the sidecar's ground truth when there is one (each found branch takes
   the name of the ground-truth centreline it runs along), else ``Trachea`` for the entry branch
   and systematic ids ``B1``, ``B2``, ``B1.1``, ... (children ordered widest first).

Branch statistics (``min_radius_mm``, ``mean_radius_mm``, ``direction``) are taken over the branch's
*core*: its points more than the junction radius away from either junction, where the lumen is a
tube and not a bifurcation.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from planner.core.cache import cache_path, load_json, store_json
from planner.core.errors import MeshError
from planner.core.hashing import sha256_json

AIRWAY_VERSION = 4
"""Bump when the method changes: it is part of the tree cache key."""


@dataclass(frozen=True)
class TreeSettings:
    """How the centreline tree is extracted."""

    pitch_mm: float = 0.5
    """Voxel size, mm. 0.5 mm resolves generation-3 bronchi (radius ~2.9 mm, ~6 voxels across)."""
    spur_mm: float = 1.5
    """A leaf is a spur if its tip reaches less than this beyond the lumen radius at its junction, mm."""
    smooth_window: int = 7
    """Moving-average window (points) applied to skeleton paths to remove voxel staircase."""
    target_voxels: int = 16_000_000
    """On large meshes the pitch grows until the grid has at most this many voxels (a whole-thorax
    segmentation gets ~0.7 mm): cost stays bounded, and since rays re-centre the centreline and
    measure the radii, the pitch only has to resolve the topology of the branches that matter."""
    max_voxels: int = 120_000_000
    """Refuse (MeshError) grids larger than this instead of running out of memory."""

    def __post_init__(self):
        if not 0.1 <= float(self.pitch_mm) <= 3.0:
            raise ValueError(f"pitch_mm must be in 0.1..3.0 mm, got {self.pitch_mm!r}")
        if not 0.0 <= float(self.spur_mm) <= 20.0:
            raise ValueError(f"spur_mm must be in 0..20 mm, got {self.spur_mm!r}")
        if not isinstance(self.smooth_window, int) or not 1 <= self.smooth_window <= 51:
            raise ValueError(f"smooth_window must be an integer 1..51, got {self.smooth_window!r}")
        if int(self.target_voxels) < 1000:
            raise ValueError(f"target_voxels must be at least 1000, got {self.target_voxels!r}")
        if int(self.max_voxels) < 1000:
            raise ValueError(f"max_voxels must be at least 1000, got {self.max_voxels!r}")


@dataclass(frozen=True)
class Branch:
    """One airway branch, from its parent junction (or the entry) to its end."""

    name: str
    """Anatomical name (Trachea, RMB, ...) or systematic id (B1.2)."""
    parent: str | None
    """Name of the parent branch (None for the trachea)."""
    generation: int
    """0 for the trachea, parent's + 1 below."""
    points_mm: np.ndarray
    """(M, 3) centreline from the parent junction (or the entry) towards the tip, mm."""
    radius_mm: np.ndarray
    """(M,) lumen radius at each centreline point (distance to the wall), mm."""
    length_mm: float
    """Arc length of ``points_mm``, mm."""
    min_radius_mm: float
    """Smallest radius over the core (away from junctions), mm."""
    mean_radius_mm: float
    """Mean radius over the core, mm."""
    direction: np.ndarray
    """(3,) unit: the core's principal direction, pointing towards the tip."""
    branching_angle_rad: float | None
    """Angle between this branch's direction and its parent's (None for the trachea), rad."""
    children: tuple = ()
    """Names of the child branches."""
    core: tuple = (0, 0)
    """Index range [start, stop) of ``points_mm`` used for the statistics."""

    def summary(self) -> dict:
        """The ``espin phantom info --json`` branch object (contract) plus direction/angle."""
        return {
            "name": self.name, "parent": self.parent, "generation": self.generation,
            "length_mm": round(self.length_mm, 3), "min_radius_mm": round(self.min_radius_mm, 3),
            "mean_radius_mm": round(self.mean_radius_mm, 3),
            "direction": [round(float(v), 5) for v in self.direction],
            "branching_angle_deg": None if self.branching_angle_rad is None
            else round(math.degrees(self.branching_angle_rad), 2),
        }


@dataclass(frozen=True)
class AirwayTree:
    """The branches of an airway, parents before children, the trachea first."""

    branches: list
    """list of Branch."""
    entry_origin_mm: np.ndarray
    """(3,) where the centreline starts (the entry), mm."""
    settings: TreeSettings = field(default_factory=TreeSettings)
    """How it was extracted."""
    warnings: list = field(default_factory=list)
    """Loops broken, spurs pruned beyond the usual, ..."""
    target_points: dict = field(default_factory=dict)
    """name -> {'point_mm', 'normal'}: the wall point straight ahead of each branch end (or {})."""

    def names(self) -> list[str]:
        return [b.name for b in self.branches]

    def branch(self, name: str) -> Branch:
        """The branch called ``name``; MeshError listing the valid names otherwise."""
        for b in self.branches:
            if b.name == name:
                return b
        raise MeshError(f"no branch {name!r} in this airway; branches are: {', '.join(self.names())}")

    def ancestors(self, name: str) -> list[Branch]:
        """Branches from the trachea down to ``name`` (inclusive)."""
        chain = [self.branch(name)]
        while chain[-1].parent is not None:
            chain.append(self.branch(chain[-1].parent))
        return chain[::-1]

    def path_to(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Centreline from the entry to the end of branch ``name``: (points_mm (P, 3), radius_mm (P,))."""
        pts, rad = [], []
        for i, b in enumerate(self.ancestors(name)):
            s = 0 if i == 0 else 1  # a child's first point is its parent's last (the junction)
            pts.append(b.points_mm[s:])
            rad.append(b.radius_mm[s:])
        return np.vstack(pts), np.concatenate(rad)

    def suggested_targets(self, robot_diameter_mm: float = 5.0, max_generation: int = 3) -> list[dict]:
        """Branches the robot could enter by diameter: generation 1..``max_generation`` whose whole
        path from the entry is wider than ``robot_diameter_mm`` (core minimum radius). Each is
        {'name', 'branch', 'generation', 'point_mm' (the wall point ahead of the branch end, else the
        centreline end), 'normal' (inward, or None), 'approach_mm' (centreline end), 'min_diameter_mm'
        (narrowest core diameter on the way)}."""
        if robot_diameter_mm <= 0:
            raise ValueError(f"robot_diameter_mm must be positive, got {robot_diameter_mm!r}")
        out = []
        for b in self.branches:
            if not 1 <= b.generation <= max_generation:
                continue
            narrowest = min(2 * a.min_radius_mm for a in self.ancestors(b.name))
            if narrowest < robot_diameter_mm:
                continue
            tp = self.target_points.get(b.name)
            out.append({
                "name": b.name, "branch": b.name, "generation": b.generation,
                "point_mm": (tp["point_mm"] if tp else b.points_mm[-1]).tolist(),
                "normal": None if not tp or tp.get("normal") is None else np.asarray(tp["normal"]).tolist(),
                "approach_mm": b.points_mm[b.core[1] - 1].tolist(),
                "min_diameter_mm": round(float(narrowest), 3),
            })
        return out

    # ---- (de)serialisation for the disk cache (JSON, no pickle)
    def to_json(self) -> dict:
        return {
            "version": AIRWAY_VERSION,
            "entry_origin_mm": self.entry_origin_mm.tolist(),
            "warnings": list(self.warnings),
            "target_points": {k: {"point_mm": np.asarray(v["point_mm"]).tolist(),
                                  "normal": None if v.get("normal") is None else np.asarray(v["normal"]).tolist()}
                              for k, v in self.target_points.items()},
            "branches": [{
                "name": b.name, "parent": b.parent, "generation": b.generation,
                "points_mm": b.points_mm.tolist(), "radius_mm": b.radius_mm.tolist(),
                "length_mm": b.length_mm, "min_radius_mm": b.min_radius_mm, "mean_radius_mm": b.mean_radius_mm,
                "direction": b.direction.tolist(), "branching_angle_rad": b.branching_angle_rad,
                "children": list(b.children), "core": list(b.core)} for b in self.branches],
        }

    @classmethod
    def from_json(cls, d: dict, settings: TreeSettings) -> AirwayTree:
        brs = [Branch(name=b["name"], parent=b["parent"], generation=b["generation"],
                      points_mm=np.asarray(b["points_mm"], float), radius_mm=np.asarray(b["radius_mm"], float),
                      length_mm=b["length_mm"], min_radius_mm=b["min_radius_mm"], mean_radius_mm=b["mean_radius_mm"],
                      direction=np.asarray(b["direction"], float), branching_angle_rad=b["branching_angle_rad"],
                      children=tuple(b["children"]), core=tuple(b["core"])) for b in d["branches"]]
        tps = {k: {"point_mm": np.asarray(v["point_mm"], float),
                   "normal": None if v["normal"] is None else np.asarray(v["normal"], float)}
               for k, v in d.get("target_points", {}).items()}
        return cls(branches=brs, entry_origin_mm=np.asarray(d["entry_origin_mm"], float), settings=settings,
                   warnings=list(d.get("warnings", [])), target_points=tps)


# --------------------------------------------------------------------------- voxels


def voxelize_interior(mesh, pitch_mm: float, max_voxels: int = 120_000_000,
                      margin_mm: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Interior of a closed surface on a regular grid by ray parity along +z.

    Returns ``(inside (nx, ny, nz) bool, lo_mm (3,))``: voxel (i, j, k) has its centre at
    ``lo_mm + pitch_mm * (i, j, k)``. Cost ~ faces + voxels; exact for a watertight mesh.
    """
    h = float(pitch_mm)
    b = np.asarray(mesh.bounds, float) + np.array([[-1.0], [1.0]]) * float(margin_mm)
    # Irrational sub-voxel offsets keep rays off vertices and edges of grid-made meshes.
    lo = b[0] - 2 * h + h * np.array([0.1234567, 0.2345671, 0.0])
    shape = (np.ceil((b[1] - lo) / h).astype(int) + 3)
    if int(np.prod(shape)) > max_voxels:
        raise MeshError(f"the mesh needs a {shape[0]}x{shape[1]}x{shape[2]} voxel grid at {h} mm; "
                        "use a coarser pitch or crop the segmentation")
    tri = np.asarray(mesh.triangles, float)
    xy = tri[:, :, :2]
    i0 = np.ceil((xy.min(1) - lo[:2]) / h).astype(np.int64)
    i1 = np.floor((xy.max(1) - lo[:2]) / h).astype(np.int64)
    nx = np.maximum(i1[:, 0] - i0[:, 0] + 1, 0)
    ny = np.maximum(i1[:, 1] - i0[:, 1] + 1, 0)
    cnt = nx * ny
    t = np.repeat(np.arange(len(tri)), cnt)  # one row per (triangle, candidate column) pair
    k = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    ix = i0[t, 0] + k // ny[t]
    iy = i0[t, 1] + k % ny[t]
    a, bb, c = tri[t, 0], tri[t, 1], tri[t, 2]
    v0x, v0y = bb[:, 0] - a[:, 0], bb[:, 1] - a[:, 1]
    v1x, v1y = c[:, 0] - a[:, 0], c[:, 1] - a[:, 1]
    wx, wy = lo[0] + ix * h - a[:, 0], lo[1] + iy * h - a[:, 1]
    den = v0x * v1y - v1x * v0y
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (wx * v1y - v1x * wy) / den
        v = (v0x * wy - wx * v0y) / den
    with np.errstate(invalid="ignore"):  # NaN from den == 0 is masked by den != 0
        ok = (den != 0) & (u >= 0) & (v >= 0) & (u + v <= 1)
    z = a[ok, 2] + u[ok] * (bb[ok, 2] - a[ok, 2]) + v[ok] * (c[ok, 2] - a[ok, 2])
    kz = np.clip(np.ceil((z - lo[2]) / h).astype(np.int64), 0, shape[2] - 1)
    flat = (ix[ok] * shape[1] + iy[ok]) * shape[2] + kz
    # Each crossing toggles inside/outside for every voxel above it: parity of a running count.
    acc = np.bincount(flat, minlength=int(np.prod(shape))).astype(np.uint8).reshape(shape)
    inside = (np.cumsum(acc, axis=2, dtype=np.uint8) & 1).astype(bool)
    return inside, lo


# --------------------------------------------------------------------------- skeleton graph

_OFFSETS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                     if (i, j, k) > (0, 0, 0)])  # 13 half-neighbourhood offsets of 26-connectivity


def _skeleton_graph(skel: np.ndarray):
    """networkx Graph of skeleton voxels (node = voxel index tuple), 26-connected, weighted by
    the step length in voxels."""
    import networkx as nx

    vox = np.argwhere(skel)
    g = nx.Graph()
    g.add_nodes_from(map(tuple, vox))
    shape = np.array(skel.shape)
    for off in _OFFSETS:
        nb = vox + off
        ok = np.all((nb >= 0) & (nb < shape), axis=1)
        hit = np.zeros(len(vox), bool)
        hit[ok] = skel[nb[ok, 0], nb[ok, 1], nb[ok, 2]]
        w = float(np.linalg.norm(off))
        g.add_edges_from((tuple(p), tuple(q), {"w": w}) for p, q in zip(vox[hit], nb[hit]))
    return g


def _segments(g):
    """Contract a skeleton graph to key nodes (ends and merged junction clusters).
    Returns (S: MultiGraph of key ids with edge attr 'path' (list of voxel tuples from u to v),
    node_vox: key id -> list of voxels)."""
    import networkx as nx

    deg = dict(g.degree())
    junction = [n for n, d in deg.items() if d >= 3]
    jg = g.subgraph(junction)
    key_of = {}
    node_vox = {}
    kid = 0
    for comp in nx.connected_components(jg):
        for n in comp:
            key_of[n] = kid
        node_vox[kid] = list(comp)
        kid += 1
    for n, d in deg.items():
        if d == 1 or d == 0:
            key_of[n] = kid
            node_vox[kid] = [n]
            kid += 1
    S = nx.MultiGraph()
    S.add_nodes_from(node_vox)
    seen = set()
    for n0 in key_of:
        for nb in g.neighbors(n0):
            if nb in key_of and key_of[nb] == key_of[n0]:
                continue
            if (n0, nb) in seen:
                continue
            path = [n0, nb]
            prev, cur = n0, nb
            while cur not in key_of:
                nxt = [x for x in g.neighbors(cur) if x != prev]
                if not nxt:
                    break
                prev, cur = cur, nxt[0]
                path.append(cur)
            if cur not in key_of:
                continue
            seen.add((n0, nb))
            seen.add((cur, path[-2]))
            S.add_edge(key_of[n0], key_of[cur], path=path)
    # Pure deg-2 cycles with no key node (isolated rings) are dropped: they carry no branch.
    return S, node_vox


def _edge_len(path, h):
    p = np.asarray(path, float)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum() * h)


def _prune_and_tree(S, node_vox, node_pos, dist_fn, root_hint, spur_mm, h, warns, keep=frozenset()):
    """Prune spurs, break loops from the root, merge chains. Returns (root, directed edge dict
    child_key -> (parent_key, path from parent to child))."""
    import networkx as nx

    def radius_at(key):
        return float(dist_fn(node_pos[key][None])[0])

    # 1. spur pruning (iterate: removing a spur can turn a junction into a chain)
    pruned = 0
    changed = True
    while changed:
        changed = False
        for u, v, kk, data in list(S.edges(keys=True, data=True)):
            du, dv = S.degree(u), S.degree(v)
            if (du == 1) == (dv == 1):
                continue  # not a leaf edge (or an isolated segment: kept, handled below)
            leaf, junc = (u, v) if du == 1 else (v, u)
            if leaf == root_hint or leaf in keep:
                continue
            length = _edge_len(data["path"], h)
            rj = radius_at(junc)
            protrude = length + radius_at(leaf) - rj
            # a spur sticks out less than spur_mm beyond the lumen, or never leaves the junction's ball
            if protrude < spur_mm or length < rj:
                S.remove_edge(u, v, kk)
                S.remove_node(leaf)
                pruned += 1
                changed = True
        S.remove_nodes_from([n for n in list(S.nodes) if S.degree(n) == 0])
    if S.number_of_edges() == 0:
        raise MeshError("the airway skeleton is empty: the lumen is thinner than two voxels; use a finer pitch")
    # 2. keep the component containing the root
    if root_hint is None or root_hint not in S:
        raise MeshError("internal: no root for the airway tree")
    comp = nx.node_connected_component(S, root_hint)
    if len(comp) < S.number_of_nodes():
        warns.append(f"dropped {S.number_of_nodes() - len(comp)} skeleton pieces not connected to the trachea")
        S = S.subgraph(comp).copy()
    # 3. break loops: shortest-path tree from the root
    W = nx.Graph()
    for u, v, data in S.edges(data=True):
        length = _edge_len(data["path"], h)
        if u == v:
            continue  # self-loop: a ring on a junction
        if not W.has_edge(u, v) or W[u][v]["w"] > length:
            W.add_edge(u, v, w=length, path=data["path"])
    loops = S.number_of_edges() - (len(comp) - 1)
    if loops > 0:
        warns.append(f"broke {loops} loop(s) in the skeleton (blobs or fused branches in the segmentation)")
    pred = nx.dijkstra_predecessor_and_distance(W, root_hint, weight="w")[0]
    parent_of = {n: p[0] for n, p in pred.items() if p}
    # 4. merge chains through degree-2 nodes (after pruning)
    children = {}
    for c, p in parent_of.items():
        children.setdefault(p, []).append(c)

    def oriented(p, c):
        path = W[p][c]["path"]
        # path is stored u->v in voxel tuples; orient it from p's voxels to c's voxels
        pv = set(node_vox[p])
        return path if path[0] in pv else path[::-1]

    edges = {}  # child key -> (parent key, voxel path parent->child)

    def walk(p, c):
        path = list(oriented(p, c))
        while len(children.get(c, [])) == 1 and c != root_hint:
            nxt = children[c][0]
            path += list(oriented(c, nxt))[1:]
            c = nxt
        edges[c] = (p, path)
        for cc in children.get(c, []):
            walk(c, cc)

    for c in children.get(root_hint, []):
        walk(root_hint, c)
    if pruned > 50:
        warns.append(f"pruned {pruned} skeleton spurs (a rough surface)")
    return edges


def _smooth(p: np.ndarray, window: int) -> np.ndarray:
    """Moving average along a path (M, 3), end points kept fixed, window shrinking at the ends."""
    if window <= 1 or len(p) < 3:
        return p
    out = p.copy()
    half = window // 2
    for i in range(1, len(p) - 1):
        r = min(half, i, len(p) - 1 - i)
        out[i] = p[i - r:i + r + 1].mean(0)
    return out


def _resample(p: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    if s[-1] < 1e-9:
        return p[:1]
    n = max(2, int(math.ceil(s[-1] / step)) + 1)
    t = np.linspace(0, s[-1], n)
    return np.column_stack([np.interp(t, s, p[:, i]) for i in range(3)])


def _unit(v):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


class _Wall:
    """Distance to the lumen surface: nearest vertex by KD-tree, refined to the nearest triangle."""

    def __init__(self, mesh):
        from scipy.spatial import cKDTree

        self.mesh = mesh
        self.kd = cKDTree(mesh.vertices)
        tri = np.asarray(mesh.triangles, float)
        self.v0 = tri[:, 0]
        self.e1 = tri[:, 1] - tri[:, 0]
        self.e2 = tri[:, 2] - tri[:, 0]
        centres = tri.mean(1)
        self.centres = centres
        self.tri_kd = cKDTree(centres)
        self.tri_reach = float(np.linalg.norm(tri - centres[:, None], axis=2).max())

    def cast(self, origin: np.ndarray, dirs: np.ndarray, reach_mm: float, plane_normal=None) -> np.ndarray:
        """Distance (k,) along unit rays ``dirs`` (k, 3) from ``origin`` (3,) to the first wall hit
        within ``reach_mm`` (inf if none). Moller-Trumbore against the triangles near the origin
        only: trimesh's ray engine tests every triangle in each ray's bounding box, which for long
        diagonal rays is most of the mesh. With ``plane_normal`` (all rays in the plane through
        ``origin`` normal to it) only the triangles crossing that plane are tested."""
        idx = self.tri_kd.query_ball_point(origin, reach_mm + self.tri_reach)
        if not idx:
            return np.full(len(dirs), np.inf)
        idx = np.asarray(idx)
        if plane_normal is not None:
            idx = idx[np.abs((self.centres[idx] - origin) @ plane_normal) <= self.tri_reach]
            if not len(idx):
                return np.full(len(dirs), np.inf)
        v0, e1, e2 = self.v0[idx], self.e1[idx], self.e2[idx]
        P = np.cross(dirs[:, None, :], e2[None])  # (k, m, 3)
        det = np.einsum("mj,kmj->km", e1, P)
        T = origin - v0
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            u = np.einsum("mj,kmj->km", T, P) * inv
            Q = np.cross(T, e1)
            v = np.einsum("kj,mj->km", dirs, Q) * inv
            t = np.einsum("mj,mj->m", e2, Q)[None] * inv
            ok = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9) & (t <= reach_mm)
        t = np.where(ok, t, np.inf)
        return t.min(1)

    def __call__(self, pts: np.ndarray, exact: bool = False) -> np.ndarray:
        d, _ = self.kd.query(pts)
        if exact and len(pts):
            import trimesh

            _, d2, _ = trimesh.proximity.closest_point(self.mesh, pts)
            d = np.minimum(d, d2)
        return d

    def cross_sections(self, pts: np.ndarray, step_mm: float = 1.0, pairs: int = 3):
        """Re-centre a centreline and measure its lumen radius from rays cast perpendicular to it.

        At points about ``step_mm`` apart, ``pairs`` pairs of opposite rays in the normal plane hit
        the wall at d+ and d-: the half chord (d+ + d-) / 2 is the local radius (first-order blind to
        an off-centre start) and (d+ - d-) / 2 along each ray is how far the centre is off. Returns
        (points_mm (M, 3) re-centred, radius_mm (M,) median half chord), interpolated in between.
        """
        M = len(pts)
        if M < 2:
            d = self(pts)
            return pts, d
        tang = np.gradient(pts, axis=0)
        tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-12)
        s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        idx = np.unique(np.round(np.linspace(0, M - 1, max(2, int(math.ceil(s[-1] / step_mm)) + 1))).astype(int))
        t = tang[idx]
        a = np.where(np.abs(t[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
        u = np.cross(t, a)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = np.cross(t, u)
        ang = np.pi * np.arange(pairs) / pairs
        dirs = (np.cos(ang)[None, :, None] * u[:, None] + np.sin(ang)[None, :, None] * v[:, None])  # (n, pairs, 3)
        D = np.concatenate([dirs, -dirs], axis=1)  # (n, 2 * pairs, 3)
        near = self(pts[idx])
        # near a cap the nearest wall is the cap itself: reach for the side walls anyway
        near = np.maximum(near, np.median(near))
        dist = np.stack([self.cast(pts[i], D[j], 3.0 * near[j] + 2.0, t[j]) for j, i in enumerate(idx)])
        dist = dist.reshape(len(idx), 2, pairs)
        with np.errstate(invalid="ignore"):  # inf - inf where both rays escaped: masked below
            half = 0.5 * (dist[:, 0] + dist[:, 1])
            off = 0.5 * (dist[:, 0] - dist[:, 1])
        finite = np.all(np.isfinite(dist), axis=(1, 2))
        rad = np.where(finite, np.median(np.where(np.isfinite(half), half, 0), axis=1), np.nan)
        shift = (2.0 / pairs) * np.einsum("np,npk->nk", np.where(np.isfinite(off), off, 0), dirs)
        # Near junctions a ray escapes into a child branch: do not trust big shifts there.
        bad = ~finite | (np.linalg.norm(shift, axis=1) > 0.5 * np.nan_to_num(rad, nan=0.0))
        shift[bad] = 0.0
        if np.all(np.isnan(rad)):
            return pts, self(pts)
        ok = ~np.isnan(rad)
        r_all = np.interp(s, s[idx][ok], rad[ok])
        sh = np.column_stack([np.interp(s, s[idx], shift[:, k]) for k in range(3)])
        return pts + sh, r_all

    def ray(self, origin: np.ndarray, direction: np.ndarray):
        """First wall hit (point (3,), inward normal (3,)) along a ray, or None."""
        direction = _unit(direction)
        reach = 4.0 * float(self(origin[None])[0]) + 5.0
        t = float(self.cast(np.asarray(origin, float), direction[None], reach)[0])
        if not np.isfinite(t):
            loc, _ri, ti = self.mesh.ray.intersects_location(origin[None], direction[None], multiple_hits=False)
            if len(loc) == 0:
                return None
            return loc[0], -self.mesh.face_normals[ti[0]]
        hit = origin + t * direction
        _, f = self.tri_kd.query(hit, k=min(8, len(self.v0)))
        f = np.atleast_1d(f)
        # the face hit: the nearby one whose plane contains the point
        n = np.cross(self.e1[f], self.e2[f])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        k = int(np.argmin(np.abs(np.einsum("ij,ij->i", hit - self.v0[f], n))))
        return hit, -n[k]


# --------------------------------------------------------------------------- building


def build_tree(mesh, entry_origin_mm=None, entry_axis=None, ground_truth: dict | None = None,
               settings: TreeSettings | None = None, caps: list | None = None) -> AirwayTree:
    """Extract the AirwayTree of a closed lumen surface ``mesh`` (mm).

    ``entry_origin_mm`` (3,) picks the root (the skeleton end nearest it); without it the root is
    the end of the widest terminal branch. ``caps``: the mesh's ``flat_caps`` if already known. ``ground_truth`` (the sidecar's ``ground_truth``) names
    the branches. Raises MeshError if no tree can be found.
    """
    from skimage.morphology import skeletonize

    s = settings or TreeSettings()
    h = float(s.pitch_mm)
    warns: list[str] = []
    from planner.world.phantom import flat_caps

    # Caps under 1 mm equivalent radius may be flat spots of the wall; the thin branches real
    # ones would end are long for their width, so thinning keeps them without an anchor.
    caps = flat_caps(mesh) if caps is None else caps
    caps = [c for c in caps if c["radius_mm"] >= 1.0]
    rcap = max([c["radius_mm"] for c in caps], default=0.0)
    ext = np.asarray(mesh.extents, float) + 2 * (rcap + 3 * h) + 3 * h
    if float(np.prod(ext / h)) > s.target_voxels:
        h = float(np.cbrt(np.prod(ext) / s.target_voxels))
        s = dataclasses.replace(s, pitch_mm=round(h, 4))
        h = float(s.pitch_mm)
    inside, lo = voxelize_interior(mesh, h, s.max_voxels, margin_mm=rcap + 3 * h)
    if inside.sum() < 27:
        raise MeshError(f"the lumen holds fewer than 27 voxels of {h} mm: no airway to follow")
    # Thinning erodes short, stubby branches (a segmental bronchus is about as long as it is wide)
    # to nothing. Anchor every cut end: a one-voxel tail sticking out of each flat cap becomes a
    # skeleton end that thinning must keep and connect through the stub; the tails (outside the
    # lumen) are removed again afterwards.
    mask = inside.copy()
    for c in caps:
        for t in np.arange(0.0, c["radius_mm"] + 2 * h, 0.5 * h):
            q = np.round((c["centre_mm"] + t * c["normal"] - lo) / h).astype(int)
            if np.all(q >= 0) and np.all(q < mask.shape):
                mask[tuple(q)] = True
    skel = skeletonize(mask) & inside
    g = _skeleton_graph(skel)
    if g.number_of_nodes() < 2:
        raise MeshError("the lumen has no centreline (its skeleton is a point); is it an airway?")
    S, node_vox = _segments(g)
    node_pos = {k: lo + h * np.mean(np.asarray(v, float), axis=0) for k, v in node_vox.items()}
    wall = _Wall(mesh)
    # One skeleton end per cap is the branch's end (the one nearest the cap centre); other ends
    # near the cap are forks of the thinning and face the usual spur test.
    anchored = {}
    for c in caps:
        near = [(float(np.linalg.norm(node_pos[n] - c["centre_mm"])), n) for n in S.nodes if S.degree(n) == 1]
        near = [x for x in near if x[0] < c["radius_mm"] + 2 * h]
        if near:
            anchored[min(near)[1]] = c
    leaves = [n for n in S.nodes if S.degree(n) == 1]
    if not leaves:
        raise MeshError("the airway skeleton has no ends (only loops); the segmentation may be a closed blob")
    if entry_origin_mm is not None:
        eo = np.asarray(entry_origin_mm, float)
        root = min(leaves, key=lambda n: np.linalg.norm(node_pos[n] - eo))
    else:
        # the trachea: the leaf whose segment is widest (mean wall distance along it)
        def width(n):
            (_, _, data), = list(S.edges(n, data=True))[:1]
            pts = lo + h * np.asarray(data["path"], float)
            return float(np.median(wall(pts)))

        root = max(leaves, key=width)
    edges = _prune_and_tree(S, node_vox, node_pos, lambda p: wall(p), root, s.spur_mm, h, warns,
                            keep=anchored)
    if not edges:
        raise MeshError("the airway skeleton has a single end; the mesh is not a tube-like airway")

    # Build branches parent-first (BFS from the root).
    kids = {}
    for c, (p, _path) in edges.items():
        kids.setdefault(p, []).append(c)
    raw = []  # (key, parent_key or None, points (M,3))
    order = [c for c in kids.get(root, [])]
    raw_by_key = {}
    while order:
        c = order.pop(0)
        p, path = edges[c]
        pts = lo + h * np.asarray(path, float)
        pts[0] = node_pos[p]
        pts[-1] = node_pos[c]
        pts = _resample(_smooth(pts, s.smooth_window), h)
        raw_by_key[c] = (p, pts)
        raw.append(c)
        order.extend(kids.get(c, []))
    # The root's own edge is the trachea: the root leaf is its start.
    trachea_keys = kids.get(root, [])
    if len(trachea_keys) != 1:
        warns.append("the entry end of the skeleton branches immediately; the first branch is taken as the trachea")

    branches = _make_branches(raw, raw_by_key, kids, root, wall, entry_origin_mm, entry_axis, h, anchored)
    _refine_junctions(branches, wall, h)
    branches, warns2 = _name(branches, ground_truth)
    warns += warns2
    targets = {}
    for b in branches:
        if b["generation"] > 3:
            continue
        i = max(b["core"][1] - 1, 0)
        d = _unit(b["points_mm"][-1] - b["points_mm"][i]) if len(b["points_mm"]) - 1 > i else b["direction"]
        hit = wall.ray(b["points_mm"][i], d) if np.linalg.norm(d) > 0 else None
        if hit is not None:
            targets[b["name"]] = {"point_mm": hit[0], "normal": hit[1]}
    # Parent-first order, then right before left and by name: stable listings for the same tree.
    branches.sort(key=lambda b: (b["generation"], 0 if b["name"].startswith("R") else 1, b["name"]))
    final = [Branch(**{k: v for k, v in b.items() if k not in ("key", "axis_core")}) for b in branches]
    eo = final[0].points_mm[0]
    return AirwayTree(branches=final, entry_origin_mm=np.asarray(eo), settings=s, warnings=warns,
                      target_points=targets)


def _core(pts, rad_start, rad_end, extra=0.5):
    """[i0, i1) of points farther than the junction radius (+extra) from both ends."""
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    i0 = int(np.searchsorted(s, rad_start + extra if rad_start > 0 else 0.0))
    i1 = int(np.searchsorted(s, s[-1] - (rad_end + extra if rad_end > 0 else 0.0), side="right"))
    if i1 - i0 < 2:
        m = len(pts)
        i0, i1 = m // 3, max(m // 3 + 1, (2 * m) // 3)
    return i0, max(i1, i0 + 1)


def _make_branches(raw, raw_by_key, kids, root, wall, entry_origin, entry_axis, h, cap_of=None):
    cap_of = cap_of or {}
    junction_r = {}
    for c in raw:
        p, pts = raw_by_key[c]
        junction_r.setdefault(p, float(wall(pts[:1])[0]))
        if kids.get(c):
            junction_r[c] = float(wall(pts[-1:])[0])
    out = []
    by_key = {}
    for c in raw:
        p, pts = raw_by_key[c]
        is_root = p == root
        is_leaf = not kids.get(c)
        if is_root:
            # Reach back to the entry along the trachea: the skeleton stops ~1 radius short of the cap.
            if entry_origin is not None:
                # Near the cap the skeleton wanders (the cap is a plane, not a tube): drop the first
                # tracheal radius of it and run straight from the cap centre instead.
                eo = np.asarray(entry_origin, float)
                r_in = float(wall(pts[len(pts) // 2:len(pts) // 2 + 1])[0])
                far = np.nonzero(np.linalg.norm(pts - eo, axis=1) > r_in)[0]
                pts = pts[far[0]:] if len(far) else pts[-1:]
                pts = np.vstack([_resample(np.vstack([eo, pts[0]]), h)[:-1], pts])
        if is_leaf and c in cap_of:
            # A cut end: as at the entry, the skeleton wanders near the cap; end straight at its centre.
            cc = np.asarray(cap_of[c]["centre_mm"], float)
            near = np.nonzero(np.linalg.norm(pts - cc, axis=1) <= 0.75 * cap_of[c]["radius_mm"])[0]
            if len(near) and near[0] > 1:
                pts = pts[:near[0]]
            pts = np.vstack([pts, _resample(np.vstack([pts[-1], cc]), h)[1:]])
        elif is_leaf:
            # Reach forward to the wall the branch ends at (a blind end).
            k = min(len(pts) - 1, max(2, int(round(3.0 / h))))
            d = _unit(pts[-1] - pts[-1 - k])
            hit = wall.ray(pts[-1], d)
            if hit is not None and np.linalg.norm(hit[0] - pts[-1]) > h:
                ext = _resample(np.vstack([pts[-1], hit[0]]), h)[1:]
                pts = np.vstack([pts, ext[:-1] if len(ext) > 1 else ext])
        pts, rad = wall.cross_sections(pts)
        if not is_root:
            pts[0] = by_key[p]["points_mm"][-1]  # children start exactly where their parent ends
        r0 = 0.0 if is_root else junction_r.get(p, 0.0)
        r1 = 0.0 if is_leaf else junction_r.get(c, 0.0)
        # For the axis, stay out of the whole bifurcation zone: about one parent radius past the
        # junction (the skeleton's junction can sit deep in it, where the nearest wall is the
        # carina ridge, close by).
        axis_core = _core(pts, 0.0 if is_root else max(r0, by_key[p]["mean_radius_mm"]),
                          0.0 if is_leaf else max(r1, float(np.median(rad))))
        i0, i1 = _core(pts, r0, r1)
        if is_root:
            # the stretch next to the entry cap is measured to the cap itself: skip one radius there
            i0 = max(i0, int(np.searchsorted(np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]),
                                             float(np.median(rad)))))
        if is_leaf:
            # the last half millimetre runs into the cap's rim; and a short terminal stub is a tube
            # only in its distal half (the proximal half is still the bifurcation)
            s_ = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            i1 = min(i1, int(np.searchsorted(s_, s_[-1] - 0.5, side="right")))
            if not is_root:
                i0 = max(i0, min(int(np.searchsorted(s_, 0.5 * s_[-1])), i1 - 2))
        if i1 - i0 < 2:
            m = len(pts)
            i0, i1 = m // 3, max(m // 3 + 2, (2 * m) // 3)
            i1 = min(i1, m)
        core_pts = pts[i0:i1]
        if len(core_pts) >= 2:
            _, _, vt = np.linalg.svd(core_pts - core_pts.mean(0))
            d = vt[0]
        else:
            d = pts[-1] - pts[0]
        d = _unit(d)
        if d @ (pts[-1] - pts[0]) < 0:
            d = -d
        if is_root and entry_axis is not None and len(core_pts) < 2:
            d = _unit(entry_axis)
        rc = rad[i0:i1]
        b = {
            "key": c, "name": None, "parent": None if is_root else by_key[p]["key"],
            "generation": 0 if is_root else by_key[p]["generation"] + 1,
            "points_mm": pts, "radius_mm": rad,
            "length_mm": float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()),
            "min_radius_mm": float(rc.min()), "mean_radius_mm": float(rc.mean()),
            "direction": d,
            "branching_angle_rad": None if is_root else float(np.arccos(np.clip(d @ by_key[p]["direction"], -1, 1))),
            "children": tuple(kids.get(c, [])), "core": (int(i0), int(i1)),
            "axis_core": (int(axis_core[0]), int(axis_core[1])),
        }
        by_key[c] = b
        out.append(b)
    return out


def _refine_junctions(branches: list, wall: _Wall, h: float, fit_mm: float = 6.0) -> None:
    """Move each junction to where the branches' tube axes meet.

    Inside a bifurcation the lumen is no tube and thinning puts the junction, and the first
    millimetres of each daughter, wherever the blob's medial axis runs (several mm off at a wide
    carina). Each daughter's core axis (its first ``fit_mm``), extended backwards, passes close to
    the parent's core axis extended forwards: the midpoint of their closest approach, averaged over
    the daughters, is the junction. The parent then ends and the daughters start there, straight
    from/to their cores. The radius statistics were taken before and stay; ``core`` is re-indexed.
    In place on the branch dicts."""
    by = {b["key"]: b for b in branches}
    kids: dict = {}
    for b in branches:
        if b["parent"] is not None:
            kids.setdefault(b["parent"], []).append(b["key"])
    n_fit = max(2, int(round(fit_mm / h)))
    for pk, cks in kids.items():
        p = by[pk]
        P, (i0, i1) = p["points_mm"], p["axis_core"]
        seg = P[max(i0, i1 - n_fit):i1]
        if len(seg) < 2:
            continue
        pd, pa = _unit(seg[-1] - seg[0]), seg[-1]
        js = []
        for ck in cks:
            c = by[ck]
            C, (j0, j1) = c["points_mm"], c["axis_core"]
            segc = C[j0:min(j1, j0 + n_fit)]
            if len(segc) < 2:
                continue
            cd, ca = _unit(segc[-1] - segc[0]), segc[0]
            b_ = float(pd @ cd)
            den = 1.0 - b_ * b_
            if den < 1e-3:
                continue  # parallel axes: no meeting point
            w0 = pa - ca
            d_, e_ = float(pd @ w0), float(cd @ w0)
            s_ = (b_ * e_ - d_) / den
            t_ = (e_ - b_ * d_) / den
            if t_ > 0.0 or s_ < -2.0 * h:
                continue  # the axes meet beyond the daughter's core start or behind the parent's core
            js.append(0.5 * (pa + s_ * pd + ca + t_ * cd))
        if not js:
            continue
        J = np.mean(js, axis=0)
        r_j = float(wall(P[-1:])[0])
        if np.linalg.norm(J - P[-1]) > 1.5 * max(r_j, h):
            continue  # the fit went astray: keep the skeleton's junction
        tail = _resample(np.vstack([P[i1 - 1], J]), h)[1:]
        newP = np.vstack([P[:i1], tail])
        p["radius_mm"] = np.concatenate([p["radius_mm"][:i1], wall.cross_sections(np.vstack([P[i1 - 1], tail]))[1][1:]])
        p["points_mm"] = newP
        p["length_mm"] = float(np.linalg.norm(np.diff(newP, axis=0), axis=1).sum())
        m = len(newP)
        p["core"] = (min(p["core"][0], m - 2), min(p["core"][1], m))
        for ck in cks:
            c = by[ck]
            C, j0 = c["points_mm"], max(c["axis_core"][0], 1)
            head = _resample(np.vstack([J, C[j0]]), h)[:-1]
            newC = np.vstack([head, C[j0:]])
            r_head = wall.cross_sections(np.vstack([head, C[j0]]))[1][:-1]
            c["radius_mm"] = np.concatenate([r_head, c["radius_mm"][j0:]])
            c["points_mm"] = newC
            shift = len(head) - j0
            # statistics core: same points where they survive, never before the new straight head
            k0, k1 = c["core"]
            k0, k1 = max(k0 + shift, len(head)), k1 + shift
            if k1 - k0 < 2:
                k0, k1 = len(head), min(len(newC), len(head) + max(2, k1 - k0))
            c["core"] = (k0, k1)
            c["axis_core"] = (c["axis_core"][0] + shift, c["axis_core"][1] + shift)
            c["length_mm"] = float(np.linalg.norm(np.diff(newC, axis=0), axis=1).sum())


def _polyline_dist(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance (N,) from points p (N, 3) to the polyline poly (M, 3)."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    L2 = np.maximum((ab * ab).sum(1), 1e-18)
    t = np.clip(np.einsum("nmk,mk->nm", p[:, None, :] - a[None], ab) / L2, 0, 1)
    q = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - q, axis=2).min(1)


def match_ground_truth(branches: list, ground_truth: dict) -> dict:
    """Assign found branches to ground-truth branches by the mean distance of each found core to each
    true centreline (Hungarian assignment). Returns {found key/name: (gt name, mean distance mm)}."""
    from scipy.optimize import linear_sum_assignment

    gts = ground_truth.get("branches", [])
    if not gts or not branches:
        return {}
    cost = np.zeros((len(branches), len(gts)))
    for i, b in enumerate(branches):
        core = b["points_mm"][b["core"][0]:b["core"][1]]
        for j, gt in enumerate(gts):
            cost[i, j] = _polyline_dist(core, np.asarray(gt["points_mm"], float)).mean()
    rows, cols = linear_sum_assignment(cost)
    out = {}
    for i, j in zip(rows, cols):
        r = float(np.mean(gts[j]["radius_mm"]))
        if cost[i, j] <= max(2.0, 0.6 * r):
            out[branches[i]["key"]] = (gts[j]["name"], float(cost[i, j]))
    return out


def _name(branches: list, ground_truth: dict | None):
    warns = []
    key2name = {}
    matched = match_ground_truth(branches, ground_truth) if ground_truth else {}
    by_key = {b["key"]: b for b in branches}
    used = set()
    for b in branches:  # parent-first
        if b["key"] in matched and matched[b["key"]][0] not in used:
            name = matched[b["key"]][0]
        elif b["parent"] is None:
            name = "Trachea"
        else:
            pname = key2name[b["parent"]]
            base = "B" if pname == "Trachea" else pname + "."
            sibs = sorted((x for x in branches if x["parent"] == b["parent"]),
                          key=lambda x: (-round(x["mean_radius_mm"], 1), tuple(np.round(x["direction"], 3))))
            idx = [x["key"] for x in sibs].index(b["key"]) + 1
            name = f"{base}{idx}"
            while name in used:
                name += "'"
            if ground_truth:
                warns.append(f"branch {name} has no counterpart in the sidecar ground truth")
        key2name[b["key"]] = name
        used.add(name)
    for b in branches:
        b["name"] = key2name[b["key"]]
        b["parent"] = None if b["parent"] is None else key2name[b["parent"]]
        b["children"] = tuple(key2name[c] for c in b["children"])
    _ = by_key
    return branches, warns


def compare_with_ground_truth(tree: AirwayTree, ground_truth: dict, max_generation: int = 3) -> dict:
    """Score a tree against a generator's ground truth (the sidecar's ``ground_truth``).

    For every true branch of generation <= ``max_generation``: is there a found branch of that name;
    the distance of each of its found centreline points to the true centreline tree (the union of
    all true branch centrelines), leaving out the bifurcation zones (within the parent's mean radius
    of a true junction, where no centreline is unique and the found junction may sit a few mm
    from the true one); the
    relative error of the mean radius (found core vs true). Returns {'missing': [names],
    'centreline_rms_mm', 'centreline_max_mm', 'radius_rel_err': {name: e}, 'max_radius_rel_err',
    'per_branch': {name: {'rms_mm', 'radius_rel_err'}}}.
    """
    gts = {b["name"]: b for b in ground_truth.get("branches", [])}
    found = {b.name: b for b in tree.branches}
    junctions = []  # (point, radius) of every true junction
    for g in gts.values():
        if g.get("children"):
            junctions.append((np.asarray(g["points_mm"][-1], float), float(np.mean(g["radius_mm"]))))
    all_gt = [np.asarray(g["points_mm"], float) for g in gts.values()]
    missing, per, all_d = [], {}, []
    for name, g in gts.items():
        if g["generation"] > max_generation:
            continue
        if name not in found:
            missing.append(name)
            continue
        b = found[name]
        pts = b.points_mm
        keep = np.ones(len(pts), bool)
        for jp, jr in junctions:
            keep &= np.linalg.norm(pts - jp, axis=1) > jr
        d = (np.min([_polyline_dist(pts[keep], poly) for poly in all_gt], axis=0) if keep.any()
             else np.zeros(0))
        all_d.append(d)
        r_true = float(np.mean(g["radius_mm"]))
        e = b.mean_radius_mm / r_true - 1.0
        per[name] = {"rms_mm": float(np.sqrt(np.mean(d ** 2))) if len(d) else None, "radius_rel_err": float(e),
                     "points": int(len(d))}
    d = np.concatenate(all_d) if all_d else np.zeros(0)
    errs = {k: v["radius_rel_err"] for k, v in per.items()}
    return {
        "missing": missing,
        "centreline_rms_mm": float(np.sqrt(np.mean(d ** 2))) if len(d) else None,
        "centreline_max_mm": float(d.max()) if len(d) else None,
        "radius_rel_err": errs,
        "max_radius_rel_err": max((abs(e) for e in errs.values()), default=None),
        "per_branch": per,
    }


# --------------------------------------------------------------------------- phantom glue


def airway_tree(phantom, settings: TreeSettings | None = None, use_cache: bool = True) -> AirwayTree:
    """The tree of a loaded Phantom, from the disk cache when this mesh (by sha256) was seen."""
    s = settings or TreeSettings()
    gt = (phantom.sidecar or {}).get("ground_truth")
    cp = cache_path("tree", sha256_json({
        "mesh": phantom.sha256, "v": AIRWAY_VERSION, "settings": repr(s),
        "entry": np.round(phantom.entry.origin_mm, 6).tolist(), "gt": gt, "units": phantom.units}), ".json")
    cached = load_json(cp) if use_cache else None
    if cached is not None:
        try:
            return AirwayTree.from_json(cached, s)
        except (ValueError, KeyError, TypeError):
            pass  # an entry of another layout is rebuilt below
    tree = build_tree(phantom.mesh, phantom.entry.origin_mm, phantom.entry.axis, gt, s,
                      caps=getattr(phantom, "caps", None))
    if use_cache:
        store_json(cp, tree.to_json())
    return tree


def entry_from_tree(mesh):
    """Entry for a mesh with no flat cap: the end of the widest terminal branch, axis into it."""
    from planner.world.phantom import Entry

    tree = build_tree(mesh)
    t = tree.branches[0]
    return Entry(origin_mm=t.points_mm[0], axis=_unit(t.points_mm[min(len(t.points_mm) - 1, 10)] - t.points_mm[0]),
                 radius_mm=float(t.mean_radius_mm), source="tree")
