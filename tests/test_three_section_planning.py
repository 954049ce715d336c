"""3-section robots planned by the insertion NLP (n bends a knot): a certified espin.plan/2 to RMB of
the default phantom that `espin check` and the executor's dry run accept; the oracle of a locked
third section (the 2-section robot with the same body plans the same motion); the refusal where
the NLP fails, which is no proof (the push search covers 2 sections only); and the sweep, refused
in one line."""

from __future__ import annotations

import copy
import json
import math
from importlib import resources

import numpy as np
import pytest
from conftest import rng

from planner.cli import main
from planner.core.errors import InfeasibleError
from planner.core.settings_file import read_toml
from planner.model.actuation import default_tick_maps
from planner.model.kinematics import kinematics_for
from planner.model.robot import load_robot, robot_from_dict
from planner.model.tendon_coupling import section_ticks
from planner.plan import FORMAT_3, load_plan
from planner.planning.insertion import InsertionPlanner, routes_for
from planner.problems.insertion import InsertionSettings
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom
from planner.world.targets import resolve_target

ROBOT3 = str(resources.files("planner").joinpath("data").joinpath("robot-3section.toml"))
RIG3 = str(resources.files("hw").joinpath("data").joinpath("rig-3section.toml"))
LOCKED_DEG = 1e-4
"""The bend limit of a third section that cannot bend, deg (a limit must be positive)."""


@pytest.fixture(scope="module")
def robot3():
    return load_robot(ROBOT3)


@pytest.fixture(scope="module")
def phantom():
    return load_phantom(DEFAULT_PHANTOM)


@pytest.fixture(scope="module")
def rmb_plan3(tmp_path_factory):
    """(exit code, plan.json) of `espin plan` to RMB with the 3-section robot, insertion only."""
    out = tmp_path_factory.mktemp("plan3")
    rc = main(["plan", "--phantom", str(DEFAULT_PHANTOM), "--target", "RMB", "--robot", ROBOT3, "--no-sweep",
               "--no-figures", "--json", "--out", str(out)])
    return rc, out / "plan.json"


def test_a_three_section_robot_plans_a_certified_insertion_to_rmb(rmb_plan3, robot3, phantom):
    rc, path = rmb_plan3
    assert rc == 0
    plan = load_plan(path)
    assert plan.format == FORMAT_3 and plan.n_sections == 3 and [s.kind for s in plan.segments] == ["insertion"]
    cert = plan.certificate
    assert cert["ok"] and cert["min_clearance_mm"] >= 0.3
    seg = plan.segments[0]
    k, th = seg.knots, seg.bends()  # (K, 3)
    st = InsertionSettings()
    assert np.all(np.abs(th) <= np.asarray(robot3.bend_limits_rad) + 1e-9)
    assert np.all(np.abs(th[0]) <= 1e-9)  # straight before it enters
    per_mm = np.abs(np.diff(th, axis=0)) / np.diff(k["depth_mm"])[:, None]
    assert per_mm.max() <= math.radians(st.max_bend_change_deg_per_mm) + 1e-7
    assert np.max(np.abs(th[:, 2])) > math.radians(1.0)  # the third section is used, not idle
    # The recorded tip is the kinematics' tip of the last configuration, on the target.
    tip = (k["base2phantom"][-1] @ kinematics_for(robot3).tip_pose(*th[-1]))[:3, 3]
    np.testing.assert_allclose(k["tip_mm"][-1], tip, atol=1e-9)
    goal = resolve_target(phantom, "RMB")
    assert np.linalg.norm(tip - goal.point_mm) <= st.tip_tolerance_mm + 1e-6
    ticks = section_ticks(robot3, default_tick_maps(robot3), th)
    assert np.array_equal(np.column_stack([k["ticks1"], k["ticks2"], k["ticks3"]]), ticks)


