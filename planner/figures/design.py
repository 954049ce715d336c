"""Figures of ``espin design``: reach against each varied field, a heatmap over two fields, and the
Pareto front of reach against a field that makes the robot harder to build."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.figures.canvas import figure, save_png

GEN_COLOURS = {"reach": "k", "reach_gen1": "#c0392b", "reach_gen2": "#2874a6", "reach_gen3": "#229954",
               "reach_gen4": "#b9770e"}


def _label(metric: str) -> str:
    return "all targets" if metric == "reach" else f"generation {metric.removeprefix('reach_gen')}"


def reach_by_field_figure(summaries: list[dict], fields: list[str], metrics: list[str], path: Path) -> Path:
    """One panel per varied field: reach (%) against its values, a line per generation, each point
    the mean over the designs with that value (the band: their min to max)."""
    ok = [s for s in summaries if s.get("reach") is not None]
    fig = figure(figsize=(4.6 * len(fields), 3.8))
    axes = np.atleast_1d(fig.subplots(1, len(fields)))
    for ax, field in zip(axes, fields):
        values = sorted({s[field] for s in ok})
        for metric in ["reach", *metrics]:
            ys = [[100 * s[metric] for s in ok if s[field] == v and s.get(metric) is not None] for v in values]
            mean = [np.mean(y) if y else np.nan for y in ys]
            ax.plot(values, mean, "o-", color=GEN_COLOURS.get(metric, "0.5"), label=_label(metric))
            ax.fill_between(values, [min(y) if y else np.nan for y in ys], [max(y) if y else np.nan for y in ys],
                            color=GEN_COLOURS.get(metric, "0.5"), alpha=0.12)
        ax.set_xlabel(field)
        ax.set_ylabel("targets reached (%)")
        ax.set_ylim(-3, 103)
        ax.grid(alpha=0.3)
        ax.set_title(f"reach against {field}", fontsize=10)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def heatmap_figure(summaries: list[dict], fx: str, fy: str, metric: str, path: Path) -> Path:
    """Mean ``metric`` (%) over the designs in each (fx, fy) cell, with the value written in it."""
    ok = [s for s in summaries if s.get(metric) is not None]
    xs, ys = sorted({s[fx] for s in ok}), sorted({s[fy] for s in ok})
    grid = np.full((len(ys), len(xs)), np.nan)
    for j, y in enumerate(ys):
        for i, x in enumerate(xs):
            v = [s[metric] for s in ok if s[fx] == x and s[fy] == y]
            if v:
                grid[j, i] = 100 * np.mean(v)
    fig = figure(figsize=(1.3 * len(xs) + 3, 1.0 * len(ys) + 2))
    ax = fig.subplots()
    im = ax.imshow(grid, origin="lower", cmap="viridis", vmin=0, vmax=100, aspect="auto")
    for j in range(len(ys)):
        for i in range(len(xs)):
            if np.isfinite(grid[j, i]):
                ax.text(i, j, f"{grid[j, i]:.0f}", ha="center", va="center", color="w" if grid[j, i] < 60 else "k")
    ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
    ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
    ax.set_xlabel(fx)
    ax.set_ylabel(fy)
    fig.colorbar(im, ax=ax, label=f"{_label(metric)} reached (%)")
    ax.set_title(f"{_label(metric)}: reach over {fx} and {fy}", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path)


def front_figure(summaries: list[dict], front: list[dict], field: str, path: Path) -> Path:
    """Every design's reach (%) against ``field``, the Pareto front drawn through its designs and
    labelled with their ids."""
    ok = [s for s in summaries if s.get("reach") is not None]
    fig = figure(figsize=(6.4, 4.4))
    ax = fig.subplots()
    ax.plot([s[field] for s in ok], [100 * s["reach"] for s in ok], "o", color="0.7", label="designs")
    ax.plot([s[field] for s in front], [100 * s["reach"] for s in front], "o-", color="#c0392b", lw=2,
            label="Pareto front")
    for s in front:
        ax.annotate(s["design"], (s[field], 100 * s["reach"]), fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.set_xlabel(field)
    ax.set_ylabel("targets reached (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"reach against {field}: the designs nothing beats", fontsize=10)
    fig.tight_layout()
    return save_png(fig, path)
