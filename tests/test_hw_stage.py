"""The motorised insertion stage and the jet phases, against the emulator on a real pty:
a hands-free insertion whose bends follow the measured depth, retraction to the start pose, a
stalled or dragging stage ending in a safe stop (the stage first, seen from the servos' side),
homing and its refusals, and the high voltage switched at the plan's jet phases (prompts, or the
espin board's output with its watchdog). Every run uses the emulator's rig and is judged by
cycles and order, not by wall-clock time (tests/hw_runs.py)."""

from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest
from hw_runs import (
    InjectWhenStreaming,
    abs_t,
    clean_run,
    cycles_to_stop,
    emulator_rig,
    hv_switched_on,
    last_goals_taken,
    note_retry,
    stage_pushed,
    stall_explains_timeout,
    stop_latency_ms,
)
from test_hw_plans import make_plan

from hw.bus.bus import Bus
from hw.emulator.emulator import Emulator
from hw.errors import ExecutionAborted
from hw.run.executor import Executor, execute
from hw.run.follow import DepthFollower
from hw.run.phases import jet_runs
from hw.run.runlog import read_log
from planner.core.errors import ConfigError, PlanFileError

STAGE_LOAD_CYCLES = 3
"""Most cycles from a stall to the stop: the one in flight, then two read-backs above the load limit."""
FAULT_CYCLES = 2
"""Most cycles from a servo's shutdown to the stop: the one in flight, then its error bit."""
LOG_MM = 0.0005
"""The log keeps mm to 3 decimals."""
HOME_MM = -73.3
"""The plans' first insertion depth: the base 73.3 mm behind the entry (the needle at it)."""


def _plan(robot, push_mm=6.0, duration_s=1.0, jet=None):
    """Insertion from home, ``push_mm`` in ``duration_s`` (6 mm/s: the stage allows 10), then a sweep
    there; the sweep's jet column ``jet`` (K,) bools, or none (on throughout)."""
    plan = make_plan(robot, kinds=("insertion", "sweep"), duration_s=duration_s, depth_mm=(HOME_MM, HOME_MM + push_mm))
    if jet is not None:
        plan.segments[1].knots["jet"] = np.asarray(jet, bool)
    return plan


def _cycles(recs, phase):
    return [r for r in recs if r["event"] == "cycle" and r["phase"] == phase]


def _run(robot, tmp_path, name, rig=None, hook=None, **kw):
    log = tmp_path / f"{name}.jsonl"
    rig = rig or emulator_rig()
    seen = {}

    def grab(emu):
        seen["emu"] = emu
        if hook is not None:
            hook(emu)

    s = clean_run(lambda: execute(kw.pop("plan", None) or _plan(robot), rig, robot, "sim", yes=True, log_path=log,
                                  emulator_hook=grab, **kw), log, rig.timeout_s, f"stage run {name}")
    return s, read_log(log), seen["emu"]