def test_espin_check_and_the_executors_dry_run_accept_the_plan(rmb_plan3, capsys):
    _, path = rmb_plan3
    capsys.readouterr()
    assert main(["check", str(path), "--robot", ROBOT3, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ok"] and out["digest"] == "ok"
    assert main(["execute", str(path), "--robot", ROBOT3, "--rig", RIG3, "--port", "sim", "--yes", "--dry-run"]) == 0
    printed = capsys.readouterr().out
    assert "plan fits" in printed and "nothing was sent" in printed


def _locked_and_equivalent():
    """(a 3-section robot whose third section cannot bend, the 2-section robot with the same body):
    the 2-section robot's straight needle is the third section's connector, arc and needle, and
    both needles are as thick as the body, so the two bodies are the same solid."""
    cfg3, _ = read_toml(ROBOT3, "planner", "robot.toml")
    cfg2, _ = read_toml(None, "planner", "robot.toml")
    body = cfg3["body"]
    locked = copy.deepcopy(cfg3)
    locked["sections"][2]["bend_limit_deg"] = LOCKED_DEG
    locked["body"]["needle_diameter_mm"] = body["outer_diameter_mm"]
    cfg2["body"]["needle_length_mm"] = (body["connector_length_mm"] + cfg3["sections"][2]["joints"] * body["joint_pitch_mm"]
                                        + body["needle_length_mm"])
    cfg2["body"]["needle_diameter_mm"] = body["outer_diameter_mm"]
    return robot_from_dict(locked, "locked third section"), robot_from_dict(cfg2, "2 sections, long needle")


def test_a_locked_third_section_plans_what_the_two_section_robot_plans(phantom):
    """Oracle: with the third section held straight the kinematics are the 2-section robot's with a
    longer needle (exactly), and the two insertion NLPs are the same problem up to the third
    section's tiny bends: the same certified motion to RMB."""
    locked, two = _locked_and_equivalent()
    assert locked.total_length_mm == pytest.approx(two.total_length_mm, abs=1e-12)
    k3, k2 = kinematics_for(locked), kinematics_for(two)
    for th in rng(31).uniform(-0.5, 0.5, (20, 2)):
        np.testing.assert_allclose(k3.tip(*th, 0.0)[0], k2.tip(*th)[0], atol=1e-9)
        np.testing.assert_allclose(k3.tip(*th, 0.0)[1], k2.tip(*th)[1], atol=1e-12)
    goal = resolve_target(phantom, "RMB")
    res = {}
    for robot in (locked, two):
        res[robot.n_sections] = InsertionPlanner(phantom, robot, routes=routes_for([goal])).plan(goal)
    a, b = res[3].segment.knots, res[2].segment.knots
    assert res[3].certificate["ok"] and res[2].certificate["ok"]
    assert np.max(np.abs(a["theta3_rad"])) <= math.radians(LOCKED_DEG) + 1e-9
    assert len(a["depth_mm"]) == len(b["depth_mm"])
    np.testing.assert_allclose(a["depth_mm"], b["depth_mm"], atol=1e-4)
    for c in ("roll_rad", "theta1_rad", "theta2_rad"):
        np.testing.assert_allclose(a[c], b[c], atol=1e-4)
    np.testing.assert_allclose(a["tip_mm"], b["tip_mm"], atol=1e-3)
    assert res[3].metrics["tip_error_mm"] <= 1.0 + 1e-6 and res[2].metrics["tip_error_mm"] <= 1.0 + 1e-6
    assert res[3].certificate["min_clearance_mm"] == pytest.approx(res[2].certificate["min_clearance_mm"], abs=1e-3)


def _refusal(phantom, robot, target: str, settings: InsertionSettings = InsertionSettings()) -> InfeasibleError:
    goal = resolve_target(phantom, target)
    with pytest.raises(InfeasibleError) as e:
        InsertionPlanner(phantom, robot, settings, routes=routes_for([goal])).plan(goal)
    return e.value


def _assert_unproven(e: InfeasibleError, nlp_reason: str) -> None:
    """A 3-section refusal: the optimiser's miss, which says no complete search was run, no proof."""
    assert e.reason == "solver_failed" and e.details["nlp_reason"] == nlp_reason and e.details["searched"] is False
    assert "refusal" not in e.details and "resolution" not in e.details  # no certificate of a search
    text = str(e)
    assert "\n" not in text and "no complete search was run" in text and "2-section robots only" in text
    assert "no proof" in text


def test_where_the_final_pose_has_no_clear_pose_a_three_section_refusal_is_no_proof(phantom, robot3):
    """LMB of the default phantom: the 2-section robot's refusal there is a proof (no_clear_pose,
    searched at 1°); the 3-section robot's is the optimiser's, and says so."""
    e = _refusal(phantom, robot3, "LMB")
    _assert_unproven(e, "no_clear_pose")
    assert "three sections turn the needle at most" in str(e)


def test_where_the_nlp_runs_out_of_iterations_a_three_section_refusal_is_no_proof(phantom, robot3):
    e = _refusal(phantom, robot3, "RMB", InsertionSettings(max_iter=1))
    _assert_unproven(e, "solver_failed")


def test_espin_plan_with_a_three_section_robot_writes_the_insertion_and_refuses_the_sweep(tmp_path, capsys):
    rc = main(["plan", "--phantom", str(DEFAULT_PHANTOM), "--target", "RMB", "--robot", ROBOT3, "--no-figures",
               "--out", str(tmp_path)])
    assert rc == 8
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the sweep plans 2-section robots" in err[0] and "--no-sweep" in err[0]
    plan = load_plan(tmp_path / "plan.json")
    assert [s.kind for s in plan.segments] == ["insertion"] and plan.certificate["ok"]


def test_a_batch_counts_a_three_section_miss_as_unproven(tmp_path):
    """`espin batch` with the 3-section robot: RMB reached with its sweep refused ('sections'), LMB
    an optimiser's miss (solver_failed, no refusal certificate in its item file), and the report
    says that solver_failed is no proof."""
    import shutil

    from planner.batch.jobs import BatchSettings
    from planner.batch.report import REASON_TEXT
    from planner.batch.run import RunOptions, run_batch
    src = tmp_path / "in"
    src.mkdir()
    for suffix in (".stl", ".json"):
        shutil.copy(DEFAULT_PHANTOM.with_suffix(suffix), src)
    res = run_batch(src, tmp_path / "out", BatchSettings(targets=("RMB", "LMB")),
                    RunOptions(workers=1, progress=False, robot_toml=ROBOT3))
    rows = {r["target"]: r for r in res.rows}
    assert rows["RMB"]["reachable"] and rows["RMB"]["sweep_reason"] == "sections"
    lmb = rows["LMB"]
    assert not lmb["reachable"] and lmb["reason"] == "solver_failed" and "no complete search was run" in lmb["message"]
    item = json.loads((tmp_path / "out" / "items" / DEFAULT_PHANTOM.name / "LMB.json").read_text())
    assert "refusal" not in item["row"]
    assert "not a proof" in REASON_TEXT["solver_failed"]
    assert "| solver_failed | 1 |" in (tmp_path / "out" / "report.md").read_text()
