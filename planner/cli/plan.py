"""``espin plan``: the main job. An insertion to a target in a phantom and the sweep after it (the
one pipeline of planner.planning.pipeline, as ``espin batch``), or ``--bench``: the sweep alone
at the paper's bench set-up. Writes plan.json, summary.json and the figures under --out (the
figures after the plan is saved; --no-figures skips them, the fast path for scripts)."""

from __future__ import annotations

import math
import os
import sys
import time
from pathlib import Path

from planner.cli.common import add_robot_option, finite_float, print_json, robot_from_args
from planner.cli.lesion_options import add_lesion_arguments, route_lines, route_settings_from_args
from planner.cli.sweep_options import add_sweep_arguments, problem_from_args, settings_from_args
from planner.core.atomic import atomic_write_json
from planner.core.errors import ConfigError, SweepLeftOut
from planner.core.out_folder import OutputFolder
from planner.model.tube_tilt import tilt_instruction
from planner.plan import save_plan
from planner.planning.bench import plan_bench
from planner.planning.lesion_route import plan_lesion
from planner.planning.phantom_sweep import DEFAULT_PATCH_MM
from planner.planning.pipeline import (
    SWEEP_SECTIONS_REASON,
    PhantomPlanner,
    PlanSettings,
    aim_at_patch,
    insertion_settings,
)
from planner.world.airway.plausibility import (
    ImplausibleTreeError,
    Verdict,
    assess,
    check_target,
    refusal,
)
from planner.world.lesion import read_lesion
from planner.world.mesh.entry import parse_entry
from planner.world.mesh.readers import formats_help
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom
from planner.world.targets import resolve_target, target_name_warnings

EXAMPLE = ("espin plan                                  # default phantom, target RMB\n"
           "  espin plan --phantom airway.stl --target LMB@0.8 --margin-mm 0.5\n"
           "  espin plan --bench --mode trace --ellipse 40,25")
DEFAULT_OUT = Path("results/plan")
DEFAULT_TARGET = "RMB"


def add_arguments(p) -> None:
    p.add_argument("--phantom", metavar="MESH", default=None,
                   help=f"airway mesh or label map ({formats_help()}), optional NAME.json sidecar; "
                        "default phantoms/default.stl")
    p.add_argument("--target", metavar="T", default=None,
                   help="branch name (RMB), branch@fraction (RMB@0.8), sidecar target, or X,Y,Z in mm (default RMB; "
                        "where there is none, the first target phantom info suggests)")
    p.add_argument("--entry", metavar="X,Y,Z[:AX,AY,AZ]", default=None,
                   help="where the robot enters, mm (the centre of the trachea's end) and optionally the direction "
                        "into the trachea; overrides the detected entry and the sidecar's")
    p.add_argument("--margin-mm", metavar="MM", type=finite_float, default=None, help="least clearance of every body part, mm (default 0.3)")
    p.add_argument("--fixed-roll-deg", metavar="DEG", type=finite_float, default=None, help="hold the tube's roll at this angle, deg (default: optimised)")
    p.add_argument("--knots", metavar="N", type=int, default=None, help="optimiser knots along the insertion (default 24)")
    p.add_argument("--tube-tilt-deg", metavar="DEG", type=finite_float, default=0.0,
                   help="let the rigid tube pivot about the entry point by up to DEG degrees (default 0: on the entry "
                        "axis); the plan says how to set the tilt, by hand, before pushing")
    p.add_argument("--out", metavar="DIR", default=None,
                   help=f"where plan.json, summary.json and any figures go (default {DEFAULT_OUT}/)")
    p.add_argument("--patch", metavar="NAME|auto", default="auto",
                   help="wall patch the jet sweeps after the insertion: a sidecar target name, or 'auto' (default) = "
                        "where the needle points at the end of the insertion; its semi-axes are --ellipse (default in a "
                        "phantom: the jet's spot radius where it lands)")
    p.add_argument("--no-sweep", action="store_true", help="plan the insertion alone")
    figures = p.add_mutually_exclusive_group()
    figures.add_argument("--figures", action="store_true",
                         help="draw the figures (the default: insertion.png, insertion_bends.png, "
                              "sweep_deposition.png, sweep_timeseries.png); for the plan in 3D: espin view PLAN")
    figures.add_argument("--no-figures", action="store_true",
                         help="draw no figures (about a second faster: the plan and summary only)")
    p.add_argument("--json", action="store_true", help="print one JSON object: plan_path, certificate, metrics, solver (or error)")
    add_robot_option(p)
    add_sweep_arguments(p)
    add_lesion_arguments(p)


