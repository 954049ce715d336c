"""``espin execute`` and ``espin emulator`` end to end: exit codes, one-line errors, --json, and
the two-terminal workflow (an emulator process, the executor on its /dev/pts path)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys

import pytest
from hw_runs import note_retry, stall_explains_timeout
from test_hw_plans import make_plan

from hw.bus.bus import Bus
from hw.emulator.emulator import Emulator
from hw.emulator.emulator import main as emulator_main
from hw.rig.rig import load_rig, save_rig
from hw.run.executor import SIM_TIMEOUT_S
from hw.run.runlog import read_log
from planner.cli import main
from planner.plan import save_plan, seal


def _save(plan, path):
    """The plan file as espin writes one: sealed (espin execute refuses a plan file without a digest)."""
    return save_plan(seal(plan), path)


@pytest.fixture
def plan_file(robot, tmp_path):
    return str(_save(make_plan(robot, duration_s=0.3), tmp_path / "plan.json"))


def _main_clean(argv, capsys):
    """planner.cli.main for a ``--port sim`` run that should complete. Re-run once only when its
    log proves the in-process emulator stalled during the timed-out read-backs (the summary's
    ``emulator_stalls``; tests/hw_runs.py); any other failure is returned as it is."""
    rc = main(argv)
    out, err = capsys.readouterr()
    if rc == 7:
        log = argv[argv.index("--log") + 1]
        why = stall_explains_timeout(read_log(log), SIM_TIMEOUT_S)
        if why is not None:
            note_retry(f"espin {' '.join(argv[:1])}", why)
            rc = main(argv)
            out, err = capsys.readouterr()
    return rc, out, err




@pytest.fixture
def patient_rig(tmp_path):
    """A rig file with a 100 ms read-back timeout, for an emulator in another process: it takes a
    pause of over 300 ms (three misses in a row) to stop the run, and a silent servo still does."""
    return str(save_rig(load_rig().with_changes(timeout_s=0.1), tmp_path / "patient-rig.toml"))


def _one_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_execute_sim_json(plan_file, tmp_path, capsys):
    log = tmp_path / "run.jsonl"
    rc, out, _ = _main_clean(["execute", plan_file, "--port", "sim", "--yes", "--log", str(log), "--json"], capsys)
    assert rc == 0
    out = json.loads(out)
    assert out["ok"] and out["log"] == str(log) and 61 <= out["stream_cycles"] + out["missed_deadlines"] <= 62
    assert json.loads(log.read_text().splitlines()[-1])["event"] == "summary"


def test_execute_sim_protocol_2_text(plan_file, tmp_path, capsys):
    rc, out, _ = _main_clean(["execute", plan_file, "--port", "sim", "--protocol", "2", "--yes", "--log",
                              str(tmp_path / "l.jsonl")], capsys)
    assert rc == 0 and out.startswith("done: ")


def test_dry_run_sends_nothing(plan_file, capsys):
    assert main(["execute", plan_file, "--port", "/dev/ttyESPIN_NOPE", "--dry-run", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["dry_run"] and out["segments"][0]["kind"] == "sweep"


def test_uncertified_plan_is_refused(robot, tmp_path, capsys):
    p = _save(make_plan(robot, certified=False), tmp_path / "p.json")
    assert main(["execute", str(p), "--port", "sim", "--yes"]) == 6
    assert "not certified" in _one_line(capsys)


def test_plan_beyond_the_bend_limit_exits_4_not_7(robot, tmp_path, capsys):
    """A plan breaking a limit is a plan error (exit 4), not a hardware fault."""
    plan = make_plan(robot, amp_deg=(5.0, 35.0), duration_s=2.0, tick_maps=load_rig().tick_maps(robot))
    p = _save(plan, tmp_path / "p.json")
    assert main(["execute", str(p), "--port", "sim", "--yes"]) == 4
    assert "beyond the ±30.0° bend limit" in _one_line(capsys)


def test_missing_port(plan_file, capsys):
    assert main(["execute", plan_file, "--port", "/dev/ttyESPIN_NOPE", "--yes"]) == 7
    assert "does not exist" in _one_line(capsys)


def test_bad_segments_option(plan_file, capsys):
    assert main(["execute", plan_file, "--port", "sim", "--segments", "sweep,spin", "--yes"]) == 2
    assert "insertion,sweep" in _one_line(capsys)


def test_emulator_bad_fault_option_is_one_line(capsys):
    assert main(["emulator", "--fault", "bogus:1@2"]) == 2
    assert "unknown fault 'bogus'" in _one_line(capsys)
    assert emulator_main(["--fault", "mute:one@2"]) == 2  # python -m hw.emulator.emulator
    assert "expected KIND:ID@SECONDS" in _one_line(capsys)


def test_wrong_protocol_names_the_right_one(plan_file, capsys):
    with Emulator(2, ids=(1, 2)) as emu:
        assert main(["execute", plan_file, "--port", emu.port, "--protocol", "1", "--yes"]) == 2
    line = _one_line(capsys)
    assert "answers at protocol 2, 1000000 baud: pass --protocol 2 --baud 1000000" in line


def test_fault_exit_code_and_json_error(plan_file, tmp_path, capsys):
    with Emulator(1, ids=(1,)) as emu:  # servo 2 is missing on the bus
        assert main(["execute", plan_file, "--port", emu.port, "--yes", "--log", str(tmp_path / "l.jsonl"), "--json"]) == 7
    out = json.loads(capsys.readouterr().out)
    assert out["error"]["reason"] == "aborted" and "servo 2 (section2) does not answer" in out["error"]["message"]
    assert out["error"]["summary"]["ok"] is False


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_emulator_json_and_a_clean_stop_on_a_signal(sig):
    """``espin emulator --json``: one JSON object with the port and the settings; SIGINT and
    SIGTERM both end it with exit 0, a closed pty, no traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "emulator", "--json", "--protocol", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True)
    try:
        info = json.loads(proc.stdout.readline())
        assert info["port"].startswith("/dev/pts/") and info["protocol"] == 2 and info["ids"] == [1, 2, 3]
        assert info["board_id"] == 200 and info["baud"] == 1_000_000 and info["pid"] == proc.pid
        with Bus(info["port"], 1_000_000, 2, timeout_s=0.5, retries=0) as bus:
            assert bus.ping(3) == 30  # the stage's servo answers
        proc.send_signal(sig)
        assert proc.wait(timeout=10) == 0
        err = proc.stderr.read()
        assert "Traceback" not in err and "emulator stopped" in err
        assert not os.path.exists(info["port"])  # the pty is gone
    finally:
        if proc.poll() is None:
            proc.kill()


