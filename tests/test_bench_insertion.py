"""Smoke test of the OMPL RRT-Connect seed provider (planner/planning/seeds/rrt_connect.py) and the
insertion benchmark's path metrics (benchmarks/bench_insertion.py):
it finds a certified path in an easy bent tube, and its validity checker gives the verdict of
``certify_motion`` on every motion. Skipped when ``ompl`` (the ``bench`` extra) is not installed."""

from __future__ import annotations

import math

import numpy as np
import pytest

ob = pytest.importorskip("ompl.base", reason="ompl is not installed (pip install -e '.[bench]')")

from conftest import rng  # noqa: E402
from lumens import bent_lumen  # noqa: E402

from benchmarks.bench_insertion import path_metrics  # noqa: E402
from planner.planning.seeds.rrt_connect import (  # noqa: E402
    FCLChecker,
    RRTConnect,
    RRTSettings,
    TipIK,
    tip_in_phantom,
)
from planner.world.clearance.certify import certify_motion  # noqa: E402
from planner.world.clearance.collision import CollisionModel  # noqa: E402

MARGIN_MM = 0.3


@pytest.fixture(scope="module")
def bent():
    """Straight 60 mm, then a 25 deg arc of radius 60 mm towards +y, lumen radius 7 mm."""
    lumen = bent_lumen(radius_mm=7.0, straight_mm=60.0, bend_radius_mm=60.0, bend_deg=25.0, tail_mm=30.0)
    return lumen, CollisionModel(lumen.wall, lumen.mesh)


def test_rrt_connect_finds_a_certified_path_into_the_bend(bent, kin, robot):
    lumen, model = bent
    d0 = -robot.total_length_mm - 1.0
    target = lumen.centreline_mm[-25]  # in the arc, 8 mm off the entry axis: needs a bend
    st = RRTSettings(max_iterations=2000, simplify_iterations=2, margin_mm=MARGIN_MM, seed=3)
    baseline = RRTConnect(model, kin, lumen.entry2phantom, (d0, 100.0), [d0, 0.0, 0.0, 0.0], st)
    res = baseline.plan("arc", target)
    assert res.found and res.ok, res.status
    Q = res.Q
    assert np.allclose(Q[0], [d0, 0.0, 0.0, 0.0])
    # The goal region: needle tip within tolerance of the target, by FK.
    assert np.linalg.norm(tip_in_phantom(kin, Q[-1], lumen.entry2phantom) - target) <= st.tip_tolerance_mm + 1e-9
    assert res.tip_error_mm <= st.tip_tolerance_mm + 1e-9
    # Within the same bounds as espin's problem.
    lim1, lim2 = robot.bend_limits_rad
    assert np.all((Q[:, 0] >= d0 - 1e-9) & (Q[:, 0] <= 100.0 + 1e-9))
    assert np.all(np.abs(Q[:, 2]) <= lim1 + 1e-12) and np.all(np.abs(Q[:, 3]) <= lim2 + 1e-12)
    # Independent re-certification agrees with what the baseline reported.
    cert = certify_motion(model, kin, Q, lumen.entry2phantom, margin_mm=MARGIN_MM)
    assert cert.ok and cert.min_clearance_mm == pytest.approx(res.min_clearance_mm, abs=1e-9)
    # The straight robot cannot reach a point 8 mm off its axis: the path bends.
    assert np.max(np.abs(Q[:, 2:])) > math.radians(3.0)
    assert res.state_checks > 0 and res.motion_checks > 0


def test_validity_checker_agrees_with_certify_motion(bent, kin):
    lumen, model = bent
    g = rng(41)
    checker = FCLChecker(model, kin, lumen.entry2phantom, MARGIN_MM)
    verdicts = []
    for _ in range(24):
        # Motions in and near the lumen: some clear, some grazing or hitting the wall.
        qa = np.array([g.uniform(-60.0, 40.0), g.uniform(-math.pi, math.pi), *g.uniform(-0.25, 0.25, 2)])
        qb = qa + np.array([g.uniform(0.0, 30.0), g.uniform(-0.5, 0.5), *g.uniform(-0.2, 0.2, 2)])
        qb[2:] = np.clip(qb[2:], -0.5, 0.5)
        cert = certify_motion(model, kin, np.array([qa, qb]), lumen.entry2phantom, margin_mm=MARGIN_MM)
        assert checker.motion_ok(qa, qb) == cert.ok, (qa, qb, cert.min_clearance_mm)
        # A single state: the same capsules and FCL queries as the certificate of that state.
        one = certify_motion(model, kin, qa[None], lumen.entry2phantom, margin_mm=MARGIN_MM)
        assert checker.state_clearance(qa) == pytest.approx(one.min_clearance_mm, abs=1e-12)
        verdicts.append(cert.ok)
    assert any(verdicts) and not all(verdicts)  # both verdicts were exercised


def test_tip_ik_reaches_points_of_random_configurations(kin):
    ik = TipIK(kin)
    E = np.eye(4)
    g = rng(42)
    for _ in range(30):
        q = np.array([g.uniform(0.0, 50.0), g.uniform(-math.pi, math.pi), *g.uniform(-0.5, 0.5, 2)])
        p = tip_in_phantom(kin, q, E)
        pairs = ik.bend_pairs(math.hypot(p[0], p[1]))
        assert len(pairs) > 0
        sol = ik.solve(p, pairs[g.integers(len(pairs))])
        # Grid interpolation of the level set: far inside the 1 mm goal tolerance.
        assert np.linalg.norm(tip_in_phantom(kin, sol, E) - p) < 0.05


def test_path_metrics_closed_forms(kin):
    E = np.eye(4)
    # A pure push with fixed bends: the tip travels the depth, the bends never change.
    Q = np.array([[0.0, 0.3, 0.2, -0.1], [50.0, 0.3, 0.2, -0.1], [40.0, 0.3, 0.2, -0.1]])
    m = path_metrics(kin, Q, E)
    assert m["tip_path_mm"] == pytest.approx(60.0, rel=1e-9)
    assert m["depth_backtrack_mm"] == pytest.approx(10.0)
    assert m["bend_d2_sumsq_per_mm_rad2"] == pytest.approx(0.0, abs=1e-20)
    assert m["max_bend_change_deg_per_mm"] == pytest.approx(0.0, abs=1e-12)
    assert m["bend_travel_deg"] == 0.0 and m["roll_travel_deg"] == 0.0
    # A kink in the bend path shows up as roughness; the same bend change spread out does not.
    kink = np.array([[0.0, 0.0, 0.0, 0.0], [20.0, 0.0, 0.0, 0.0], [20.5, 0.0, 0.3, 0.0], [40.0, 0.0, 0.3, 0.0]])
    ramp = np.array([[0.0, 0.0, 0.0, 0.0], [40.0, 0.0, 0.3, 0.0]])
    mk, mr = path_metrics(kin, kink, E), path_metrics(kin, ramp, E)
    assert mk["bend_d2_sumsq_per_mm_rad2"] > 100 * mr["bend_d2_sumsq_per_mm_rad2"]
    # (bending in place still moves the tip, so per mm of tip travel the kink is ~2.7x the ramp)
    assert mk["max_bend_change_deg_per_mm"] > 2 * mr["max_bend_change_deg_per_mm"]
    assert mk["bend_travel_deg"] == pytest.approx(math.degrees(0.3)) == mr["bend_travel_deg"]
