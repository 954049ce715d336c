"""The streaming executor against the emulator on a real pty: complete runs, connect-time checks,
operator prompts, and every injected fault ending in a safe stop: the hold as the next goal every
servo takes after the detecting cycle, within the cycles that make 100 ms on the shipped rig, with
the right message and an intact log (milliseconds measured and printed, never judged:
tests/hw_runs.py)."""

from __future__ import annotations

import json
import re
import signal

import numpy as np
import pytest
from hw_runs import (
    EMULATOR_TIMEOUT_S,
    InjectWhenStreaming,
    abs_t,
    bend_reached,
    clean_run,
    cycles_to_stop,
    emulator_rig,
    last_goals_taken,
    note_retry,
    stall_explains_timeout,
    stop_latency_ms,
)
from test_hw_plans import make_plan

from hw.bus.bus import Bus
from hw.emulator.emulator import Emulator
from hw.errors import ExecutionAborted, StopRun
from hw.rig.axes import rig_axes
from hw.rig.rig import load_rig
from hw.run.executor import Executor, execute
from hw.run.monitor import FaultMonitor
from hw.run.runlog import read_log
from planner.core.errors import ConfigError
from planner.model.actuation import default_tick_maps

SAFE_STOP_S = 0.100


def _rig(**kw):
    """The shipped rig for the emulator (tests/hw_runs.py: its read-back timeout that of --port
    sim; three misses in a row stop), with changes."""
    return emulator_rig(**kw)


def _clean_run(plan, rig, robot, port, *, log_path, reset=None, **kw):
    """``execute`` for a run that should complete; re-run once only after a proven emulator
    stall (tests/hw_runs.py), any other stop fails."""
    return clean_run(lambda: execute(plan, rig, robot, port, log_path=log_path, **kw), log_path, rig.timeout_s,
                     "a clean executor run", reset)


def _check_log_intact(path):
    lines = open(path).read().splitlines()
    recs = [json.loads(line) for line in lines]  # every line is whole JSON
    assert recs[0]["event"] == "start" and recs[-1]["event"] == "summary"
    return recs


@pytest.mark.parametrize("protocol", [1, 2])
def test_complete_run_tracks_the_plan_and_logs_every_cycle(robot, tmp_path, protocol):
    rig = _rig(protocol=protocol)
    plan = make_plan(robot, duration_s=0.5)
    seen = {}
    log = tmp_path / "run.jsonl"
    s = _clean_run(plan, rig, robot, "sim", yes=True, log_path=log, emulator_hook=lambda e: seen.update(emu=e))
    assert s["ok"] and s["reason"] == "completed"
    recs = _check_log_intact(log)
    cyc = [r for r in recs if r["event"] == "cycle" and r["phase"] == "sweep"]
    # every deadline of the 0.5 s had a cycle or is counted as missed (the next cycle then sent the
    # goal of its own time: nothing is skipped), and the last cycle sent the plan's last setpoint
    assert len(cyc) == s["stream_cycles"]
    assert 0.5 * rig.stream_rate_hz + 1 <= len(cyc) + s["missed_deadlines"] <= 0.5 * rig.stream_rate_hz + 2
    assert cyc[-1]["plan_t_s"] == pytest.approx(0.5) and cyc[-1]["sent"] == [
        int(v) for v in default_tick_maps(robot)[0].to_ticks(plan.segments[0].knots["theta1_rad"][-1:])] + \
        [int(default_tick_maps(robot)[1].to_ticks(plan.segments[0].knots["theta2_rad"][-1]))]
    assert s["max_tracking_error_ticks"] <= rig.tracking_tolerance_ticks
    # every missing read-back is accounted for as a timeout or a checksum error (a busy machine has some)
    assert sum(r["present"] is None for r in cyc) <= s["timeouts"] + s["checksum_errors"]
    emu = seen["emu"]
    for servo in rig.servos:  # the servo's own limits were set, and no goal ever left them
        es = emu.servos[servo.id]
        assert (es.get("min_position"), es.get("max_position")) == (servo.min_ticks, servo.max_ticks)
        assert es.rejected_goals == []
        goals = np.array([g for _, g in es.goal_log])
        assert goals.min() >= servo.min_ticks and goals.max() <= servo.max_ticks
        assert es.get("return_delay") == round(rig.return_delay_us / 2)
    # the last setpoint was reached: present equals the final command
    last = [r for r in cyc if r["present"] is not None][-1]
    assert last["present"] == pytest.approx(last["sent"], abs=rig.tracking_tolerance_ticks)
    # t_s is monotonic in the log
    ts = [r["t_s"] for r in recs if "t_s" in r and r["event"] == "cycle"]
    assert all(b >= a for a, b in zip(ts, ts[1:], strict=False))


