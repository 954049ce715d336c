"""The batch report: ``report.html`` and its Markdown twin ``report.md``, with PNG figures beside
them in ``figures/``.

- A reachability map per phantom: the airway centreline (coronal x-z view, LPS mm) from the tree
  outline the batch stored, every targeted branch coloured by the certified minimum clearance of
  its plan, unreachable targets drawn red and dashed with their reason, a mesh that could not be
  used shown as a panel saying why.
- Distributions across the batch: minimum clearance, plan time, sweep coverage; and the reasons
  for failure, counted.
- Tables: per phantom, every target with its figures; the failures with their messages.

The figures are drawn by planner.figures.batch. Degrees and mm in labels, with the unit named.
"""

from __future__ import annotations

import html
import math
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planner.batch.jobs import safe_name
from planner.core.atomic import atomic_write_text
from planner.figures.batch import distributions_figure, reachability_map, reasons_figure

REASON_TEXT = {
    "bend_limit": "needs more bend than the sections allow",
    "out_of_reach": "too far for the robot's length",
    "rigid_tube": "the rigid tube hits the wall first",
    "lumen_narrow": "the lumen is narrower than the robot",
    "no_clear_pose": "no final pose clears the wall, searched at the stated resolution (a proof: certificate in the item file)",
    "no_push_at_resolution": "no push clears the wall at the stated resolution (a proof: certificate in the item file)",
    "tight_at_resolution": "pushes only within the resolution's bounds of the wall; none certified",
    "solver_failed": "the optimiser found none and no complete search was run (not a proof: a 3-section robot where its optimiser fails)",
    "certification": "failed exact collision certification",
    "lesion_out_of_reach": "the closest bronchus the robot reaches leaves the needle too far from the lesion",
    "lesion_unreachable": "the robot reaches none of the bronchi tried towards the lesion",
    "mesh": "the mesh cannot be used",
    "no_target": "no such target in this phantom",
    "outside_airway": "the target point lies outside the lumen",
    "no_targets": "no branch wide enough for the robot",
    "implausible_tree": "the airway tree is not anatomical (rooted wrong?)",
    "tube_outside_entry": "reached only with the rigid tube outside the entry",
    "worker_failed": "the worker process failed",
    "error": "unexpected error (see message)",
}
"""One phrase per reason, for legends and tables."""

TABLE_COLUMNS = (("target", "target"), ("generation", "gen"), ("reachable", "reachable"), ("reason", "reason"),
                 ("insertion_clearance_mm", "insertion clearance (mm)"), ("plan_clearance_mm", "plan clearance (mm)"), ("depth_mm", "depth (mm)"),
                 ("plan_time_s", "plan time (s)"), ("iterations", "iterations"), ("coverage", "coverage"),
                 ("uniformity_cv", "uniformity CV"), ("overspray", "overspray"),
                 ("tracking_rms_mm", "tracking RMS (mm)"), ("sweep_reason", "sweep"))


def _fmt(v, col: str = "") -> str:
    if v is None or v == "":
        return "" if col != "reason" else ""
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return ""
        return f"{v:.2f}" if col not in ("coverage", "uniformity_cv", "overspray") else f"{v:.3f}"
    return str(v)


# --------------------------------------------------------------------------- documents


@dataclass(frozen=True)
class _Report:
    """What both documents (HTML and Markdown) are written from."""

    rows: list
    """Summary rows in summary order."""
    by_phantom: dict
    """{phantom name: its rows}, in summary order."""
    phantoms: dict
    """{phantom name: its manifest dict} (outline, warnings, ...)."""
    meta: dict
    """Batch facts (folder, executor, settings, wall_time_s, robot_sha256)."""
    stats: dict
    """The headline figures (:func:`_stats`)."""
    maps: dict
    """{phantom name: the PNG of its reachability map}."""
    distributions: Path
    """The PNG of the distributions figure."""
    reasons: Path
    """The PNG of the outcomes (reasons) figure."""
    out_dir: Path
    """The batch's output folder (figure links are relative to it)."""

    def rel(self, path: Path) -> str:
        """``path`` relative to the output folder, with forward slashes (a link in the documents)."""
        return str(Path(path).relative_to(self.out_dir)).replace("\\", "/")


