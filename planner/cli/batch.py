"""``espin batch DIR``: every mesh in DIR x its targets -> certified plans, summary.csv and a report."""

from __future__ import annotations

import argparse
from pathlib import Path

from planner.batch.jobs import BatchSettings
from planner.batch.run import RunOptions, run_batch
from planner.cli.common import add_robot_option, finite_float, print_json
from planner.core.errors import ConfigError
from planner.planning.phantom_sweep import DEFAULT_PATCH_MM
from planner.world.mesh.readers import formats_help

EXAMPLE = ("espin batch phantoms/ --out results/batch          # every shipped phantom, all cores\n"
           "  espin batch cohort/ --workers 8 --resume           # overnight; re-run to continue after a stop\n"
           "  espin batch cohort/ --scheduler tcp://10.0.0.5:8786 --targets RMB,LMB --json")
DEFAULT_OUT = Path("results/tmp/batch")
"""Not results/batch: that is the committed reference batch, which a bare run must not overwrite."""


def add_arguments(p) -> None:
    p.add_argument("dir", metavar="DIR", help=f"folder of meshes and label maps ({formats_help()}), each with an "
                                              "optional NAME.json sidecar; a mesh's entry is given there as \"entry\": {\"origin_mm\": "
                                              "[X, Y, Z], \"axis\": [AX, AY, AZ]} (axis optional)")
    p.add_argument("--targets", metavar="all|NAME,...", default="all",
                   help="'all' (default): every branch the robot fits, generations 1..--max-generation; "
                        "or branch names / NAME@fraction, comma-separated, asked of every phantom")
    p.add_argument("--max-generation", type=int, default=3, metavar="G",
                   help="deepest airway generation offered by --targets all (default 3)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: the number of cores; 1 = in this process)")
    p.add_argument("--scheduler", metavar="URL", default=None,
                   help="run on a Dask distributed cluster instead, e.g. tcp://HOST:8786 (DIR must be readable "
                        "by the workers at the same path)")
    p.add_argument("--out", metavar="DIR", default=None, help=f"where the results go (default {DEFAULT_OUT}/)")
    p.add_argument("--resume", action="store_true",
                   help="keep phantoms already finished in --out with the same mesh, robot and settings")
    p.add_argument("--margin-mm", type=finite_float, default=0.3, help="least clearance of every body part, mm (default 0.3)")
    p.add_argument("--sweep", choices=("trace", "fill", "none"), default="trace",
                   help="sweep after each reachable insertion, on the wall patch the needle faces (default trace)")
    p.add_argument("--patch-mm", metavar="A_MM,B_MM", default="spot",
                   help="semi-axes of the swept wall patch, mm (e.g. 1,0.75: a 2 x 1.5 mm ellipse); default 'spot': "
                        "the jet's spot where it lands (its radius at the flight from the final pose)")
    p.add_argument("--tube-tilt-deg", metavar="DEG", type=finite_float, default=0.0,
                   help="let the rigid tube pivot about the entry point by up to DEG degrees (default 0: on the entry axis)")
    p.add_argument("--no-report", action="store_true", help="write summary.csv and the plans only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object: summary_csv, report_html, report_md, items, reachable, unreachable, "
                        "wall_time_s, executor (or error)")
    add_robot_option(p)


def settings_from_args(args):
    """BatchSettings from the parsed options (ConfigError naming the bad value)."""
    spec = (args.targets or "all").strip()
    names = [t.strip() for t in spec.split(",") if t.strip()] if spec.lower() != "all" else []
    targets = tuple(dict.fromkeys(names))  # each once, in the order given
    if spec.lower() != "all" and not targets:
        raise ConfigError(f"--targets {args.targets!r}: give 'all' or branch names separated by commas, e.g. RMB,LMB")
    try:
        a, b = DEFAULT_PATCH_MM if args.patch_mm.strip() == "spot" else (finite_float(v) for v in args.patch_mm.split(","))
    except (ValueError, argparse.ArgumentTypeError):
        raise ConfigError(f"--patch-mm {args.patch_mm!r}: give two semi-axes A_MM,B_MM, e.g. 1,0.75, or 'spot'") from None
    return BatchSettings(targets=targets, max_generation=args.max_generation, margin_mm=args.margin_mm,
                         sweep_mode=args.sweep, patch_a_mm=a, patch_b_mm=b, tube_tilt_deg=args.tube_tilt_deg)


def run(args) -> int:
    settings = settings_from_args(args)
    out = Path(args.out) if args.out else DEFAULT_OUT
    options = RunOptions(robot_toml=args.robot, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                         progress=not (args.no_progress or args.json), report=not args.no_report)
    res = run_batch(args.dir, out, settings, options)
    c = res.counts()
    if args.json:
        print_json({"summary_csv": str(res.summary_csv), "report_html": str(res.report.get("html", "")) or None,
                    "report_md": str(res.report.get("md", "")) or None, **c,
                    "items_run": res.items_run, "items_resumed": res.items_resumed,
                    "phantoms_run": res.phantoms_run, "phantoms_resumed": res.phantoms_resumed,
                    "wall_time_s": res.wall_time_s, "executor": res.executor})
        return 0
    print(f"batch of {len({r['phantom'] for r in res.rows})} phantoms: {c['reachable']} of {c['items']} items reachable "
          f"({res.items_run} planned, {res.items_resumed} resumed) in {res.wall_time_s:.0f} s on {res.executor}")
    reasons = {}
    for r in res.rows:
        if not r["reachable"]:
            reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    if reasons:
        print("  unreachable: " + ", ".join(f"{k} {v}" for k, v in sorted(reasons.items(), key=lambda kv: -kv[1])))
    print(f"  table: {res.summary_csv}")
    if res.report:
        print(f"  report: {res.report['html']} (and {Path(res.report['md']).name})")
    return 0
