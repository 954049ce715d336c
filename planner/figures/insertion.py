"""Figures of an insertion: the robot at several depths inside the phantom (the paper's Fig. 6),
and bends against depth."""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.cm as cm
import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.lines import Line2D
from scipy.ndimage import gaussian_filter
from trimesh.intersections import mesh_plane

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


def _snapshots(tips: np.ndarray, along: np.ndarray, n: int) -> np.ndarray:
    """Knot indices of ``n`` snapshots spread evenly over the needle tip's path inside the airway
    (``tips`` (K, 3), ``along`` (K,) their depth below the entry plane), the last knot included:
    equal steps of tip travel, so no two bodies sit on top of each other."""
    inside = np.nonzero(along >= 0.0)[0]
    first = int(inside[0]) if len(inside) else 0
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tips[first:], axis=0), axis=1))])
    marks = np.linspace(0.0, s[-1], n + 1)[1:]
    return np.unique(first + np.searchsorted(s, marks).clip(0, len(s) - 1))


def _draw_airway(ax, wall, o, u, v, n, extent) -> None:
    """The wall as a shaded silhouette (its vertices projected onto the view and blurred: an X-ray
    of the airway, cheap to draw for any mesh size) and, dark, its outline in the plane through the
    entry spanned by the view's axes (normal ``n``). ``extent``: (u0, u1, v0, v1) mm shown."""
    V = np.asarray(wall.vertices) - o
    bins = (np.arange(extent[0], extent[1] + 0.5, 0.5), np.arange(extent[2], extent[3] + 0.5, 0.5))
    image, _, _ = np.histogram2d(V @ u, V @ v, bins=bins)
    image = gaussian_filter(image.T, 1.5)
    ax.imshow(np.ma.masked_less(image, 1e-3), extent=extent, origin="lower", cmap="Blues", alpha=0.45,
              vmin=0.0, vmax=max(float(np.percentile(image[image > 0], 97)), 1e-9) if np.any(image > 0) else 1.0,
              aspect="auto", interpolation="bilinear", zorder=0)
    lines = mesh_plane(wall, n, o)
    if len(lines):
        seg = lines - o
        ax.add_collection(LineCollection(np.stack([seg @ u, seg @ v], axis=-1), colors="#2c3e50", linewidths=0.9,
                                         label="airway wall (section through the entry axis)"))


def insertion_figure(phantom, kin, segment, target, path: Path, n_snapshots: int = 5, certificate: dict | None = None,
                     plan_name: str | None = None) -> Path:
    """The robot at ``n_snapshots`` moments of the push inside the airway, in two projections (mm):
    the side view (the plane of the final bend) and the front view, each with the wall's outline
    and silhouette, the centreline route from the entry to the target, and the rigid tube.

    ``segment``: the plan's insertion Segment; ``target``: a ResolvedTarget; ``plan_name``: the
    plan file named in the title."""
    B = segment.knots["base2phantom"]
    bends, depth = segment.bends(), segment.knots["depth_mm"]  # (K, n) rad, (K,) mm
    E = B[0] @ np.linalg.inv(base2phantom_batch(np.eye(4), depth[0], segment.knots["roll_rad"][0])[0])
    tips = np.asarray(segment.knots["tip_mm"])
    x, y, z = _view_basis(E, tips[-1])
    o = E[:3, 3]
    ks = _snapshots(tips, (tips - o) @ z, n_snapshots)
    z_bot = max(float((target.point_mm - o) @ z), float(((tips - o) @ z).max())) + 25.0
    fig = figure((11, 9.5), dpi=110)
    colours = cm.viridis(np.linspace(0.15, 0.85, len(ks)))
    for i, (title, u, v, n) in enumerate((("side view: the plane of the final bend", x, z, y),
                                          ("front view", y, z, x))):
        ax = fig.add_subplot(1, 2, i + 1)
        W = np.asarray(phantom.wall_mesh.vertices) - o
        near = (W @ z > -8.0) & (W @ z < z_bot)
        span = W[near] @ u if near.any() else np.zeros(1)
        _draw_airway(ax, phantom.wall_mesh, o, u, v, n, (float(span.min()) - 3, float(span.max()) + 3, -8.0, z_bot))
        r = target.route_points_mm - o
        ax.plot(r @ u, r @ v, "--", color="0.45", lw=0.9, label="airway centreline to the target")
        for j, (k, c) in enumerate(zip(ks, colours)):
            pts = kin.body_points(*bends[k])
            P = (B[k] @ np.c_[pts, np.ones(len(pts))].T).T[:, :3] - o
            keep = (P @ z) > -1.0  # the part inside the airway
            last = j == len(ks) - 1
            ax.plot(P[keep] @ u, P[keep] @ v, "-", color=c, lw=3.0 if last else 2.2, alpha=1.0 if last else 0.75,
                    solid_capstyle="round", label=f"pushed {depth[k] - depth[0]:.0f} mm: "
                                                  + ", ".join(f"θ{i + 1} {math.degrees(b):+.0f}°"
                                                              for i, b in enumerate(bends[k])))
            tube_end = B[k][:3, 3] - o
            if tube_end @ z > 0:
                ax.plot([0.0, tube_end @ u], [0.0, tube_end @ v], "-", color="#b08d57", lw=3.2, alpha=0.5)
        g = target.point_mm - o
        ax.plot(g @ u, g @ v, "*", color="crimson", ms=13, zorder=5, label=f"target {target.name}")
        ax.plot(0.0, 0.0, "ks", ms=5, label="entry (where the tube enters)")
        ax.set_aspect("equal")
        ax.autoscale_view()
        ax.set_ylim(z_bot, -8.0)  # deeper is lower on the page, as seen by someone pushing from above
        ax.set_xlabel("mm across the airway")
        ax.set_ylabel("mm below the entry, along the tube")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.2)
    _legend_and_title(fig, f"Insertion into {Path(str(phantom.path)).name} to {target.name}", certificate, plan_name)
    return save_png(fig, Path(path))


