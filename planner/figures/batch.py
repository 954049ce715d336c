"""Figures of a batch (PNG, under the batch's figures/ folder).

- :func:`reachability_map`: one phantom's airway centreline (coronal x-z view, LPS mm) from the
  tree outline the batch stored, every targeted branch coloured by the certified minimum
  clearance of its plan, unreachable targets red and dashed, each goal numbered with its
  clearance or reason listed beside; a mesh that could not be used is a panel saying why.
- :func:`distributions_figure`: clearance, plan time, sweep coverage and overspray over the batch.
- :func:`reasons_figure`: items per outcome.
"""

from __future__ import annotations

import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
from matplotlib import cm, colors
from matplotlib.lines import Line2D

from planner.figures.canvas import figure, save_png


def reachability_map(name: str, manifest: dict, rows: list[dict], points: dict, path: Path,
                     clearance_range_mm: tuple[float, float]) -> Path:
    """PNG of one phantom's tree (coronal x-z, mm): targeted branches coloured by min clearance
    (mm), unreachable ones red dashed; each goal (``points`` {(phantom, target): [x, y, z]}) is
    numbered, and the list beside the map gives each number's target, clearance or reason.
    Returns the path."""
    outline = (manifest or {}).get("outline")
    if not outline:
        return _unusable_panel(name, rows, path)
    fig = figure(figsize=(10.5, 6.4))
    ax, side = fig.subplots(1, 2, gridspec_kw={"width_ratios": [2.2, 1]})
    lo, hi = clearance_range_mm
    norm = colors.Normalize(vmin=lo, vmax=max(hi, lo + 1e-3))
    _draw_branches(ax, outline, rows, norm)
    lines = _draw_goals(ax, name, rows, points)
    e = outline.get("entry_origin_mm")
    if e:
        ax.plot([e[0]], [e[2]], "s", color="k", ms=6, zorder=4)
    _frame_bronchi(ax, outline)
    fig.colorbar(cm.ScalarMappable(norm=norm, cmap=CLEARANCE_CMAP), ax=ax, shrink=0.6, pad=0.02,
                 label="certified insertion clearance (mm)")
    n_ok = sum(1 for r in rows if r["reachable"])
    ax.set_title(f"{name}: {n_ok} of {len(rows)} targets reachable (coronal view)", fontsize=10)
    ax.set_xlabel("x_mm (patient left)")
    ax.set_ylabel("z_mm (superior)")
    ax.set_aspect("equal")
    ax.grid(alpha=0.2)
    handles = [Line2D([], [], color=CLEARANCE_CMAP(0.6), lw=3, label="reachable (colour = clearance)"),
               Line2D([], [], color="#c0392b", lw=2, ls="--", label="unreachable (reason in the list)"),
               Line2D([], [], color="#bbbbbb", lw=1.3, label="not a target")]
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.9)
    _side_list(side, lines)
    fig.tight_layout()
    return save_png(fig, path)


CLEARANCE_CMAP = cm.viridis
"""Colour of a reachable branch by its certified clearance."""


def _unusable_panel(name: str, rows: list[dict], path: Path) -> Path:
    """A mesh that could not be used: a panel saying why."""
    fig = figure(figsize=(9.0, 3.0))
    ax = fig.subplots()
    why = rows[0].get("message") if rows else "not planned"
    ax.text(0.5, 0.5, f"{name}: not usable ({rows[0].get('reason') if rows else ''})\n\n" + _wrap(why or "", 90),
            ha="center", va="center", fontsize=9, color="#922b21", transform=ax.transAxes)
    ax.set_axis_off()
    return save_png(fig, path)


def _draw_branches(ax, outline: dict, rows: list[dict], norm) -> None:
    """Every branch grey; targeted ones by clearance (reachable) or red dashed (not)."""
    by_branch = {}
    for r in rows:
        if r.get("branch"):
            by_branch.setdefault(r["branch"], r)
    for b in outline["branches"]:
        p = np.asarray(b["points_mm"], float)
        ax.plot(p[:, 0], p[:, 2], "-", color="#bbbbbb", lw=0.8 if b["generation"] > 3 else 1.3, zorder=1)
        r = by_branch.get(b["name"])
        if r is None:
            continue
        if r["reachable"]:
            ax.plot(p[:, 0], p[:, 2], "-", color=CLEARANCE_CMAP(norm(r["insertion_clearance_mm"])), lw=3.0, zorder=3,
                    solid_capstyle="round")
        else:
            ax.plot(p[:, 0], p[:, 2], "--", color="#c0392b", lw=2.0, zorder=2)


def _draw_goals(ax, name: str, rows: list[dict], points: dict) -> list[tuple[str, str]]:
    """Number each goal on the map; returns the side list's (text, colour) lines."""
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
            lines.append((f"{i:>2}  {r['target']}: {r['insertion_clearance_mm']:.2f} mm{extra}", "k"))
        else:
            lines.append((f"{i:>2}  {r['target']}: {r['reason']}", "#922b21"))
    return lines


def _frame_bronchi(ax, outline: dict) -> None:
    """Frame the bronchi (generation >= 1) and the lower trachea: the targets are there."""
    deep = [np.asarray(b["points_mm"], float) for b in outline["branches"] if b["generation"] >= 1]
    if deep:
        P = np.vstack(deep)
        lo_xy, hi_xy = P[:, [0, 2]].min(axis=0) - 8.0, P[:, [0, 2]].max(axis=0) + 8.0
        hi_xy[1] += 15.0
        ax.set_xlim(lo_xy[0], hi_xy[0])
        ax.set_ylim(lo_xy[1], hi_xy[1])


def _side_list(side, lines: list[tuple[str, str]]) -> None:
    side.set_axis_off()
    side.set_title("targets: clearance or reason", fontsize=9, loc="left")
    step = min(0.06, 0.95 / max(len(lines), 1))
    for k, (text, colour) in enumerate(lines):
        side.text(0.0, 0.97 - k * step, text, fontsize=7.5 if step >= 0.04 else 6, family="monospace",
                  color=colour, transform=side.transAxes, va="top")


def _wrap(text: str, width: int) -> str:
    return "\n".join(textwrap.wrap(text, width))


def distributions_figure(rows: list[dict], path: Path) -> Path:
    """PNG with four histograms over the batch: certified min clearance (mm, reachable items),
    plan time (s, every planned item), sweep coverage and overspray (items with a sweep)."""
    fig = figure(figsize=(15, 3.6))
    axes = fig.subplots(1, 4)
    series = (
        ("insertion_clearance_mm", "certified insertion clearance (mm)", [r for r in rows if r["reachable"]], "#2874a6"),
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
    return save_png(fig, path)


def reasons_figure(rows: list[dict], path: Path) -> Path:
    """PNG bar chart: items per outcome (reachable, then each failure reason)."""
    c = Counter("reachable" if r["reachable"] else (r.get("reason") or "?") for r in rows)
    labels = ["reachable"] + sorted(k for k in c if k != "reachable")
    vals = [c.get(k, 0) for k in labels]
    fig = figure(figsize=(7, 0.45 * len(labels) + 1.2))
    ax = fig.subplots()
    ax.barh(labels[::-1], vals[::-1], color=["#c0392b"] * (len(labels) - 1) + ["#229954"])
    for y, v in enumerate(vals[::-1]):
        ax.text(v, y, f" {v}", va="center", fontsize=8)
    ax.set_xlabel("items (phantom x target)")
    ax.set_title("outcome of every item", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path)
