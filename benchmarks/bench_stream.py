"""Streaming against the MX-28 emulator at 1 Mbps: lateness, tracking and the bus limit, with the
insertion stage (three servos), at 200 and 500 Hz, on an idle and on a busy machine.

Set-up: the emulator runs in its own process (``python -m hw.emulator``, as ``espin emulator``
would), on a pseudo-terminal, with realistic wire time (bytes x 10 / baud) and return delay 0 (what
``espin execute`` writes on connect). Measured in one run:

1. **The executor** (the real ``hw.run.executor``: one SYNC_WRITE of three goals and one
   BULK_READ/SYNC_READ of three servos per cycle, the goal of the current time, the bends
   following the stage's measured depth, the JSON-lines log) running a hands-free insertion:
   p50/p99/max lateness of the cycle starts, late cycles (more than half a period), missed
   deadlines, setpoints skipped (none by construction), the tracking error of the bends (ticks,
   against a servo moving at its speed cap) and how far the tube lagged its goal and the bends
   led the tube (mm). "Busy": two processes spinning on the CPU for the whole run (this machine
   has two cores, shared with others: the load average is recorded).
2. **Unpaced round trips**, write + read-back as fast as possible, with our driver (two and
   three servos) and with ROBOTIS's ``dynamixel-sdk`` (the alternative a user would pick; two
   servos) on the same emulator: the ceiling each reaches, and the ratio.
3. **The bus limit**: bytes per cycle x 10 bits / baud for two servos and for three (the stage
   reads position, speed and load), and the cycle rate of the wire alone.

On the real rig the OpenCM's USB full-speed frames (1 ms) add to each round trip; the emulator on a
pty has none, so these are upper bounds for the host side. ``python -m benchmarks.bench_stream
--plot-docs`` also redraws ``docs/img/rig-run.png`` and ``rig-fault.png`` from fresh emulator runs.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from hw.bus import dynamixel as dx
from hw.bus.bus import Bus
from hw.bus.servo_facts import table
from hw.errors import ExecutionAborted
from hw.rig.axes import read_items, rig_axes
from hw.rig.rig import load_rig
from hw.run.executor import Executor, execute
from hw.run.runlog import read_log
from planner.model.actuation import default_tick_maps
from planner.model.kinematics import kinematics_for
from planner.model.limits import insertion_poses
from planner.model.robot import load_robot
from planner.plan import Plan, Segment, robot_block

BAUD = 1_000_000
HOME_MM = -73.3
"""The insertion starts with the base 73.3 mm behind the entry (the needle at it), as the planner's plans do."""


