"""``espin design``: every robot design x every phantom x its targets, with the batch engine.

    designs (design_space) ─► per buildable design: its robot.toml, then run_batch (the same
        pipeline, workers, Dask, resume and progress as ``espin batch``) into designs/<id>/
    ─► the dominance check: a design that is at least as capable as another (a larger bend limit
       or a thinner body, all else equal) must reach every target the other reaches; where the
       optimiser missed one, the other design's certified motion is re-certified with this robot
    ─► designs.csv (design x phantom x target), summary.csv (per design), figures, report.html

The dominance check is honest bookkeeping, not a fudge: the motion of the less capable design
is admissible for the more capable one (the same bends are within a larger limit; a thinner body
inside the same lumen is farther from the wall), and it is certified again by exact FCL with the
new robot before the row counts as reachable. Rows reached that way say so (``via_design``).
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from planner.batch.design_report import write_design_outputs
from planner.batch.design_space import Design, designs, robot_toml_text
from planner.batch.jobs import BatchSettings
from planner.batch.rows import empty_row
from planner.batch.run import RunOptions, run_batch
from planner.core.atomic import atomic_write_text
from planner.core.errors import ConfigError, EspinError
from planner.model.kinematics import kinematics_for
from planner.model.tube_tilt import plan_tilt, segment_tilt, tilt_angle_rad
from planner.plan import load_plan
from planner.world.clearance.certify import certify_motion
from planner.world.clearance.collision import CollisionModel
from planner.world.phantom import load_phantom

MORE_IS_BETTER = {"bend_limit_deg": 1, "sections.bend_limit_deg": 1, "outer_diameter_mm": -1,
                  "body.outer_diameter_mm": -1, "tube_tilt_deg": 1}
"""Fields along which a design can only gain reach: +1 more is never worse, -1 less is never worse."""


@dataclass
class DesignResult:
    """What :func:`run_design` did."""

    out_dir: Path
    designs: list[Design]
    rows: list[dict]
    """One per design x phantom x target (one per refused design, with an empty phantom)."""
    wall_time_s: float
    via_dominance: int
    """Rows reachable only through a less capable design's re-certified motion (optimiser misses)."""
    executor: str
    items_run: int
    """Items planned in this run (the others were resumed from their design's batch files)."""
    paths: dict
    """What was written: designs_csv, summary_csv (and report_html, figures)."""


def dominates(a: Design, b: Design) -> bool:
    """Whether design ``a`` can do everything ``b`` can: equal in every varied field except the
    :data:`MORE_IS_BETTER` ones, where ``a`` is at least as capable, and not the same design."""
    if a.id == b.id:
        return False
    for (field, va), (_f, vb) in zip(a.values, b.values, strict=True):
        sense = MORE_IS_BETTER.get(field)
        if sense is None:
            if va != vb:
                return False
        elif sense * (va - vb) < 0:
            return False
    return True


def _design_rows(design: Design, batch_rows: list[dict]) -> list[dict]:
    base = {"design": design.id, **{f: v for f, v in design.values}, "via_design": ""}
    return [{**base, **r} for r in batch_rows]


def _refused_row(design: Design) -> dict:
    return {"design": design.id, **{f: v for f, v in design.values}, "phantom": "", "target": "",
            "reachable": False, "reason": "unbuildable", "message": design.refusal, "via_design": ""}


def run_design(folder: str | Path, out_dir: str | Path, vary: list[tuple[str, list[float]]],
               settings: BatchSettings = BatchSettings(sweep_mode="none"),
               options: RunOptions = RunOptions()) -> DesignResult:
    """Plan every buildable design of the grid ``vary`` over the meshes of ``folder``; write
    ``out_dir``/designs.csv, summary.csv, designs/<id>/ (robot.toml and its batch), figures/ and
    (``options.report``) report.html. ``options.robot_toml`` is the robot the grid varies; each
    design's batch runs with the other options and no report of its own. Returns a DesignResult."""
    t0 = time.perf_counter()
    grid = designs(vary, options.robot_toml)
    if not any(d.buildable for d in grid):
        raise ConfigError(f"no design of the grid can be built ({grid[0].refusal}); change the --vary values")
    out_dir = Path(out_dir)
    rows, executor, items_run = [], "serial", 0
    for n, d in enumerate(grid, 1):
        if not d.buildable:
            rows.append(_refused_row(d))
            continue
        ddir = out_dir / "designs" / d.id
        toml = atomic_write_text(ddir / "robot.toml", robot_toml_text(d))
        if options.progress:
            print(f"espin design: {n}/{len(grid)} {d.id} {d.label()}", flush=True, file=sys.stderr)
        res = run_batch(folder, ddir, _settings_for(settings, d, vary),
                        replace(options, robot_toml=str(toml), report=False))
        executor, items_run = res.executor, items_run + res.items_run
        rows += _design_rows(d, res.rows)
    rows += unoffered_rows(grid, rows)
    order = {d.id: i for i, d in enumerate(grid)}
    rows.sort(key=lambda r: order[r["design"]])  # stable: each design's rows together, the added ones last
    varied = any(field == "tube_tilt_deg" for field, _ in vary)
    via = fill_by_dominance(grid, rows, out_dir, settings.margin_mm, None if varied else settings.tube_tilt_deg)
    meta = {"folder": str(folder), "executor": executor, "wall_time_s": time.perf_counter() - t0,
            "via_dominance": via, "phantoms": len({r["phantom"] for r in rows if r.get("phantom")}),
            "settings": asdict(settings), "designs": [{"id": d.id, "values": dict(d.values), "refusal": d.refusal}
                                                      for d in grid]}
    paths = write_design_outputs(out_dir, grid, rows, vary, meta, options.report)
    return DesignResult(out_dir, grid, rows, time.perf_counter() - t0, via, executor, items_run, paths)


