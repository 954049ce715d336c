"""The batch report: ``report.html`` and its Markdown twin ``report.md``, with PNG figures beside
them in ``figures/``.

- A reachability map per phantom: the airway centreline (coronal x-z view, LPS mm) from the tree
  outline the batch stored, every targeted branch coloured by the certified minimum clearance of
  its plan, unreachable targets drawn red and dashed with their reason, a mesh that could not be
  used shown as a panel saying why.
- Distributions across the batch: minimum clearance, plan time, sweep coverage; and the reasons
  for failure, counted.
- Tables: per phantom, every target with its figures; the failures with their messages.

Reporting code (matplotlib, Agg backend): nothing in the core imports it. Degrees and mm in
labels, with the unit named.
"""

from __future__ import annotations

import html
import io
import math
from collections import Counter
from pathlib import Path

import numpy as np

from planner.core.atomic import atomic_write_bytes, atomic_write_text

REASON_TEXT = {
    "bend_limit": "needs more bend than the sections allow",
    "out_of_reach": "too far for the robot's length",
    "rigid_tube": "the rigid tube hits the wall first",
    "lumen_narrow": "the lumen is narrower than the robot",
    "no_clear_pose": "no final pose clears the wall",
    "solver_failed": "the optimiser did not converge",
    "certification": "failed exact collision certification",
    "mesh": "the mesh cannot be used",
    "no_target": "no such target in this phantom",
    "no_targets": "no branch wide enough for the robot",
    "worker_failed": "the worker process failed",
    "error": "unexpected error (see message)",
}
"""One phrase per reason, for legends and tables."""

TABLE_COLUMNS = (("target", "target"), ("generation", "gen"), ("reachable", "reachable"), ("reason", "reason"),
                 ("min_clearance_mm", "min clearance (mm)"), ("depth_mm", "depth (mm)"),
                 ("plan_time_s", "plan time (s)"), ("iterations", "iterations"), ("coverage", "coverage"),
                 ("uniformity_cv", "uniformity CV"), ("overspray", "overspray"),
                 ("tracking_rms_mm", "tracking RMS (mm)"), ("sweep_reason", "sweep"))


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    plt = _plt()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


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


def _safe(name: str) -> str:
    from planner.batch.run import safe_name

    return safe_name(name)


# --------------------------------------------------------------------------- figures


