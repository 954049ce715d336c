"""Where the optimiser fails: espin's push search (a path, a proof at its resolution, or "tight")
against OMPL RRT-Connect with its default budget, on the same targets, in one run.

The robot is docs/design.md's answer (two coplanar ±60° sections of 35 mm, a 4 mm body), on the
calibrated phantoms' main and lobar bronchi, the tube on the entry axis (RRT-Connect has no tilt).
Per target: espin's whole ``InsertionPlanner.plan`` (NLP, then the final-pose and push searches
where it fails, certification) and its answer: ``planned`` (by the NLP), ``searched`` (planned
from the search's path), ``proof`` (``no_clear_pose`` or ``no_push_at_resolution``: no push at
the stated resolution) or ``tight`` (``tight_at_resolution``: no proof, no path), or another
refusal (``other``); RRT-Connect's time and whether it found a certified path (it never proves
that none exists: it stops at its budget).

The figures of interest are on the targets where espin's NLP failed: how often each planner gives
an answer a designer can act on (a certified path or a proof), and how long it takes. Without
``--quick`` espin also plans the same targets with the tube allowed to tilt 10° (``tilted``: no
alternative runs there), where the search's orientations grow from 38 rolls to 38 x 122 tilts
and most of a design sweep's time goes.
"""

from __future__ import annotations

import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.bench_insertion import TARGET_NAMES
from planner.core.errors import EspinError
from planner.model.kinematics import kinematics_for
from planner.planning.seeds.rrt_connect import RRTConnect, RRTSettings

PHANTOMS = ("phantoms/bronchus_s003.stl", "phantoms/bronchus_s005.stl")
QUICK_PHANTOMS = ("phantoms/bronchus_s005.stl",)
QUICK_TARGETS = ("RMB", "RML", "LUL")
DESIGN = ["bend_limit_deg=60", "section_length_mm=35", "outer_diameter_mm=4", "section_plane_offset_deg=0"]
PROOFS = ("no_clear_pose", "no_push_at_resolution")
TILT_DEG = 10.0


def design_robot():
    """The Robot of :data:`DESIGN` (planner.batch.design_space, as ``espin design`` builds it)."""
    from planner.batch.design_space import designs, parse_vary

    (d,) = designs(parse_vary(DESIGN))
    return d.robot


def espin_answer(planner, target) -> dict:
    """espin's answer for one target and its time, s."""
    t0 = time.perf_counter()
    try:
        res = planner.plan(target)
    except EspinError as e:
        reason = getattr(e, "reason", type(e).__name__)
        kind = "proof" if reason in PROOFS else "tight" if reason == "tight_at_resolution" else "other"
        return {"answer": kind, "reason": reason, "time_s": time.perf_counter() - t0}
    kind = "searched" if "search" in res.solver else "planned"
    return {"answer": kind, "time_s": time.perf_counter() - t0, "min_clearance_mm": res.certificate["min_clearance_mm"]}


def _tilted_summary(rows: list[dict]) -> dict:
    """espin with the tube allowed to tilt: answers and times, s (all targets; the NLP's misses)."""
    missed = [r for r in rows if r["answer"] != "planned"]
    return {"tilt_deg": TILT_DEG, "targets": len(rows),
            "answers": {k: sum(r["answer"] == k for r in rows) for k in ("planned", "searched", "proof", "tight", "other")},
            "nlp_failed_time_s_median": _median([r["time_s"] for r in missed]),
            "nlp_failed_time_s_max": max((r["time_s"] for r in missed), default=None),
            "rows": [{k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()} for r in rows]}


def _median(x):
    return float(statistics.median(x)) if x else None


def summarise(rows: list[dict]) -> dict:
    """Counts and times over every target and over those where espin's NLP failed."""
    failed = [r for r in rows if r["espin"]["answer"] != "planned"]
    acted = [r for r in failed if r["espin"]["answer"] in ("searched", "proof")]
    rrt_found = [r for r in failed if r["rrt"]["ok"]]
    out = {
        "targets": len(rows),
        "nlp_failed": len(failed),
        "espin_answers": {k: sum(r["espin"]["answer"] == k for r in rows) for k in ("planned", "searched", "proof", "tight", "other")},
        "nlp_failed_espin_actionable": len(acted),
        "nlp_failed_rrt_found": len(rrt_found),
        "nlp_failed_espin_time_s_median": _median([r["espin"]["time_s"] for r in failed]),
        "nlp_failed_rrt_time_s_median": _median([r["rrt"]["time_s"] for r in failed]),
        "rrt_found_all": sum(r["rrt"]["ok"] for r in rows),
        "espin_reached_all": sum(r["espin"]["answer"] in ("planned", "searched") for r in rows),
    }
    both = [(r["espin"]["time_s"], r["rrt"]["time_s"]) for r in failed]
    out["nlp_failed_espin_over_rrt_time_median"] = _median([a / b for a, b in both if b > 0])
    return out


def run(quick: bool = False) -> dict:
    from planner.planning.insertion import InsertionPlanner, routes_for
    from planner.problems.insertion import InsertionSettings
    from planner.world.phantom import load_phantom
    from planner.world.targets import resolve_target

    robot = design_robot()
    kin = kinematics_for(robot)
    settings = InsertionSettings()
    tilted = InsertionSettings(max_tilt_rad=math.radians(TILT_DEG))
    rrt_settings = RRTSettings()
    rows, tilted_rows = [], []
    for path in QUICK_PHANTOMS if quick else PHANTOMS:
        phantom = load_phantom(path)
        names = QUICK_TARGETS if quick else TARGET_NAMES
        targets = [resolve_target(phantom, n) for n in names if n in phantom.tree.names()]
        espin = InsertionPlanner(phantom, robot, settings, routes=routes_for(targets))
        d0 = -robot.total_length_mm - settings.start_clearance_mm
        rrt = RRTConnect.for_phantom(phantom, kin, (d0, espin.tube_free_depth_mm), [d0, 0.0, 0.0, 0.0], rrt_settings)
        for target in targets:
            r = rrt.plan(target.name, target.point_mm)
            row = {"phantom": Path(path).name, "target": target.name, "espin": espin_answer(espin, target),
                   "rrt": {"ok": bool(r.ok), "status": r.status, "time_s": r.time_s}}
            print(f"  {row['phantom']} {target.name}: espin {row['espin']['answer']} {row['espin']['time_s']:.1f} s, "
                  f"RRT-Connect {'path' if r.ok else r.status} {r.time_s:.1f} s", file=sys.stderr, flush=True)
            rows.append(row)
        if not quick:
            espin_tilted = InsertionPlanner(phantom, robot, tilted, routes=routes_for(targets))
            tilted_rows += [{"phantom": Path(path).name, "target": t.name, **espin_answer(espin_tilted, t)}
                            for t in targets]
    return {"tilted": _tilted_summary(tilted_rows), "design": DESIGN, "rrt_settings": {"time_limit_s": rrt_settings.time_limit_s,
                                               "simplify_time_s": rrt_settings.simplify_time_s},
            **summarise(rows), "rows": [{**r, "espin": {k: (round(v, 3) if isinstance(v, float) else v)
                                                       for k, v in r["espin"].items()}} for r in rows],
            "rrt_time_s_all_median": _median([r["rrt"]["time_s"] for r in rows]),
            "espin_time_s_all_p90": float(np.percentile([r["espin"]["time_s"] for r in rows], 90)) if rows else None}
