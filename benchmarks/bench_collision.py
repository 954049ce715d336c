"""Collision model benchmark: SDF build (cold and cached), SDF vs FCL agreement, whole-body
clearance throughput (FCL capsules vs trimesh.proximity on body points), certification of a
150-knot insertion (branch and bound vs every capsule at every sample).

Mesh: ``planner.world.generator.generator.slicer_export_mesh`` (~75k faces, a 6-generation tree like a 3D Slicer
export); ``--quick`` uses the shipped default phantom (~40k faces). The motion is a real insertion
planned by ``planner.planning.insertion`` to the right main bronchus, resampled to 150 knots.
Figure: ``results/bench/collision_sdf_vs_fcl.png``.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.output import bench_out_dir
from planner.core.cache import using_cache_dir

OUT = bench_out_dir()  # the harness's --out (imported after it is set)
GOALS = {"sdf_cold_s": 5.0, "sdf_cached_s": 0.2, "certify_150_s": 0.2}


CPU = {}
"""Process CPU seconds of the fastest run of each timed step, keyed by the step's result id."""


def _timed(fn, repeat: int = 1, key: str | None = None):
    """(result, best wall seconds); the CPU seconds of that run go to CPU[key]. On a shared
    machine wall time includes waiting for a core; CPU time is what the step itself costs."""
    best, out, cpu = np.inf, None, np.inf
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = fn()
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if dt < best:
            best, cpu = dt, dc
    if key:
        CPU[key] = cpu
    return out, best


def _plan_motion(ph, robot, target_name: str):
    """A certified insertion from the project's own planner; (Q (K, 4), route, radius)."""
    from planner.planning.insertion import InsertionPlanner, routes_for
    from planner.world.targets import resolve_target

    target = resolve_target(ph, target_name)
    planner = InsertionPlanner(ph, robot, routes=routes_for([target]))
    res = planner.plan(target)
    k = res.segment.knots
    Q = np.column_stack([k["depth_mm"], k["roll_rad"], k["theta1_rad"], k["theta2_rad"]])
    return Q, target.route_points_mm, target.route_radius_mm


def _resample(Q: np.ndarray, n: int) -> np.ndarray:
    s = np.linspace(0, 1, len(Q))
    t = np.linspace(0, 1, n)
    return np.column_stack([np.interp(t, s, Q[:, j]) for j in range(4)])


