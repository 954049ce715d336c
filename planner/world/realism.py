"""How alike two cohorts of airway trees are, feature by feature: the realism table.

A feature is one column of the morphometry tables (:mod:`planner.world.morphometry`) over one
group of rows: a named main or lobar bronchus (``RUL angle_from_entry_deg``), the segmental
bronchi pooled (``segmental length_mm``) or the trees (``tree trachea_bow_mm``). For each, the
reference cohort's (the real trees') median, quartiles and range, and each other cohort's median
and two-sample Kolmogorov-Smirnov statistic against the reference (``scipy.stats.ks_2samp``: 0 the
same empirical distribution, 1 no overlap). Rows are dicts as the tables' CSV gives them.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from scipy.stats import ks_2samp

from planner.core.atomic import atomic_write_text
from planner.core.errors import ConfigError
from planner.world.morphometry import LOBAR, MAIN

BRANCH_FEATURES = ("angle_from_parent_deg", "angle_from_entry_deg", "length_mm", "diameter_mm")
"""The per-branch columns compared."""
TREE_FEATURES = ("trachea_length_mm", "trachea_diameter_mm", "trachea_bow_mm", "trachea_turn_deg",
                 "trachea_tilt_deg", "straight_reach_mm", "tilted_reach_mm", "carina_angle_deg")
"""The per-tree columns compared."""
GROUPS = MAIN + LOBAR + ("segmental",)
"""The branch groups: each main and lobar bronchus by name, the segmental ones pooled."""


def values(rows: list[dict], group: str, column: str) -> np.ndarray:
    """(N,) the finite values of ``column`` over the rows of ``group`` (a branch name,
    'segmental', or 'tree' for tree rows, which are all taken)."""
    if group == "tree":
        sel = rows
    elif group == "segmental":
        sel = [r for r in rows if r.get("level") == "segmental"]
    else:
        sel = [r for r in rows if r.get("branch") == group]
    out = [_number(r.get(column)) for r in sel]
    return np.asarray([v for v in out if v is not None and math.isfinite(v)], float)


def _number(v) -> float | None:
    if v is None or v == "":
        return None
    try:
        return float(v)
    except (TypeError, ValueError):
        return None


def spread(v: np.ndarray) -> dict:
    """{'n', 'median', 'q25', 'q75', 'min', 'max'} of (N,) values (NaN when empty)."""
    if not len(v):
        return {"n": 0, **{k: math.nan for k in ("median", "q25", "q75", "min", "max")}}
    q25, med, q75 = np.percentile(v, [25, 50, 75])
    return {"n": int(len(v)), "median": float(med), "q25": float(q25), "q75": float(q75),
            "min": float(v.min()), "max": float(v.max())}


def features() -> list[tuple[str, str]]:
    """[(group, column)]: every branch group x branch feature, then the tree features."""
    return [(g, c) for g in GROUPS for c in BRANCH_FEATURES] + [("tree", c) for c in TREE_FEATURES]


def realism_table(reference: tuple[list, list], others: dict) -> list[dict]:
    """One dict per feature: ``group``, ``feature``, the reference's ``real_n``, ``real_median``,
    ``real_q25``, ``real_q75``, ``real_min``, ``real_max``, and for each cohort ``name`` in
    ``others`` ({name: (branch rows, tree rows)}): ``name_n``, ``name_median``, ``name_ks``
    (NaN where either side has no value) and ``name_in_range`` (its median within the reference's
    min..max). ``reference`` is (branch rows, tree rows)."""
    out = []
    for group, column in features():
        pick = 1 if group == "tree" else 0
        ref = values(reference[pick], group, column)
        s = spread(ref)
        row = {"group": group, "feature": column, **{f"real_{k}": _r(v) for k, v in s.items()}}
        for name, cohort in others.items():
            v = values(cohort[pick], group, column)
            med = float(np.median(v)) if len(v) else math.nan
            ks = float(ks_2samp(ref, v).statistic) if len(ref) and len(v) else math.nan
            row.update({f"{name}_n": int(len(v)), f"{name}_median": _r(med), f"{name}_ks": _r(ks, 3),
                        f"{name}_in_range": bool(len(v) and len(ref) and s["min"] <= med <= s["max"])})
        if s["n"] or any(row[f"{n}_n"] for n in others):
            out.append(row)
    return out


def _r(v, nd: int = 2):
    return v if isinstance(v, int) else (round(float(v), nd) if math.isfinite(float(v)) else math.nan)


def lobar_angles_in_range(table: list[dict], name: str) -> list[str]:
    """The lobar-angle features (every lobar bronchus, angle from its parent and from the entry
    axis) whose cohort ``name`` median lies outside the real min..max, as 'RUL angle_from_entry_deg'."""
    bad = []
    for r in table:
        if r["group"] in LOBAR and r["feature"] in ("angle_from_parent_deg", "angle_from_entry_deg"):
            if r.get(f"{name}_n") and not r.get(f"{name}_in_range"):
                bad.append(f"{r['group']} {r['feature']}")
    return bad


def write_csv(path: str | Path, rows: list[dict], columns: tuple | list | None = None) -> Path:
    """Write ``rows`` (dicts) as CSV with ``columns`` (default the first row's keys), atomically."""
    cols = list(columns or (rows[0].keys() if rows else []))
    lines = [",".join(cols)]
    for r in rows:
        lines.append(",".join(_cell(r.get(c)) for c in cols))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def _cell(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    s = str(v)
    return f'"{s}"' if "," in s or '"' in s else s


def read_csv(path: str | Path) -> list[dict]:
    """The rows of a CSV table written by :func:`write_csv` (values as strings)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"no table {p}: write it with espin phantom stats ... --out {p.parent}")
    with p.open(newline="") as f:
        return list(csv.DictReader(f))


def markdown(table: list[dict], cohorts: list[str]) -> str:
    """The realism table as a markdown table: per feature the real median, IQR and range, and per
    cohort in ``cohorts`` its median (starred when outside the real range) and KS statistic."""
    head = ["group", "feature", "real median", "real IQR", "real range"]
    for c in cohorts:
        head += [f"{c} median", f"{c} KS"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table:
        cells = [r["group"], r["feature"], _md(r["real_median"]), f"{_md(r['real_q25'])}-{_md(r['real_q75'])}",
                 f"{_md(r['real_min'])}-{_md(r['real_max'])}"]
        for c in cohorts:
            star = "" if r.get(f"{c}_in_range") or not r.get(f"{c}_n") else " *"
            cells += [_md(r.get(f"{c}_median")) + star, _md(r.get(f"{c}_ks"), 2)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _md(v, nd: int = 1) -> str:
    x = _number(v)
    return "" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"
