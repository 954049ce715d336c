"""``espin check PLAN``: re-certify a plan file independently of the run that made it."""

from __future__ import annotations

from pathlib import Path

from planner.cli.common import finite_float, print_json
from planner.core.errors import CertificationError, PlanFileError
from planner.model.robot import load_robot
from planner.plan import load_plan
from planner.planning.verify import check_plan

EXAMPLE = "espin check results/plan/plan.json"


def add_arguments(p) -> None:
    p.add_argument("plan", metavar="PLAN", help="plan file (espin.plan/1 JSON)")
    p.add_argument("--phantom", metavar="MESH", default=None, help="the phantom mesh, if it moved since planning")
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None, help="robot.toml to check against (default: shipped)")
    p.add_argument("--margin-mm", type=finite_float, default=None, help="clearance required, mm (default: the plan's own)")
    p.add_argument("--json", action="store_true", help="print one JSON object with ok and the findings")


def run(args) -> int:
    plan = load_plan(args.plan)
    result = check_plan(plan, load_robot(args.robot), args.phantom, args.margin_mm)
    name = Path(args.plan).name
    if args.json:
        print_json(result)
    else:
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
    if result["ok"]:
        return 0
    # A file that breaks a limit or disagrees with itself is a bad plan file (exit 4); one that is
    # sound but would touch the wall failed certification (exit 6).
    error = PlanFileError if result["plan_file_findings"] else CertificationError
    if args.json:
        return error.exit_code
    first = (result["plan_file_findings"] or result["findings"])[0]
    raise error(f"{name} failed {len(result['findings'])} check(s): {first}")
