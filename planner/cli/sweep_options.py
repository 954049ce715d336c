"""The sweep options of ``espin plan`` and the whole ``espin plan --bench`` job.

``planner/commands/plan_cmd.py`` calls :func:`add_sweep_arguments` on its parser and, when
``--bench`` is given, returns :func:`run_bench` ``(args)``. Options are in mm, degrees and seconds
(the unit is in every name); inside everything is mm and rad.

Example::

    espin plan --bench --mode trace --ellipse 40,25
    espin plan --bench --mode fill --ellipse 40,25 --json
    espin plan --bench --mode points --points "0,0;20,10;-15,-5" --dwell-s 3
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from planner.cli.common import print_json, robot_from_args
from planner.core.atomic import atomic_write_json
from planner.core.errors import ConfigError, InfeasibleError
from planner.model.deposition import DepositionModel
from planner.plan import Plan, robot_block, save_plan
from planner.planning.assemble import sweep_segment
from planner.problems.sweep import MODES, Ellipse, SweepProblem, SweepResult, SweepSettings

DEFAULT_OUT = Path("results/plan")


def _pair(text: str, what: str) -> tuple[float, float]:
    parts = text.replace(" ", "").split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 2 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{what} must be two numbers 'X,Y', got {text!r}")
    return vals


def _ellipse_arg(text: str) -> tuple[float, float]:
    a, b = _pair(text, "--ellipse A_MM,B_MM")
    if a <= 0 or b <= 0:
        raise argparse.ArgumentTypeError(f"--ellipse semi-axes must be > 0 mm, got {text!r}")
    return a, b


def _centre_arg(text: str) -> tuple[float, float]:
    return _pair(text, "--ellipse-centre-mm U,V")


def _points_arg(text: str) -> tuple[tuple[float, float], ...]:
    items = [p for p in text.replace(" ", "").split(";") if p]
    if not items:
        raise argparse.ArgumentTypeError("--points needs at least one 'U,V' target in mm, e.g. '0,0;20,10'")
    return tuple(_pair(p, "each --points target") for p in items)


def add_sweep_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the sweep options (``--bench``, ``--ellipse``, ``--mode``, ...) to ``espin plan``.

    Every option defaults to None so that :func:`settings_from_args` can tell what was given;
    the defaults it then applies are listed in each option's help.
    """
    g = parser.add_argument_group("sweep (the jet over the target ellipse)")
    g.add_argument("--bench", action="store_true",
                   help="sweep only, at the paper's bench set-up: robot held straight, target plane "
                        "--standoff-mm ahead of the straight needle tip, no phantom")
    g.add_argument("--ellipse", metavar="A_MM,B_MM", type=_ellipse_arg, default=None,
                   help="target ellipse semi-axes: a along u (base x), b along v (base y); default 40,25 "
                        "(an 80 x 50 mm ellipse on an A4 sheet, as in the paper)")
    g.add_argument("--ellipse-centre-mm", metavar="U,V", type=_centre_arg, default=None,
                   help="ellipse centre on the plane, mm (default 0,0: on the straight robot's axis)")
    g.add_argument("--ellipse-rotation-deg", metavar="DEG", type=float, default=None,
                   help="rotation of the a axis from +u towards +v, deg (default 0)")
    g.add_argument("--standoff-mm", metavar="MM", type=float, default=None,
                   help="distance from the straight needle tip to the target plane, mm (default 120, the paper's 12 cm)")
    g.add_argument("--mode", choices=MODES, default=None,
                   help="trace: follow the boundary; fill: optimise the deposit inside; points: visit --points (default trace)")
    g.add_argument("--loops", metavar="N", type=int, default=None,
                   help="trace: times round the ellipse; fill: passes over it (default 1)")
    g.add_argument("--speed-mm-s", metavar="MM_S", type=float, default=None,
                   help="footprint speed on the plane, mm/s (trace: along the boundary; points: between "
                        "targets; fill: the largest allowed) (default 10)")
    g.add_argument("--points", metavar="U,V;U,V...", type=_points_arg, default=None,
                   help="points mode: targets on the plane in mm, visited in order, e.g. '0,0;20,10;-15,-5'")
    g.add_argument("--dwell-s", metavar="S", type=float, default=None,
                   help="points mode: time on each target, s (default 2)")
    g.add_argument("--knot-dt-s", metavar="S", type=float, default=None,
                   help="largest time between plan knots for trace and points, s (default 0.05)")
    g.add_argument("--cone-half-angle-deg", metavar="DEG", type=float, default=None,
                   help="deposit spread: half-angle of the cone holding 86%% of the fibres, deg (default 8)")
    try:  # espin plan may already offer --rig; then that one is used
        g.add_argument("--rig", metavar="RIG_TOML", default=None,
                       help="rig calibration whose tick maps the plan is rounded to (default: the nominal maps "
                            "from robot.toml; 'espin execute' re-rounds with its rig anyway)")
    except argparse.ArgumentError:
        pass


