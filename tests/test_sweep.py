"""The bench sweep: honest quantisation, limits never exceeded, the unreachable-target error,
fill against plain baselines, warm start, and the whole `espin plan --bench` job."""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from importlib import resources

import numpy as np
import pytest
from hypothesis import HealthCheck, given
from hypothesis import settings as hsettings
from hypothesis import strategies as st

from planner.cli import main
from planner.cli.plan import run_bench
from planner.cli.sweep_options import add_sweep_arguments
from planner.core.errors import ConfigError, InfeasibleError
from planner.model.actuation import (
    bend_accel_limit_rad_s2,
    bend_rate_limit_rad_s,
    default_tick_maps,
)
from planner.model.jet import jet_for
from planner.model.robot import load_robot, robot_from_dict
from planner.plan import load_plan
from planner.problems.sweep import Ellipse, SweepSettings, limit_violations
from planner.problems.sweep_problem import SweepProblem

try:  # Python 3.11+
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib


@pytest.fixture(scope="module")
def problem(robot):
    return SweepProblem(robot)


@pytest.fixture(scope="module")
def trace(problem):
    return problem.solve(SweepSettings(mode="trace", ellipse=Ellipse(40, 25)))


def _independent_limit_check(robot, t_s, ticks, start=(0.0, 0.0)):
    """Re-derive bends from the integer ticks and check them with plain numpy (not sweep.py's checker)."""
    maps = default_tick_maps(robot)
    th = np.column_stack([(ticks[:, i] - maps[i].zero_ticks) * maps[i].direction / maps[i].ticks_per_rad for i in range(2)])
    lim = np.asarray(robot.bend_limits_rad)
    assert np.all(np.abs(th) <= lim + 1e-12)
    dt = np.diff(t_s)
    assert np.all(dt > 0)
    vel = np.diff(np.vstack([start, th, th[-1]]), axis=0) / np.concatenate([[dt[0]], dt, [dt[-1]]])[:, None]
    assert np.abs(vel).max() <= bend_rate_limit_rad_s(robot) + 1e-9
    acc = np.diff(vel, axis=0) / dt[0]
    assert np.abs(acc).max() <= bend_accel_limit_rad_s2(robot) * (1 + 1e-9)
    return th


def test_trace_metrics_are_computed_after_rounding(robot, problem, trace):
    r = trace
    assert r.ticks.dtype.kind == "i"
    # The held bends are exactly what the integer ticks give, and differ from the solver's bends.
    th = _independent_limit_check(robot, r.t_s, r.ticks)
    assert np.allclose(r.theta_rad, th, atol=1e-15)
    assert np.max(np.abs(r.theta_rad - r.theta_continuous_rad)) > 1e-4
    # Recompute the tracking error from the ticks through the jet model, over the jet-on knots.
    on = r.jet
    uv, _, _ = jet_for(robot).footprint(th, 120.0)
    err = np.linalg.norm(uv[on] - r.reference_mm[on], axis=1)
    assert r.metrics["tracking_rms_mm"] == pytest.approx(np.sqrt(np.mean(err**2)), rel=1e-12)
    assert r.metrics["tracking_max_mm"] == pytest.approx(err.max(), rel=1e-12)
    # The rounding error is visible: the continuous solution tracks far better than the ticks can.
    uv_c, _, _ = jet_for(robot).footprint(r.theta_continuous_rad[on], 120.0)
    assert np.sqrt(np.mean(np.linalg.norm(uv_c - r.reference_mm[on], axis=1) ** 2)) < 0.2 * r.metrics["tracking_rms_mm"]


def _best_whole_tick_error_mm(robot, reference_uv, standoff_mm, reach: int = 2):
    """(K,) the smallest footprint error any whole-tick pose has for each reference point,
    recomputed here from the jet model alone: the exact inverse bends of each point, then every
    tick pair within ``reach`` ticks of their rounding, each put through the forward jet map."""
    jet = jet_for(robot)
    maps = default_tick_maps(robot)
    th, res = jet.bend_for_footprint(reference_uv, standoff_mm)
    assert np.max(res) < 1e-6
    base = np.column_stack([maps[i].to_ticks(th[:, i]) for i in range(2)])
    best = np.full(len(th), np.inf)
    for d1 in range(-reach, reach + 1):
        for d2 in range(-reach, reach + 1):
            held = np.column_stack([maps[0].to_bend(base[:, 0] + d1), maps[1].to_bend(base[:, 1] + d2)])
            uv, _, _ = jet.footprint(held, standoff_mm)
            best = np.minimum(best, np.linalg.norm(uv - reference_uv, axis=1))
    return best