def run(quick: bool = False) -> dict:
    from planner.model.body import body_model_for
    from planner.model.kinematics import entry_frame, kinematics_for
    from planner.model.robot import load_robot
    from planner.world.clearance.certify import certify_brute_force, certify_motion
    from planner.world.clearance.collision import CollisionModel
    from planner.world.clearance.sdf import build_sdf
    from planner.world.phantom import load_phantom

    with tempfile.TemporaryDirectory(prefix="espin-bench-collision-") as tmp, using_cache_dir(Path(tmp) / "cache"):
        if quick:
            ph = load_phantom("phantoms/default.stl")
            target_name = "RMB"
        else:
            from planner.world.generator.generator import slicer_export_mesh, write_phantom

            mesh, side = slicer_export_mesh(101)
            path = Path(tmp) / "slicer_airway.stl"
            write_phantom(path, mesh, side)
            ph = load_phantom(path)
            target_name = "RMB"
        robot = load_robot()
        kin = kinematics_for(robot)
        E = entry_frame(ph.entry.origin_mm, ph.entry.axis)
        Q_plan, route, radius = _plan_motion(ph, robot, target_name)

        # ---- SDF: preparation cold and cached (same band as the insertion planner uses) ----
        cm, t_model = _timed(lambda: CollisionModel.from_phantom(ph), key="model")
        band_r = np.maximum(radius, 2.0) * 1.2 + 1.0
        # cold: built from the mesh (the planned motion above already stored this very SDF, so the
        # cache is bypassed); cached: read back from that entry
        sdf, t_cold = _timed(lambda: build_sdf(cm, ph.sha256, route_mm=route, route_radius_mm=band_r, use_cache=False),
                             key="cold")
        sdf2, t_cached = _timed(lambda: build_sdf(cm, ph.sha256, route_mm=route, route_radius_mm=band_r), 3, key="cached")
        assert sdf2.from_cache and not sdf.from_cache

        # ---- agreement with FCL in the band ----
        g = np.random.default_rng(7)
        n_pts = 1500 if quick else 4000
        P = route[g.integers(0, len(route), n_pts)] + g.normal(size=(n_pts, 3)) * (np.maximum(radius.mean(), 3.0) / 2)
        exact = cm.point_signed_distance(P)
        spline = sdf(P)
        ze = (P - E[:3, 3]) @ E[:3, 2]
        band = sdf.in_band(P) & (ze > 3.0)
        near = band & (exact > -1.5) & (exact < 3.5)
        err = np.abs(spline - exact)
        pts1000 = P[:1000]
        _, t_eval = _timed(lambda: sdf.gradient(pts1000), 3)

        # ---- whole-body clearance throughput: FCL capsules vs trimesh.proximity ----
        bm = body_model_for(kin)
        Q150 = _resample(Q_plan, 150)
        caps = bm.capsules(Q150, E)
        _, t_fcl = _timed(lambda: cm.clearance(caps))
        fcl_cfg_s = len(Q150) / t_fcl
        import trimesh

        n_tm = 3 if quick else 5
        sub = Q150[:: max(len(Q150) // n_tm, 1)][:n_tm]

        def trimesh_body():
            out = []
            for q in sub:
                pts = bm.body_points(q, E)
                tube = E[:3, 3] + np.outer(np.arange(0.0, max(q[0], 0.0) + 1e-9, 1.0), E[:3, 2])
                sd = trimesh.proximity.signed_distance(ph.mesh, np.vstack([pts, tube]))
                out.append(sd.min())
            return out

        _, t_tm = _timed(trimesh_body)
        tm_cfg_s = len(sub) / t_tm

        # ---- certification of the 150-knot plan ----
        certify_motion(cm, kin, Q150, E, margin_mm=0.3)  # warm the CasADi maps
        cert, t_cert = _timed(lambda: certify_motion(cm, kin, Q150, E, margin_mm=0.3), 3, key="certify")
        if quick:
            t_brute, brute_min = None, None
        else:
            (C, _S), t_brute = _timed(lambda: certify_brute_force(cm, kin, Q150, E))
            brute_min = float(C.min())
    fig = {
        "mesh_faces": int(len(ph.mesh.faces)),
        "wall_faces": int(len(ph.wall_mesh.faces)),
        "target": target_name,
        "collision_model_s": round(t_model, 4),
        "sdf_cold_s": round(t_cold, 3),
        "sdf_cached_s": round(t_cached, 4),
        "sdf_prep_cold_s": round(t_model + t_cold, 3),
        "sdf_nodes": sdf.meta["nodes"],
        "sdf_band_nodes": sdf.meta["band_nodes"],
        "sdf_spacing_mm": sdf.spacing_mm,
        "sdf_eval_grad_us_per_point": round(t_eval / len(pts1000) * 1e6, 2),
        "sdf_vs_fcl_points": int(near.sum()),
        "sdf_vs_fcl_max_mm": float(err[near].max()),
        "sdf_vs_fcl_p99_mm": float(np.percentile(err[near], 99)),
        "sdf_vs_fcl_median_mm": float(np.median(err[near])),
        "sdf_vs_fcl_within_tol_fraction": float(np.mean(err[near] <= 0.05)),
        "capsules_per_body": len(caps.parts),
        "fcl_body_clearances_per_s": round(fcl_cfg_s, 1),
        "fcl_capsule_queries_per_s": round(int(caps.active.sum()) / t_fcl, 1),
        "trimesh_body_clearances_per_s": round(tm_cfg_s, 2),
        "fcl_vs_trimesh_speedup": round(fcl_cfg_s / tm_cfg_s, 1),
        "certify_knots": len(Q150),
        "certify_samples": cert.samples,
        "certify_exact_queries": cert.exact_queries,
        "certify_s": round(t_cert, 4),
        "certify_min_clearance_mm": cert.min_clearance_mm,
        "certify_brute_force_s": None if t_brute is None else round(t_brute, 3),
        "certify_brute_force_min_mm": brute_min,
        "certify_speedup_vs_brute_force": None if t_brute is None else round(t_brute / t_cert, 1),
        "sdf_prep_cold_cpu_s": round(CPU["model"] + CPU["cold"], 3),
        "sdf_cached_cpu_s": round(CPU["cached"], 4),
        "certify_cpu_s": round(CPU["certify"], 4),
        "goals": GOALS,
        "goals_met_wall": {
            "sdf_cold": bool(t_model + t_cold <= GOALS["sdf_cold_s"]),
            "sdf_cached": bool(t_cached <= GOALS["sdf_cached_s"]),
            "certify_150": bool(t_cert <= GOALS["certify_150_s"]),
        },
        "goals_met_cpu": {
            "sdf_cold": bool(CPU["model"] + CPU["cold"] <= GOALS["sdf_cold_s"]),
            "sdf_cached": bool(CPU["cached"] <= GOALS["sdf_cached_s"]),
            "certify_150": bool(CPU["certify"] <= GOALS["certify_150_s"]),
        },
        "cpu_count": os.cpu_count(),
        "load_avg_1min": round(os.getloadavg()[0], 2),
    }
    _figure(exact[band], spline[band], fig)
    return fig


def _figure(exact: np.ndarray, spline: np.ndarray, fig: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(parents=True, exist_ok=True)
    f, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    a.scatter(exact, spline - exact, s=3, alpha=0.5)
    a.axhline(0.05, color="r", lw=0.8, ls="--")
    a.axhline(-0.05, color="r", lw=0.8, ls="--", label="±0.05 mm (tol.sdf_vs_fcl_mm)")
    a.axvspan(-1.5, 3.5, color="g", alpha=0.08, label="near-wall band (stats)")
    a.set_xlabel("exact FCL signed distance (mm, + inside)")
    a.set_ylabel("B-spline SDF − FCL (mm)")
    a.set_ylim(-0.3, 0.3)
    a.legend(fontsize=7, loc="lower left")
    m = (exact > -1.5) & (exact < 3.5)
    b.hist(np.abs(spline - exact)[m], bins=60, log=True)
    b.axvline(0.05, color="r", lw=0.8, ls="--")
    b.set_xlabel("|SDF − FCL| (mm), points −1.5…3.5 mm from the wall")
    b.set_ylabel("points")
    f.suptitle(f"SDF vs FCL, {fig['mesh_faces']} faces, spacing {fig['sdf_spacing_mm']} mm: "
               f"max {fig['sdf_vs_fcl_max_mm']:.3f}, p99 {fig['sdf_vs_fcl_p99_mm']:.3f} mm", fontsize=9)
    f.tight_layout()
    f.savefig(OUT / "collision_sdf_vs_fcl.png", dpi=120)
    plt.close(f)
