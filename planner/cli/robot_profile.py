"""``espin robot profile``: the non-circular joint contour, its closure, and the centreline
length change of circular vs non-circular joints, with figures."""

from __future__ import annotations

import math
import os
from pathlib import Path

from planner.cli.common import add_robot_option, finite_float, print_json, robot_from_args
from planner.core.atomic import atomic_write_json, atomic_write_text
from planner.core.errors import ConfigError
from planner.model.joint_profile import (
    PAPER_N,
    JointProfile,
    closing_angle_rad,
    section_centreline_change_mm,
)

EXAMPLE = "espin robot profile --N 0.6 --L-mm 3.5 --out figs/ --json"
DEFAULT_OUT = "results/paper"
CONTOUR_CSV = "joint_contour.csv"
SUMMARY_JSON = "joint_profile.json"


def add_arguments(p) -> None:
    add_robot_option(p)
    p.add_argument("--N", type=finite_float, default=None, metavar="N",
                   help="normalisation factor, S = N L (default: the robot's, 0.6 in the paper)")
    p.add_argument("--L-mm", type=finite_float, default=None, metavar="MM",
                   help="the paper's L, mm: origin to contact line (default: the robot's joint pitch, 3.5)")
    p.add_argument("--out", metavar="DIR", default=DEFAULT_OUT, help=f"where the figures go (default: {DEFAULT_OUT}/)")
    p.add_argument("--no-figures", action="store_true", help="compute and print only")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def profile_report(robot, profile: JointProfile) -> dict:
    """The ``--json`` object (without figure paths)."""
    sec = robot.sections[1]  # the paper measured the distal section (Sec. III-B)
    lim = sec.bend_limit_rad
    change = {kind: float(abs(section_centreline_change_mm([-lim, lim], sec.joints, profile.L_mm, kind)).max())
              for kind in ("circular", "non-circular")}
    return {
        "L_mm": profile.L_mm,
        "N": profile.N,
        "contact_distance_mm": profile.contact_distance_mm,
        "joint_rotation_limit_deg": math.degrees(profile.rotation_limit_rad),
        "critical_N": profile.critical_N,
        "closed": profile.closed,
        "closing_angle_deg": math.degrees(profile.closing_angle_rad),
        "dome_height_mm": profile.dome_height_mm,
        "paper_N": PAPER_N,
        "paper_N_closing_angle_deg": math.degrees(closing_angle_rad(PAPER_N)),
        "centreline_section": sec.name,
        "centreline_section_joints": sec.joints,
        "centreline_pitch_mm": profile.L_mm,
        "centreline_range_deg": math.degrees(lim),
        "max_centreline_change_circular_mm": change["circular"],
        "max_centreline_change_noncircular_mm": change["non-circular"],
    }


def write_contour_csv(profile: JointProfile, path: Path, samples: int = 361) -> Path:
    """The lower segment's contour (the part a CAD sketch needs), segment frame, mm."""
    pts = profile.contour_mm(samples)
    lines = [f"# joint contour, eqs (5)-(9): L = {profile.L_mm:g} mm, N = {profile.N:g}, "
             f"{'closed' if profile.closed else 'open (gap at x = 0)'} over +-{math.degrees(profile.rotation_limit_rad):g} deg; "
             "segment origin at (0, 0), y along its axis",
             "x_mm,y_mm"] + [f"{x:.6f},{y:.6f}" for x, y in pts]
    return atomic_write_text(path, "\n".join(lines) + "\n")


def run(args) -> int:
    robot = robot_from_args(args)
    profile = JointProfile.for_robot(robot, L_mm=args.L_mm, N=args.N)
    out = profile_report(robot, profile)
    if not args.no_figures:
        from planner.figures.profile import write_profile_figures  # matplotlib only when drawing

        sec = robot.sections[1]
        out_dir = Path(args.out)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ConfigError(f"cannot create --out {out_dir} ({e.strerror}); pass a writable folder") from None
        if not os.access(out_dir, os.W_OK):
            raise ConfigError(f"--out {out_dir} is not writable; pass a writable folder")
        out["figures"] = write_profile_figures(
            profile, out_dir, outer_diameter_mm=robot.outer_diameter_mm, lumen_diameter_mm=robot.lumen_diameter_mm,
            pitch_mm=profile.L_mm, joints=sec.joints, section_limit_rad=sec.bend_limit_rad)
        out["contour_csv"] = str(write_contour_csv(profile, out_dir / CONTOUR_CSV))
        summary = {k: v for k, v in out.items() if k not in ("figures", "contour_csv")}
        summary["files"] = sorted([Path(v).name for v in out["figures"].values()] + [CONTOUR_CSV])
        out["summary_json"] = str(atomic_write_json(out_dir / SUMMARY_JSON, summary))
    if args.json:
        print_json(out)
        return 0
    print(f"joint: L {out['L_mm']:g} mm, N {out['N']:g}, contact distance S = {out['contact_distance_mm']:.3f} mm")
    print(f"  contour over ±{out['joint_rotation_limit_deg']:.0f}°: {'closed' if out['closed'] else 'open'}; "
          f"traces meet at ±{out['closing_angle_deg']:.2f}°; critical N for ±{out['joint_rotation_limit_deg']:.0f}° "
          f"is {out['critical_N']:.4f} (the paper's N = {PAPER_N} closes at ±{out['paper_N_closing_angle_deg']:.2f}°)")
    print(f"  centreline change of {out['centreline_section']} ({out['centreline_section_joints']} joints, "
          f"pitch {out['centreline_pitch_mm']:g} mm) over ±{out['centreline_range_deg']:.0f}°: "
          f"circular {out['max_centreline_change_circular_mm']:.4f} mm, "
          f"non-circular {out['max_centreline_change_noncircular_mm']:.2g} mm")
    for name, path in out.get("figures", {}).items():
        print(f"  figure ({name}): {path}")
    if "contour_csv" in out:
        print(f"  contour points: {out['contour_csv']}; summary: {out['summary_json']}")
    return 0