def test_trace_tracks_within_the_tick_resolution_limit(robot, trace):
    """The jet-on knots (all of them but the lead-in) against the best whole-tick pose per point."""
    m = trace.metrics
    on = trace.jet
    assert m["knots"] >= 200 and on.sum() == len(on) - m["lead_in_knots"]
    limit = _best_whole_tick_error_mm(robot, trace.reference_mm[on], 120.0)
    limit_rms = float(np.sqrt(np.mean(limit**2)))
    err = np.linalg.norm(trace.footprint_mm[on] - trace.reference_mm[on], axis=1)
    # No whole-tick plan can beat the per-knot best whole-tick pose; ours stays within 1.2 x of it.
    assert np.all(err >= limit - 1e-9)
    assert limit_rms <= m["tracking_rms_mm"] <= 1.2 * limit_rms
    assert m["tracking_limit_rms_mm"] == pytest.approx(limit_rms, rel=1e-6)  # the planner's own figure agrees
    # One tick is ~0.29 deg; at 12 cm on the longer lever that is ~0.86 mm.
    assert 0.8 < m["tick_footprint_mm"] < 0.95
    assert m["tracking_max_mm"] < m["tick_footprint_mm"]


def test_trace_starts_at_rest_from_the_straight_pose_and_goes_round(trace):
    assert np.all(trace.ticks[0] == 2048)
    # The footprint's angle about the centre covers a full turn while the jet is on.
    ref = trace.reference_mm[trace.jet]
    ang = np.unwrap(np.arctan2(ref[:, 1] / 25, ref[:, 0] / 40))
    assert abs(ang[-1] - ang[0]) == pytest.approx(2 * math.pi, abs=0.05)
    assert trace.metrics["duration_s"] == pytest.approx(trace.t_s[-1])


def test_emitted_mass_and_map_agree(trace):
    """Polymer is spun only while the jet is on: the lead-in adds time, not mass."""
    m = trace.metrics
    assert m["jet_on_s"] == pytest.approx(m["duration_s"] - m["lead_in_s"], abs=1e-9)
    assert m["polymer_mass_g"] == pytest.approx(trace.settings.deposition.mass_rate_g_s * m["jet_on_s"], rel=1e-12)
    on_map = trace.density_g_m2.sum() * trace.grid.cell_area_mm2 / 1e6
    # The map holds all of it but the far tails (it spans 4 sigma beyond the path).
    assert on_map == pytest.approx(m["polymer_mass_g"], rel=1e-3)
    assert 0 < m["overspray"] < 1 and 0 < m["coverage"] <= 1


def test_bench_trace_lead_in_is_jet_off_and_as_short_as_the_limits_allow(robot, problem, trace):
    """The straight pose points at the centre; the jet goes on where the trace meets the ellipse.
    The lead-in there is the fastest rest-to-rest move the (rounding-tightened) limits allow,
    recomputed here: a trapezoid or triangle per section, the slower one setting the time."""
    n = trace.metrics["lead_in_knots"]
    assert n >= 2 and not trace.jet[:n].any() and trace.jet[n:].all()
    # the jet goes on at rest on the ellipse (within a whole tick's footprint of its boundary)
    fp = trace.footprint_mm[n]
    assert abs(np.hypot(fp[0] / 40, fp[1] / 25) - 1) * 25 < trace.metrics["tick_footprint_mm"]
    assert np.array_equal(trace.ticks[n - 1], trace.ticks[n])
    # the fastest move to that pose under the lead-in's limits, one knot step of slack
    dt = float(trace.t_s[1] - trace.t_s[0])
    q = 1.01 / np.array([m.ticks_per_rad for m in default_tick_maps(robot)])
    rate = min(bend_rate_limit_rad_s(robot), trace.settings.lead_in_rate_rad_s) - q / dt
    acc = bend_accel_limit_rad_s2(robot) - 2 * q / dt**2
    d = np.abs(trace.theta_rad[n] - trace.theta_rad[0])
    t_min = max(2 * math.sqrt(di / a) if di <= r * r / a else di / r + r / a for di, r, a in zip(d, rate, acc))
    assert t_min <= trace.metrics["lead_in_s"] - dt + 1e-9 <= t_min + dt
    # ... and it breaks no limit: the whole sweep was checked with the lead-in in it
    _independent_limit_check(robot, trace.t_s, trace.ticks)
    assert np.abs(np.diff(trace.theta_rad[:n + 1], axis=0)).max() / dt <= trace.settings.lead_in_rate_rad_s


