"""espin batch: a real batch end to end (generated phantom + a "3D Slicer export" + a corrupt mesh),
resume, Dask distributed against local processes, the CLI, and the committed reference batch."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest

from planner.batch.jobs import BatchSettings, input_key
from planner.batch.rows import (
    ALL_COLUMNS,
    GOLDEN_FILE,
    RENAMED_COLUMNS,
    SUMMARY_COLUMNS,
    key_figures,
    read_summary,
    summary_csv_text,
)
from planner.batch.run import RunOptions, run_batch
from planner.batch.store import finished_rows
from planner.core.errors import ConfigError
from planner.plan import load_plan

REPO = Path(__file__).resolve().parent.parent
REFERENCE = REPO / "results" / "batch"

INSERTION_REASONS = {"bend_limit", "out_of_reach", "rigid_tube", "lumen_narrow", "no_clear_pose", "solver_failed",
                     "certification", "no_push_at_resolution", "tight_at_resolution"}
SWEEP_REASONS = {"jet_misses", "jet_blocked", "unreachable", "limits", "certification", "error"}
SETTINGS = BatchSettings(max_generation=1)  # the main bronchi: two targets a phantom keeps the suite fast
DETERMINISTIC = ("phantom", "target", "reachable", "reason", "insertion_clearance_mm", "depth_mm", "iterations",
                 "coverage", "uniformity_cv", "overspray", "tracking_rms_mm", "branch", "generation", "sweep_reason")


def _make_cohort(folder: Path) -> None:
    """g1.stl (+ sidecar): a generated one-generation phantom; broken.stl: an STL with no faces;
    notes.txt: not a mesh (ignored)."""
    from planner.world.generator.generator import generate_phantom, write_phantom

    folder.mkdir(parents=True, exist_ok=True)
    mesh, side = generate_phantom(1, 1)
    write_phantom(folder / "g1.stl", mesh, side)
    (folder / "broken.stl").write_text("solid broken\nfacet normal 0 0 1\nendsolid broken\n")
    (folder / "notes.txt").write_text("not a mesh\n")


@pytest.fixture(scope="module")
def cohort(tmp_path_factory):
    """The folders and one real batch over them on 2 local processes."""
    root = tmp_path_factory.mktemp("batch")
    small = root / "small"
    _make_cohort(small)
    mixed = root / "mixed"
    mixed.mkdir()
    for f in small.iterdir():
        shutil.copy(f, mixed / f.name)
    # A real-looking segmentation: closed, capped trachea, LPS scanner coordinates, ~75k faces, no sidecar.
    from planner.world.generator.generator import slicer_export_mesh

    mesh, _side = slicer_export_mesh(101)
    mesh.export(mixed / "slicer_airway.stl")
    out = root / "out"
    res = run_batch(mixed, out, SETTINGS, RunOptions(workers=2, progress=False))
    return {"small": small, "mixed": mixed, "out": out, "result": res}


def _by(rows, phantom):
    return [r for r in rows if r["phantom"] == phantom]


def test_summary_contract_and_rows(cohort):
    res = cohort["result"]
    text = (cohort["out"] / "summary.csv").read_text()
    header = text.splitlines()[0].split(",")
    assert tuple(header[: len(SUMMARY_COLUMNS)]) == SUMMARY_COLUMNS
    rows = read_summary(cohort["out"] / "summary.csv")
    assert [r["phantom"] for r in rows] == sorted(r["phantom"] for r in rows)  # sorted by file name
    assert {r["phantom"] for r in rows} == {"broken.stl", "g1.stl", "slicer_airway.stl"}  # notes.txt is no mesh
    assert res.executor == "processes:2" and res.phantoms_run == 3 and res.items_resumed == 0
    g1 = _by(rows, "g1.stl")
    assert sorted(r["target"] for r in g1) == ["LMB", "RMB"]
    for r in rows:
        if r["reachable"]:
            assert r["reason"] == ""
            assert r["insertion_clearance_mm"] >= SETTINGS.margin_mm - 1e-9
            assert r["depth_mm"] > 0 and r["iterations"] > 0 and r["plan_time_s"] > 0
            assert r["sweep_reason"] in SWEEP_REASONS | {""}
            if r["sweep_reason"] == "":  # a certified sweep: its deposit figures are real fractions
                assert 0.0 <= r["coverage"] <= 1.0 and 0.0 <= r["overspray"] <= 1.0
                assert r["uniformity_cv"] >= 0 and r["tracking_rms_mm"] >= 0
                assert r["sweep_min_clearance_mm"] >= SETTINGS.margin_mm - 1e-9
            else:
                assert r["coverage"] is None and r["message"]
        else:
            assert r["reason"] and r["message"], r
            assert r["insertion_clearance_mm"] is None and r["coverage"] is None and r["plan_file"] == ""


def test_corrupt_mesh_is_a_row_with_its_reason(cohort):
    rows = _by(read_summary(cohort["out"] / "summary.csv"), "broken.stl")
    assert len(rows) == 1
    (r,) = rows
    assert r["target"] == "" and not r["reachable"] and r["reason"] == "mesh"
    assert "broken.stl" in r["message"] and "export" in r["message"]  # says what to do


def test_plans_are_certified_plan_files_of_the_right_mesh(cohort):
    from planner.core.hashing import sha256_file

    rows = read_summary(cohort["out"] / "summary.csv")
    reach = [r for r in rows if r["reachable"]]
    assert reach, "the generated phantom's right main bronchus is reachable"
    assert any(r["sweep_reason"] == "" for r in reach), "at least one sweep is planned and certified"
    for r in reach:
        plan = load_plan(cohort["out"] / r["plan_file"])  # validates against the schema
        assert plan.certificate["ok"]
        assert plan.phantom["sha256"] == sha256_file(cohort["mixed"] / r["phantom"])
        ins = plan.segment("insertion")
        assert ins.knots["depth_mm"][-1] == pytest.approx(r["depth_mm"], rel=1e-5)
        # The plan's certified clearance covers insertion and sweep: never above either one.
        assert plan.certificate["min_clearance_mm"] <= r["insertion_clearance_mm"] + 1e-5  # the CSV keeps 6 digits
        assert r["plan_clearance_mm"] == pytest.approx(plan.certificate["min_clearance_mm"], abs=1e-5)  # the plan's own
        sweep = plan.segment("sweep")
        assert (sweep is not None) == (r["sweep_reason"] == "")
        if sweep is not None:  # depth and roll are held at the insertion's end through the sweep
            assert set(sweep.knots["depth_mm"].tolist()) == {ins.knots["depth_mm"][-1]}
    # An independent re-certification of a batch plan (insertion + sweep) by 'espin check'.
    from planner.cli import main

    with_sweep = next(r for r in reach if r["sweep_reason"] == "")
    assert main(["check", str(cohort["out"] / with_sweep["plan_file"])]) == 0


def test_slicer_like_export_entry_and_main_bronchi(cohort):
    """A mesh it was never tuned on: no sidecar, LPS offsets, ~75k faces. The entry must be found
    (largest flat cap) and both main bronchi either planned or refused with a clear reason."""
    man = json.loads((cohort["out"] / "items" / "slicer_airway.stl" / "_phantom.json").read_text())
    assert man["error"] is None and man["entry"]["source"] == "cap"
    assert man["entry"]["origin_mm"][2] < -400  # scanner coordinates, not re-centred
    gen1 = [b["name"] for b in man["outline"]["branches"] if b["generation"] == 1]
    assert len(gen1) == 2
    rows = _by(read_summary(cohort["out"] / "summary.csv"), "slicer_airway.stl")
    assert sorted(r["target"] for r in rows) == sorted(gen1)
    for r in rows:
        assert r["reachable"] or (r["reason"] in INSERTION_REASONS and r["message"]), r
    assert any(r["reachable"] for r in rows), rows


def test_report_embeds_every_figure(cohort):
    out = cohort["out"]
    res = cohort["result"]
    html = (out / "report.html").read_text()
    md = (out / "report.md").read_text()
    assert len(res.report["figures"]) == 3 + 2  # one map per phantom + distributions + outcomes
    for f in res.report["figures"]:
        f = Path(f)
        assert f.is_file() and f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        rel = str(f.relative_to(out))
        assert rel in html and rel in md
    for reason in {r["reason"] for r in res.rows if not r["reachable"]}:
        assert reason in html and reason in md
    assert md.count("\n### ") == 3


def test_resume_skips_finished_items(cohort):
    out = cohort["out"]
    before = (out / "summary.csv").read_text()
    res = run_batch(cohort["mixed"], out, SETTINGS, RunOptions(workers=2, resume=True, progress=False, report=False))
    assert res.phantoms_run == 0 and res.items_run == 0 and res.items_resumed == len(res.rows)
    assert (out / "summary.csv").read_text() == before


def test_resume_key_follows_inputs(cohort, robot):
    """An item counts as finished only with the same mesh, robot and settings: otherwise it is planned again."""
    out, mesh = cohort["out"], cohort["mixed"] / "g1.stl"
    key = input_key(mesh, robot.sha256, SETTINGS)
    rows, done = finished_rows(out, "g1.stl", key)
    assert rows is not None and done == {"LMB", "RMB"}
    other = input_key(mesh, robot.sha256, BatchSettings(max_generation=1, margin_mm=0.5))
    assert other != key and finished_rows(out, "g1.stl", other) == (None, set())
    assert input_key(mesh, "0" * 64, SETTINGS) != key
    # One item lost (or half-written by a crash and never renamed): the rest is kept, that one redone.
    item = out / "items" / "g1.stl" / "LMB.json"
    saved = item.read_bytes()
    item.unlink()
    try:
        rows, done = finished_rows(out, "g1.stl", key)
        assert rows is None and done == {"RMB"}
    finally:
        item.write_bytes(saved)


def test_dask_local_cluster_gives_the_same_summary(cohort, tmp_path):
    distributed = pytest.importorskip("distributed")
    # Two worker processes, as on a real cluster (threads would share one interpreter's state).
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0") as cluster:
        res = run_batch(cohort["small"], tmp_path / "dask", SETTINGS,
                        RunOptions(scheduler=cluster.scheduler_address, progress=False, report=False))
    assert res.executor.startswith("dask:")
    local = [r for r in read_summary(cohort["out"] / "summary.csv") if r["phantom"] in ("g1.stl", "broken.stl")]
    dask = read_summary(tmp_path / "dask" / "summary.csv")
    assert [(r["phantom"], r["target"]) for r in dask] == [(r["phantom"], r["target"]) for r in local]
    for a, b in zip(dask, local):
        for c in DETERMINISTIC:
            if isinstance(a[c], float):
                assert a[c] == pytest.approx(b[c], rel=1e-6, abs=1e-9), (a["target"], c)
            else:
                assert a[c] == b[c], (a["target"], c)


def test_dask_unreachable_scheduler_is_one_line(tmp_path):
    pytest.importorskip("distributed")
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "x.stl").write_text("solid x\nendsolid x\n")
    with pytest.raises(ConfigError, match="cannot reach the Dask scheduler"):
        run_batch(tmp_path / "in", tmp_path / "out", options=RunOptions(scheduler="tcp://127.0.0.1:9", progress=False))


def test_cli_json_and_errors(cohort, capsys):
    from planner.cli import main

    rc = main(["batch", str(cohort["mixed"]), "--out", str(cohort["out"]), "--max-generation", "1", "--resume",
               "--json", "--no-report"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert d["items_run"] == 0 and d["items"] == d["reachable"] + d["unreachable"] == len(cohort["result"].rows)
    assert d["summary_csv"].endswith("summary.csv")
    assert main(["batch", str(cohort["out"] / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "is not a folder" in err
    assert main(["batch", str(cohort["small"]), "--patch-mm", "2"]) == 2
    assert "--patch-mm" in capsys.readouterr().err


@pytest.mark.parametrize("kw, word", [({"margin_mm": -1.0}, "margin_mm"), ({"sweep_mode": "spray"}, "sweep_mode"),
                                      ({"max_generation": 0}, "max_generation"), ({"targets": ("",)}, "targets")])
def test_settings_name_the_bad_value(kw, word):
    with pytest.raises(ConfigError, match=word):
        BatchSettings(**kw)


def test_csv_round_trip():
    row = {c: None for c in ALL_COLUMNS} | {"phantom": "a, b.stl", "target": "RMB", "reachable": True, "reason": "",
                                            "insertion_clearance_mm": 1.23456789, "iterations": 12, "coverage": 1.0,
                                            "message": "said \"why\", twice"}
    (back,) = _read_text(summary_csv_text([row]))
    assert back["phantom"] == "a, b.stl" and back["reachable"] is True and back["iterations"] == 12
    assert back["insertion_clearance_mm"] == pytest.approx(1.23456789, rel=1e-5) and back["depth_mm"] is None
    assert back["message"] == row["message"]


def _read_text(text):
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".csv", delete=False) as f:
        f.write(text)
    try:
        return read_summary(f.name)
    finally:
        Path(f.name).unlink()


def test_reference_batch_golden():
    """results/batch (regenerated by 'espin batch phantoms/ --out results/batch'): the schema, the
    figures the report links, and the key figures recorded in golden.json."""
    summary = REFERENCE / "summary.csv"
    assert summary.is_file(), "the reference batch is missing: espin batch phantoms/ --out results/batch"
    header = tuple(RENAMED_COLUMNS.get(c, c) for c in summary.read_text().splitlines()[0].split(","))
    # a reference batch run before plan_clearance_mm existed reads back under today's names without it
    expected = ALL_COLUMNS if "plan_clearance_mm" in header else tuple(c for c in ALL_COLUMNS if c != "plan_clearance_mm")
    assert header == expected
    rows = read_summary(summary)
    golden = json.loads((REFERENCE / GOLDEN_FILE).read_text())
    now = key_figures(rows)
    assert tuple(RENAMED_COLUMNS.get(c, c) for c in golden["columns"]) == header
    assert (now["items"], now["reachable"]) == (golden["items"], golden["reachable"])
    assert set(now["phantoms"]) == set(golden["phantoms"])
    shipped = {p.name for p in (REPO / "phantoms").glob("*.stl")}
    assert set(now["phantoms"]) == shipped
    for name, g in golden["phantoms"].items():
        n = now["phantoms"][name]
        assert n["targets"] == g["targets"] and n["reachable"] == g["reachable"] and n["reasons"] == g["reasons"]
        if g["median_clearance_mm"] is not None:
            assert n["median_clearance_mm"] == pytest.approx(g["median_clearance_mm"], abs=0.05)
    for r in rows:
        assert r["reachable"] or r["reason"] in INSERTION_REASONS | {"mesh", "no_target", "no_targets"}
        if r["reachable"]:
            assert r["insertion_clearance_mm"] >= 0.3 - 1e-9 and math.isfinite(r["depth_mm"])
    html = (REFERENCE / "report.html").read_text()
    md = (REFERENCE / "report.md").read_text()
    for name in now["phantoms"]:
        fig = f"figures/map_{name}.png"
        assert (REFERENCE / fig).is_file() and fig in html and fig in md


def test_replanning_a_shipped_phantom_reproduces_its_reference_rows(tmp_path):
    """The reference batch is re-planned, not only re-read: one shipped phantom (11 targets, two of
    them reachable) through the whole batch engine with the reference's settings must give the
    rows results/batch/summary.csv and golden.json hold for it."""
    name = "bronchus_s005.stl"
    meta = json.loads((REFERENCE / "batch.json").read_text())
    folder = tmp_path / "one"
    folder.mkdir()
    for suffix in (".stl", ".json"):
        shutil.copy(REPO / "phantoms" / name.replace(".stl", suffix), folder)
    settings = BatchSettings(**{**meta["settings"], "targets": tuple(meta["settings"]["targets"])})
    res = run_batch(folder, tmp_path / "out", settings, RunOptions(workers=1, progress=False, report=False))
    golden = json.loads((REFERENCE / GOLDEN_FILE).read_text())["phantoms"][name]
    now = key_figures(res.rows)["phantoms"][name]
    assert now["targets"] == golden["targets"]
    assert now["reachable"] == golden["reachable"] and now["reasons"] == golden["reasons"]
    assert now["median_clearance_mm"] == pytest.approx(golden["median_clearance_mm"], abs=0.05)
    reference = {r["target"]: r for r in read_summary(REFERENCE / "summary.csv") if r["phantom"] == name}
    for r in res.rows:
        ref = reference[r["target"]]
        assert (r["reachable"], r["reason"]) == (ref["reachable"], ref["reason"]), r["target"]
        if r["reachable"]:
            assert r["insertion_clearance_mm"] == pytest.approx(ref["insertion_clearance_mm"], abs=0.05)
            assert r["depth_mm"] == pytest.approx(ref["depth_mm"], abs=1.0)


def test_ctrl_c_stops_the_workers_and_says_how_to_go_on(cohort, tmp_path):
    """What a terminal's Ctrl-C does (SIGINT to the whole process group) once the first phantom is
    written: exit 130, one line naming what finished and --resume, no traceback, no worker left."""
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "planner.cli", "batch", str(cohort["mixed"]), "--out", str(out),
                          "--workers", "2", "--max-generation", "1", "--no-progress"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 120
    while not list(out.glob("items/*/_phantom.json")) and time.monotonic() < deadline and p.poll() is None:
        time.sleep(0.2)
    assert p.poll() is None, "the batch finished before it could be interrupted"
    os.killpg(p.pid, signal.SIGINT)
    _out, err = p.communicate(timeout=60)
    assert p.returncode == 130
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--resume" in lines[0] and "Traceback" not in err, err
    left = []
    for _ in range(20):  # the terminated workers and multiprocessing's resource tracker take a moment to go
        left = subprocess.run(["ps", "-s", str(p.pid), "-o", "pid=,stat=,args="], capture_output=True,
                              text=True).stdout.strip().splitlines()
        if not left:
            break
        time.sleep(0.25)
    assert left == [], f"processes left running: {left}"