def _stats(rows: list[dict]) -> dict:
    def vals(col, rs):
        return np.array([r[col] for r in rs if r.get(col) is not None], float)

    reach = [r for r in rows if r["reachable"]]
    clr, pt, cov = vals("insertion_clearance_mm", reach), vals("plan_time_s", rows), vals("coverage", rows)
    return {
        "items": len(rows), "reachable": len(reach),
        "phantoms": len({r["phantom"] for r in rows}),
        "clearance_median_mm": float(np.median(clr)) if len(clr) else None,
        "clearance_min_mm": float(clr.min()) if len(clr) else None,
        "plan_time_median_s": float(np.median(pt)) if len(pt) else None,
        "coverage_median": float(np.median(cov)) if len(cov) else None,
        "sweeps": int(len(cov)),
    }


def write_report(out_dir: str | Path, rows: list[dict], phantoms: dict, meta: dict, points: dict | None = None) -> dict:
    """Write figures/, report.html and report.md into ``out_dir``.

    ``rows``: summary rows (dicts with the summary.csv columns); ``phantoms``: {name: manifest
    dict (with 'outline', 'warnings', ...)}; ``meta``: batch facts (folder, executor, settings,
    wall_time_s, robot_sha256); ``points``: {(phantom, target): goal [x, y, z] mm}.
    Returns {'html': Path, 'md': Path, 'figures': [Path, ...]}."""
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    points = points or {}
    by_ph: dict[str, list] = {}
    for r in rows:
        by_ph.setdefault(r["phantom"], []).append(r)
    clr = [r["insertion_clearance_mm"] for r in rows if r["reachable"] and r.get("insertion_clearance_mm") is not None]
    crange = (min(clr), max(clr)) if clr else (0.0, 1.0)
    figures = {}
    for name, rs in by_ph.items():
        figures[name] = reachability_map(name, phantoms.get(name) or {}, rs, points,
                                         fig_dir / f"map_{safe_name(name)}.png", crange)
    dist = distributions_figure(rows, fig_dir / "distributions.png")
    reasons = reasons_figure(rows, fig_dir / "reasons.png")
    rep = _Report(rows=rows, by_phantom=by_ph, phantoms=phantoms, meta=meta, stats=_stats(rows), maps=figures,
                  distributions=dist, reasons=reasons, out_dir=out_dir)
    html_path = atomic_write_text(out_dir / "report.html", _html(rep))
    md_path = atomic_write_text(out_dir / "report.md", _markdown(rep))
    return {"html": html_path, "md": md_path, "figures": [*figures.values(), dist, reasons]}


def _settings_line(meta: dict) -> str:
    s = meta.get("settings", {})
    tg = ", ".join(s.get("targets") or ()) or f"every branch the robot fits, generations 1-{s.get('max_generation')}"
    return (f"targets: {tg}; margin {s.get('margin_mm')} mm; sweep {s.get('sweep_mode')} over "
            f"{_patch_words(s.get('patch_a_mm'), s.get('patch_b_mm'))} at {s.get('sweep_speed_mm_s')} mm/s")


def _patch_words(a_mm, b_mm) -> str:
    """The wall patch of a batch's settings in words, full axes (0 semi-axes: the jet's spot)."""
    if not a_mm or not b_mm:
        return "a wall patch the size of the jet's spot"
    return f"a {2 * float(a_mm):g} x {2 * float(b_mm):g} mm wall patch (full axes)"