FAULTS = [
    ("mute", 2, {}, "read-backs without an answer in time", "timeout"),
    ("corrupt", 1, {}, "corrupted read-backs in a row", "checksum"),
    ("overload", 1, {}, "servo 1 \\(section1\\) reports overload", "overload"),
    ("overheating", 2, {}, "servo 2 \\(section2\\) reports overheating", "overheating"),
    ("slow", 1, {"delay_s": 10 * EMULATOR_TIMEOUT_S}, "without an answer in time.*too slowly", "timeout"),
    ("vanish", None, {}, "vanished", "port_vanished"),
    ("push", 1, {}, "tracking error of section1", "tracking"),
    ("interrupt", None, {}, "interrupted by the operator", "interrupt"),
]

CYCLES_TO_STOP = {"mute": 4, "corrupt": 4, "slow": 4, "overload": 2, "overheating": 2, "vanish": 2, "push": 3,
                  "interrupt": 2}
"""Most cycles from an injection to the stop, the decisive one included: the one in flight when
it came, then what the monitor needs (three misses in a row; a servo's error bit at once; a
tracking error on two cycles in a row; a vanished port or Ctrl-C at once)."""


def test_the_cycles_to_a_stop_make_100ms_on_the_shipped_rig():
    """Each cycle of the shipped rig lasts at most its period, or its read-back timeout when the
    answer does not come: the cycles each fault needs are within 100 ms."""
    rig = load_rig()
    for kind, n in CYCLES_TO_STOP.items():
        assert n * max(1.0 / rig.stream_rate_hz, rig.timeout_s) <= SAFE_STOP_S, kind


def _fault_run(robot, tmp_path, rig, kind, sid, kw, attempt):
    """One run with ``kind`` injected a quarter into the 0.8 s sweep (the plan's point where
    section 2 has bent half its way, whatever cycles a loaded machine dropped); (error, log
    records, abort record, emulator, injector)."""
    log = tmp_path / f"{kind}-{attempt}.jsonl"
    plan = make_plan(robot, duration_s=0.8)
    quarter = float(np.interp(0.2, plan.segments[0].knots["t_s"], plan.segments[0].knots["theta2_rad"]))
    inject = InjectWhenStreaming(kind, sid, after_goals=0, when=bend_reached(rig, robot, 2, quarter), **kw)
    try:
        with pytest.raises(ExecutionAborted) as ei:
            execute(plan, rig, robot, "sim", yes=True, log_path=log, emulator_hook=inject)
    finally:
        inject.finish()
    recs = _check_log_intact(log)  # whole JSON lines, start ... summary, after every kind of stop
    (abort,) = [r for r in recs if r["event"] == "abort"]
    return ei.value, recs, abort, inject.emu, inject


def _servo_side_stop_s(recs, abort, rig, emu, kind) -> float:
    """When the stop reached the servos, on the emulator's clock: the time stamp of the hold goal
    in each servo's own goal log (the last goal it took). A vanished device hears nothing: then
    the executor's detection time, on the same clock. For the printed latency only."""
    if kind == "vanish":
        return abs_t(recs, abort["detected_t_s"])
    return max(emu.servos[servo.id].goal_log[-1][0] for servo in rig.servos)


