"""``espin robot fk``: the needle tip pose for given section bends, and the centreline length."""

from __future__ import annotations

import math

from planner.cli.common import add_robot_option, finite_float, print_json, robot_from_args
from planner.core.errors import ConfigError
from planner.model.kinematics import kinematics_for

EXAMPLE = "espin robot fk --theta1-deg 20 --theta2-deg -10"


def add_arguments(p) -> None:
    add_robot_option(p)
    p.add_argument("--theta1-deg", type=finite_float, default=0.0, help="section-1 bend, deg (+ towards +y, 'up')")
    p.add_argument("--theta2-deg", type=finite_float, default=0.0, help="section-2 bend, deg (+ towards +x, 'right')")
    p.add_argument("--theta3-deg", type=finite_float, default=None,
                   help="section-3 bend of a 3-section robot, deg (+ towards its plane's positive side)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def run(args) -> int:
    robot = robot_from_args(args)
    kin = kinematics_for(robot)
    if args.theta3_deg is not None and robot.n_sections < 3:
        raise ConfigError(f"--theta3-deg: {robot.source} has {robot.n_sections} sections; pass a 3-section --robot")
    degs = [args.theta1_deg, args.theta2_deg] + ([args.theta3_deg or 0.0] if robot.n_sections == 3 else [])
    theta = [math.radians(v) for v in degs]
    for value, s in zip(theta, robot.sections, strict=True):
        if abs(value) > s.bend_limit_rad + 1e-12:
            print(f"note: {s.name} bend {math.degrees(value):.1f}° is beyond its limit ±{math.degrees(s.bend_limit_rad):.0f}°")
    p, d = kin.tip(*theta)
    out = {"tip_mm": p, "tip_dir": d, "centreline_length_mm": kin.centreline_length_mm(*theta)}
    if args.json:
        print_json(out)
    else:
        print(f"tip_mm   [{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}]")
        print(f"tip_dir  [{d[0]:.4f}, {d[1]:.4f}, {d[2]:.4f}]")
        print(f"centreline_length_mm {out['centreline_length_mm']:.4f}")
    return 0
