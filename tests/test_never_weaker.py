"""espin solves every target OMPL RRT-Connect solves: never weaker than sampling.

A small seeded set: targets of the shipped default phantom that RRT-Connect (the benchmark's
seed provider, planner/planning/seeds/rrt_connect.py, exact FCL validity, seeded) reaches or not, of a real
patient airway (LIDC-IDRI 0066, its ``airway.stl`` under ``$ESPIN_REAL_DATA``), and of the HuBMAP
VH male trachea and main bronchi (bundled in tests/data), close to the entry. Wherever RRT-Connect
finds a certified path, espin must plan a certified insertion. Skipped without ``ompl`` (the
``bench`` extra); a real mesh found neither in tests/data nor under ``$ESPIN_REAL_DATA`` is skipped.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ompl.base", reason="ompl is not installed (pip install -e '.[bench]')")

from realdata import HUBMAP, LIDC_STL, find_real_file, skip_reason  # noqa: E402

from planner.core.errors import EspinError  # noqa: E402
from planner.planning.insertion import InsertionPlanner, routes_for  # noqa: E402
from planner.planning.seeds.rrt_connect import RRTConnect, RRTSettings  # noqa: E402
from planner.world.phantom import load_phantom  # noqa: E402
from planner.world.targets import resolve_target  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
REAL = find_real_file(f"{HUBMAP}/trachea_mainbronchi.stl")  # None: the test is skipped
LIDC = find_real_file(LIDC_STL)
RRT = RRTSettings(max_iterations=600, simplify_iterations=0, seed=4)  # a budget in iterations: no verdict on wall-clock


def _rrt_and_espin(path: Path, names: list[str], robot, kin):
    """{name: (RRT-Connect certified?, espin certified?, espin's reason or '')} for the targets."""
    phantom = load_phantom(path)
    targets = [resolve_target(phantom, n) for n in names]
    espin = InsertionPlanner(phantom, robot, routes=routes_for(targets))
    d0 = -robot.total_length_mm - espin.settings.start_clearance_mm
    rrt = RRTConnect.for_phantom(phantom, kin, (d0, espin.tube_free_depth_mm), [d0, 0.0, 0.0, 0.0], RRT)
    out = {}
    for t in targets:
        r = rrt.plan(t.name, t.point_mm)
        try:
            res = espin.plan(t)
            ok, why = bool(res.certificate["ok"]), ""
        except EspinError as e:
            ok, why = False, getattr(e, "reason", type(e).__name__)
        out[t.name] = (bool(r.ok), ok, why)
    return out


def test_espin_solves_every_shipped_target_rrt_connect_solves(robot, kin):
    # RMB and BI: both planners reach them; LMB: beyond the bend limits for both (a target RRT
    # cannot reach asks nothing of espin, but the test must not pass by RRT failing everywhere).
    got = _rrt_and_espin(REPO / "phantoms" / "default.stl", ["RMB", "BI", "LMB"], robot, kin)
    assert sum(r for r, _, _ in got.values()) >= 2, got
    missed = {n: why for n, (r, e, why) in got.items() if r and not e}
    assert not missed, f"RRT-Connect solves {missed} and espin does not"


@pytest.mark.skipif(LIDC is None, reason=skip_reason(LIDC_STL))
def test_espin_solves_every_real_airway_target_rrt_connect_solves(robot, kin):
    # LIDC-IDRI 0066 (patient CT): both main bronchi are reached by both planners; RUL is beyond
    # the bend limits for both.
    got = _rrt_and_espin(LIDC, ["RMB", "LMB", "RUL"], robot, kin)
    assert sum(r for r, _, _ in got.values()) >= 2, got  # only a test while RRT-Connect solves some
    missed = {n: why for n, (r, e, why) in got.items() if r and not e}
    assert not missed, f"RRT-Connect solves {missed} and espin does not"


@pytest.mark.skipif(REAL is None, reason=skip_reason(f"{HUBMAP}/trachea_mainbronchi.stl"))
def test_espin_solves_the_targets_near_the_cap_rrt_connect_solves(robot, kin):
    """Targets a few mm past the entry of the HuBMAP mesh, which RRT-Connect reaches: no width
    pre-check may refuse them and certification must not fail at the entry's rim. The mesh is an
    organ wall (the loader plans in its cavity, entered at the top of the trachea, whose tree is
    Trachea, RMB, LMB): a point 12 mm past that entry and 4 mm off its axis, and one 8 mm into the
    right main bronchus (its far end is beyond the bend limits for both planners)."""
    got = _rrt_and_espin(REAL, ["-2.10,631.98,39.19", "-11.98,537.70,-7.48"], robot, kin)
    assert all(r for r, _, _ in got.values()), got
    missed = {n: why for n, (r, e, why) in got.items() if r and not e}
    assert not missed, f"RRT-Connect solves {missed} and espin does not"


def test_the_fallback_lets_the_robot_bend_in_air_and_offers_gentler_final_poses(robot):
    """The insertion NLP's fallback (found with RRT-Connect on the real airway above, where the
    best final pose needs more bend than 4 deg per mm over a 5 mm push): intervals that end with
    the needle still behind the entry plane may change the bends by the whole range; the
    library's alternative final poses are clear and sorted least bent first."""
    from scenes import straight_scene

    from planner.problems.insertion import InsertionTarget
    from planner.problems.insertion_nlp import InsertionNLP, knot_fractions

    problem = InsertionNLP(robot)
    d0 = -robot.total_length_mm - problem.settings.start_clearance_mm
    depth = d0 + 6.0 * knot_fractions(problem.settings.knots)
    rate = np.radians(problem.settings.max_bend_change_deg_per_mm) * np.diff(depth)
    outside = depth[1:] + robot.total_length_mm <= 0
    assert outside.any() and not outside.all()
    np.testing.assert_allclose(problem._steps(depth, free_in_air=False), rate)
    free = problem._steps(depth, free_in_air=True)
    assert np.all(free[outside] >= 2 * max(robot.bend_limits_rad)) and np.allclose(free[~outside], rate[~outside])
    scene = straight_scene(radius_mm=12.0)
    goal = InsertionTarget("near", np.array([0.0, 6.0, 4.0]), np.array([0.0, 0.6, 0.8]))
    fp = problem._final_nlp
    sdf = problem._local_sdf(scene.clearance_fn)
    alts = fp.alternatives(scene, goal, 0.3, d0, 1e4, sdf)
    assert len(alts) >= 2
    bends = [max(abs(a.theta1_rad), abs(a.theta2_rad)) for a in alts]
    assert bends == sorted(bends)
    for a in alts:
        sol = problem.solve_from_pose(scene, goal, a, 0.3, free_in_air=True)
        assert sol.tip_error_mm <= problem.settings.tip_tolerance_mm + 1e-6
        assert sol.min_sdf_clearance_mm >= 0.3 - 1e-6
