"""Plan builders shared by the hw tests (imported by the other test_hw_* files), and the tests of
how plan knots become goal ticks: resampling, the rig's calibration, limits, backlash."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hw.errors import LimitError
from hw.rig.rig import load_rig
from hw.run.executor import Executor
from hw.run.phases import build_setpoints
from hw.run.setpoints import (
    check_plan_for_rig,
    check_setpoints,
    compensate_backlash,
    resample,
)
from planner.core.errors import CertificationError, ConfigError, PlanFileError
from planner.model.actuation import default_tick_maps
from planner.model.kinematics import kinematics_for
from planner.model.limits import insertion_poses, motion_findings
from planner.plan import Plan, Segment, robot_block


@dataclass(frozen=True)
class PlanShape:
    """The shape of a small test plan (see :func:`make_plan`)."""

    kinds: tuple[str, ...] = ("sweep",)
    """Its segments' kinds, in order."""
    duration_s: float = 0.4
    """Each segment's duration, s."""
    amp_deg: tuple[float, float] | None = None
    """Bend amplitude per section, deg (None: a peak bend rate of 60 deg/s)."""
    knots: int = 21
    """Knots per segment."""
    certified: bool = True
    """The certificate's verdict."""
    sha: str | None = None
    """A robot sha256 to claim (None: the robot's own)."""
    depth_mm: tuple[float, float] = (0.0, 20.0)
    """Insertion depth from .. to, mm (a sweep stays at the second)."""
    tick_maps: tuple | None = None
    """The section tick maps that fill the ticks (None: the nominal maps)."""


def make_plan(robot, shape: PlanShape | None = None, **fields) -> Plan:
    """A small plan of ``shape`` (``**fields``: PlanShape's fields as keywords): each segment bends
    both sections along sin/cos of amplitude ``amp_deg`` over ``duration_s`` (default: a peak bend
    rate of 60 deg/s, below the shipped rig's 90); ticks filled with ``tick_maps`` (default: the
    nominal maps)."""
    p = replace(shape or PlanShape(), **fields)
    kinds, duration_s, amp_deg, knots, depth_mm, tick_maps = p.kinds, p.duration_s, p.amp_deg, p.knots, p.depth_mm, p.tick_maps
    certified, sha = p.certified, p.sha
    if amp_deg is None:
        a = 60.0 * duration_s / (2 * np.pi)
        amp_deg = (a, 2 * a)
    maps = tick_maps or default_tick_maps(robot)
    segs = []
    for kind in kinds:
        t = np.linspace(0.0, duration_s, knots)
        ph = 2 * np.pi * t / duration_s
        th1 = math.radians(amp_deg[0]) * np.sin(ph)
        th2 = math.radians(amp_deg[1]) * (1 - np.cos(ph)) / 2
        kn = {"t_s": t, "depth_mm": np.linspace(*depth_mm, knots) if kind == "insertion" else np.full(knots, depth_mm[1]),
              "roll_rad": np.zeros(knots), "theta1_rad": th1, "theta2_rad": th2,
              "ticks1": maps[0].to_ticks(th1), "ticks2": maps[1].to_ticks(th2)}
        if kind == "insertion":  # the poses the kinematics give, as a planned insertion records them
            kn["base2phantom"], kn["tip_mm"] = insertion_poses(kn, np.eye(4), kinematics_for(robot))
        else:
            kn["footprint_mm"] = np.zeros((knots, 2))
        segs.append(Segment(kind, kn))
    rb = robot_block(robot)
    if sha is not None:
        rb["sha256"] = sha
    cal = {"section1": maps[0].to_dict(), "section2": maps[1].to_dict()} if tick_maps else None
    return Plan(robot=rb, target={"name": "test"}, segments=segs,
                certificate={"ok": certified, "checker": "test", "min_clearance_mm": 1.0, "samples": knots},
                bench={"standoff_mm": 120.0}, calibration=cal)


def test_refuses_uncertified_plan(robot):
    with pytest.raises(CertificationError, match="not certified"):
        check_plan_for_rig(make_plan(robot, certified=False), load_rig(), robot)


