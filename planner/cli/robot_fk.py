"""``espin robot fk``: the needle tip pose for given section bends, and the centreline length."""

from __future__ import annotations

import math

from planner.cli.common import add_robot_option, finite_float, print_json, robot_from_args
from planner.model.kinematics import kinematics_for

EXAMPLE = "espin robot fk --theta1-deg 20 --theta2-deg -10"


def add_arguments(p) -> None:
    add_robot_option(p)
    p.add_argument("--theta1-deg", type=finite_float, default=0.0, help="section-1 bend, deg (+ towards +y, 'up')")
    p.add_argument("--theta2-deg", type=finite_float, default=0.0, help="section-2 bend, deg (+ towards +x, 'right')")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    robot = robot_from_args(args)
    kin = kinematics_for(robot)
    t1, t2 = math.radians(args.theta1_deg), math.radians(args.theta2_deg)
    for value, s in ((t1, robot.sections[0]), (t2, robot.sections[1])):
        if abs(value) > s.bend_limit_rad + 1e-12:
            print(f"note: {s.name} bend {math.degrees(value):.1f}° is beyond its limit ±{math.degrees(s.bend_limit_rad):.0f}°")
    p, d = kin.tip(t1, t2)
    out = {"tip_mm": p, "tip_dir": d, "centreline_length_mm": kin.centreline_length_mm(t1, t2)}
    if args.json:
        print_json(out)
    else:
        print(f"tip_mm   [{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}]")
        print(f"tip_dir  [{d[0]:.4f}, {d[1]:.4f}, {d[2]:.4f}]")
        print(f"centreline_length_mm {out['centreline_length_mm']:.4f}")
    return 0