PLAN_OUTPUTS = ("plan.json", "summary.json", "insertion.png", "insertion_bends.png", "sweep_deposition.png",
                "sweep_timeseries.png", "lesion.png")
"""Every file ``espin plan`` writes into --out (each run writes the folder whole: only its own files)."""


def output_folder(args) -> OutputFolder:
    """--out (default results/plan/) as the folder one run writes whole (ConfigError now if it cannot be)."""
    return OutputFolder(Path(getattr(args, "out", None) or DEFAULT_OUT), PLAN_OUTPUTS)


def run(args) -> int:
    folder = output_folder(args)  # a bad --out is refused before any work
    if args.bench:
        if args.phantom or args.target:
            raise ConfigError("--bench plans the sweep on the bench fixture: drop --phantom/--target, or drop --bench")
        return run_bench(args, folder)
    return run_phantom(args, folder)


def wants_figures(args) -> bool:
    """Figures are drawn unless --no-figures says not to."""
    return not getattr(args, "no_figures", False)


def plan_settings_from_args(args) -> PlanSettings:
    """The pipeline's settings from ``espin plan``'s options (defaults: the shipped ones)."""
    insertion = insertion_settings(
        args.margin_mm, getattr(args, "tube_tilt_deg", 0.0) or 0.0,
        **({} if args.fixed_roll_deg is None else {"fixed_roll_rad": math.radians(args.fixed_roll_deg)}),
        **({} if args.knots is None else {"knots": args.knots}))
    a, b = args.ellipse if args.ellipse else DEFAULT_PATCH_MM
    return PlanSettings(insertion=insertion, sweep=None if args.no_sweep else settings_from_args(args),
                        patch_a_mm=a, patch_b_mm=b, patch=args.patch)


def _progress(args, text: str) -> None:
    """What espin is doing, for a person watching a terminal (scripts and --json see none of it)."""
    if not args.json and sys.stderr.isatty():
        print(text, file=sys.stderr, flush=True)


def _note(args, text: str) -> None:
    """Something the user should know about the input (a repaired mesh, an implausible trachea):
    always on stderr, except with --json (where it is in the output)."""
    if not args.json:
        print(f"espin plan: note: {text}", file=sys.stderr, flush=True)


def run_phantom(args, folder: OutputFolder | None = None) -> int:
    t_start = time.perf_counter()
    robot = robot_from_args(args)
    settings = plan_settings_from_args(args)
    phantom_path = Path(args.phantom) if args.phantom else DEFAULT_PHANTOM
    _progress(args, f"loading {phantom_path} ...")
    phantom = load_phantom(phantom_path, entry=parse_entry(args.entry) if args.entry else None)
    for w in phantom.warnings + phantom.tree.warnings:
        _note(args, w)
    verdict = gate_tree(args, phantom)
    if getattr(args, "lesion", None):
        return run_lesion(args, folder, phantom, robot, settings, t_start)
    goal = resolve_target(phantom, args.target or default_target(phantom, robot, args))
    check_target(phantom.tree, verdict, goal.branch, goal.spec, goal.point_mm)
    for w in target_name_warnings(phantom, goal):  # a low-confidence name is never planned to silently
        _note(args, w)
    if settings.sweep is not None and settings.patch != "auto":
        goal = aim_at_patch(phantom, goal, settings.patch)
    t_loaded = time.perf_counter()
    _progress(args, f"preparing the collision model and the optimiser for {phantom_path.name} ...")
    prepared = PhantomPlanner(phantom, robot, settings, [goal])
    _progress(args, f"planning the insertion to {goal.name} ...")
    done = prepared.plan(goal)
    folder = folder or output_folder(args)
    out = folder.path
    t_planned = time.perf_counter()
    with folder as staging:  # out is replaced whole when everything is written
        save_plan(done.plan, staging / "plan.json")
        plan_path = out / "plan.json"
        t_saved = time.perf_counter()
        figures = _phantom_figures(phantom, prepared, done, staging, out) if wants_figures(args) else {}
        timings = _timings(t_start, t_loaded, t_planned, t_saved, prepared, done)
        summary = {"plan_path": str(plan_path), "certificate": done.plan.certificate, "metrics": done.plan.metrics,
                   "solver": done.plan.solver, "target": done.plan.target, "phantom": done.plan.phantom,
                   "figures": figures, "prepare_time_s": prepared.prepare_time_s,
                   "wall_time_s": time.perf_counter() - t_start, "timings": timings}
        left_out = _sweep_left_out(done, goal)
        if left_out is not None:
            summary["sweep_error"] = {"reason": done.sweep_error.reason, "message": str(left_out)}
        atomic_write_json(staging / "summary.json", summary)
    if args.json:
        print_json({k: summary[k] for k in ("plan_path", "certificate", "metrics", "solver", "sweep_error", "timings")
                    if k in summary})
    else:
        _print_phantom_summary(done, phantom_path, plan_path, prepared.prepare_time_s, figures, timings)
    if left_out is not None:
        print(f"espin plan: {left_out}", file=sys.stderr)
        return left_out.exit_code
    return 0


