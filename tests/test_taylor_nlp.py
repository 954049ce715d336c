"""The Taylor-model NLP (planner.problems.taylor_nlp) and the final-pose library
(planner.problems.final_pose_library) on closed forms."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from conftest import rng
from scenes import straight_scene

from planner.problems.insertion import InsertionTarget
from planner.problems.solver import SolverSettings
from planner.problems.taylor_nlp import FunctionSDF, SDFModel, TaylorNLP


def _ball_sdf(radius_mm: float) -> ca.Function:
    p = ca.SX.sym("p", 3)
    return ca.Function("ball", [p], [radius_mm - ca.sqrt(ca.sumsqr(p) + 1e-12)])


def test_a_point_pulled_out_of_a_ball_stops_at_the_margin():
    """min |x - (10, 3)|^2 with the point (x0, x1, 0) at least 1 mm inside a ball of radius 5:
    the answer is 4 mm from the centre towards (10, 3), and the constraint's multiplier makes the
    model's gradient and Hessian matter (exact to the solver's tolerance)."""
    opti = ca.Opti()
    p_goal = opti.parameter(2)
    model = SDFModel(opti, 1)
    x = opti.variable(2)
    pts = ca.vertcat(x, 0)
    opti.minimize(ca.sumsqr(x - p_goal))
    opti.subject_to(model.value(pts) >= 1.0)
    nlp = TaylorNLP(opti, model, pts, SolverSettings(tol=1e-10), "ball")
    goal = np.array([10.0, 3.0])
    sol, stats = nlp.solve(goal, np.zeros(2), FunctionSDF(_ball_sdf(5.0)))
    assert stats["success"]
    np.testing.assert_allclose(sol, 4.0 * goal / np.linalg.norm(goal), atol=1e-7)


def test_function_sdf_gives_value_gradient_and_hessian(kin):
    sdf = FunctionSDF(_ball_sdf(5.0))
    P = rng(50).normal(size=(20, 3)) * 3
    v, g, H = sdf.evaluate(P)
    r = np.linalg.norm(P, axis=1)
    np.testing.assert_allclose(v, 5.0 - r, atol=1e-9)
    np.testing.assert_allclose(g, -P / r[:, None], atol=1e-9)
    u = P / r[:, None]
    np.testing.assert_allclose(H, -(np.eye(3)[None] - u[:, :, None] * u[:, None, :]) / r[:, None, None], atol=1e-8)


def test_library_candidates_put_the_tip_on_the_target(robot, kin):
    """Every candidate is an exact IK solution (the tip on the target to the grid's interpolation
    error), rolls the tube by at most 90 deg, and keeps the depth within its bounds; ranking puts
    clear poses first."""
    from planner.problems.insertion_nlp import InsertionNLP

    problem = InsertionNLP(robot)
    fp = problem._final_nlp
    scene = straight_scene(radius_mm=12.0)
    target = InsertionTarget("t", np.array([5.0, -7.0, 60.0]), np.array([0.0, 0.0, 1.0]))
    Q = fp.library.candidates(scene, target.point_mm, -50.0, 100.0)
    assert len(Q) > 20
    assert np.all(np.abs(Q[:, 1]) <= math.pi / 2 + 1e-12) and np.all((Q[:, 0] >= -50) & (Q[:, 0] <= 100))
    tips = np.array([np.asarray(problem.tip_fn(q, scene.entry2phantom)[0]).ravel() for q in Q])
    assert np.max(np.linalg.norm(tips - target.point_mm, axis=1)) < 0.05
    sdf = problem._local_sdf(scene.clearance_fn)
    ranked, least, score = fp.library.rank(scene, target, Q, sdf, 0.3, problem.settings)
    clear = least >= 0.3
    assert clear.any() and np.all(np.diff(clear.astype(int)) <= 0)  # clear ones first
    assert np.all(np.diff(score[clear]) >= 0)


def test_the_insertion_problem_is_shared_and_needs_no_phantom(robot):
    from planner.problems.insertion import InsertionSettings
    from planner.problems.insertion_nlp import insertion_nlp_for

    a = insertion_nlp_for(robot, InsertionSettings())
    assert insertion_nlp_for(robot, InsertionSettings()) is a
    assert insertion_nlp_for(robot, InsertionSettings(margin_mm=0.5, comfort_mm=1.5)) is not a
    # Two lumens, one built problem: the scene carries the distance.
    for radius in (9.0, 7.0):
        scene = straight_scene(radius_mm=radius)
        sol = a.solve(scene, InsertionTarget("ahead", np.array([0.0, 0.0, 150.0]), np.array([0.0, 0.0, 1.0])))
        assert sol.min_sdf_clearance_mm == pytest.approx(radius - 1.0 - robot.radius_mm, abs=1e-3)
