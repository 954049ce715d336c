"""Verify a plan file independently of the run that made it: the certificate's digest against
the plan's content (:func:`planner.plan.plan_digest`), the motion against the robot's limits and
the recorded poses against the kinematics (:mod:`planner.model.limits`, the checks the executor
makes too), and the body against the phantom wall with exact FCL certification.

The mesh is looked for where the plan says (:func:`find_mesh`): relative to the plan file first
(``path_rel``), then at its absolute path when planned (``path_abs``), then as recorded
(``path``, relative to the working directory); the first whose sha256 matches is used.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.core.errors import PlanFileError
from planner.core.hashing import sha256_file
from planner.model.kinematics import kinematics_for
from planner.model.limits import (
    SERVO_TICK_RANGE,
    motion_findings,
    plan_entry2phantom,
    pose_findings,
)
from planner.model.tube_tilt import segment_tilt
from planner.plan import DIGEST_MISMATCH, digest_state
from planner.world.clearance.certify import certify_motion
from planner.world.clearance.collision import CollisionModel
from planner.world.phantom import load_phantom


def _robot_findings(plan, robot, tick_ranges) -> list[str]:
    findings = []
    if plan.robot.get("sha256") != robot.sha256:
        findings.append(f"robot hash differs: plan {plan.robot.get('sha256', '')[:12]}, robot.toml {robot.sha256[:12]}")
    return findings + motion_findings(plan, robot, tick_ranges)


MESH_FOUND_BY = {"phantom": "--phantom", "path_rel": "relative to the plan file",
                 "path_abs": "its absolute path when planned", "path": "as recorded, from the working directory"}
"""How :func:`find_mesh` found the mesh, in words, by where it looked."""


def mesh_candidates(phantom_block: dict, plan_path: str | Path | None) -> list[tuple[str, Path]]:
    """(key, path) where the plan's mesh may be, in the order they are tried."""
    out = []
    if phantom_block.get("path_rel") and plan_path is not None:
        out.append(("path_rel", Path(plan_path).absolute().parent / phantom_block["path_rel"]))
    if phantom_block.get("path_abs"):
        out.append(("path_abs", Path(phantom_block["path_abs"])))
    out.append(("path", Path(phantom_block["path"])))
    return out


def find_mesh(phantom_block: dict, plan_path: str | Path | None = None, override: str | Path | None = None
              ) -> tuple[Path, str]:
    """(the mesh file to check against, how it was found: a key of :data:`MESH_FOUND_BY`): the
    ``override`` (``--phantom``) if given, else the first candidate whose sha256 is the plan's,
    else the first that exists (its sha256 is then a finding). PlanFileError when none exists."""
    if override is not None:
        if not Path(override).is_file():
            raise PlanFileError(f"phantom {override} not found; pass --phantom MESH (the mesh the plan was made for)")
        return Path(override), "phantom"
    found = [(k, c) for k, c in mesh_candidates(phantom_block, plan_path) if c.is_file()]
    if not found:
        tried = ", ".join(str(c) for _, c in mesh_candidates(phantom_block, plan_path))
        raise PlanFileError(f"phantom not found (looked at {tried}); pass --phantom MESH (the mesh the plan was made for)")
    for key, c in found:
        if sha256_file(c) == phantom_block["sha256"]:
            return c, key
    return found[0][1], found[0][0]


