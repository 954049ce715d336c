"""``espin check PLAN``: re-certify a plan file independently of the run that made it.

It verifies the certificate's digest (a plan changed after certification fails, exit 4), re-runs
every check of the motion, the poses and, against the mesh (found relative to the plan file, at
its absolute path, or as recorded: the line says which), the exact FCL clearance. A plan made
before certificates carried a digest is re-certified the same way and said to have none;
``--seal`` then records the digest, so that ``espin execute`` accepts it.
"""

from __future__ import annotations

from pathlib import Path

from planner.cli.common import finite_float, print_json
from planner.core.errors import CertificationError, PlanFileError
from planner.core.version import __version__
from planner.model.robot import load_robot
from planner.plan import load_plan, save_plan, seal
from planner.planning.refusal_check import check_refusal
from planner.planning.verify import MESH_FOUND_BY, check_plan

EXAMPLE = "espin check results/plan/plan.json"


def add_arguments(p) -> None:
    p.add_argument("plan", metavar="PLAN", nargs="?", default=None, help="plan file (espin.plan/1 JSON, /2 for 3 sections)")
    p.add_argument("--phantom", metavar="MESH", default=None, help="the phantom mesh, if it moved since planning")
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None, help="robot.toml to check against (default: shipped)")
    p.add_argument("--margin-mm", type=finite_float, default=None, help="clearance required, mm (default: the plan's own)")
    p.add_argument("--seal", action="store_true",
                   help="a plan without a digest (made by an older espin) that passes every check: record the digest "
                        "in its certificate (rewrites PLAN) so that 'espin execute' accepts it")
    p.add_argument("--json", action="store_true", help="print one JSON object with ok and the findings")
    p.add_argument("--refusal", metavar="FILE", default=None,
                   help="re-run a refusal certificate (a plan --json error, a batch row's refusal) instead of a plan")


def run(args) -> int:
    if args.refusal:
        return run_refusal(args)
    if not args.plan:
        raise PlanFileError("espin check needs a PLAN file (or --refusal FILE)")
    plan = load_plan(args.plan)
    result = check_plan(plan, load_robot(args.robot), args.phantom, args.margin_mm, plan_path=args.plan)
    if result["ok"] and args.seal and result["digest"] == "missing":
        # every check passed again, so the certificate holds for these knots: bind it to them
        plan.certificate = {**plan.certificate, "sealed_by": f"espin check {__version__}"}
        save_plan(seal(plan), args.plan)
        result["digest"] = "sealed"
    if args.json:
        print_json(result)
    else:
        _print(args, result)
    if result["ok"]:
        return 0
    # A file that breaks a limit or disagrees with itself is a bad plan file (exit 4); one that is
    # sound but would touch the wall failed certification (exit 6).
    error = PlanFileError if result["plan_file_findings"] else CertificationError
    if args.json:
        return error.exit_code
    first = (result["plan_file_findings"] or result["findings"])[0]
    raise error(f"{Path(args.plan).name} failed {len(result['findings'])} check(s): {first}")


def _print(args, result: dict) -> None:
    if result["mesh"] is not None:
        m = result["mesh"]
        print(f"{args.plan}: mesh {m['path']} ({MESH_FOUND_BY[m['found_by']]})")
    if result["ok"]:
        segs = result["segments"]
        extra = ""
        if segs:
            parts = ", ".join(f"{s['samples']} {s['kind']}" for s in segs)
            extra = (f": min clearance {result['certificate']['min_clearance_mm']:.3f} mm over "
                     f"{sum(s['samples'] for s in segs)} configurations ({parts}; exact FCL)")
        print(f"{args.plan}: ok{extra}")
    for f in result["findings"]:
        print(f"{args.plan}: FAIL {f}")
    if result["digest"] == "missing":
        what = "re-certified above" if result["ok"] else "and it fails the checks above"
        print(f"{args.plan}: note: the certificate carries no digest (an older espin made it), {what}; "
              + ("'espin check PLAN --seal' records one so that 'espin execute' accepts it" if result["ok"]
                 else "plan again"))
    elif result["digest"] == "sealed":
        print(f"{args.plan}: sealed: the certificate's digest is recorded; 'espin execute' accepts it")


def run_refusal(args) -> int:
    """``--refusal FILE``: re-run the certificate; 0 when it reproduces, 6 when it does not."""
    result = check_refusal(args.refusal, load_robot(args.robot), args.phantom)
    if args.json:
        print_json(result)
    else:
        verdict = "reproduces" if result["ok"] else "does NOT reproduce"
        print(f"{args.refusal}: refusal ({result.get('kind')}) {verdict}")
        for f in result["findings"]:
            print(f"{args.refusal}: FAIL {f}")
    return 0 if result["ok"] else CertificationError.exit_code
