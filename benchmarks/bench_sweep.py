"""Bench sweep: solve time per mode, tracking against the whole-tick limit, and fill
against a plain raster and a plain spiral of the same duration, all in one run.

Goals: trace (one loop, >= 200 knots) <= 0.2 s, fill <= 3 s, tracking RMS <= 1.2 x the whole-tick
limit, fill better than both baselines on uniformity CV and on overspray. ``met`` says which hold.
The alternative a user would pick for trace is point-wise inverse kinematics rounded to ticks
(no optimiser, no rate or acceleration limits): its time and error are reported beside ours.
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from benchmarks.output import bench_out_dir
from planner.model.robot import load_robot
from planner.problems.sweep import Ellipse, SweepSettings, limit_violations
from planner.problems.sweep_problem import SweepProblem

FIG_DIR = bench_out_dir()  # the harness's --out (imported after it is set)


def _timed(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times), min(times)


def run(quick: bool = False) -> dict:
    robot = load_robot()
    reps = 3 if quick else 7
    out: dict = {}

    # -- trace: the paper's ellipse, one loop ------------------------------------------------
    t0 = time.perf_counter()
    problem = SweepProblem(robot)
    trace_s = SweepSettings(mode="trace", ellipse=Ellipse(40, 25), loops=1, speed_mm_s=10.0)
    first = problem.solve(trace_s)  # builds the solver
    build_and_first_s = time.perf_counter() - t0
    res, med_total, _ = _timed(lambda: problem.solve(trace_s, warm_start=None), reps)
    ipopt_times = []
    for _ in range(reps):
        ipopt_times.append(problem.solve(trace_s).solver["time_s"])
    m = res.metrics
    # The user's alternative: inverse kinematics of every reference point, rounded to ticks
    # (of the jet-on trace, after the jet-off lead-in, as ours is measured).
    _, main_s = problem.lead_in(trace_s)
    ref = problem.reference(main_s)

    def ik_round():
        th, _ = problem.jet.bend_for_footprint(ref.uv_mm, trace_s.standoff_mm)
        return problem.quantise(th)

    (ticks_ik, held_ik), ik_med, _ = _timed(ik_round, reps)
    uv_ik, _, _ = problem.jet.footprint(held_ik, trace_s.standoff_mm)
    ik_rms = float(np.sqrt(np.mean(np.sum((uv_ik - ref.uv_mm) ** 2, axis=1))))
    out["trace"] = {
        "knots": m["knots"], "duration_s": m["duration_s"],
        "ipopt_solve_s_median": statistics.median(ipopt_times),
        "solve_end_to_end_s_median": med_total,
        "build_and_first_solve_s": build_and_first_s,
        "iterations": res.solver["iterations"],
        "tracking_rms_mm": m["tracking_rms_mm"], "tracking_max_mm": m["tracking_max_mm"],
        "tick_limit_rms_mm": m["tracking_limit_rms_mm"],
        "tracking_over_tick_limit": m["tracking_rms_mm"] / m["tracking_limit_rms_mm"],
        "tick_footprint_mm": m["tick_footprint_mm"],
        "ik_round_s_median": ik_med, "ik_round_tracking_rms_mm": ik_rms,
        "ik_round_limit_violations": len(limit_violations(ref.t_s, held_ik, problem.limits, main_s.start_theta_rad)),
        "lead_in_s": m["lead_in_s"], "jet_on_s": m["jet_on_s"], "coverage": m["coverage"], "overspray": m["overspray"],
        "violations": len(res.violations),
    }
    del first

    # -- fill against the plain baselines of the same duration ---------------------------------
    fill_s = SweepSettings(mode="fill", ellipse=Ellipse(40, 25))
    t0 = time.perf_counter()
    fill_problem = SweepProblem(robot)
    fill = fill_problem.solve(fill_s)
    fill_cold_s = time.perf_counter() - t0
    warm, warm_med, _ = _timed(lambda: fill_problem.solve(fill_s, warm_start=fill), max(2, reps // 2))
    raster = fill_problem.track(fill_s, fill_problem.reference(fill_s, "raster"))
    spiral = fill_problem.track(fill_s, fill_problem.reference(fill_s, "spiral"))

    def dep(r):
        return {k: r.metrics[k] for k in ("uniformity_cv", "overspray", "coverage", "duration_s", "mean_density_g_m2")}

    out["fill"] = {
        "knots": fill.metrics["knots"],
        "cold_solve_s_incl_build_and_spiral_start": fill_cold_s,
        "ipopt_solve_s_cold": fill.solver["time_s"], "iterations_cold": fill.solver["iterations"],
        "status_cold": fill.solver["status"],
        "warm_solve_s_median": warm_med, "iterations_warm": warm.solver["iterations"],
        "fill": dep(fill), "raster": dep(raster), "spiral": dep(spiral),
        "cv_ratio_vs_raster": fill.metrics["uniformity_cv"] / raster.metrics["uniformity_cv"],
        "cv_ratio_vs_spiral": fill.metrics["uniformity_cv"] / spiral.metrics["uniformity_cv"],
        "overspray_ratio_vs_raster": fill.metrics["overspray"] / raster.metrics["overspray"],
        "overspray_ratio_vs_spiral": fill.metrics["overspray"] / spiral.metrics["overspray"],
        "violations": len(fill.violations),
    }
    fb = out["fill"]
    out["met"] = {
        "trace_le_0.2s": out["trace"]["ipopt_solve_s_median"] <= 0.2,
        "trace_end_to_end_le_0.2s": out["trace"]["solve_end_to_end_s_median"] <= 0.2,
        "fill_le_3s": fb["cold_solve_s_incl_build_and_spiral_start"] <= 3.0,
        "tracking_le_1.2x_tick_limit": out["trace"]["tracking_over_tick_limit"] <= 1.2,
        "fill_beats_raster_and_spiral_cv": max(fb["cv_ratio_vs_raster"], fb["cv_ratio_vs_spiral"]) < 1,
        "fill_beats_raster_and_spiral_overspray": max(fb["overspray_ratio_vs_raster"], fb["overspray_ratio_vs_spiral"]) < 1,
    }

    try:
        from planner.figures import sweep as sweep_figures

        out["figures"] = {
            "fill_vs_baselines": str(sweep_figures.comparison_figure(
                {"fill (optimised)": fill, "raster": raster, "spiral": spiral}, FIG_DIR / "sweep_fill_vs_baselines.png")),
            "trace_deposition": str(sweep_figures.deposition_figure(res, FIG_DIR / "sweep_trace_deposition.png")),
        }
    except Exception as e:  # a figure must never hide the numbers
        out["figures"] = {"error": str(e)}
    return _rounded(out)


def _rounded(x):
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, float):
        return float(f"{x:.4g}")
    return x
