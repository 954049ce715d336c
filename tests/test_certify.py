"""Certification of motions (planner.world.clearance.certify): exact minimum over a fine interpolation."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rng
from lumens import bent_lumen, straight_lumen

from planner.core.errors import ConfigError
from planner.core.tolerances import tol
from planner.model.body import body_model_for
from planner.world.clearance.certify import (
    certify_brute_force,
    certify_motion,
    interpolate,
    motion_clears,
)
from planner.world.clearance.collision import CollisionModel


@pytest.fixture(scope="module")
def straight():
    # Coarse facets keep FCL fast on a perfectly round tube (every triangle is equidistant from
    # a centred robot, the worst case for any BVH); the closed forms allow for the facets.
    L = straight_lumen(radius_mm=6.0, length_mm=160.0, sections=40, step_mm=4.0)
    return L, CollisionModel(L.wall, L.mesh)


@pytest.fixture(scope="module")
def bent():
    L = bent_lumen(radius_mm=6.0, sections=40, step_mm=2.0)
    return L, CollisionModel(L.wall, L.mesh)


def test_interpolation_moves_no_body_point_more_than_the_step(kin, straight):
    L, _ = straight
    Q = np.array([[0.0, 0.0, 0.0, 0.0], [10.0, 0.5, 0.4, -0.3], [12.0, 0.5, -0.4, 0.3]])
    S, knot, t = interpolate(kin, Q, L.entry2phantom, tol.certify_step_mm)
    bm = body_model_for(kin)
    pts = np.stack([bm.body_points(s, L.entry2phantom) for s in S])
    # Dense check of the surface: centreline motion plus radius x rotation, as bounded in interpolate().
    move = np.linalg.norm(np.diff(pts, axis=0), axis=2).max(axis=1)
    assert np.all(move <= tol.certify_step_mm + 1e-9)
    assert np.array_equal(S[np.r_[np.flatnonzero(t == 0)]], Q[knot[t == 0]])
    assert knot[-1] == len(Q) - 1 and len(S) > len(Q)


def test_straight_insertion_certified_with_closed_form_minimum(kin, straight):
    """Centred straight push: every capsule is R - r from the wall; the minimum is the body's."""
    L, cm = straight
    K = 150
    Q = np.column_stack([np.linspace(0, 60, K), np.linspace(0, 1.0, K), np.zeros(K), np.zeros(K)])
    cert = certify_motion(cm, kin, Q, L.entry2phantom, margin_mm=1.0)
    expect = L.radius_mm - kin.robot.radius_mm
    assert cert.ok and expect - L.facet_mm - 1e-9 <= cert.min_clearance_mm <= expect + 1e-9
    assert np.isclose(np.linalg.norm(np.subtract(cert.body_mm, cert.wall_mm)), abs(cert.min_clearance_mm), atol=1e-9)
    assert cert.samples >= K and cert.exact_queries < cert.samples * 16
    d = cert.to_dict()
    assert {"ok", "checker", "min_clearance_mm", "samples"} <= set(d) and d["ok"] is True
    # The verdict follows the margin.
    assert not certify_motion(cm, kin, Q, L.entry2phantom, margin_mm=expect + 0.01).ok


def test_branch_and_bound_equals_brute_force(kin, bent):
    L, cm = bent
    g = rng(20)
    for _ in range(3):
        K = 6
        Q = np.column_stack([np.sort(g.uniform(0, 20, K)), g.uniform(-0.5, 0.5, K), g.uniform(-0.3, 0.5, K), g.uniform(-0.3, 0.3, K)])
        cert = certify_motion(cm, kin, Q, L.entry2phantom)
        C, S = certify_brute_force(cm, kin, Q, L.entry2phantom)
        assert cert.samples == len(S)
        assert np.isclose(cert.min_clearance_mm, C.min(), atol=1e-12)
        s, m = np.unravel_index(np.argmin(C), C.shape)
        assert np.isclose(C[s, m], cert.min_clearance_mm)


def test_the_yes_no_check_agrees_with_brute_force_on_both_sides_of_the_margin(kin, bent):
    """motion_clears (the sampling planners' motion check) against every capsule at every sample,
    with the margin just below and just above the true minimum of each motion."""
    L, cm = bent
    g = rng(21)
    for _ in range(3):
        Q = np.column_stack([np.sort(g.uniform(0, 20, 2)), g.uniform(-0.5, 0.5, 2), g.uniform(-0.3, 0.5, 2),
                             g.uniform(-0.3, 0.3, 2)])
        true_min = certify_brute_force(cm, kin, Q, L.entry2phantom)[0].min()
        assert motion_clears(cm, kin, Q, L.entry2phantom, true_min - 1e-6)
        assert not motion_clears(cm, kin, Q, L.entry2phantom, true_min + 1e-6)


def test_clipping_the_wall_only_between_knots_is_caught(kin, straight):
    """The base sits 2 mm off the axis towards +y with section 2 bent by 0.2 rad; rolling from 0
    to pi swings the bend through +y, where it clips the wall, while both knots are clear."""
    L, cm = straight
    bm = body_model_for(kin)
    E2 = L.entry2phantom.copy()
    E2[:3, 3] += 2.0 * E2[:3, 1]
    qa = np.array([30.0, 0.0, 0.0, 0.2])
    qb = np.array([30.0, np.pi, 0.0, 0.2])
    ca_ = cm.clearance(bm.capsules(qa, E2)).min_clearance_mm
    cb_ = cm.clearance(bm.capsules(qb, E2)).min_clearance_mm
    mid = cm.clearance(bm.capsules((qa + qb) / 2, E2)).min_clearance_mm
    cert = certify_motion(cm, kin, np.stack([qa, qb]), E2, margin_mm=0.0)
    C, _ = certify_brute_force(cm, kin, np.stack([qa, qb]), E2)
    assert min(ca_, cb_) > 0, "both knots must be clear for this test to mean anything"
    assert not cert.ok and cert.min_clearance_mm < 0 and np.isclose(cert.min_clearance_mm, C.min())
    assert 0 < cert.t < 1 and cert.knot == 0
    assert mid < 0 and mid >= cert.min_clearance_mm - 1e-12


def test_bad_input(kin, straight):
    L, cm = straight
    with pytest.raises(ConfigError):
        certify_motion(cm, kin, np.zeros((3, 3)), L.entry2phantom)
    with pytest.raises(ConfigError):
        certify_motion(cm, kin, np.zeros((3, 4)), L.entry2phantom, step_mm=0.0)


def test_single_configuration_and_nothing_in_front_of_the_entry(kin, straight):
    import json

    L, cm = straight
    one = certify_motion(cm, kin, np.array([[10.0, 0.0, 0.0, 0.0]]), L.entry2phantom, margin_mm=0.5)
    assert one.samples == 1 and one.ok and one.knot == 0
    # The whole robot behind the entry plane: nothing can touch the anatomy.
    behind = certify_motion(cm, kin, np.array([[-200.0, 0, 0, 0], [-150.0, 0, 0, 0]]), L.entry2phantom)
    assert behind.ok and behind.exact_queries == 0
    d = behind.to_dict()
    assert d["min_clearance_mm"] is None
    json.dumps(d, allow_nan=False)
