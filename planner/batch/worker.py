"""One phantom of a batch, planned in a worker (a local process or a Dask worker).

    load the mesh ─► its targets ─► PhantomPlanner (once: the one pipeline of espin plan)
        per target: insertion ─► sweep on the wall ─► row + plan document

Never raises for a bad mesh or target: each becomes a row with its ``reason``, so one broken file
cannot stop a batch. Returns plain data (picklable, no numpy objects that a Dask worker could not
send back); the parent writes every file.
"""

from __future__ import annotations

import os
import time
import traceback

import numpy as np

from planner.batch.jobs import BatchSettings, PhantomJob
from planner.batch.lesion_rows import LESION_TARGET, lesion_row
from planner.batch.rows import empty_row
from planner.core.errors import EspinError
from planner.model.robot import load_robot
from planner.plan import validate_plan_dict
from planner.planning.pipeline import PhantomPlan, PhantomPlanner
from planner.world.airway.plausibility import ENTRY_SIDECAR, Verdict, assess, check_target, refusal
from planner.world.phantom import load_phantom
from planner.world.targets import resolve_target

ONE_THREAD = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
"""Each worker is one process on one core: these keep BLAS/OpenMP from spawning threads of their own."""


def plan_phantom(job: PhantomJob) -> dict:
    """Plan every target of one phantom. Returns {'name', 'key', 'rows' [dict], 'plans' {target:
    plan dict}, 'outline' (tree for the report) or None, 'entry', 'warnings', 'targets', 'error'
    (None or the mesh-level reason), 'prepare_time_s', 'worker_pid', 'busy_s', 'cpu_s'}."""
    for var in ONE_THREAD:
        os.environ.setdefault(var, "1")
    out = {"name": job.name, "key": job.key, "rows": [], "plans": {}, "outline": None, "warnings": [],
           "error": None, "prepare_time_s": None, "worker_pid": os.getpid(), "targets": [],
           "started_unix": time.time(), "cpu_s": time.process_time()}
    try:
        return _plan_phantom(job, out)
    finally:  # how long the worker was busy with this phantom, and on how much CPU (benchmarks)
        out["busy_s"] = time.time() - out["started_unix"]
        out["cpu_s"] = time.process_time() - out["cpu_s"]


def tree_outline(tree, step_mm: float = 2.0) -> dict:
    """The airway tree reduced for the report: per branch its centreline every ~``step_mm`` mm."""
    out = []
    for b in tree.branches:
        p = np.asarray(b.points_mm, float)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        keep = np.unique(np.searchsorted(s, np.arange(0.0, s[-1] + step_mm, step_mm)).clip(0, len(p) - 1))
        keep = np.union1d(keep, [0, len(p) - 1])
        out.append({"name": b.name, "parent": b.parent, "generation": int(b.generation),
                    "points_mm": np.round(p[keep], 2).tolist(), "mean_radius_mm": round(float(b.mean_radius_mm), 3),
                    "min_radius_mm": round(float(b.min_radius_mm), 3)})
    return {"branches": out, "entry_origin_mm": np.round(np.asarray(tree.entry_origin_mm, float), 3).tolist()}


def target_specs(phantom, settings: BatchSettings, robot) -> list[tuple[str, int | None]]:
    """(target spec, generation or None) for every target of this phantom: the batch's specs, else
    the branches the tree suggests for this robot."""
    if settings.targets:
        return [(t, None) for t in settings.targets]
    sug = phantom.tree.suggested_targets(robot_diameter_mm=robot.outer_diameter_mm, max_generation=settings.max_generation)
    return [(s["name"], int(s["generation"])) for s in sug]


def _first_line(e: BaseException) -> str:
    return f"{type(e).__name__}: {e}".splitlines()[0]


def _fail_all(job: PhantomJob, out: dict, reason: str, message: str) -> dict:
    """The phantom as a whole could not be used: one row with an empty target says why."""
    row = empty_row(job.name, "")
    row.update(reason=reason, message=message)
    out["rows"] = [row]
    out["error"] = reason
    return out


def _plan_phantom(job: PhantomJob, out: dict) -> dict:
    st = job.settings
    robot = load_robot(job.robot_toml)
    try:
        phantom = load_phantom(job.mesh_path)
        out["warnings"] = list(phantom.warnings)
        out["outline"] = tree_outline(phantom.tree)
        out["entry"] = {"origin_mm": np.asarray(phantom.entry.origin_mm).tolist(),
                        "axis": np.asarray(phantom.entry.axis).tolist(), "source": phantom.entry.source}
        specs = target_specs(phantom, st, robot)
        verdict = assess(phantom.tree)
    except EspinError as e:
        return _fail_all(job, out, e.reason, str(e))
    except Exception as e:  # a mesh that breaks the loader in an unforeseen way must not stop the batch
        return _fail_all(job, out, "error", _first_line(e))
    if not verdict.ok and phantom.entry.source not in ("option", "sidecar"):
        return _implausible(job, out, specs, refusal(verdict, job.name, phantom.entry.origin_mm, ENTRY_SIDECAR))
    if not specs:
        return _fail_all(job, out, "no_targets", f"no branch of generation 1..{st.max_generation} is wider than the "
                                                 f"{robot.outer_diameter_mm:g} mm robot along its whole path")
    out["targets"] = [s for s, _g in specs]
    rows = _resolve(job, phantom, specs, verdict)
    goals = [goal for _row, goal in rows if goal is not None]
    if goals:
        _plan_goals(job, phantom, robot, rows, goals, out)
    out["rows"] = [r for r, _goal in rows]
    _add_lesion_row(job, phantom, robot, out)
    return out


