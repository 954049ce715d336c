"""espin design: the grid of robot designs, what cannot be built and why, the paper's design
against espin batch, the monotonicity of reach in the bend limit and the diameter, resume, CLI."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import pytest

from planner.batch.design_run import dominates, run_design
from planner.batch.design_space import buildability, designs, parse_vary, robot_toml_text
from planner.batch.jobs import BatchSettings
from planner.batch.run import RunOptions, run_batch
from planner.core.errors import ConfigError
from planner.model.joint_profile import critical_N
from planner.model.robot import load_robot
from planner.world.generator.generator import generate_phantom, write_phantom

REPO = Path(__file__).resolve().parent.parent
SETTINGS = BatchSettings(targets=("RMB", "BI", "RUL"), sweep_mode="none")
COMPARED = ("target", "reachable", "reason", "plan_clearance_mm", "depth_mm")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """One shipped phantom (its generator sidecar names the branches)."""
    d = tmp_path_factory.mktemp("design-in")
    for suffix in (".stl", ".json"):
        shutil.copy(REPO / "phantoms" / f"bronchus_s005{suffix}", d)
    return d


@pytest.fixture(scope="module")
def grid_run(folder, tmp_path_factory):
    """A 2 x 2 grid (bend limit x diameter) and one refused design, planned serially."""
    out = tmp_path_factory.mktemp("design-out")
    vary = parse_vary(["bend_limit_deg=30,45", "outer_diameter_mm=4,5", "joint.N=0.6,1.8"])
    return run_design(folder, out, vary, SETTINGS, RunOptions(workers=1, progress=False)), out


def test_vary_needs_field_and_numbers():
    assert parse_vary(["bend_limit_deg=30,40,30"]) == [("bend_limit_deg", [30.0, 40.0])]
    for bad in (["bend_limit_deg"], ["bend_limit_deg=a,b"], ["=3"], ["x=nan"], []):
        with pytest.raises(ConfigError, match="--vary"):
            parse_vary(bad)
    with pytest.raises(ConfigError, match="twice"):
        parse_vary(["joint.N=0.5", "joint.N=0.6"])
    with pytest.raises(ConfigError, match="no numeric field"):
        designs(parse_vary(["body.colour=1"]))


def test_designs_change_the_fields_they_name():
    grid = designs(parse_vary(["section_length_mm=21,28", "outer_diameter_mm=4"]))
    assert [d.label() for d in grid] == ["section_length_mm=21 outer_diameter_mm=4", "section_length_mm=28 outer_diameter_mm=4"]
    a, b = (d.robot for d in grid)
    assert [s.joints for s in b.sections] == [8, 8] and b.segments == 17 and b.sections[0].arc_length_mm == 28.0
    paper = load_robot()
    # the rigid tube follows the body's diameter, the tendon lumens keep their place in the wall
    assert a.outer_diameter_mm == a.rigid_tube_diameter_mm == 4.0
    assert a.tendon_radius_mm == pytest.approx(paper.tendon_radius_mm * 4 / 5)
    assert grid[0].id != grid[1].id and grid[0].id == designs(parse_vary(["section_length_mm=21", "outer_diameter_mm=4"]))[0].id
    text = robot_toml_text(grid[1])
    assert "joints = 8" in text and text.startswith("# espin design")


def test_a_design_the_joint_cannot_close_is_refused_with_the_joint_equations():
    """Six joints share a 30 deg bend: 5 deg each. With N at the critical value of 4 deg the
    contact traces meet at 4 deg (eqs 5-9) and the contour ends there, so the joint cannot turn
    5 deg: refused, and the message names the N whose contour reaches 5 deg."""
    n4 = critical_N(math.radians(4.0))
    (d,) = designs(parse_vary([f"joint.N={n4}"]))
    assert not d.buildable and "closes" in d.refusal
    assert f"N >= {critical_N(math.radians(5.0)):.3f}" in d.refusal
    (ok,) = designs(parse_vary([f"joint.N={critical_N(math.radians(5.0)) * 1.001}"]))
    assert ok.buildable and buildability(ok.robot) == ""
    (wide,) = designs(parse_vary(["joint.N=1.8"]))  # S = 6.3 mm across a 5 mm body
    assert not wide.buildable and "wider than" in wide.refusal
    (odd,) = designs(parse_vary(["section_length_mm=30"]))
    assert not odd.buildable and "whole number" in odd.refusal


def test_dominance_is_along_bend_limit_and_diameter_only():
    g = {d.label(): d for d in designs(parse_vary(["bend_limit_deg=30,45", "outer_diameter_mm=4,5"]))}
    assert dominates(g["bend_limit_deg=45 outer_diameter_mm=4"], g["bend_limit_deg=30 outer_diameter_mm=5"])
    assert dominates(g["bend_limit_deg=30 outer_diameter_mm=4"], g["bend_limit_deg=30 outer_diameter_mm=5"])
    assert not dominates(g["bend_limit_deg=30 outer_diameter_mm=5"], g["bend_limit_deg=45 outer_diameter_mm=5"])
    s = {d.label(): d for d in designs(parse_vary(["section_length_mm=21,28"]))}
    assert not dominates(s["section_length_mm=28"], s["section_length_mm=21"])  # longer is not simply better


def test_reach_never_falls_with_a_larger_bend_limit_or_a_thinner_robot(grid_run):
    res, _out = grid_run
    reached = {d.id: {r["target"] for r in res.rows if r["design"] == d.id and r["reachable"]}
               for d in res.designs if d.buildable}
    pairs = [(a, b) for a in res.designs for b in res.designs if a.buildable and b.buildable and dominates(a, b)]
    assert len(pairs) == 5  # (45,4)>(30,4),(45,5),(30,5); (30,4)>(30,5); (45,5)>(30,5)
    for a, b in pairs:
        assert reached[a.id] >= reached[b.id], (a.label(), b.label())
    for r in res.rows:
        if r.get("via_design"):  # reached with another design's motion: certified again, with this robot
            assert r["reachable"] and r["plan_clearance_mm"] >= SETTINGS.margin_mm


def test_refused_designs_are_rows_that_say_why(grid_run):
    res, out = grid_run
    refused = [r for r in res.rows if r["reason"] == "unbuildable"]
    assert len(refused) == 4 and all("wider than" in r["message"] and r["phantom"] == "" for r in refused)
    summary = (out / "summary.csv").read_text().splitlines()
    assert summary[0].startswith("design,bend_limit_deg,outer_diameter_mm,joint.N,buildable,refusal,items,reach")
    assert len(summary) == 1 + 8
    assert (out / "report.html").is_file() and (out / "figures" / "reach_by_field.png").is_file()
    assert (out / "figures" / "front_bend_limit_deg.png").is_file()
    meta = json.loads((out / "design.json").read_text())
    assert meta["front_joint_parameters"] and all("closing_angle_deg" in j for j in meta["front_joint_parameters"].values())


def test_the_paper_design_reproduces_espin_batch(folder, grid_run, tmp_path):
    res, _ = grid_run
    paper = next(d for d in res.designs if d.label() == "bend_limit_deg=30 outer_diameter_mm=5 joint.N=0.6")
    batch = run_batch(folder, tmp_path / "batch", SETTINGS, RunOptions(workers=1, progress=False, report=False))
    mine = [r for r in res.rows if r["design"] == paper.id]
    assert [tuple(r[c] for c in COMPARED) for r in mine] == [tuple(r[c] for c in COMPARED) for r in batch.rows]


def test_resume_plans_nothing_again(folder, grid_run):
    res, out = grid_run
    again = run_design(folder, out, parse_vary(["bend_limit_deg=30,45", "outer_diameter_mm=4,5", "joint.N=0.6,1.8"]),
                       SETTINGS, RunOptions(workers=1, progress=False, resume=True, report=False))
    assert again.items_run == 0
    key = ("design", "target", "reachable", "reason")
    assert [tuple(r.get(k) for k in key) for r in again.rows] == [tuple(r.get(k) for k in key) for r in res.rows]


def test_cli_json_and_one_line_errors(folder, tmp_path, capsys):
    from planner.cli import main

    rc = main(["design", str(folder), "--vary", "bend_limit_deg=30", "--targets", "RMB", "--out", str(tmp_path / "o"),
               "--workers", "1", "--no-report", "--json"])
    assert rc == 0
    d = json.loads(capsys.readouterr().out)
    assert d["designs"] == d["buildable"] == 1 and d["items"] == 1 and d["reachable"] == 1
    assert main(["design", str(folder), "--vary", "bend_limit=30", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no numeric field" in err[0]
    assert not (tmp_path / "x").exists()


def test_every_design_has_the_same_items(grid_run):
    """The batch offers a robot only the branches at least as wide as it: the items a thicker
    design was not offered are its rows too (unreachable, lumen_narrow), so reach fractions of all
    designs share one denominator."""
    res, _ = grid_run
    items = {d.id: sorted((r["phantom"], r["target"]) for r in res.rows if r["design"] == d.id and r.get("phantom"))
             for d in res.designs if d.buildable}
    assert len({tuple(v) for v in items.values()}) == 1


def test_items_not_offered_to_a_design_become_its_narrow_rows():
    from planner.batch.design_run import unoffered_rows

    thin, thick = designs(parse_vary(["outer_diameter_mm=4,5"]))
    rows = [{"design": thin.id, "phantom": "p.stl", "target": t, "reachable": t == "RMB", "branch": t, "generation": g}
            for t, g in (("RMB", 1), ("RB1", 3))]
    rows.append({"design": thick.id, "phantom": "p.stl", "target": "RMB", "reachable": True, "branch": "RMB", "generation": 1})
    (extra,) = unoffered_rows([thin, thick], rows)
    assert (extra["design"], extra["target"], extra["reachable"], extra["reason"]) == (thick.id, "RB1", False, "lumen_narrow")
    assert extra["generation"] == 3 and extra["outer_diameter_mm"] == 5.0 and "5 mm body" in extra["message"]


def test_tube_tilt_is_a_design_field_that_only_adds_reach(tmp_path):
    """--vary tube_tilt_deg: each design plans with its own tilt; on the Weibel phantom of seed 4
    the untilted tube meets the wall at 90 mm before RMB and BI, tilted 5° it reaches them."""
    d = tmp_path / "in"
    write_phantom(d / "bronchus_s004.stl", *generate_phantom(4, 3, anatomy="weibel"))
    st = BatchSettings(targets=("RMB", "BI"), sweep_mode="none")
    res = run_design(d, tmp_path / "out", parse_vary(["tube_tilt_deg=0,5"]), st,
                     RunOptions(workers=1, progress=False, report=False))
    flat, tilted = res.designs
    assert dominates(tilted, flat) and not dominates(flat, tilted)
    reached = {g.id: {r["target"] for r in res.rows if r["design"] == g.id and r["reachable"]} for g in res.designs}
    assert reached[tilted.id] >= reached[flat.id] and len(reached[tilted.id]) > len(reached[flat.id])
    plans = [tmp_path / "out" / "designs" / tilted.id / r["plan_file"] for r in res.rows
             if r["design"] == tilted.id and r["reachable"] and not r.get("via_design")]
    assert plans and all("tilt_x_rad" in json.loads(p.read_text())["segments"][0]["knots"] for p in plans)
    with pytest.raises(ConfigError, match="tube_tilt_deg"):
        BatchSettings(tube_tilt_deg=45.0)