def test_refuses_plan_for_another_robot(robot):
    with pytest.raises(ConfigError, match="made for robot 000000000000"):
        check_plan_for_rig(make_plan(robot, sha="0" * 64), load_rig(), robot)


def test_refuses_rig_calibrated_for_another_robot(robot):
    rig = load_rig().with_changes(robot_sha256="f" * 64)
    plan = make_plan(robot, sha="f" * 64)
    with pytest.raises(ConfigError, match="calibrated for robot ffffffffffff"):
        check_plan_for_rig(plan, rig, robot)


def test_resample_hits_knots_and_ends_on_last():
    t = np.array([0.0, 0.1, 0.35])
    v = np.array([[0.0], [1.0], [0.0]])
    tg, vg = resample(t, v, 100.0)
    assert tg[0] == 0 and tg[-1] == pytest.approx(0.35)
    assert np.all(np.diff(tg) > 0) and np.max(np.diff(tg)) <= 0.01 + 1e-12
    i = int(np.argmin(np.abs(tg - 0.1)))
    assert vg[i, 0] == pytest.approx(1.0)


def test_resample_refuses_non_increasing_times():
    with pytest.raises(PlanFileError, match="must increase"):
        resample(np.array([0.0, 0.2, 0.2]), np.zeros((3, 1)), 100.0)


def test_goal_ticks_use_the_rig_calibration_and_warn(robot):
    rig = load_rig()
    s1 = rig.servos[0]
    rig2 = rig.with_changes(servos=(type(s1)(**{**s1.__dict__, "zero_ticks": 2060, "max_ticks": 2170}), rig.servos[1]))
    plan = make_plan(robot)
    sps, warnings = build_setpoints(plan, rig2, robot)
    m = rig2.tick_map(robot, 0)
    assert np.array_equal(sps[0].goal_ticks[:, 0], m.to_ticks(sps[0].theta_rad[:, 0]))
    assert any("another calibration" in w and "ticks1" in w for w in warnings)
    assert not any("ticks2" in w for w in warnings)


def test_inconsistent_plan_ticks_are_refused(robot):
    plan = make_plan(robot)
    plan.segments[0].knots["ticks1"] = plan.segments[0].knots["ticks1"] + 5
    # the one plan checker (planner.model.limits) names it, before any setpoint is built
    with pytest.raises(PlanFileError, match="ticks1.* does not match theta1_rad"):
        check_plan_for_rig(plan, load_rig(), robot)
    with pytest.raises(PlanFileError, match="ticks1.* does not match theta1_rad"):
        Executor(plan, load_rig(), robot, yes=True)


def test_out_of_limit_bend_is_a_fault_not_clamped(robot):
    plan = make_plan(robot, amp_deg=(31.0, 5.0))
    # the plan is refused by the plan checker before anything is built ...
    with pytest.raises(PlanFileError, match="beyond the ±30.0° bend limit"):
        Executor(plan, load_rig(), robot, yes=True)
    # ... and a setpoint beyond the limit is a fault of the setpoint check too, never clamped
    sps, _ = build_setpoints(plan, load_rig(), robot)
    with pytest.raises(LimitError, match="beyond its bend limit"):
        check_setpoints(sps[0], load_rig(), robot)


def test_plan_beyond_the_bend_limit_is_a_plan_error_not_a_hardware_fault(robot):
    """theta2 = 35 deg (beyond the 30 deg limit) with ticks that match the plan's calibration is a
    plan error (exit 4) before anything is connected, not a hardware fault (LimitError, exit 7):
    the executor checks plans with planner.model.limits, as 'espin check' does."""
    rig = load_rig()
    plan = make_plan(robot, amp_deg=(5.0, 35.0), duration_s=2.0, tick_maps=rig.tick_maps(robot))
    assert max(plan.segments[0].knots["theta2_rad"]) == pytest.approx(math.radians(35.0))
    with pytest.raises(PlanFileError, match=r"theta2_rad\[\d+\] is \d+\.\d+°, beyond the ±30.0° bend limit") as e:
        Executor(plan, rig, robot, yes=True)
    assert e.value.exit_code == 4
    assert any("theta2_rad" in f and "bend limit" in f for f in motion_findings(plan, robot))  # espin check agrees


