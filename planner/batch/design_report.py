"""What ``espin design`` writes: designs.csv (design x phantom x target), summary.csv (per design:
reach per generation and per named branch, median clearance), the Pareto fronts of reach against
the fields that make a robot harder to build, the figures and report.html.

Reach is a fraction of items (phantom x target) the design reaches with a certified plan; a target
of generation g is one of the branches of that generation offered by the batch (AirwayTree's
suggested targets, or the --targets given). The *lobar* reach is the reach of generation 2.
"""

from __future__ import annotations

import csv
import html
import io
import math
from pathlib import Path

import numpy as np

from planner.batch.design_space import Design, joint_parameters
from planner.batch.report import reason_counts
from planner.batch.rows import LESION_COLUMNS, format_cell
from planner.core.atomic import atomic_write_json, atomic_write_text
from planner.figures.design import front_figure, heatmap_figure, reach_by_field_figure

ROW_COLUMNS = ("phantom", "target", "branch", "generation", "reachable", "reason", "message",
               "insertion_clearance_mm", "plan_clearance_mm", "depth_mm", "plan_time_s", "via_design")
NAMED_BRANCHES = ("RMB", "LMB", "BI", "RUL", "RML", "RLL", "LUL", "LLL", "Lingula")
LOBAR = ("RUL", "RML", "RLL", "LUL", "LLL")
"""The lobar bronchi: ``reach_lobar`` is the share of (phantom, lobar bronchus) items reached."""
HARDER_WHEN = {"bend_limit_deg": 1, "sections.bend_limit_deg": 1, "outer_diameter_mm": -1,
               "body.outer_diameter_mm": -1, "tube_tilt_deg": 1}
"""Fields that make a robot harder to build (or a procedure harder to do): +1 larger is harder."""


def lesion_columns(rows) -> tuple:
    """The lesion columns of designs.csv: :data:`planner.batch.rows.LESION_COLUMNS` when a row is a
    lesion's (a sidecar's ``lesion``), else none."""
    return LESION_COLUMNS if any(r.get("target") == "lesion" for r in rows) else ()


