"""The smooth B-spline SDF (planner.world.clearance.sdf) against exact FCL distances; CasADi use; the cache."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import rng
from lumens import bent_lumen

from planner.core.errors import ConfigError
from planner.core.tolerances import tol
from planner.world.clearance.collision import CollisionModel
from planner.world.clearance.sdf import SDFSettings, build_sdf, exact_signed_distance


@pytest.fixture(scope="module")
def lumen():
    L = bent_lumen(radius_mm=6.0, sections=64)
    return L, CollisionModel(L.wall, L.mesh)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A private cache folder for this module (the one disk cache reads ESPIN_CACHE_DIR)."""
    folder = tmp_path_factory.mktemp("sdf-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("ESPIN_CACHE_DIR", str(folder))
        yield folder


@pytest.fixture(scope="module")
def sdf(lumen, cache):
    L, cm = lumen
    return build_sdf(cm, route_mm=L.centreline_mm, route_radius_mm=L.radius_mm)


def band_points(L, n, seed):
    """Points around the centreline, keeping away from the far cap, whose crease with the tube
    wall is a kink of the distance like the axis."""
    g = rng(seed)
    cl = L.centreline_mm
    p = cl[g.integers(3, len(cl) - 12, 2 * n)] + g.normal(size=(2 * n, 3)) * 3.5
    nearest = np.argmin(np.linalg.norm(p[:, None] - cl[None], axis=2), axis=1)
    return p[nearest < len(cl) - 12][:n]


def test_agrees_with_fcl_inside_the_band(lumen, sdf):
    """Within tol.sdf_vs_fcl_mm of exact FCL distances from 1.5 mm outside the wall to 2 mm short
    of the tube's axis (where the distance has its kink), past the entry opening."""
    L, cm = lumen
    P = band_points(L, 3000, 30)
    exact = cm.point_signed_distance(P)
    m = sdf.in_band(P) & (exact > -1.5) & (exact < L.radius_mm - 2.0) & (P[:, 2] > 2 * sdf.spacing_mm)
    assert m.sum() > 2000
    err = np.abs(sdf(P[m]) - exact[m])
    assert err.max() <= tol.sdf_vs_fcl_mm


def test_grid_distances_equal_fcl(lumen):
    L, cm = lumen
    P = band_points(L, 2000, 31)
    P = P[P[:, 2] > 1.0]
    sd, _ = exact_signed_distance(cm, P)
    assert np.allclose(sd, cm.point_signed_distance(P), atol=1e-9)


def test_gradient_is_the_wall_normal_near_the_wall(lumen, sdf):
    L, cm = lumen
    P = band_points(L, 500, 32)
    exact, x, w, n, _ = cm.segment_signed_distance(P, P)
    m = sdf.in_band(P) & (np.abs(exact) > 0.3) & (exact < 3.0) & (P[:, 2] > 3)
    v, g = sdf.gradient(P[m])
    # d sdf / dp points away from the nearest wall point (into the lumen): -outward normal inside.
    direction = (x[m] - w[m]) * np.sign(exact[m])[:, None]
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    cos = np.einsum("ij,ij->i", g, direction) / np.linalg.norm(g, axis=1)
    assert np.all(cos > 0.99)
    assert np.allclose(np.linalg.norm(g, axis=1), 1.0, atol=0.05)
    # The gradient is the derivative of the value (central differences).
    h = 1e-5
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (sdf(P[m] + e) - sdf(P[m] - e)) / (2 * h)
        assert np.allclose(fd, g[:, k], atol=1e-5)


def test_symbolic_use_in_casadi(sdf, lumen):
    L, _ = lumen
    pts = ca.MX.sym("pts", 3, 7)
    out = sdf.sdf_fn(pts)
    assert out.shape == (1, 7)
    J = ca.Function("J", [pts], [ca.jacobian(out, pts)])
    P = band_points(L, 7, 33)
    assert np.allclose(np.asarray(ca.Function("f", [pts], [out])(P.T)).ravel(), sdf(P))
    jac = np.asarray(J(P.T))
    assert jac.shape == (7, 21) and np.all(np.isfinite(jac))


def test_outside_the_grid_is_defined_and_pessimistic(sdf):
    far = np.array([[500.0, 0, 0], [0, -400.0, 50], [1e4, 1e4, -1e4]])
    v = sdf(far)
    assert np.all(np.isfinite(v)) and np.all(v < -100)
    # Moving further out never increases the value.
    d = np.array([1.0, 0.0, 0.0])
    edge = np.array([sdf.hi_mm[0], 0.0, 30.0])
    vals = sdf(edge + np.outer(np.linspace(0, 20, 11), d))
    assert np.all(np.diff(vals) < 0)


def test_cache_round_trip_and_key(lumen, sdf, cache):
    L, cm = lumen
    again = build_sdf(cm, route_mm=L.centreline_mm, route_radius_mm=L.radius_mm)
    assert again.from_cache and not sdf.from_cache
    assert np.array_equal(again.coeffs, sdf.coeffs)
    files = sorted(p.name for p in cache.iterdir() if p.name.startswith("sdf-"))
    assert len(files) == 1 and files[0].startswith("sdf-") and files[0].endswith(".npz")
    other = build_sdf(cm, route_mm=L.centreline_mm, route_radius_mm=L.radius_mm,
                      settings=SDFSettings(spacing_mm=1.5))
    assert not other.from_cache and len([p for p in cache.iterdir() if p.name.startswith("sdf-")]) == 2
    # A damaged cache entry is rebuilt, not trusted.
    path = cache / files[0]
    path.write_bytes(b"not an npz")
    rebuilt = build_sdf(cm, route_mm=L.centreline_mm, route_radius_mm=L.radius_mm)
    assert not rebuilt.from_cache and np.allclose(rebuilt.coeffs, sdf.coeffs)
    assert not [p for p in cache.iterdir() if p.name.endswith(".tmp")]


def test_bbox_mode(lumen, cache):
    L, cm = lumen
    box = np.array([[-7.0, -7.0, 20.0], [7.0, 7.0, 40.0]])
    s = build_sdf(cm, bbox_mm=box)
    P = rng(34).uniform(box[0] + 3, box[1] - 3, size=(300, 3))
    exact = cm.point_signed_distance(P)
    m = (exact > -1.5) & (exact < L.radius_mm - 2.0)
    assert np.abs(s(P[m]) - exact[m]).max() <= tol.sdf_vs_fcl_mm


@pytest.mark.parametrize("kw", [
    {},
    {"route_mm": np.zeros((2, 3)), "route_radius_mm": 1.0, "bbox_mm": np.zeros((2, 3))},
    {"route_mm": np.zeros((2, 3))},
    {"route_mm": np.zeros((2, 3)), "route_radius_mm": -1.0},
    {"bbox_mm": np.array([[0, 0, 0], [-1, 1, 1.0]])},
])
def test_bad_arguments(lumen, kw, cache):
    with pytest.raises(ConfigError):
        build_sdf(lumen[1], **kw)


@pytest.mark.parametrize("kw", [{"spacing_mm": 0.0}, {"band_mm": 0.1}, {"margin_nodes": 1}])
def test_bad_settings(kw):
    with pytest.raises(ConfigError):
        SDFSettings(**kw)


def test_numpy_evaluation_equals_the_casadi_bspline(sdf, lumen):
    """SmoothSDF.evaluate (the numpy tricubic the optimisers use) gives casadi.bspline's value,
    gradient and Hessian to rounding, inside the grid and beyond its faces (the clamp and the
    distance-to-domain term)."""
    L, _ = lumen
    P = np.vstack([band_points(L, 40, 35), sdf.hi_mm + [[3.0, -1.0, 2.0], [0.5, 0.5, 0.5]],
                   sdf.lo_mm - [[2.0, -1.5, -2.5], [10.0, 4.0, 1.0]]])  # no point on a face (a tie)
    p = ca.MX.sym("p", 3)
    v = sdf.sdf_fn(p)
    H, g = ca.hessian(v, p)
    ref = ca.Function("ref", [p], [v, g, H])
    got_v, got_g, got_H = sdf.evaluate(P)
    for i, x in enumerate(P):
        rv, rg, rH = (np.asarray(a) for a in ref(x))
        assert got_v[i] == pytest.approx(rv.item(), abs=1e-9)
        np.testing.assert_allclose(got_g[i], rg.ravel(), atol=1e-9)
        np.testing.assert_allclose(got_H[i], rH, atol=1e-8)


def test_tricubic_reproduces_a_cubic_polynomial_exactly():
    """Closed form: a cubic B-spline interpolating a polynomial of degree <= 3 per axis (control
    points by spline_filter on a large grid) is that polynomial away from the grid's ends, with its
    exact gradient and Hessian."""
    import scipy.ndimage as ndi

    from planner.world.clearance.sdf_spline import Tricubic

    h, n = 0.5, 40
    axes = [np.arange(n) * h + o for o in (-3.0, 1.0, 2.0)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    f = 0.3 * X**2 * Y - 0.1 * Z**3 + X * Z + 2.0
    spline = Tricubic(ndi.spline_filter(f, order=3, mode="mirror"), np.array([-3.0, 1.0, 2.0]), h)
    P = rng(36).uniform([3.0, 7.0, 8.0], [10.0, 14.0, 15.0], size=(50, 3))
    v, g, H = spline.evaluate(P)
    x, y, z = P.T
    # The mirror boundary is exact only for even functions, so the ends differ; 8+ nodes in, the
    # spline's influence of the ends is below 1e-4 of the values.
    np.testing.assert_allclose(v, 0.3 * x**2 * y - 0.1 * z**3 + x * z + 2.0, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(g, np.column_stack([0.6 * x * y + z, 0.3 * x**2, -0.3 * z**2 + x]), atol=2e-3)
    np.testing.assert_allclose(H[:, 0, 1], 0.6 * x, atol=5e-3)
    np.testing.assert_allclose(H[:, 2, 2], -0.6 * z, atol=5e-3)
    np.testing.assert_allclose(spline.value(P), v, atol=1e-12)