def _headline(st: dict, meta: dict) -> list[str]:
    def f(v, unit="", nd=2):
        return "n/a" if v is None else f"{v:.{nd}f}{unit}"

    return [
        f"{st['items']} items (phantom x target) over {st['phantoms']} phantoms; {st['reachable']} reachable "
        f"({100.0 * st['reachable'] / max(st['items'], 1):.0f} %)",
        f"certified min clearance of the reachable: median {f(st['clearance_median_mm'], ' mm')}, "
        f"least {f(st['clearance_min_mm'], ' mm')}",
        f"insertion plan time: median {f(st['plan_time_median_s'], ' s')}; sweeps planned: {st['sweeps']}, median coverage "
        f"{f(st['coverage_median'], '', 3)}",
        f"run on {meta.get('executor')} in {meta.get('wall_time_s', 0.0):.0f} s "
        f"({meta.get('phantoms_run')} phantoms planned, {meta.get('phantoms_resumed')} resumed)",
    ]


def _markdown(rep: _Report) -> str:
    meta, rows = rep.meta, rep.rows
    L = ["# espin batch report", ""]
    L += [f"- {h}" for h in _headline(rep.stats, meta)]
    L += [f"- {_settings_line(meta)}", f"- meshes from `{meta.get('folder')}`; robot sha256 `{str(meta.get('robot_sha256'))[:12]}`",
          "- sweep figures are on the wall patch the final needle faces (in-phantom sweep, tangent-plane deposit, "
          "ray-cast tracking); clearances are exact FCL minima over the whole motion", ""]
    L += ["## Distributions", "", f"![distributions]({rep.rel(rep.distributions)})", "", f"![outcomes]({rep.rel(rep.reasons)})", ""]
    L += ["## Rows by reason", "", "| reason | rows |", "|---|---|"]
    L += [f"| {k or 'reachable'} | {v} |" for k, v in reason_counts(rows).items()] + [""]
    fails = [r for r in rows if not r["reachable"]]
    if fails:
        L += ["## Why targets failed", "", "| phantom | target | reason | message |", "|---|---|---|---|"]
        for r in fails:
            L.append(f"| {r['phantom']} | {r['target'] or '(mesh)'} | {r['reason']} | {_md_cell(r.get('message') or '')} |")
        L.append("")
    L += ["## Phantoms", ""]
    for name, rs in rep.by_phantom.items():
        man = rep.phantoms.get(name) or {}
        L += [f"### {name}", "", f"![reachability map of {name}]({rep.rel(rep.maps[name])})", ""]
        for w in man.get("warnings") or []:
            L.append(f"> note: {_md_cell(w)}")
        if man.get("warnings"):
            L.append("")
        L.append("| " + " | ".join(h for _c, h in TABLE_COLUMNS) + " |")
        L.append("|" + "---|" * len(TABLE_COLUMNS))
        for r in rs:
            L.append("| " + " | ".join(_md_cell(_fmt(r.get(c), c)) for c, _h in TABLE_COLUMNS) + " |")
        L.append("")
    L += _lesion_section(rows)
    L += ["## Reasons", ""] + [f"- `{k}`: {v}" for k, v in REASON_TEXT.items()] + [""]
    return "\n".join(L)


def reason_counts(rows: list[dict]) -> dict[str, int]:
    """Rows per reason ('' for the reachable first, then the most frequent reasons)."""
    c = Counter("" if r["reachable"] else (r.get("reason") or "?") for r in rows)
    return dict(sorted(c.items(), key=lambda kv: (kv[0] != "", -kv[1], kv[0])))


def _lesion_section(rows: list[dict]) -> list[str]:
    """The lesion rows (target ``lesion``, from a sidecar's ``lesion``) as a markdown table; none without them."""
    les = [r for r in rows if r.get("target") == "lesion"]
    if not les:
        return []
    L = ["## Lesions", "", "| phantom | lesion (mm) | nearest bronchus | bronchus planned | needle to lesion (mm) | "
         "wall (mm) | reached within (mm) | reason |", "|---|---|---|---|---|---|---|---|"]
    for r in les:
        cells = [r["phantom"], _fmt(r.get("lesion_diameter_mm")), r.get("lesion_nearest_bronchus") or "",
                 r.get("branch") or "", _fmt(r.get("lesion_distance_mm")), _fmt(r.get("lesion_wall_mm")),
                 _fmt(r.get("lesion_reached_within_mm")), r.get("reason") or "reached"]
        L.append("| " + " | ".join(_md_cell(str(c)) for c in cells) + " |")
    return L + [""]


