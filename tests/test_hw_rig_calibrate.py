"""rig.toml validation and round trip; the calibration fit against known synthetic rigs."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import tomllib
from conftest import rng

from hw.bus.bus import Bus
from hw.calibration.calibrate import (
    approach_signs,
    calibrated_rig,
    fit_section,
    parse_pair_line,
    read_pairs_csv,
)
from hw.calibration.calibrate_step import fit_stage, run_steps, section_steps, stage_steps
from hw.emulator.emulator import Emulator
from hw.rig.rig import load_rig, rig_from_dict, rig_to_toml, save_rig
from hw.run.setpoints import compensate_backlash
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
    """Ticks up then down over +-25 deg; the bend the model of hw.calibration.calibrate predicts, plus noise."""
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


# ---- espin calibrate --step ----------------------------------------------------------------------
def _true_bend_deg(ticks, zero, tpr, direction, backlash):
    """What a protractor would read on a section with this true calibration, for commanded ``ticks``."""
    t = np.asarray(ticks, float)
    return np.degrees(direction * (t - approach_signs(t) * backlash / 2 - zero) / tpr)


def _true_mark_mm(ticks, mm_per_rev, backlash_mm):
    t = np.asarray(ticks, float)
    return t * mm_per_rev / 4096 - approach_signs(t) * backlash_mm / 2


def _quick_stage_rig():
    """The shipped rig with a stage that steps at 50 mm/s (the tests wait for every step)."""
    rig = load_rig()
    return rig.with_changes(stage=replace(rig.stage, max_speed_mm_s=50.0))


def test_step_moves_each_axis_through_its_ticks_and_fits_what_was_measured(robot):
    rig = _quick_stage_rig()
    plans = {"section1": section_steps(2048, rig.tick_map(robot, 0).ticks_per_rad, 20, 5),
             "stage": stage_steps(0, rig.stage.mm_per_tick, 30, 10)}
    assert plans["stage"] == [0, 1024, 2048, 3072, 2048, 1024, 0]  # out 30 mm in 10 mm steps and back
    asked = []

    def measure(axis, step, of, ticks):
        asked.append((axis, step, of, ticks))
        if axis == "stage":
            return float(_true_mark_mm(plans["stage"], 41.3, 0.2)[step - 1])
        return float(_true_bend_deg(plans["section1"], 2055, 1.08 * 195.57, 1, 6.0)[step - 1])

    with Emulator(1, ids=(1, 2, 3)) as emu, Bus(emu.port, 1_000_000, 1, timeout_s=0.1, retries=1) as bus:
        got = run_steps(bus, rig, robot, plans, measure)
        # espin moved the servos itself, to every step in turn (and the stage counts from its home)
        for sid, axis in ((1, "section1"), (3, "stage")):
            goals = [g for _, g in emu.servos[sid].goal_log]
            assert goals[-len(plans[axis]):] == plans[axis]
    assert [a[:3] for a in asked][:3] == [("section1", 1, 17), ("section1", 2, 17), ("section1", 3, 17)]
    fit = fit_section("section1", got["section1"][0], np.radians(got["section1"][1]), 195.57)
    assert fit.zero_ticks == 2055 and fit.gain == pytest.approx(1.08, rel=2e-3) and fit.backlash_ticks == pytest.approx(6, abs=0.6)
    sf = fit_stage(*got["stage"], rig.stage.mm_per_rev)
    assert sf.mm_per_rev == pytest.approx(41.3, rel=1e-6) and sf.direction == 1 and sf.backlash_mm == pytest.approx(0.2)


def test_calibrate_step_cli_with_a_camera_csv_writes_the_rig(robot, tmp_path, capsys):
    rig = _quick_stage_rig()
    rig_file = save_rig(rig, tmp_path / "quick.toml")
    ticks1 = section_steps(2048, rig.tick_map(robot, 0).ticks_per_rad, 25, 5)
    stage = stage_steps(0, rig.stage.mm_per_tick, 40, 10)
    rows = ["axis,step,value"]
    rows += [f"section1,{n + 1},{v:.4f}" for n, v in enumerate(_true_bend_deg(ticks1, 2040, 0.95 * 195.57, -1, 4.0))]
    rows += [f"stage,{n + 1},{v:.4f}" for n, v in enumerate(_true_mark_mm(stage, 39.0, 0.0))]
    cam = tmp_path / "cam.csv"
    cam.write_text("\n".join(rows) + "\n")  # the camera tool would append these as the steps come
    out = tmp_path / "rig.toml"
    assert main(["calibrate", "--step", "--port", "sim", "--rig", str(rig_file), "--axes", "section1,stage",
                 "--camera-csv", str(cam), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["fits"]["section1"]["zero_ticks"] == 2040 and res["fits"]["section1"]["direction"] == -1
    new = load_rig(out)
    assert new.servos[0].gain == pytest.approx(0.95, rel=2e-3) and new.servos[0].backlash_ticks == pytest.approx(4, abs=0.6)
    assert new.stage.mm_per_rev == pytest.approx(39.0, rel=1e-4) and new.servos[1] == rig.servos[1]


def test_calibrate_step_needs_a_port(tmp_path, capsys):
    assert main(["calibrate", "--step", "--out", str(tmp_path / "r.toml")]) == 2
    assert "give --port" in capsys.readouterr().err
