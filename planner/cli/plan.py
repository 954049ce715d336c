"""``espin plan``: the main job. Insertion (and the sweep after it) in a phantom, or ``--bench``."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from planner.cli.common import add_command, add_robot_option, print_json, robot_from_args
from planner.planning.assemble import DEFAULT_PATCH_MM

DEFAULT_OUT = Path("results/plan")
DEFAULT_TARGET = "RMB"


def register(sub) -> None:
    p = add_command(
        sub, "plan",
        "plan a certified insertion to a target in a phantom (or a bench sweep) and write the plan file",
        "espin plan                                  # default phantom, target RMB\n"
        "  espin plan --phantom airway.stl --target LMB@0.8 --margin-mm 0.5\n"
        "  espin plan --bench --mode trace --ellipse 40,25",
    )
    p.add_argument("--phantom", metavar="MESH", default=None,
                   help="airway mesh (STL/OBJ/PLY/OFF/VTK/VTP, optional NAME.json sidecar); default phantoms/default.stl")
    p.add_argument("--target", metavar="T", default=None,
                   help="branch name (RMB), branch@fraction (RMB@0.8), sidecar target, or X,Y,Z in mm (default RMB)")
    p.add_argument("--margin-mm", metavar="MM", type=float, default=None, help="least clearance of every body part, mm (default 0.3)")
    p.add_argument("--fixed-roll-deg", metavar="DEG", type=float, default=None, help="hold the tube's roll at this angle, deg (default: optimised)")
    p.add_argument("--knots", metavar="N", type=int, default=None, help="optimiser knots along the insertion (default 24)")
    p.add_argument("--out", metavar="DIR", default=None, help=f"where plan.json, figures and summary.json go (default {DEFAULT_OUT}/)")
    p.add_argument("--patch", metavar="NAME|auto", default="auto",
                   help="wall patch the jet sweeps after the insertion: a sidecar target name, or 'auto' (default) = "
                        "where the needle points at the end of the insertion; its size is --ellipse (default 2,1.5 "
                        "in a phantom: 1,0.75)")
    p.add_argument("--no-sweep", action="store_true", help="plan the insertion alone")
    p.add_argument("--no-figures", action="store_true", help="skip the figures (faster)")
    p.add_argument("--json", action="store_true", help="print one JSON object: plan_path, certificate, metrics, solver (or error)")
    add_robot_option(p)
    try:
        from planner.cli.sweep_options import add_sweep_arguments
    except ImportError:  # pragma: no cover - the sweep part of espin is always shipped
        pass
    else:
        add_sweep_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if getattr(args, "bench", False):
        from planner.cli.sweep_options import run_bench

        if args.phantom or args.target:
            from planner.core.errors import ConfigError

            raise ConfigError("--bench plans the sweep on the bench fixture: drop --phantom/--target, or drop --bench")
        if args.out is None:
            args.out = str(DEFAULT_OUT)
        return run_bench(args)
    return run_phantom(args)


def insertion_settings_from_args(args):
    from planner.problems.insertion import InsertionSettings

    kw = {}
    if args.margin_mm is not None:
        kw["margin_mm"] = args.margin_mm
        kw["comfort_mm"] = max(InsertionSettings().comfort_mm, args.margin_mm + 0.5)
    if args.fixed_roll_deg is not None:
        kw["fixed_roll_rad"] = math.radians(args.fixed_roll_deg)
    if args.knots is not None:
        kw["knots"] = args.knots
    return InsertionSettings(**kw)


def _progress(args, text: str) -> None:
    if not args.json:
        print(text, file=sys.stderr, flush=True)


def run_phantom(args) -> int:
    from planner.core.atomic import atomic_write_json
    from planner.plan import save_plan
    from planner.planning.assemble import assemble_plan
    from planner.planning.insertion import InsertionPlanner
    from planner.world.phantom import DEFAULT_PHANTOM, load_phantom
    from planner.world.targets import resolve_target

    t_start = time.perf_counter()
    robot = robot_from_args(args)
    settings = insertion_settings_from_args(args)
    phantom_path = Path(args.phantom) if args.phantom else DEFAULT_PHANTOM
    _progress(args, f"loading {phantom_path} ...")
    phantom = load_phantom(phantom_path)
    for w in phantom.warnings:
        _progress(args, f"note: {w}")
    target = resolve_target(phantom, args.target or DEFAULT_TARGET)
    if not args.no_sweep and args.patch != "auto":
        target = aim_at_patch(phantom, target, args.patch)
    _progress(args, f"preparing the collision model and the optimiser for {phantom_path.name} ...")
    planner = InsertionPlanner(phantom, robot, settings, routes=[(target.route_points_mm, target.route_radius_mm)])
    _progress(args, f"planning the insertion to {target.name} ...")
    result = planner.plan(target)
    sweep = patch = None
    if not args.no_sweep:
        _progress(args, "planning the sweep over the wall patch ...")
        sweep, patch = plan_phantom_sweep(args, robot, phantom, planner, result, target)
    plan = assemble_plan(robot, phantom, planner, target, result, sweep, patch)
    certificate = plan.certificate
    out = Path(args.out) if args.out else DEFAULT_OUT
    plan_path = save_plan(plan, out / "plan.json")
    figures = {}
    if not args.no_figures:
        from planner.figures import insertion as insertion_figures

        figures["insertion"] = str(insertion_figures.insertion_figure(phantom, planner.kin, result.segment, target,
                                                                        out / "insertion.png", certificate=certificate))
        figures["bends"] = str(insertion_figures.bends_figure(result.segment, out / "insertion_bends.png"))
        if sweep is not None:
            from planner.figures import sweep as sweep_figures

            figures["deposition"] = str(sweep_figures.deposition_figure(sweep.result, out / "sweep_deposition.png"))
            figures["sweep_timeseries"] = str(sweep_figures.timeseries_figure(sweep.result, out / "sweep_timeseries.png"))
    summary = {"plan_path": str(plan_path), "certificate": plan.certificate, "metrics": plan.metrics,
               "solver": plan.solver, "target": plan.target, "phantom": plan.phantom, "figures": figures,
               "prepare_time_s": planner.prepare_time_s, "wall_time_s": time.perf_counter() - t_start}
    atomic_write_json(out / "summary.json", summary)
    if args.json:
        print_json({k: summary[k] for k in ("plan_path", "certificate", "metrics", "solver")})
        return 0
    m = result.metrics
    print(f"planned {target.name} in {phantom_path.name}: {plan_path}")
    print(f"  certified: min clearance {certificate['min_clearance_mm']:.2f} mm ({m['min_clearance_part']}) "
          f"over {certificate['samples']} configurations (exact FCL)")
    print(f"  tube end at depth {m['depth_mm']:.1f} mm, roll {m['roll_deg']:.1f}°, largest bend {m['max_bend_deg']:.1f}°, "
          f"needle {m['tip_error_mm']:.2f} mm from the goal, {m['tip_angle_to_branch_deg']:.0f}° off the branch axis")
    print(f"  {m['knots']} knots, {m['duration_s']:.0f} s of pushing; solved in {result.solver['time_s']:.2f} s "
          f"({result.solver['iterations']} IPOPT iterations), preparation {planner.prepare_time_s:.1f} s")
    if sweep is not None:
        sm = sweep.metrics
        print(f"  sweep over a {patch.a_mm:g} x {patch.b_mm:g} mm wall patch: coverage {sm['coverage']:.2f}, "
              f"uniformity CV {sm['uniformity_cv']:.2f}, overspray {sm['overspray']:.2f}, {sm['duration_s']:.1f} s, "
              f"body clearance {sm['min_clearance_mm']:.2f} mm")
    if figures:
        print(f"  figures: {', '.join(figures.values())}")
    return 0


def aim_at_patch(phantom, target, name: str):
    """The target with its final needle direction pointed at the sidecar wall patch ``name``."""
    import numpy as np

    from planner.core.errors import ConfigError

    if name not in (phantom.targets or {}):
        raise ConfigError(f"--patch {name!r} is not a sidecar target of {phantom.path.name}; known: "
                          f"{', '.join(sorted(phantom.targets or {})) or 'none'}; or use --patch auto")
    wall = np.asarray(phantom.targets[name]["point_mm"], float)
    d = wall - target.point_mm
    from dataclasses import replace

    return replace(target, direction=d / np.linalg.norm(d), patch=phantom.targets[name])


def plan_phantom_sweep(args, robot, phantom, planner, result, target):
    """Sweep the jet over a wall patch from the insertion's final pose (certified)."""

    from planner.cli.sweep_options import settings_from_args
    from planner.core.errors import EspinError
    from planner.planning.assemble import auto_patch, sweep_after
    from planner.problems.sweep import WallPatch

    a, b = args.ellipse if getattr(args, "ellipse", None) else DEFAULT_PATCH_MM
    if args.patch == "auto":
        patch = auto_patch(phantom, planner, result.segment, a, b)
    else:
        patch = WallPatch.from_target(phantom, args.patch, a, b)
    try:
        sweep = sweep_after(robot, phantom, planner, result, patch, settings_from_args(args))
    except EspinError as e:
        e.args = (f"the insertion to {target.name} is certified, but the sweep failed: {e}; "
                  f"use --no-sweep to keep the insertion alone",)
        raise
    return sweep, patch