def test_too_fast_plan_is_refused(robot):
    plan = make_plan(robot, duration_s=0.1, amp_deg=(20.0, 5.0))  # ~1300 deg/s
    with pytest.raises(LimitError, match="faster than max_bend_rate"):
        Executor(plan, load_rig(), robot, yes=True)


def test_backlash_compensation_on_reversal():
    g = np.array([10, 12, 14, 14, 13, 11, 11, 15])
    out = compensate_backlash(g, 4.0, start_ticks=8)
    assert np.array_equal(out - g, [2, 2, 2, 2, -2, -2, -2, 2])
    assert np.array_equal(compensate_backlash(g, 0.0), g)


def test_backlash_pushing_past_the_tick_limit_is_refused(robot):
    rig = load_rig()
    s1 = rig.servos[0]
    rig2 = rig.with_changes(servos=(type(s1)(**{**s1.__dict__, "backlash_ticks": 40.0}), rig.servos[1]))
    plan = make_plan(robot, amp_deg=(29.5, 5.0), duration_s=2.0)
    with pytest.raises(LimitError, match="outside"):
        Executor(plan, rig2, robot, yes=True)


def _random_sweep_plan(robot, t, th) -> Plan:
    """A certified bench plan whose one sweep segment has bends ``th (K, 2)`` at times ``t (K,)``,
    ticks from the nominal maps."""
    maps = default_tick_maps(robot)
    K = len(t)
    kn = {"t_s": t, "depth_mm": np.zeros(K), "roll_rad": np.zeros(K), "theta1_rad": th[:, 0],
          "theta2_rad": th[:, 1], "ticks1": maps[0].to_ticks(th[:, 0]), "ticks2": maps[1].to_ticks(th[:, 1]),
          "footprint_mm": np.zeros((K, 2))}
    return Plan(robot=robot_block(robot), target={}, segments=[Segment("sweep", kn)],
                certificate={"ok": True, "checker": "t", "min_clearance_mm": 1.0, "samples": 1},
                bench={"standoff_mm": 120.0})


def _allowed_bends(rig, robot, k: int) -> tuple[float, float]:
    """The bend range (rad) of section ``k`` whose rig ticks, backlash compensation included, lie
    inside the rig's [min_ticks, max_ticks] and whose bends lie inside the robot's limit,
    recomputed here from the rig's numbers (not by the code under test)."""
    s = rig.servos[k]
    tpr = rig.tick_map(robot, k).ticks_per_rad
    half = round(s.backlash_ticks / 2)
    lim = robot.sections[k].bend_limit_rad
    # ticks = zero + round(tpr * theta) (direction +1) +- half: keep half a tick clear of each end
    lo = (s.min_ticks + half + 0.5 - s.zero_ticks) / tpr
    hi = (s.max_ticks - half - 0.5 - s.zero_ticks) / tpr
    return max(lo, -lim), min(hi, lim)


@settings(max_examples=60, deadline=None)
@given(duration=st.floats(0.05, 3.0), knots=st.integers(2, 40), backlash=st.floats(0, 30),
       zero=st.integers(1990, 2100), rate_share=st.floats(0.05, 0.95), seed=st.integers(0, 2**16))
