"""`espin plan` / `espin check` end to end on lumen meshes with known geometry, real FCL."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from lumens import bent_lumen, straight_lumen

from planner.cli import main
from planner.plan import load_plan, plan_schema, save_plan


def _write_phantom(lumen, path):
    lumen.mesh.export(path)
    o, ax = lumen.entry2phantom[:3, 3], lumen.entry2phantom[:3, 2]
    path.with_suffix(".json").write_text(json.dumps({"units": "mm", "entry": {"origin_mm": o.tolist(), "axis": ax.tolist()}}))
    return path


@pytest.fixture(scope="module")
def straight_plan(tmp_path_factory):
    d = tmp_path_factory.mktemp("straight")
    mesh = _write_phantom(straight_lumen(radius_mm=8.0, length_mm=200.0), d / "tube.stl")
    out = d / "out"
    assert main(["plan", "--phantom", str(mesh), "--target", "0,0,150", "--out", str(out), "--no-figures", "--json",
                 "--no-sweep"]) == 0
    return mesh, out / "plan.json"


def test_straight_tube_plan_is_straight_with_the_exact_clearance(straight_plan, robot):
    mesh, plan_path = straight_plan
    plan = load_plan(plan_path)
    ins = plan.segment("insertion")
    assert plan.certificate["ok"] is True
    assert np.max(np.abs(ins.knots["theta1_rad"])) < math.radians(0.5)
    assert np.max(np.abs(ins.knots["theta2_rad"])) < math.radians(0.5)
    # Closed form: lumen radius - body radius, less the 128-gon's facet sagitta.
    sagitta = 8.0 * (1 - math.cos(math.pi / 128))
    assert plan.certificate["min_clearance_mm"] == pytest.approx(8.0 - robot.radius_mm - sagitta, abs=0.02)
    assert np.linalg.norm(ins.knots["tip_mm"][-1] - [0, 0, 150]) <= 1.0 + 1e-6
    # Knots about every 1 mm of depth, times increasing, ticks at the straight zero.
    assert np.all(np.diff(ins.knots["depth_mm"]) <= 1.0 + 1e-9)
    assert np.all(np.diff(ins.knots["t_s"]) > 0)
    assert set(np.unique(ins.knots["ticks1"])) <= {2047, 2048, 2049}


def test_plan_file_round_trip_and_schema(straight_plan, tmp_path):
    import jsonschema

    _, plan_path = straight_plan
    d = json.loads(plan_path.read_text())
    jsonschema.Draft202012Validator(plan_schema()).validate(d)
    assert d["format"] == "espin.plan/1"
    for col in ("t_s", "depth_mm", "roll_rad", "theta1_rad", "theta2_rad", "ticks1", "ticks2", "tip_mm", "base2phantom"):
        assert len(d["segments"][0]["knots"][col]) == len(d["segments"][0]["knots"]["t_s"])
    assert len(d["segments"][0]["knots"]["base2phantom"][0]) == 16
    plan = load_plan(plan_path)
    again = save_plan(plan, tmp_path / "again.json")
    assert json.loads(again.read_text())["segments"] == d["segments"]


def test_check_passes_an_honest_plan(straight_plan, capsys):
    _, plan_path = straight_plan
    assert main(["check", str(plan_path)]) == 0
    assert "ok" in capsys.readouterr().out


def test_check_catches_a_corrupted_plan(straight_plan, tmp_path):
    """A plan edited after certification (a bend that drives the tip into the
    wall, with its ticks and tips made consistent) must fail the independent check."""
    from planner.model.actuation import TickMap
    from planner.model.kinematics import kinematics_for
    from planner.model.robot import load_robot

    _, plan_path = straight_plan
    d = json.loads(plan_path.read_text())
    k = d["segments"][0]["knots"]
    n = len(k["t_s"])
    bend = np.linspace(0, math.radians(30), n)
    k["theta1_rad"] = bend.tolist()
    tm = TickMap(**d["calibration"]["section1"])
    k["ticks1"] = [int(t) for t in tm.to_ticks(bend)]
    kin = kinematics_for(load_robot())
    B = np.asarray(k["base2phantom"]).reshape(-1, 4, 4)
    k["tip_mm"] = [(Bk @ np.append(kin.tip(a, b)[0], 1))[:3].tolist() for Bk, a, b in zip(B, bend, k["theta2_rad"])]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))
    r = subprocess.run([sys.executable, "-m", "planner.cli", "check", str(bad)], capture_output=True, text=True)
    assert r.returncode == 6
    assert "clearance" in r.stdout and "Traceback" not in r.stderr


def test_bent_tube_plan_bends_and_is_certified(tmp_path, robot):
    lumen = bent_lumen(radius_mm=7.0, straight_mm=110.0, bend_radius_mm=60.0, bend_deg=25.0, tail_mm=50.0)
    mesh = _write_phantom(lumen, tmp_path / "bent.stl")
    goal = lumen.centreline_mm[-20]
    out = tmp_path / "out"
    assert main(["plan", "--phantom", str(mesh), "--target", ",".join(f"{v:.3f}" for v in goal),
                 "--out", str(out), "--no-figures"]) == 0
    plan = load_plan(out / "plan.json")
    ins = plan.segment("insertion")
    assert plan.certificate["ok"] and plan.certificate["min_clearance_mm"] >= 0.3
    assert max(np.max(np.abs(ins.knots["theta1_rad"])), np.max(np.abs(ins.knots["theta2_rad"]))) > math.radians(5)
    assert np.linalg.norm(ins.knots["tip_mm"][-1] - goal) <= 1.0 + 1e-6
    # The sweep follows from the insertion's final pose: depth and roll held, bends within limits.
    sw = plan.segment("sweep")
    assert sw is not None and len(sw) > 2
    np.testing.assert_allclose(sw.knots["depth_mm"], ins.knots["depth_mm"][-1])
    np.testing.assert_allclose(sw.knots["roll_rad"], ins.knots["roll_rad"][-1])
    assert np.all(np.abs(sw.knots["theta1_rad"]) <= robot.bend_limits_rad[0] + 1e-9)
    assert plan.certificate["min_clearance_mm"] == pytest.approx(
        min(plan.certificate["by_segment"]["insertion"]["min_clearance_mm"], plan.certificate["by_segment"]["sweep"]["min_clearance_mm"]))
    for key in ("coverage", "uniformity_cv", "overspray", "tracking_rms_mm"):
        assert key in plan.metrics


def test_unreachable_target_is_one_line_with_reason(tmp_path):
    lumen = straight_lumen(radius_mm=8.0, length_mm=200.0)
    mesh = _write_phantom(lumen, tmp_path / "tube.stl")
    # A point beyond the closed far end of the lumen: no pose reaches it without piercing the cap,
    # and the true reason is that it lies outside the airway (the far cap is at z = 200 mm).
    r = subprocess.run([sys.executable, "-m", "planner.cli", "plan", "--phantom", str(mesh), "--target", "0,0,260",
                        "--out", str(tmp_path / "o"), "--json"], capture_output=True, text=True)
    assert r.returncode == 5
    err = json.loads(r.stdout.strip().splitlines()[-1])["error"]
    assert err["reason"] == "outside_airway" and err["distance_mm"] == pytest.approx(60.0, abs=0.5)
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "o" / "plan.json").exists()


@pytest.mark.parametrize("edit, words", [
    ("nan", "theta1_rad[3] is not a number"),
    ("ticks", "ticks1[0] = 4112 is outside 0..4095"),
])
def test_a_broken_plan_file_is_a_plan_file_error_not_a_certification_failure(straight_plan, tmp_path, edit, words):
    """A plan whose numbers cannot be run (a NaN bend; ticks beyond the servo's 0..4095 through an
    edited calibration) is a bad plan file: exit 4 with the field named, not exit 6."""
    _, plan_path = straight_plan
    d = json.loads(plan_path.read_text())
    k = d["segments"][0]["knots"]
    if edit == "nan":
        k["theta1_rad"][3] = float("nan")
    else:
        d["calibration"]["section1"]["zero_ticks"] += 4112 - k["ticks1"][0]
        k["ticks1"] = [t + 4112 - k["ticks1"][0] for t in k["ticks1"]]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(d))  # json writes NaN literally, as a careless script would
    r = subprocess.run([sys.executable, "-m", "planner.cli", "check", str(bad)], capture_output=True, text=True)
    assert r.returncode == 4, r.stderr
    assert words in r.stderr and r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
