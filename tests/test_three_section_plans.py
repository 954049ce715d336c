"""A 3-section robot's plans (espin.plan/2): the file format, `espin check` re-certifying one in a
phantom, and `espin execute` streaming three section goals to an emulator on a pseudo-terminal;
the 2-section plans stay espin.plan/1."""

from __future__ import annotations

import json
import math
from importlib import resources

import numpy as np
import pytest
from hw_runs import clean_run, emulator_rig
from test_hw_plans import make_plan

from hw.bus.bus import Bus
from hw.emulator.emulator import Emulator
from hw.rig.rig import load_rig
from hw.run.executor import Executor, execute
from hw.run.runlog import read_log
from hw.run.setpoints import check_plan_for_rig
from planner.cli import main
from planner.core.errors import ConfigError, PlanFileError
from planner.model.actuation import default_tick_maps
from planner.model.kinematics import entry_frame, kinematics_for
from planner.model.limits import insertion_poses
from planner.model.robot import load_robot
from planner.model.tendon_coupling import section_ticks
from planner.plan import (
    FORMAT,
    FORMAT_3,
    Plan,
    Segment,
    load_plan,
    robot_block,
    save_plan,
    seal,
    validate_plan_dict,
)
from planner.world.clearance.certify import certify_motion
from planner.world.clearance.collision import CollisionModel
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom

ROBOT3 = str(resources.files("planner").joinpath("data").joinpath("robot-3section.toml"))
RIG3 = str(resources.files("hw").joinpath("data").joinpath("rig-3section.toml"))


@pytest.fixture(scope="module")
def robot3():
    return load_robot(ROBOT3)


def knots3(robot, kind: str, t, depth, amp_rad: float, E=np.eye(4)) -> dict:
    """Knot columns of one segment: the three sections bend along sin, (1 - cos)/2 and -sin/2 of
    ``amp_rad`` over the segment, ticks from the nominal maps of the coupled tendons."""
    ph = 2 * np.pi * (t - t[0]) / (t[-1] - t[0])
    th = [amp_rad * np.sin(ph), amp_rad * (1 - np.cos(ph)) / 2, -amp_rad * np.sin(ph) / 2]
    ticks = section_ticks(robot, default_tick_maps(robot), np.column_stack(th))  # ticks3 winds theta3 - theta1
    kn = {"t_s": t, "depth_mm": depth, "roll_rad": np.zeros(len(t)),
          **{f"theta{k + 1}_rad": th[k] for k in range(3)}, **{f"ticks{k + 1}": ticks[:, k] for k in range(3)}}
    if kind == "insertion":
        kn["base2phantom"], kn["tip_mm"] = insertion_poses(kn, E, kinematics_for(robot))
    else:
        kn["footprint_mm"] = np.zeros((len(t), 2))
    return kn


def bench_plan3(robot, duration_s: float = 0.3, knots: int = 21, kinds=("sweep",), depth_mm=(0.0, 20.0)) -> Plan:
    """A certified bench plan of the 3-section robot (segments of ``kinds``, an insertion from
    ``depth_mm[0]`` to ``depth_mm[1]``, a sweep there), its peak bend rate 60 deg/s (the rig allows 90)."""
    t = np.linspace(0.0, duration_s, knots)
    amp = math.radians(60.0) * duration_s / (2 * np.pi)
    segs = [Segment(kind, knots3(robot, kind, t, np.linspace(*depth_mm, knots) if kind == "insertion"
                                 else np.full(knots, depth_mm[1]), amp)) for kind in kinds]
    cal = {f"section{k + 1}": m.to_dict() for k, m in enumerate(default_tick_maps(robot))}
    return Plan(robot=robot_block(robot), target={"name": "test"}, segments=segs,
                certificate={"ok": True, "checker": "test", "min_clearance_mm": 1.0, "samples": knots * len(kinds)},
                bench={"standoff_mm": 120.0}, calibration=cal)


# ---- the file format ---------------------------------------------------------------------------
def test_a_three_section_plan_is_espin_plan_2_and_reads_back(robot3, tmp_path):
    plan = bench_plan3(robot3)
    d = plan.to_dict()
    assert d["format"] == FORMAT_3 == "espin.plan/2" and plan.n_sections == 3
    assert {"theta3_rad", "ticks3"} <= set(d["segments"][0]["knots"]) and "section3" in d["calibration"]
    back = load_plan(save_plan(seal(plan), tmp_path / "p.json"))
    assert back.n_sections == 3 and np.array_equal(back.segments[0].knots["ticks3"], plan.segments[0].knots["ticks3"])
    assert back.segments[0].bends().shape == (21, 3)


def test_a_two_section_plan_stays_espin_plan_1(robot):
    d = make_plan(robot).to_dict()
    assert d["format"] == FORMAT == "espin.plan/1"
    assert not {"theta3_rad", "ticks3"} & set(d["segments"][0]["knots"])


