"""The rigid tube's tilt about the entry point: its kinematics, how deep a tilted
straight tube goes in an oblique cylinder (closed form), a tilted plan that certifies and whose
tampered copies do not, and the rig that asks the operator to set the tilt (and refuses --yes)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import trimesh
from conftest import rng as seeded
from test_hw_plans import make_plan

from hw.errors import ExecutionAborted
from hw.rig.rig import load_rig
from hw.run.executor import Executor, execute
from hw.run.runlog import read_log
from planner.batch.design_space import designs, parse_vary
from planner.cli import main
from planner.core.errors import ConfigError, InfeasibleError
from planner.model.kinematics import (
    base2phantom,
    base2phantom_batch,
    entry_frame,
    kinematics_for,
    tilt_rotation,
    tube2phantom,
)
from planner.model.limits import insertion_poses
from planner.model.robot import load_robot
from planner.model.tube_tilt import tilt_angle_rad, tilt_from_axis, tilt_instruction
from planner.plan import load_plan
from planner.planning.insertion import InsertionPlanner, _tube_free_depth_mm, routes_for
from planner.planning.pipeline import insertion_settings
from planner.problems.insertion_final_pose import FinalPose
from planner.problems.insertion_nlp import _final_words
from planner.problems.insertion_tube import deepest_tilt
from planner.world.clearance.collision import CollisionModel
from planner.world.clearance.sdf import build_sdf
from planner.world.generator.generator import generate_phantom, write_phantom
from planner.world.phantom import load_phantom
from planner.world.targets import resolve_target

REPO = Path(__file__).resolve().parent.parent


def test_tilt_pivots_about_the_entry_point():
    """Any tilt leaves the entry point where it is; the pushed base moves along the tilted axis,
    whose angle from the entry axis is acos(cos tx cos ty); tilt_from_axis inverts it."""
    rng = seeded(14)
    E = entry_frame(rng.normal(size=3) * 20, rng.normal(size=3))
    assert np.allclose(np.asarray(tilt_rotation(0.0, 0.0), float), np.eye(4))
    for tx, ty in rng.uniform(-0.4, 0.4, size=(6, 2)):
        B0 = np.asarray(base2phantom(E, 0.0, 0.3, tx, ty), float)
        assert np.allclose(B0[:3, 3], E[:3, 3], atol=1e-12)
        axis = np.asarray(tube2phantom(E, tx, ty), float)[:3, 2]
        B = np.asarray(base2phantom(E, 42.0, -1.1, tx, ty), float)
        assert np.allclose(B[:3, 3], E[:3, 3] + 42.0 * axis, atol=1e-9)
        assert math.acos(float(np.clip(axis @ E[:3, 2], -1, 1))) == pytest.approx(float(tilt_angle_rad(tx, ty)), abs=1e-9)
        local = E[:3, :3].T @ axis
        assert tilt_from_axis(local) == pytest.approx((tx, ty), abs=1e-9)
        batch = base2phantom_batch(E, np.array([0.0, 42.0]), np.array([0.3, -1.1]), tx, ty)
        assert np.allclose(batch[1], B, atol=1e-9) and np.allclose(batch[0], B0, atol=1e-9)


R_MM, ALPHA = 6.0, math.radians(4.0)
"""The oblique cylinder: radius, mm, and its angle from the entry axis."""


@pytest.fixture(scope="module")
def oblique():
    """A straight airway of radius 6 mm, 420 mm long, whose axis leans 4° from the entry axis (+z)
    towards +x; the entry 2 mm inside its top on its axis. Returns (model, sdf, E, robot)."""
    axis = np.array([math.sin(ALPHA), 0.0, math.cos(ALPHA)])
    mesh = trimesh.creation.cylinder(radius=R_MM, height=420.0, sections=256)
    mesh.apply_translation([0, 0, 210.0])
    rot = trimesh.geometry.align_vectors([0, 0, 1], axis)
    mesh.apply_transform(rot)
    model = CollisionModel(mesh)
    E = entry_frame(2.0 * axis, [0.0, 0.0, 1.0])
    route = np.linspace(0, 400, 81)[:, None] * axis
    sdf = build_sdf(model, "oblique-cylinder", route_mm=route, route_radius_mm=R_MM, use_cache=False)
    return model, sdf, E, load_robot()


def _free_depth_mm(robot, margin_mm, lean_rad):
    """Closed form: a straight tube leaning ``lean_rad`` from the cylinder's axis, pivoting on it,
    clears the wall by the margin while its lateral offset u sin(lean) stays within R - r - m."""
    room = R_MM - robot.rigid_tube_diameter_mm / 2 - margin_mm
    return room / math.sin(lean_rad) if lean_rad > 0 else math.inf


def test_an_untilted_tube_meets_the_oblique_wall_where_the_closed_form_says(oblique):
    model, _sdf, E, robot = oblique
    depth = _tube_free_depth_mm(model, E, robot, 0.3)
    assert depth == pytest.approx(_free_depth_mm(robot, 0.3, ALPHA), abs=1.0)  # 45.9 mm


@pytest.mark.parametrize("limit_deg", [2.0, 5.0])
def test_the_deepest_tilt_leans_the_tube_into_the_airway(oblique, limit_deg):
    """Allowed 5° the tube lines up with the airway and goes its whole length; allowed 2° it leans
    the 2° towards the airway (+x) and goes R-r-m / sin(4° - 2°) deep, never deeper (exact FCL)."""
    model, sdf, E, robot = oblique
    limit = math.radians(limit_deg)
    tilt, _ = deepest_tilt(sdf, E, limit, robot.rigid_tube_diameter_mm / 2, 0.3, robot.rigid_tube_length_mm)
    assert float(tilt_angle_rad(*tilt)) <= limit + 1e-9
    lean_towards = (np.asarray(tube2phantom(E, *tilt), float)[:3, 2] - E[:3, 2])[0]
    assert lean_towards > 0  # towards +x, the airway's side
    exact = _tube_free_depth_mm(model, tube2phantom(E, *tilt), robot, 0.3)
    oracle = _free_depth_mm(robot, 0.3, max(ALPHA - limit, 0.0))
    if math.isinf(oracle):
        assert exact == pytest.approx(robot.rigid_tube_length_mm)
    else:
        assert 0.9 * oracle <= exact <= oracle + 1.0  # 91.7 mm at best; the search is a polar grid


@pytest.fixture(scope="module")
def tilted_plan(tmp_path_factory):
    """``espin plan --tube-tilt-deg 5`` on the shipped default phantom (RMB), its --json summary."""
    out = tmp_path_factory.mktemp("tilted")
    rc = main(["plan", "--tube-tilt-deg", "5", "--out", str(out), "--json", "--ellipse", "1,0.75"])  # a patch the tilted pose sweeps
    assert rc == 0
    return out


def test_a_tilted_plan_holds_one_tilt_within_its_limit_and_certifies(tilted_plan, capsys):
    plan = json.loads((tilted_plan / "plan.json").read_text())
    assert plan["phantom"]["tube_tilt_limit_rad"] == pytest.approx(math.radians(5.0))
    for seg in plan["segments"]:
        tx, ty = (np.asarray(seg["knots"][c], float) for c in ("tilt_x_rad", "tilt_y_rad"))
        assert np.ptp(tx) == np.ptp(ty) == 0.0
        assert float(tilt_angle_rad(tx[0], ty[0])) <= math.radians(5.0) + 1e-9
    assert main(["check", str(tilted_plan / "plan.json")]) == 0
    capsys.readouterr()


def _tampered(src: Path, dst: Path, change) -> Path:
    plan = json.loads(src.read_text())
    change(plan)
    dst.write_text(json.dumps(plan))
    return dst


def test_tampered_tilts_are_refused_by_check(tilted_plan, tmp_path, capsys):
    src = tilted_plan / "plan.json"

    def moved_mid_run(p):
        p["segments"][0]["knots"]["tilt_x_rad"][5] += 0.01

    def beyond_own_limit(p):
        p["phantom"]["tube_tilt_limit_rad"] = 1e-4

    def columns_without_poses(p):  # the tilt changed, base2phantom not: the body is elsewhere
        for seg in p["segments"]:
            seg["knots"]["tilt_y_rad"] = [v + 0.02 for v in seg["knots"]["tilt_y_rad"]]

    for name, change, words in (("moved", moved_mid_run, "changes at knot 5"),
                                ("limit", beyond_own_limit, "beyond the plan's own limit"),
                                ("poses", columns_without_poses, "base2phantom")):
        assert main(["check", str(_tampered(src, tmp_path / f"{name}.json", change))]) == 4, name
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (name, err)


def test_the_plan_says_how_to_set_the_tilt(tilted_plan):
    plan = load_plan(tilted_plan / "plan.json")
    text = tilt_instruction(plan)
    angle = math.degrees(float(tilt_angle_rad(*(plan.segments[0].knots[c][0] for c in ("tilt_x_rad", "tilt_y_rad")))))
    if angle > 0:
        assert text.startswith(f"tilt the tube {angle:.1f}° about the entry point") and "phantom direction" in text
    else:
        assert text == "keep the tube on the entry axis (no tilt)"


def _tilted_rig_plan(robot, tilt=(0.03, -0.04)):
    """The executor tests' small insertion + sweep plan, its tube tilted by ``tilt`` (rad)."""
    plan = make_plan(robot, kinds=("insertion", "sweep"), duration_s=1.0, depth_mm=(-73.3, -67.3))
    E = np.eye(4)
    for seg in plan.segments:
        n = len(seg.knots["t_s"])
        seg.knots["tilt_x_rad"], seg.knots["tilt_y_rad"] = np.full(n, tilt[0]), np.full(n, tilt[1])
    ins = plan.segments[0].knots
    ins["base2phantom"], ins["tip_mm"] = insertion_poses(ins, E, kinematics_for(robot))
    plan.phantom = {"entry2phantom": E.ravel().tolist(), "frame": "LPS", "tube_tilt_limit_rad": math.radians(5.0)}
    return plan


