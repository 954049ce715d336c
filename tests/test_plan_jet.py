"""The plan's jet column: optional, boolean, its kind's default when absent (plans without it
read unchanged), checked by the one motion checker, written by the sweep planner."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_hw_plans import make_plan

from planner.core.errors import PlanFileError
from planner.model.limits import check_plan_motion, motion_findings
from planner.plan import JET_DEFAULT, load_plan, save_plan


def test_a_plan_without_the_column_has_the_kinds_default(robot, tmp_path):
    plan = make_plan(robot, kinds=("insertion", "sweep"))
    assert "jet" not in plan.segments[0].knots and "jet" not in plan.segments[1].knots
    p = save_plan(plan, tmp_path / "old.json")
    again = load_plan(p)
    assert not again.segment("insertion").jet.any() and again.segment("sweep").jet.all()
    assert JET_DEFAULT == {"insertion": False, "sweep": True}
    assert "jet" not in json.loads(p.read_text())["segments"][1]["knots"]  # nothing added on the way


def test_the_column_round_trips_as_booleans(robot, tmp_path):
    plan = make_plan(robot)
    seg = plan.segments[0]
    jet = np.zeros(len(seg), bool)
    jet[5:] = True
    seg.knots["jet"] = jet
    d = json.loads(save_plan(plan, tmp_path / "p.json").read_text())
    assert d["segments"][0]["knots"]["jet"] == [bool(x) for x in jet]
    back = load_plan(tmp_path / "p.json").segments[0]
    assert back.jet.dtype == bool and np.array_equal(back.jet, jet)


def test_the_schema_refuses_a_non_boolean_jet(robot, tmp_path):
    plan = make_plan(robot)
    d = plan.to_dict()
    d["segments"][0]["knots"]["jet"] = [1] * len(plan.segments[0])
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(d))
    with pytest.raises(PlanFileError, match="jet"):
        load_plan(p)


def test_the_jet_on_during_an_insertion_is_refused(robot):
    plan = make_plan(robot, kinds=("insertion",))
    plan.segments[0].knots["jet"] = np.ones(len(plan.segments[0]), bool)
    assert any("insertion jet[0] is on" in f for f in motion_findings(plan, robot))
    with pytest.raises(PlanFileError, match="high voltage may be on only during a sweep"):
        check_plan_motion(plan, robot)


def test_a_depth_beyond_the_stage_travel_is_refused(robot):
    plan = make_plan(robot, kinds=("insertion",), depth_mm=(0.0, 20.0))
    assert motion_findings(plan, robot, depth_range_mm=(0.0, 20.0)) == []
    with pytest.raises(PlanFileError, match=r"depth_mm\[\d+\] = 1[0-9]\.\d mm is beyond the insertion stage's travel"):
        check_plan_motion(plan, robot, depth_range_mm=(-5.0, 15.0))