def test_hands_free_insertion_bends_follow_the_measured_depth_and_retraction_returns(robot, tmp_path):
    rig = emulator_rig()
    plan = _plan(robot)
    s, recs, emu = _run(robot, tmp_path, "free", plan=plan)
    assert s["ok"] and not [r for r in recs if r["event"] == "prompt"]  # hands-free
    ins = _cycles(recs, "insertion")
    assert [r["measured_mm"] for r in ins][-1] == pytest.approx(6.0, abs=0.05)
    # from the log: the bends sent in a cycle are those of a plan depth at most one stage tick
    # ahead of the depth measured before it, and never a depth step ahead of the one read after it
    tick = rig.stage.mm_per_tick
    assert max(r["bends_at_mm"] - r["measured_mm"] for r in ins) <= tick + LOG_MM
    after = [(r["bends_at_mm"], float(rig.stage.pushed_mm(r["present"][2]))) for r in ins if r["present"]]
    assert max(b - m for b, m in after) <= rig.depth_step_mm
    assert s["max_bend_lead_mm"] <= tick + LOG_MM
    # the stage was commanded along the plan's depth: multi-turn ticks, never beyond its travel
    st = emu.servos[rig.stage.id]
    lo, hi = rig.stage.ticks_range
    goals = np.array([g for _, g in st.goal_log])
    assert st.multi_turn and goals.min() >= lo and goals.max() <= hi and st.rejected_goals == []
    # retraction: the insertion backwards, ending at home with the bends at the insertion's start pose
    back = _cycles(recs, "retraction")
    assert back and back[0]["measured_mm"] == pytest.approx(6.0, abs=0.05)
    assert max(r["measured_mm"] - r["bends_at_mm"] for r in back) <= tick + LOG_MM  # straightened no earlier than the tube
    first = ins[0]["sent"]
    end = _cycles(recs, "approach_end")[-1]  # the run waited until every axis held its last goal
    assert end["present"][2] == rig.stage.home_ticks and st.get("present_position") == rig.stage.home_ticks
    assert end["present"][:2] == pytest.approx(first[:2], abs=1)
    for k, servo in enumerate(rig.servos):
        assert emu.servos[servo.id].goal_log[-1][1] == first[k]


def test_stay_leaves_the_tube_in_and_retract_takes_it_out(robot, tmp_path):
    rig = emulator_rig()
    plan = _plan(robot)
    with Emulator(rig.protocol, ids=(1, 2, 3)) as emu, Bus(emu.port, rig.baud, rig.protocol, timeout_s=rig.timeout_s) as bus:
        def run(name, **kw):
            ex = Executor(plan, rig, robot, yes=True, log_path=tmp_path / f"{name}.jsonl", **kw)
            ex.emulator = emu
            return clean_run(lambda: ex.run(bus), tmp_path / f"{name}.jsonl", rig.timeout_s, f"stage run {name}")

        assert run("in", stay=True)["ok"]
        assert float(rig.stage.pushed_mm(emu.servos[3].get("present_position"))) == pytest.approx(6.0, abs=0.02)
        s = run("out", retract=True)  # a later process: the stage's reading is trusted (torque stayed on)
        recs = read_log(tmp_path / "out.jsonl")
        assert s["ok"] and recs[0]["phases"] == [["retraction", False]]
        assert [r for r in recs if r["event"] == "connect" and r["section"] == "stage"][0]["trusted"] is True
        assert emu.servos[3].get("present_position") == rig.stage.home_ticks


@pytest.mark.parametrize("protocol", [1, 2])
def test_a_stalled_stage_stops_first_and_the_bends_hold_as_their_next_goals(robot, tmp_path, protocol):
    """After the cycle that detects the stall, the next goal every axis takes is its hold (no
    plan setpoint in between or after: the emulator's goal logs), the stage's before the bends',
    within :data:`STAGE_LOAD_CYCLES` cycles (100 ms on the shipped rig); the milliseconds from
    detection to the holds are printed as a measurement, not judged."""
    rig = emulator_rig(protocol=protocol)
    for attempt in (1, 2):
        # 2 mm into the 6 mm push: the plan's progress, not a count of goals a loaded machine spreads out
        inject = InjectWhenStreaming("stall", 3, after_goals=0, watch_id=3, when=stage_pushed(rig, 2.0))
        log = tmp_path / f"stall-{attempt}.jsonl"
        try:
            with pytest.raises(ExecutionAborted) as ei:
                execute(_plan(robot), rig, robot, "sim", yes=True, log_path=log, emulator_hook=inject)
        finally:
            inject.finish()
        recs = read_log(log)
        (abort,) = [r for r in recs if r["event"] == "abort"]
        if inject.t_inject is not None and abs_t(recs, abort["detected_t_s"]) >= inject.t_inject:
            break
        why = stall_explains_timeout(recs, rig.timeout_s, inject.emu)
        assert attempt == 1 and why is not None, f"stopped before the stall was injected: {abort['reason']}"
        note_retry(f"stage stall P{protocol}", why)
    emu = inject.emu
    assert abort["fault"] == "stage_load" and abort["phase"] == "insertion"
    assert re.search(r"stage \(id 3\) pushes with 60 % of its torque, above its 40 % limit", str(ei.value))
    assert "to take the tube out: espin execute PLAN --retract" in str(ei.value)
    # servo side, in the order the bus delivered them: the goal before each axis's last is the
    # detecting cycle's setpoint, the last is its hold; the stage's hold went out before the bends'
    detecting = [r for r in recs if r["event"] == "cycle"][-1]
    ids = [s.id for s in rig.servos] + [rig.stage.id]
    for k, i in enumerate(ids):
        assert last_goals_taken(emu, i) == [detecting["sent"][k], abort["held_ticks"][k]], i
    t_stage = emu.servos[rig.stage.id].goal_log[-1][0]
    t_bends = [emu.servos[s.id].goal_log[-1][0] for s in rig.servos]
    assert t_stage <= min(t_bends) and abort["stage_stopped_t_s"] <= abort["bends_held_t_s"]
    assert max(t_bends) >= inject.t_inject and cycles_to_stop(recs, inject.t_inject) <= STAGE_LOAD_CYCLES
    print(f"stage stall (P{protocol}): measured {stop_latency_ms(recs):.2f} ms from detection to the bends' hold")
    # the bends never ran ahead of the stalled tube
    assert max(r["bends_at_mm"] - r["measured_mm"] for r in _cycles(recs, "insertion")) <= rig.stage.mm_per_tick + LOG_MM


