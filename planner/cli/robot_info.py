"""``espin robot info``: the robot of robot.toml: lengths, sections, tick resolution."""

from __future__ import annotations

import math

from planner.cli.common import add_robot_option, print_json, robot_from_args
from planner.model.actuation import TickMap, bend_rate_limit_rad_s

EXAMPLE = "espin robot info --json"


def add_arguments(p) -> None:
    add_robot_option(p)
    p.add_argument("--json", action="store_true", help="print one JSON object")


def robot_info(robot) -> dict:
    """The contract object of ``espin robot info --json``."""
    tick = TickMap.for_robot(robot)
    return {
        "name": robot.name,
        "source": robot.source,
        "sha256": robot.sha256,
        "segments": robot.segments,
        "outer_diameter_mm": robot.outer_diameter_mm,
        "lumen_diameter_mm": robot.lumen_diameter_mm,
        "base_length_mm": robot.base_length_mm,
        "connector_length_mm": robot.connector_length_mm,
        "needle_length_mm": robot.needle_length_mm,
        "body_length_mm": robot.body_length_mm,
        "total_length_mm": robot.total_length_mm,
        "joint_pitch_mm": robot.joint_pitch_mm,
        "contact_distance_mm": robot.contact_distance_mm,
        "section_plane_offset_deg": math.degrees(robot.section_plane_offset_rad),
        "sections": [
            {"name": s.name, "joints": s.joints, "arc_length_mm": s.arc_length_mm, "plane": s.plane,
             "bend_limit_deg": math.degrees(s.bend_limit_rad)}
            for s in robot.sections
        ],
        "tendon_radius_mm": robot.tendon_radius_mm,
        "wheel_radius_mm": robot.wheel_radius_mm,
        "ticks_per_rad": tick.ticks_per_rad,
        "bend_per_tick_deg": math.degrees(tick.bend_per_tick_rad),
        "max_bend_rate_deg_s": math.degrees(bend_rate_limit_rad_s(robot)),
    }


PLANE_WORDS = {"yz": "bends up and down (y-z plane)", "xz": "bends left and right (x-z plane)",
               "-yz": "bends down and up (y-z plane, + towards -y)", "-xz": "bends right and left (x-z plane, + towards -x)"}


def run(args) -> int:
    robot = robot_from_args(args)
    info = robot_info(robot)
    if args.json:
        print_json(info)
        return 0
    print(f"{info['name']}  ({info['source']}, sha256 {info['sha256'][:12]})")
    print(f"  body: {info['segments']} segments, outer diameter {info['outer_diameter_mm']:g} mm, "
          f"central lumen {info['lumen_diameter_mm']:g} mm, {info['body_length_mm']:.2f} mm long")
    print(f"  from the tube end: base piece {info['base_length_mm']:g} mm; each section's bending plane turned "
          f"{info['section_plane_offset_deg']:g}° from the one before")
    for k, s in enumerate(info["sections"], 1):
        print(f"    section {k}: arc {s['arc_length_mm']:.2f} mm of {s['joints']} joints, "
              f"{PLANE_WORDS.get(s['plane'], s['plane'] + ' plane')}, up to ±{s['bend_limit_deg']:.0f}°")
        if k < len(info["sections"]):
            print(f"    connector {info['connector_length_mm']:g} mm")
    print(f"    needle {info['needle_length_mm']:g} mm; base to needle tip {info['total_length_mm']:.2f} mm")
    print(f"  tendons at {info['tendon_radius_mm']:g} mm from the axis, on a {info['wheel_radius_mm']:g} mm wheel: "
          f"{info['ticks_per_rad']:.1f} ticks per radian, {info['bend_per_tick_deg']:.3f}° of bend per servo tick, "
          f"at most {info['max_bend_rate_deg_s']:.0f}°/s")
    return 0