def _start_emulator(protocol: int, ids: str = "1,2,3"):
    proc = subprocess.Popen([sys.executable, "-m", "hw.emulator", "--protocol", str(protocol), "--ids", ids,
                             "--board-id", "-1", "--return-delay-us", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, stdin=subprocess.DEVNULL, text=True)
    port = proc.stdout.readline().strip()
    if not port.startswith("/dev/"):
        proc.kill()
        raise RuntimeError(f"emulator did not start (got {port!r})")
    return proc, port


def _stop(proc) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        proc.kill()


@contextlib.contextmanager
def _busy(on: bool, n: int = 2):
    """``n`` processes spinning on the CPU while the block runs (a busy machine), if ``on``."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n if on else 0)]
    try:
        time.sleep(0.3 if on else 0.0)  # let them take their share first
        yield
    finally:
        for p in procs:
            p.kill()
            p.wait()


def _segment(kind: str, t, th1, th2, depth) -> Segment:
    m = default_tick_maps(load_robot())
    n = len(t)
    kn = {"t_s": t, "depth_mm": depth, "roll_rad": np.zeros(n), "theta1_rad": th1, "theta2_rad": th2,
          "ticks1": m[0].to_ticks(th1), "ticks2": m[1].to_ticks(th2)}
    if kind == "insertion":  # the poses of its bends (the executor checks them against the kinematics)
        kn["base2phantom"], kn["tip_mm"] = insertion_poses(kn, np.eye(4), kinematics_for(load_robot()))
    else:
        kn["footprint_mm"] = np.zeros((n, 2))
    return Segment(kind, kn)


def _insertion_plan(robot, duration_s: float, push_mm_s: float = 5.0):
    """An insertion at ``push_mm_s`` with both sections bending along one ellipse a second
    (6 and 4 deg: 38 deg/s peak, under the shipped rig's 90), then a short sweep there."""
    n = int(duration_s * 50) + 1
    t = np.linspace(0, duration_s, n)
    ph = 2 * np.pi * t
    ins = _segment("insertion", t, np.radians(6.0) * np.sin(ph), np.radians(4.0) * (1 - np.cos(ph)),
                   HOME_MM + push_mm_s * t)
    sw = _segment("sweep", t[:2] * 0.1 / t[1], np.zeros(2), np.zeros(2), np.full(2, HOME_MM + push_mm_s * duration_s))
    return Plan(robot=robot_block(robot), target={"name": "bench"}, segments=[ins, sw],
                certificate={"ok": True, "checker": "bench", "min_clearance_mm": 1.0, "samples": n},
                phantom={"path": "bench", "sha256": "0" * 64, "units": "mm"})


def _figures(recs: list[dict], summary: dict, rig) -> dict:
    """What one logged run says about lateness and tracking."""
    cyc = [r for r in recs if r["event"] == "cycle" and r["phase"] == "insertion"]
    t = np.array([r["t_s"] for r in cyc])
    err = np.array([max(r["err_ticks"][:2]) for r in cyc if r["err_ticks"]])
    lag = np.array([r["goal_mm"] - r["measured_mm"] for r in cyc])
    lead = np.array([r["bends_at_mm"] - r["measured_mm"] for r in cyc])
    late = np.array([r["late_ms"] for r in cyc])
    deadlines = len(cyc) + summary["missed_deadlines"]
    return {"cycles": len(cyc), "achieved_hz": round(float((len(t) - 1) / (t[-1] - t[0])), 1),
            "late_ms_p50": round(float(np.percentile(late, 50)), 4), "late_ms_p99": round(float(np.percentile(late, 99)), 4),
            "late_ms_max": round(float(late.max()), 4),
            "late_cycles_fraction": round(float(np.mean(late > 1e3 / rig.stream_rate_hz / 2)), 4),
            "missed_deadlines_fraction": round(summary["missed_deadlines"] / max(1, deadlines), 4),
            "tracking_ticks_p50": int(np.percentile(err, 50)), "tracking_ticks_p99": int(np.percentile(err, 99)),
            "tracking_ticks_max": int(err.max()), "tube_lag_mm_p99": round(float(np.percentile(lag, 99)), 3),
            "bends_lead_mm_max": round(float(lead.max()), 4), "timeouts": summary["timeouts"],
            "bytes_per_cycle": round((summary["bus_tx_bytes"] + summary["bus_rx_bytes"]) / max(1, summary["cycles"]), 1)}


def stream_with_executor(protocol: int, rate_hz: float, duration_s: float, log_path: Path, busy: bool = False) -> dict:
    """The executor on a hands-free insertion with the stage, against an emulator process."""
    robot = load_robot()
    # 50 ms read-back timeout as for --port sim: measure lateness and tracking, not how long the OS
    # may pause the emulator process on a shared machine
    rig = load_rig().with_changes(protocol=protocol, stream_rate_hz=rate_hz, timeout_s=0.05)
    proc, port = _start_emulator(protocol)
    aborted = None
    load0 = os.getloadavg()[0]
    try:
        with _busy(busy), Bus(port, BAUD, protocol, timeout_s=rig.timeout_s) as bus:
            try:
                s = Executor(_insertion_plan(robot, duration_s), rig, robot, yes=True, stay=True,
                             segments=("insertion",), log_path=log_path).run(bus)
            except ExecutionAborted as e:  # report it: a stop under load is a result too
                s, aborted = e.details["summary"], str(e)
            load1 = os.getloadavg()[0]
    finally:
        _stop(proc)
    return {"protocol": protocol, "target_hz": rate_hz, "machine": "busy" if busy else "idle",
            "loadavg_1min": [round(load0, 2), round(load1, 2)], **_figures(read_log(log_path), s, rig),
            "aborted": aborted}


def _read_spec(protocol: int, stage: bool) -> list[tuple[int, int, int]]:
    """What the executor reads each cycle: the sections, and the stage's position, speed and load."""
    return read_items(rig_axes(load_rig(), stage), protocol)


def roundtrips_ours(protocol: int, n: int, stage: bool = False) -> dict:
    """Unpaced SYNC_WRITE + read-back of two servos (or three, the stage's as the executor reads it)."""
    proc, port = _start_emulator(protocol)
    ids = [1, 2, 3] if stage else [1, 2]
    try:
        with Bus(port, BAUD, protocol, timeout_s=0.05) as bus:
            g = table(protocol)["goal_position"]
            for i in ids:
                bus.write_field(i, "torque_enable", 1)
            items = _read_spec(protocol, stage)
            dt = []
            tx0, rx0 = bus.stats.tx_bytes, bus.stats.rx_bytes
            for k in range(n):
                t0 = time.perf_counter()
                bus.sync_write(g.address, g.size, {i: 2048 + (k % 50) * (-1) ** i for i in ids})
                bus.read_items(items)
                dt.append(time.perf_counter() - t0)
            nbytes = (bus.stats.tx_bytes - tx0 + bus.stats.rx_bytes - rx0) / n
    finally:
        _stop(proc)
    dt = np.array(dt)
    return {"servos": len(ids), "rate_hz": round(float(1 / dt.mean()), 1),
            "roundtrip_ms_p50": round(float(np.median(dt) * 1e3), 4),
            "roundtrip_ms_p99": round(float(np.percentile(dt, 99) * 1e3), 4), "bytes_per_cycle": nbytes}


def roundtrips_sdk(protocol: int, n: int) -> dict:
    import dynamixel_sdk as sdk  # optional (the dev extra): only this comparison needs ROBOTIS's SDK

    proc, port = _start_emulator(protocol)
    try:
        ph = sdk.PortHandler(port)
        ph.openPort()
        ph.setBaudRate(BAUD)
        pk = sdk.PacketHandler(float(protocol))
        goal, pos, size = (30, 36, 2) if protocol == 1 else (116, 132, 4)
        for i in (1, 2):
            pk.write1ByteTxRx(ph, i, 24 if protocol == 1 else 64, 1)
        sw = sdk.GroupSyncWrite(ph, pk, goal, size)
        sr = None
        if protocol == 2:
            sr = sdk.GroupSyncRead(ph, pk, pos, size)
            sr.addParam(1)
            sr.addParam(2)
        dt = []
        fails = 0
        for k in range(n):
            t0 = time.perf_counter()
            sw.clearParam()
            for i, v in ((1, 2048 + k % 50), (2, 2048 - k % 50)):
                sw.addParam(i, list(int(v).to_bytes(size, "little")))
            sw.txPacket()
            if protocol == 1:  # GroupBulkRead.txRxPacket raises TypeError in 4.1.0: the documented workaround
                pk.bulkReadTx(ph, [size, 1, pos, size, 2, pos], 6)
                ok = all(pk.rxPacket(ph)[1] == sdk.COMM_SUCCESS for _ in range(2))
            else:
                ok = sr.txRxPacket() == sdk.COMM_SUCCESS
            fails += not ok
            dt.append(time.perf_counter() - t0)
        ph.closePort()
    finally:
        _stop(proc)
    dt = np.array(dt)
    return {"rate_hz": round(float(1 / dt.mean()), 1), "roundtrip_ms_p50": round(float(np.median(dt) * 1e3), 4),
            "roundtrip_ms_p99": round(float(np.percentile(dt, 99) * 1e3), 4), "failed_reads": fails}


def wire_bytes(protocol: int, stage: bool = False) -> int:
    """Bytes on the wire for one cycle: SYNC_WRITE of the goals + the read-back and its answers
    (two servos, or three with the stage's position, speed and load)."""
    g = table(protocol)["goal_position"]
    items = _read_spec(protocol, stage)
    ids = [i for i, _, _ in items]
    sw = dx.encode_instruction(protocol, 0xFE, dx.SYNC_WRITE, dx.sync_write_params(protocol, g.address, g.size,
                                                                                    {i: 0 for i in ids}))
    if protocol == 1:
        rd = dx.encode_instruction(1, 0xFE, dx.BULK_READ, dx.bulk_read_params_p1(items))
    else:
        rd = dx.encode_instruction(2, 0xFE, dx.SYNC_READ, dx.sync_read_params_p2(items[0][1], items[0][2], ids))
    return len(sw) + len(rd) + sum(len(dx.encode_status(protocol, i, 0, bytes(n))) for i, _, n in items)


def _sweep_plan(robot, duration_s: float):
    """A bench sweep (two servos): one ellipse a second, 6 and 4 deg (for the docs' figures)."""
    n = int(duration_s * 50) + 1
    t = np.linspace(0, duration_s, n)
    ph = 2 * np.pi * t
    seg = _segment("sweep", t, np.radians(6.0) * np.sin(ph), np.radians(4.0) * (1 - np.cos(ph)), np.zeros(n))
    return Plan(robot=robot_block(robot), target={"name": "bench"}, segments=[seg],
                certificate={"ok": True, "checker": "bench", "min_clearance_mm": 1.0, "samples": n},
                bench={"standoff_mm": 120.0})


def plot_log(log_path, out_png, title: str = "") -> Path:
    """Commanded vs present ticks of the section servos, the stage's goal, measured depth and the
    depth the bends were at (when the log has a stage), and the lateness, from an execute log."""
    # matplotlib only for --plot-docs: the benchmark run itself draws nothing
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_log(log_path)
    cyc = [r for r in recs if r["event"] == "cycle" and r["present"] is not None]
    t = np.array([r["t_s"] for r in cyc])
    sent, pres = np.array([r["sent"] for r in cyc]), np.array([r["present"] for r in cyc])
    stage = [r for r in cyc if "bends_at_mm" in r]
    n = 3 + bool(stage)
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.2 * n + 0.5), sharex=True, gridspec_kw={"height_ratios": [2] * (n - 1) + [1]})
    for k, ax in enumerate(axes[:2]):
        ax.plot(t, sent[:, k], lw=1.2, label="commanded (sent) ticks")
        ax.plot(t, pres[:, k], lw=1.0, ls="--", label="present ticks (read back)")
        ax.set_ylabel(f"servo {k + 1} (section{k + 1})\n[ticks]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    if stage:
        ts = np.array([r["t_s"] for r in stage])
        for key, label, ls in (("goal_mm", "stage goal (by the clock)", "-"), ("measured_mm", "tube measured", "--"),
                               ("bends_at_mm", "depth the bends are at", ":")):
            axes[2].plot(ts, [r[key] for r in stage], ls=ls, lw=1.1, label=label)
        axes[2].set_ylabel("tube mark [mm]")
        axes[2].legend(loc="upper left", fontsize=8)
        axes[2].grid(alpha=0.3)
    late = [(r["t_s"], r["late_ms"]) for r in cyc if r.get("late_ms") is not None]
    if late:
        lt = np.array(late)
        axes[-1].plot(lt[:, 0], lt[:, 1], ".", ms=2)
    axes[-1].set_ylabel("cycle lateness [ms]")
    axes[-1].set_xlabel("time since start [s]")
    axes[-1].grid(alpha=0.3)
    for r in recs:
        if r["event"] == "abort":
            for ax in axes:
                ax.axvline(r["stopped_t_s"], color="red", lw=1)
            axes[0].set_title(f"stopped: {r['fault']}", color="red", fontsize=9, loc="right")
    fig.suptitle(title or Path(log_path).name, fontsize=10)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def bus_limits() -> dict:
    """The wire's cycle-rate ceiling for two and for three servos, both protocols."""
    out = {}
    for protocol in (1, 2):
        for stage in (False, True):
            wb = wire_bytes(protocol, stage)
            out[f"p{protocol}_{3 if stage else 2}_servos"] = {"wire_bytes_per_cycle": wb,
                                                              "wire_ms_per_cycle": round(wb * 10 / BAUD * 1e3, 3),
                                                              "wire_limit_hz": round(BAUD / (10 * wb), 1)}
    return out


def run(quick: bool = False) -> dict:
    duration = 2.0 if quick else 6.0
    n = 500 if quick else 3000
    out: dict = {"baud": BAUD, "emulator": "hw.emulator in its own process, return delay 0, wire time modelled",
                 "workload": f"hands-free insertion with the stage, {duration:g} s at 5 mm/s, both sections bending",
                 "cpus": os.cpu_count(), "loadavg_1min_before": round(os.getloadavg()[0], 2),
                 "bus_limits": bus_limits()}
    with tempfile.TemporaryDirectory() as tmp:
        for protocol in (1, 2):
            res = {}
            for rate in (200.0, 500.0):
                for busy in (False, True):
                    key = f"executor_{int(rate)}hz_{'busy' if busy else 'idle'}"
                    res[key] = stream_with_executor(protocol, rate, duration, Path(tmp) / f"p{protocol}-{key}.jsonl", busy)
            ours2, ours3, theirs = roundtrips_ours(protocol, n), roundtrips_ours(protocol, n, stage=True), \
                roundtrips_sdk(protocol, n)
            res.update(unpaced_ours_2_servos=ours2, unpaced_ours_3_servos=ours3, unpaced_dynamixel_sdk_2_servos=theirs,
                       ours_over_sdk_rate=round(ours2["rate_hz"] / theirs["rate_hz"], 2),
                       ours_3_servos_fraction_of_wire_limit=round(
                           ours3["rate_hz"] / out["bus_limits"][f"p{protocol}_3_servos"]["wire_limit_hz"], 3))
            out[f"p{protocol}"] = res
    out["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
    e = out["p1"]["executor_500hz_idle"]
    out["goal_500hz_with_readback_met"] = bool(e["achieved_hz"] >= 495 and e["late_ms_p99"] <= 1.0)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.bench_stream")
    ap.add_argument("--plot-docs", action="store_true", help="redraw docs/img/rig-run.png from a fresh emulator run")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    if args.plot_docs:
        with tempfile.TemporaryDirectory() as tmp:
            log = Path(tmp) / "run.jsonl"
            stream_with_executor(1, 200.0, 3.0, log)
            plot_log(log, "docs/img/rig-run.png", "espin execute on the emulator: a 3 s hands-free insertion at 200 Hz, "
                                                  "protocol 1 (the stage: servo 3)")
            # the same run with servo 2 overloading after 1.2 s: the stop, as the log shows it
            robot = load_robot()
            log2 = Path(tmp) / "fault.jsonl"
            try:
                execute(_sweep_plan(robot, 2.0), load_rig(), robot, "sim", yes=True, log_path=log2,
                        emulator_hook=lambda emu: threading.Timer(1.2, lambda: emu.inject("overload", 2)).start())
            except ExecutionAborted:
                pass
            plot_log(log2, "docs/img/rig-fault.png", "a sweep, servo 2 overloads at 1.2 s: safe stop")
            # the insertion again, the stage dragging at 40 % of its speed from 1 s on: the bends wait
            # for the tube, and once it is 1 mm behind its goal the run stops (the stage first)
            log3 = Path(tmp) / "drag.jsonl"
            try:
                execute(_insertion_plan(robot, 3.0), load_rig(), robot, "sim", yes=True, stay=True,
                        segments=("insertion",), log_path=log3,
                        emulator_hook=lambda emu: threading.Timer(1.0, lambda: emu.inject("drag", 3, fraction=0.4)).start())
            except ExecutionAborted:
                pass
            plot_log(log3, "docs/img/rig-stage-drag.png",
                     "the insertion, the stage dragging at 40 % of its speed from 1 s: the bends wait, then a safe stop")
        print("wrote docs/img/rig-run.png, docs/img/rig-fault.png, docs/img/rig-stage-drag.png")
        return 0
    print(json.dumps(run(args.quick), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