def test_unreachable_ellipse_names_the_largest_reachable_size(problem):
    s = SweepSettings(ellipse=Ellipse(120, 60))
    with pytest.raises(InfeasibleError, match=r"largest reachable .* is [0-9.]+ x [0-9.]+ mm") as e:
        problem.solve(s)
    assert e.value.reason == "unreachable"
    a, b = e.value.details["largest_a_mm"], e.value.details["largest_b_mm"]
    assert b / a == pytest.approx(0.5, rel=1e-3)
    # The named size really is the edge: a little smaller fits, a little larger does not.
    problem.check_target(replace(s, ellipse=Ellipse(a * 0.99, b * 0.99)))
    with pytest.raises(InfeasibleError):
        problem.check_target(replace(s, ellipse=Ellipse(a * 1.01, b * 1.01)))


def test_unreachable_point_is_named(problem):
    with pytest.raises(InfeasibleError, match=r"\(0\.0, 140\.0\)"):
        problem.solve(SweepSettings(mode="points", points_mm=((0.0, 0.0), (0.0, 140.0))))


@pytest.mark.parametrize("kw, word", [(dict(mode="zigzag"), "mode"), (dict(mode="points"), "points"),
                                      (dict(loops=0), "loops"), (dict(speed_mm_s=-1.0), "speed_mm_s"),
                                      (dict(standoff_mm=float("nan")), "standoff_mm")])
def test_bad_settings_are_config_errors(kw, word):
    with pytest.raises(ConfigError, match=word):
        SweepSettings(**kw)


def test_points_dwell_on_their_targets(robot, problem):
    pts = ((10.0, -5.0), (-20.0, 15.0))
    r = problem.solve(SweepSettings(mode="points", points_mm=pts, dwell_s=1.0))
    _independent_limit_check(robot, r.t_s, r.ticks)
    for p in pts:
        near = np.linalg.norm(r.reference_mm - p, axis=1) < 1e-9
        assert near.sum() * (r.t_s[1] - r.t_s[0]) >= 0.9  # the reference dwells ~1 s there
        # While dwelling the footprint is within one tick's footprint of the target.
        assert np.all(np.linalg.norm(r.footprint_mm[near] - p, axis=1) <= r.metrics["tick_footprint_mm"])


def _slow_robot(robot_toml_text: str, accel_rad_s2: float):
    cfg = tomllib.loads(robot_toml_text)
    cfg["actuation"]["motor_max_accel_rad_s2"] = accel_rad_s2
    return robot_from_dict(cfg)


@pytest.fixture(scope="module")
def slow_problem():
    text = resources.files("planner").joinpath("data").joinpath("robot.toml").read_text()
    # A motor 30x gentler than the default so that the acceleration limit really binds.
    return SweepProblem(_slow_robot(text, 2.0))


@hsettings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(a=st.floats(5.0, 45.0), ratio=st.floats(0.3, 1.0), cu=st.floats(-15.0, 15.0), cv=st.floats(-15.0, 15.0),
       rot=st.floats(-math.pi, math.pi), speed=st.floats(20.0, 150.0))
def test_limits_are_never_exceeded_for_random_ellipses(slow_problem, a, ratio, cu, cv, rot, speed):
    p = slow_problem
    s = SweepSettings(mode="trace", ellipse=Ellipse(a, a * ratio, cu, cv, rot), speed_mm_s=speed,
                      knot_dt_s=0.1, ramp_accel_mm_s2=3000.0, grid_cell_mm=2.0)
    r = p.solve(s)
    assert r.violations == []
    _independent_limit_check(p.robot, r.t_s, r.ticks)
    assert r.metrics["max_bend_rate_deg_s"] <= math.degrees(p.limits.rate_rad_s)


