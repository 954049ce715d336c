"""Pictures of a phantom: the lumen, its centreline tree with branch names, entry and targets.

"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.collections import PolyCollection
from matplotlib.lines import Line2D

from planner.figures.canvas import figure, save_png

GEN_COLOURS = ["#1b1b1b", "#c0392b", "#2874a6", "#229954", "#b9770e", "#7d3c98", "#5d6d7e", "#a04000"]


def render_phantom(phantom, out_path: str | Path, robot_diameter_mm: float = 5.0, title: str | None = None) -> Path:
    """Write a PNG with a coronal (x-z) and a sagittal (y-z) view of ``phantom``: the lumen as a
    translucent silhouette, the centreline coloured by generation, branch names (generation <= 3),
    the entry and its inward axis, and the suggested targets. Returns the path written."""
    tree = phantom.tree
    tri = phantom.mesh.triangles
    targets = tree.suggested_targets(robot_diameter_mm=robot_diameter_mm)
    fig = figure(figsize=(15, 8.5), dpi=110)
    axes = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1.1, 0.8, 1.6]})
    views = (("coronal: x (patient left) - z (superior)", 0, 2, False),
             ("sagittal: y (posterior) - z (superior)", 1, 2, False),
             ("coronal, bronchi (names to generation 3)", 0, 2, True))
    bronchi = np.vstack([b.points_mm for b in tree.branches if b.generation >= 1] or [tree.branches[0].points_mm])
    for ax, (label, i, j, zoom) in zip(axes, views):
        # Silhouette: every triangle projected, drawn faintly; overlaps darken where the lumen is deep.
        ax.add_collection(PolyCollection(tri[:, :, [i, j]], facecolors="#9ecae1", edgecolors="none", alpha=0.05))
        for b in tree.branches:
            c = GEN_COLOURS[min(b.generation, len(GEN_COLOURS) - 1)]
            ax.plot(b.points_mm[:, i], b.points_mm[:, j], "-", color=c, lw=1.6 if b.generation < 3 else 1.1)
            if b.generation <= 3 and zoom:
                # mid-branch for the long ones; the tip for segmental stubs, which crowd at their junction
                m = b.points_mm[-1] if b.generation >= 3 else b.points_mm[len(b.points_mm) // 2]
                ax.annotate(b.name, (m[i], m[j]), fontsize=7, color=c, xytext=(3, 2), textcoords="offset points")
        e = phantom.entry
        ax.plot([e.origin_mm[i]], [e.origin_mm[j]], "o", color="k", ms=6)
        ax.annotate("", xy=(e.origin_mm[i] + 20 * e.axis[i], e.origin_mm[j] + 20 * e.axis[j]),
                    xytext=(e.origin_mm[i], e.origin_mm[j]), arrowprops=dict(arrowstyle="->", color="k"))
        for t in targets:
            p = t["point_mm"]
            ax.plot([p[i]], [p[j]], "*", color="#e67e22", ms=7, mec="k", mew=0.4)
        lo, hi = phantom.mesh.bounds[0], phantom.mesh.bounds[1]
        pad = 5.0
        if zoom:
            lo, hi = bronchi.min(0) - 6.0, bronchi.max(0) + 6.0
            pad = 0.0
        ax.set_xlim(lo[i] - pad, hi[i] + pad)
        ax.set_ylim(lo[j] - pad, hi[j] + pad)
        ax.set_aspect("equal")
        ax.set_title(label, fontsize=9)
        ax.set_xlabel(["x_mm", "y_mm", "z_mm"][i])
        ax.set_ylabel(["x_mm", "y_mm", "z_mm"][j])
        ax.grid(alpha=0.2)
    handles = [Line2D([], [], color=GEN_COLOURS[g], lw=2, label=f"generation {g}") for g in range(4)]
    handles.append(Line2D([], [], ls="", marker="*", color="#e67e22", mec="k", label=f"target (>= {robot_diameter_mm:g} mm)"))
    handles.append(Line2D([], [], ls="", marker="o", color="k", label="entry + inward axis"))
    axes[1].legend(handles=handles, loc="upper right", fontsize=7)
    n_faces = len(phantom.mesh.faces)
    fig.suptitle(title or f"{Path(phantom.path).name}: {len(tree.branches)} branches, {n_faces} faces, "
                 f"{len(targets)} targets for a {robot_diameter_mm:g} mm robot", fontsize=10)
    fig.tight_layout()
    return save_png(fig, Path(out_path))
