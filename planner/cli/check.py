"""``espin check PLAN``: re-certify a plan file independently of the run that made it."""

from __future__ import annotations

from pathlib import Path

from planner.cli.common import print_json
from planner.core.errors import CertificationError
from planner.model.robot import load_robot
from planner.plan import load_plan
from planner.planning.verify import check_plan

EXAMPLE = "espin check results/plan/plan.json"


def add_arguments(p) -> None:
    p.add_argument("plan", metavar="PLAN", help="plan file (espin.plan/1 JSON)")
    p.add_argument("--phantom", metavar="MESH", default=None, help="the phantom mesh, if it moved since planning")
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None, help="robot.toml to check against (default: shipped)")
    p.add_argument("--margin-mm", type=float, default=None, help="clearance required, mm (default: the plan's own)")
    p.add_argument("--json", action="store_true", help="print one JSON object with ok and the findings")


def run(args) -> int:
    plan = load_plan(args.plan)
    result = check_plan(plan, load_robot(args.robot), args.phantom, args.margin_mm)
    if args.json:
        print_json(result)
    else:
        if result["ok"]:
            c = result["certificate"]
            extra = f": min clearance {c['min_clearance_mm']:.3f} mm over {c['samples']} configurations (exact FCL)" if c else ""
            print(f"{args.plan}: ok{extra}")
        for f in result["findings"]:
            print(f"{args.plan}: FAIL {f}")
    if not result["ok"]:
        if args.json:
            return CertificationError.exit_code
        raise CertificationError(f"{Path(args.plan).name} failed {len(result['findings'])} check(s): {result['findings'][0]}")
    return 0
