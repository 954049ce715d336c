"""Phantom preparation: load + airway tree for a 75k-face "3D Slicer export", cold and cached.

Cold: a fresh cache folder, so the loader repairs the mesh and finds the entry, and the tree is
extracted (voxels, skeleton, graph, radii). Cached: the same file again with the caches of the cold
run (keyed by the mesh sha256). The alternative a user would pick for the voxel stage is
trimesh's own ``voxelized(pitch).fill()``; it is timed on the same mesh and pitch for the ratio.
The SDF part of preparation belongs to the collision benchmark.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

from benchmarks.output import bench_out_dir
from planner.core.cache import using_cache_dir


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def run(quick: bool = False) -> dict:
    from planner.world.airway.airway import airway_tree
    from planner.world.generator.generator import slicer_export_mesh, write_phantom
    from planner.world.geometry.voxels import voxelize_interior
    from planner.world.phantom import load_phantom

    with tempfile.TemporaryDirectory(prefix="espin-bench-prepare-") as tmp, using_cache_dir(Path(tmp) / "cache"):
        (mesh, side), t_gen = _timed(lambda: slicer_export_mesh(101))
        path = Path(tmp) / "slicer_airway.stl"
        side = {k: v for k, v in side.items() if k not in ("entry",)}  # derive the entry, like a real export
        write_phantom(path, mesh, side)
        ph, t_load_cold = _timed(lambda: load_phantom(path))
        tree, t_tree_cold = _timed(lambda: airway_tree(ph))
        ph2, t_load_cached = _timed(lambda: load_phantom(path))
        tree2, t_tree_cached = _timed(lambda: airway_tree(ph2))
        assert tree2.names() == tree.names()
        pitch = tree.settings.pitch_mm
        (_inside, _lo), t_vox = _timed(lambda: voxelize_interior(ph.mesh, pitch))
        alt_pitch = pitch if not quick else 2 * pitch
        if quick:
            (_inside, _lo), t_vox_q = _timed(lambda: voxelize_interior(ph.mesh, alt_pitch))
        else:
            t_vox_q = t_vox
        _, t_trimesh_vox = _timed(lambda: ph.mesh.voxelized(alt_pitch).fill())
    cold = t_load_cold + t_tree_cold
    cached = t_load_cached + t_tree_cached
    out = {
        "mesh_faces": int(len(mesh.faces)),
        "mesh_extent_mm": [round(float(v), 1) for v in mesh.extents],
        "tree_pitch_mm": pitch,
        "branches": len(tree.branches),
        "generate_s": round(t_gen, 3),
        "load_cold_s": round(t_load_cold, 3),
        "tree_cold_s": round(t_tree_cold, 3),
        "prepare_cold_s": round(cold, 3),
        "load_cached_s": round(t_load_cached, 4),
        "tree_cached_s": round(t_tree_cached, 4),
        "prepare_cached_s": round(cached, 4),
        "cold_over_cached": round(cold / max(cached, 1e-9), 1),
        "voxelize_s": round(t_vox, 3),
        "voxel_compare_pitch_mm": alt_pitch,
        "voxelize_ray_parity_s": round(t_vox_q, 3),
        "voxelize_trimesh_fill_s": round(t_trimesh_vox, 3),
        "trimesh_over_ray_parity": round(t_trimesh_vox / max(t_vox_q, 1e-9), 1),
        "goal_cold_s": 5.0,
        "goal_cached_s": 0.2,
    }
    _figure(out)
    return out


def _figure(fig: dict) -> None:
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from planner.core.atomic import atomic_write_bytes

    f, ax = plt.subplots(figsize=(6, 3.2))
    labels = ["load cold", "tree cold", "load cached", "tree cached"]
    vals = [fig["load_cold_s"], fig["tree_cold_s"], fig["load_cached_s"], fig["tree_cached_s"]]
    ax.barh(labels, vals, color=["#2874a6", "#2874a6", "#229954", "#229954"])
    ax.axvline(fig["goal_cold_s"], color="#c0392b", ls="--", lw=1, label="goal cold 5 s")
    ax.axvline(fig["goal_cached_s"], color="#e67e22", ls=":", lw=1, label="goal cached 0.2 s")
    ax.set_xscale("log")
    ax.set_xlabel("seconds (log)")
    ax.set_title(f"phantom preparation, {fig['mesh_faces']} faces, pitch {fig['tree_pitch_mm']} mm", fontsize=9)
    ax.legend(fontsize=7)
    f.tight_layout()
    buf = io.BytesIO()
    f.savefig(buf, format="png", dpi=110)
    plt.close(f)
    atomic_write_bytes(bench_out_dir() / "prepare.png", buf.getvalue())
