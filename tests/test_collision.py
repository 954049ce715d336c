"""FCL signed clearance of capsules to lumen walls (planner.world.clearance.collision), against closed forms."""

from __future__ import annotations

import fcl
import numpy as np
import pytest
import trimesh
from conftest import rng
from lumens import bent_lumen, straight_lumen

from planner.core.errors import MeshError
from planner.model.body import RIGID_TUBE, Capsules, body_model_for
from planner.world.clearance.collision import CollisionModel
from planner.world.geometry.closest import closest_point_on_triangles, closest_segment_triangle


@pytest.fixture(scope="module")
def straight():
    L = straight_lumen(radius_mm=6.0, length_mm=160.0)
    return L, CollisionModel(L.wall, L.mesh)


@pytest.fixture(scope="module")
def bent():
    L = bent_lumen(radius_mm=6.0)
    return L, CollisionModel(L.wall, L.mesh)


def shifted_entry(L, dx_mm: float, dy_mm: float = 0.0) -> np.ndarray:
    E = L.entry2phantom.copy()
    E[:3, 3] += dx_mm * E[:3, 0] + dy_mm * E[:3, 1]
    return E


@pytest.mark.parametrize("offset_mm", [0.0, 1.0, 2.2, 3.4, 3.6, 4.5, 5.9, 6.5, 9.0])
def test_straight_cylinder_closed_form(straight, kin, offset_mm):
    """A straight robot parallel to the axis of a cylinder of radius R at lateral offset o:
    clearance = R - r - o while the axis is inside (negative when penetrating), -(o - R) - r once
    the axis is outside, for every body part including the rigid tube and the needle."""
    L, cm = straight
    bm = body_model_for(kin)
    caps = bm.capsules([40.0, 0.0, 0.0, 0.0], shifted_entry(L, offset_mm))
    cl = cm.clearance(caps)
    R = L.radius_mm
    sd_axis = R - offset_mm
    expect = sd_axis - caps.radius_mm
    # Faceting moves the wall inwards by at most the sagitta (and never outwards).
    assert np.all(cl.clearance_mm <= expect + 1e-9)
    assert np.all(cl.clearance_mm >= expect - L.facet_mm - 1e-9)
    assert np.all((cl.clearance_mm < 0) == (expect < -L.facet_mm) | (expect < 0))
    assert set(cl.parts) >= {"S0", "S11", "needle", RIGID_TUBE}
    # Witnesses: |body - wall| = |clearance|, the wall witness on the wall's cylinder.
    gap = np.linalg.norm(cl.body_mm - cl.wall_mm, axis=1)
    assert np.allclose(gap, np.abs(cl.clearance_mm), atol=1e-9)
    rho = np.linalg.norm(cl.wall_mm[:, :2], axis=1)
    assert np.all((rho <= R + 1e-9) & (rho >= R - L.facet_mm - 1e-9))


def test_rigid_tube_counts_only_in_front_of_the_entry(straight, kin):
    L, cm = straight
    bm = body_model_for(kin)
    caps = bm.capsules([-10.0, 0.0, 0.0, 0.0], shifted_entry(L, 1.0))
    cl = cm.clearance(caps)
    tube = caps.parts.index(RIGID_TUBE)
    assert cl.clearance_mm[tube] == np.inf and np.all(np.isnan(cl.body_mm[tube]))
    assert np.isfinite(cl.clearance_mm[~caps.active]).sum() == 0


def test_fcl_nearest_points_match_distance_in_both_argument_orders(straight):
    """The python-fcl pitfall: nearest_points come back in the BVH-first order whatever the order
    of the arguments. In both orders ||p1 - p2|| = d, and our own exact refinement agrees."""
    L, cm = straight
    g = rng(10)
    req = fcl.DistanceRequest(enable_nearest_points=True, enable_signed_distance=True)
    for _ in range(20):
        c = np.r_[g.uniform(-3, 3, 2), g.uniform(20, 140)]
        cap = fcl.CollisionObject(fcl.Capsule(0.0, 4.0), fcl.Transform(np.eye(3), c))
        ds = []
        for a, b in ((cap, cm._wall_obj), (cm._wall_obj, cap)):
            res = fcl.DistanceResult()
            d = fcl.distance(a, b, req, res)
            p1, p2 = res.nearest_points
            assert np.isclose(np.linalg.norm(p1 - p2), abs(d), atol=1e-6)
            ds.append(d)
        assert np.isclose(ds[0], ds[1], atol=1e-9)
        sd, x, w, _, _ = cm.segment_signed_distance(c[None] - [0, 0, 2], c[None] + [0, 0, 2])
        assert np.isclose(sd[0], ds[0], atol=1e-6)
        assert np.isclose(np.linalg.norm(x - w), abs(sd[0]), atol=1e-12)


def test_sign_matches_containment_of_the_closed_lumen(bent):
    """Positive inside: the pseudo-normal sign agrees with trimesh's ray-parity containment."""
    L, cm = bent
    g = rng(11)
    c = L.centreline_mm[g.integers(10, len(L.centreline_mm) - 15, 120)]
    p = c + g.normal(size=c.shape) * 5.0
    p = p[p[:, 2] > 1.0]  # the wall has no entry cap: behind z = 0 "inside" is not defined
    sd = cm.point_signed_distance(p)
    inside = L.mesh.contains(p)
    keep = np.abs(sd) > 1e-6
    assert np.array_equal(sd[keep] > 0, inside[keep])