def test_a_dragging_stage_holds_the_bends_back_then_stops_on_tracking(robot, tmp_path):
    """A stage that moves at a third of its speed (friction) falls behind the plan: the bends wait
    for the tube, and once it is more than the tolerance behind its goal the run stops."""
    rig = emulator_rig()
    inject = InjectWhenStreaming("drag", 3, after_goals=0, watch_id=3, when=stage_pushed(rig, 0.5), fraction=0.3)
    try:
        with pytest.raises(ExecutionAborted, match="stage \\(id 3\\) does not follow its goal: the tube is") as e:
            execute(_plan(robot, push_mm=9.0), rig, robot, "sim", yes=True, log_path=tmp_path / "d.jsonl",
                    emulator_hook=inject)
    finally:
        inject.finish()
    off_mm = float(re.search(r"the tube is ([0-9.]+) mm off", str(e.value)).group(1))
    # beyond the tolerance (how far depends on when the cycles ran); the message rounds to 0.1 mm
    assert off_mm >= rig.stage.tracking_tolerance_mm
    ins = _cycles(read_log(tmp_path / "d.jsonl"), "insertion")
    lag = [r["goal_mm"] - r["measured_mm"] for r in ins]
    assert max(lag) > 0.9  # the tube fell behind the clock ...
    assert max(r["bends_at_mm"] - r["measured_mm"] for r in ins) <= rig.stage.mm_per_tick + LOG_MM  # ... the bends did not


def test_homing_asks_for_the_mark_and_a_stage_away_from_home_is_refused_unattended(robot, tmp_path):
    rig = emulator_rig()
    plan = _plan(robot)
    asked = []
    s = clean_run(lambda: execute(plan, rig, robot, "sim", log_path=tmp_path / "h.jsonl", stay=True,
                                  prompt=lambda q: asked.append(q) or ""), tmp_path / "h.jsonl", rig.timeout_s, "homing")
    assert s["ok"] and asked[0].startswith("set the tube at its home mark (the mark reads 0 mm")
    recs = read_log(tmp_path / "h.jsonl")
    assert [r["ticks"] for r in recs if r["event"] == "home"] == [rig.stage.home_ticks]
    with Emulator(rig.protocol, ids=(1, 2, 3)) as emu, Bus(emu.port, rig.baud, rig.protocol, timeout_s=rig.timeout_s) as bus:
        Executor(plan, rig, robot, yes=True, stay=True, log_path=tmp_path / "a.jsonl").run(bus)  # leaves it at 6 mm
        with pytest.raises(ExecutionAborted, match="stage reads 6.0 mm, not its home .*retract first"):
            Executor(plan, rig, robot, yes=True, log_path=tmp_path / "b.jsonl").run(bus)
    with pytest.raises(PlanFileError, match="beyond the insertion stage's travel"):  # the plan checker knows the stage
        Executor(make_plan(robot, kinds=("insertion",), duration_s=30.0, depth_mm=(HOME_MM, HOME_MM + 250.0),
                           amp_deg=(5.0, 5.0)), rig, robot, yes=True)


