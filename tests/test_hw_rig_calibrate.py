"""rig.toml validation and round trip; the calibration fit against known synthetic rigs."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import tomllib
from conftest import rng

from hw.calibrate import (
    approach_signs,
    calibrated_rig,
    fit_section,
    parse_pair_line,
    read_pairs_csv,
)
from hw.rig import load_rig, rig_from_dict, rig_to_toml, save_rig
from hw.setpoints import compensate_backlash
from planner.cli import main
from planner.core.errors import ConfigError


def test_shipped_rig_is_for_the_shipped_robot(robot):
    rig = load_rig()
    rig.check_robot(robot)
    assert rig.ids == [1, 2] and rig.baud == 1_000_000 and rig.protocol == 1
    # the tick limits cover the robot's bend limits (and no more than a few ticks beyond)
    for k, s in enumerate(rig.servos):
        m = rig.tick_map(robot, k)
        lim = robot.sections[k].bend_limit_rad
        assert s.min_ticks <= m.to_ticks(-lim) and m.to_ticks(lim) <= s.max_ticks
        assert m.to_ticks(lim) - s.max_ticks > -5


def test_rig_toml_round_trip(tmp_path):
    base = load_rig()
    rig = base.with_changes(stage=replace(base.stage, id=5, mm_per_rev=8.0, max_mm=50.0),
                            hv=replace(base.hv, mode="output", pin=4), torque_off_on_abort=True)
    p = save_rig(rig, tmp_path / "r.toml", header="test")
    again = load_rig(p)
    assert again == rig


@pytest.mark.parametrize("path,value,needle", [
    (("bus", "protocol"), 3, "bus.protocol = 3"),
    (("limits", "tracking_tolerance_ticks"), 0, "tracking_tolerance_ticks"),
    (("limits", "max_bend_rate_deg_s"), "fast", "must be a number"),
    (("servos", 0, "direction"), 2, "direction = 2"),
    (("servos", 1, "id"), 1, "both servos have id 1"),
    (("servos", 0, "max_ticks"), 2000, "min_ticks < zero_ticks < max_ticks"),
    (("safety", "torque_off_on_abort"), "yes", "true or false"),
    (("stage", "mm_per_rev"), 1.0, "travel -5..200 mm at 1 mm/rev needs ticks"),
    (("stage", "direction"), 0, "stage.direction' = 0"),
    (("stage", "homing"), "switch", "choose from mark"),
    (("stage", "id"), 2, "stage.id 2 is already section2's servo"),
    (("hv", "mode"), "relay", "hv.mode' = 'relay'"),
    (("hv", "pin"), 28, "hv.pin' = 28"),
    (("insertion", "stage_id"), 3, "'insertion.stage_id' has moved"),
])
def test_bad_values_name_the_key(path, value, needle):
    cfg = tomllib.loads(rig_to_toml(load_rig()))
    d = cfg
    for p in path[:-1]:
        d = d[p]
    d[path[-1]] = value
    with pytest.raises(ConfigError, match=needle.replace("(", "\\(")):
        rig_from_dict(cfg)


def test_missing_rig_file_is_a_one_line_error(tmp_path):
    with pytest.raises(ConfigError, match="rig file not found"):
        load_rig(tmp_path / "nope.toml")


def _synthetic_pairs(zero, tpr, direction, backlash, n=12, noise_deg=0.0, seed=0):
    """Ticks up then down over +-25 deg; the bend the model of hw.calibrate predicts, plus noise."""
    g = rng(seed)
    theta_cmd = np.radians(np.concatenate([np.linspace(-25, 25, n // 2), np.linspace(25, -25, n // 2)]))
    ticks = np.rint(zero + direction * tpr * theta_cmd).astype(float)
    s = approach_signs(ticks)
    theta = direction * (ticks - s * backlash / 2 - zero) / tpr
    return ticks, theta + np.radians(noise_deg) * g.standard_normal(len(ticks))


@pytest.mark.parametrize("zero,gain,direction,backlash", [(2048, 1.0, 1, 0.0), (2100, 1.15, -1, 8.0), (1990, 0.9, 1, 3.0)])
def test_fit_recovers_a_known_section(robot, zero, gain, direction, backlash):
    nominal = load_rig().tick_map(robot, 0).ticks_per_rad
    ticks, theta = _synthetic_pairs(zero, gain * nominal, direction, backlash)
    f = fit_section("section1", ticks, theta, nominal)
    assert f.zero_ticks == zero and f.direction == direction
    assert f.gain == pytest.approx(gain, rel=1e-9) and f.backlash_ticks == pytest.approx(backlash, abs=1e-6)
    assert f.backlash_measured and f.rms_deg < 1e-6


def test_fit_with_protractor_noise(robot):
    nominal = load_rig().tick_map(robot, 0).ticks_per_rad
    ticks, theta = _synthetic_pairs(2060, 1.1 * nominal, 1, 6.0, n=40, noise_deg=0.3, seed=3)
    f = fit_section("section1", ticks, theta, nominal)
    assert abs(f.zero_ticks - 2060) <= 2 and f.gain == pytest.approx(1.1, rel=0.02)
    assert f.backlash_ticks == pytest.approx(6.0, abs=2.5) and 0.15 < f.rms_deg < 0.5


def test_one_direction_only_leaves_backlash_unmeasured(robot):
    nominal = load_rig().tick_map(robot, 0).ticks_per_rad
    ticks, theta = _synthetic_pairs(2048, nominal, 1, 0.0)
    f = fit_section("section1", ticks[:6], theta[:6], nominal)
    assert not f.backlash_measured and f.backlash_ticks == 0.0


def test_fit_refuses_too_few_or_degenerate_pairs(robot):
    with pytest.raises(ConfigError, match="at least 3"):
        fit_section("section1", [2000, 2100], [0.0, 0.5], 195.6)
    with pytest.raises(ConfigError, match="span only"):
        fit_section("section1", [2000, 2001, 2002], [0.0, 0.1, 0.2], 195.6)
    with pytest.raises(ConfigError, match="units"):  # degrees typed where the fit expects radians
        fit_section("section1", [1950, 2048, 2150], [-30.0, 0.0, 30.0], 195.6)


def test_compensation_inverts_the_backlash_model(robot):
    """Goals compensated by the executor land on the commanded bend under the fitted model."""
    b = 8.0
    goal = np.array([2048, 2060, 2080, 2070, 2050, 2065])
    sent = compensate_backlash(goal, b, start_ticks=2040)
    s = approach_signs(np.concatenate([[2040], sent]))[1:]
    assert np.array_equal(sent - s * b / 2, goal)


def test_calibrate_cli_from_csv_writes_a_loadable_rig(robot, tmp_path, capsys):
    nominal = load_rig().tick_map(robot, 0).ticks_per_rad
    rows = ["section,ticks,bend_deg"]
    for sec, (zero, gain, direction, b) in {"section1": (2055, 1.05, 1, 4.0), "section2": (2040, 0.95, -1, 0.0)}.items():
        ticks, theta = _synthetic_pairs(zero, gain * nominal, direction, b)
        rows += [f"{sec},{int(t)},{math.degrees(th):.6f}" for t, th in zip(ticks, theta, strict=False)]
    csv = tmp_path / "pairs.csv"
    csv.write_text("\n".join(rows) + "\n")
    out = tmp_path / "rig.toml"
    assert main(["calibrate", "--csv", str(csv), "--out", str(out), "--json"]) == 0
    rig = load_rig(out)
    s1, s2 = rig.servos
    assert (s1.zero_ticks, s1.direction, s2.zero_ticks, s2.direction) == (2055, 1, 2040, -1)
    assert s1.gain == pytest.approx(1.05, rel=1e-4) and s1.backlash_ticks == pytest.approx(4.0, abs=0.01)
    # the new limits still contain the whole bend range plus half the backlash
    m1 = rig.tick_map(robot, 0)
    assert s1.max_ticks >= m1.to_ticks(robot.sections[0].bend_limit_rad) + 2
    assert rig.robot_sha256 == robot.sha256
    assert read_pairs_csv(csv)["section1"][2] is None


def test_calibrate_cli_bad_csv_is_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("ticks,angle\n1,2\n")
    assert main(["calibrate", "--csv", str(bad), "--out", str(tmp_path / "r.toml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "section,ticks,bend_deg" in err[0]
    assert not (tmp_path / "r.toml").exists()


def test_typed_pair_lines(robot):
    assert parse_pair_line("2100 15.5") == (2100.0, 15.5) and parse_pair_line("2100, -3") == (2100.0, -3.0)
    assert parse_pair_line("  ") is None
    for bad in ("2100", "2100 15 3", "ticks 15"):
        with pytest.raises(ConfigError, match="expected 'TICKS BEND_DEG'"):
            parse_pair_line(bad)


def test_calibrated_rig_changes_only_fitted_sections(robot):
    rig = load_rig()
    nominal = rig.tick_map(robot, 0).ticks_per_rad
    ticks, theta = _synthetic_pairs(2070, nominal, 1, 0.0)
    new = calibrated_rig(rig, robot, {"section1": fit_section("section1", ticks, theta, nominal)})
    assert new.servos[1] == rig.servos[1] and new.servos[0].zero_ticks == 2070
