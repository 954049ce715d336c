"""Verify a plan file independently of the run that made it: the motion against the robot's
limits (:mod:`planner.model.limits`, the same check the executor makes), the recorded poses
against the kinematics, and the body against the phantom wall with exact FCL certification.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.core.errors import PlanFileError
from planner.model.kinematics import base2phantom_batch, kinematics_for
from planner.model.limits import SERVO_TICK_RANGE, motion_findings
from planner.model.tube_tilt import segment_tilt
from planner.world.clearance.certify import certify_motion
from planner.world.clearance.collision import CollisionModel
from planner.world.phantom import load_phantom


def _robot_findings(plan, robot, tick_ranges) -> list[str]:
    findings = []
    if plan.robot.get("sha256") != robot.sha256:
        findings.append(f"robot hash differs: plan {plan.robot.get('sha256', '')[:12]}, robot.toml {robot.sha256[:12]}")
    return findings + motion_findings(plan, robot, tick_ranges)


def _pose_findings(ins, E: np.ndarray, kin) -> list[str]:
    """base2phantom and tip_mm of the insertion against the entry frame and the kinematics."""
    findings = []
    k = ins.knots
    # base2phantom must be the entry frame tilted, pushed and rolled: the body anyone recomputes
    # from it is then the body certified below.
    tilt = segment_tilt(k)
    B = base2phantom_batch(E, k["depth_mm"], k["roll_rad"], *tilt)
    if np.max(np.abs(B - k["base2phantom"])) > 1e-6:
        findings.append("insertion: base2phantom does not match depth_mm/roll_rad" +
                        ("/tilt_x_rad/tilt_y_rad" if any(tilt) else ""))
    tips = np.stack([(Bk @ np.append(kin.tip(a, b)[0], 1.0))[:3]
                     for Bk, a, b in zip(k["base2phantom"], k["theta1_rad"], k["theta2_rad"])])
    err = float(np.max(np.linalg.norm(tips - k["tip_mm"], axis=1)))
    if err > 1e-4:
        findings.append(f"insertion: tip_mm disagrees with the kinematics by up to {err:.4f} mm")
    return findings


def _certify_segments(plan, phantom, kin, E, margin_mm, findings: list[str]):
    """Exact FCL certificate of every segment: (the worst, [{kind, samples, min_clearance_mm, ok}]),
    a finding appended for each that does not clear the margin."""
    margin = margin_mm if margin_mm is not None else float(plan.certificate.get("margin_mm", 0.3))
    model = CollisionModel.from_phantom(phantom)
    worst, segments = None, []
    for seg in plan.segments:  # insertion, and the sweep that holds its final depth, roll and tilt
        k = seg.knots
        Q = np.column_stack([k["depth_mm"], k["roll_rad"], k["theta1_rad"], k["theta2_rad"]])
        c = certify_motion(model, kin, Q, E, margin_mm=margin, tilt_rad=segment_tilt(k))
        segments.append({"kind": seg.kind, "samples": c.samples, "min_clearance_mm": c.min_clearance_mm, "ok": c.ok})
        if not c.ok:
            findings.append(f"{seg.kind}: clearance {c.min_clearance_mm:.3f} mm < {margin:.2f} mm at {c.where()}")
        if worst is None or c.min_clearance_mm < worst.min_clearance_mm:
            worst = c
    return worst, segments


def check_plan(plan, robot, phantom_path: str | None = None, margin_mm: float | None = None,
               tick_ranges=(SERVO_TICK_RANGE, SERVO_TICK_RANGE)) -> dict:
    """Every check of ``espin check``; returns {ok, findings: [str], plan_file_findings: [str] (the
    ones that make the file itself unusable: limits, numbers, ticks, robot), certificate (the worst
    segment's), segments: [{kind, samples, min_clearance_mm, ok}]}. Raises nothing for a failing
    plan (the findings say why); raises PlanFileError for an unusable one. ``tick_ranges``: per
    section (min, max) ticks a rig allows (default the servo's whole range)."""
    file_findings = _robot_findings(plan, robot, tick_ranges)
    findings = list(file_findings)
    cert, segments = None, []
    ins = plan.segment("insertion")
    if ins is not None and not findings:  # a file that breaks a limit may not even be a motion
        if plan.phantom is None:
            raise PlanFileError("the plan has an insertion segment but no phantom block")
        path = Path(phantom_path or plan.phantom["path"])
        if not path.is_file():
            raise PlanFileError(f"phantom {path} not found; pass --phantom MESH (the mesh the plan was made for)")
        phantom = load_phantom(path)
        if phantom.sha256 != plan.phantom["sha256"]:
            findings.append(f"phantom {path.name} differs from the one planned in (sha256 {phantom.sha256[:12]} vs "
                            f"{plan.phantom['sha256'][:12]})")
        E = np.asarray(plan.phantom.get("entry2phantom", np.eye(4).ravel()), float).reshape(4, 4)
        if not (np.allclose(phantom.entry.origin_mm, E[:3, 3], atol=1e-6) and np.allclose(phantom.entry.axis, E[:3, 2],
                                                                                             atol=1e-6)):
            phantom = load_phantom(path, entry=(E[:3, 3], E[:3, 2]))  # planned with --entry: open the same cap
        kin = kinematics_for(robot)
        pose = _pose_findings(ins, E, kin)
        findings += pose
        file_findings += pose
        if not pose:
            cert, segments = _certify_segments(plan, phantom, kin, E, margin_mm, findings)
    if not plan.certificate.get("ok", False):
        findings.append("the plan's own certificate is not ok")
    return {"ok": not findings, "findings": findings, "plan_file_findings": file_findings,
            "certificate": None if cert is None else cert.to_dict(), "segments": segments}
