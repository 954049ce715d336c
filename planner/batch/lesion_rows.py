"""The lesion row of a batch phantom: a mesh whose sidecar names a lesion (``"lesion": "FILE"``,
beside the mesh, or ``[x, y, z]`` in mm; optionally ``"lesion_within_mm"``) gets one more row,
target ``lesion``, planned by :func:`planner.planning.lesion_route.plan_lesion` with the batch's
settings. Never raises: a refused lesion is a row with its reason, as any target."""

from __future__ import annotations

import time
from pathlib import Path

from planner.batch.rows import empty_row
from planner.core.errors import EspinError
from planner.plan import validate_plan_dict
from planner.planning.lesion_route import LesionRouteSettings, plan_lesion
from planner.world.lesion import read_lesion

LESION_TARGET = "lesion"
"""The target column of the lesion row."""


def sidecar_lesion(phantom) -> str | None:
    """The lesion spec of ``phantom``'s sidecar (a file beside the mesh, made absolute, or X,Y,Z), or None."""
    value = (phantom.sidecar or {}).get("lesion")
    if value is None:
        return None
    if isinstance(value, (list, tuple)):
        return ",".join(str(float(v)) for v in value)
    path = Path(str(value))
    return str(path if path.is_absolute() else Path(phantom.path).parent / path)


def lesion_row(job, phantom, robot) -> tuple[dict, dict | None] | None:
    """(row, plan dict or None) of the sidecar's lesion, or None when the sidecar names none."""
    spec = sidecar_lesion(phantom)
    if spec is None:
        return None
    row = empty_row(job.name, LESION_TARGET)
    row["sweep_mode"] = job.settings.sweep_mode
    t0 = time.perf_counter()
    within = (phantom.sidecar or {}).get("lesion_within_mm", LesionRouteSettings().reached_within_mm)
    row["lesion_reached_within_mm"] = within
    try:
        lesion = read_lesion(spec, phantom)
        row["lesion_diameter_mm"] = lesion.diameter_mm
        lp, _prepared = plan_lesion(phantom, robot, job.settings.plan_settings(), lesion,
                                    LesionRouteSettings(reached_within_mm=float(within)), job.display_path)
    except EspinError as e:
        d = e.details or {}
        row.update(reason=e.reason, message=str(e), plan_time_s=time.perf_counter() - t0,
                   branch=d.get("bronchus"), lesion_distance_mm=d.get("distance_mm"),
                   lesion_nearest_bronchus=d.get("nearest_bronchus"))
        return row, None
    m = lp.done.insertion.metrics
    row.update(reachable=True, reason="", message="", branch=lp.chosen.target.branch,
               insertion_clearance_mm=m["min_clearance_mm"], plan_clearance_mm=lp.done.plan.certificate["min_clearance_mm"],
               depth_mm=m["depth_mm"], plan_time_s=time.perf_counter() - t0,
               iterations=int(lp.done.insertion.solver["iterations"]), tip_error_mm=m["tip_error_mm"],
               max_bend_deg=m["max_bend_deg"], lesion_distance_mm=lp.needle_distance_mm,
               lesion_wall_mm=lp.chosen.wall_thickness_mm, lesion_nearest_bronchus=lp.bronchi[0].name)
    if lp.done.sweep is not None:
        sm = lp.done.sweep.metrics
        row.update(coverage=sm.get("coverage"), uniformity_cv=sm.get("uniformity_cv"), overspray=sm.get("overspray"),
                   tracking_rms_mm=sm.get("tracking_rms_mm"), sweep_min_clearance_mm=sm.get("min_clearance_mm"),
                   sweep_reason="")
    elif lp.done.sweep_error is not None:
        row["sweep_reason"] = lp.done.sweep_error.reason
    d = lp.done.plan.to_dict()
    validate_plan_dict(d)
    return row, d
