"""Figures of the joint profile (like the paper's Fig. 5) and of the centreline length change of
circular vs non-circular joints (the paper's Sec. III-B experiment). Matplotlib, Agg, no pyplot
state; files are written whole or not at all (planner.core.atomic).

Regenerate the committed figures with ``espin robot profile --out results/paper``.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from planner.figures.canvas import figure, save_png
from planner.model.joint_profile import (
    JointProfile,
    contact_midpoint_mm,
    contact_points_mm,
    section_centreline_change_mm,
    upper2base,
)

PROFILE_FIGURE = "joint_profile.png"
CENTRELINE_FIGURE = "centreline_change.png"
PAPER_MEASURED_BOUND_MM = 0.1
"""Sec. III-B: the measured centreline change stayed below 0.1 mm over +-30 deg."""


def segment_outline_mm(profile: JointProfile, outer_diameter_mm: float, samples: int = 181) -> np.ndarray:
    """(M, 2) closed outline of one segment in its own frame, mm.

    Top: the joint contour (at about +L); bottom: the same contour mirrored (the joint to the
    segment below); the two are joined by the outer wall at x = +-OD/2 through flat shoulders.
    """
    top = profile.contour_mm(samples)
    r = outer_diameter_mm / 2
    top = np.vstack([[-r, top[0, 1]], top, [r, top[-1, 1]]])
    bottom = top[::-1] * np.array([1.0, -1.0])
    return np.vstack([top, bottom, top[:1]])


def plot_profile(profile: JointProfile, path: str | Path, *, outer_diameter_mm: float,
                 lumen_diameter_mm: float, show_theta_rad: float | None = None) -> Path:
    """Fig. 5-like figure: the contact-point traces and closure (left), a segment outline with the
    next segment deflected by ``show_theta_rad`` (default: half the rotation limit) (right)."""
    fig = figure(figsize=(11, 6.2), dpi=150, layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    _draw_traces(ax, profile)
    th = profile.rotation_limit_rad / 2 if show_theta_rad is None else float(show_theta_rad)
    _draw_segments(ax2, profile, th, outer_diameter_mm, lumen_diameter_mm)
    return save_png(fig, Path(path))


def _draw_traces(ax, profile: JointProfile) -> None:
    """The contact-point traces, where they close, the critical-N reading and the deflected centreline."""
    lim, tc = profile.rotation_limit_rad, profile.closing_angle_rad
    tr = profile.trace(721)
    ax.plot(*tr.left_mm.T, color="tab:blue", lw=2, label=r"$P_L(\theta)$, $|\theta|\leq\theta_{max}$")
    ax.plot(*tr.right_mm.T, color="tab:red", lw=2, label=r"$P_R(\theta)$, $|\theta|\leq\theta_{max}$")
    if tc > lim:  # open: show how far the traces would have to run to meet
        ext = np.linspace(-tc, -lim, 100)
        pl, _ = contact_points_mm(ext, profile.L_mm, profile.N)
        _, pr = contact_points_mm(-ext, profile.L_mm, profile.N)
        ax.plot(*pl.T, ":", color="tab:blue", lw=1.5)
        ax.plot(*pr.T, ":", color="tab:red", lw=1.5, label=f"extension to closure (±{math.degrees(tc):.1f}°)")
    if abs(profile.N - profile.critical_N) > 1e-9:  # show the other reading: the critical N
        crit = JointProfile(L_mm=profile.L_mm, N=profile.critical_N, rotation_limit_rad=lim).trace(361)
        ax.plot(*crit.left_mm.T, "-.", color="tab:olive", lw=1.3)
        ax.plot(*crit.right_mm.T, "-.", color="tab:olive", lw=1.3,
                label=f"critical N = {profile.critical_N:.4f}: closes at ±{math.degrees(lim):.0f}°")
    pc, _ = contact_points_mm(-tc, profile.L_mm, profile.N)
    ax.plot(*pc, "k*", ms=11, label=rf"traces meet at $\theta_c$ = ±{math.degrees(tc):.1f}°")
    for th in (-lim, 0.0, lim / 2, lim):
        pl, pr = contact_points_mm(th, profile.L_mm, profile.N)
        pm = contact_midpoint_mm(th, profile.L_mm)
        ax.plot([pl[0], pr[0]], [pl[1], pr[1]], "-", color="0.7", lw=0.8)
        ax.plot(*pm, "o", color="0.6", ms=2.5)
    # Deflected centreline at +theta_max: arc of length 2L through Pm, lower origin to upper origin.
    s = np.linspace(0, 1, 60)[:, None]
    arc = upper2base(lim * s[:, 0], profile.L_mm * s[:, 0])[:, :2, 2]  # partial arcs = points on it
    ax.plot(*arc.T, "--", color="tab:green", lw=1.2, label=rf"centreline at $\theta$ = {math.degrees(lim):.0f}° (length 2L)")
    ax.plot(0, 0, "ks", ms=4)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x (mm, lower segment frame)")
    ax.set_ylabel("y (mm)")
    state = "closed" if profile.closed else "open"
    ax.set_title(f"contact-point traces: L = {profile.L_mm:g} mm, N = {profile.N:g}, S = {profile.contact_distance_mm:.3g} mm\n"
                 f"{state} over ±{math.degrees(lim):.0f}°; critical N = {profile.critical_N:.4f}", fontsize=10)
    ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)


def _draw_segments(ax2, profile: JointProfile, th: float, outer_diameter_mm: float, lumen_diameter_mm: float) -> None:
    """A segment outline and the next segment deflected by ``th`` rad about the contact line."""
    out = segment_outline_mm(profile, outer_diameter_mm)
    ax2.fill(*out.T, color="0.85", ec="k", lw=1.2, label="segment (contour top and bottom)")
    T = upper2base(th, profile.L_mm)
    up = out @ T[:2, :2].T + T[:2, 2]
    ax2.plot(*up.T, color="tab:purple", lw=1.2, label=f"next segment at θ = {math.degrees(th):.1f}°")
    r = lumen_diameter_mm / 2
    for sign in (-1, 1):
        ax2.plot([sign * r, sign * r], [out[:, 1].min(), out[:, 1].max()], ":", color="k", lw=0.8)
    pl, pr = contact_points_mm(th, profile.L_mm, profile.N)
    ax2.plot([pl[0], pr[0]], [pl[1], pr[1]], "o-", color="tab:orange", ms=4, label=r"contact line $P_L P_R$")
    ax2.set_aspect("equal")
    ax2.grid(alpha=0.3)
    ax2.set_xlabel("x (mm)")
    # Both segments carry the contour; mirrored across the contact line they overlap (docs).
    ax2.set_title(f"segment outline, OD {outer_diameter_mm:g} mm, lumen {lumen_diameter_mm:g} mm (dotted)\n"
                  f"dome {profile.dome_height_mm:.2f} mm above the contact line: two segments overlap by up to "
                  f"{2 * profile.dome_height_mm:.2f} mm", fontsize=9)
    ax2.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)


def plot_centreline_change(path: str | Path, *, pitch_mm: float, joints: int, section_limit_rad: float,
                           joint_limit_rad: float) -> Path:
    """Centreline length change vs deflection for both joint types: a section of ``joints``
    joints over +-``section_limit_rad`` (left) and one joint over its rotation range (right)."""
    fig = figure(figsize=(11, 4.2), dpi=150, layout="constrained")
    ax, ax2 = fig.subplots(1, 2)
    th = np.linspace(-section_limit_rad, section_limit_rad, 241)
    for kind, style in (("circular", "-"), ("non-circular", "--")):
        ax.plot(np.degrees(th), section_centreline_change_mm(th, joints, pitch_mm, kind), style, lw=2,
                label=f"{kind} joints")
    ax.axhspan(-PAPER_MEASURED_BOUND_MM, PAPER_MEASURED_BOUND_MM, color="tab:green", alpha=0.12,
               label="paper's measured bound ±0.1 mm")
    ax.set_xlabel("section deflection (deg)")
    ax.set_ylabel("centreline length change (mm)")
    ax.set_title(f"one section: {joints} joints, pitch {pitch_mm:g} mm", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    tj = np.linspace(-joint_limit_rad, joint_limit_rad, 241)
    for kind, style in (("circular", "-"), ("non-circular", "--")):
        ax2.plot(np.degrees(tj), section_centreline_change_mm(tj, 1, pitch_mm, kind), style, lw=2, label=f"{kind} joint")
    ax2.set_xlabel("joint rotation (deg)")
    ax2.set_title(f"one joint, pitch {pitch_mm:g} mm", fontsize=10)
    ax2.grid(alpha=0.3)
    ax2.legend(fontsize=8)
    return save_png(fig, Path(path))


def write_profile_figures(profile: JointProfile, out_dir: str | Path, *, outer_diameter_mm: float,
                          lumen_diameter_mm: float, pitch_mm: float, joints: int,
                          section_limit_rad: float) -> dict[str, str]:
    """Write both figures into ``out_dir``; returns {"profile": path, "centreline": path}."""
    out_dir = Path(out_dir)
    p1 = plot_profile(profile, out_dir / PROFILE_FIGURE, outer_diameter_mm=outer_diameter_mm,
                      lumen_diameter_mm=lumen_diameter_mm)
    p2 = plot_centreline_change(out_dir / CENTRELINE_FIGURE, pitch_mm=pitch_mm, joints=joints,
                                section_limit_rad=section_limit_rad, joint_limit_rad=profile.rotation_limit_rad)
    return {"profile": str(p1), "centreline": str(p2)}
