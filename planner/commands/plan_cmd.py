"""``espin plan``: the main job. Insertion (and the sweep after it) in a phantom, or ``--bench``."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from planner.commands.common import add_command, add_robot_option, print_json, robot_from_args

DEFAULT_OUT = Path("results/plan")
DEFAULT_TARGET = "RMB"
DEFAULT_PATCH_MM = (1.0, 0.75)
"""Semi-axes of the wall patch the jet sweeps after the insertion: small, because the airway wall
curves away from its tangent plane within a few millimetres (2 x 1.5 mm already failed on most
shipped phantoms in the batch; the jet spot, ~1 mm wide at these flight lengths, covers the rest)."""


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
        from planner.commands.sweep_opts import add_sweep_arguments
    except ImportError:  # pragma: no cover - the sweep part of espin is always shipped
        pass
    else:
        add_sweep_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    if getattr(args, "bench", False):
        from planner.commands.sweep_opts import run_bench

        if args.phantom or args.target:
            from planner.errors import ConfigError

            raise ConfigError("--bench plans the sweep on the bench fixture: drop --phantom/--target, or drop --bench")
        if args.out is None:
            args.out = str(DEFAULT_OUT)
        return run_bench(args)
    return run_phantom(args)


def insertion_settings_from_args(args):
    from planner.insertion import InsertionSettings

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
    from planner.atomic import atomic_write_json
    from planner.insertion_plan import InsertionPlanner
    from planner.phantom import DEFAULT_PHANTOM, load_phantom
    from planner.plan import Plan, robot_block, save_plan
    from planner.targets import resolve_target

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
    segments = [result.segment]
    metrics = {"insertion": result.metrics}
    solver = {"insertion": result.solver}
    certificate = dict(result.certificate)
    sweep = None
    if not args.no_sweep:
        _progress(args, "planning the sweep over the wall patch ...")
        sweep, patch = plan_phantom_sweep(args, robot, phantom, planner, result, target)
        segments.append(sweep_segment(sweep))
        metrics["sweep"] = sweep.metrics
        solver["sweep"] = dict(sweep.result.solver)
        certificate = combine_certificates(certificate, sweep.certificate)
    plan = Plan(
        robot=robot_block(robot),
        target={**target.to_dict(), **({"patch": patch_dict(patch)} if sweep is not None else {})},
        segments=segments,
        certificate=certificate,
        metrics={**result.metrics, **({f"sweep_{k}": v for k, v in sweep.metrics.items()} if sweep else {}),
                 **(sweep_contract_metrics(sweep) if sweep else {}), "by_segment": metrics,
                 "min_clearance_mm": certificate["min_clearance_mm"]},
        solver={**result.solver, "by_segment": solver},
        phantom={"path": str(phantom.path), "sha256": phantom.sha256, "units": phantom.units,
                 "entry2phantom": planner.entry2phantom.ravel().tolist()},
        calibration=_calibration(robot),
    )
    out = Path(args.out) if args.out else DEFAULT_OUT
    plan_path = save_plan(plan, out / "plan.json")
    figures = {}
    if not args.no_figures:
        from planner import insertion_figures

        figures["insertion"] = str(insertion_figures.insertion_figure(phantom, planner.kin, result.segment, target,
                                                                        out / "insertion.png", certificate=certificate))
        figures["bends"] = str(insertion_figures.bends_figure(result.segment, out / "insertion_bends.png"))
        if sweep is not None:
            from planner import sweep_figures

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


def _calibration(robot) -> dict:
    from planner.actuation import default_tick_maps

    a, b = default_tick_maps(robot)
    return {"section1": a.to_dict(), "section2": b.to_dict()}


def aim_at_patch(phantom, target, name: str):
    """The target with its final needle direction pointed at the sidecar wall patch ``name``."""
    import numpy as np

    from planner.errors import ConfigError

    if name not in (phantom.targets or {}):
        raise ConfigError(f"--patch {name!r} is not a sidecar target of {phantom.path.name}; known: "
                          f"{', '.join(sorted(phantom.targets or {})) or 'none'}; or use --patch auto")
    wall = np.asarray(phantom.targets[name]["point_mm"], float)
    d = wall - target.point_mm
    from dataclasses import replace

    return replace(target, direction=d / np.linalg.norm(d), patch=phantom.targets[name])


def auto_patch(phantom, tip_mm, tip_dir, a_mm: float, b_mm: float):
    """The wall patch where the needle points: the first wall hit of the jet's ray, its normal the
    wall's, turned into the lumen."""
    import numpy as np

    from planner.errors import InfeasibleError
    from planner.sweep import WallPatch

    loc, _, tri = phantom.wall.ray.intersects_location([tip_mm], [tip_dir], multiple_hits=False)
    if len(loc) == 0:
        raise InfeasibleError("the needle points out of the airway at the end of the insertion: no wall ahead to "
                              "spin onto; pick --patch NAME from the sidecar or another --target", reason="jet_misses")
    n = -np.asarray(phantom.wall.face_normals[tri[0]], float)  # outward surface: inward is minus
    return WallPatch(tuple(loc[0]), tuple(n / np.linalg.norm(n)), a_mm, b_mm)