def _check_stop_is_the_next_goal(recs, abort, rig, emu, kind) -> None:
    """On every servo's side, in the order the bus delivered them: the last goal it took is the
    hold (its read-back position, the abort's ``held_ticks``), and the one before it is the plan
    setpoint of the cycle that detected the fault (the last cycle logged): no other setpoint went
    out between the detection and the stop, and none after it. Ctrl-C may land between a cycle's
    write and its log line, so there only the hold is checked; a vanished device hears nothing."""
    if kind == "vanish":
        assert abort["held_ticks"] is None and "port gone" in abort["stop_action"]
        return
    held = abort["held_ticks"]
    assert held is not None
    detecting = [r for r in recs if r["event"] == "cycle"][-1]
    assert detecting["t_s"] <= abort["detected_t_s"]
    for k, servo in enumerate(rig.servos):  # every servo hears the broadcast, muted or not
        before, hold = last_goals_taken(emu, servo.id)
        assert hold == int(np.clip(held[k], servo.min_ticks, servo.max_ticks)), servo.id
        if kind != "interrupt":
            assert before == detecting["sent"][k], (servo.id, before, detecting["sent"])


@pytest.mark.parametrize("protocol", [1, 2])
@pytest.mark.parametrize("case", FAULTS, ids=[f[0] for f in FAULTS])
def test_every_fault_ends_in_a_safe_stop_as_the_next_goal_of_every_servo(robot, tmp_path, protocol, case, request):
    """After the cycle that detects the fault, the next goal every servo takes is the hold, with
    no plan setpoint in between or after (the emulator's goal logs); the stop comes within the
    cycles of :data:`CYCLES_TO_STOP` (100 ms on the shipped rig: the test above). Milliseconds
    (injection to the servos' hold goal, detection to the hold broadcast) are printed as
    measurements, not judged: a loaded machine runs late cycles. A run is repeated only if it
    stopped *before* the injection on timeouts that an emulator stall explains; a wrong class,
    message, order or a stop after too many cycles fails at once. ``case``: (fault kind, servo
    id, injection options, expected message, expected fault)."""
    kind, sid, kw, message, fault = case
    if kind == "interrupt":  # Ctrl-C as Python sees it, even where SIGINT is ignored (a background job)
        old = signal.signal(signal.SIGINT, signal.default_int_handler)
        request.addfinalizer(lambda: signal.signal(signal.SIGINT, old))
    rig = _rig(protocol=protocol)
    for attempt in (1, 2):
        err, recs, abort, emu, inject = _fault_run(robot, tmp_path, rig, kind, sid, kw, attempt)
        early = inject.t_inject is None or abs_t(recs, abort["detected_t_s"]) < inject.t_inject
        if not early:
            break
        why = stall_explains_timeout(recs, rig.timeout_s, emu)
        assert attempt == 1 and why is not None, f"stopped before the fault was injected: {abort['reason']}"
        note_retry(f"fault run {kind} P{protocol}", why)
    assert re.search(message, str(err)), str(err)
    assert err.exit_code == (130 if kind == "interrupt" else 7)
    assert abort["fault"] == fault and recs[-1]["ok"] is False and recs[-1]["fault"] == fault
    _check_stop_is_the_next_goal(recs, abort, rig, emu, kind)
    cycles = cycles_to_stop(recs, inject.t_inject)
    assert cycles <= CYCLES_TO_STOP[kind]
    # nothing was streamed after the stop
    assert not [r for r in recs if r["event"] == "cycle" and r["t_s"] > abort["stopped_t_s"]]
    latency = _servo_side_stop_s(recs, abort, rig, emu, kind) - inject.t_inject
    reached = "its detection (nothing reaches a vanished device)" if kind == "vanish" else "the servos' hold goal"
    print(f"safe stop after {kind} (P{protocol}): {cycles} cycles; measured {latency * 1e3:.1f} ms from injection "
          f"to {reached}, {stop_latency_ms(recs):.2f} ms from detection to the hold broadcast")


def test_torque_off_on_abort_when_configured(robot, tmp_path):
    rig = _rig(torque_off_on_abort=True)
    inject = InjectWhenStreaming("mute", 2, after_goals=20)
    try:
        with pytest.raises(ExecutionAborted, match="torque off"):
            execute(make_plan(robot, duration_s=0.5), rig, robot, "sim", yes=True, log_path=tmp_path / "l.jsonl",
                    emulator_hook=inject)
    finally:
        inject.finish()
    assert inject.t_inject is not None
    assert inject.emu.servos[1].get("torque_enable") == inject.emu.servos[2].get("torque_enable") == 0


