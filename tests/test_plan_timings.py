"""`espin plan` says where its time went: one printed line, and `timings` in
summary.json and in the --json output, with every stage and a total that covers them."""

from __future__ import annotations

import json

import pytest
from lumens import straight_lumen

from planner.cli import main
from planner.cli.plan import TIMING_LABELS


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    d = tmp_path_factory.mktemp("timed")
    lumen = straight_lumen(radius_mm=8.0, length_mm=200.0)
    path = d / "tube.stl"
    lumen.mesh.export(path)
    o, ax = lumen.entry2phantom[:3, 3], lumen.entry2phantom[:3, 2]
    path.with_suffix(".json").write_text(json.dumps({"units": "mm", "entry": {"origin_mm": o.tolist(), "axis": ax.tolist()}}))
    return path


def test_json_and_summary_carry_the_timings(tube, tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["plan", "--phantom", str(tube), "--target", "0,0,150", "--out", str(out), "--no-figures",
                 "--no-sweep", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    t = printed["timings"]
    assert json.loads((out / "summary.json").read_text())["timings"] == t
    for key in ("load_s", "collision_s", "sdf_s", "problem_s", "final_pose_s", "nlp_s", "certify_s", "write_s"):
        assert t[key] >= 0.0, key
    assert "sweep_s" not in t  # --no-sweep
    parts = sum(v for k, v in t.items() if k in TIMING_LABELS and k != "start_s" and v is not None)
    assert t["total_s"] >= parts - 1e-6


def test_the_summary_prints_one_line_of_timings(tube, tmp_path, capsys):
    assert main(["plan", "--phantom", str(tube), "--target", "0,0,150", "--out", str(tmp_path / "o"), "--no-figures",
                 "--no-sweep"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.strip().startswith("time ")]
    assert len(lines) == 1 and "solve" in lines[0] and "certify" in lines[0] and "problem build" in lines[0]


def test_a_phantom_plan_draws_its_figures_unless_told_not_to(tube, tmp_path, capsys):
    """With --no-figures: plan.json and summary.json only, and a line naming the 3D view; by default
    the two insertion figures beside them (the sweep's too when it runs)."""
    plain, drawn = tmp_path / "plain", tmp_path / "drawn"
    assert main(["plan", "--phantom", str(tube), "--target", "0,0,150", "--out", str(plain), "--no-sweep",
                 "--no-figures"]) == 0
    printed = capsys.readouterr().out
    assert "figures: none (--no-figures)" in printed and f"espin view {plain / 'plan.json'}" in printed
    assert sorted(p.name for p in plain.iterdir()) == ["plan.json", "summary.json"]
    summary = json.loads((plain / "summary.json").read_text())
    assert summary["figures"] == {}
    assert main(["plan", "--phantom", str(tube), "--target", "0,0,150", "--out", str(drawn), "--no-sweep"]) == 0
    assert "figures: none" not in capsys.readouterr().out
    assert sorted(p.name for p in drawn.iterdir()) == ["insertion.png", "insertion_bends.png", "plan.json",
                                                      "summary.json"]
    assert all((drawn / p).stat().st_size > 0 for p in ("insertion.png", "insertion_bends.png"))