def gate_tree(args, phantom) -> Verdict:
    """The plausibility gate's verdict on the phantom's tree; ImplausibleTreeError (exit 3, one
    line saying what is wrong and how to give --entry) when it is not anatomical and the entry was
    found by espin. An entry the user gave (--entry, a sidecar) is theirs: the verdict is a note."""
    verdict = assess(phantom.tree)
    if verdict.ok:
        return verdict
    if phantom.entry.source in ("option", "sidecar"):
        _note(args, f"the airway tree is {verdict.line()}; planning from the entry given ({phantom.entry.source})")
        return verdict
    raise ImplausibleTreeError(refusal(verdict, phantom.path.name, phantom.entry.origin_mm), tree=verdict.to_json())


def default_target(phantom, robot, args) -> str:
    """The target when --target is not given: the right main bronchus, else (a tree whose main
    bronchi could not be told apart) the first branch the robot fits; said on stderr."""
    tree = phantom.tree
    if DEFAULT_TARGET in tree.names():
        _progress(args, f"no --target given: planning to {DEFAULT_TARGET} (the right main bronchus)")
        return DEFAULT_TARGET
    suggested = tree.suggested_targets(robot_diameter_mm=robot.outer_diameter_mm)
    if not suggested:
        raise ConfigError(f"no --target given and {phantom.path.name} has no RMB and no branch a "
                          f"{robot.outer_diameter_mm:g} mm robot fits; give --target NAME or X,Y,Z (mm)")
    _progress(args, f"no --target given and no RMB in {phantom.path.name}: planning to {suggested[0]['name']}, "
                    "the first target phantom info suggests")
    return suggested[0]["name"]


def _sweep_left_out(done, goal) -> SweepLeftOut | None:
    """The one-line note (exit code 8) when the insertion to ``goal`` (the resolved target) is
    certified but its sweep was refused."""
    if done.sweep_error is None:
        return None
    if done.sweep_error.reason == SWEEP_SECTIONS_REASON:  # its own words say what to do
        return SweepLeftOut(f"the certified insertion to {goal.name} was written without a sweep: "
                            f"{done.sweep_error}")
    return SweepLeftOut(f"the certified insertion to {goal.name} was written without a sweep: "
                        f"{str(done.sweep_error).rstrip('.')} ({done.sweep_error.reason}); "
                        "try --patch NAME or a smaller --ellipse, or --no-sweep")


TIMING_LABELS = {"start_s": "start", "load_s": "load", "collision_s": "collision model", "sdf_s": "SDF",
                 "tube_free_s": "tube", "problem_s": "problem build", "final_pose_s": "final pose",
                 "nlp_s": "solve", "certify_s": "certify", "segment_s": "segment", "sweep_s": "sweep",
                 "assemble_s": "assemble", "write_s": "writing", "figures_s": "figures"}
"""The stages of ``espin plan`` in the order they run, and their names in the printed line."""


