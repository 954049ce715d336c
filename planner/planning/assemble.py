"""A whole in-phantom plan: the certified insertion, the sweep from its final pose, one plan file.

Shared by ``espin plan`` and ``espin batch`` so that both write the same espin.plan/1 document,
sealed (:func:`planner.plan.seal`: the certificate's digest over the knots, the robot, the mesh and
the calibration). The phantom block records the mesh as given (``path``) and its absolute path
(``path_abs``); saving adds the path relative to the plan file (``path_rel``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.model.actuation import default_tick_maps
from planner.plan import Plan, Segment, robot_block, seal

SWEEP_CONTRACT_METRICS = ("tracking_rms_mm", "tracking_max_mm", "coverage", "uniformity_cv", "overspray",
                          "max_bend_rate_deg_s", "tick_footprint_mm")


def sweep_segment(result, footprint_mm=None, depth_mm: float = 0.0, roll_rad: float = 0.0) -> Segment:
    """The plan's sweep segment (*contract*) of a solved sweep ``result`` (a SweepResult): its
    whole-tick knots, the tube held at ``depth_mm`` and ``roll_rad`` (0 at the bench),
    ``footprint_mm (K, 2)`` where the jet lands (default: the result's plane footprints) and the
    ``jet`` column (off on the lead-in, on from where the trace, fill or points begin)."""
    K = len(result.t_s)
    return Segment("sweep", {
        "jet": np.asarray(result.jet, bool),
        "t_s": result.t_s, "depth_mm": np.full(K, float(depth_mm)), "roll_rad": np.full(K, float(roll_rad)),
        "theta1_rad": result.theta_rad[:, 0], "theta2_rad": result.theta_rad[:, 1],
        "ticks1": result.ticks[:, 0], "ticks2": result.ticks[:, 1],
        "footprint_mm": result.footprint_mm if footprint_mm is None else footprint_mm,
    })


def combine_certificates(a: dict, b: dict) -> dict:
    """One certificate for the whole plan: ok only if every segment's is."""
    vals = [c["min_clearance_mm"] for c in (a, b) if c.get("min_clearance_mm") is not None]
    return {**a, "ok": bool(a["ok"] and b["ok"]), "min_clearance_mm": min(vals) if vals else None,
            "samples": int(a.get("samples", 0)) + int(b.get("samples", 0)),
            "by_segment": {"insertion": a, "sweep": b}}


def patch_dict(patch) -> dict:
    return {"centre_mm": list(patch.centre_mm), "normal": list(patch.normal), "a_mm": patch.a_mm, "b_mm": patch.b_mm}


def assemble_plan(robot, phantom, insertion_planner, target, result, sweep=None, patch=None, display_path: str = "") -> Plan:
    """The espin.plan/1 document (espin.plan/2 for a 3-section robot, whose sweep the pipeline
    refuses): insertion (``result``), then the sweep if there is one.

    Top-level metrics are the insertion's, the sweep's under ``sweep_*`` and its contract names
    (coverage, uniformity_cv, ...), and the whole plan's ``min_clearance_mm``. Sealed: whoever
    changes what the certificate covers afterwards must :func:`~planner.plan.seal` it again.
    """
    segments = [result.segment]
    certificate = dict(result.certificate)
    by_metrics = {"insertion": result.metrics}
    by_solver = {"insertion": result.solver}
    metrics = dict(result.metrics)
    target_block = target.to_dict()
    if sweep is not None:
        segments.append(sweep_segment(sweep.result, sweep.footprint_mm, sweep.q[0, 0], sweep.q[0, 1]))
        by_metrics["sweep"] = sweep.metrics
        by_solver["sweep"] = dict(sweep.result.solver)
        certificate = combine_certificates(certificate, sweep.certificate)
        metrics.update({f"sweep_{k}": v for k, v in sweep.metrics.items()})
        metrics.update({k: sweep.metrics[k] for k in SWEEP_CONTRACT_METRICS if k in sweep.metrics})
        if patch is not None:
            target_block["patch"] = patch_dict(patch)
    metrics["min_clearance_mm"] = certificate["min_clearance_mm"]
    metrics["by_segment"] = by_metrics
    return seal(Plan(
        robot=robot_block(robot), target=target_block, segments=segments, certificate=certificate,
        metrics=metrics, solver={**result.solver, "by_segment": by_solver},
        phantom={"path": display_path or str(phantom.path), "path_abs": str(Path(phantom.path).absolute()),
                 "sha256": phantom.sha256, "units": phantom.units,
                 "entry2phantom": insertion_planner.entry2phantom.ravel().tolist()},
        calibration={f"section{k + 1}": m.to_dict() for k, m in enumerate(default_tick_maps(robot))},
    ))