def _md_cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def _html(rep: _Report) -> str:
    meta, rows = rep.meta, rep.rows
    e = html.escape
    H = ["<!doctype html>", "<html lang='en'><head><meta charset='utf-8'><title>espin batch report</title>",
         "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
         "table{border-collapse:collapse;font-size:13px;margin:0.5em 0 1.5em}"
         "td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}td.t,th.t{text-align:left}"
         "tr.no td{background:#fdecea}img{max-width:100%}.note{color:#7d6608}</style></head><body>",
         "<h1>espin batch report</h1><ul>"]
    H += [f"<li>{e(h)}</li>" for h in _headline(rep.stats, meta)]
    H += [f"<li>{e(_settings_line(meta))}</li>",
          f"<li>meshes from <code>{e(str(meta.get('folder')))}</code>; robot sha256 <code>{e(str(meta.get('robot_sha256'))[:12])}</code></li>",
          "<li>sweep figures are on the wall patch the final needle faces (in-phantom sweep, tangent-plane deposit, "
          "ray-cast tracking); clearances are exact FCL minima over the whole motion</li></ul>"]
    H += ["<h2>Distributions</h2>", f"<img src='{e(rep.rel(rep.distributions))}' alt='distributions'>",
          f"<img src='{e(rep.rel(rep.reasons))}' alt='outcomes'>"]
    H += ["<h2>Rows by reason</h2><table><tr><th class='t'>reason</th><th>rows</th></tr>"]
    H += [f"<tr><td class='t'>{e(k or 'reachable')}</td><td>{v}</td></tr>" for k, v in reason_counts(rows).items()]
    H.append("</table>")
    fails = [r for r in rows if not r["reachable"]]
    if fails:
        H += ["<h2>Why targets failed</h2><table><tr><th class='t'>phantom</th><th class='t'>target</th>"
              "<th class='t'>reason</th><th class='t'>message</th></tr>"]
        for r in fails:
            H.append(f"<tr><td class='t'>{e(r['phantom'])}</td><td class='t'>{e(r['target'] or '(mesh)')}</td>"
                     f"<td class='t'>{e(r['reason'] or '')}</td><td class='t'>{e(r.get('message') or '')}</td></tr>")
        H.append("</table>")
    H.append("<h2>Phantoms</h2>")
    for name, rs in rep.by_phantom.items():
        man = rep.phantoms.get(name) or {}
        H += [f"<h3 id='{e(safe_name(name))}'>{e(name)}</h3>", f"<img src='{e(rep.rel(rep.maps[name]))}' alt='map of {e(name)}'>"]
        for w in man.get("warnings") or []:
            H.append(f"<p class='note'>note: {e(w)}</p>")
        H.append("<table><tr>" + "".join(f"<th class='t'>{e(h)}</th>" if c in ("target", "reason", "sweep_reason")
                                          else f"<th>{e(h)}</th>" for c, h in TABLE_COLUMNS) + "</tr>")
        for r in rs:
            cls = "" if r["reachable"] else " class='no'"
            H.append(f"<tr{cls}>" + "".join(
                f"<td class='t'>{e(_fmt(r.get(c), c))}</td>" if c in ("target", "reason", "sweep_reason")
                else f"<td>{e(_fmt(r.get(c), c))}</td>" for c, _h in TABLE_COLUMNS) + "</tr>")
        H.append("</table>")
    H += ["<h2>Reasons</h2><ul>"] + [f"<li><code>{e(k)}</code>: {e(v)}</li>" for k, v in REASON_TEXT.items()]
    H += ["</ul>", "</body></html>", ""]
    return "\n".join(H)