def test_the_rig_asks_for_the_tilt_first_and_refuses_it_unattended(tmp_path):
    """The rig has no tilt actuator: before anything moves the operator is told the plan's tilt
    and must confirm it; --yes cannot, so it is refused; 'q' there stops with nothing moved."""
    robot = load_robot()
    plan = _tilted_rig_plan(robot)
    with pytest.raises(ConfigError, match="cannot tilt it"):
        execute(plan, load_rig(), robot, "sim", yes=True)
    ex = Executor(plan, load_rig(), robot)
    assert ex.tilt_deg == pytest.approx(math.degrees(float(tilt_angle_rad(0.03, -0.04))))
    assert ex.describe()["tube_tilt"].startswith(f"tilt the tube {ex.tilt_deg:.1f}° about the entry point")
    with pytest.raises(ExecutionAborted, match="before setting the tube's tilt"):
        execute(plan, load_rig(), robot, "sim", log_path=tmp_path / "q.jsonl", prompt=lambda q: "q")
    recs = read_log(tmp_path / "q.jsonl")
    assert not [r for r in recs if r["event"] == "cycle"]
    asked = []
    s = execute(plan, load_rig(), robot, "sim", log_path=tmp_path / "ok.jsonl", prompt=lambda q: asked.append(q) or "")
    assert s["ok"] and asked[0].startswith(f"tilt the tube {ex.tilt_deg:.1f}°") and "lock it there" in asked[0]
    prompts = [r for r in read_log(tmp_path / "ok.jsonl") if r["event"] == "prompt"]
    assert prompts[0]["what"] == "tube_tilt" and prompts[0]["tilt_deg"] == pytest.approx(ex.tilt_deg, abs=1e-3)