def test_the_format_and_the_columns_must_agree(robot, robot3):
    two, three = make_plan(robot).to_dict(), bench_plan3(robot3).to_dict()
    with pytest.raises(PlanFileError, match="espin.plan/2"):
        validate_plan_dict({**two, "format": FORMAT_3})  # /2 without a third section
    with pytest.raises(PlanFileError, match="espin.plan/1"):
        validate_plan_dict({**three, "format": FORMAT})  # /1 with one
    with pytest.raises(PlanFileError, match="lacks knot columns \\['ticks3'\\]"):
        Segment("sweep", {k: v for k, v in bench_plan3(robot3).segments[0].knots.items() if k != "ticks3"})
    with pytest.raises(PlanFileError, match="disagree on the bending sections"):
        Plan(robot={}, target={}, segments=[make_plan(robot).segments[0], bench_plan3(robot3).segments[0]],
             certificate={})


# ---- espin check --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def phantom_plan3(robot3, tmp_path_factory):
    """A sealed espin.plan/2 in the shipped default phantom: the straight 3-section robot pushed
    20 mm down the trachea from 100 mm behind the entry while all three sections bend a little,
    certified here with the exact checker."""
    phantom = load_phantom(DEFAULT_PHANTOM)
    E = entry_frame(phantom.entry.origin_mm, phantom.entry.axis)
    K = 21
    t = np.linspace(0.0, 4.0, K)
    kn = knots3(robot3, "insertion", t, np.linspace(-100.0, -80.0, K), math.radians(2.0), E)
    Q = np.column_stack([kn["depth_mm"], kn["roll_rad"], kn["theta1_rad"], kn["theta2_rad"], kn["theta3_rad"]])
    cert = certify_motion(CollisionModel.from_phantom(phantom), kinematics_for(robot3), Q, E, margin_mm=0.3)
    assert cert.ok
    plan = Plan(robot=robot_block(robot3), target={"name": "test"}, segments=[Segment("insertion", kn)],
                certificate={**cert.to_dict(), "margin_mm": 0.3},
                phantom={"path": str(DEFAULT_PHANTOM), "path_abs": str(DEFAULT_PHANTOM.absolute()),
                         "sha256": phantom.sha256, "units": phantom.units, "entry2phantom": E.ravel().tolist()})
    path = tmp_path_factory.mktemp("plan3") / "plan.json"
    save_plan(seal(plan), path)
    return path, cert


