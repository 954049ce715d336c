"""Robot model: loading, validation errors, derived geometry, tick mapping."""

from __future__ import annotations

import math
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.core.errors import ConfigError
from planner.model.actuation import (
    TickMap,
    bend_rate_limit_rad_s,
    motor_angle_rad,
    tendon_displacement_mm,
)
from planner.model.robot import load_robot

DEFAULT_TOML = resources.files("planner").joinpath("data").joinpath("robot.toml").read_text()


def test_defaults_match_the_paper(robot):
    assert robot.segments == 13
    assert robot.outer_diameter_mm == 5.0 and robot.lumen_diameter_mm >= 1.2
    assert robot.joint_pitch_mm == 3.5 and robot.N == 0.60
    assert robot.contact_distance_mm == pytest.approx(2.1)  # S = N * L, Sec. II-B
    assert robot.body_length_mm == pytest.approx(69.3)  # Sec. II-A
    assert robot.needle_length_mm == 3.0
    assert [s.plane for s in robot.sections] == ["yz", "xz"]
    assert all(math.degrees(s.bend_limit_rad) == pytest.approx(30.0) for s in robot.sections)
    assert math.degrees(robot.joint_limit_rad) == pytest.approx(45.0)


def test_segment_origins_are_ordered_and_end_at_the_body_tip(robot):
    s = robot.segment_arclengths_mm()
    assert len(s) == 13
    assert np.all(np.diff(s) > 0)
    assert s[-1] == pytest.approx(robot.body_length_mm)


def _write(tmp_path, text):
    p = tmp_path / "robot.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "old,new,needle",
    [
        ("outer_diameter_mm = 5.0", "outer_diameter_mm = -1", "body.outer_diameter_mm"),
        ("N = 0.60", "N = 'abc'", "joint.N"),
        ("tendon_radius_mm = 1.8", "tendon_radius_mm = 0", "actuation.tendon_radius_mm"),
        ("bend_limit_deg = 30.0", "bend_limit_deg = 400.0", "bend_limit_deg"),
        ("segments = 13", "segments = 12", "segments"),
        ("wheel_radius_mm = 6.0", "# removed", "actuation.wheel_radius_mm"),
    ],
)
def test_bad_values_give_one_line_errors_naming_the_key(tmp_path, old, new, needle):
    assert old in DEFAULT_TOML
    p = _write(tmp_path, DEFAULT_TOML.replace(old, new, 1))
    with pytest.raises(ConfigError) as e:
        load_robot(p)
    msg = str(e.value)
    assert needle in msg and "\n" not in msg


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_robot(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_robot(_write(tmp_path, "this is = = not toml"))


def test_hash_changes_with_parameters_not_formatting(tmp_path, robot):
    same = load_robot(_write(tmp_path, "# a comment\n" + DEFAULT_TOML))
    assert same.sha256 == robot.sha256
    other = load_robot(_write(tmp_path, DEFAULT_TOML.replace("tendon_radius_mm = 1.8", "tendon_radius_mm = 1.7")))
    assert other.sha256 != robot.sha256


def test_tendon_and_motor_mapping(robot):
    theta = np.radians(30.0)
    # A tendon at radius r is pulled by r * theta; the wheel turns by that arc over its radius.
    assert tendon_displacement_mm(robot, theta) == pytest.approx(robot.tendon_radius_mm * theta)
    assert motor_angle_rad(robot, theta) * robot.wheel_radius_mm == pytest.approx(robot.tendon_radius_mm * theta)
    assert bend_rate_limit_rad_s(robot) == pytest.approx(55 * 2 * math.pi / 60 * 6.0 / 1.8)


def test_tick_resolution_matches_the_gear(robot):
    tm = TickMap.for_robot(robot)
    # One tick turns the wheel by 2 pi / 4096; the bend is that times r_w / r_t.
    assert tm.bend_per_tick_rad == pytest.approx(2 * math.pi / 4096 * robot.wheel_radius_mm / robot.tendon_radius_mm)


@settings(max_examples=200, deadline=None)
@given(
    theta=st.floats(-0.6, 0.6),
    zero=st.integers(0, 4095),
    direction=st.sampled_from([1, -1]),
    gain=st.floats(0.5, 2.0),
)
def test_ticks_round_trip_within_half_a_tick(theta, zero, direction, gain):
    robot = load_robot()
    tm = TickMap.for_robot(robot, zero_ticks=zero, direction=direction, gain=gain)
    ticks = tm.to_ticks(theta)
    assert ticks.dtype == np.int64
    assert abs(tm.to_bend(ticks) - theta) <= 0.5 * tm.bend_per_tick_rad + 1e-12
    # Quantising twice changes nothing.
    assert tm.quantise(tm.quantise(theta)) == pytest.approx(tm.quantise(theta), abs=1e-12)
    # Direction: positive bend moves ticks in the direction's sign.
    if abs(theta) > tm.bend_per_tick_rad:
        assert np.sign(ticks - zero) == direction * np.sign(theta)


def test_tickmap_rejects_bad_direction():
    with pytest.raises(ConfigError):
        TickMap(ticks_per_rad=100.0, direction=0)


def test_cli_info_json_contract():
    out = subprocess.run([sys.executable, "-m", "planner.cli", "robot", "info", "--json"], capture_output=True, text=True, check=True)
    import json

    d = json.loads(out.stdout)
    for key in ("segments", "outer_diameter_mm", "lumen_diameter_mm", "base_length_mm", "connector_length_mm",
                "needle_length_mm", "total_length_mm", "sections"):
        assert key in d
    assert d["total_length_mm"] == pytest.approx(d["base_length_mm"] + d["connector_length_mm"] + d["needle_length_mm"]
                                                 + sum(s["arc_length_mm"] for s in d["sections"]))
    assert [s["plane"] for s in d["sections"]] == ["yz", "xz"]
    assert set(d["sections"][0]) >= {"name", "joints", "arc_length_mm", "plane", "bend_limit_deg"}


def test_cli_bad_robot_file_is_one_line_and_nonzero(tmp_path):
    out = subprocess.run([sys.executable, "-m", "planner.cli", "robot", "info", "--robot", str(tmp_path / "x.toml")],
                         capture_output=True, text=True)
    assert out.returncode == 2
    assert out.stderr.count("\n") == 1 and "not found" in out.stderr and "Traceback" not in out.stderr