def test_refuses_a_servo_that_is_already_shut_down(robot, tmp_path):
    with pytest.raises(ExecutionAborted, match="servo 2 \\(section2\\) reports overheating before the start"):
        execute(make_plan(robot), _rig(), robot, "sim", yes=True, log_path=tmp_path / "l.jsonl",
                emulator_hook=lambda e: e.inject("overheating", 2))


def test_refuses_a_servo_that_is_not_an_mx28(robot, tmp_path):
    def hook(emu):
        emu.servos[1].set("model_number", 12)  # an AX-12
    with pytest.raises(ExecutionAborted, match="servo 1 \\(section1\\) is model 12, expected an MX-28"):
        execute(make_plan(robot), _rig(), robot, "sim", yes=True, log_path=tmp_path / "l.jsonl", emulator_hook=hook)


def test_slow_move_to_an_offset_start_pose(robot, tmp_path):
    plan = make_plan(robot, duration_s=0.3)
    for k in ("theta2_rad",):  # start section 2 bent: the servos begin at 2048 and must move there slowly
        plan.segments[0].knots[k] = plan.segments[0].knots[k] + np.radians(4.0)
    m = default_tick_maps(robot)
    plan.segments[0].knots["ticks2"] = m[1].to_ticks(plan.segments[0].knots["theta2_rad"])
    s = _clean_run(plan, _rig(), robot, "sim", yes=True, log_path=tmp_path / "l.jsonl")
    assert s["ok"]
    recs = read_log(tmp_path / "l.jsonl")
    approach = [r for r in recs if r["event"] == "cycle" and r["phase"] == "approach_sweep"]
    assert len(approach) > 3  # it took several polls at the slow start speed
    p = np.array([r["present"][1] for r in approach if r["present"] is not None])
    assert np.all(np.diff(p) >= 0) and p[-1] >= approach[-1]["sent"][1] - 1


def test_manual_insertion_prompts_in_the_benchs_words(robot, tmp_path):
    """--manual-insertion: the operator pushes the tube at every depth step, told what the mark on
    the tube must read (from 0 at home, never the plan's negative depth); the bends are set for a
    depth once it is confirmed."""
    plan = make_plan(robot, kinds=("insertion", "sweep"), duration_s=0.3, depth_mm=(-73.3, -53.3))
    asked = []
    s = _clean_run(plan, _rig(), robot, "sim", log_path=tmp_path / "l.jsonl", prompt=lambda q: asked.append(q) or "",
                   reset=asked.clear, manual_insertion=True, stay=True)
    assert s["ok"]
    tube = [q for q in asked if "mark reads" in q]
    # -73.3 -> -53.3 mm in 5 mm steps: the mark reads 0, 5, 10, 15, 20
    assert tube[2] == "push the tube in until the mark reads 10 mm (step 3 of 5), then press Enter (q + Enter stops): "
    assert len(tube) == 5 and "mark reads 20 mm (step 5 of 5)" in tube[-1]
    assert not any("-" in q.split("reads")[1].split("mm")[0] for q in tube)
    # the sweep's jet phase: the high voltage asked for by name, on before it and off after
    hv = [q for q in asked if "high voltage" in q]
    assert hv[0].startswith("switch the high voltage ON") and hv[-1].startswith("switch the high voltage OFF")
    recs = read_log(tmp_path / "l.jsonl")
    assert [r["pushed_mm"] for r in recs if r["event"] == "prompt" and "pushed_mm" in r] == pytest.approx(
        [0, 5, 10, 15, 20], abs=0.6)


def test_operator_can_stop_at_a_prompt(robot, tmp_path):
    plan = make_plan(robot, kinds=("insertion",), duration_s=0.3)
    answers = iter(["", "q"])
    with pytest.raises(ExecutionAborted, match="stopped by the operator at insertion step 2") as e:
        execute(plan, _rig(), robot, "sim", log_path=tmp_path / "l.jsonl", prompt=lambda q: next(answers),
                manual_insertion=True)
    _check_log_intact(tmp_path / "l.jsonl")
    assert "to take the tube out: espin execute PLAN --retract --manual-insertion" in str(e.value)


