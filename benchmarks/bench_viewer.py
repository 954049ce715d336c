"""The 3D viewer and the resident planner.

- Viewer: the page's size and the time to build it for a plan on a 460k-face airway (the default
  phantom's wall subdivided to that size: the page holds the wall decimated to the face budget, so
  its size does not grow with the input), and the time to the first frame drawn in headless
  Chromium (DevTools protocol, network off; skipped without chromium). Goal: <= 15 MB, <= 3 s.
- ``espin serve``: request to certified plan for the reachable branch targets of the default
  phantom, a new target (its planner built) and the same target again (kept), against a fresh
  ``espin plan --no-figures`` process for the same target, interleaved. Goal: median <= 0.5 s,
  p90 <= 1.0 s for a new target.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from planner.cli.serve_app import Resident
from planner.cli.view import plan_phantom
from planner.figures import view3d
from planner.model.robot import load_robot
from planner.plan import load_plan

REPO = Path(__file__).resolve().parent.parent
PLAN = REPO / "results" / "batch" / "plans" / "default.stl" / "RMB.json"
PHANTOM = REPO / "phantoms" / "default.stl"
BIG_FACES = 460_000


def _big_wall(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    v, f = np.asarray(mesh.vertices), np.asarray(mesh.faces)
    while len(f) < BIG_FACES:
        v, f = trimesh.remesh.subdivide(v, f)
    return trimesh.Trimesh(v, f, process=False)


def _first_frame_s(page: Path) -> float | None:
    sys.path.insert(0, str(REPO / "tests"))
    # the tests' DevTools driver (headless Chromium, network off)
    from browser import Browser, skip_reason

    if skip_reason():
        return None
    b = Browser()
    try:
        t0 = time.perf_counter()
        b.open(page.as_uri())
        b.wait("(document.getElementById('espin-status') || {textContent: ''}).textContent.startsWith('drawn')")
        return time.perf_counter() - t0
    finally:
        b.close()


def viewer_figures() -> dict:
    plan, robot = load_plan(PLAN), load_robot()
    phantom = plan_phantom(plan, str(PHANTOM))
    big = _big_wall(phantom.wall_mesh)
    settings = view3d.ViewSettings()
    t0 = time.perf_counter()
    sc = view3d.scene(plan, phantom, robot, settings)
    sc.wall_vertices_mm, sc.wall_faces = view3d.decimate(big, settings.face_budget)
    html = view3d.viewer_html(sc, settings)
    build_s = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as d:
        page = Path(d) / "view.html"
        page.write_text(html)
        first = _first_frame_s(page)
    return {"input_faces": int(len(big.faces)), "drawn_faces": int(len(sc.wall_faces)),
            "html_mb": round(len(html.encode()) / 1e6, 2), "build_s": round(build_s, 2),
            "first_frame_s": None if first is None else round(first, 2), "goal_html_mb": 15.0, "goal_first_frame_s": 3.0}


def _cli_plan_s(target: str) -> float:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "planner.cli", "plan", "--phantom", str(PHANTOM), "--target", target,
                            "--no-figures", "--out", d], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           env={**os.environ, "PYTHONPATH": str(REPO)})
        if r.returncode not in (0, 8):  # 8: the certified insertion written, its sweep left out (as serve answers)
            raise RuntimeError(f"espin plan --target {target} failed with exit code {r.returncode}")
        return time.perf_counter() - t0


def serve_figures(quick: bool) -> dict:
    resident = Resident(PHANTOM, load_robot())
    targets = ["RMB"] if quick else [t["name"] for t in resident.tree.suggested_targets()]
    new, again, cli, refused = [], [], [], []
    for name in targets:
        try:
            t0 = time.perf_counter()
            resident.plan(name)
            new.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            resident.plan(name)
            again.append(time.perf_counter() - t0)
        except Exception as e:  # noqa: BLE001 (a refused target is counted, not timed)
            refused.append(f"{name}: {getattr(e, 'reason', type(e).__name__)}")
            continue
        cli.append(_cli_plan_s(name))

    def stats(xs):
        return {"median_s": round(statistics.median(xs), 3), "p90_s": round(float(np.percentile(xs, 90)), 3)} if xs else {}
    return {"targets": len(targets), "refused": refused, "serve_new_target": stats(new), "serve_same_target": stats(again),
            "espin_plan_no_figures": stats(cli), "goal_new_median_s": 0.5, "goal_new_p90_s": 1.0}


def run(quick: bool = False) -> dict:
    return {"quick": quick, "viewer": viewer_figures(), "serve": serve_figures(quick)}
