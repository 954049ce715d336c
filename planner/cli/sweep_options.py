"""The sweep options of ``espin plan`` (used by ``--bench`` and by the sweep after an insertion).

``planner/cli/plan.py`` calls :func:`add_sweep_arguments` on its parser, then
:func:`settings_from_args` and :func:`problem_from_args`. Options are in mm, degrees and seconds
(the unit is in every name); inside everything is mm and rad.

Example::

    espin plan --bench --mode trace --ellipse 40,25
    espin plan --bench --mode fill --ellipse 40,25 --json
    espin plan --bench --mode points --points "0,0;20,10;-15,-5" --dwell-s 3
"""

from __future__ import annotations

import argparse
import math

from hw.rig.rig import load_rig  # the rig file format lives with the hardware code
from planner.cli.common import finite_float
from planner.core.errors import ConfigError
from planner.model.deposition import DepositionModel
from planner.problems.sweep import MODES, Ellipse, SweepSettings
from planner.problems.sweep_problem import SweepProblem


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
    g.add_argument("--ellipse-rotation-deg", metavar="DEG", type=finite_float, default=None,
                   help="rotation of the a axis from +u towards +v, deg (default 0)")
    g.add_argument("--standoff-mm", metavar="MM", type=finite_float, default=None,
                   help="distance from the straight needle tip to the target plane, mm (default 120, the paper's 12 cm)")
    g.add_argument("--mode", choices=MODES, default=None,
                   help="trace: follow the boundary; fill: optimise the deposit inside; points: visit --points (default trace)")
    g.add_argument("--loops", metavar="N", type=int, default=None,
                   help="trace: times round the ellipse; fill: passes over it (default 1)")
    g.add_argument("--speed-mm-s", metavar="MM_S", type=finite_float, default=None,
                   help="footprint speed on the plane, mm/s (trace: along the boundary; points: between "
                        "targets; fill: the largest allowed) (default 10)")
    g.add_argument("--points", metavar="U,V;U,V...", type=_points_arg, default=None,
                   help="points mode: targets on the plane in mm, visited in order, e.g. '0,0;20,10;-15,-5'")
    g.add_argument("--dwell-s", metavar="S", type=finite_float, default=None,
                   help="points mode: time on each target, s (default 2)")
    g.add_argument("--knot-dt-s", metavar="S", type=finite_float, default=None,
                   help="largest time between plan knots for trace and points, s (default 0.05)")
    g.add_argument("--cone-half-angle-deg", metavar="DEG", type=finite_float, default=None,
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
    except ConfigError as e:  # DepositionModel's checks: say where the options are explained
        raise ConfigError(f"{e}; see 'espin plan --help'") from None


def problem_from_args(args, robot) -> SweepProblem:
    """The SweepProblem for ``robot``: rounded to the rig's tick maps and capped at its bend rate
    when ``args.rig`` names a rig.toml (checked against the robot), else the nominal maps."""
    path = getattr(args, "rig", None)
    if not path:
        return SweepProblem(robot)
    rig = load_rig(path)
    rig.check_robot(robot)
    return SweepProblem(robot, rig.tick_maps(robot), max_bend_rate_rad_s=rig.max_bend_rate_rad_s)