def settings_from_args(args) -> SweepSettings:
    """SweepSettings from parsed ``espin plan`` options (ConfigError for a bad value)."""
    def get(name, default):
        v = getattr(args, name, None)
        return default if v is None else v

    mode = get("mode", "trace")
    points = get("points", ())
    if mode == "points" and not points:
        raise ConfigError("--mode points needs --points U,V;U,V... (targets on the plane in mm)")
    if points and mode != "points":
        raise ConfigError(f"--points is only used with --mode points (got --mode {mode})")
    a, b = get("ellipse", (40.0, 25.0))
    cu, cv = get("ellipse_centre_mm", (0.0, 0.0))
    dep = DepositionModel()
    alpha = getattr(args, "cone_half_angle_deg", None)
    try:
        if alpha is not None:
            dep = DepositionModel(cone_half_angle_rad=math.radians(alpha))
        return SweepSettings(
            ellipse=Ellipse(a, b, cu, cv, math.radians(get("ellipse_rotation_deg", 0.0))),
            mode=mode,
            standoff_mm=float(get("standoff_mm", 120.0)),
            loops=int(get("loops", 1)),
            speed_mm_s=float(get("speed_mm_s", 10.0)),
            points_mm=tuple(tuple(p) for p in points),
            dwell_s=float(get("dwell_s", 2.0)),
            knot_dt_s=float(get("knot_dt_s", 0.05)),
            deposition=dep,
        )
    except ValueError as e:  # DepositionModel's checks
        raise ConfigError(f"{e}; see 'espin plan --help'") from None


def problem_from_args(args, robot) -> SweepProblem:
    """The SweepProblem for ``robot``: rounded to the rig's tick maps and capped at its bend rate
    when ``args.rig`` names a rig.toml (checked against the robot), else the nominal maps."""
    path = getattr(args, "rig", None)
    if not path:
        return SweepProblem(robot)
    from hw.rig import load_rig  # the rig file format lives with the hardware code

    rig = load_rig(path)
    rig.check_robot(robot)
    return SweepProblem(robot, rig.tick_maps(robot), max_bend_rate_rad_s=rig.max_bend_rate_rad_s)


def bench_certificate(problem: SweepProblem, result: SweepResult) -> dict:
    """Check every limit again on the held (whole-tick) knots; certificate or InfeasibleError."""
    from planner.problems.sweep import limit_violations

    # Recompute the bends from the integer ticks the plan carries: what the servos will hold.
    held = np.column_stack([problem.tick_maps[i].to_bend(result.ticks[:, i]) for i in range(2)])
    bad = limit_violations(result.t_s, held, problem.limits, result.settings.start_theta_rad)
    if bad:
        raise InfeasibleError(f"the rounded sweep breaks a limit ({bad[0]}); lower --speed-mm-s or raise --knot-dt-s",
                              reason="limits")
    return {"ok": True, "checker": "bench-limits", "min_clearance_mm": None, "samples": int(len(result.t_s))}


