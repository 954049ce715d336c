"""Figures of a sweep: the deposition map with the target ellipse (the paper's Fig. 8a analogue)
and the bend and tick time series."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from planner.figures.canvas import figure, save_png
from planner.problems.sweep_result import SweepResult

DPI = 130


def deposition_figure(result: SweepResult, path: str | Path, title: str | None = None,
                      heading: str | None = None) -> Path:
    """Deposit map (g/m^2) with the ellipse outline, the footprint path and, when there is one, the
    reference; written atomically as PNG to ``path``. ``heading``: a first line naming what it is
    (phantom, target, plan); ``title``: replaces the metrics line under it."""
    s = result.settings
    g = result.grid
    fig = figure(figsize=(7.0, 5.6), dpi=DPI)
    ax = fig.subplots()
    h = g.cell_mm / 2
    extent = (g.u_mm[0] - h, g.u_mm[-1] + h, g.v_mm[0] - h, g.v_mm[-1] + h)
    im = ax.imshow(result.density_g_m2, origin="lower", extent=extent, cmap="magma", interpolation="nearest")
    fig.colorbar(im, ax=ax, label="PVP deposit, g/m$^2$")
    outline = s.ellipse.boundary(np.linspace(0, 2 * np.pi, 361))
    ax.plot(outline[:, 0], outline[:, 1], color="cyan", lw=3.0, alpha=0.7, label="target ellipse")
    if result.reference_mm is not None:
        ax.plot(result.reference_mm[:, 0], result.reference_mm[:, 1], color="white", lw=0.8, ls="--", label="reference")
    n = result.lead_in_knots  # the jet-off lead-in comes first: drawn apart, it spins nothing
    if n:
        ax.plot(result.footprint_mm[:n + 1, 0], result.footprint_mm[:n + 1, 1], color="0.8", lw=0.8, ls=":",
                label="lead-in, jet off")
    ax.plot(result.footprint_mm[n:, 0], result.footprint_mm[n:, 1], color="lime", lw=0.8, label="footprint (whole ticks)")
    m = result.metrics
    on_wall = getattr(s, "plane2base", None) is not None  # in a phantom: the wall patch's tangent plane
    ax.set_xlabel("u (patch plane), mm" if on_wall else "u (base x), mm")
    ax.set_ylabel("v (patch plane), mm" if on_wall else "v (base y), mm")
    ax.set_aspect("equal")
    ax.set_title(title or (
        f"{s.mode}: coverage {m['coverage']:.2f}, CV {m['uniformity_cv']:.2f}, overspray {m['overspray']:.2f}\n"
        f"{'jet flight' if on_wall else 'standoff'} {s.standoff_mm:.1f} mm, {m['duration_s']:.1f} s, 1 tick = {m['tick_footprint_mm']:.2f} mm"
    ), fontsize=9)
    ax.legend(loc="upper right", fontsize=7, framealpha=0.6)
    if heading:
        fig.suptitle(heading, fontsize=10)
    return save_png(fig, Path(path))


def timeseries_figure(result: SweepResult, path: str | Path, heading: str | None = None) -> Path:
    """Bends (deg, solver and held) and servo ticks against time; PNG at ``path``; ``heading``
    names what it is (phantom, target, plan)."""
    fig = figure(figsize=(7.0, 5.0), dpi=DPI)
    a1, a2 = fig.subplots(2, 1, sharex=True)
    t = result.t_s
    for i, c in enumerate(("tab:blue", "tab:orange")):
        a1.plot(t, np.degrees(result.theta_continuous_rad[:, i]), color=c, lw=0.8, alpha=0.6, label=f"theta{i + 1} solver")
        a1.step(t, np.degrees(result.theta_rad[:, i]), where="post", color=c, lw=1.0, label=f"theta{i + 1} held (ticks)")
        a2.step(t, result.ticks[:, i], where="post", color=c, lw=1.0, label=f"ticks{i + 1}")
    a1.set_ylabel("bend, deg")
    a2.set_ylabel("servo ticks")
    a2.set_xlabel("time, s")
    a1.legend(fontsize=7, ncol=2)
    a2.legend(fontsize=7)
    a1.set_title(f"max bend rate {result.metrics['max_bend_rate_deg_s']:.1f} deg/s "
                 f"(limit {math.degrees(result.limits.rate_rad_s):.0f} deg/s)", fontsize=9)
    if heading:
        fig.suptitle(heading, fontsize=10)
    fig.tight_layout()
    return save_png(fig, Path(path))


def comparison_figure(results: dict[str, SweepResult], path: str | Path) -> Path:
    """Deposit maps side by side (e.g. fill, raster, spiral) on one colour scale; PNG at ``path``."""
    names = list(results)
    vmax = max(float(r.density_g_m2.max()) for r in results.values())
    fig = figure(figsize=(4.2 * len(names), 3.8), dpi=DPI)
    axes = fig.subplots(1, len(names))
    axes = np.atleast_1d(axes)
    for ax, name in zip(axes, names, strict=True):
        r = results[name]
        g = r.grid
        h = g.cell_mm / 2
        im = ax.imshow(r.density_g_m2, origin="lower", extent=(g.u_mm[0] - h, g.u_mm[-1] + h, g.v_mm[0] - h, g.v_mm[-1] + h),
                       cmap="magma", vmin=0, vmax=vmax, interpolation="nearest")
        o = r.settings.ellipse.boundary(np.linspace(0, 2 * np.pi, 361))
        ax.plot(o[:, 0], o[:, 1], color="cyan", lw=1.2)
        ax.plot(r.footprint_mm[:, 0], r.footprint_mm[:, 1], color="lime", lw=0.6)
        m = r.metrics
        ax.set_title(f"{name}: CV {m['uniformity_cv']:.2f}, overspray {m['overspray']:.2f}", fontsize=9)
        ax.set_aspect("equal")
        ax.set_xlabel("u, mm")
    axes[0].set_ylabel("v, mm")
    fig.colorbar(im, ax=list(axes), label="g/m$^2$", shrink=0.8)
    return save_png(fig, Path(path))
