"""benchmarks.design_cohorts: the side-by-side reach table counts what the designs.csv rows say."""

from __future__ import annotations

import csv

from benchmarks.design_cohorts import TARGETS, main, reach_table

FIELDS = ["design", "section_plane_offset_deg", "section_length_mm", "n_sections", "phantom", "target",
          "reachable", "reason"]


def _rows(phantoms, offset, reached, reasons):
    return [{"design": f"d{offset}", "section_plane_offset_deg": str(offset), "section_length_mm": "35",
             "n_sections": "2", "phantom": p, "target": t, "reachable": "true" if (p, t) in reached else "false",
             "reason": "" if (p, t) in reached else reasons.get(t, "no_clear_pose")}
            for p in phantoms for t in TARGETS]


def test_counts_per_target_lobar_and_misses(tmp_path):
    reached = {("a", "RMB"), ("b", "RMB"), ("a", "LUL"), ("b", "RLL")}
    rows = _rows(["a", "b"], 0, reached, {"RML": "lumen_narrow"})
    table = reach_table({"real": rows})
    (e,) = table
    assert e["trees"] == 2 and e["per"]["RMB"] == (2, 2) and e["per"]["LMB"] == (0, 2)
    assert e["lobar"] == (2, 10)  # LUL on a, RLL on b, of 5 lobar bronchi x 2 trees
    assert e["misses"] == {"lumen_narrow": 2, "no_clear_pose": 16 - len(reached) - 2}


def test_the_command_writes_table_and_figure_and_leaves_out_a_phantom(tmp_path):
    path = tmp_path / "designs.csv"
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, FIELDS)
        w.writeheader()
        w.writerows(_rows(["a", "default.stl"], 90, {("a", "BI")}, {}))
    assert main([f"gen={path}", "--exclude", "default.stl", "--out", str(tmp_path / "out")]) == 0
    text = (tmp_path / "out" / "reach.md").read_text()
    assert "| gen | 2 sections, planes 90°, 35 mm | 1 |" in text and "**0/5 (0 %)**" in text
    assert (tmp_path / "out" / "reach.png").stat().st_size > 1000
    assert main([f"gen={tmp_path / 'missing.csv'}", "--out", str(tmp_path / "o2")]) == 2
