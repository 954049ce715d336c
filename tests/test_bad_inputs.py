"""The bad-input catalogue: every subcommand on inputs a careless or hostile user gives.

Each case asserts the exit-code class of the README's contract (2 option or settings file, 3 mesh,
4 plan file, 5 infeasible target, 6 certification, 7 hardware), exactly one stderr line saying
what is wrong (argparse's usage block may precede argparse's own line), no traceback, and an
--out folder left as it was. Plan files also get a hypothesis test that mutates their fields.
"""

from __future__ import annotations

import json
import math
import os
import pty
import select
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planner.batch.report import _patch_words
from planner.cli import build_parser, join_negative_values, main
from planner.model.deposition import DepositionModel

REPO = Path(__file__).resolve().parent.parent
DEFAULT = REPO / "phantoms" / "default.stl"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """The inputs: a good plan and bench plan, broken copies of them, damaged meshes, odd paths."""
    d = tmp_path_factory.mktemp("bad")
    assert main(["plan", "--out", str(d / "good"), "--no-figures", "--json"]) == 0
    assert main(["plan", "--bench", "--out", str(d / "bench"), "--no-figures", "--json", "--ellipse", "20,10"]) == 0
    plan = json.loads((d / "good" / "plan.json").read_text())
    f = {"plan": d / "good" / "plan.json", "bench": d / "bench" / "plan.json", "dir": d}

    def variant(name, edit):
        p = json.loads(json.dumps(plan))
        edit(p)
        (d / name).write_text(json.dumps(p))
        f[name] = d / name

    variant("nan_plan", lambda p: p["segments"][0]["knots"]["theta1_rad"].__setitem__(17, math.nan))
    variant("uncertified", lambda p: p["certificate"].__setitem__("ok", False))
    variant("other_format", lambda p: p.__setitem__("format", "espin.plan/0"))

    def bent_beyond(p):  # 35 deg on section 2 with ticks that match: a limit, not a hardware fault
        k = p["segments"][-1]["knots"]
        cal = p["calibration"]["section2"]
        k["theta2_rad"] = [math.radians(35.0)] * len(k["theta2_rad"])
        k["ticks2"] = [cal["zero_ticks"] + cal["direction"] * round(math.radians(35.0) * cal["ticks_per_rad"])] * len(k["ticks2"])

    variant("too_bent", bent_beyond)
    (d / "empty.stl").write_bytes(b"")
    data = DEFAULT.read_bytes()
    (d / "cut.stl").write_bytes(data[: len(data) // 2])
    (d / "junk.stl").write_bytes(os.urandom(1 << 20) * 50)  # 50 MB of noise
    (d / "text.stl").write_text("this is not a mesh\n")
    (d / "notjson.json").write_text("{not json")
    (d / "empty.json").write_text("")
    (d / "mesh.txt").write_text("x")
    (d / "a folder.stl").mkdir()
    (d / "emptydir").mkdir()
    uni = d / "ünïcödé phantom.stl"
    shutil.copy(DEFAULT, uni)
    shutil.copy(DEFAULT.with_suffix(".json"), uni.with_suffix(".json"))
    f["unicode"] = uni
    (d / "bad_robot.toml").write_text("[body\nnot toml")
    (d / "pairs.csv").write_text("section,ticks,bend_deg\nsection1,abc,3\n")
    return f


def _run(argv, capsys):
    """main(argv) in this process: (exit code, stderr lines). A traceback would fail the test."""
    try:
        code = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    return code, err


def _one_line(err: list[str]) -> None:
    """One error line (after argparse's usage block, if any), naming the command."""
    if err and err[0].startswith("usage:"):
        err = [line for line in err if not line.startswith(("usage:", " "))]
    assert len(err) == 1, err
    assert err[0].startswith("espin") and "error:" in err[0] and "Traceback" not in err[0], err


CASES = [
    # espin plan: targets
    ("plan --target foo", ["plan", "--target", "foo"], 2, "espin phantom info"),
    ("plan --target NaN", ["plan", "--target", "NaN"], 2, "nearest names"),
    ("plan --target nan,nan,nan", ["plan", "--target=nan,nan,nan"], 2, "finite numbers"),
    ("plan --target inf,0,-100", ["plan", "--target=inf,0,-100"], 2, "finite numbers"),
    ("plan --target far away", ["plan", "--target=1000,1000,1000"], 5, "outside the airway"),
    ("plan --target outside", ["plan", "--target=200,0,-100"], 5, "outside the airway"),
    ("plan --target RMB@", ["plan", "--target", "RMB@"], 2, "must follow @"),
    ("plan --target RMB@2", ["plan", "--target", "RMB@2"], 2, "[0, 1]"),
    ("plan --target 1,2", ["plan", "--target", "1,2"], 2, "three numbers"),
    # espin plan: options and files
    ("plan --margin-mm nan", ["plan", "--margin-mm", "nan"], 2, "--margin-mm"),
    ("plan --margin-mm -1", ["plan", "--margin-mm", "-1"], 2, "margin_mm"),
    ("plan --knots 1", ["plan", "--knots", "1"], 2, "knots"),
    ("plan --ellipse 0,1", ["plan", "--bench", "--ellipse", "0,1"], 2, "> 0"),
    ("plan --bench --phantom", ["plan", "--bench", "--phantom", "{DEFAULT}"], 2, "--bench"),
    ("plan --bench unreachable", ["plan", "--bench", "--ellipse", "150,100"], 5, "reachable"),
    ("plan --robot missing", ["plan", "--robot", "{dir}/nope.toml"], 2, "not found"),
    ("plan --robot bad TOML", ["plan", "--robot", "{dir}/bad_robot.toml"], 2, "TOML"),
    ("plan --phantom missing", ["plan", "--phantom", "{dir}/nope.stl"], 3, "no such"),
    ("plan --phantom empty", ["plan", "--phantom", "{dir}/empty.stl"], 3, "empty"),
    ("plan --phantom cut", ["plan", "--phantom", "{dir}/cut.stl"], 3, "truncated binary STL"),
    ("plan --phantom 50 MB junk", ["plan", "--phantom", "{dir}/junk.stl"], 3, "junk.stl"),
    ("plan --phantom text", ["plan", "--phantom", "{dir}/text.stl"], 3, "text.stl"),
    ("plan --phantom folder", ["plan", "--phantom", "{dir}/a folder.stl"], 3, "a folder.stl"),
    ("plan --phantom .txt", ["plan", "--phantom", "{dir}/mesh.txt"], 3, "format"),
    ("plan --out a file", ["plan", "--out", "{plan}"], 2, "is a file"),
    # espin check
    ("check missing", ["check", "{dir}/nope.json"], 4, "not found"),
    ("check not JSON", ["check", "{dir}/notjson.json"], 4, "JSON"),
    ("check empty", ["check", "{dir}/empty.json"], 4, "JSON"),
    ("check folder", ["check", "{dir}/emptydir"], 4, "not found"),
    ("check other format", ["check", "{other_format}"], 4, "espin.plan/1"),
    ("check NaN", ["check", "{nan_plan}"], 4, "theta1_rad[17] is not a number"),
    ("check too bent", ["check", "{too_bent}"], 4, "beyond the ±30.0° bend limit"),
    ("check uncertified", ["check", "{uncertified}"], 6, "certificate is not ok"),
    ("check --phantom missing", ["check", "{plan}", "--phantom", "{dir}/nope.stl"], 4, "not found"),
    # espin batch
    ("batch missing folder", ["batch", "{dir}/nowhere"], 2, "not a folder"),
    ("batch a file", ["batch", "{plan}"], 2, "not a folder"),
    ("batch empty folder", ["batch", "{dir}/emptydir"], 2, "no mesh files"),
    ("batch --workers 0", ["batch", "{dir}", "--workers", "0"], 2, "--workers"),
    ("batch --patch-mm 2", ["batch", "{dir}", "--patch-mm", "2"], 2, "--patch-mm"),
    ("batch --margin-mm 9", ["batch", "{dir}", "--margin-mm", "9"], 2, "margin_mm"),
    ("batch --targets ,", ["batch", "{dir}", "--targets", ","], 2, "--targets"),
    # espin design
    ("design no --vary", ["design", "{dir}"], 2, "--vary"),
    ("design --vary bad", ["design", "{dir}", "--vary", "bend_limit_deg"], 2, "FIELD=V1"),
    ("design --vary unknown", ["design", "{dir}", "--vary", "colour=1"], 2, "no numeric field"),
    # espin phantom
    ("phantom info missing", ["phantom", "info", "{dir}/nope.stl"], 3, "no such"),
    ("phantom info junk", ["phantom", "info", "{dir}/junk.stl"], 3, "junk.stl"),
    ("phantom info folder", ["phantom", "info", "{dir}"], 3, ""),
    ("phantom info --robot-diameter-mm -1", ["phantom", "info", "{DEFAULT}", "--robot-diameter-mm", "-1"], 2, "positive"),
    ("phantom generate --seed x", ["phantom", "generate", "--seed", "x", "--out", "{dir}/g.stl"], 2, "--seed"),
    ("phantom generate --seed 5..1", ["phantom", "generate", "--seed", "5..1", "--out", "{dir}/g"], 2, "empty"),
    ("phantom generate range to a file", ["phantom", "generate", "--seed", "1..2", "--out", "{dir}/g.stl"], 2, "folder"),
    ("phantom generate --generations 9", ["phantom", "generate", "--seed", "1", "--generations", "9",
                                          "--out", "{dir}/g.stl"], 2, "generations"),
    # espin robot
    ("robot info --robot missing", ["robot", "info", "--robot", "{dir}/nope.toml"], 2, "not found"),
    ("robot fk --robot bad", ["robot", "fk", "--robot", "{dir}/bad_robot.toml"], 2, "TOML"),
    ("robot profile --N -1", ["robot", "profile", "--N", "-1", "--no-figures"], 2, "N ="),
    # espin execute, emulator, calibrate
    ("execute missing plan", ["execute", "{dir}/nope.json", "--port", "sim", "--dry-run"], 4, "not found"),
    ("execute uncertified", ["execute", "{uncertified}", "--port", "sim", "--dry-run"], 6, "not certified"),
    ("execute too bent", ["execute", "{too_bent}", "--port", "sim", "--dry-run"], 4, "bend limit"),
    ("execute NaN", ["execute", "{nan_plan}", "--port", "sim", "--dry-run"], 4, "not a number"),
    ("execute --rig missing", ["execute", "{plan}", "--port", "sim", "--rig", "{dir}/nope.toml", "--dry-run"], 2,
     "not found"),
    ("execute --segments foo", ["execute", "{plan}", "--port", "sim", "--segments", "foo", "--dry-run"], 2, "--segments"),
    ("execute no such port", ["execute", "{bench}", "--port", "/dev/nonexistent-espin", "--yes"], 7, "nonexistent"),
    ("emulator --fault bad", ["emulator", "--fault", "melt:1@2"], 2, "--fault"),
    ("calibrate --csv missing", ["calibrate", "--csv", "{dir}/nope.csv", "--out", "{dir}/r.toml"], 2, "nope.csv"),
    ("calibrate --csv junk", ["calibrate", "--csv", "{dir}/pairs.csv", "--out", "{dir}/r.toml"], 2, "pairs.csv"),
]


@pytest.mark.parametrize("name, argv, code, words", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_with_the_right_exit_code(files, name, argv, code, words, capsys, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    # espin plan replaces its --out whole and refuses a folder holding what it did not write (a
    # test of its own): here the folder holds an earlier run's plan.json, which must survive
    keep = "plan.json" if argv[0] == "plan" else "keep.txt"
    (out / keep).write_text("the user's")
    subs = {"DEFAULT": DEFAULT, **{k: v for k, v in files.items()}}
    args = [a.format(**subs) if "{" in a else a for a in argv]
    if args[0] in ("plan", "batch", "design") and "--out" not in args:
        args += ["--out", str(out)]
    if args[0] == "plan":
        args += ["--no-figures"]
    got, err = _run(args, capsys)
    assert got == code, (name, err)
    _one_line(err)
    assert words in err[-1], (words, err[-1])
    assert sorted(p.name for p in out.iterdir()) == [keep] and (out / keep).read_text() == "the user's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no staging folder left beside it


def test_a_unicode_path_with_spaces_just_works(files, tmp_path, capsys):
    code, err = _run(["phantom", "info", files["unicode"], "--json"], capsys)
    assert code == 0 and not err


def test_a_closed_pipe_is_a_quiet_exit():
    p = subprocess.run(f"{sys.executable} -m planner.cli phantom info {DEFAULT} | head -1", shell=True,
                       capture_output=True, text=True)
    assert p.stdout.count("\n") == 1 and "Traceback" not in p.stderr and "BrokenPipe" not in p.stderr


PLAN_FIELDS = ["t_s", "depth_mm", "roll_rad", "theta1_rad", "theta2_rad", "ticks1", "ticks2"]
ODD = st.one_of(st.just(math.nan), st.just(math.inf), st.just(-1e12), st.just(1e12), st.just("x"), st.just(None),
                st.just([]), st.integers(-10**6, 10**6), st.floats(-10, 10, allow_nan=False))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seg=st.integers(0, 1), field=st.sampled_from(PLAN_FIELDS), index=st.integers(0, 10), value=ODD)
def test_a_mutated_plan_file_is_refused_in_one_line_or_passes(files, seg, field, index, value, capsys):
    """Any one knot of any column set to an odd value: espin check ends in 0, 4 or 6, one line,
    never a traceback; and a plan it passes is one the executor accepts (dry run)."""
    plan = json.loads(files["plan"].read_text())
    seg = min(seg, len(plan["segments"]) - 1)
    plan["segments"][seg]["knots"][field][index] = value
    path = files["dir"] / "mutated.json"
    path.write_text(json.dumps(plan))
    code, err = _run(["check", path], capsys)
    assert code in (0, 4, 6), err
    if code:
        _one_line(err)
    else:
        dry, err2 = _run(["execute", path, "--port", "sim", "--dry-run"], capsys)
        assert dry == 0, err2


# ---- plans changed after certification, and meshes found from anywhere -------------------------
# The certificate's digest binds it to the knots, the robot and the mesh; espin execute refuses a
# plan file whose digest does not match or is missing (exit 4, one line naming espin check) and
# re-runs every check that needs no mesh; espin check finds the mesh relative to the plan file.


def _run_out(argv, capsys):
    """main(argv) in this process: (exit code, stdout, stderr lines)."""
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err.strip().splitlines()


def _edited(files, name: str, edit) -> Path:
    plan = json.loads(files["plan"].read_text())
    edit(plan)
    path = files["dir"] / name
    path.write_text(json.dumps(plan))
    return path


def _bend_last_insertion_knots(p, deg: float = 25.0, count: int = 40, tips: bool = False):
    """θ1 set to ``deg`` on the last ``count`` insertion knots with the ticks kept consistent
    (through the plan's calibration) and certificate.ok left true; ``tips``: the tips too."""
    from planner.model.kinematics import kinematics_for  # the oracle of the tips (test-only)
    from planner.model.robot import load_robot

    k = p["segments"][0]["knots"]
    cal = p["calibration"]["section1"]
    for i in range(len(k["t_s"]) - count, len(k["t_s"])):
        k["theta1_rad"][i] = math.radians(deg)
        k["ticks1"][i] = cal["zero_ticks"] + cal["direction"] * round(math.radians(deg) * cal["ticks_per_rad"])
        if tips:
            B = [k["base2phantom"][i][r * 4:r * 4 + 4] for r in range(4)]
            tip = kinematics_for(load_robot()).tip(k["theta1_rad"][i], k["theta2_rad"][i])[0]
            k["tip_mm"][i] = [sum(B[r][c] * v for c, v in enumerate([*tip, 1.0])) for r in range(3)]


TAMPERED = [  # (name, edit, words of the one line)
    ("the issue's edit: 25° on the last 40 insertion knots", _bend_last_insertion_knots, "tip_mm disagrees"),
    ("the same with its tips made consistent", lambda p: _bend_last_insertion_knots(p, tips=True),
     "digest does not match"),
    ("a margin loosened in the certificate", lambda p: p["certificate"].__setitem__("margin_mm", 0.01),
     "digest does not match"),
    ("the digest changed", lambda p: p["certificate"].__setitem__("digest", "0" * 64), "digest does not match"),
    ("the digest removed", lambda p: p["certificate"].pop("digest"), "carries no digest"),
]


@pytest.mark.parametrize("name, edit, words", TAMPERED, ids=[t[0] for t in TAMPERED])
def test_execute_refuses_a_plan_changed_after_certification(files, name, edit, words, capsys):
    """Regression: execute --dry-run said "plan fits" for a plan that check rejects."""
    path = _edited(files, "tampered.json", edit)
    code, err = _run(["execute", path, "--port", "sim", "--dry-run"], capsys)
    assert code == 4, (name, err)
    _one_line(err)
    assert words in err[0] and "espin check" in err[0], err
    code, err = _run(["execute", path, "--port", "/dev/nonexistent-espin", "--yes"], capsys)
    assert code == 4 and "nonexistent" not in err[0]  # refused before the port is opened


def test_check_names_a_changed_plan_and_its_digest(files, capsys):
    path = _edited(files, "bent.json", lambda p: _bend_last_insertion_knots(p, tips=True))
    code, out, err = _run_out(["check", path], capsys)
    assert code in (4, 6) and "digest does not match" in out  # a bend into the wall is named first
    path = _edited(files, "margin.json", lambda p: p["certificate"].__setitem__("margin_mm", 0.01))
    code, out, err = _run_out(["check", path], capsys)
    assert code == 4 and "digest does not match the plan's content" in err[0]


def test_a_plan_without_a_digest_is_rechecked_and_sealed(files, capsys):
    path = _edited(files, "old.json", lambda p: p["certificate"].pop("digest"))
    code, out, err = _run_out(["check", path], capsys)
    assert code == 0 and not err
    assert "carries no digest" in out and "--seal" in out
    assert _run(["execute", path, "--port", "sim", "--dry-run"], capsys)[0] == 4
    assert _run_out(["check", path, "--seal"], capsys)[0] == 0
    assert json.loads(path.read_text())["certificate"]["sealed_by"].startswith("espin check")
    assert _run(["execute", path, "--port", "sim", "--dry-run"], capsys)[0] == 0


def test_check_finds_the_mesh_relative_to_the_plan_from_any_folder(files, tmp_path, capsys, monkeypatch):
    """Regression: a plan stored its mesh relative to the folder it was made in. The plan and its
    mesh moved together to another folder, checked from a third: found relative to the plan file."""
    plan = json.loads(files["plan"].read_text())
    ph = plan["phantom"]
    assert Path(ph["path_abs"]).is_absolute() and Path(ph["path_abs"]).is_file()
    assert (files["plan"].parent / ph["path_rel"]).resolve() == Path(ph["path_abs"]).resolve()
    (tmp_path / "case" / "plans").mkdir(parents=True)
    (tmp_path / "case" / "meshes").mkdir()
    shutil.copy(ph["path_abs"], tmp_path / "case" / "meshes" / "scan.stl")
    side = Path(ph["path_abs"]).with_suffix(".json")
    if side.is_file():
        shutil.copy(side, tmp_path / "case" / "meshes" / "scan.json")
    plan["phantom"].update(path="meshes/scan.stl", path_abs=str(tmp_path / "gone" / "scan.stl"),
                           path_rel="../meshes/scan.stl")
    moved = tmp_path / "case" / "plans" / "plan.json"
    moved.write_text(json.dumps(plan))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    code, out, err = _run_out(["check", moved], capsys)
    assert code == 0, err
    assert f"mesh {tmp_path / 'case' / 'plans' / '..' / 'meshes' / 'scan.stl'} (relative to the plan file)" in out
    # not found anywhere: one line naming where it looked
    plan["phantom"].update(path_rel="../nowhere.stl")
    moved.write_text(json.dumps(plan))
    code, err = _run(["check", moved], capsys)
    assert code == 4 and "nowhere.stl" in err[0] and "--phantom" in err[0]


# ---- robust: Ctrl-C and SIGTERM at any moment ------------------------------------------------

def _espin(argv, **kw):
    """``python -m planner.cli argv`` with stderr on a pseudo-terminal (so the progress lines are
    printed): (process, pty master fd)."""
    master, slave = pty.openpty()
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.Popen([sys.executable, "-m", "planner.cli", *map(str, argv)], stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=slave, cwd=REPO, env=env, **kw)
    os.close(slave)
    return p, master


def _read(master, until: str | None = None) -> str:
    """What the process wrote on its terminal, up to the first line holding ``until`` (None: to the end)."""
    text = b""
    while until is None or until.encode() not in text:
        select.select([master], [], [], 600)
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the process closed its terminal
            break
        if not chunk:
            break
        text += chunk
    return text.decode("utf-8", "replace").replace("\r\n", "\n")


def _catches_sigterm(pid: int) -> bool:
    """Whether the process has its own SIGTERM handler yet (espin's is installed first thing)."""
    try:
        fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines())
    except OSError:
        return False
    return bool(int(fields["SigCgt"].strip(), 16) & (1 << (signal.SIGTERM - 1)))


def _tree(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())} if folder.exists() else {}


STOPS = [  # (when, signal): right after start, then after each progress line of espin plan
    ("start", signal.SIGINT), ("start", signal.SIGTERM), ("loading", signal.SIGINT),
    ("preparing", signal.SIGTERM), ("planning the insertion", signal.SIGINT),
]


@pytest.mark.parametrize("when, sig", STOPS, ids=[f"{w}-{signal.Signals(s).name}" for w, s in STOPS])
def test_plan_stops_at_any_moment_with_one_line_and_the_old_output_whole(files, tmp_path, when, sig):
    out = tmp_path / "out"
    shutil.copytree(files["plan"].parent, out)
    before = _tree(out)
    p, master = _espin(["plan", "--out", out, "--no-figures"])
    try:
        if when == "start":
            while not _catches_sigterm(p.pid) and p.poll() is None:
                os.sched_yield()
            pass
        else:
            _read(master, until=when)
        p.send_signal(sig)
        after = _read(master)  # all it wrote after the signal
        code = p.wait()
    finally:
        os.close(master)
        if p.poll() is None:
            p.kill()
    lines = [line for line in after.splitlines() if line.strip() and not line.startswith(("loading", "preparing",
                                                                                         "planning", "no --target"))]
    word = "interrupted" if sig == signal.SIGINT else "terminated"
    assert code == 128 + sig, (code, after)
    assert lines == [f"espin plan: {word}"], after
    assert _tree(out) == before
    assert sorted(q.name for q in tmp_path.iterdir()) == ["out"]  # no staging folder or lock left


def _descendants(pid: int) -> set[int]:
    """Every living process below ``pid`` (from /proc)."""
    parents = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if fields[0] != "Z":
                parents[int(d.name)] = int(fields[1])
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = {c for c, pp in parents.items() if pp == p}
        todo += list(kids - found)
        found |= kids
    return found


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_a_stop_while_the_workers_start_is_held_until_they_have_started(tmp_path):
    """SIGTERM between two worker starts is not raised inside the pool's start of a worker (which
    would leave one the pool cannot end, bootstrapping from a parent that is gone): the jobs are
    all handed over, then the stop ends the workers and the batch."""
    import multiprocessing as mp

    from planner.batch.executors import run_processes
    from planner.batch.jobs import BatchSettings, PhantomJob
    from planner.core import interrupt

    job = PhantomJob(str(DEFAULT), DEFAULT.name, "k", None, BatchSettings(max_generation=1, targets=("RMB",)))
    handed_over = []

    def jobs():
        yield job
        os.kill(os.getpid(), signal.SIGTERM)  # arrives between two submits (two worker starts)
        handed_over.append("after the signal")
        yield job

    old = {s: signal.getsignal(s) for s in interrupt.SIGNALS}
    interrupt.install()
    try:
        with pytest.raises(KeyboardInterrupt):
            run_processes(jobs(), 2, lambda *a: pytest.fail("no phantom may finish after the stop"))
        assert interrupt.requested() == signal.SIGTERM
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
        interrupt.reset()
    assert handed_over == ["after the signal"]
    for proc in mp.active_children():  # ended by the stop: reaped here, none left running
        proc.join(timeout=60)
    assert not [p for p in mp.active_children() if p.is_alive()]


@pytest.mark.parametrize("sig", [signal.SIGTERM], ids=["SIGTERM"])  # SIGINT: test_batch's Ctrl-C test
def test_batch_workers_end_with_their_parent(tmp_path, sig):
    folder = tmp_path / "cohort"
    folder.mkdir()
    for name in ("a", "b"):
        shutil.copy(DEFAULT, folder / f"{name}.stl")
        shutil.copy(DEFAULT.with_suffix(".json"), folder / f"{name}.json")
    p, master = _espin(["batch", folder, "--out", tmp_path / "out", "--workers", "2", "--targets", "RMB",
                        "--no-report", "--no-progress"])
    try:
        workers = set()
        while len(workers) < 3 and p.poll() is None:  # two workers and the resource tracker
            workers = _descendants(p.pid)
            os.sched_yield()
        p.send_signal(sig)
        after = _read(master)
        code = p.wait()
        for w in workers:  # each ends once its parent has: a hang here is the failure
            while _alive(w):
                os.sched_yield()
    finally:
        os.close(master)
        if p.poll() is None:
            p.kill()
    assert code == 128 + sig, (code, after)
    lines = [line for line in after.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("espin batch: ") and "Traceback" not in after, after


# ---- robust: path problems, non-finite numbers, settings-file keys, generate --force ----------

ROBUST_CASES = [
    # every path problem is one line and exit 2, before any work
    ("plan --out under a file", ["plan", "--out", "{plan}/sub"], 2, "is a file, not a folder"),
    ("plan --out under /proc", ["plan", "--out", "/proc/espin-out"], 2, "cannot write"),
    ("plan --out under /sys", ["plan", "--out", "/sys/espin-out"], 2, "cannot write"),
    ("plan --out 300-character name", ["plan", "--out", "{dir}/" + "n" * 300], 2, "shorter"),
    ("plan --out 4443-character path", ["plan", "--out", "{dir}/" + "/".join(["p" * 200] * 22)], 2, "bytes long"),
    ("execute --log under /proc", ["execute", "{plan}", "--port", "sim", "--yes", "--log", "/proc/run.jsonl"], 2,
     "--log"),
    ("execute --log under a file", ["execute", "{plan}", "--port", "sim", "--yes", "--log", "{plan}/run.jsonl"], 2,
     "is a file"),
    ("phantom generate --out under /proc", ["phantom", "generate", "--seed", "1", "--out", "/proc/g.stl"], 2,
     "cannot write"),
    ("phantom generate --out 300-character name", ["phantom", "generate", "--seed", "1", "--out",
                                                   "{dir}/" + "g" * 300 + ".stl"], 2, "shorter"),
    # generate never overwrites a mesh or its sidecar without --force
    ("phantom generate over a mesh", ["phantom", "generate", "--seed", "1", "--out", "{unicode}"], 2, "--force"),
    ("phantom generate over a sidecar", ["phantom", "generate", "--seed", "1", "--out", "{sidecar_only}"], 2,
     "--force"),
    # non-finite numbers in numeric options, refused by name
    ("plan --fixed-roll-deg inf", ["plan", "--fixed-roll-deg", "inf"], 2, "--fixed-roll-deg"),
    ("plan --fixed-roll-deg nan", ["plan", "--fixed-roll-deg", "nan"], 2, "--fixed-roll-deg"),
    ("plan --tube-tilt-deg -inf", ["plan", "--tube-tilt-deg=-inf"], 2, "--tube-tilt-deg"),
    ("plan --standoff-mm nan", ["plan", "--bench", "--standoff-mm", "nan"], 2, "--standoff-mm"),
    ("plan --speed-mm-s inf", ["plan", "--bench", "--speed-mm-s", "inf"], 2, "--speed-mm-s"),
    ("check --margin-mm nan", ["check", "{plan}", "--margin-mm", "nan"], 2, "--margin-mm"),
    ("robot fk --theta1-deg inf", ["robot", "fk", "--theta1-deg", "inf"], 2, "--theta1-deg"),
    ("robot profile --L-mm nan", ["robot", "profile", "--L-mm", "nan", "--no-figures"], 2, "--L-mm"),
    ("phantom info --robot-diameter-mm inf", ["phantom", "info", "{DEFAULT}", "--robot-diameter-mm", "inf"], 2,
     "--robot-diameter-mm"),
    ("phantom generate --variation nan", ["phantom", "generate", "--seed", "1", "--variation", "nan",
                                          "--out", "{dir}/v.stl"], 2, "--variation"),
    ("batch --margin-mm inf", ["batch", "{dir}", "--margin-mm", "inf"], 2, "--margin-mm"),
    ("batch --patch-mm inf,1", ["batch", "{dir}", "--patch-mm", "inf,1"], 2, "--patch-mm"),
    ("design --tube-tilt-deg nan", ["design", "{dir}", "--vary", "bend_limit_deg=30", "--tube-tilt-deg", "nan"], 2,
     "--tube-tilt-deg"),
    ("calibrate --step-deg inf", ["calibrate", "--step-deg", "inf", "--out", "{dir}/r.toml"], 2, "--step-deg"),
    # unknown keys in the settings files, with the nearest known key
    ("robot info misspelt key", ["robot", "info", "--robot", "{misspelt_robot}"], 2,
     "unknown key bend_limt_deg in [sections] of"),
    ("plan misspelt robot key", ["plan", "--robot", "{misspelt_robot}"], 2, "did you mean bend_limit_deg?"),
    ("execute unknown rig key", ["execute", "{plan}", "--port", "sim", "--dry-run", "--rig", "{unknown_rig}"], 2,
     "unknown key rate_hx in [stream] of"),
]


@pytest.fixture(scope="module")
def robust_files(files):
    """The catalogue's inputs and a misspelt robot.toml, a rig.toml with an unknown key and a lone sidecar."""
    d = files["dir"]
    robot = (REPO / "planner" / "data" / "robot.toml").read_text()
    (d / "misspelt_robot.toml").write_text(robot.replace("bend_limit_deg = 30.0", "bend_limit_deg = 30.0\n"
                                                         "bend_limt_deg = 45", 1))
    rig = (REPO / "hw" / "data" / "rig.toml").read_text()
    (d / "unknown_rig.toml").write_text(rig.replace("[stream]\n", "[stream]\nrate_hx = 100\n", 1))
    (d / "sidecar_only.json").write_text("{}")
    return {**files, "misspelt_robot": d / "misspelt_robot.toml", "unknown_rig": d / "unknown_rig.toml",
            "sidecar_only": d / "sidecar_only.stl"}


@pytest.mark.parametrize("name, argv, code, words", ROBUST_CASES, ids=[c[0] for c in ROBUST_CASES])
def test_robust_bad_input_is_one_line_with_the_right_exit_code(robust_files, name, argv, code, words, capsys,
                                                               tmp_path):
    before = {p.name: p.stat().st_mtime_ns for p in robust_files["dir"].iterdir()}
    test_bad_input_is_one_line_with_the_right_exit_code(robust_files, name, argv, code, words, capsys, tmp_path)
    assert {p.name: p.stat().st_mtime_ns for p in robust_files["dir"].iterdir()} == before  # nothing written


# ---- robust: a batch row for every mesh-like entry -------------------------------------------

def test_batch_gives_a_mesh_row_to_every_entry_it_cannot_read(tmp_path, capsys):
    folder = tmp_path / "links"
    folder.mkdir()
    (folder / "dangling.stl").symlink_to(tmp_path / "nowhere" / "x.stl")
    (folder / "loop.stl").symlink_to(folder / "loop.stl")
    (folder / "a folder.obj").mkdir()
    code, err = _run(["batch", folder, "--out", tmp_path / "out", "--no-report", "--no-progress", "--workers", "1"],
                     capsys)
    assert code == 0, err
    rows = (tmp_path / "out" / "summary.csv").read_text().splitlines()[1:]
    got = {r.split(",")[0]: r.split(",")[3] for r in rows}
    assert got == {"a folder.obj": "mesh", "dangling.stl": "mesh", "loop.stl": "mesh"}, rows


# ---- robust: two runs into one --out ---------------------------------------------------------

def test_a_second_run_into_the_same_out_is_refused_while_the_first_runs(files, tmp_path, capsys):
    out = tmp_path / "out"
    shutil.copytree(files["plan"].parent, out)
    before = _tree(out)
    first, master = _espin(["plan", "--out", out, "--no-figures"])
    try:
        _read(master, until="loading")  # the first run holds the folder from before its first progress line
        code, err = _run(["plan", "--out", out, "--no-figures"], capsys)
        first.send_signal(signal.SIGINT)
        _read(master)
        assert first.wait() == 130
    finally:
        os.close(master)
        if first.poll() is None:
            first.kill()
    assert code == 2, err
    _one_line(err)
    assert "another espin run is writing" in err[0], err
    assert _tree(out) == before
    assert sorted(q.name for q in tmp_path.iterdir()) == ["out"]  # the lock went with the first run


# ---- robust: coordinates that begin with a minus sign ----------------------------------------

def test_options_take_coordinates_that_begin_with_a_minus_sign():
    argv = ["plan", "--entry", "-12.5,160,-480:0,0.1,-1", "--target", "-3,40,-120", "--ellipse-centre-mm", "-5,3",
            "--points", "-1,2;3,-4", "--fixed-roll-deg", "-20", "--no-figures"]
    args = build_parser(argv).parse_args(join_negative_values(build_parser(argv), argv))
    assert args.entry == "-12.5,160,-480:0,0.1,-1" and args.target == "-3,40,-120"
    assert args.ellipse_centre_mm == (-5.0, 3.0) and args.points == ((-1.0, 2.0), (3.0, -4.0))
    assert args.fixed_roll_deg == -20.0 and args.no_figures


def test_the_documented_entry_form_works(capsys):
    code, err = _run(["phantom", "info", DEFAULT, "--entry", "-0.0,0,0:0.001,0.1025,-0.9947", "--json"], capsys)
    assert code == 0, err


# ---- robust: the in-airway patch at least the jet's spot; axes said one way -------------------

def test_the_default_wall_patch_is_at_least_the_jet_spot(files):
    plan = json.loads(files["plan"].read_text())  # espin plan with every default
    patch = plan["target"]["patch"]
    tip = np.asarray(plan["segments"][0]["knots"]["tip_mm"][-1], float)
    flight_mm = float(np.linalg.norm(np.asarray(patch["centre_mm"]) - tip))
    spot_radius_mm = flight_mm * math.tan(DepositionModel().cone_half_angle_rad)
    assert patch["a_mm"] == patch["b_mm"] == pytest.approx(spot_radius_mm, rel=0.15)
    assert 2 * patch["a_mm"] > 3.0  # a spot a few mm across, not the 2 x 1.5 mm patch inside it


def test_patches_are_printed_as_full_axes():
    assert _patch_words(1.0, 0.75) == "a 2 x 1.5 mm wall patch (full axes)"
    assert "spot" in _patch_words(0.0, 0.0)
