"""``espin design DIR --vary FIELD=V1,V2,...``: robot designs x phantoms x targets, planned and
certified by the batch engine; designs.csv, summary.csv, figures and an HTML report."""

from __future__ import annotations

from pathlib import Path

from planner.batch.design_run import run_design
from planner.batch.design_space import parse_vary
from planner.batch.jobs import SWEEP_MODES, BatchSettings
from planner.batch.run import RunOptions
from planner.cli.common import add_robot_option, finite_float, print_json
from planner.core.errors import ConfigError

EXAMPLE = ("espin design phantoms/ --vary bend_limit_deg=30,40,50,60 --vary section_length_mm=21,28,35\n"
           "  espin design cohort/ --vary outer_diameter_mm=4,5 --vary bend_limit_deg=30,45 --workers 8 --resume\n"
           "  espin design cohort/ --vary joint.N=0.5,0.6 --targets RMB,LMB,BI --json")
DEFAULT_OUT = Path("results/tmp/design")


def add_arguments(p) -> None:
    p.add_argument("dir", metavar="DIR", help="folder of meshes (as for espin batch)")
    p.add_argument("--vary", action="append", default=[], metavar="FIELD=V1,V2,...",
                   help="a robot.toml field and its values; repeat for a grid. Short names: bend_limit_deg (both "
                        "sections, deg), section_length_mm (both sections: whole joints of the robot's pitch), "
                        "outer_diameter_mm (body, rigid tube, tendon radius in proportion), "
                        "section_plane_offset_deg (angle between the sections' bending planes, 0..180), n_sections "
                        "(2 or 3), tube_tilt_deg (a planning option); any numeric field by its dotted key (joint.N, "
                        "body.needle_length_mm, ...)")
    p.add_argument("--targets", metavar="all|NAME,...", default="all",
                   help="'all' (default): every branch the robot fits, generations 1..--max-generation; or names")
    p.add_argument("--max-generation", type=int, default=3, metavar="G", help="deepest generation offered (default 3)")
    p.add_argument("--margin-mm", type=finite_float, default=0.3, help="least clearance of every body part, mm (default 0.3)")
    p.add_argument("--sweep", choices=SWEEP_MODES, default="none",
                   help="sweep after each reachable insertion (default none: the design question is reach)")
    p.add_argument("--tube-tilt-deg", metavar="DEG", type=finite_float, default=0.0,
                   help="tube tilt about the entry point every design may use, deg (default 0; or --vary tube_tilt_deg=...)")
    p.add_argument("--workers", type=int, default=None, metavar="N", help="local worker processes (default: all cores)")
    p.add_argument("--scheduler", metavar="URL", default=None, help="a Dask distributed scheduler, tcp://HOST:8786")
    p.add_argument("--out", metavar="DIR", default=None, help=f"where the results go (default {DEFAULT_OUT}/)")
    p.add_argument("--resume", action="store_true", help="keep the phantoms of each design already planned in --out")
    p.add_argument("--no-report", action="store_true", help="write the tables only")
    p.add_argument("--no-progress", action="store_true", help="no progress on stderr")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: designs_csv, summary_csv, report_html, designs, buildable, items, "
                        "reachable, via_dominance, wall_time_s (or error)")
    add_robot_option(p)


def settings_from_args(args) -> BatchSettings:
    spec = (args.targets or "all").strip()
    targets = () if spec.lower() == "all" else tuple(dict.fromkeys(t.strip() for t in spec.split(",") if t.strip()))
    if spec.lower() != "all" and not targets:
        raise ConfigError(f"--targets {args.targets!r}: give 'all' or branch names separated by commas")
    return BatchSettings(targets=targets, max_generation=args.max_generation, margin_mm=args.margin_mm,
                         sweep_mode=args.sweep, tube_tilt_deg=args.tube_tilt_deg)


def run(args) -> int:
    vary = parse_vary(args.vary)
    if args.tube_tilt_deg and any(field == "tube_tilt_deg" for field, _ in vary):
        raise ConfigError("--tube-tilt-deg and --vary tube_tilt_deg=... both set the tube's tilt: give one of them")
    out = Path(args.out) if args.out else DEFAULT_OUT
    quiet = args.no_progress or args.json
    options = RunOptions(robot_toml=args.robot, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                         progress=not quiet, report=not args.no_report)
    res = run_design(args.dir, out, vary, settings_from_args(args), options)
    items = [r for r in res.rows if r.get("phantom")]
    summary = {"designs_csv": str(res.paths["designs_csv"]), "summary_csv": str(res.paths["summary_csv"]),
               "report_html": str(res.paths["report_html"]) if "report_html" in res.paths else None,
               "designs": len(res.designs), "buildable": sum(d.buildable for d in res.designs),
               "items": len(items), "reachable": sum(r["reachable"] for r in items),
               "via_dominance": res.via_dominance, "items_run": res.items_run, "wall_time_s": res.wall_time_s,
               "executor": res.executor}
    if args.json:
        print_json(summary)
        return 0
    print(f"{summary['designs']} designs ({summary['buildable']} buildable) x {summary['items']} items planned in "
          f"{res.wall_time_s:.0f} s on {res.executor}: {summary['reachable']} reachable")
    for d in res.designs:
        if not d.buildable:
            print(f"  {d.id} {d.label()}: cannot be built: {d.refusal}")
    print(f"  tables: {summary['designs_csv']}, {summary['summary_csv']}")
    if summary["report_html"]:
        print(f"  report: {summary['report_html']}")
    return 0