def _process_age_s() -> float | None:
    """Seconds since this process started (Linux /proc), or None where that is not known."""
    try:
        start_ticks = int(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return max(0.0, uptime - start_ticks / os.sysconf("SC_CLK_TCK"))
    except (OSError, ValueError, IndexError):
        return None


def _timings(t_start, t_loaded, t_planned, t_saved, prepared, done) -> dict:
    """Where the time of ``espin plan`` went, s, keyed as :data:`TIMING_LABELS` (``start_s``: the
    interpreter and the imports before the command ran; ``total_s`` the whole command)."""
    now = time.perf_counter()
    age = _process_age_s()
    t = {"start_s": None if age is None else max(0.0, age - (now - t_start)), "load_s": t_loaded - t_start,
         **prepared.prepare_timings, **done.timings, "write_s": t_saved - t_planned, "figures_s": now - t_saved}
    t["total_s"] = (t["start_s"] or 0.0) + (now - t_start)
    return t


def _phantom_figures(phantom, prepared, done, staging: Path, out: Path) -> dict:
    """Draw the figures into ``staging``; {name: path where they will be (in ``out``)}."""
    # matplotlib is imported only when figures are drawn (--no-figures scripts never pay for it)
    from planner.figures import insertion as insertion_figures
    from planner.figures import sweep as sweep_figures

    seg = done.insertion.segment
    plan_name = str(out / "plan.json")
    what = f"{Path(str(phantom.path)).name} to {done.target.name}; plan {plan_name}"
    insertion_figures.insertion_figure(phantom, prepared.insertion_planner.kin, seg, done.target,
                                       staging / "insertion.png", certificate=done.plan.certificate, plan_name=plan_name)
    insertion_figures.bends_figure(seg, staging / "insertion_bends.png", heading=f"Insertion bends: {what}")
    names = {"insertion": "insertion.png", "bends": "insertion_bends.png"}
    if done.sweep is not None:
        sweep_figures.deposition_figure(done.sweep.result, staging / "sweep_deposition.png",
                                        heading=f"Sweep on the wall: {what}")
        sweep_figures.timeseries_figure(done.sweep.result, staging / "sweep_timeseries.png",
                                        heading=f"Sweep bends: {what}")
        names |= {"deposition": "sweep_deposition.png", "sweep_timeseries": "sweep_timeseries.png"}
    return {k: str(out / v) for k, v in names.items()}


def _print_phantom_summary(done, phantom_path: Path, plan_path: Path, prepare_time_s: float, figures: dict,
                           timings: dict | None = None) -> None:
    certificate, result = done.plan.certificate, done.insertion
    m = result.metrics
    print(f"planned {done.target.name} in {phantom_path.name}: {plan_path}")
    print(f"  certified: min clearance {certificate['min_clearance_mm']:.2f} mm ({m['min_clearance_part']}) "
          f"over {certificate['samples']} configurations (exact FCL)")
    print(f"  tube end at depth {m['depth_mm']:.1f} mm, roll {m['roll_deg']:.1f}°, largest bend {m['max_bend_deg']:.1f}°, "
          f"needle {m['tip_error_mm']:.2f} mm from the goal, {m['tip_angle_to_branch_deg']:.0f}° off the branch axis")
    print(f"  {m['knots']} knots, {m['duration_s']:.0f} s of pushing; solved in {result.solver['time_s']:.2f} s "
          f"({result.solver['iterations']} solver iterations), preparation {prepare_time_s:.1f} s")
    if "tube_tilt_deg" in m:
        print(f"  tube tilt (limit {m['tube_tilt_limit_deg']:g}°): {tilt_instruction(done.plan)}")
    if done.sweep is not None:
        sm, patch = done.sweep.metrics, done.patch
        print(f"  sweep over a {2 * patch.a_mm:.2g} x {2 * patch.b_mm:.2g} mm wall patch (full axes): coverage {sm['coverage']:.2f}, "
              f"uniformity CV {sm['uniformity_cv']:.2f}, overspray {sm['overspray']:.2f}, {sm['duration_s']:.1f} s, "
              f"body clearance {sm['min_clearance_mm']:.2f} mm")
    if figures:
        print(f"  figures: {', '.join(figures.values())}")
    else:
        print(f"  figures: none (--no-figures); the plan in 3D: espin view {plan_path}")
    if timings:
        parts = [f"{TIMING_LABELS[k]} {timings[k]:.2f}" for k in TIMING_LABELS if timings.get(k) is not None]
        print(f"  time {timings['total_s']:.1f} s: {', '.join(parts)}")


def run_bench(args, folder: OutputFolder | None = None) -> int:
    """``espin plan --bench``: solve the sweep, certify the whole-tick knots against every limit,
    write ``plan.json``, the figures and ``summary.json`` into ``args.out`` (default results/plan/,
    replaced whole) and print the result (one JSON object with ``--json``)."""
    folder = folder or output_folder(args)
    robot = robot_from_args(args)
    settings = settings_from_args(args)
    plan, result = plan_bench(robot, settings, problem_from_args(args, robot))  # raises before writing
    out = folder.path
    figs = {}
    with folder as staging:
        if wants_figures(args):
            # matplotlib is imported only when figures are drawn
            from planner.figures import sweep as sweep_figures

            e = settings.ellipse
            what = (f"bench sweep ({settings.mode}, {2 * e.a_mm:g} x {2 * e.b_mm:g} mm ellipse, "
                    f"{settings.standoff_mm:g} mm ahead); plan {out / 'plan.json'}")
            sweep_figures.deposition_figure(result, staging / "sweep_deposition.png", heading=what)
            sweep_figures.timeseries_figure(result, staging / "sweep_timeseries.png", heading=what)
            figs = {"deposition": str(out / "sweep_deposition.png"), "timeseries": str(out / "sweep_timeseries.png")}
        save_plan(plan, staging / "plan.json")
        plan_path = out / "plan.json"
        summary = {"plan_path": str(plan_path), "certificate": plan.certificate, "metrics": plan.metrics,
                   "solver": plan.solver, "target": plan.target, "bench": plan.bench, "figures": figs}
        atomic_write_json(staging / "summary.json", summary)
    if getattr(args, "json", False):
        print_json({k: summary[k] for k in ("plan_path", "certificate", "metrics", "solver")})
    else:
        _print_bench_summary(plan, settings.mode, plan_path, figs)
    return 0


def _print_bench_summary(plan, mode: str, plan_path: Path, figs: dict) -> None:
    m = plan.metrics
    lines = [f"bench sweep ({mode}) planned: {plan_path}",
             f"  duration {m['duration_s']:.1f} s, {m['knots']} knots, solver {plan.solver['status']} "
             f"in {plan.solver['iterations']} iterations, {plan.solver['time_s']:.2f} s"]
    if m["tracking_rms_mm"] is not None:
        lines.append(f"  tracking RMS {m['tracking_rms_mm']:.2f} mm, max {m['tracking_max_mm']:.2f} mm "
                     f"(whole-tick limit {m['tracking_limit_rms_mm']:.2f} mm; 1 tick = {m['tick_footprint_mm']:.2f} mm)")
    lines.append(f"  coverage {m['coverage']:.2f}, uniformity CV {m['uniformity_cv']:.2f}, overspray {m['overspray']:.2f}, "
                 f"max bend rate {m['max_bend_rate_deg_s']:.1f} deg/s")
    if figs:
        lines.append(f"  figures: {figs['deposition']}, {figs['timeseries']}")
    else:
        lines.append("  figures: none (--no-figures)")
    print("\n".join(lines))


def run_lesion(args, folder: OutputFolder | None, phantom, robot, settings: PlanSettings, t_start: float) -> int:
    """``espin plan --lesion``: the certified plan to the bronchus that ends closest to the lesion
    (planner.planning.lesion_route), written and printed as ``run_phantom`` does, with the
    ``lesion`` object in summary.json and --json and the figure lesion.png. Refusals raise before
    anything is written."""
    route = route_settings_from_args(args)
    lesion = read_lesion(args.lesion, phantom)
    for w in lesion.notes:
        _note(args, w)
    t_loaded = time.perf_counter()
    _progress(args, f"planning to the bronchus closest to the lesion {args.lesion} ...")
    lp, prepared = plan_lesion(phantom, robot, settings, lesion, route)
    done = lp.done
    folder = folder or output_folder(args)
    out = folder.path
    t_planned = time.perf_counter()
    with folder as staging:
        save_plan(done.plan, staging / "plan.json")
        plan_path = out / "plan.json"
        t_saved = time.perf_counter()
        figures = _phantom_figures(phantom, prepared, done, staging, out) if wants_figures(args) else {}
        if wants_figures(args):
            # matplotlib only when drawing
            from planner.figures.lesion import lesion_figure

            lesion_figure(phantom, prepared.insertion_planner.kin, lp, staging / "lesion.png")
            figures["lesion"] = str(out / "lesion.png")
        timings = _timings(t_start, t_loaded, t_planned, t_saved, prepared, done)
        summary = {"plan_path": str(plan_path), "certificate": done.plan.certificate, "metrics": done.plan.metrics,
                   "solver": done.plan.solver, "target": done.plan.target, "phantom": done.plan.phantom,
                   "lesion": lp.to_dict(), "figures": figures, "prepare_time_s": prepared.prepare_time_s,
                   "wall_time_s": time.perf_counter() - t_start, "timings": timings}
        left_out = _sweep_left_out(done, done.target)
        if left_out is not None:
            summary["sweep_error"] = {"reason": done.sweep_error.reason, "message": str(left_out)}
        atomic_write_json(staging / "summary.json", summary)
    if args.json:
        print_json({k: summary[k] for k in ("plan_path", "certificate", "metrics", "solver", "lesion", "sweep_error",
                                            "timings") if k in summary})
    else:
        _print_phantom_summary(done, Path(str(phantom.path)), plan_path, prepared.prepare_time_s, figures, timings)
        print("\n".join(route_lines(lp)))
    if left_out is not None:
        print(f"espin plan: {left_out}", file=sys.stderr)
        return left_out.exit_code
    return 0
