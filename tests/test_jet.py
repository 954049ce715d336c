"""The jet footprint on the bench target plane: closed forms, inverse, reach and tick resolution."""

from __future__ import annotations

import math

import numpy as np
import pytest
from skimage.measure import points_in_poly

from planner.core.errors import ConfigError, InfeasibleError
from planner.model.actuation import default_tick_maps
from planner.model.jet import (
    check_reachable,
    jet_for,
    small_angle_gains_mm_per_rad,
    tick_footprint_mm,
)
from tests.conftest import rng


@pytest.fixture(scope="module")
def jet(robot):
    return jet_for(robot)


@pytest.mark.parametrize("standoff", [30.0, 120.0, 400.0])
def test_straight_robot_footprint_is_the_origin(jet, standoff):
    uv, d, s = jet.footprint([[0.0, 0.0]], standoff)
    assert np.allclose(uv, 0.0, atol=1e-12)
    assert np.allclose(d, [[0, 0, 1]], atol=1e-12)
    assert s[0] == pytest.approx(standoff, abs=1e-9)


def _section2_only_closed_form(robot, phi, standoff):
    """u of the footprint with theta1 = 0: section 2 is a circular arc of length a2 in the x-z plane,
    then the straight needle n, then the straight jet to z = total + standoff."""
    a2, n = robot.sections[1].arc_length_mm, robot.needle_length_mm
    z0 = robot.base_length_mm + robot.sections[0].arc_length_mm + robot.connector_length_mm
    x = a2 * (1 - math.cos(phi)) / phi + n * math.sin(phi)
    z = z0 + a2 * math.sin(phi) / phi + n * math.cos(phi)
    return x + (robot.total_length_mm + standoff - z) * math.tan(phi)


def _section1_only_closed_form(robot, phi, standoff):
    """v of the footprint with theta2 = 0: arc a1 in the y-z plane, then connector + arc 2 + needle
    straight along the tilted axis, then the jet."""
    a1 = robot.sections[0].arc_length_mm
    rest = robot.connector_length_mm + robot.sections[1].arc_length_mm + robot.needle_length_mm
    y = a1 * (1 - math.cos(phi)) / phi + rest * math.sin(phi)
    z = robot.base_length_mm + a1 * math.sin(phi) / phi + rest * math.cos(phi)
    return y + (robot.total_length_mm + standoff - z) * math.tan(phi)


@pytest.mark.parametrize("phi_deg", [-30.0, -7.0, 3.0, 25.0])
def test_single_section_footprints_match_the_arc_closed_form(robot, jet, phi_deg):
    phi = math.radians(phi_deg)
    uv, _, _ = jet.footprint([[0.0, phi], [phi, 0.0]], 120.0)
    assert uv[0, 0] == pytest.approx(_section2_only_closed_form(robot, phi, 120.0), abs=1e-9)
    assert uv[0, 1] == pytest.approx(0.0, abs=1e-12)
    assert uv[1, 1] == pytest.approx(_section1_only_closed_form(robot, phi, 120.0), abs=1e-9)
    assert uv[1, 0] == pytest.approx(0.0, abs=1e-12)


def test_small_angle_footprint_matches_its_closed_form(robot, jet):
    # Closed form written out from the layout (independent of jet.small_angle_gains_mm_per_rad):
    a1, a2 = robot.sections[0].arc_length_mm, robot.sections[1].arc_length_mm
    c, n, D = robot.connector_length_mm, robot.needle_length_mm, 120.0
    g_u, g_v = a2 / 2 + n + D, a1 / 2 + c + a2 + n + D
    assert small_angle_gains_mm_per_rad(robot, D) == pytest.approx((g_u, g_v), rel=1e-12)
    th = rng(1).uniform(-1e-4, 1e-4, size=(20, 2))
    uv, _, _ = jet.footprint(th, D)
    lin = np.column_stack([g_u * th[:, 1], g_v * th[:, 0]])
    # Second-order remainder: |theta|^2 times a lever of order the lengths (< 1e-5 mm here).
    assert np.max(np.abs(uv - lin)) < 1e-5
    assert np.max(np.abs(uv - lin)) > 0  # really the exact map, not the linear one
    J = jet.jacobian(np.zeros((1, 2)), D)[0]
    assert np.allclose(J, [[0, g_u], [g_v, 0]], rtol=1e-12, atol=1e-12)


def test_jacobian_matches_finite_differences(jet):
    th = rng(2).uniform(-0.5, 0.5, size=(5, 2))
    J = jet.jacobian(th, 120.0)
    h = 1e-6
    for i in range(2):
        e = np.zeros(2)
        e[i] = h
        fd = (jet.footprint(th + e, 120.0)[0] - jet.footprint(th - e, 120.0)[0]) / (2 * h)
        assert np.allclose(J[:, :, i], fd, rtol=1e-6, atol=1e-6)


def test_inverse_round_trip(jet):
    th = rng(3).uniform(-0.5, 0.5, size=(50, 2))
    uv, _, _ = jet.footprint(th, 120.0)
    back, res = jet.bend_for_footprint(uv, 120.0)
    assert np.max(res) < 1e-8
    assert np.allclose(back, th, atol=1e-9)


def test_reachable_boundary_encloses_every_admissible_footprint(robot, jet):
    poly = jet.reachable_boundary_mm(120.0)
    lim = np.asarray(robot.bend_limits_rad)
    inside = jet.footprint(rng(4).uniform(-1, 1, size=(200, 2)) * lim * 0.98, 120.0)[0]
    # Just outside the bend box through one of its faces: one bend anywhere within its limit, the
    # other 2-10 % beyond its limit. These land near the curved boundary, where a bounding box or a
    # rectangle in (u, v) would still contain them.
    g = rng(5)
    th = g.uniform(-0.98, 0.98, size=(400, 2))
    beyond = g.integers(0, 2, size=400)
    th[np.arange(400), beyond] = g.choice([-1, 1], size=400) * g.uniform(1.02, 1.10, size=400)
    outside = jet.footprint(th * lim, 120.0)[0]
    assert points_in_poly(inside, poly).all()
    assert not points_in_poly(outside, poly).any()
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    in_box = np.all((outside >= lo) & (outside <= hi), axis=1)
    assert in_box.mean() > 0.3  # the test samples where a box is wrong, so it could catch one


def test_check_reachable_names_the_point(jet):
    with pytest.raises(InfeasibleError, match=r"\(150\.0, 0\.0\)") as e:
        check_reachable(jet, [[0.0, 0.0], [150.0, 0.0]], 120.0)
    assert e.value.reason == "unreachable"


def test_tick_footprint_at_the_straight_pose_is_one_tick_times_the_longer_lever(robot, jet):
    q = default_tick_maps(robot)[0].bend_per_tick_rad
    assert math.degrees(q) == pytest.approx(0.293, abs=1e-3)  # the robot fact: ~0.29 deg per tick
    g_u, g_v = small_angle_gains_mm_per_rad(robot, 120.0)
    assert tick_footprint_mm(jet, np.zeros((1, 2)), 120.0, (q, q)) == pytest.approx(max(g_u, g_v) * q, rel=1e-12)


def test_a_plane_that_is_not_a_pose_is_a_config_error(jet):
    with pytest.raises(ConfigError, match=r"\(4, 4\)"):
        jet.plane(np.eye(3))