def plan_phantom_sweep(args, robot, phantom, planner, result, target):
    """Sweep the jet over a wall patch from the insertion's final pose (certified)."""
    import numpy as np

    from planner.commands.sweep_opts import settings_from_args
    from planner.errors import EspinError
    from planner.sweep import WallPatch, plan_sweep_in_phantom

    k = result.segment.knots
    q_end = np.array([k["depth_mm"][-1], k["roll_rad"][-1], k["theta1_rad"][-1], k["theta2_rad"][-1]])
    a, b = args.ellipse if getattr(args, "ellipse", None) else DEFAULT_PATCH_MM
    if args.patch == "auto":
        tip = k["tip_mm"][-1]
        B = k["base2phantom"][-1]
        d = B[:3, :3] @ planner.kin.tip(q_end[2], q_end[3])[1]
        patch = auto_patch(phantom, tip, d, a, b)
    else:
        patch = WallPatch.from_target(phantom, args.patch, a, b)
    settings = settings_from_args(args)
    try:
        sweep = plan_sweep_in_phantom(robot, phantom, planner.entry2phantom, q_end, patch, settings,
                                      margin_mm=planner.settings.margin_mm, collision_model=planner.collision)
    except EspinError as e:
        e.args = (f"the insertion to {target.name} is certified, but the sweep failed: {e}; "
                  f"use --no-sweep to keep the insertion alone",)
        raise
    return sweep, patch


def sweep_segment(sweep):
    from planner.plan import Segment

    return Segment("sweep", sweep.segment_knots())


def patch_dict(patch) -> dict:
    return {"centre_mm": list(patch.centre_mm), "normal": list(patch.normal), "a_mm": patch.a_mm, "b_mm": patch.b_mm}


def sweep_contract_metrics(sweep) -> dict:
    """The sweep metrics under their contract names (coverage, uniformity_cv, ...)."""
    keys = ("tracking_rms_mm", "tracking_max_mm", "coverage", "uniformity_cv", "overspray", "duration_s",
            "max_bend_rate_deg_s", "tick_footprint_mm")
    out = {k: sweep.metrics.get(k) for k in keys if k in sweep.metrics}
    if "duration_s" in out:
        out["sweep_duration_s"] = out.pop("duration_s")
    return out


def combine_certificates(a: dict, b: dict) -> dict:
    """One certificate for the whole plan: ok only if every segment's is."""
    vals = [c["min_clearance_mm"] for c in (a, b) if c.get("min_clearance_mm") is not None]
    return {**a, "ok": bool(a["ok"] and b["ok"]), "min_clearance_mm": min(vals) if vals else None,
            "samples": int(a.get("samples", 0)) + int(b.get("samples", 0)),
            "by_segment": {"insertion": a, "sweep": b}}
