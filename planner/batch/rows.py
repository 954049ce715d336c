"""The rows of a batch: one per phantom x target, the summary.csv contract, and the key figures
a reference batch keeps (``golden.json``)."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

import numpy as np

from planner.core.atomic import atomic_write_json

SUMMARY_COLUMNS = (
    "phantom", "target", "reachable", "reason", "insertion_clearance_mm", "depth_mm", "plan_time_s", "iterations",
    "coverage", "uniformity_cv", "overspray", "tracking_rms_mm",
)
"""The *contract* columns of summary.csv, in this order (extra columns follow them)."""

EXTRA_COLUMNS = (
    "message", "branch", "generation", "tip_error_mm", "max_bend_deg", "sweep_mode", "sweep_reason",
    "sweep_min_clearance_mm", "plan_clearance_mm", "sweep_time_s", "prepare_time_s", "plan_file",
)
"""Columns after the contract ones: the reason in words, the sweep's own verdict, timings, the plan."""

LESION_COLUMNS = (
    "lesion_distance_mm", "lesion_reached_within_mm", "lesion_wall_mm", "lesion_diameter_mm", "lesion_nearest_bronchus",
)
"""Columns of the lesion row (target ``lesion``, from a sidecar's ``lesion``): the planned needle's
distance to the lesion, the distance within which it counts as reached, the wall thickness the
needle faces, the lesion's volume-equivalent diameter and the bronchus nearest to it. They follow
:data:`ALL_COLUMNS` in a summary.csv with a lesion row, empty on every other row."""

ALL_COLUMNS = SUMMARY_COLUMNS + EXTRA_COLUMNS

RENAMED_COLUMNS = {"min_clearance_mm": "insertion_clearance_mm"}
"""Older names of columns (a summary.csv written under them reads back under the new ones): the
insertion's clearance was ``min_clearance_mm``, the name the plan file gives the whole plan's."""


def columns_for(rows: list[dict]) -> tuple:
    """The columns of summary.csv for ``rows``: :data:`ALL_COLUMNS`, and :data:`LESION_COLUMNS`
    when a row is a lesion's."""
    return ALL_COLUMNS + (LESION_COLUMNS if any(r.get("target") == "lesion" for r in rows) else ())


def empty_row(phantom: str, target_spec: str) -> dict:
    """A row with every column, not reachable, nothing measured yet (``target`` is the spec)."""
    return {c: None for c in ALL_COLUMNS} | {"phantom": phantom, "target": target_spec, "reachable": False}


def format_cell(v) -> str:
    """A summary.csv cell: booleans true/false, missing empty, floats to 6 significant digits."""
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return str(v).replace("\n", " ")


def summary_csv_text(rows: list[dict]) -> str:
    """summary.csv: the contract columns, then :data:`EXTRA_COLUMNS` (and :data:`LESION_COLUMNS`
    with a lesion row); one row per phantom x target
    (one row with an empty target for a phantom that could not be used). Booleans as true/false,
    missing values empty, floats to 6 significant digits."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    columns = columns_for(rows)
    w.writerow(columns)
    for r in rows:
        w.writerow([format_cell(r.get(c)) for c in columns])
    return buf.getvalue()


def read_summary(path: str | Path) -> list[dict]:
    """summary.csv back as dicts with types: reachable bool, numbers float (iterations, generation
    int), empty cells None."""
    ints = {"iterations", "generation"}
    text_cols = {"phantom", "target", "reason", "message", "branch", "sweep_mode", "sweep_reason", "plan_file",
                 "lesion_nearest_bronchus"}
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            d = {}
            for k, v in r.items():
                k = RENAMED_COLUMNS.get(k, k)
                if k == "reachable":
                    d[k] = v == "true"
                elif k in text_cols:
                    d[k] = v
                elif v == "":
                    d[k] = None
                elif k in ints:
                    d[k] = int(v)
                else:
                    d[k] = float(v)
            rows.append(d)
    return rows


GOLDEN_FILE = "golden.json"
"""Key figures of a reference batch, kept beside its summary.csv and checked by the tests."""


def key_figures(rows: list[dict]) -> dict:
    """What a reference batch must keep showing: per phantom the targets, which are reachable
    and why the others are not, and the median certified clearance; over the batch the counts."""
    per = {}
    for r in rows:
        p = per.setdefault(r["phantom"], {"targets": [], "reachable": [], "reasons": {}, "clearance_mm": []})
        p["targets"].append(r["target"])
        if r["reachable"]:
            p["reachable"].append(r["target"])
            p["clearance_mm"].append(r["insertion_clearance_mm"])
        else:
            p["reasons"][r["target"]] = r["reason"]
    for p in per.values():
        c = p.pop("clearance_mm")
        p["median_clearance_mm"] = round(float(np.median(c)), 3) if c else None
    reach = [r for r in rows if r["reachable"]]
    return {"format": "espin.batch-golden/1", "columns": list(ALL_COLUMNS), "items": len(rows),
            "reachable": len(reach), "phantoms": per}


def write_golden(out_dir: str | Path) -> Path:
    """Record the key figures of the batch in ``out_dir`` (after a change meant to alter them)."""
    out_dir = Path(out_dir)
    return atomic_write_json(out_dir / GOLDEN_FILE, key_figures(read_summary(out_dir / "summary.csv")))
