"""Insertion planning: espin's planner against OMPL RRT-Connect + path simplification, on the same
targets, in one run, with the same exact FCL validity checker.

What is compared, per target (the main and lobar bronchi of the shipped phantoms that the 5 mm
robot can enter by diameter, ``AirwayTree.suggested_targets``):

- **espin**: ``InsertionPlanner.plan(target)`` (CasADi on the smooth SDF, resampled at 1 mm,
  certified by ``certify_motion``, margin raised and re-solved if needed). Its time includes the
  certification; the one-off per-phantom preparation (FCL model, SDF, NLP build) is reported
  separately.
- **RRT-Connect** (:mod:`planner.planning.seeds.rrt_connect`: OMPL, exact FCL validity, the goal
  region sampled by exact IK) with espin's bounds, from espin's start pose (needle 1 mm behind the
  entry plane, straight), with the wall-clock budget of ``RRTSettings()``. Unlike espin the RRT
  does not have to keep the depth monotone, the roll fixed or the bend change per mm bounded, nor
  point the needle along the branch; those are relaxations in its favour and the path metrics show
  what it does with them. The simplified path is certified with ``certify_motion``; a path that
  fails it counts as a failure. RRT's time includes goal sampling, the search, simplification and
  certification; its preparation (its own FCL model and the IK table) is reported separately.

Path metrics (both planners, :func:`path_metrics`): the motion is densified and re-parametrised by
the needle tip's travel ``s`` (mm, phantom frame), then sampled every 1 mm of ``s``; roughness is
the sum of squared second differences of (theta1, theta2) on that grid per mm of travel, and the
largest bend change per mm of travel; also total bend travel, roll travel and depth travelled
backwards.

Goals: success rate at least RRT-Connect's, >= 3x faster, more clearance, smoother bends, median
<= 0.5 s per target including certification. ``met`` says which hold.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.insertion_goals import goals, goals_table, whole_command
from benchmarks.output import bench_out_dir
from planner.core.cache import using_cache_dir
from planner.core.errors import EspinError
from planner.core.tolerances import tol
from planner.model.kinematics import Kinematics, kinematics_for
from planner.planning.seeds.rrt_connect import RRTConnect, RRTSettings, tip_in_phantom
from planner.world.clearance.certify import interpolate
from planner.world.geometry.polyline import arclength

FIG_DIR = bench_out_dir()  # the harness's --out (imported after it is set)
TARGET_NAMES = ("RMB", "LMB", "BI", "RUL", "RML", "RLL", "LUL", "LLL")
"""Main and lobar bronchi (and the bronchus intermedius), in this order."""
QUICK_PHANTOMS = ("phantoms/default.stl",)
QUICK_TARGETS = 3


# ---- path metrics --------------------------------------------------------------------------
def path_metrics(kin: Kinematics, Q: np.ndarray, entry2phantom: np.ndarray, grid_mm: float = 1.0) -> dict:
    """Smoothness of a motion through knots ``Q`` (K, 4), linear between knots.

    The motion is densified (``interpolate``, 0.25 mm body motion), re-parametrised by needle-tip
    travel ``s`` (mm) and sampled every ``grid_mm`` of ``s``. Returns tip_path_mm,
    bend_d2_sumsq_per_mm_rad2 (sum over the grid of ||theta[k+1] - 2 theta[k] + theta[k-1]||^2,
    divided by the tip travel), max_bend_change_deg_per_mm (largest |delta theta| of either
    section between grid points), bend_travel_deg (sum of |d theta1| + |d theta2|),
    roll_travel_deg and depth_backtrack_mm (depth travelled backwards).
    """
    S, _, _ = interpolate(kin, np.asarray(Q, float), entry2phantom, tol.certify_step_mm)
    tips = np.stack([tip_in_phantom(kin, q, entry2phantom) for q in S])
    s = arclength(tips)
    keep = np.concatenate([[True], np.diff(s) > 1e-9])  # drop repeated samples (no tip motion)
    s, S = s[keep], S[keep]
    n = max(3, int(math.floor(s[-1] / grid_mm)) + 1)
    g = np.linspace(0.0, s[-1], n)
    th = np.column_stack([np.interp(g, s, S[:, 2]), np.interp(g, s, S[:, 3])])
    d2 = th[2:] - 2 * th[1:-1] + th[:-2]
    dQ = np.diff(np.asarray(Q, float), axis=0)
    return {
        "tip_path_mm": float(s[-1]),
        "bend_d2_sumsq_per_mm_rad2": float(np.sum(d2**2) / max(s[-1], 1e-9)),
        "max_bend_change_deg_per_mm": float(math.degrees(np.max(np.abs(np.diff(th, axis=0)))) / (g[1] - g[0])),
        "bend_travel_deg": float(math.degrees(np.sum(np.abs(dQ[:, 2:])))),
        "roll_travel_deg": float(math.degrees(np.sum(np.abs(dQ[:, 1])))),
        "depth_backtrack_mm": float(np.sum(np.maximum(-dQ[:, 0], 0.0))),
    }


# ---- the benchmark -------------------------------------------------------------------------
def _targets(phantom, robot, limit: int | None):
    from planner.world.targets import resolve_target

    enterable = {t["name"] for t in phantom.tree.suggested_targets(robot_diameter_mm=2 * robot.radius_mm, max_generation=3)}
    names = [n for n in TARGET_NAMES if n in enterable]
    return [resolve_target(phantom, n) for n in (names[:limit] if limit else names)]


def _stats(x: list[float]) -> dict:
    if not x:
        return {"n": 0, "median": None, "p90": None}
    return {"n": len(x), "median": float(statistics.median(x)), "p90": float(np.percentile(x, 90))}


def run(quick: bool = False) -> dict:
    from planner.model.robot import load_robot
    from planner.problems.insertion import InsertionSettings
    from planner.world.phantom import load_phantom

    load_before = os.getloadavg()[0]
    rrt_settings = RRTSettings()
    robot = load_robot()
    kin = kinematics_for(robot)
    settings = InsertionSettings()
    phantoms = QUICK_PHANTOMS if quick else tuple(sorted(str(p) for p in Path("phantoms").glob("*.stl")))
    rows, prep = [], []
    with tempfile.TemporaryDirectory(prefix="espin-bench-insertion-") as cache:
        for path in phantoms:
            phantom = load_phantom(path)
            targets = _targets(phantom, robot, QUICK_TARGETS if quick else None)
            espin, espin_prep = _prepare_espin(phantom, robot, settings, targets, Path(cache))
            d0 = -robot.total_length_mm - settings.start_clearance_mm
            rrt = RRTConnect.for_phantom(phantom, kin, (d0, espin.tube_free_depth_mm), [d0, 0.0, 0.0, 0.0],
                                                 rrt_settings)
            prep.append({"phantom": Path(path).name, **espin_prep, "rrt_prepare_s": rrt.prepare_time_s,
                         "targets": [t.name for t in targets]})
            for target in targets:
                rows.append({"phantom": Path(path).name, "target": target.name,
                             "espin": _espin_row(espin, kin, target), "rrt": _rrt_row(rrt, kin, target)})
    out = {"loadavg_1min_before": round(load_before, 2), **summarise(rows, prep, rrt_settings, settings)}
    out["whole_command"] = whole_command()
    out["goals"] = goals(out, rows, prep)
    print(goals_table(out["goals"], out), file=sys.stderr, flush=True)
    try:
        out["figure"] = str(figure(rows, FIG_DIR / "insertion_vs_rrt.png"))
    except Exception as e:  # a figure must never hide the numbers
        out["figure"] = {"error": str(e)}
    return _rounded(out)


def _prepare_espin(phantom, robot, settings, targets, cache: Path):
    """espin's planner for ``phantom`` and its preparation times: cold (a fresh disk cache, the SDF
    built from the mesh; the NLP itself is built once per process, see ``problem_build_s``) and
    cached (the same again, the SDF read from that cache)."""
    from planner.planning.insertion import InsertionPlanner, routes_for
    from planner.problems.insertion_nlp import insertion_nlp_for

    first_problem = insertion_nlp_for.cache_info().currsize == 0
    with using_cache_dir(cache / Path(phantom.path).stem):
        cold = InsertionPlanner(phantom, robot, settings, routes=routes_for(targets))
        cached = InsertionPlanner(phantom, robot, settings, routes=routes_for(targets))
    return cached, {"espin_prepare_s": cold.prepare_time_s, "espin_prepare_cached_s": cached.prepare_time_s,
                    "espin_prepare_timings": cold.timings, "espin_prepare_cached_timings": cached.timings,
                    "problem_built_here": first_problem}


def _espin_row(espin, kin, target) -> dict:
    t0 = time.perf_counter()
    try:
        res = espin.plan(target)
    except EspinError as e:
        return {"ok": False, "time_s": time.perf_counter() - t0, "reason": getattr(e, "reason", type(e).__name__),
                "message": str(e)}
    elapsed = time.perf_counter() - t0
    Q = np.column_stack([res.segment.knots[k] for k in ("depth_mm", "roll_rad", "theta1_rad", "theta2_rad")])
    return {"ok": True, "time_s": elapsed, "certify_time_s": res.certificate.get("time_s"),
            "timings": res.solver.get("timings"),
            "min_clearance_mm": res.certificate["min_clearance_mm"],
            "tip_error_mm": res.metrics["tip_error_mm"], "solves": len(res.solver["attempts"]),
            "iterations": res.solver["iterations"], "final_q": Q[-1].tolist(),
            **path_metrics(kin, Q, espin.entry2phantom), "Q": Q}


def _rrt_row(rrt, kin, target) -> dict:
    r = rrt.plan(target.name, target.point_mm)
    row = {"ok": r.ok, "found": r.found, "status": r.status, "time_s": r.time_s,
           "search_time_s": r.search_time_s, "simplify_time_s": r.simplify_time_s,
           "certify_time_s": r.certify_time_s, "state_checks": r.state_checks,
           "motion_checks": r.motion_checks, "goal_samples": r.goal_samples}
    if r.found:
        row.update(min_clearance_mm=r.min_clearance_mm, tip_error_mm=r.tip_error_mm,
                   knots=len(r.Q), final_q=r.Q[-1].tolist(), **path_metrics(kin, r.Q, rrt.entry2phantom), Q=r.Q)
    return row


def summarise(rows: list[dict], prep: list[dict], rrt_settings: RRTSettings, settings) -> dict:
    """The figures of the run: per planner, ratios on the targets both solved, goals met."""
    out: dict = {"cpus": os.cpu_count(), "loadavg_1min_after": round(os.getloadavg()[0], 2),
                 "settings": {"margin_mm": settings.margin_mm, "tip_tolerance_mm": settings.tip_tolerance_mm,
                              "rrt_time_limit_s": rrt_settings.time_limit_s,
                              "rrt_simplify_time_s": rrt_settings.simplify_time_s,
                              "rrt_range": rrt_settings.range_mm or "ompl default", "rrt_seed": rrt_settings.seed}}
    n = len(rows)
    for who in ("espin", "rrt"):
        ok = [r[who] for r in rows if r[who]["ok"]]
        out[who] = {
            "targets": n, "succeeded": len(ok), "success_rate": len(ok) / n if n else None,
            "time_s_all": _stats([r[who]["time_s"] for r in rows]),
            "time_s_succeeded": _stats([o["time_s"] for o in ok]),
            **({"search_time_s_succeeded": _stats([o["search_time_s"] for o in ok]),
                "simplify_time_s_succeeded": _stats([o["simplify_time_s"] for o in ok])} if who == "rrt" else {}),
            "min_clearance_mm_median": _stats([o["min_clearance_mm"] for o in ok])["median"],
            "bend_d2_sumsq_per_mm_rad2_median": _stats([o["bend_d2_sumsq_per_mm_rad2"] for o in ok])["median"],
            "max_bend_change_deg_per_mm_median": _stats([o["max_bend_change_deg_per_mm"] for o in ok])["median"],
        }
    out["espin"]["prepare_s_per_phantom"] = _stats([p["espin_prepare_s"] for p in prep])
    out["espin"]["prepare_cached_s_per_phantom"] = _stats([p["espin_prepare_cached_s"] for p in prep])
    out["rrt"]["prepare_s_per_phantom"] = _stats([p["rrt_prepare_s"] for p in prep])
    both = [r for r in rows if r["espin"]["ok"] and r["rrt"]["ok"]]
    ratio = {"targets_both_solved": len(both)}
    if both:
        def med(f):
            return float(statistics.median([f(r) for r in both]))

        ratio.update(
            rrt_over_espin_time_median=med(lambda r: r["rrt"]["time_s"] / r["espin"]["time_s"]),
            rrt_search_only_over_espin_time_median=med(lambda r: r["rrt"]["search_time_s"] / r["espin"]["time_s"]),
            espin_minus_rrt_clearance_mm_median=med(lambda r: r["espin"]["min_clearance_mm"] - r["rrt"]["min_clearance_mm"]),
            espin_over_rrt_roughness_median=med(lambda r: r["espin"]["bend_d2_sumsq_per_mm_rad2"]
                                                / max(r["rrt"]["bend_d2_sumsq_per_mm_rad2"], 1e-12)),
            espin_over_rrt_max_bend_change_median=med(lambda r: r["espin"]["max_bend_change_deg_per_mm"]
                                                      / max(r["rrt"]["max_bend_change_deg_per_mm"], 1e-12)),
            espin_more_clearance_fraction=sum(r["espin"]["min_clearance_mm"] > r["rrt"]["min_clearance_mm"] for r in both) / len(both),
        )
    out["espin_vs_rrt"] = ratio
    e, r = out["espin"], out["rrt"]
    out["met"] = {
        "success_rate_ge_rrt": n > 0 and e["succeeded"] >= r["succeeded"],
        "ge_3x_faster": bool(both) and ratio["rrt_over_espin_time_median"] >= 3.0,
        "more_clearance": bool(both) and ratio["espin_minus_rrt_clearance_mm_median"] > 0,
        "smoother_bends": bool(both) and ratio["espin_over_rrt_roughness_median"] < 1,
        "median_le_0.5s": e["time_s_succeeded"]["median"] is not None and e["time_s_succeeded"]["median"] <= 0.5,
    }
    out["phantoms"] = prep
    out["rows"] = [{"phantom": x["phantom"], "target": x["target"],
                    "espin": {k: v for k, v in x["espin"].items() if k != "Q"},
                    "rrt": {k: v for k, v in x["rrt"].items() if k != "Q"}} for x in rows]
    return out


def figure(rows: list[dict], out_path: Path) -> Path:
    """Time, clearance and roughness of every target either planner solved, and the bend paths of
    the solved target that bends most. Targets neither solved are counted in the title."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from planner.core.atomic import atomic_write_bytes

    shown = [r for r in rows if r["espin"]["ok"] or r["rrt"]["ok"]]
    labels = [f"{r['phantom'].removesuffix('.stl').removeprefix('bronchus_')} {r['target']}" for r in shown]
    x = np.arange(len(shown))
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    n_e = sum(r["espin"]["ok"] for r in rows)
    n_r = sum(r["rrt"]["ok"] for r in rows)
    fig.suptitle(f"{len(rows)} targets: espin solved {n_e}, RRT-Connect {n_r}; the {len(rows) - len(shown)} "
                 "neither solved are left out (espin's reason for each is in insertion.json)", fontsize=10)

    def bars(ax, key, ylabel, log=False, floor=None):
        for k, (who, colour) in enumerate((("espin", "C0"), ("rrt", "C1"))):
            vals = [r[who].get(key, np.nan) if (r[who]["ok"] or key == "time_s") else np.nan for r in shown]
            if floor is not None:
                vals = [max(v, floor) for v in vals]
            ax.bar(x + (k - 0.5) * 0.4, vals, 0.4, color=colour, label="espin" if who == "espin" else "RRT-Connect + simplify")
            for xi, r in zip(x, shown, strict=True):
                if not r[who]["ok"]:
                    ax.annotate("×", (xi + (k - 0.5) * 0.4, 0), xycoords=("data", "axes fraction"), ha="center",
                                va="bottom", color=colour, fontsize=12)
        ax.set_xticks(x, labels, fontsize=7, rotation=90)
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
        ax.grid(axis="y", alpha=0.3)

    bars(axes[0, 0], "time_s", "time per target (s), incl. certification", log=True)
    search = [r["rrt"]["search_time_s"] if r["rrt"]["found"] else np.nan for r in shown]
    axes[0, 0].plot(x + 0.2, search, "k_", markersize=10, mew=2, label="RRT-Connect search alone")
    axes[0, 0].axhline(0.5, color="0.4", lw=0.8, ls=":", label="goal 0.5 s")
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title("planning time (× = failed)")
    bars(axes[0, 1], "min_clearance_mm", "certified min clearance (mm)")
    axes[0, 1].set_title("minimum clearance (FCL certificate; margin 0.3 mm)")
    bars(axes[1, 0], "bend_d2_sumsq_per_mm_rad2", "Σ‖Δ²θ‖² per mm of tip travel (rad²)", log=True, floor=1e-10)
    axes[1, 0].set_title("bend-path roughness (1 mm grid of tip travel; floor 1e-10)")
    ax = axes[1, 1]
    both = [r for r in shown if r["espin"]["ok"] and r["rrt"]["ok"]]
    if both:
        r = max(both, key=lambda r: r["espin"]["bend_travel_deg"])
        for who, style in (("espin", "-"), ("rrt", "--")):
            Q = r[who]["Q"]
            d = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(Q[:, 0])))])
            ax.plot(d, np.degrees(Q[:, 2]), "C2" + style, label=f"{who} θ1")
            ax.plot(d, np.degrees(Q[:, 3]), "C3" + style, label=f"{who} θ2")
            ax.plot(d, np.degrees(Q[:, 1] - Q[-1, 1]), "0.5", ls=style, lw=0.8, label=f"{who} roll − final roll")
        ax.set_xlabel("depth travelled (mm)")
        ax.set_ylabel("angle (deg)")
        ax.set_title(f"bend paths, {r['phantom'].removesuffix('.stl')} {r['target']}")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out_path, buf.getvalue())
    return out_path


def _rounded(x):
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, float):
        return float(f"{x:.4g}") if math.isfinite(x) else None
    return x
