"""A smooth signed-distance model of the lumen for the optimiser: a cubic B-spline CasADi can
differentiate, built from exact distances on a narrow-band grid and cached on disk.

Signed distance ``sdf(p)`` (mm) is positive inside the lumen; a body point of radius r is clear by
``sdf(p) - r``. FCL (planner.world.clearance.collision) stays the authority; this model is what the NLP solver sees.

Build (``build_sdf``):

1. A regular grid (``spacing_mm``) over the box around the route (a polyline of centreline points
   with lumen radii, from the caller) or over a given box.
2. The *band*: nodes within ``radius + band_mm`` of the route (distance transform of the rasterised
   route). Only band nodes get exact signed distances: the nearest wall triangle is found among
   the triangles of the k nearest centroids and of the entry rim (the Wall's KD-trees), refined by a
   descent over edge neighbours (see ``exact_signed_distance``). The sign comes from the wall's
   angle-weighted pseudo-normals, as in planner.world.clearance.collision.
   With a known entry frame (``CollisionModel.from_phantom``), nodes behind the entry plane take
   the value of their mirror image in front of it: the field stays smooth across the opening.
3. Nodes outside the band are filled pessimistically: ``min(-band_mm, radius - distance to
   route)``, i.e. "outside the lumen", even where another branch would be inside.
4. Control points = ``scipy.ndimage.spline_filter`` of the values (so the spline interpolates the
   nodes), handed to ``casadi.bspline`` (builds in well under a second; ``casadi.interpolant``
   with 'bspline' would fit the same spline by a large linear solve and takes minutes).

Outside the spline's domain (one node inside the grid's faces) the query point is clamped onto
the domain and the distance to it subtracted: continuous, defined everywhere, and pessimistic
because the domain's faces lie outside the band.

Cache: an ``sdf`` entry of :mod:`planner.core.cache`, keyed by the mesh, the settings, the entry
frame and the route, holds the control points and grid; loading it skips steps 1-4.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.ndimage as ndi

from planner.core.cache import cache_path, load_npz, store_npz
from planner.core.errors import ConfigError
from planner.core.hashing import settings_fields, sha256_arrays, sha256_json
from planner.world.clearance.collision import CollisionModel
from planner.world.clearance.sdf_spline import Tricubic
from planner.world.geometry.closest import closest_point_on_triangles

FORMAT = "espin.sdf/1"


@dataclass(frozen=True)
class SDFSettings:
    """Grid parameters of the smooth SDF (part of the cache key)."""

    spacing_mm: float = 1.0
    """Grid node spacing, mm. 1 mm keeps the spline within 0.05 mm of the exact distance up to
    2 mm short of the axis of a 6 mm-radius tube (tested) and builds in a few seconds; 0.75 mm
    halves the error for ~2.5x the build time (docs/collision.md)."""
    band_mm: float = 3.0
    """How far beyond the route radius (outwards) exact distances are computed, mm."""
    margin_nodes: int = 3
    """Extra nodes between the band's box and the grid faces (keeps the spline domain outside the band)."""

    def __post_init__(self):
        if not (0.05 <= self.spacing_mm <= 5.0):
            raise ConfigError(f"SDF spacing_mm = {self.spacing_mm} is outside [0.05, 5] mm")
        if not (0.5 <= self.band_mm <= 50.0):
            raise ConfigError(f"SDF band_mm = {self.band_mm} is outside [0.5, 50] mm")
        if not (2 <= self.margin_nodes <= 20):
            raise ConfigError(f"SDF margin_nodes = {self.margin_nodes} is outside [2, 20]")