def test_the_high_voltage_output_follows_the_jet_phases_and_goes_off_in_a_safe_stop(robot, tmp_path):
    rig = emulator_rig(hv=replace(emulator_rig().hv, mode="output", pin=9))
    jet = np.r_[np.zeros(5, bool), np.ones(16, bool)]  # the sweep's first 5 knots jet-off (a lead-in)
    s, recs, emu = _run(robot, tmp_path, "hv", rig=rig, plan=_plan(robot, jet=jet), stay=True)
    assert s["ok"] and s["jet_changes"] == 2
    jets = [r for r in recs if r["event"] == "jet"]
    assert [(r["on"], r["via"]) for r in jets] == [(True, "output"), (False, "output")]
    assert [on for _, on in emu.board.hv_log] == [True, False]
    # on exactly while the sweep's jet-on phase ran: after the last jet-off cycle, before the first cycle after it
    sweep = [r for r in recs if r["event"] == "cycle" and r["phase"] == "sweep"]
    t_on, t_off = (abs_t(recs, r["t_s"]) for r in jets)
    first_on = next(i for i, r in enumerate(sweep) if abs_t(recs, r["t_s"]) > t_on)
    assert sweep[first_on - 1]["plan_t_s"] == pytest.approx(0.25, abs=1e-6)  # the jet-off phase ended on knot 5
    assert emu.board.hv_log[0][0] >= abs_t(recs, sweep[first_on - 1]["t_s"]) and emu.board.hv_log[1][0] <= t_off + 0.01
    # a servo's overload during the jet-on phase: the output is off in the stop. Injected on the
    # plan's progress (the output switched on, then 20 goals into the phase), not on a count of
    # goals from the start that a loaded machine reaches only in the retraction
    inject = InjectWhenStreaming("overload", 1, after_goals=20, when=hv_switched_on)
    try:
        with pytest.raises(ExecutionAborted, match="servo 1 \\(section1\\) reports overload.*high voltage off"):
            execute(_plan(robot, jet=jet), rig, robot, "sim", yes=True, log_path=tmp_path / "x.jsonl", emulator_hook=inject)
    finally:
        inject.finish()
    recs = read_log(tmp_path / "x.jsonl")
    (abort,) = [r for r in recs if r["event"] == "abort"]
    assert abort["phase"] == "sweep" and [on for _, on in inject.emu.board.hv_log] == [True, False]
    assert inject.emu.board.hv_log[-1][0] >= inject.t_inject and cycles_to_stop(recs, inject.t_inject) <= FAULT_CYCLES


def test_the_board_switches_the_high_voltage_off_when_the_host_goes_silent():
    clock = type("Clock", (), {"t": 10.0, "__call__": lambda self: self.t})()
    with Emulator(1, ids=(1,), board_id=200, clock=clock) as emu, Bus(emu.port, 1_000_000, 1, timeout_s=0.5, retries=0) as bus:
        bus.write(200, 12, bytes((50,)))  # watchdog 500 ms
        bus.write(200, 10, bytes((9,)))
        bus.write(200, 11, bytes((1,)))
        assert bus.read(200, 13, 1) == b"\x01"
        clock.t += 0.4
        assert bus.read(200, 13, 1) == b"\x01"  # heard within the watchdog
        clock.t += 0.6
        assert bus.read(200, 13, 1) == b"\x00"  # 600 ms of silence: off by itself, at 500 ms
        assert emu.board.hv_log == [(10.0, True), (pytest.approx(10.9), False)]
        with pytest.raises(Exception, match="range|data_limit"):
            bus.write(200, 10, bytes((28,)))  # not a pin the sketch lets the host drive


