"""The insertion NLP on lumens with closed-form signed distance (tests/scenes.py)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scenes import bent_scene, straight_scene

from planner.core.errors import InfeasibleError
from planner.problems.insertion import (
    InsertionSettings,
    InsertionTarget,
    Scene,
    check_route_width,
)
from planner.problems.insertion_nlp import InsertionNLP


@pytest.fixture(scope="module")
def straight(robot):
    scene = straight_scene(radius_mm=9.0)
    return scene, InsertionNLP(robot)


@pytest.fixture(scope="module")
def bent(robot):
    scene, pts = bent_scene(bend_deg=20.0, r_branch=6.5)
    return scene, pts, InsertionNLP(robot)


def _goal(pts, frac, name="branch"):
    d = (pts[2] - pts[1]) / np.linalg.norm(pts[2] - pts[1])
    return InsertionTarget(name, pts[1] + frac * (pts[2] - pts[1]), d)


def test_straight_tube_gives_a_straight_plan(robot, straight):
    scene, problem = straight
    goal = InsertionTarget("ahead", np.array([0.0, 0.0, 150.0]), np.array([0.0, 0.0, 1.0]))
    sol = problem.solve(scene, goal)
    assert np.max(np.abs(sol.theta1_rad)) < math.radians(0.5)
    assert np.max(np.abs(sol.theta2_rad)) < math.radians(0.5)
    assert sol.tip_error_mm <= problem.settings.tip_tolerance_mm + 1e-6
    # Depth: the tip is total_length ahead of the base on the axis.
    assert sol.depth_mm[-1] == pytest.approx(150.0 - robot.total_length_mm, abs=1.1)
    # Clearance of the straight body on the axis, closed form for the smoothed tube SDF:
    # R - sqrt(0 + 1) - r_body.
    assert sol.min_sdf_clearance_mm == pytest.approx(9.0 - 1.0 - robot.radius_mm, abs=1e-3)
    assert np.all(np.diff(sol.depth_mm) > 0)


def test_bent_tube_needs_a_bend_and_keeps_the_margin(robot, bent):
    scene, pts, problem = bent
    st = problem.settings
    sol = problem.solve(scene, _goal(pts, 0.6))
    assert sol.tip_error_mm <= st.tip_tolerance_mm + 1e-6
    bend = max(np.max(np.abs(sol.theta1_rad)), np.max(np.abs(sol.theta2_rad)))
    assert bend > math.radians(8.0)  # the 20 deg branch cannot be entered straight
    assert sol.min_sdf_clearance_mm >= st.margin_mm - 1e-6
    lim = robot.bend_limits_rad
    assert np.all(np.abs(sol.theta1_rad) <= lim[0] + 1e-9) and np.all(np.abs(sol.theta2_rad) <= lim[1] + 1e-9)
    # Bend change per mm of insertion stays within its bound.
    dd = np.diff(sol.depth_mm)
    rate = math.radians(st.max_bend_change_deg_per_mm)
    assert np.all(np.abs(np.diff(sol.theta1_rad)) <= rate * dd + 1e-7)
    assert np.all(np.abs(np.diff(sol.theta2_rad)) <= rate * dd + 1e-7)
    assert sol.theta1_rad[0] == pytest.approx(0.0, abs=1e-9) and sol.theta2_rad[0] == pytest.approx(0.0, abs=1e-9)


def test_the_built_problem_is_reused_and_deterministic(bent):
    scene, pts, problem = bent
    a = problem.solve(scene, _goal(pts, 0.55))
    b = problem.solve(scene, _goal(pts, 0.7))
    c = problem.solve(scene, _goal(pts, 0.55))
    np.testing.assert_allclose(a.theta1_rad, c.theta1_rad, atol=1e-9)
    assert b.depth_mm[-1] > a.depth_mm[-1]  # further along the branch means deeper


def test_branch_beyond_the_bend_limits_is_a_clear_error(robot):
    scene, pts = bent_scene(bend_deg=75.0, r_branch=7.0, branch_mm=50.0)
    problem = InsertionNLP(robot, InsertionSettings(knots=12))
    with pytest.raises(InfeasibleError) as e:
        problem.solve(scene, _goal(pts, 0.9))
    assert e.value.reason in ("bend_limit", "out_of_reach")
    assert "\n" not in str(e.value)
    if e.value.reason == "bend_limit":
        assert e.value.details["needed_bend_deg"] > 30.0


def test_rigid_tube_stop_is_reported(robot, straight):
    scene, problem = straight
    # The tube may go no deeper than 10 mm: a goal 150 mm in is out of reach.
    short = Scene(scene.entry2phantom, scene.clearance_fn, scene.route_points_mm, scene.route_radius_mm, tube_free_depth_mm=10.0)
    with pytest.raises(InfeasibleError) as e:
        problem.solve(short, InsertionTarget("deep", np.array([0.0, 0.0, 150.0]), np.array([0.0, 0.0, 1.0])))
    assert e.value.reason == "rigid_tube"
    assert "10.0 mm" in str(e.value)


def test_lumen_narrower_than_the_robot_is_refused(robot):
    scene = straight_scene(radius_mm=2.6)
    with pytest.raises(InfeasibleError) as e:
        check_route_width(scene, robot, margin_mm=0.3)
    assert e.value.reason == "lumen_narrow"
    assert "2.60 mm" in str(e.value)


def test_a_solution_seeds_its_own_problem_and_a_misfit_guess_is_refused(robot, bent):
    """Started from its own answer, the NLP converges at once to the same plan; a guess of another
    knot count, with a tilt the problem has not, or with depths that go back is a ValueError."""
    scene, pts, problem = bent
    goal = _goal(pts, 0.6)
    sol = problem.solve(scene, goal)
    again = problem.solve(scene, goal, initial_guess=sol.as_guess())
    assert again.iterations <= sol.iterations
    np.testing.assert_allclose(again.depth_mm, sol.depth_mm)
    np.testing.assert_allclose(np.r_[again.theta1_rad, again.theta2_rad], np.r_[sol.theta1_rad, sol.theta2_rad],
                               atol=1e-4)
    assert again.min_sdf_clearance_mm >= problem.settings.margin_mm - 1e-6
    guess = sol.as_guess()
    with pytest.raises(ValueError, match="shape"):
        problem.solve(scene, goal, initial_guess=replace(guess, theta1_rad=guess.theta1_rad[:-1]))
    with pytest.raises(ValueError, match="tilt"):
        problem.solve(scene, goal, initial_guess=replace(guess, tilt_rad=(0.0, 0.0)))
    with pytest.raises(ValueError, match="increase"):
        problem.solve(scene, goal, initial_guess=replace(guess, depth_mm=guess.depth_mm[::-1].copy()))


def test_a_path_becomes_a_guess_on_the_problems_knots(robot):
    """guess_from_path: the NLP's knot fractions between the path's ends, the bends read along the
    deepest depth so far, the last roll wrapped; a path that does not go deeper is refused."""
    from planner.planning.seeds import guess_from_path
    from planner.problems.insertion_nlp import knot_fractions

    Q = np.array([[-80.0, 0.0, 0.0, 0.0], [0.0, 7.0, 0.1, -0.1], [-10.0, 7.0, 0.3, 0.3], [40.0, 7.0, 0.2, -0.2]])
    g = guess_from_path(Q, 24)
    np.testing.assert_allclose(g.depth_mm, -80.0 + 120.0 * knot_fractions(24))
    assert g.roll_rad == pytest.approx(7.0 - 2 * math.pi) and g.tilt_rad is None
    assert g.theta1_rad[0] == 0.0 and g.theta1_rad[-1] == pytest.approx(0.2)
    first = g.depth_mm <= 0.0  # reached on the first leg; the way back over them is not read
    np.testing.assert_allclose(g.theta1_rad[first], 0.1 * (g.depth_mm[first] + 80.0) / 80.0, atol=1e-3)
    g.check(24, tilted=False)
    with pytest.raises(ValueError, match="deeper"):
        guess_from_path(Q[::-1], 24)