def reachability_map(name: str, manifest: dict, rows: list[dict], points: dict, path: Path,
                     clearance_range_mm: tuple[float, float]) -> Path:
    """PNG of one phantom's tree (coronal x-z, mm): targeted branches coloured by min clearance
    (mm), unreachable ones red dashed; each goal (``points`` {(phantom, target): [x, y, z]}) is
    numbered, and the list beside the map gives each number's target, clearance or reason.
    Returns the path."""
    plt = _plt()
    from matplotlib import cm, colors

    outline = (manifest or {}).get("outline")
    if not outline:
        fig, ax = plt.subplots(figsize=(9.0, 3.0))
        why = rows[0].get("message") if rows else "not planned"
        ax.text(0.5, 0.5, f"{name}: not usable ({rows[0].get('reason') if rows else ''})\n\n" + _wrap(why or "", 90),
                ha="center", va="center", fontsize=9, color="#922b21", transform=ax.transAxes)
        ax.set_axis_off()
        return _save(fig, path)
    fig, (ax, side) = plt.subplots(1, 2, figsize=(10.5, 6.4), gridspec_kw={"width_ratios": [2.2, 1]})
    lo, hi = clearance_range_mm
    norm = colors.Normalize(vmin=lo, vmax=max(hi, lo + 1e-3))
    cmap = cm.viridis
    by_branch = {}
    for r in rows:
        if r.get("branch"):
            by_branch.setdefault(r["branch"], r)
    for b in outline["branches"]:
        p = np.asarray(b["points_mm"], float)
        ax.plot(p[:, 0], p[:, 2], "-", color="#bbbbbb", lw=0.8 if b["generation"] > 3 else 1.3, zorder=1)
    for b in outline["branches"]:
        r = by_branch.get(b["name"])
        if r is None:
            continue
        p = np.asarray(b["points_mm"], float)
        if r["reachable"]:
            ax.plot(p[:, 0], p[:, 2], "-", color=cmap(norm(r["min_clearance_mm"])), lw=3.0, zorder=3,
                    solid_capstyle="round")
        else:
            ax.plot(p[:, 0], p[:, 2], "--", color="#c0392b", lw=2.0, zorder=2)
    lines = []
    for i, r in enumerate(rows, 1):
        pt = points.get((name, r["target"]))
        ok = r["reachable"]
        if pt is not None:
            ax.plot([pt[0]], [pt[2]], "o", ms=9, mfc="white", mec="k" if ok else "#c0392b", mew=1.2, zorder=4)
            ax.annotate(str(i), (pt[0], pt[2]), fontsize=6, ha="center", va="center", zorder=5,
                        color="k" if ok else "#922b21")
        if ok:
            extra = "" if not r.get("sweep_reason") else f", sweep: {r['sweep_reason']}"
            lines.append((f"{i:>2}  {r['target']}: {r['min_clearance_mm']:.2f} mm{extra}", "k"))
        else:
            lines.append((f"{i:>2}  {r['target']}: {r['reason']}", "#922b21"))
    e = outline.get("entry_origin_mm")
    if e:
        ax.plot([e[0]], [e[2]], "s", color="k", ms=6, zorder=4)
    # Frame the bronchi (generation >= 1) and the lower trachea: the targets are there.
    deep = [np.asarray(b["points_mm"], float) for b in outline["branches"] if b["generation"] >= 1]
    if deep:
        P = np.vstack(deep)
        lo_xy, hi_xy = P[:, [0, 2]].min(axis=0) - 8.0, P[:, [0, 2]].max(axis=0) + 8.0
        hi_xy[1] += 15.0
        ax.set_xlim(lo_xy[0], hi_xy[0])
        ax.set_ylim(lo_xy[1], hi_xy[1])
    sm = cm.ScalarMappable(norm=norm, cmap=cmap)
    fig.colorbar(sm, ax=ax, shrink=0.6, pad=0.02, label="certified min clearance (mm)")
    n_ok = sum(1 for r in rows if r["reachable"])
    ax.set_title(f"{name}: {n_ok} of {len(rows)} targets reachable (coronal view)", fontsize=10)
    ax.set_xlabel("x_mm (patient left)")
    ax.set_ylabel("z_mm (superior)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.2)
    handles = [plt.Line2D([], [], color=cmap(0.6), lw=3, label="reachable (colour = clearance)"),
               plt.Line2D([], [], color="#c0392b", lw=2, ls="--", label="unreachable (reason in the list)"),
               plt.Line2D([], [], color="#bbbbbb", lw=1.3, label="not a target")]
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.9)
    side.set_axis_off()
    side.set_title("targets: clearance or reason", fontsize=9, loc="left")
    step = min(0.06, 0.95 / max(len(lines), 1))
    for k, (text, colour) in enumerate(lines):
        side.text(0.0, 0.97 - k * step, text, fontsize=7.5 if step >= 0.04 else 6, family="monospace",
                  color=colour, transform=side.transAxes, va="top")
    fig.tight_layout()
    return _save(fig, path)


def _wrap(text: str, width: int) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(text, width))