def _csv(columns, rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for r in rows:
        w.writerow([format_cell(r.get(c)) for c in columns])
    return buf.getvalue()


def design_summary(design: Design, rows: list[dict]) -> dict:
    """Per design: items, reach overall, per generation and per named branch, median clearance."""
    mine = [r for r in rows if r["design"] == design.id and r.get("phantom")]
    out = {"design": design.id, **{f: v for f, v in design.values}, "buildable": design.buildable,
           "refusal": design.refusal, "items": len(mine)}
    if not design.buildable or not mine:
        return out
    reach = [r for r in mine if r["reachable"]]
    out["reach"] = len(reach) / len(mine)
    for g in sorted({r["generation"] for r in mine if r.get("generation") is not None}):
        items = [r for r in mine if r.get("generation") == g]
        out[f"reach_gen{int(g)}"] = sum(r["reachable"] for r in items) / len(items)
    for name in NAMED_BRANCHES:
        items = [r for r in mine if r.get("branch") == name]
        if items:
            out[f"reach_{name}"] = sum(r["reachable"] for r in items) / len(items)
    lobar = [r for r in mine if r.get("branch") in LOBAR]
    if lobar:
        out["reach_lobar"] = sum(r["reachable"] for r in lobar) / len(lobar)
    clr = [r["plan_clearance_mm"] for r in reach if r.get("plan_clearance_mm") is not None]
    out["median_clearance_mm"] = float(np.median(clr)) if clr else None
    out["via_design"] = sum(1 for r in mine if r.get("via_design"))
    out["reasons"] = reason_counts(mine)
    return out


def pareto_front(summaries: list[dict], field: str, metric: str = "reach") -> list[dict]:
    """The designs no other beats: none has at least the ``metric`` with an easier ``field`` value
    (smaller when larger is harder), better in one of the two. Sorted by the field."""
    sense = HARDER_WHEN[field]
    pts = [s for s in summaries if s.get(metric) is not None and s.get(field) is not None]
    front = []
    for s in pts:
        beaten = any(o is not s and o[metric] >= s[metric] and sense * (o[field] - s[field]) <= 0
                     and (o[metric] > s[metric] or o[field] != s[field]) for o in pts)
        if not beaten:
            front.append(s)
    return sorted(front, key=lambda s: s[field])


def write_design_outputs(out_dir: Path, grid: list[Design], rows: list[dict], vary, meta: dict,
                         report: bool = True) -> dict:
    """Write designs.csv, summary.csv, design.json and (``report``) figures/ and report.html."""
    out_dir = Path(out_dir)
    fields = [f for f, _v in vary]
    summaries = [design_summary(d, rows) for d in grid]
    gens = sorted({k for s in summaries for k in s if k.startswith("reach_gen")})
    branches = [f"reach_{b}" for b in NAMED_BRANCHES if any(f"reach_{b}" in s for s in summaries)]
    lobar = ["reach_lobar"] if any("reach_lobar" in s for s in summaries) else []
    sum_cols = ["design", *fields, "buildable", "refusal", "items", "reach", *gens, *lobar, *branches,
                "median_clearance_mm", "via_design"]
    paths = {"designs_csv": atomic_write_text(out_dir / "designs.csv",
                                              _csv(["design", *fields, *ROW_COLUMNS, *lesion_columns(rows)], rows)),
             "summary_csv": atomic_write_text(out_dir / "summary.csv", _csv(sum_cols, summaries))}
    fronts = {f: pareto_front(summaries, f) for f in fields if f in HARDER_WHEN}
    by_id = {d.id: d for d in grid}
    front_joints = {s["design"]: joint_parameters(by_id[s["design"]].robot) for fr in fronts.values() for s in fr}
    atomic_write_json(out_dir / "design.json", {"format": "espin.design/1", **meta, "fields": fields,
                                                "summaries": summaries, "fronts": {f: [s["design"] for s in fr]
                                                                                    for f, fr in fronts.items()},
                                                "front_joint_parameters": front_joints})
    if report:
        paths.update(_write_report(out_dir, fields, summaries, fronts, front_joints, gens, meta))
    return paths


def _write_report(out_dir: Path, fields, summaries, fronts, front_joints, gens, meta) -> dict:
    fig_dir = out_dir / "figures"
    # A field given one value (--vary section_length_mm=35) is a setting of the grid, not an axis
    plotted = [f for f in fields if len({s.get(f) for s in summaries}) > 1] or fields
    figs = {"reach": reach_by_field_figure(summaries, plotted, gens, fig_dir / "reach_by_field.png")}
    if len(plotted) >= 2:
        figs["heatmap"] = heatmap_figure(summaries, plotted[0], plotted[1], "reach_gen2" if "reach_gen2" in gens
                                         else "reach", fig_dir / "heatmap.png")
    for f, fr in fronts.items():
        figs[f"front_{f}"] = front_figure(summaries, fr, f, fig_dir / f"front_{f.replace('.', '_')}.png")
    page = _html(fields, summaries, fronts, front_joints, gens, meta, figs, out_dir)
    return {"report_html": atomic_write_text(out_dir / "report.html", page), "figures": list(figs.values())}


def _pct(v) -> str:
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{100 * v:.0f} %"


def _html(fields, summaries, fronts, front_joints, gens, meta, figs, out_dir: Path) -> str:
    e = html.escape
    H = ["<!doctype html><html lang='en'><head><meta charset='utf-8'><title>espin design report</title>",
         "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
         "table{border-collapse:collapse;font-size:13px;margin:0.5em 0 1.5em}td,th{border:1px solid #ccc;"
         "padding:3px 6px;text-align:right}td.t,th.t{text-align:left}tr.no td{background:#fdecea}"
         "img{max-width:100%}</style></head><body><h1>espin design report</h1><ul>"]
    ok = [s for s in summaries if s["buildable"]]
    H += [f"<li>{len(summaries)} designs ({len(ok)} buildable) over {meta.get('phantoms')} phantoms from "
          f"<code>{e(str(meta.get('folder')))}</code>; varied: {e(', '.join(fields))}</li>",
          f"<li>run on {e(str(meta.get('executor')))} in {meta.get('wall_time_s', 0):.0f} s; "
          f"{meta.get('via_dominance', 0)} items reached only through a less capable design's re-certified "
          "motion (the optimiser missed them)</li></ul>"]
    for name, path in figs.items():
        H.append(f"<img src='{e(str(Path(path).relative_to(out_dir)))}' alt='{e(name)}'>")
    cols = ["design", *fields, "reach", *gens, "reach_lobar", "median_clearance_mm", "refusal"]
    H.append("<h2>Designs</h2><table><tr>" + "".join(f"<th>{e(c)}</th>" for c in cols) + "</tr>")
    for s in summaries:
        cells = [e(format_cell(s.get(c))) if not c.startswith("reach") else _pct(s.get(c)) for c in cols]
        H.append(f"<tr{'' if s['buildable'] else ' class=no'}>" + "".join(f"<td>{c}</td>" for c in cells) + "</tr>")
    H.append("</table>")
    H += _reasons_table(summaries)
    H.append("<h2>Pareto fronts and how to print them</h2>")
    for f, fr in fronts.items():
        H.append(f"<h3>reach against {e(f)}</h3><table><tr><th>design</th><th>{e(f)}</th><th>reach</th><th>N</th>"
                 "<th>S (mm)</th><th>closing angle (deg)</th><th>per-joint rotation (deg)</th><th>joints</th></tr>")
        for s in fr:
            j = front_joints[s["design"]]
            H.append(f"<tr><td>{e(s['design'])}</td><td>{s[f]:g}</td><td>{_pct(s['reach'])}</td><td>{j['N']:g}</td>"
                     f"<td>{j['S_mm']:.2f}</td><td>{j['closing_angle_deg']:.1f}</td>"
                     f"<td>{j['per_joint_rotation_deg']:.1f}</td><td>{e(str(j['joints_per_section']))}</td></tr>")
        H.append("</table>")
    H += ["<p>Each design's robot.toml is in <code>designs/&lt;id&gt;/robot.toml</code> "
          "(<code>espin plan --robot designs/ID/robot.toml</code>), with its whole batch beside it.</p></body></html>", ""]
    return "\n".join(H)


def _reasons_table(summaries: list[dict]) -> list[str]:
    """HTML rows per reason and design ('reachable' first): a refusal at the search's resolution
    (no_clear_pose, no_push_at_resolution) is a proof, tight_at_resolution is not, and neither is
    solver_failed (no complete search was run: a 3-section design where its optimiser fails)."""
    e = html.escape
    reasons = sorted({k for s in summaries for k in s.get("reasons", {})}, key=lambda k: (k != "", k))
    H = ["<h2>Rows by reason</h2><table><tr><th class='t'>design</th>"
         + "".join(f"<th>{e(k or 'reachable')}</th>" for k in reasons) + "</tr>"]
    for s in summaries:
        H.append(f"<tr><td class='t'>{e(s['design'])}</td>"
                 + "".join(f"<td>{s.get('reasons', {}).get(k, 0)}</td>" for k in reasons) + "</tr>")
    return H + ["</table>"]