def test_an_untilted_plan_asks_nothing_about_tilt():
    robot = load_robot()
    plan = make_plan(robot, kinds=("insertion", "sweep"), duration_s=1.0, depth_mm=(-73.3, -67.3))
    ex = Executor(plan, load_rig(), robot)
    assert ex.tilt_deg == 0.0 and "tube_tilt" not in ex.describe()


def test_the_patients_words_only_when_the_frame_is_known():
    """An STL says nothing of its frame (LIDC-IDRI 0066's, assumed LPS, is RAS by its provenance):
    then the operator gets the phantom-frame direction only, never a side that may be the wrong one."""
    plan = _tilted_rig_plan(load_robot(), tilt=(0.0, 0.05))  # the inner end leans towards +x
    assert "the patient's left" in tilt_instruction(plan)
    plan.phantom = {**plan.phantom, "frame": "RAS"}
    assert "the patient's right" in tilt_instruction(plan)
    del plan.phantom["frame"]
    text = tilt_instruction(plan)
    assert "patient" not in text and text.endswith("its inner end towards the phantom direction (+1.00, +0.00, +0.00)")


@pytest.mark.slow
@pytest.mark.timeout(1800)  # the push search over tilts takes minutes on a busy machine
def test_a_failed_push_says_which_final_pose_it_tried(tmp_path):
    """The tilt sweep's best design (±60°, 35 mm, 4 mm, tilt <= 10°) on the LUL of the Weibel
    phantom of seed 2: the final pose clears the wall, the push to it is not found. Whatever IPOPT
    does there, the outcome is a certified plan or a refusal that names the clear final pose it
    could not reach."""
    assert _final_words(FinalPose(66.94, 0.1, math.radians(-39.3), math.radians(36.0), 3, 0.0, 0.0)) == \
        "the final pose (base at 66.9 mm, bent 39.3° and 36.0°)"
    (design,) = designs(parse_vary(["bend_limit_deg=60", "outer_diameter_mm=4", "section_length_mm=35"]))
    mesh_path, _ = write_phantom(tmp_path / "bronchus_s002.stl", *generate_phantom(2, 3, anatomy="weibel"))
    phantom = load_phantom(mesh_path)
    target = resolve_target(phantom, "LUL")
    planner = InsertionPlanner(phantom, design.robot, insertion_settings(0.3, 10.0), routes=routes_for([target]))
    try:
        result = planner.plan(target)
    except InfeasibleError as e:
        # the NLP's failure, or the push search after it, inconclusive at its resolution: either way
        # the words name the clear final pose the optimiser could not reach
        assert e.reason in ("solver_failed", "tight_at_resolution")
        assert "the final pose (base at" in str(e) and "the tube tilted" in str(e) and "clears the wall" in str(e)
    else:
        assert result.certificate["ok"] and result.certificate["min_clearance_mm"] >= 0.3