def _certify_segments(plan, phantom, kin, E, margin_mm, findings: list[str]):
    """Exact FCL certificate of every segment: (the worst, [{kind, samples, min_clearance_mm, ok}]),
    a finding appended for each that does not clear the margin."""
    margin = margin_mm if margin_mm is not None else float(plan.certificate.get("margin_mm", 0.3))
    model = CollisionModel.from_phantom(phantom)
    worst, segments = None, []
    for seg in plan.segments:  # insertion, and the sweep that holds its final depth, roll and tilt
        k = seg.knots
        Q = np.column_stack([k["depth_mm"], k["roll_rad"], seg.bends()])
        c = certify_motion(model, kin, Q, E, margin_mm=margin, tilt_rad=segment_tilt(k))
        segments.append({"kind": seg.kind, "samples": c.samples, "min_clearance_mm": c.min_clearance_mm, "ok": c.ok})
        if not c.ok:
            findings.append(f"{seg.kind}: clearance {c.min_clearance_mm:.3f} mm < {margin:.2f} mm at {c.where()}")
        if worst is None or c.min_clearance_mm < worst.min_clearance_mm:
            worst = c
    return worst, segments


def _open_mesh(plan, E: np.ndarray, plan_path, override, findings: list[str]):
    """({path, found_by}, the phantom) the plan is certified against (:func:`find_mesh`), opened
    at the plan's entry; a finding appended if its sha256 is not the plan's."""
    path, found_by = find_mesh(plan.phantom, plan_path, override)
    phantom = load_phantom(path)
    if phantom.sha256 != plan.phantom["sha256"]:
        findings.append(f"phantom {path.name} differs from the one planned in (sha256 {phantom.sha256[:12]} vs "
                        f"{plan.phantom['sha256'][:12]})")
    if not (np.allclose(phantom.entry.origin_mm, E[:3, 3], atol=1e-6) and np.allclose(phantom.entry.axis, E[:3, 2],
                                                                                         atol=1e-6)):
        phantom = load_phantom(path, entry=(E[:3, 3], E[:3, 2]))  # planned with --entry: open the same cap
    return {"path": str(path), "found_by": found_by}, phantom


def check_plan(plan, robot, phantom_path: str | None = None, margin_mm: float | None = None,
               tick_ranges=(SERVO_TICK_RANGE, SERVO_TICK_RANGE), plan_path: str | Path | None = None) -> dict:
    """Every check of ``espin check``; returns {ok, findings: [str], plan_file_findings: [str] (the
    ones that make the file itself unusable: limits, numbers, ticks, robot, poses, and a digest
    that does not match a plan that passes everything else),
    certificate (the worst segment's), segments: [{kind, samples, min_clearance_mm, ok}], digest
    ('ok', 'missing' or 'mismatch'), mesh: {path, found_by} or None}. Raises nothing for a failing
    plan (the findings say why); raises PlanFileError for an unusable one. ``tick_ranges``: per
    section (min, max) ticks a rig allows (default the servo's whole range); ``plan_path``: the
    plan file, where the mesh is looked for first; ``phantom_path``: the mesh, overriding that."""
    file_findings = _robot_findings(plan, robot, tick_ranges)
    findings = list(file_findings)
    cert, segments, mesh = None, [], None
    ins = plan.segment("insertion")
    if ins is not None and not findings:  # a file that breaks a limit may not even be a motion
        if plan.phantom is None:
            raise PlanFileError("the plan has an insertion segment but no phantom block")
        E = plan_entry2phantom(plan)
        kin = kinematics_for(robot)
        pose = pose_findings(ins.knots, E, kin)
        findings += pose
        file_findings += pose
        if not pose:  # a body the file does not hold is not certified (nor its mesh looked for)
            mesh, phantom = _open_mesh(plan, E, plan_path, phantom_path, findings)
            cert, segments = _certify_segments(plan, phantom, kin, E, margin_mm, findings)
    if not plan.certificate.get("ok", False):
        findings.append("the plan's own certificate is not ok")
    digest = digest_state(plan)
    if digest == "mismatch":  # last: the others say what was changed
        if not findings:  # a sound motion, but not the one certified: the file is what is wrong
            file_findings.append(DIGEST_MISMATCH)
        findings.append(DIGEST_MISMATCH)
    return {"ok": not findings, "findings": findings, "plan_file_findings": file_findings,
            "certificate": None if cert is None else cert.to_dict(), "segments": segments, "digest": digest,
            "mesh": mesh}