def test_bent_tube_points_against_the_round_tube(bent):
    """Inside a torus-section tube, sd = R - dist(p, centreline) up to faceting and the 1 mm
    polyline of the centreline."""
    L, cm = bent
    g = rng(12)
    cl = L.centreline_mm
    # Away from the ends (the far cap is nearer than the tube wall there).
    p = cl[g.integers(10, len(cl) - 15, 300)] + g.normal(size=(300, 3)) * 2.5
    seg_a, seg_b = cl[:-1], cl[1:]
    ab = seg_b - seg_a
    t = np.clip(np.einsum("nmk,mk->nm", p[:, None] - seg_a[None], ab) / np.einsum("mk,mk->m", ab, ab), 0, 1)
    dist = np.linalg.norm(p[:, None] - (seg_a[None] + t[..., None] * ab[None]), axis=2).min(axis=1)
    sd = cm.point_signed_distance(p)
    assert np.allclose(sd, L.radius_mm - dist, atol=L.facet_mm + 0.01)


def test_bent_tube_capsules_against_dense_point_oracle(bent, kin):
    """Capsule clearance equals the minimum over its axis of the point signed distance minus r
    (axis inside), checked by dense sampling of the axis."""
    L, cm = bent
    bm = body_model_for(kin)
    g = rng(13)
    for _ in range(4):
        q = np.array([g.uniform(10, 40), g.uniform(-1, 1), g.uniform(0.0, 0.4), g.uniform(-0.2, 0.2)])
        caps = bm.capsules(q, L.entry2phantom)
        res = cm.clearance(caps)
        for m in np.flatnonzero(caps.active):
            s = np.linspace(0, 1, 200)[:, None]
            axis = caps.p0_mm[m] + s * (caps.p1_mm[m] - caps.p0_mm[m])
            oracle = cm.point_signed_distance(axis).min() - caps.radius_mm[m]
            if oracle > 0:  # the axis is inside: clearance is its distance to the wall minus r
                L_m = np.linalg.norm(caps.p1_mm[m] - caps.p0_mm[m])
                step = L_m / 199
                assert oracle - step <= res.clearance_mm[m] + 1e-9 <= oracle + 1e-9 + step


def test_segment_triangle_closest_points_against_brute_force():
    g = rng(14)
    n = 300
    a, b, c = (g.normal(size=(n, 3)) for _ in range(3))
    p0, p1 = g.normal(size=(n, 3)) * 2, g.normal(size=(n, 3)) * 2
    x, w = closest_segment_triangle(p0, p1, a, b, c)
    d = np.linalg.norm(x - w, axis=1)
    s = np.linspace(0, 1, 401)
    for i in range(0, n, 15):
        pts = p0[i] + s[:, None] * (p1[i] - p0[i])
        q, _ = closest_point_on_triangles(pts, *(np.repeat(v[i][None], len(s), 0) for v in (a, b, c)))
        brute = np.linalg.norm(pts - q, axis=1).min()
        assert d[i] <= brute + 1e-12
        assert d[i] >= brute - np.linalg.norm(p1[i] - p0[i]) / 400


def test_batch_clearance_has_configuration_shape(straight, kin):
    L, cm = straight
    bm = body_model_for(kin)
    Q = np.column_stack([np.linspace(5, 60, 6), np.zeros(6), np.linspace(-0.3, 0.3, 6), np.zeros(6)])
    caps = bm.capsules(Q, L.entry2phantom)
    cl = cm.clearance(caps)
    assert cl.clearance_mm.shape == (6, len(caps)) and cl.body_mm.shape == (6, len(caps), 3)
    for k in range(6):
        one = cm.clearance(caps.config(k))
        assert np.allclose(one.clearance_mm, cl.clearance_mm[k])
    k, m = cl.argmin()
    assert cl.clearance_mm[k, m] == cl.min_clearance_mm


def test_inverted_wall_is_reoriented_by_the_lumen(straight):
    L, cm = straight
    flipped = L.wall.copy()
    flipped.invert()
    lumen = L.mesh.copy()
    lumen.invert()
    cm2 = CollisionModel(flipped, lumen)
    p = np.array([[0.0, 0, 50], [0, 8.0, 50]])
    assert np.allclose(cm2.point_signed_distance(p), cm.point_signed_distance(p))
    assert cm.point_signed_distance(p)[0] > 0 > cm.point_signed_distance(p)[1]


def test_empty_wall_is_a_mesh_error():
    with pytest.raises(MeshError):
        CollisionModel(trimesh.Trimesh())


def test_capsules_type_roundtrip():
    caps = Capsules(np.zeros((2, 3)), np.ones((2, 3)), np.ones(2), np.array([True, False]), ("S0", "S1"))
    assert len(caps) == 2


def test_duplicate_vertices_and_degenerate_faces_do_not_flip_the_sign(straight):
    """An STL-like soup (every face with its own vertices) plus zero-area faces must
    give the same signed distances: edges and vertices need their shared pseudo-normals."""
    L, cm = straight
    soup_v = L.wall.vertices[L.wall.faces].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    degenerate = np.array([[0, 0, 1], [3, 4, 4]])
    soup = trimesh.Trimesh(soup_v, np.vstack([soup_f, degenerate]), process=False)
    cm2 = CollisionModel(soup, L.mesh)
    g = rng(15)
    p = np.c_[g.uniform(-8, 8, (200, 2)), g.uniform(10, 150, 200)]
    assert np.allclose(cm2.point_signed_distance(p), cm.point_signed_distance(p), atol=1e-9)