def build_plan(robot, problem: SweepProblem, result: SweepResult) -> Plan:
    """The espin.plan/1 Plan of a bench sweep (certified by :func:`bench_certificate`)."""
    s = result.settings
    e = s.ellipse
    target = {
        "kind": "bench_ellipse", "mode": s.mode, "a_mm": e.a_mm, "b_mm": e.b_mm,
        "centre_mm": [e.centre_u_mm, e.centre_v_mm], "rotation_rad": e.rotation_rad,
        "loops": s.loops, "speed_mm_s": s.speed_mm_s,
        "cone_half_angle_rad": s.deposition.cone_half_angle_rad,
        "mass_rate_g_s": s.deposition.mass_rate_g_s,
    }
    if s.mode == "points":
        target.update(points_mm=[list(p) for p in s.points_mm], dwell_s=s.dwell_s)
    return Plan(
        robot=robot_block(robot), target=target, segments=[sweep_segment(result)],
        certificate=bench_certificate(problem, result), metrics=dict(result.metrics),
        solver=dict(result.solver), bench={"standoff_mm": s.standoff_mm},
        calibration={"section1": problem.tick_maps[0].to_dict(), "section2": problem.tick_maps[1].to_dict()},
    )


def run_bench(args) -> int:
    """``espin plan --bench``: solve the sweep, certify the whole-tick knots against every limit,
    write ``plan.json``, the figures and ``summary.json`` into ``args.out`` (default results/plan/)
    and print the result (one JSON object with ``--json``)."""
    robot = robot_from_args(args)
    settings = settings_from_args(args)
    problem = problem_from_args(args, robot)
    result = problem.solve(settings)
    plan = build_plan(robot, problem, result)  # raises before anything is written if a limit breaks

    out = Path(getattr(args, "out", None) or DEFAULT_OUT)
    figs = {}
    if not getattr(args, "no_figures", False):
        from planner.figures import (
            sweep as sweep_figures,  # plotting only here, at the reporting edge
        )

        figs = {
            "deposition": str(sweep_figures.deposition_figure(result, out / "sweep_deposition.png")),
            "timeseries": str(sweep_figures.timeseries_figure(result, out / "sweep_timeseries.png")),
        }
    plan_path = save_plan(plan, out / "plan.json")
    summary = {"plan_path": str(plan_path), "certificate": plan.certificate, "metrics": plan.metrics,
               "solver": plan.solver, "target": plan.target, "bench": plan.bench, "figures": figs}
    atomic_write_json(out / "summary.json", summary)
    if getattr(args, "json", False):
        print_json({k: summary[k] for k in ("plan_path", "certificate", "metrics", "solver")})
    else:
        m = plan.metrics
        lines = [f"bench sweep ({settings.mode}) planned: {plan_path}",
                 f"  duration {m['duration_s']:.1f} s, {m['knots']} knots, solver {plan.solver['status']} "
                 f"in {plan.solver['iterations']} iterations, {plan.solver['time_s']:.2f} s"]
        if m["tracking_rms_mm"] is not None:
            lines.append(f"  tracking RMS {m['tracking_rms_mm']:.2f} mm, max {m['tracking_max_mm']:.2f} mm "
                         f"(whole-tick limit {m['tracking_limit_rms_mm']:.2f} mm; 1 tick = {m['tick_footprint_mm']:.2f} mm)")
        lines.append(f"  coverage {m['coverage']:.2f}, uniformity CV {m['uniformity_cv']:.2f}, overspray {m['overspray']:.2f}, "
                     f"max bend rate {m['max_bend_rate_deg_s']:.1f} deg/s")
        if figs:
            lines.append(f"  figures: {figs['deposition']}, {figs['timeseries']}")
        print("\n".join(lines))
    return 0