class SmoothSDF:
    """The spline model. ``sdf_fn``: casadi.Function points (3, 1) -> sdf (1, 1) mm; call it with
    (3, N) numbers or MX symbols to get (1, N) (CasADi maps over columns). :meth:`evaluate` gives
    the same function's value, gradient and Hessian for many points at once in numpy (what the
    optimisers use, :mod:`planner.problems.taylor_nlp`). ``__call__`` and :meth:`gradient` are
    numpy wrappers taking points (N, 3)."""

    def __init__(self, coeffs: np.ndarray, origin_mm: np.ndarray, spacing_mm: float, band: np.ndarray,
                 meta: dict, from_cache: bool = False):
        self.coeffs = np.asarray(coeffs, float)
        self.origin_mm = np.asarray(origin_mm, float)
        self.spacing_mm = float(spacing_mm)
        self.shape = tuple(self.coeffs.shape)
        self.band = band
        """(nx, ny, nz) bool: nodes whose values are exact distances."""
        self.meta = meta
        self.from_cache = from_cache
        h = self.spacing_mm
        n = np.array(self.shape)
        # Valid B-spline domain: nodes 1 .. n-2 (full partition of unity).
        self.lo_mm = self.origin_mm + h
        self.hi_mm = self.origin_mm + h * (n - 2)
        self._sdf_fn = None  # built on first use (40-90 ms: the coefficients become a DM)
        self._tricubic = Tricubic(self.coeffs, self.origin_mm, h)

    @property
    def sdf_fn(self) -> ca.Function:
        """casadi.Function points (3, 1) -> sdf (1, 1) mm, the ``casadi.bspline`` of the coefficients
        (MX only; the optimisers use :meth:`evaluate`, the same numbers in numpy)."""
        if self._sdf_fn is None:
            h, n = self.spacing_mm, np.array(self.shape)
            knots = [list(self.origin_mm[d] + h * (np.arange(n[d] + 4) - 2.0)) for d in range(3)]
            p = ca.MX.sym("p", 3)
            pc = ca.fmin(ca.fmax(p, ca.DM(self.lo_mm)), ca.DM(self.hi_mm))
            spline = ca.bspline(pc, ca.DM(self.coeffs.ravel(order="F")), knots, [3, 3, 3], 1, {})
            # Outside the domain: subtract the (smoothed) distance to it.
            out = ca.sqrt(ca.sumsqr(p - pc) + 1e-6) - 1e-3
            self._sdf_fn = ca.Function("sdf", [p], [spline - out], ["points_mm"], ["sdf_mm"])
        return self._sdf_fn

    def evaluate(self, points_mm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(sdf (N,) mm, gradient (N, 3), Hessian (N, 3, 3) 1/mm) of points (N, 3): the values and
        derivatives of ``sdf_fn`` (to rounding), all points in one numpy pass
        (:mod:`planner.world.clearance.sdf_spline`); what the optimisers use."""
        P = np.atleast_2d(np.asarray(points_mm, float))
        pc = np.clip(P, self.lo_mm, self.hi_mm)
        v, g, H = self._tricubic.evaluate(pc)
        r = P - pc
        if not np.any(r):
            return v, g, H
        # Outside the domain: the spline of the clamped point (flat along the clamped axes) minus
        # the smoothed distance to the domain, o = sqrt(|r|^2 + 1e-6) - 1e-3.
        free = (r == 0).astype(float)  # 1 along the axes the clamp leaves alone
        g = g * free
        H = H * free[:, :, None] * free[:, None, :]
        o = np.sqrt(np.einsum("ij,ij->i", r, r) + 1e-6)
        clamped = 1.0 - free
        u = r / o[:, None]
        H_o = (clamped[:, :, None] * np.eye(3)[None] * clamped[:, None, :] - u[:, :, None] * u[:, None, :]) / o[:, None, None]
        return v - (o - 1e-3), g - u, H - H_o

    def __call__(self, points_mm) -> np.ndarray:
        """Signed distance (N,) mm of points (N, 3) or (3,)."""
        return self.evaluate(points_mm)[0]

    def gradient(self, points_mm) -> tuple[np.ndarray, np.ndarray]:
        """(sdf (N,), gradient (N, 3)) of points (N, 3)."""
        v, g, _ = self.evaluate(points_mm)
        return v, g

    def in_band(self, points_mm, inset_nodes: int = 2) -> np.ndarray:
        """(N,) bool: points whose spline support lies in the exact band (``inset_nodes`` nodes in)."""
        P = np.atleast_2d(np.asarray(points_mm, float))
        idx = np.round((P - self.origin_mm) / self.spacing_mm).astype(int)
        inside = np.all((idx >= 0) & (idx < np.array(self.shape)), axis=1)
        core = ndi.binary_erosion(self.band, iterations=inset_nodes) if inset_nodes else self.band
        ok = np.zeros(len(P), bool)
        ok[inside] = core[tuple(idx[inside].T)]
        return ok


def mesh_hash(mesh) -> str:
    """sha256 of a mesh's vertices and faces (use the phantom file's sha256 when there is one)."""
    return sha256_arrays(np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64))


def build_sdf(model: CollisionModel, mesh_sha256: str | None = None, route_mm=None, route_radius_mm=None,
              bbox_mm=None, settings: SDFSettings = SDFSettings(), use_cache: bool = True) -> SmoothSDF:
    """The smooth SDF of ``model``'s wall around a route or in a box (from the cache when it can).

    - ``route_mm`` (P, 3) centreline points (phantom frame) with ``route_radius_mm`` (P,) or a
      number: the lumen radius there (give it generously; the band reaches ``band_mm`` beyond it).
    - or ``bbox_mm`` (2, 3) [lo, hi]: every node in the box is in the band (exact).
    - ``mesh_sha256`` names the mesh in the cache key (default: hash of its vertices and faces).
    """
    if (route_mm is None) == (bbox_mm is None):
        raise ConfigError("build_sdf needs exactly one of route_mm (with route_radius_mm) or bbox_mm")
    route = radius = box = None
    if route_mm is not None:
        route = np.asarray(route_mm, float).reshape(-1, 3)
        if len(route) < 1 or not np.all(np.isfinite(route)):
            raise ConfigError("route_mm must be finite (P, 3) centreline points")
        if route_radius_mm is None:
            raise ConfigError("route_radius_mm is required with route_mm (the lumen radius along the route)")
        radius = np.broadcast_to(np.asarray(route_radius_mm, float), (len(route),)).copy()
        if np.any(radius <= 0) or not np.all(np.isfinite(radius)):
            raise ConfigError("route_radius_mm must be positive and finite")
    else:
        box = np.asarray(bbox_mm, float)
        if box.shape != (2, 3) or np.any(box[1] <= box[0]):
            raise ConfigError(f"bbox_mm must be [[lo x, y, z], [hi x, y, z]] with hi > lo, got {box.tolist()}")
    sha = mesh_sha256 or mesh_hash(model.wall.surface)
    E = getattr(model, "entry2phantom", None)
    entry = None if E is None else np.round(np.asarray(E, float), 9).tolist()
    path = cache_path("sdf", sha256_json({"format": FORMAT, "mesh": sha, "settings": settings_fields(settings),
                                          "entry2phantom": entry,
                                          "route": sha256_arrays(route, radius, box, decimals=6)}), ".npz")
    z = load_npz(path) if use_cache else None
    if z is not None:
        try:
            if str(z["format"]) == FORMAT and str(z["mesh_sha256"]) == sha:
                return SmoothSDF(z["coeffs"], z["origin_mm"], float(z["spacing_mm"]), z["band"],
                                 json.loads(str(z["meta"])), True)
        except (KeyError, ValueError):
            pass  # an entry of another layout is rebuilt and overwritten below
    values, origin, band, meta = _grid_values(model, route, radius, box, settings)
    coeffs = ndi.spline_filter(values, order=3, mode="mirror", output=np.float64)
    meta = {**meta, "mesh_sha256": sha, "settings": settings_fields(settings), "cache_path": str(path)}
    if use_cache:
        store_npz(path, format=FORMAT, mesh_sha256=sha, coeffs=coeffs, origin_mm=origin,
                  spacing_mm=settings.spacing_mm, band=band, meta=json.dumps(meta))
    return SmoothSDF(coeffs, origin, settings.spacing_mm, band, meta, False)


def _grid_values(model, route, radius, box, s: SDFSettings):
    h = s.spacing_mm
    pad = h * (s.margin_nodes + 2)
    if route is not None:
        reach = radius + s.band_mm
        lo = (route - reach[:, None]).min(axis=0) - pad
        hi = (route + reach[:, None]).max(axis=0) + pad
    else:
        lo, hi = box[0] - pad, box[1] + pad
    n = np.ceil((hi - lo) / h).astype(int) + 1
    if np.prod(n.astype(float)) > 3e7:
        raise ConfigError(f"SDF grid of {n.tolist()} nodes is too large; use a coarser spacing_mm or a shorter route")
    origin = lo
    if route is not None:
        # Rasterise the route densely, then a distance transform gives every node's distance to
        # the route and the route radius there.
        seg = np.linalg.norm(np.diff(route, axis=0), axis=1) if len(route) > 1 else np.zeros(0)
        pts, rad = [route[:1]], [radius[:1]]
        for i, L in enumerate(seg):
            m = max(int(np.ceil(L / (0.5 * h))), 1)
            t = np.linspace(0, 1, m + 1)[1:, None]
            pts.append(route[i] + t * (route[i + 1] - route[i]))
            rad.append(radius[i] + t[:, 0] * (radius[i + 1] - radius[i]))
        pts, rad = np.vstack(pts), np.concatenate(rad)
        ijk = np.clip(np.round((pts - origin) / h).astype(int), 0, n - 1)
        seed = np.ones(tuple(n), bool)
        seed[tuple(ijk.T)] = False
        rgrid = np.zeros(tuple(n))
        rgrid[tuple(ijk.T)] = rad  # where two samples share a voxel, either radius is fine at h/2
        dist, inds = ndi.distance_transform_edt(seed, sampling=h, return_indices=True)
        r_near = rgrid[tuple(inds)]
        band = dist <= r_near + s.band_mm + h
        fill = np.minimum(-s.band_mm, r_near - dist)
    else:
        band = np.zeros(tuple(n), bool)
        inner = np.round((box - origin) / h).astype(int)
        band[inner[0, 0] : inner[1, 0] + 1, inner[0, 1] : inner[1, 1] + 1, inner[0, 2] : inner[1, 2] + 1] = True
        fill = np.full(tuple(n), -s.band_mm)
    idx = np.argwhere(band)
    nodes = origin + h * idx
    E = getattr(model, "entry2phantom", None)
    if E is not None:
        # Behind the entry plane the wall has its opening and the signed distance jumps (inside
        # near the axis, outside beyond the rim); mirror those nodes into the lumen so the spline
        # continues the field smoothly across the plane. Body points never count behind it.
        axis, o = np.asarray(E)[:3, 2], np.asarray(E)[:3, 3]
        ze = (nodes - o) @ axis
        nodes = np.where((ze < 0)[:, None], nodes - 2 * ze[:, None] * axis, nodes)
    sd, bound = exact_signed_distance(model, nodes)
    values = fill
    values[tuple(idx.T)] = sd
    meta = {"nodes": int(np.prod(n)), "band_nodes": int(len(idx)),
            "distance_error_bound_mm": float(bound.max(initial=0.0)), "shape": n.tolist(), "origin_mm": origin.tolist()}
    return values, origin, band, meta


def _nearest_of(P: np.ndarray, cand: np.ndarray, tris: np.ndarray):
    """Nearest of candidate triangles ``cand`` (N, c) to points P (N, 3): (triangle (N,), distance (N,))."""
    n, c = cand.shape
    rep = np.repeat(P, c, axis=0)
    flat = cand.ravel()
    q, _ = closest_point_on_triangles(rep, tris[flat, 0], tris[flat, 1], tris[flat, 2])
    d = np.linalg.norm(q - rep, axis=1).reshape(n, c)
    j = np.argmin(d, axis=1)
    r = np.arange(n)
    return cand[r, j], d[r, j]


def exact_signed_distance(model: CollisionModel, points_mm: np.ndarray, k: int = 4):
    """Signed distance (N,) of points (N, 3) to ``model``'s wall, positive inside, and an upper
    bound (N,) on its error.

    Candidates are the triangles of the k nearest centroids; the exact point-triangle distance is
    taken over them. A triangle outside the candidates has its centroid at least ``d_k`` away, so
    it is at least ``d_k - rho`` away (rho: the largest centroid-vertex distance of the mesh), and
    the error is at most ``max(0, d - (d_k - rho))``. That bound is 0 near the wall, where the
    nearest triangle stands out; deep inside a round lumen many triangles are nearly equidistant
    and the bound is loose while the value is right to within their spread (tests compare with
    FCL, which visits every triangle).
    """
    P = np.asarray(points_mm, float).reshape(-1, 3)
    chunk = 50000  # bounds the temporaries of the vectorised triangle tests (~150 MB)
    if len(P) > chunk:
        parts = [exact_signed_distance(model, P[i : i + chunk], k) for i in range(0, len(P), chunk)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    wall = model.wall
    tris, rho, nbr, rim, rim_tree = (wall.triangles_mm, wall.triangle_reach_mm, wall.edge_neighbours,
                                     wall.rim_faces, wall.rim_tree)
    kk = min(k, len(tris))
    dk, ik = wall.centroid_tree.query(P, k=kk, workers=-1)  # exact (eps > 0 moved values by up to 1.2 mm)
    dk, ik = dk.reshape(len(P), kk), ik.reshape(len(P), kk)
    if rim_tree is not None:
        kr = min(2, len(rim))
        _, ir = rim_tree.query(P, k=kr, workers=-1)
        ik = np.concatenate([ik, rim[np.asarray(ir).reshape(len(P), kr)]], axis=1)
    best_t, best_d = _nearest_of(P, ik, tris)
    # Descend over edge neighbours until no neighbour is nearer: fixes seeds whose centroid was
    # near but whose triangle was not the nearest (large or skewed triangles, caps).
    act = np.arange(len(P))
    for _ in range(8):
        cand = np.concatenate([best_t[act, None], nbr[best_t[act]]], axis=1)
        t2, d2 = _nearest_of(P[act], cand, tris)
        moved = t2 != best_t[act]
        best_t[act], best_d[act] = t2, d2
        act = act[moved]
        if not len(act):
            break
    bound = np.maximum(0.0, best_d - (dk[:, -1] - rho))
    w, nrm = wall.closest(P, best_t)
    gap = P - w
    dist = np.linalg.norm(gap, axis=1)
    return np.where(np.einsum("ij,ij->i", gap, nrm) <= 0, dist, -dist), bound