def test_acceleration_limit_binds_and_holds(slow_problem):
    # 150 mm/s round the 11 mm radius of curvature at the ends of a 20 x 15 mm ellipse is ~2000 mm/s^2,
    # ~15 rad/s^2 of bend; the slow motor allows 6.7.
    s = SweepSettings(mode="trace", ellipse=Ellipse(20, 15), speed_mm_s=150.0, knot_dt_s=0.1,
                      ramp_accel_mm_s2=3000.0, grid_cell_mm=2.0)
    ref = slow_problem.reference(s)
    th_ref, _ = slow_problem.jet.bend_for_footprint(ref.uv_mm, s.standoff_mm)
    assert limit_violations(ref.t_s, th_ref, slow_problem.limits, (0.0, 0.0))  # the reference breaks it
    r = slow_problem.solve(s)
    assert r.violations == []
    _independent_limit_check(slow_problem.robot, r.t_s, r.ticks)
    assert r.metrics["tracking_max_mm"] > 2.0  # so the plan had to deviate from the reference


@pytest.fixture(scope="module")
def fill_results(problem):
    s = SweepSettings(mode="fill", grid_cell_mm=1.0)
    fill = problem.solve(s)
    raster = problem.track(s, problem.reference(s, "raster"))
    spiral = problem.track(s, problem.reference(s, "spiral"))
    return s, fill, raster, spiral


def test_fill_beats_a_plain_raster_and_spiral_of_the_same_duration(robot, fill_results):
    s, fill, raster, spiral = fill_results
    _independent_limit_check(robot, fill.t_s, fill.ticks)
    for base in (raster, spiral):
        assert base.metrics["duration_s"] == pytest.approx(fill.metrics["duration_s"], rel=1e-9)
        assert fill.metrics["uniformity_cv"] < base.metrics["uniformity_cv"]
        assert fill.metrics["overspray"] < base.metrics["overspray"]
    assert fill.metrics["coverage"] > 0.95
    assert fill.metrics["tracking_rms_mm"] is None  # fill has no reference to track


def test_fill_warm_start_needs_fewer_iterations(problem, fill_results):
    s, fill, _, _ = fill_results
    again = problem.solve(s, warm_start=fill)
    assert again.solver["iterations"] < fill.solver["iterations"]
    assert again.metrics["uniformity_cv"] == pytest.approx(fill.metrics["uniformity_cv"], abs=0.02)


# ---- the CLI job ---------------------------------------------------------------------------
def _parser():
    p = argparse.ArgumentParser(prog="espin plan")
    p.add_argument("--out")
    p.add_argument("--json", action="store_true")
    p.add_argument("--figures", action="store_true")
    p.add_argument("--robot")
    add_sweep_arguments(p)
    return p


def test_run_bench_writes_a_certified_plan(robot, tmp_path, capsys):
    args = _parser().parse_args(["--bench", "--mode", "trace", "--ellipse", "30,20", "--speed-mm-s", "25",
                                 "--out", str(tmp_path), "--json", "--figures"])
    assert run_bench(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"plan_path", "certificate", "metrics", "solver"}
    plan = load_plan(out["plan_path"])  # validates against the schema
    seg = plan.segment("sweep")
    k = seg.knots
    assert plan.bench == {"standoff_mm": 120.0}
    cert = dict(plan.certificate)
    assert len(cert.pop("digest")) == 64  # sha256 hex: the certificate is bound to what it certified
    assert cert == {"ok": True, "checker": "bench-limits", "min_clearance_mm": None, "samples": len(seg)}
    assert np.all(k["depth_mm"] == 0) and np.all(k["roll_rad"] == 0)
    maps = default_tick_maps(robot)
    # Columns agree with each other: ticks are the rounded bends, footprints those of the ticks.
    assert np.array_equal(k["ticks1"], maps[0].to_ticks(k["theta1_rad"]))
    assert np.array_equal(k["ticks2"], maps[1].to_ticks(k["theta2_rad"]))
    th = np.column_stack([maps[0].to_bend(k["ticks1"]), maps[1].to_bend(k["ticks2"])])
    assert np.allclose(jet_for(robot).footprint(th, 120.0)[0], k["footprint_mm"], atol=1e-9)
    assert plan.calibration["section1"]["ticks_per_rad"] == pytest.approx(maps[0].ticks_per_rad)
    for key in ("tracking_rms_mm", "tracking_max_mm", "coverage", "uniformity_cv", "overspray", "duration_s",
                "max_bend_rate_deg_s", "tick_footprint_mm"):
        assert plan.metrics[key] is not None
    assert plan.robot["sha256"] == robot.sha256
    for f in ("summary.json", "sweep_deposition.png", "sweep_timeseries.png"):
        assert (tmp_path / f).stat().st_size > 0


