"""Distribution figures of airway morphometry, one or more cohorts side by side.

``morphometry_branches.png``: per main and lobar bronchus (and the segmental ones pooled), the
angle from the entry axis and from the parent, deg, the length and the diameter, mm: every tree a
dot, the median a bar, one colour per cohort. ``morphometry_trees.png``: the trachea's shape and
the straight tube's reach, one panel per feature.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.figures.canvas import figure, save_png
from planner.world.realism import GROUPS, TREE_FEATURES, values

COLOURS = {"real": "#1b1b1b", "before": "#c0392b", "generated": "#2874a6", "calibrated": "#2874a6"}
OTHER_COLOURS = ("#229954", "#b9770e", "#7d3c98")
LABELS = {"angle_from_entry_deg": "angle from the entry axis, deg", "angle_from_parent_deg": "angle from parent, deg",
          "length_mm": "length, mm", "diameter_mm": "diameter, mm"}


def _colour(name: str, i: int) -> str:
    return COLOURS.get(name, OTHER_COLOURS[i % len(OTHER_COLOURS)])


def _strips(ax, cohorts: dict, groups: list, pick, column: str) -> None:
    """Dots and median bars of ``column`` per group, the cohorts side by side."""
    n = len(cohorts)
    width = 0.8 / max(n, 1)
    rs = np.random.default_rng(0)  # a fixed jitter: the same tables give the same picture
    for i, (name, tables) in enumerate(cohorts.items()):
        c = _colour(name, i)
        for j, g in enumerate(groups):
            v = values(pick(tables, g), g, column)
            if not len(v):
                continue
            x = j - 0.4 + width * (i + 0.5)
            ax.scatter(x + (rs.random(len(v)) - 0.5) * width * 0.6, v, s=9, color=c, alpha=0.7, lw=0)
            ax.plot([x - width * 0.4, x + width * 0.4], [np.median(v)] * 2, color=c, lw=2.2,
                    label=name if j == 0 or not ax.get_legend_handles_labels()[1].count(name) else None)
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(groups, fontsize=8, rotation=30)
    ax.grid(axis="y", alpha=0.3)


def draw_morphometry(cohorts: dict, out_dir: str | Path) -> list[Path]:
    """Write the two figures for ``cohorts`` {name: (branch rows, tree rows)} into ``out_dir``;
    returns their paths."""
    out = Path(out_dir)
    fig = figure((12, 8), layout="constrained")
    axes = fig.subplots(2, 2)
    for ax, column in zip(axes.ravel(), LABELS):
        _strips(ax, cohorts, list(GROUPS), lambda t, g: t[0], column)
        ax.set_ylabel(LABELS[column])
    axes[0, 0].legend(fontsize=8, loc="upper left")
    fig.suptitle("Main, lobar and segmental bronchi (a dot per tree, the median a bar)")
    p1 = save_png(fig, out / "morphometry_branches.png")
    fig = figure((14, 3.4), layout="constrained")
    axes = fig.subplots(1, len(TREE_FEATURES))
    for ax, column in zip(axes, TREE_FEATURES):
        _strips(ax, cohorts, ["tree"], lambda t, g: t[1], column)
        ax.set_xticks([])
        ax.set_title(column.replace("_mm", ", mm").replace("_deg", ", deg").replace("_", " "), fontsize=8)
    axes[0].legend(fontsize=7, loc="lower left")
    fig.suptitle("Trachea and straight-tube reach (a dot per tree)")
    p2 = save_png(fig, out / "morphometry_trees.png")
    return [p1, p2]
