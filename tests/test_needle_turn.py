"""The needle's largest turn from the tube's axis against the closed form of two sections and
against the forward kinematics."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from planner.cli import main
from planner.model.kinematics import kinematics_for
from planner.model.needle_turn import max_needle_turn_rad, two_section_turn_rad
from planner.model.robot import DEFAULT_ROBOT_TOML
from planner.world.phantom import PHANTOM_DIR
from tests.test_design_levers import robot_with


@pytest.mark.parametrize("offset_deg", [0.0, 30.0, 90.0, 135.0, 180.0])
def test_two_sections_match_the_closed_form(offset_deg):
    robot = robot_with(offset_deg)
    l1, l2 = robot.bend_limits_rad
    expect = two_section_turn_rad(l1, l2, math.radians(offset_deg))
    assert max_needle_turn_rad(robot) == pytest.approx(expect, abs=1e-9)


def test_one_plane_adds_the_limits_and_perpendicular_planes_do_not():
    l1, l2 = math.radians(60), math.radians(60)
    assert two_section_turn_rad(l1, l2, 0.0) == pytest.approx(math.radians(120))
    assert math.degrees(two_section_turn_rad(l1, l2, math.pi / 2)) == pytest.approx(75.52, abs=0.01)


@pytest.mark.parametrize("offset_deg, sections", [(90.0, 2), (0.0, 2), (90.0, 3), (0.0, 3), (60.0, 3)])
def test_the_turn_is_the_forward_kinematics_at_its_maximiser(offset_deg, sections):
    # No bend within the limits turns the needle further than the answer, and a corner of the
    # limits (where the grid's maximum lies for these robots) attains it.
    robot = robot_with(offset_deg, sections)
    kin = kinematics_for(robot)
    limits = np.array(robot.bend_limits_rad)
    rng = np.random.default_rng(7)
    turns = []
    for theta in rng.uniform(-limits, limits, size=(200, sections)):
        z = kin.tip_pose(*theta)[:3, 2]
        turns.append(math.acos(float(np.clip(z[2], -1, 1))))
    corners = np.array(np.meshgrid(*[[-lim, lim] for lim in limits])).reshape(sections, -1).T
    best_corner = max(math.acos(float(np.clip(kin.tip_pose(*c)[2, 2], -1, 1))) for c in corners)
    answer = max_needle_turn_rad(robot)
    assert max(turns) <= answer + 1e-9
    assert best_corner == pytest.approx(answer, abs=1e-6)


@pytest.mark.parametrize("offset_deg, quoted", [(90.0, "41.4°"), (0.0, "60.0°")])
def test_a_refusal_quotes_the_turn_of_the_robots_own_planes(tmp_path, capsys, offset_deg, quoted):
    # The shipped default phantom's LMB turns 41° from the entry axis; no final pose of the
    # shipped ±30° robot clears its wall, whichever way its planes lie. The refusal says how far
    # this robot can turn the needle: 41.4° in perpendicular planes, 60° in one plane.
    text = (PHANTOM_DIR.parent / "planner" / "data" / DEFAULT_ROBOT_TOML).read_text()
    text = text.replace("section_plane_offset_deg = 90.0", f"section_plane_offset_deg = {offset_deg}")
    if offset_deg == 0.0:
        text = text.replace('plane = "xz"', 'plane = "yz"')
    robot = tmp_path / "robot.toml"
    robot.write_text(text)
    rc = main(["plan", "--target", "LMB", "--robot", str(robot), "--no-sweep", "--no-figures", "--json",
               "--out", str(tmp_path / "out")])
    error = json.loads(capsys.readouterr().out)["error"]
    assert rc != 0 and error["reason"] == "no_clear_pose"
    assert f"the two sections turn the needle at most {quoted}" in error["message"]