def test_run_bench_unreachable_writes_nothing(tmp_path):
    args = _parser().parse_args(["--bench", "--ellipse", "150,100", "--out", str(tmp_path / "o")])
    with pytest.raises(InfeasibleError, match="largest reachable"):
        run_bench(args)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("argv, word", [(["--ellipse", "40"], "two numbers"), (["--ellipse", "40,-2"], "> 0"),
                                        (["--points", "1,2;x"], "two numbers")])
def test_bad_options_are_one_line_usage_errors(argv, word, capsys):
    with pytest.raises(SystemExit) as e:
        _parser().parse_args(["--bench"] + argv)
    assert e.value.code == 2
    assert word in capsys.readouterr().err


def test_points_option_needs_points_mode(tmp_path):
    args = _parser().parse_args(["--bench", "--points", "0,0", "--out", str(tmp_path)])
    with pytest.raises(ConfigError, match="--mode points"):
        run_bench(args)


def test_robot_toml_option_is_used(tmp_path, robot):
    text = resources.files("planner").joinpath("data").joinpath("robot.toml").read_text()
    p = tmp_path / "robot.toml"
    p.write_text(text.replace("wheel_radius_mm = 6.0", "wheel_radius_mm = 12.0"))
    args = _parser().parse_args(["--bench", "--mode", "points", "--points", "5,5", "--dwell-s", "0.5",
                                 "--robot", str(p), "--out", str(tmp_path / "o"), "--json"])
    assert run_bench(args) == 0
    plan = load_plan(tmp_path / "o" / "plan.json")
    assert plan.robot["sha256"] == load_robot(p).sha256 != robot.sha256
    # A wheel twice as large turns half as far per radian of bend: half the ticks, twice the footprint per tick.
    assert plan.calibration["section1"]["ticks_per_rad"] == pytest.approx(
        default_tick_maps(robot)[0].ticks_per_rad / 2)


def test_rig_calibration_is_used_for_rounding(tmp_path, robot):
    text = resources.files("hw").joinpath("data").joinpath("rig.toml").read_text()
    rig = tmp_path / "rig.toml"
    # A rig whose section-2 servo is mounted the other way round and reads 2000 when straight.
    i = text.index('section = "section2"')
    rig.write_text(text[:i] + text[i:].replace("zero_ticks = 2048", "zero_ticks = 2000", 1)
                   .replace("direction = 1", "direction = -1", 1))
    args = _parser().parse_args(["--bench", "--mode", "points", "--points", "10,0", "--dwell-s", "0.5",
                                 "--rig", str(rig), "--out", str(tmp_path / "o")])
    assert run_bench(args) == 0
    k = load_plan(tmp_path / "o" / "plan.json").segment("sweep").knots
    assert k["ticks2"][0] == 2000
    assert k["ticks2"][-1] < 2000  # +u needs theta2 > 0, which this servo reads as fewer ticks


def test_espin_plan_bench_through_the_cli(tmp_path, capsys):
    rc = main(["plan", "--bench", "--mode", "points", "--points", "5,5", "--dwell-s", "0.5", "--no-figures",
               "--out", str(tmp_path / "ok"), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["certificate"]["ok"] and (tmp_path / "ok" / "plan.json").is_file()
    rc = main(["plan", "--bench", "--ellipse", "150,100", "--out", str(tmp_path / "bad"), "--json"])
    captured = capsys.readouterr()
    assert rc == InfeasibleError.exit_code
    err = json.loads(captured.out)["error"]
    assert err["reason"] == "unreachable" and "largest reachable" in err["message"]
    assert len(captured.err.strip().splitlines()) == 1  # one line for the person at the terminal
    assert not (tmp_path / "bad").exists()
