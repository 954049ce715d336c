"""Phantom preparation: load + airway tree for a 75k-face "3D Slicer export", cold and cached;
and the whole cold ``phantom info`` command on real CT label maps and big STLs, against the
loader of a pinned earlier commit in the same run.

Cold: a fresh cache folder, so the loader repairs the mesh and finds the entry, and the tree is
extracted (voxels, skeleton, graph, radii). Cached: the same file again with the caches of the cold
run (keyed by the mesh sha256). The alternative a user would pick for the voxel stage is
trimesh's own ``voxelized(pitch).fill()``; it is timed on the same mesh and pitch for the ratio.
The SDF part of preparation belongs to the collision benchmark.

Real data (``real``, when ``$ESPIN_REAL_DATA`` holds ``med-mpd-lidc``): each patient's
``bronchialTree.nii.gz`` (512 x ~400 x ~450 voxels) and an STL of about 350k faces meshed from it
by marching cubes at a finer pitch, each through ``python -m planner.cli phantom info FILE`` in a
subprocess with a fresh cache: wall and CPU seconds and peak resident memory (the child's
``ru_maxrss``), for this tree and for the code of :data:`BASELINE_COMMIT` (extracted with
``git archive`` into a temporary folder), one after the other, so both see the same machine load.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.output import bench_out_dir
from planner.core.cache import using_cache_dir

BASELINE_COMMIT = "753ba3f262be2ddfd397b39863dacc0c2e39f471"
"""The loader before the label-map crop, the slab reader and the cell-grid ray fans."""
REPO_ROOT = Path(__file__).resolve().parent.parent
STL_FACES = 350_000
"""About how many faces the big STLs get."""
GOALS = {"label_map_cold_s": 10.0, "label_map_peak_mb": 600.0, "stl_cold_s": 5.0}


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
    out["real"] = real_data(quick)
    return out


def real_data(quick: bool) -> dict:
    """Cold ``phantom info`` of the real label maps and their big STLs, this tree against
    :data:`BASELINE_COMMIT` (``{"skipped": why}`` without the data)."""
    root = Path(os.environ.get("ESPIN_REAL_DATA", "")) / "med-mpd-lidc"
    maps = sorted(root.glob("patient*/bronchialTree.nii.gz")) if os.environ.get("ESPIN_REAL_DATA") else []
    if not maps:
        return {"skipped": "no med-mpd-lidc label maps under $ESPIN_REAL_DATA"}
    maps = maps[:1] if quick else maps
    rows = []
    with tempfile.TemporaryDirectory(prefix="espin-bench-real-") as tmp:
        tmp = Path(tmp)
        base = _baseline_tree(tmp / "baseline")
        for lm in maps:
            stl = tmp / f"{lm.parent.name}.stl"
            faces = _big_stl(lm, stl)
            for kind, path in (("label_map", lm), ("stl", stl)):
                row = {"patient": lm.parent.name, "kind": kind, "faces": faces if kind == "stl" else None,
                       "espin": _cold_info(REPO_ROOT, path, tmp)}
                if base is not None:
                    row["baseline"] = _cold_info(base, path, tmp)
                    row["time_ratio"] = round(row["baseline"]["wall_s"] / max(row["espin"]["wall_s"], 1e-9), 2)
                    row["cpu_ratio"] = round(row["baseline"]["cpu_s"] / max(row["espin"]["cpu_s"], 1e-9), 2)
                    row["memory_ratio"] = round(row["baseline"]["peak_mb"] / max(row["espin"]["peak_mb"], 1e-9), 2)
                rows.append(row)
                print(f"prepare real: {row}", file=sys.stderr, flush=True)
    return {"baseline_commit": BASELINE_COMMIT if base is not None else None, "goals": GOALS, "rows": rows,
            "cpus": os.cpu_count(), "load_avg": [round(x, 2) for x in os.getloadavg()]}


def _baseline_tree(dest: Path) -> Path | None:
    """The source tree of :data:`BASELINE_COMMIT` extracted into ``dest`` (None without git or
    the commit)."""
    dest.mkdir(parents=True)
    try:
        archive = subprocess.run(["git", "-C", str(REPO_ROOT), "archive", BASELINE_COMMIT], capture_output=True,
                                 check=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dest)], input=archive, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return dest


_MEASURE = """import json, os, subprocess, sys, time
t0 = time.perf_counter()
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
_pid, status, usage = os.wait4(p.pid, 0)
print(json.dumps({"wall_s": round(time.perf_counter() - t0, 2), "cpu_s": round(usage.ru_utime + usage.ru_stime, 2),
                  "peak_mb": round(usage.ru_maxrss / 1024, 1), "rc": os.waitstatus_to_exitcode(status)}))
"""
"""Runs a command and prints its wall s, CPU s and peak MB: started from this small process, the
command's ``ru_maxrss`` is its own (Linux counts the memory of the process a child was forked
from before its exec, here the benchmark's hundreds of MB)."""


def _cold_info(tree: Path, path: Path, tmp: Path) -> dict:
    """Wall s, CPU s and peak MB of ``phantom info path`` run from source ``tree``, fresh cache."""
    cache = Path(tempfile.mkdtemp(prefix="cache-", dir=tmp))
    env = dict(os.environ, PYTHONPATH=str(tree), ESPIN_CACHE_DIR=str(cache))
    cmd = [sys.executable, "-c", _MEASURE, sys.executable, "-m", "planner.cli", "phantom", "info", str(path)]
    out = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def _big_stl(label_map: Path, out: Path) -> int:
    """Write an STL of about :data:`STL_FACES` faces meshed from ``label_map`` (its airway label
    resampled at a pitch chosen for that, smoothed, marching cubes); returns its face count."""
    import trimesh
    from scipy import ndimage
    from skimage.measure import marching_cubes

    from planner.world.mesh import label_map as lm

    av = lm.read_airway_voxels(label_map, ".nii.gz")
    vox2phys = av.vox2phys
    spacing = np.linalg.norm(vox2phys[:3, :3], axis=0)
    crop = np.pad(av.mask.astype(np.float32), 2)
    pitch = 0.8
    for _ in range(2):  # faces go as 1 / pitch^2: a coarse try, then the pitch for STL_FACES
        step = pitch / spacing
        shape = tuple(np.floor((np.asarray(crop.shape) - 1) / step).astype(int) + 1)
        fine = np.pad(ndimage.gaussian_filter(lm.resample_linear(crop, step, shape), 0.6), 1)
        verts, faces, _n, _v = marching_cubes(fine, 0.5)
        pitch *= float(np.sqrt(len(faces) / STL_FACES))
    phys = (av.offset_ijk - 2 + (verts - 1.0) * step) @ vox2phys[:3, :3].T + vox2phys[:3, 3]
    trimesh.Trimesh(phys, faces, process=False).export(out)
    return int(len(faces))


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
