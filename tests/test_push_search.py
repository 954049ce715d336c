"""The resolution-complete push search (planner.planning.seeds.push_search), the final-pose search
and refusal certificates (planner.planning.refusal): closed-form lumens, one shipped phantom."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from lumens import bent_lumen

from planner.core.errors import InfeasibleError
from planner.core.hashing import sha256_json
from planner.model.body import body_model_for
from planner.model.kinematics import kinematics_for
from planner.model.robot import load_robot
from planner.planning.insertion import InsertionPlanner, routes_for
from planner.planning.refusal import sealed
from planner.planning.refusal_check import check_refusal
from planner.planning.seeds import guess_from_path
from planner.planning.seeds.pose_search import search_final_pose
from planner.planning.seeds.push_search import (
    Orientation,
    PushSearch,
    PushSearchSettings,
    SDFValues,
    _Question,
    _Run,
    bend_grid,
)
from planner.problems.insertion import InsertionSettings, InsertionTarget, Scene
from planner.problems.insertion_nlp import InsertionNLP
from planner.world.clearance.collision import CollisionModel
from planner.world.clearance.sdf import build_sdf
from planner.world.phantom import load_phantom
from planner.world.targets import resolve_target

CLOSED = PushSearchSettings(sdf_error_mm=0.0, refine_step_deg=0.0)
"""A closed-form lumen has no spline error; no refinement keeps the tests short."""


class TubeUnionSDF:
    """The closed form of tests/scenes.py in numpy: v = max_i (R_i - sqrt(d_i^2 + 1)) over tubes
    around the polyline's segments (never larger than the true clearance), with its gradient and
    Hessian (of the tube that wins), for the NLP and the search alike."""

    def __init__(self, points_mm, radii_mm):
        P = np.asarray(points_mm, float)
        self.a, self.b = P[:-1], P[1:]
        self.r = np.broadcast_to(np.asarray(radii_mm, float), (len(self.a),)).copy()

    def evaluate(self, points_mm):
        P = np.asarray(points_mm, float).reshape(-1, 3)
        best = np.full(len(P), -np.inf)
        grad, hess = np.zeros((len(P), 3)), np.zeros((len(P), 3, 3))
        for a, b, r in zip(self.a, self.b, self.r):
            ab = b - a
            t = np.clip((P - a) @ ab / (ab @ ab), 0.0, 1.0)
            w = P - (a + t[:, None] * ab)
            s = np.sqrt(np.einsum("ij,ij->i", w, w) + 1.0)
            u = ab / np.linalg.norm(ab)
            along = ((t > 0) & (t < 1))[:, None, None] * (u[:, None] * u[None, :])[None]
            H = -((np.eye(3)[None] - along) / s[:, None, None] - w[:, :, None] * w[:, None, :] / s[:, None, None] ** 3)
            pick = r - s > best
            best = np.where(pick, r - s, best)
            grad[pick], hess[pick] = -w[pick] / s[pick, None], H[pick]
        return best, grad, hess


def _scene(points, radii) -> Scene:
    P = np.asarray(points, float)
    route = np.vstack([np.linspace(P[i], P[i + 1], 20) for i in range(len(P) - 1)])
    return Scene(np.eye(4), TubeUnionSDF(P, radii), route, np.full(len(route), float(min(radii))))


@pytest.fixture(scope="module")
def robot():
    return load_robot()


@pytest.fixture(scope="module")
def search(robot):
    return PushSearch(robot, InsertionSettings(), CLOSED)


def _branch(bend_deg, r_branch, into_mm, r_trachea=8.0):
    """A trachea along +z to 100 mm, then a branch turned by ``bend_deg`` towards +x; the target
    ``into_mm`` along the branch, pointing along it."""
    b = math.radians(bend_deg)
    d = np.array([math.sin(b), 0.0, math.cos(b)])
    pts = [[0, 0, 0], [0, 0, 100], list(np.array([0, 0, 100.0]) + 80 * d)]
    return _scene(pts, [r_trachea, r_branch]), InsertionTarget("branch", np.array([0, 0, 100.0]) + into_mm * d, d)


def test_search_finds_a_clear_push_through_a_bent_branch(robot, search):
    """A branch turned 20° (radius 6.5 mm): the search answers a chain of clear states, monotone in
    depth, one bend step per layer at most, ending with the tip on the target; it seeds the NLP."""
    scene, goal = _branch(20.0, 6.5, 40.0)
    out = search.run(scene, goal)
    assert out.status == "clear"
    Q = out.path
    assert np.all(np.diff(Q[:, 0]) > 0)
    step = math.radians(InsertionSettings().max_bend_change_deg_per_mm) * np.diff(Q[:, 0])
    assert np.all(np.abs(np.diff(Q[:, 2:4], axis=0)) <= step[:, None] + 1e-9)
    tip, _ = kinematics_for(robot).tip(Q[-1, 2], Q[-1, 3])
    c, s = math.cos(Q[-1, 1]), math.sin(Q[-1, 1])
    tip = np.array([c * tip[0] - s * tip[1], s * tip[0] + c * tip[1], tip[2] + Q[-1, 0]])
    assert np.linalg.norm(tip - goal.point_mm) <= 1.0 + 1e-9
    nlp = InsertionNLP(robot)
    sol = nlp.solve(scene, goal, initial_guess=guess_from_path(Q, nlp.settings.knots))
    assert sol.tip_error_mm <= 1.0 + 1e-6


def test_a_neck_narrower_than_the_body_is_refused_at_1deg_and_at_half(robot):
    """A 10 mm neck of radius 2.9 mm (the body is 2.5 mm, the margin 0.3 mm: no sample of the
    closed form is 0.3 mm clear in it) between two wider parts: final poses beyond it are possible,
    the push is refused at 1 mm / 1°, and again at half the resolution."""
    scene = _scene([[0, 0, 0], [0, 0, 100], [0, 0, 110], [0, 0, 200]], [8.0, 2.9, 4.5])
    goal = InsertionTarget("beyond", np.array([0.0, 0.0, 190.0]), np.array([0.0, 0.0, 1.0]))
    for step in (1.0, 0.5):
        st = PushSearchSettings(bend_step_deg=step, coarse_step_deg=0.0, refine_step_deg=0.0, sdf_error_mm=0.0,
                                roll_step_deg=90.0, max_states=10**8)
        out = PushSearch(robot, InsertionSettings(), st).run(scene, goal)
        assert out.status == "refused" and not out.no_pose, step
        assert out.resolution["bend_step_deg"] == step
        assert out.resolution["depth_step_mm"] == pytest.approx(step / 4.0)
    with pytest.raises(InfeasibleError):
        InsertionNLP(robot).solve(scene, goal)


def test_a_target_no_pose_reaches_clear_is_refused_as_no_clear_pose(robot, search):
    """A branch turned 35° of radius 5.5 mm, the target 40 mm in: every final pose touches its
    wall; the final-pose search refuses it at its resolution, and so does the push search."""
    scene, goal = _branch(35.0, 5.5, 40.0)
    pose = search_final_pose(search, scene, goal)
    assert pose.status == "refused" and pose.resolution["bend_step_deg"] == 1.0
    assert pose.frontier_sha256 == search_final_pose(search, scene, goal).frontier_sha256  # reproducible
    out = search.run(scene, goal, clear=False)
    assert out.status == "refused" and out.no_pose


def test_a_clear_state_is_fcl_clear_over_its_cell(robot):
    """The conservative bound: states the search calls clear, in a meshed bent lumen with the
    B-spline SDF, are FCL-clear by the margin at random configurations within half a cell of them."""
    L = bent_lumen(radius_mm=6.0, sections=40, step_mm=2.0)
    model = CollisionModel(L.wall, L.mesh)
    sdf = build_sdf(model, route_mm=L.centreline_mm, route_radius_mm=6.0 * 1.2 + 1.0, use_cache=False)
    ins = InsertionSettings()
    ps = PushSearch(robot, ins, PushSearchSettings())
    scene = Scene(L.entry2phantom, sdf, L.centreline_mm, np.full(len(L.centreline_mm), 6.0))
    goal = InsertionTarget("end", L.centreline_mm[-5], np.array([0.0, 0.0, 1.0]))
    q = _Question(scene, goal, ins.margin_mm, 1.0, -robot.total_length_mm - 1.0, 1e4, SDFValues(sdf))
    run = _Run(ps, q, 0.0)
    h = math.radians(1.0)
    g = bend_grid(robot, ps.settings.body_step_mm, 1.0)
    rng = np.random.default_rng(7)
    dd = ps.depth_step_mm(h)
    kin, checked = kinematics_for(robot), 0
    caps_of = body_model_for(kin)
    for roll in (0.0, 1.0, -2.0):
        fr = run.frame(Orientation(roll), g)
        for depth in (0.0, 20.0, 45.0):
            idx = rng.integers(0, len(g.theta), size=(300, 2))
            _, clear = run.classify(fr, h, depth, idx)
            for i, j in idx[clear >= 0][:6]:
                jitter = rng.uniform(-0.5, 0.5, size=(8, 3)) * [dd, h, h]
                Q = np.column_stack([depth + jitter[:, 0], np.full(8, roll), g.theta[i] + jitter[:, 1],
                                     g.theta[j] + jitter[:, 2]])
                cl = model.clearance(caps_of.capsules(Q, L.entry2phantom)).clearance_mm
                assert np.all(cl[np.isfinite(cl)] >= ins.margin_mm), (roll, depth, i, j)
                checked += 1
    assert checked >= 10


@pytest.fixture(scope="module")
def refused(robot, tmp_path_factory):
    """The default phantom's LMB, which no final pose reaches clear: the planner's refusal."""
    phantom = load_phantom("phantoms/default.stl")
    target = resolve_target(phantom, "LMB")
    planner = InsertionPlanner(phantom, robot, routes=routes_for([target]))
    with pytest.raises(InfeasibleError) as e:
        planner.plan(target)
    return e.value, tmp_path_factory.mktemp("refusal")


def test_the_planner_refuses_with_a_certificate_that_reproduces(robot, refused):
    error, folder = refused
    assert error.reason in ("no_clear_pose", "no_push_at_resolution")
    cert = error.details["refusal"]
    assert sealed(cert) and cert["resolution"]["bend_step_deg"] == 1.0 and "resolution" in str(error)
    path = folder / "refusal.json"
    path.write_text(json.dumps({"error": {"reason": error.reason, "refusal": cert}}))
    assert check_refusal(path, robot)["ok"]


def test_a_tampered_certificate_is_rejected(robot, refused):
    error, folder = refused
    cert = dict(error.details["refusal"])
    changed = {**cert, "frontier_sha256": "0" * 64}
    (folder / "hash.json").write_text(json.dumps(changed))
    out = check_refusal(folder / "hash.json", robot)
    assert not out["ok"] and "sha256 does not match" in out["findings"][0]
    # Settings changed and the seal made again: the re-run itself disagrees.
    resealed = {**cert, "search": {**cert["search"], "roll_step_deg": 7.5}}
    resealed["sha256"] = sha256_json({k: v for k, v in resealed.items() if k != "sha256"})
    (folder / "settings.json").write_text(json.dumps(resealed))
    out = check_refusal(folder / "settings.json", robot)
    assert not out["ok"] and out["findings"]