def test_random_plans_within_the_limits_are_accepted_and_sent_unchanged(robot, duration, knots, backlash, zero,
                                                                        rate_share, seed):
    """Property: a plan that keeps every limit by construction (bends inside the range whose rig
    ticks fit, bend rates at most ``rate_share`` of the rig's maximum) is accepted, and every
    tick it would send is the rig's tick of its own bend plus the backlash compensation, inside
    the rig's limits. (An executor that refused every plan, or clamped, would fail here.)"""
    rng = np.random.default_rng(seed)
    rig = load_rig()
    s1 = rig.servos[0]
    rig = rig.with_changes(servos=(type(s1)(**{**s1.__dict__, "zero_ticks": zero, "backlash_ticks": backlash}),
                                   rig.servos[1]))
    gaps = rng.uniform(0.2, 1.0, knots - 1)
    t = np.concatenate([[0.0], np.cumsum(gaps / gaps.sum() * duration)])
    th = np.empty((knots, 2))
    for k in range(2):
        lo, hi = _allowed_bends(rig, robot, k)
        assert lo < 0 < hi
        x = rng.uniform(lo, hi)
        th[0, k] = x
        for i in range(1, knots):  # a random walk whose steps keep the rate, kept inside [lo, hi]
            step = rng.uniform(-1, 1) * rate_share * rig.max_bend_rate_rad_s * (t[i] - t[i - 1])
            x = float(np.clip(x + step, lo, hi))  # a shorter step: the rate still holds
            th[i, k] = x
    plan = _random_sweep_plan(robot, t, th)
    ex = Executor(plan, rig, robot, yes=True)  # must not raise: every limit is kept
    (sp,) = ex.setpoints
    maps = rig.tick_maps(robot)
    for k, servo in enumerate(rig.servos):
        goal = maps[k].to_ticks(sp.theta_rad[:, k])
        assert np.array_equal(sp.goal_ticks[:, k], goal)
        assert np.all(np.abs(sp.sent_ticks[:, k] - goal) == round(servo.backlash_ticks / 2))
        assert np.all(sp.sent_ticks[:, k] >= servo.min_ticks) and np.all(sp.sent_ticks[:, k] <= servo.max_ticks)
    # the setpoints interpolate the plan's own bends (nothing was clamped or reshaped)
    for k in range(2):
        assert np.allclose(sp.theta_rad[:, k], np.interp(sp.t_s, t, th[:, k]), atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(amp1=st.floats(-40, 40), amp2=st.floats(-40, 40), duration=st.floats(0.05, 3.0),
       knots=st.integers(2, 40), backlash=st.floats(0, 30), zero=st.integers(1990, 2100), seed=st.integers(0, 2**16))
def test_random_plans_never_produce_an_out_of_limit_goal(robot, amp1, amp2, duration, knots, backlash, zero, seed):
    """Property: whatever the plan, either the executor refuses it before anything moves, or
    every tick it would send lies inside the rig's limits, every bend inside the robot's and
    every bend rate below the rig's maximum."""
    rng = np.random.default_rng(seed)
    rig = load_rig()
    s1 = rig.servos[0]
    rig = rig.with_changes(servos=(type(s1)(**{**s1.__dict__, "zero_ticks": zero, "backlash_ticks": backlash}),
                                   rig.servos[1]))
    t = np.sort(rng.uniform(0, duration, knots))
    t[0] = 0.0
    t = np.maximum.accumulate(t + np.arange(knots) * 1e-3)
    th = rng.uniform(-1, 1, (knots, 2)) * np.radians([amp1, amp2])
    maps = default_tick_maps(robot)
    kn = {"t_s": t, "depth_mm": np.zeros(knots), "roll_rad": np.zeros(knots), "theta1_rad": th[:, 0],
          "theta2_rad": th[:, 1], "ticks1": maps[0].to_ticks(th[:, 0]), "ticks2": maps[1].to_ticks(th[:, 1]),
          "footprint_mm": np.zeros((knots, 2))}
    plan = Plan(robot=robot_block(robot), target={}, segments=[Segment("sweep", kn)],
                certificate={"ok": True, "checker": "t", "min_clearance_mm": 1.0, "samples": 1}, bench={"standoff_mm": 120.0})
    try:
        ex = Executor(plan, rig, robot, yes=True)
    except (LimitError, PlanFileError):  # refused: as a plan, or as setpoints for this rig
        return
    for sp in ex.setpoints:
        for k, servo in enumerate(rig.servos):
            assert np.all(sp.sent_ticks[:, k] >= servo.min_ticks) and np.all(sp.sent_ticks[:, k] <= servo.max_ticks)
            assert np.all(np.abs(sp.theta_rad[:, k]) <= robot.sections[k].bend_limit_rad + 1e-9)
        rate = np.abs(np.diff(sp.theta_rad, axis=0)) / np.diff(sp.t_s)[:, None]
        assert np.all(rate <= rig.max_bend_rate_rad_s * (1 + 1e-6) + 1e-9)
        check_setpoints(sp, rig, robot)  # the same check the executor repeats must pass