def test_emulator_process_and_execute_on_its_pty(plan_file, tmp_path, capsys, patient_rig):
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "emulator", "--protocol", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.PIPE, text=True)
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/pts/")
        rc = main(["execute", plan_file, "--port", port, "--yes", "--rig", patient_rig, "--log", str(tmp_path / "l.jsonl")])
        assert rc == 0, capsys.readouterr().err
        proc.stdin.write("mute 2\n")  # the emulator's console: now see what a fault looks like
        proc.stdin.flush()
        assert "ok: mute 2" in proc.stderr.readline() + proc.stderr.readline()
        assert main(["execute", plan_file, "--port", port, "--yes", "--rig", patient_rig,
                     "--log", str(tmp_path / "m.jsonl")]) == 7
        assert "servo 2 (section2) does not answer" in capsys.readouterr().err
    finally:
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0


def _execute_on_a_terminal(plan_file, tmp_path, *extra) -> tuple[int, str]:
    """``espin execute --port sim --yes`` in a subprocess whose stderr is a terminal (a pty):
    (exit code, everything it wrote there). Run again once only when its log proves the emulator
    stalled during the timed-out read-backs (tests/hw_runs.py)."""
    rc, out = _terminal_run(plan_file, tmp_path, *extra)
    if rc == 7:
        why = stall_explains_timeout(read_log(tmp_path / "t.jsonl"), SIM_TIMEOUT_S)
        if why is not None:
            note_retry("espin execute on a terminal", why)
            rc, out = _terminal_run(plan_file, tmp_path, *extra)
    return rc, out


def _terminal_run(plan_file, tmp_path, *extra) -> tuple[int, str]:
    master, slave = os.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "planner.cli", "execute", plan_file, "--port", "sim", "--yes",
                             "--log", str(tmp_path / "t.jsonl"), *extra], stdout=subprocess.PIPE, stderr=slave,
                            stdin=subprocess.DEVNULL, text=True)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:  # EIO: the process closed its end
            break
        if not data:
            break
        chunks.append(data)
    rc = proc.wait(timeout=30)
    os.close(master)
    return rc, b"".join(chunks).decode(errors="replace") + proc.stdout.read()


def test_execute_shows_live_progress_on_a_terminal(robot, tmp_path):
    plan = make_plan(robot, duration_s=1.5)
    p = str(_save(plan, tmp_path / "plan.json"))
    rc, out = _execute_on_a_terminal(p, tmp_path)
    assert rc == 0, out
    lines = [x.strip() for x in out.split("\r") if "left" in x]
    assert len(lines) >= 5  # refreshed ~10 times a second over the 1.5 s sweep
    assert re.search(r"sweep 1/1 jet on +\d+% +0:0\d left +tracking (\d+ ticks|-) +late \d+", lines[-1]), lines[-1]
    pct = [int(re.search(r"(\d+)%", x).group(1)) for x in lines]
    assert pct == sorted(pct) and pct[-1] >= 80
    assert re.search(r"done: \d+ cycles in [0-9.]+ s, \d+ late \(p99 [0-9.]+ ms\), max tracking error \d+ ticks", out)


def test_no_progress_and_non_terminal_output_stay_quiet(robot, tmp_path, capsys):
    p = str(_save(make_plan(robot, duration_s=0.5), tmp_path / "plan.json"))
    rc, out = _execute_on_a_terminal(p, tmp_path, "--no-progress")
    assert rc == 0 and "\r" not in out.replace("\r\n", "\n") and "left" not in out
    rc, _, err = _main_clean(["execute", p, "--port", "sim", "--yes", "--log", str(tmp_path / "q.jsonl")], capsys)
    assert rc == 0 and "left" not in err and "\r" not in err  # stderr is not a terminal here
