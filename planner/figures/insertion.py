"""Figures of an insertion: the robot at several depths inside the phantom (the paper's Fig. 6),
and bends against depth."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.cm as cm
import numpy as np

from planner.figures.canvas import figure, save_png
from planner.model.kinematics import base2phantom_batch


def _view_basis(entry2phantom: np.ndarray, tip_end: np.ndarray):
    """Two orthonormal in-plane axes for a projection that shows the bend best: the entry axis and
    the direction from it to the final tip."""
    z = entry2phantom[:3, 2]
    o = entry2phantom[:3, 3]
    off = (tip_end - o) - z * ((tip_end - o) @ z)
    x = off / np.linalg.norm(off) if np.linalg.norm(off) > 1e-6 else entry2phantom[:3, 0]
    y = np.cross(z, x)
    return x, y, z


def insertion_figure(phantom, kin, segment, target, path: Path, n_snapshots: int = 6, certificate: dict | None = None) -> Path:
    """Robot body at ``n_snapshots`` depths over the phantom wall, in two projections (mm).

    ``segment`` is the plan's insertion Segment; ``target`` a ResolvedTarget.
    """
    B = segment.knots["base2phantom"]
    t1, t2 = segment.knots["theta1_rad"], segment.knots["theta2_rad"]
    depth = segment.knots["depth_mm"]
    E = B[0] @ np.linalg.inv(base2phantom_batch(np.eye(4), depth[0], segment.knots["roll_rad"][0])[0])
    tip_end = segment.knots["tip_mm"][-1]
    x, y, z = _view_basis(E, tip_end)
    o = E[:3, 3]
    # Show where the robot bends: from a little above the deepest tube end to past the target.
    route = target.route_points_mm
    z_top = max(0.0, float((B[-1][:3, 3] - o) @ z) - 25.0)
    z_bot = float((target.point_mm - o) @ z) + 30.0
    V = np.asarray(phantom.wall.vertices)
    rel = V - o
    along = rel @ z
    near = (along >= z_top) & (along <= z_bot) & (np.linalg.norm(rel - np.outer(along, z), axis=1) < 60.0)
    rng = np.random.default_rng(0)
    idx = np.nonzero(near)[0]
    if len(idx) > 25000:
        idx = rng.choice(idx, 25000, replace=False)
    W = rel[idx]
    fig = figure((11, 7.5), dpi=110)
    views = [("side view (bend plane)", x, z), ("front view", y, z)]

    ks = np.unique(np.linspace(len(depth) * 0.35, len(depth) - 1, n_snapshots).astype(int))
    colours = cm.viridis(np.linspace(0.1, 0.9, len(ks)))
    for i, (title, u, v) in enumerate(views):
        ax = fig.add_subplot(1, 2, i + 1)
        ax.scatter(W @ u, W @ v, s=0.2, c="0.75", alpha=0.5, linewidths=0, rasterized=True)
        r = route - o
        ax.plot(r @ u, r @ v, "--", color="0.4", lw=0.8, label="airway centreline")
        for k, c in zip(ks, colours):
            pts = kin.body_points(t1[k], t2[k])
            P = (B[k] @ np.c_[pts, np.ones(len(pts))].T).T[:, :3] - o
            keep = ((P @ z) > z_top - 5) & ((P @ z) > -1.0)  # the part inside the phantom and the view
            ax.plot(P[keep] @ u, P[keep] @ v, "-", color=c, lw=2.4, solid_capstyle="round",
                    label=f"depth {depth[k]:.0f} mm, θ1 {math.degrees(t1[k]):+.0f}°, θ2 {math.degrees(t2[k]):+.0f}°")
            tube_end = B[k][:3, 3] - o
            tube_top = z * max(z_top - 5, 0.0)
            ax.plot([tube_top @ u, tube_end @ u], [tube_top @ v, tube_end @ v], "-", color="#b08d57", lw=3.0, alpha=0.6)
        g = target.point_mm - o
        ax.plot(g @ u, g @ v, "*", color="crimson", ms=12, label=f"target {target.name}")
        ax.set_aspect("equal")
        ax.set_ylim(z_bot, z_top)  # deeper is lower on the page, like an endoscopy view from above
        ax.set_xlabel("mm")
        ax.set_ylabel("depth along the entry axis, mm")
        ax.set_title(title)
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=7.5, loc="lower center", ncol=3, framealpha=0.9)
    fig.subplots_adjust(bottom=0.2)
    sub = ""
    if certificate:
        sub = f"  |  certified: min clearance {certificate['min_clearance_mm']:.2f} mm over {certificate['samples']} configurations"
    fig.suptitle(f"Insertion into {Path(str(phantom.path)).name} to {target.name}{sub}", fontsize=10)
    return save_png(fig, Path(path), tight=True)


def bends_figure(segment, path: Path) -> Path:
    """θ1, θ2 (deg) and the servo ticks against insertion depth (mm)."""
    d = segment.knots["depth_mm"]
    fig = figure((8, 4.2), dpi=110)
    ax = fig.add_subplot(2, 1, 1)
    ax.plot(d, np.degrees(segment.knots["theta1_rad"]), label="θ1 (section 1, up/down)")
    ax.plot(d, np.degrees(segment.knots["theta2_rad"]), label="θ2 (section 2, left/right)")
    ax.set_ylabel("bend, deg")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax)
    ax2.step(d, segment.knots["ticks1"], where="post", label="ticks1")
    ax2.step(d, segment.knots["ticks2"], where="post", label="ticks2")
    ax2.set_xlabel("depth of the tube end along the entry axis, mm")
    ax2.set_ylabel("servo ticks")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    return save_png(fig, Path(path), tight=True)