def distributions_figure(rows: list[dict], path: Path) -> Path:
    """PNG with four histograms over the batch: certified min clearance (mm, reachable items),
    plan time (s, every planned item), sweep coverage and overspray (items with a sweep)."""
    plt = _plt()
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6))
    series = (
        ("min_clearance_mm", "certified min clearance (mm)", [r for r in rows if r["reachable"]], "#2874a6"),
        ("plan_time_s", "insertion plan time (s)", rows, "#7d3c98"),
        ("coverage", "sweep coverage (fraction of the patch)", rows, "#229954"),
        ("overspray", "sweep overspray (fraction off the patch)", rows, "#b9770e"),
    )
    for ax, (col, label, rs, colour) in zip(axes, series):
        v = np.array([r[col] for r in rs if r.get(col) is not None], float)
        if len(v):
            ax.hist(v, bins=min(20, max(5, len(v) // 2)), color=colour, edgecolor="white")
            ax.axvline(float(np.median(v)), color="k", lw=1, ls=":")
            ax.set_title(f"{label}\nn = {len(v)}, median {np.median(v):.3g}", fontsize=9)
        else:
            ax.text(0.5, 0.5, "no values", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(label, fontsize=9)
        ax.set_xlabel(label)
        ax.set_ylabel("items")
        ax.grid(alpha=0.2)
    fig.tight_layout()
    return _save(fig, path)


def reasons_figure(rows: list[dict], path: Path) -> Path:
    """PNG bar chart: items per outcome (reachable, then each failure reason)."""
    plt = _plt()
    c = Counter("reachable" if r["reachable"] else (r.get("reason") or "?") for r in rows)
    labels = ["reachable"] + sorted(k for k in c if k != "reachable")
    vals = [c.get(k, 0) for k in labels]
    fig, ax = plt.subplots(figsize=(7, 0.45 * len(labels) + 1.2))
    ax.barh(labels[::-1], vals[::-1], color=["#c0392b"] * (len(labels) - 1) + ["#229954"])
    for y, v in enumerate(vals[::-1]):
        ax.text(v, y, f" {v}", va="center", fontsize=8)
    ax.set_xlabel("items (phantom x target)")
    ax.set_title("outcome of every item", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


# --------------------------------------------------------------------------- documents


def _stats(rows: list[dict]) -> dict:
    def vals(col, rs):
        return np.array([r[col] for r in rs if r.get(col) is not None], float)

    reach = [r for r in rows if r["reachable"]]
    clr, pt, cov = vals("min_clearance_mm", reach), vals("plan_time_s", rows), vals("coverage", rows)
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
    clr = [r["min_clearance_mm"] for r in rows if r["reachable"] and r.get("min_clearance_mm") is not None]
    crange = (min(clr), max(clr)) if clr else (0.0, 1.0)
    figures = {}
    for name, rs in by_ph.items():
        figures[name] = reachability_map(name, phantoms.get(name) or {}, rs, points,
                                         fig_dir / f"map_{_safe(name)}.png", crange)
    dist = distributions_figure(rows, fig_dir / "distributions.png")
    reasons = reasons_figure(rows, fig_dir / "reasons.png")
    st = _stats(rows)
    html_path = atomic_write_text(out_dir / "report.html", _html(rows, by_ph, phantoms, meta, st, figures, dist, reasons, out_dir))
    md_path = atomic_write_text(out_dir / "report.md", _markdown(rows, by_ph, phantoms, meta, st, figures, dist, reasons, out_dir))
    return {"html": html_path, "md": md_path, "figures": [*figures.values(), dist, reasons]}


def _settings_line(meta: dict) -> str:
    s = meta.get("settings", {})
    tg = ", ".join(s.get("targets") or ()) or f"every branch the robot fits, generations 1-{s.get('max_generation')}"
    return (f"targets: {tg}; margin {s.get('margin_mm')} mm; sweep {s.get('sweep_mode')} over a "
            f"{s.get('patch_a_mm')} x {s.get('patch_b_mm')} mm wall patch (semi-axes) at {s.get('sweep_speed_mm_s')} mm/s")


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


def _rel(p: Path, out_dir: Path) -> str:
    return str(Path(p).relative_to(out_dir)).replace("\\", "/")


def _markdown(rows, by_ph, phantoms, meta, st, figures, dist, reasons, out_dir: Path) -> str:
    L = ["# espin batch report", ""]
    L += [f"- {h}" for h in _headline(st, meta)]
    L += [f"- {_settings_line(meta)}", f"- meshes from `{meta.get('folder')}`; robot sha256 `{str(meta.get('robot_sha256'))[:12]}`",
          "- sweep figures are on the wall patch the final needle faces (in-phantom sweep, tangent-plane deposit, "
          "ray-cast tracking); clearances are exact FCL minima over the whole motion", ""]
    L += ["## Distributions", "", f"![distributions]({_rel(dist, out_dir)})", "", f"![outcomes]({_rel(reasons, out_dir)})", ""]
    fails = [r for r in rows if not r["reachable"]]
    if fails:
        L += ["## Why targets failed", "", "| phantom | target | reason | message |", "|---|---|---|---|"]
        for r in fails:
            L.append(f"| {r['phantom']} | {r['target'] or '(mesh)'} | {r['reason']} | {_md_cell(r.get('message') or '')} |")
        L.append("")
    L += ["## Phantoms", ""]
    for name, rs in by_ph.items():
        man = phantoms.get(name) or {}
        L += [f"### {name}", "", f"![reachability map of {name}]({_rel(figures[name], out_dir)})", ""]
        for w in man.get("warnings") or []:
            L.append(f"> note: {_md_cell(w)}")
        if man.get("warnings"):
            L.append("")
        L.append("| " + " | ".join(h for _c, h in TABLE_COLUMNS) + " |")
        L.append("|" + "---|" * len(TABLE_COLUMNS))
        for r in rs:
            L.append("| " + " | ".join(_md_cell(_fmt(r.get(c), c)) for c, _h in TABLE_COLUMNS) + " |")
        L.append("")
    L += ["## Reasons", ""] + [f"- `{k}`: {v}" for k, v in REASON_TEXT.items()] + [""]
    return "\n".join(L)


def _md_cell(s: str) -> str:
    return str(s).replace("|", "\\|").replace("\n", " ")


def _html(rows, by_ph, phantoms, meta, st, figures, dist, reasons, out_dir: Path) -> str:
    e = html.escape
    H = ["<!doctype html>", "<html lang='en'><head><meta charset='utf-8'><title>espin batch report</title>",
         "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em;color:#222}"
         "table{border-collapse:collapse;font-size:13px;margin:0.5em 0 1.5em}"
         "td,th{border:1px solid #ccc;padding:3px 6px;text-align:right}td.t,th.t{text-align:left}"
         "tr.no td{background:#fdecea}img{max-width:100%}.note{color:#7d6608}</style></head><body>",
         "<h1>espin batch report</h1><ul>"]
    H += [f"<li>{e(h)}</li>" for h in _headline(st, meta)]
    H += [f"<li>{e(_settings_line(meta))}</li>",
          f"<li>meshes from <code>{e(str(meta.get('folder')))}</code>; robot sha256 <code>{e(str(meta.get('robot_sha256'))[:12])}</code></li>",
          "<li>sweep figures are on the wall patch the final needle faces (in-phantom sweep, tangent-plane deposit, "
          "ray-cast tracking); clearances are exact FCL minima over the whole motion</li></ul>"]
    H += ["<h2>Distributions</h2>", f"<img src='{e(_rel(dist, out_dir))}' alt='distributions'>",
          f"<img src='{e(_rel(reasons, out_dir))}' alt='outcomes'>"]
    fails = [r for r in rows if not r["reachable"]]
    if fails:
        H += ["<h2>Why targets failed</h2><table><tr><th class='t'>phantom</th><th class='t'>target</th>"
              "<th class='t'>reason</th><th class='t'>message</th></tr>"]
        for r in fails:
            H.append(f"<tr><td class='t'>{e(r['phantom'])}</td><td class='t'>{e(r['target'] or '(mesh)')}</td>"
                     f"<td class='t'>{e(r['reason'] or '')}</td><td class='t'>{e(r.get('message') or '')}</td></tr>")
        H.append("</table>")
    H.append("<h2>Phantoms</h2>")
    for name, rs in by_ph.items():
        man = phantoms.get(name) or {}
        H += [f"<h3 id='{e(_safe(name))}'>{e(name)}</h3>", f"<img src='{e(_rel(figures[name], out_dir))}' alt='map of {e(name)}'>"]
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