def unoffered_rows(grid: list[Design], rows: list[dict]) -> list[dict]:
    """Rows for the (phantom, target) items some design was offered and another was not, so every
    buildable design's reach has the same denominator. The batch offers only branches whose lumen
    is at least the robot's diameter (world.tree.suggested_targets), so a thicker design is simply
    not offered the narrow ones: each such item is unreachable for it, reason ``lumen_narrow``."""
    items: dict[tuple[str, str], dict] = {}
    offered: dict[str, set] = {}
    for r in rows:
        if r.get("phantom") and r.get("target"):
            items.setdefault((r["phantom"], r["target"]), r)
            offered.setdefault(r["design"], set()).add((r["phantom"], r["target"]))
    extra = []
    for d in grid:
        if not d.buildable:
            continue
        for (phantom, target), like in items.items():
            if (phantom, target) in offered.get(d.id, set()):
                continue
            row = {**empty_row(phantom, target), "design": d.id, **{f: v for f, v in d.values}, "via_design": "",
                   "branch": like.get("branch"), "generation": like.get("generation"), "reason": "lumen_narrow",
                   "message": f"{target}'s lumen is narrower than this design's {d.robot.outer_diameter_mm:g} mm body "
                              "somewhere on the way: not offered to it"}
            extra.append(row)
    return extra


def _settings_for(settings: BatchSettings, design: Design, vary: list[tuple[str, list[float]]]) -> BatchSettings:
    """The batch settings of one design (its tube tilt, when the grid varies it; the given
    settings' tilt otherwise)."""
    if any(field == "tube_tilt_deg" for field, _ in vary):
        return replace(settings, tube_tilt_deg=float(design.tube_tilt_deg))
    return settings


def fill_by_dominance(grid: list[Design], rows: list[dict], out_dir: Path, margin_mm: float,
                      tube_tilt_deg: float | None = None) -> int:
    """For every item a design missed but a design it dominates reached: re-certify that motion with
    this design's robot; a certified one makes the row reachable (``via_design``). Returns how many.
    ``tube_tilt_deg``: the tilt every design may use when the grid does not vary it (None: each
    design's own ``tube_tilt_deg``); a motion whose tube leans further is not admissible."""
    by_key = {(r["design"], r["phantom"], r["target"]): r for r in rows if r.get("phantom")}
    design_of = {d.id: d for d in grid if d.buildable}
    models: dict[str, CollisionModel] = {}
    filled = 0
    for (did, phantom, target), row in by_key.items():
        if row["reachable"] or row.get("reason") in ("mesh", "no_target", "no_targets", "_resumed"):
            continue
        for other in design_of.values():
            src = by_key.get((other.id, phantom, target))
            if not (src and src["reachable"] and src.get("plan_file") and dominates(design_of[did], other)):
                continue
            allowed = design_of[did].tube_tilt_deg if tube_tilt_deg is None else tube_tilt_deg
            cert = _recertify(out_dir / "designs" / other.id / src["plan_file"], design_of[did], margin_mm, models,
                              allowed)
            if cert is not None:
                row.update(reachable=True, reason="", message=f"reached with the certified motion of design {other.id}",
                           insertion_clearance_mm=None, plan_clearance_mm=cert.min_clearance_mm,
                           depth_mm=src["depth_mm"], via_design=other.id)
                filled += 1
                break
    return filled


def _recertify(plan_path: Path, design: Design, margin_mm: float, models: dict, tilt_deg: float = 0.0):
    """The certificate of a plan's motion (every segment) with ``design``'s robot, its tube tilted
    as the plan holds it, or None (also when that tilt is beyond ``tilt_deg``)."""
    try:
        plan = load_plan(plan_path)
        key = plan.phantom["path"]
        if key not in models:
            models[key] = CollisionModel.from_phantom(load_phantom(key))
        E = np.asarray(plan.phantom["entry2phantom"], float).reshape(4, 4)
        kin = kinematics_for(design.robot)
        worst = None
        if float(tilt_angle_rad(*plan_tilt(plan))) > math.radians(tilt_deg) + 1e-9:
            return None  # the other design's tube leans further than this one may
        for seg in plan.segments:
            k = seg.knots
            if seg.n_sections != design.robot.n_sections:
                return None  # another section count's motion is no motion of this robot
            Q = np.column_stack([k["depth_mm"], k["roll_rad"], seg.bends()])
            if np.any(np.abs(Q[:, 2:]) > np.asarray(design.robot.bend_limits_rad) + 1e-9):
                return None
            c = certify_motion(models[key], kin, Q, E, margin_mm=margin_mm, tilt_rad=segment_tilt(k))
            if not c.ok:
                return None
            worst = c if worst is None or c.min_clearance_mm < worst.min_clearance_mm else worst
        return worst
    except EspinError:
        return None


