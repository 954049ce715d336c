"""``espin check PLAN``: re-certify a plan file independently of the run that made it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.cli.common import add_command, print_json
from planner.core.errors import CertificationError, PlanFileError


def register(sub) -> None:
    p = add_command(sub, "check", "re-certify a plan: schema, robot, phantom hash, kinematics, exact FCL clearance",
                    "espin check results/plan/plan.json")
    p.add_argument("plan", metavar="PLAN", help="plan file (espin.plan/1 JSON)")
    p.add_argument("--phantom", metavar="MESH", default=None, help="the phantom mesh, if it moved since planning")
    p.add_argument("--robot", metavar="ROBOT_TOML", default=None, help="robot.toml to check against (default: shipped)")
    p.add_argument("--margin-mm", type=float, default=None, help="clearance required, mm (default: the plan's own)")
    p.add_argument("--json", action="store_true", help="print one JSON object with ok and the findings")
    p.set_defaults(func=run)


def check_plan(plan, robot, phantom_path: str | None = None, margin_mm: float | None = None) -> dict:
    """Every check of ``espin check``; returns {ok, findings: [str], certificate}. Raises nothing
    for a failing plan (the findings say why); raises PlanFileError for an unusable one."""
    from planner.model.kinematics import base2entry, kinematics_for

    findings: list[str] = []
    if plan.robot.get("sha256") != robot.sha256:
        findings.append(f"robot hash differs: plan {plan.robot.get('sha256', '')[:12]}, robot.toml {robot.sha256[:12]}")
    kin = kinematics_for(robot)
    limits = robot.bend_limits_rad
    for seg in plan.segments:
        k = seg.knots
        for i, name in enumerate(("theta1_rad", "theta2_rad")):
            worst = float(np.max(np.abs(k[name])))
            if worst > limits[i] + 1e-9:
                findings.append(f"{seg.kind}: {name} reaches {np.degrees(worst):.2f}° beyond the ±{np.degrees(limits[i]):.0f}° limit")
        if np.any(np.diff(k["t_s"]) < 0):
            findings.append(f"{seg.kind}: time stamps go backwards")
        if plan.calibration:
            from planner.model.actuation import TickMap

            for col, th, sec in (("ticks1", "theta1_rad", "section1"), ("ticks2", "theta2_rad", "section2")):
                c = plan.calibration.get(sec)
                if c:
                    tm = TickMap(**c)
                    if not np.array_equal(tm.to_ticks(k[th]), k[col]):
                        findings.append(f"{seg.kind}: {col} do not match {th} under the plan's calibration")
    cert = None
    ins = plan.segment("insertion")
    if ins is not None:
        if plan.phantom is None:
            raise PlanFileError("the plan has an insertion segment but no phantom block")
        from planner.world.collision import CollisionModel
        from planner.world.phantom import load_phantom

        path = Path(phantom_path or plan.phantom["path"])
        if not path.is_file():
            raise PlanFileError(f"phantom {path} not found; pass --phantom MESH (the mesh the plan was made for)")
        phantom = load_phantom(path)
        if phantom.sha256 != plan.phantom["sha256"]:
            findings.append(f"phantom {path.name} differs from the one planned in (sha256 {phantom.sha256[:12]} vs {plan.phantom['sha256'][:12]})")
        E = np.asarray(plan.phantom.get("entry2phantom", np.eye(4).ravel()), float).reshape(4, 4)
        k = ins.knots
        # base2phantom must be the entry frame pushed and rolled: the body anyone recomputes from
        # it is then the body certified below.
        B = np.stack([E @ np.asarray(base2entry(float(d), float(r))) for d, r in zip(k["depth_mm"], k["roll_rad"])])
        if np.max(np.abs(B - k["base2phantom"])) > 1e-6:
            findings.append("insertion: base2phantom does not match depth_mm/roll_rad")
        tips = np.stack([(Bk @ np.append(kin.tip(a, b)[0], 1.0))[:3] for Bk, a, b in zip(k["base2phantom"], k["theta1_rad"], k["theta2_rad"])])
        err = float(np.max(np.linalg.norm(tips - k["tip_mm"], axis=1)))
        if err > 1e-4:
            findings.append(f"insertion: tip_mm disagrees with the kinematics by up to {err:.4f} mm")
        from planner.world.certify import certify_motion

        margin = margin_mm if margin_mm is not None else float(plan.certificate.get("margin_mm", 0.3))
        model = CollisionModel.from_phantom(phantom)
        for seg in plan.segments:  # insertion, and the sweep that holds its final depth and roll
            k = seg.knots
            Q = np.column_stack([k["depth_mm"], k["roll_rad"], k["theta1_rad"], k["theta2_rad"]])
            c = certify_motion(model, kin, Q, E, margin_mm=margin)
            if not c.ok:
                findings.append(f"{seg.kind}: clearance {c.min_clearance_mm:.3f} mm < {margin:.2f} mm at {c.where()}")
            if cert is None or c.min_clearance_mm < cert.min_clearance_mm:
                cert = c
    if not plan.certificate.get("ok", False):
        findings.append("the plan's own certificate is not ok")
    return {"ok": not findings, "findings": findings, "certificate": None if cert is None else cert.to_dict()}


def run(args) -> int:
    from planner.model.robot import load_robot
    from planner.plan import load_plan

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