# ---- the pieces ----------------------------------------------------------------------------------
def test_depth_follower_never_runs_the_bends_ahead_of_the_tube():
    t = np.array([0.0, 1.0, 2.0, 3.0])
    d = np.array([0.0, 10.0, 10.0, 20.0])  # push, hold (the bends move on at 10 mm), push
    f = DepthFollower(t, d, tolerance_mm=0.1)
    assert f.advance(0.5, measured_mm=2.0) == pytest.approx(0.21)  # the clock says 5 mm, the tube is at 2
    assert f.advance(0.9, measured_mm=1.0) == pytest.approx(0.21)  # never back
    assert f.advance(1.8, measured_mm=9.95) == pytest.approx(1.8)  # on the plateau the clock leads, the tube is there
    assert f.advance(2.5, measured_mm=12.0) == pytest.approx(2.21) and not f.done
    assert f.advance(3.0, measured_mm=20.0) == 3.0 and f.done
    back = DepthFollower(t, d[::-1], tolerance_mm=0.1)  # a retraction: the depth falls
    assert back.sign == -1 and back.advance(0.5, measured_mm=18.0) == pytest.approx(0.21)
    for s_clock, m in ((1.0, 15.0), (2.0, 11.0), (2.9, 3.0)):
        back.advance(s_clock, m)
        assert back.lead_mm(m) <= 0.1 + 1e-12


def test_jet_runs_cut_a_segment_where_the_jet_changes():
    assert jet_runs(np.array([0, 0, 1, 1, 1, 0, 0], bool)) == [(0, 2, False), (2, 5, True), (5, 6, False)]
    assert jet_runs(np.array([1, 1, 1, 0], bool)) == [(0, 3, True)]  # the last knot's flag says nothing
    assert jet_runs(np.array([1], bool)) == [(0, 0, True)]


def test_between_grid_points_the_goal_lies_between_the_checked_setpoints(robot):
    plan = _plan(robot)
    sp = Executor(plan, emulator_rig(), robot, yes=True).setpoints[0]  # the insertion, with the stage
    for s in np.linspace(0, sp.duration_s, 997):
        g = sp.at(float(s))
        k, a = sp.index_at(float(s))
        j = min(k + 1, len(sp) - 1)
        for axis in range(2):
            lo, hi = sorted((sp.sent_ticks[k, axis], sp.sent_ticks[j, axis]))
            assert lo <= g.sent_ticks[axis] <= hi
        lo, hi = sorted((sp.stage_ticks()[k], sp.stage_ticks()[j]))
        assert lo <= g.stage_ticks <= hi
    assert sp.at(sp.t_s[7]).sent_ticks == [int(v) for v in sp.sent_ticks[7]]  # on the grid: exactly the setpoint


def test_only_a_run_with_questions_needs_the_operator(robot, monkeypatch):
    """Without --yes and no terminal to ask on: refused when there is something to ask (the high
    voltage by hand, the home mark), fine when there is not (the HV output, a bench sweep)."""
    monkeypatch.setattr("sys.stdin.isatty", lambda: False, raising=False)
    rig = emulator_rig()
    sweep = make_plan(robot, kinds=("sweep",), duration_s=1.0)
    with pytest.raises(ConfigError, match=r"prompts \(the high voltage on and off\)"):
        Executor(sweep, rig, robot).check_operator()
    Executor(sweep, rig.with_changes(hv=replace(rig.hv, mode="output")), robot).check_operator()
    with pytest.raises(ConfigError, match="the tube at its home mark"):
        Executor(_plan(robot), rig.with_changes(hv=replace(rig.hv, mode="output")), robot).check_operator()