def _legend_and_title(fig, heading: str, certificate: dict | None, plan_name: str | None) -> None:
    """One legend for both views (the rigid tube first) and the title: what, certified how, which plan."""
    handles, labels = fig.axes[0].get_legend_handles_labels()
    handles.insert(0, Line2D([], [], color="#b08d57", lw=3.2, alpha=0.5))
    labels.insert(0, "rigid tube")
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=3, framealpha=0.9)
    fig.subplots_adjust(bottom=0.17, top=0.9, wspace=0.25)
    line2 = []
    if certificate:
        line2.append(f"certified: min clearance {certificate['min_clearance_mm']:.2f} mm over "
                     f"{certificate['samples']} configurations (exact FCL)")
    if plan_name:
        line2.append(f"plan {plan_name}")
    fig.suptitle(heading + "\n" + "; ".join(line2), fontsize=10)


def bends_figure(segment, path: Path, heading: str | None = None) -> Path:
    """θ1, θ2 (, θ3) (deg) and the servo ticks against how far the tube has been pushed (mm);
    ``heading`` names what it is (phantom, target, plan)."""
    d = segment.knots["depth_mm"] - segment.knots["depth_mm"][0]
    fig = figure((8, 4.6), dpi=110)
    if heading:
        fig.suptitle(heading, fontsize=10)
    ax = fig.add_subplot(2, 1, 1)
    ax.plot(d, np.degrees(segment.knots["theta1_rad"]), label="θ1 (section 1, up/down)")
    ax.plot(d, np.degrees(segment.knots["theta2_rad"]), label="θ2 (section 2, left/right)")
    if "theta3_rad" in segment.knots:
        ax.plot(d, np.degrees(segment.knots["theta3_rad"]), label="θ3 (section 3)")
    ax.set_ylabel("bend, deg")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax2 = fig.add_subplot(2, 1, 2, sharex=ax)
    ax2.step(d, segment.knots["ticks1"], where="post", label="ticks1")
    ax2.step(d, segment.knots["ticks2"], where="post", label="ticks2")
    if "ticks3" in segment.knots:
        ax2.step(d, segment.knots["ticks3"], where="post", label="ticks3")
    ax2.set_xlabel("pushed, mm (how far the tube has gone in since the start)")
    ax2.set_ylabel("servo ticks")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    return save_png(fig, Path(path), tight=True)
