"""Stream rate and jitter against the MX-28 emulator at 1 Mbps, and bus occupancy vs the wire limit.

Set-up: the emulator runs in its own process (``python -m hw.emulator``, as ``espin emulator``
would), on a pseudo-terminal, with realistic wire time (bytes x 10 / baud) and return delay 0 (what
``espin execute`` writes on connect). Three measurements, in one run:

1. **Executor streaming** (the real ``hw.executor`` loop: SYNC_WRITE + BULK_READ/SYNC_READ of two
   servos per cycle, monotonic deadlines, JSON-lines log) of a sweep at 500 Hz and 1000 Hz: the
   achieved setpoint rate, the lateness of each cycle start (jitter: p50/p99/max) and deadline misses.
2. **Unpaced round trips**, write + read-back of two servos as fast as possible, with our driver and
   with ROBOTIS's ``dynamixel-sdk`` (the alternative a user would pick) on the same emulator: the
   ceiling each reaches, and the ratio.
3. **Bus occupancy**: bytes per cycle x 10 bits / baud, as a fraction of the cycle period, and the
   theoretical cycle rate of the wire alone.

On the real rig the OpenCM's USB full-speed frames (1 ms) add to each round trip; the emulator on a
pty has none, so these are upper bounds for the host side. ``python -m benchmarks.bench_stream
--plot-docs`` also redraws ``docs/img/rig-run.png`` (commanded vs present ticks of a logged run).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from hw import dynamixel as dx
from hw.bus import Bus
from hw.errors import ExecutionAborted
from hw.executor import Executor, execute
from hw.mx28 import table
from hw.rig import load_rig
from hw.runlog import read_log
from planner.model.actuation import default_tick_maps
from planner.model.robot import load_robot
from planner.plan import Plan, Segment, robot_block

BAUD = 1_000_000


def _start_emulator(protocol: int):
    proc = subprocess.Popen([sys.executable, "-m", "hw.emulator", "--protocol", str(protocol), "--return-delay-us", "0"],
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


def _sweep_plan(robot, duration_s: float):
    n = int(duration_s * 50) + 1
    t = np.linspace(0, duration_s, n)
    ph = 2 * np.pi * t / 1.0  # one ellipse a second, 6 and 4 deg: 38 deg/s peak, under the 90 limit
    th1, th2 = np.radians(6.0) * np.sin(ph), np.radians(4.0) * (1 - np.cos(ph))
    m = default_tick_maps(robot)
    kn = {"t_s": t, "depth_mm": np.zeros(n), "roll_rad": np.zeros(n), "theta1_rad": th1, "theta2_rad": th2,
          "ticks1": m[0].to_ticks(th1), "ticks2": m[1].to_ticks(th2), "footprint_mm": np.zeros((n, 2))}
    return Plan(robot=robot_block(robot), target={"name": "bench"}, segments=[Segment("sweep", kn)],
                certificate={"ok": True, "checker": "bench", "min_clearance_mm": 1.0, "samples": n},
                bench={"standoff_mm": 120.0})


def stream_with_executor(protocol: int, rate_hz: float, duration_s: float, log_path: Path) -> dict:
    robot = load_robot()
    # 50 ms read-back timeout as for --port sim: measure rate and jitter, not how long the OS may
    # pause the emulator process on a shared machine
    rig = load_rig().with_changes(protocol=protocol, stream_rate_hz=rate_hz, timeout_s=0.05)
    proc, port = _start_emulator(protocol)
    aborted = None
    try:
        with Bus(port, BAUD, protocol, timeout_s=rig.timeout_s) as bus:
            try:
                s = Executor(_sweep_plan(robot, duration_s), rig, robot, yes=True, log_path=log_path).run(bus)
            except ExecutionAborted as e:  # report it: a stop under load is a result too
                s, aborted = e.details["summary"], str(e)
    finally:
        _stop(proc)
    cyc = [r for r in read_log(log_path) if r["event"] == "cycle" and r["phase"] == "sweep"]
    t = np.array([r["t_s"] for r in cyc])
    achieved = (len(t) - 1) / (t[-1] - t[0])
    return {"protocol": protocol, "target_hz": rate_hz, "achieved_hz": round(float(achieved), 1),
            "setpoints": len(cyc), "skipped": s["skipped_setpoints"], "deadline_misses": s["deadline_misses"],
            "late_ms_p50": s["late_ms_p50"], "late_ms_p99": s["late_ms_p99"], "late_ms_max": s["late_ms_max"],
            "timeouts": s["timeouts"], "max_tracking_error_ticks": s["max_tracking_error_ticks"],
            "bytes_per_cycle": round((s["bus_tx_bytes"] + s["bus_rx_bytes"]) / max(1, s["cycles"]), 1),
            "miss_fraction": round(s["deadline_misses"] / max(1, len(cyc) + s["skipped_setpoints"]), 4),
            "aborted": aborted}


def roundtrips_ours(protocol: int, n: int) -> dict:
    proc, port = _start_emulator(protocol)
    try:
        with Bus(port, BAUD, protocol, timeout_s=0.05) as bus:
            g, p = table(protocol)["goal_position"], table(protocol)["present_position"]
            for i in (1, 2):
                bus.write_field(i, "torque_enable", 1)
            dt = []
            tx0, rx0 = bus.stats.tx_bytes, bus.stats.rx_bytes
            for k in range(n):
                t0 = time.perf_counter()
                bus.sync_write(g.address, g.size, {1: 2048 + k % 50, 2: 2048 - k % 50})
                bus.read_many(p.address, p.size, [1, 2])
                dt.append(time.perf_counter() - t0)
            nbytes = (bus.stats.tx_bytes - tx0 + bus.stats.rx_bytes - rx0) / n
    finally:
        _stop(proc)
    dt = np.array(dt)
    return {"rate_hz": round(float(1 / dt.mean()), 1), "roundtrip_ms_p50": round(float(np.median(dt) * 1e3), 4),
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


def wire_bytes(protocol: int) -> int:
    """Bytes on the wire for one cycle: SYNC_WRITE of two goals + the read-back and its two answers."""
    g, p = table(protocol)["goal_position"], table(protocol)["present_position"]
    sw = dx.encode_instruction(protocol, 0xFE, dx.SYNC_WRITE, dx.sync_write_params(protocol, g.address, g.size, {1: 0, 2: 0}))
    if protocol == 1:
        rd = dx.encode_instruction(1, 0xFE, dx.BULK_READ, dx.bulk_read_params_p1([(1, p.address, p.size), (2, p.address, p.size)]))
    else:
        rd = dx.encode_instruction(2, 0xFE, dx.SYNC_READ, dx.sync_read_params_p2(p.address, p.size, [1, 2]))
    st = dx.encode_status(protocol, 1, 0, bytes(p.size))
    return len(sw) + len(rd) + 2 * len(st)


def plot_log(log_path, out_png, title: str = "") -> Path:
    """Commanded vs present ticks of both servos from a JSON-lines execute log."""
    # matplotlib only for --plot-docs: the benchmark run itself draws nothing
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_log(log_path)
    cyc = [r for r in recs if r["event"] == "cycle" and r["present"] is not None]
    t = np.array([r["t_s"] for r in cyc])
    sent = np.array([r["sent"] for r in cyc])
    pres = np.array([r["present"] for r in cyc])
    fig, axes = plt.subplots(3, 1, figsize=(8, 6.5), sharex=True, gridspec_kw={"height_ratios": [2, 2, 1]})
    for k, ax in enumerate(axes[:2]):
        ax.plot(t, sent[:, k], lw=1.2, label="commanded (sent) ticks")
        ax.plot(t, pres[:, k], lw=1.0, ls="--", label="present ticks (read back)")
        ax.set_ylabel(f"servo {k + 1} (section{k + 1}) [ticks]")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    late = [(r["t_s"], r["late_ms"]) for r in cyc if r.get("late_ms") is not None]
    if late:
        lt = np.array(late)
        axes[2].plot(lt[:, 0], lt[:, 1], ".", ms=2)
    axes[2].set_ylabel("cycle lateness [ms]")
    axes[2].set_xlabel("time since start [s]")
    axes[2].grid(alpha=0.3)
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


def run(quick: bool = False) -> dict:
    duration = 2.0 if quick else 6.0
    n = 500 if quick else 3000
    out: dict = {"baud": BAUD, "emulator": "hw.emulator in its own process, return delay 0, wire time modelled",
                 "cpus": os.cpu_count(), "loadavg_1min_before": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory() as tmp:
        for protocol in (1, 2):
            key = f"p{protocol}"
            wb = wire_bytes(protocol)
            wire_s = wb * 10 / BAUD
            res = {"wire_bytes_per_cycle": wb, "wire_ms_per_cycle": round(wire_s * 1e3, 3),
                   "wire_limit_hz": round(1 / wire_s, 1)}
            for rate in (500.0, 1000.0):
                s = stream_with_executor(protocol, rate, duration, Path(tmp) / f"{key}-{int(rate)}.jsonl")
                s["bus_occupancy"] = round(wire_s * s["achieved_hz"], 3)  # fraction of the time the wire is busy
                res[f"executor_{int(rate)}hz"] = s
            ours, theirs = roundtrips_ours(protocol, n), roundtrips_sdk(protocol, n)
            res["unpaced_ours"] = ours
            res["unpaced_dynamixel_sdk"] = theirs
            res["ours_over_sdk_rate"] = round(ours["rate_hz"] / theirs["rate_hz"], 2)
            res["ours_fraction_of_wire_limit"] = round(ours["rate_hz"] / res["wire_limit_hz"], 3)
            out[key] = res
    out["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
    e = out["p1"]["executor_500hz"]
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
            stream_with_executor(1, 200.0, 2.0, log)
            plot_log(log, "docs/img/rig-run.png", "espin execute on the emulator: 2 s sweep at 200 Hz, protocol 1")
            # the same run with servo 2 overloading after 1.2 s: the stop, as the log shows it
            robot = load_robot()
            log2 = Path(tmp) / "fault.jsonl"
            try:
                execute(_sweep_plan(robot, 2.0), load_rig(), robot, "sim", yes=True, log_path=log2,
                        emulator_hook=lambda emu: threading.Timer(1.2, lambda: emu.inject("overload", 2)).start())
            except ExecutionAborted:
                pass
            plot_log(log2, "docs/img/rig-fault.png", "the same sweep, servo 2 overloads at 1.2 s: safe stop")
        print("wrote docs/img/rig-run.png, docs/img/rig-fault.png")
        return 0
    print(json.dumps(run(args.quick), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