def _add_lesion_row(job: PhantomJob, phantom, robot, out: dict) -> None:
    """The row (and plan) of the sidecar's lesion, when it names one (planner.batch.lesion_rows)."""
    if LESION_TARGET in job.skip_targets:  # resumed: planned by an earlier run
        out["targets"].append(LESION_TARGET)
        out["rows"].append(empty_row(job.name, LESION_TARGET) | {"reason": "_resumed"})
        return
    found = lesion_row(job, phantom, robot)
    if found is not None:
        out["targets"].append(LESION_TARGET)
        out["rows"].append(found[0])
        if found[1] is not None:
            out["plans"][LESION_TARGET] = found[1]


def _implausible(job: PhantomJob, out: dict, specs, message: str) -> dict:
    """The tree failed the plausibility gate: every target's row has reason ``implausible_tree``
    and says why (one row with an empty target when there are no targets)."""
    if not specs:
        return _fail_all(job, out, "implausible_tree", message)
    out["targets"] = [s for s, _g in specs]
    out["rows"] = []
    for spec, _gen in specs:
        row = empty_row(job.name, spec)
        row.update(reason="_resumed" if spec in job.skip_targets else "implausible_tree", message=message)
        out["rows"].append(row)
    return out


def _resolve(job: PhantomJob, phantom, specs, verdict: Verdict) -> list[tuple[dict, object]]:
    """(row, goal or None) per target spec, the goal its ResolvedTarget: None for a resumed target,
    one that is not there, or one the plausibility ``verdict`` refuses (under a name espin is not
    sure of)."""
    gens = {b.name: b.generation for b in phantom.tree.branches}
    rows = []
    for spec, gen in specs:
        row = empty_row(job.name, spec)
        row["sweep_mode"] = job.settings.sweep_mode
        if spec in job.skip_targets:
            row["reason"] = "_resumed"
            rows.append((row, None))
            continue
        try:
            goal = resolve_target(phantom, spec)
            check_target(phantom.tree, verdict, goal.branch, spec, goal.point_mm)
        except EspinError as e:
            row.update(reason="no_target" if e.reason in ("mesh", "config") else e.reason, message=str(e))
            rows.append((row, None))
            continue
        row.update(branch=goal.branch, generation=gen if gen is not None else gens.get(goal.branch),
                   _point_mm=np.round(goal.point_mm, 3).tolist())
        rows.append((row, goal))
    return rows


def _plan_goals(job: PhantomJob, phantom, robot, rows, goals, out: dict) -> None:
    """Prepare the phantom once for all ``goals``, then plan each row's goal into the row (and
    out['plans'])."""
    try:
        prepared = PhantomPlanner(phantom, robot, job.settings.plan_settings(), goals, job.display_path)
    except EspinError as e:
        for row, goal in rows:
            if goal is not None:
                row.update(reason=e.reason, message=str(e))
        return
    out["prepare_time_s"] = prepared.prepare_time_s
    for row, goal in rows:
        if goal is None:
            continue
        row["prepare_time_s"] = prepared.prepare_time_s
        t0 = time.perf_counter()
        try:
            done = prepared.plan(goal)
        except EspinError as e:
            row.update(reason=e.reason, message=str(e), plan_time_s=time.perf_counter() - t0)
            if "refusal" in e.details:  # a proof at the search's resolution: its certificate, for espin check --refusal
                row["refusal"] = e.details["refusal"]  # kept in the item file (items/PHANTOM/TARGET.json), not the CSV
            continue
        except Exception as e:  # a solver crash on one target: report it, plan the next one
            row.update(reason="error", message=_first_line(e), plan_time_s=time.perf_counter() - t0)
            traceback.print_exc()
            continue
        _fill_row(row, done)
        try:
            d = done.plan.to_dict()
            validate_plan_dict(d)
            out["plans"][row["target"]] = d
        except Exception as e:  # a plan that does not fit the schema is a bug to report, not a result
            row.update(reachable=False, reason="error", message=f"plan file not written: {_first_line(e)}"[:300])


def _fill_row(row: dict, done: PhantomPlan) -> None:
    """The row of a certified insertion, and of its sweep or why the sweep was refused."""
    m, solver = done.insertion.metrics, done.insertion.solver
    row.update(reachable=True, reason="", message="", insertion_clearance_mm=m["min_clearance_mm"],
               plan_clearance_mm=done.plan.certificate["min_clearance_mm"],
               depth_mm=m["depth_mm"], plan_time_s=m["plan_time_s"], iterations=int(solver["iterations"]),
               tip_error_mm=m["tip_error_mm"], max_bend_deg=m["max_bend_deg"], sweep_time_s=done.sweep_time_s)
    if done.sweep_error is not None:
        row["sweep_reason"], row["message"] = done.sweep_error.reason, str(done.sweep_error)
    elif done.sweep is not None:
        sm = done.sweep.metrics
        row.update(coverage=sm.get("coverage"), uniformity_cv=sm.get("uniformity_cv"),
                   overspray=sm.get("overspray"), tracking_rms_mm=sm.get("tracking_rms_mm"),
                   sweep_min_clearance_mm=sm.get("min_clearance_mm"), sweep_reason="")