def test_check_recertifies_a_three_section_plan_against_its_robot(phantom_plan3, capsys):
    path, cert = phantom_plan3
    assert main(["check", str(path), "--robot", ROBOT3, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and out["digest"] == "ok"
    assert out["certificate"]["min_clearance_mm"] == pytest.approx(cert.min_clearance_mm, abs=1e-9)
    assert out["segments"][0]["samples"] == cert.samples


def test_check_refuses_a_three_section_plan_against_the_two_section_robot(phantom_plan3, capsys):
    path, _ = phantom_plan3
    assert main(["check", str(path)]) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robot hash differs" in err[0]
    assert main(["check", str(path), "--json"]) == 4
    out = json.loads(capsys.readouterr().out)
    assert any("drives 3 bending sections but the robot model" in f for f in out["plan_file_findings"])


# ---- espin execute ------------------------------------------------------------------------------
def test_the_three_section_rig_matches_its_robot(robot3):
    rig = load_rig(RIG3)
    rig.check_robot(robot3)
    assert rig.ids == [1, 2, 4] and rig.bus_ids()[:4] == [1, 2, 4, 3] and len(rig.tick_maps(robot3)) == 3
    with pytest.raises(ConfigError, match="2 section servos but the robot model .* has 3") as e:
        load_rig().check_robot(robot3)
    assert "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="calibrated for robot"):
        check_plan_for_rig(seal(bench_plan3(robot3)), load_rig(), robot3)


def test_execute_streams_three_goals_to_an_emulator_on_a_pty(robot3, tmp_path):
    """The executor on the /dev/pts/N of an emulator of servos 1, 2 and 4 (the third section's):
    every cycle sends three goals, and each servo ends on its section's last goal."""
    rig = emulator_rig().with_changes(**{k: getattr(load_rig(RIG3), k) for k in ("robot_sha256", "servos")})
    plan = seal(bench_plan3(robot3, duration_s=0.2))
    log = tmp_path / "l.jsonl"
    seen = {}

    def once():
        with Emulator(1, ids=(1, 2, 4)) as emu, Bus(emu.port, 1_000_000, 1, timeout_s=rig.timeout_s) as bus:
            seen["emu"] = emu
            ex = Executor(plan, rig, robot3, yes=True, log_path=log, segments=("sweep",))
            ex.emulator = emu
            return ex.run(bus)

    s = clean_run(once, log, rig.timeout_s, "a 3-section executor run on an emulator's pty")
    assert s["ok"] and s["reason"] == "completed"
    cyc = [r for r in read_log(log) if r["event"] == "cycle" and r["phase"] == "sweep"]
    assert cyc and all(len(r["sent"]) == 3 for r in cyc)
    maps = rig.tick_maps(robot3)
    th = plan.segments[0].bends()[-1]
    last = [int(maps[0].to_ticks(th[0])), int(maps[1].to_ticks(th[1])), int(maps[2].to_ticks(th[2] - th[0]))]
    assert cyc[-1]["sent"] == last  # section 3's tendons run through section 1's plane the other way round
    emu = seen["emu"]
    for servo, goal in zip(rig.servos, last, strict=True):
        goals = [g for _, g in emu.servos[servo.id].goal_log]
        assert goals and goals[-1] == goal and emu.servos[servo.id].rejected_goals == []


def test_espin_execute_runs_a_three_section_plan_file_in_sim(robot3, tmp_path, capsys):
    path = save_plan(seal(bench_plan3(robot3)), tmp_path / "plan.json")
    log = tmp_path / "run.jsonl"
    argv = ["execute", str(path), "--robot", ROBOT3, "--rig", RIG3, "--port", "sim", "--yes", "--log", str(log), "--json"]
    rc = main(argv)
    out, _ = capsys.readouterr()
    if rc == 7:  # a busy machine's stalled in-process emulator: once more (tests/hw_runs.py)
        rc = main(argv)
        out, _ = capsys.readouterr()
    assert rc == 0 and json.loads(out)["ok"]
    cyc = [r for r in read_log(log) if r["event"] == "cycle"]
    assert cyc and all(len(r["sent"]) == 3 for r in cyc)
    assert main(["execute", str(path), "--port", "sim", "--yes", "--dry-run"]) == 2  # the shipped 2-section robot and rig
    assert "calibrated for robot" in capsys.readouterr().err


def test_the_stage_pushes_a_three_section_insertion_and_retracts_it(robot3, tmp_path):
    """Insertion (the stage pushes the tube 6 mm, the bends follow), sweep and retraction of a
    3-section plan in sim: the stage's axis comes after the three sections', and every servo ends
    where the retraction ends (the insertion's start)."""
    rig = emulator_rig().with_changes(**{k: getattr(load_rig(RIG3), k) for k in ("robot_sha256", "servos")})
    plan = seal(bench_plan3(robot3, duration_s=1.0, kinds=("insertion", "sweep"), depth_mm=(-73.3, -67.3)))
    log = tmp_path / "stage.jsonl"
    seen = {}
    s = clean_run(lambda: execute(plan, rig, robot3, "sim", yes=True, log_path=log, emulator_hook=lambda e: seen.update(emu=e)),
                  log, rig.timeout_s, "a 3-section stage run")
    assert s["ok"] and s["reason"] == "completed"
    recs = read_log(log)
    phases = {r["phase"] for r in recs if r["event"] == "cycle"}
    assert {"insertion", "sweep", "retraction"} <= phases
    ins = [r for r in recs if r["event"] == "cycle" and r["phase"] == "insertion"]
    assert all(len(r["sent"]) == 4 for r in ins)  # three sections and the stage
    assert max(r["goal_mm"] for r in ins) == pytest.approx(6.0, abs=1e-3)
    emu = seen["emu"]
    start = section_ticks(robot3, rig.tick_maps(robot3), plan.segments[0].bends()[:1])[0]
    for servo, goal in zip(rig.servos, start, strict=True):
        assert emu.servos[servo.id].goal_log[-1][1] == goal
    assert emu.servos[rig.stage.id].goal_log[-1][1] == int(rig.stage.ticks(0.0))


def test_the_viewer_draws_a_three_section_plan_where_it_records_the_tips(robot3, phantom_plan3):
    from planner.figures.view3d import motion, needle_tips
    plan = load_plan(phantom_plan3[0])
    Q, tilt, labels = motion(plan)
    assert Q.shape == (21, 5) and len(labels) == 21
    tips, _ = needle_tips(kinematics_for(robot3), Q, np.asarray(plan.phantom["entry2phantom"]).reshape(4, 4), tilt)
    np.testing.assert_allclose(tips, plan.segments[0].knots["tip_mm"], atol=1e-9)


def test_the_third_servos_range_holds_both_bends_it_winds(robot3):
    """Section 3's servo winds theta3 - theta1: bending sections 1 and 3 to opposite limits
    (+-30 deg each) stays inside its rig range, and one tick beyond that would not."""
    rig = load_rig(RIG3)
    lim = robot3.sections[0].bend_limit_rad
    worst = section_ticks(robot3, rig.tick_maps(robot3), np.array([[lim, 0.0, -lim], [-lim, 0.0, lim]]))[:, 2]
    s3 = rig.servos[2]
    assert s3.min_ticks <= worst.min() and worst.max() <= s3.max_ticks
    assert worst.min() - s3.min_ticks <= 2 and s3.max_ticks - worst.max() <= 2  # the same 2-tick margin as the others