def test_segments_option_selects_sweep_only(robot, tmp_path):
    plan = make_plan(robot, kinds=("insertion", "sweep"), duration_s=0.2)
    s = _clean_run(plan, _rig(), robot, "sim", segments=("sweep",), log_path=tmp_path / "l.jsonl", stay=True, yes=True)
    recs = read_log(tmp_path / "l.jsonl")
    assert s["ok"] and not [r for r in recs if r["event"] == "prompt"]
    assert recs[0]["segments"] == ["sweep"] and recs[0]["phases"] == [["sweep", True]]


def test_dry_run_opens_no_port(robot):
    d = execute(make_plan(robot), _rig(), robot, "/dev/ttyESPIN_NOPE", yes=True, dry_run=True)
    assert d["dry_run"] and d["segments"][0]["setpoints"] == 81
    assert d["segments"][0]["ticks_max"][0] <= _rig().servos[0].max_ticks


def test_emulator_with_a_separate_process_port(robot, tmp_path):
    """The executor on a /dev/pts/N that another Emulator owns (the 'espin emulator' workflow)."""
    rig = _rig(protocol=2)
    emus = []

    def once():
        with Emulator(2, ids=(1, 2)) as emu, Bus(emu.port, 1_000_000, 2, timeout_s=rig.timeout_s) as bus:
            emus.append(emu)
            ex = Executor(make_plan(robot, duration_s=0.2), rig, robot, yes=True, log_path=tmp_path / "l.jsonl")
            ex.emulator = emu  # its stalls go into the summary: the proof a re-run needs
            return ex.run(bus)

    s = clean_run(once, tmp_path / "l.jsonl", rig.timeout_s, "an executor run on another emulator's pty")
    assert s["ok"] and 41 <= s["stream_cycles"] + s["missed_deadlines"] <= 42


def test_without_a_stage_yes_cannot_push_the_tube(robot, tmp_path):
    """With nobody to push the tube and no stage, --yes cannot run an insertion: it is refused
    before anything moves (it must not stream the insertion and assume the tube arrived)."""
    plan = make_plan(robot, kinds=("insertion",), duration_s=0.3)
    with pytest.raises(ConfigError, match="moved by hand .* which --yes cannot do"):
        execute(plan, _rig(stage=None), robot, "sim", yes=True, log_path=tmp_path / "l.jsonl")
    assert not (tmp_path / "l.jsonl").exists()


@pytest.mark.parametrize("fault", ["overheating", "overload"])
def test_a_protocol_2_alert_is_named_from_the_hardware_error_status(fault):
    """Regression: under load a P2 stop said "reports hardware_alert" (the status was read before
    the safe stop, within the 10 ms read-back timeout). The emulator sets the alert bit and the
    Hardware Error Status; the servo then answers 50 ms late (a busy machine): the stop is at once
    a hardware alert and, read after the safe stop, named by the status."""
    rig = load_rig().with_changes(protocol=2)  # the shipped 10 ms read-back timeout
    mon = FaultMonitor(rig, rig_axes(rig, False))
    with Emulator(2, ids=rig.ids) as emu, Bus(emu.port, rig.baud, 2, timeout_s=rig.timeout_s) as bus:
        emu.inject(fault, 2)
        rb = next(rb for rb in (mon.read_back(bus) for _ in range(200)) if rb.present is not None)
        assert {"id": 2, "faults": ["hardware_alert"]} in rb.faults
        emu.inject("slow", 2, delay_s=0.05)  # longer than every try at the rig's own timeout
        with pytest.raises(StopRun) as e:
            mon.decide(rb, [2048, 2048])
        assert e.value.fault == "hardware_alert" and e.value.servo == 2
        named = mon.name_alert(bus, e.value)
    assert named.fault == fault and str(named) == f"servo 2 (section2) reports {fault}"


def test_an_alert_whose_status_cannot_be_read_says_so():
    rig = _rig(protocol=2)
    mon = FaultMonitor(rig, rig_axes(rig, False))
    with Emulator(2, ids=rig.ids) as emu, Bus(emu.port, rig.baud, 2, timeout_s=rig.timeout_s) as bus:
        emu.inject("mute", 2)
        named = mon.name_alert(bus, mon.servo_fault(2, ["hardware_alert"]))
    assert named.fault == "hardware_alert" and "could not be read" in str(named)
