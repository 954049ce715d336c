"""The figure of a plan to a lesion: the airway, the lesion, the route and the robot at the end
of the insertion, with the wall point the needle faces and where the jet lands, in two views."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.figures.canvas import figure, save_png
from planner.figures.insertion import _draw_airway, _view_basis


def _view(lp, E: np.ndarray):
    """(u, v) view axes, each (3,): the entry axis down the page and the direction to the lesion across."""
    x, y, z = _view_basis(E, np.asarray(lp.lesion.centre_mm, float))
    return (("side view: entry axis and lesion", x, z, y), ("front view", y, z, x))


def lesion_figure(phantom, kin, lp, path: Path) -> Path:
    """The airway's silhouette and section, the lesion (its boundary points), the centreline route
    to the chosen bronchus, the robot's body at the final pose, the needle tip, the facing wall
    point and the jet's landing patch; two projections, mm from the entry. ``lp``: a LesionPlan."""
    seg = lp.done.insertion.segment
    B = seg.knots["base2phantom"]
    o = np.asarray(phantom.entry.origin_mm, float)
    E = np.eye(4)  # only the entry point and axis matter to the view
    E[:3, 3], E[:3, 2] = o, np.asarray(phantom.entry.axis, float) / np.linalg.norm(phantom.entry.axis)
    pts = kin.body_points(*seg.bends()[-1])
    body = (B[-1] @ np.c_[pts, np.ones(len(pts))].T).T[:, :3] - o
    les = np.asarray(lp.lesion.boundary_mm, float) - o
    route = np.asarray(lp.chosen.target.route_points_mm, float) - o
    tip = lp.needle_tip_mm - o
    wall = np.asarray(lp.chosen.wall_mm, float) - o
    fig = figure((11, 9.5), dpi=110)
    for i, (title, u, v, n) in enumerate(_view(lp, E)):
        ax = fig.add_subplot(1, 2, i + 1)
        allp = np.vstack([les, route, body])
        extent = (float((allp @ u).min()) - 15, float((allp @ u).max()) + 15, -8.0, float((allp @ v).max()) + 15)
        _draw_airway(ax, phantom.wall_mesh, o, u, v, n, extent)
        ax.plot(route @ u, route @ v, "--", color="0.45", lw=0.9, label=f"route to {lp.chosen.target.branch}")
        ax.plot(body @ u, body @ v, "-", color="#1f77b4", lw=3.0, solid_capstyle="round", label="robot at the final pose")
        base = B[-1][:3, 3] - o
        ax.plot([0.0, base @ u], [0.0, base @ v], "-", color="#b08d57", lw=3.2, alpha=0.5, label="rigid tube")
        ax.scatter(les @ u, les @ v, s=4, color="crimson", alpha=0.6,
                   label=f"lesion ({lp.lesion.diameter_mm:.1f} mm across)")
        ax.plot([tip @ u, wall @ u], [tip @ v, wall @ v], ":", color="darkorange", lw=1.4,
                label=f"needle {lp.needle_distance_mm:.1f} mm from the lesion; wall {lp.chosen.wall_thickness_mm:.1f} mm to it")
        ax.plot(wall @ u, wall @ v, "o", color="darkorange", ms=6, label="wall point facing the lesion")
        patch = lp.done.patch
        if patch is not None:
            c = np.asarray(patch.centre_mm, float) - o
            ax.plot(c @ u, c @ v, "x", color="green", ms=9, mew=2, label="where the jet lands")
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_ylim(extent[3], -8.0)
        ax.set_xlabel("mm across")
        ax.set_ylabel("mm below the entry, along the tube")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.2)
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=2, framealpha=0.9)
    fig.subplots_adjust(bottom=0.2, top=0.9, wspace=0.25)
    fig.suptitle(f"Lesion in {Path(str(phantom.path)).name}: via {lp.chosen.target.branch}, needle "
                 f"{lp.needle_distance_mm:.1f} mm from the lesion", fontsize=10)
    return save_png(fig, Path(path))
