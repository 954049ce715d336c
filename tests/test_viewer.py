"""``espin view``: the 3D viewer page (geometry checked as numbers, then drawn in a real headless
Chromium with the network off) and the 3D Slicer export."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from browser import browser, colour_pixels  # noqa: F401  (browser: the module's Chromium fixture)
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkIOXML import vtkXMLPolyDataReader

from planner.cli import main
from planner.cli.view import plan_phantom
from planner.figures import view3d
from planner.plan import load_plan

REPO = Path(__file__).resolve().parent.parent
PLAN = REPO / "results" / "batch" / "plans" / "bronchus_s003.stl" / "RMB.json"
"""A committed plan of the reference batch with an insertion and a sweep."""
PHANTOM = REPO / "phantoms" / "bronchus_s003.stl"
STATUS = "(document.getElementById('espin-status') || {textContent: ''}).textContent"


@pytest.fixture(scope="module")
def plan():
    return load_plan(PLAN)


@pytest.fixture(scope="module")
def view_scene(plan, robot):
    return view3d.scene(plan, plan_phantom(plan, str(PHANTOM)), robot, view3d.ViewSettings(face_budget=8000))


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("view") / "view.html"
    assert main(["view", str(PLAN), "--phantom", str(PHANTOM), "--out", str(out), "--faces", "8000"]) == 0
    return out


def test_tubes_have_the_radius_asked_around_their_axes():
    a = np.array([[0.0, 0, 0], [1.0, 2, 3]])
    b = np.array([[0.0, 0, 5], [4.0, 2, 3]])
    v, tri = view3d.tubes(a, b, np.array([2.5, 0.275]), 12)
    v = v.reshape(2, 2, 12, 3)
    for m, r in enumerate((2.5, 0.275)):
        d = (b[m] - a[m]) / np.linalg.norm(b[m] - a[m])
        off = v[m, 0] - a[m]
        assert np.allclose(np.linalg.norm(off - np.outer(off @ d, d), axis=1), r)
        assert np.allclose(off @ d, 0.0)
    assert tri.shape == (2 * 2 * 12, 3) and tri.max() == 2 * 2 * 12 - 1


def test_the_scene_draws_the_certified_body_and_the_wall_within_budget(plan, view_scene):
    sc = view_scene
    assert len(sc.wall_faces) <= 8000 * 1.05
    n_knots = sum(len(s) for s in plan.segments)
    assert len(sc.knot_labels) <= min(n_knots, view3d.ViewSettings().max_frames)
    assert sc.knot_labels[0] == "insertion 0" and sc.knot_labels[-1].startswith("sweep")
    # the drawn knots are certified knots: none is closer to the wall than the certificate says
    assert np.nanmin(sc.clearance_mm) >= plan.certificate["min_clearance_mm"] - 1e-6
    last_ins = max(i for i, lab in enumerate(sc.knot_labels) if lab.startswith("insertion"))
    assert np.allclose(sc.tip_mm[last_ins], plan.segment("insertion").knots["tip_mm"][-1], atol=1e-6)
    assert len(sc.track_mm) and np.isfinite(sc.jet_mm[-1]).all()
    assert {name for name, _, _ in sc.branches} >= {"Trachea", "RMB", "LMB"}


def test_the_page_is_one_file_that_fetches_nothing(page):
    html = page.read_text()
    assert page.stat().st_size < 15e6
    assert "plotly.js v" in html  # the library is inline
    assert "<script src=" not in html and "<link" not in html  # and nothing is loaded from elsewhere


def test_the_page_draws_in_chromium_without_errors_and_the_slider_moves_the_robot(browser, page):  # noqa: F811
    browser.open(page.as_uri() + "#knot=0")
    assert browser.wait(f"{STATUS}.startsWith('drawn knot=0') && {STATUS}").endswith("errors: none")
    first = browser.screenshot()
    h, w, _ = first.shape
    wall = colour_pixels(first, view3d.WALL_RGB)
    assert wall.mean() > 0.005, "no airway drawn"
    browser.evaluate("location.hash = 'knot=last'")
    status = browser.wait(f"{STATUS}.startsWith('drawn knot=') && !{STATUS}.startsWith('drawn knot=0 ') && {STATUS}")
    assert status.endswith("errors: none")
    last = browser.screenshot()
    scene_box = (slice(40, int(0.7 * h)), slice(130, int(0.85 * w)))  # not the sliders, legend or colour bar
    changed = np.abs(first[scene_box].astype(int) - last[scene_box].astype(int)).max(axis=-1) > 40
    assert changed.sum() > 300, "the robot did not move between the first and the last knot"
    assert browser.errors == []


def _read_vtp(path: Path):
    r = vtkXMLPolyDataReader()  # VTK's own reader, as Slicer reads .vtp
    r.SetFileName(str(path))
    r.Update()
    poly = r.GetOutput()
    space = poly.GetFieldData().GetAbstractArray("SPACE")
    pts = vtk_to_numpy(poly.GetPoints().GetData()) if poly.GetNumberOfPoints() else np.zeros((0, 3))
    return poly, pts, None if space is None else space.GetValue(0)


def test_the_slicer_files_load_with_vtk_and_carry_the_frame_of_the_phantom(plan, tmp_path):
    out = tmp_path / "slicer"
    assert main(["view", str(PLAN), "--phantom", str(PHANTOM), "--slicer", str(out), "--knots", "0,60,last"]) == 0
    frame = plan_phantom(plan, str(PHANTOM)).frame
    n_all = sum(len(s) for s in plan.segments)
    names = {p.name for p in out.iterdir()}
    assert names == {"robot_knot_0.vtp", "robot_knot_60.vtp", f"robot_knot_{n_all - 1}.vtp", "needle_path.vtp",
                     "centreline.vtp", "branches.mrk.json", "plan_points.mrk.json"}
    poly, pts, space = _read_vtp(out / "needle_path.vtp")
    assert space == frame and len(pts) == n_all
    n_ins = len(plan.segment("insertion"))
    assert np.allclose(pts[n_ins - 1], plan.segment("insertion").knots["tip_mm"][-1], atol=1e-6)
    body, body_pts, body_space = _read_vtp(out / f"robot_knot_{n_all - 1}.vtp")
    assert body_space == frame and body.GetNumberOfCells() > 0
    clearance = vtk_to_numpy(body.GetPointData().GetArray("clearance_mm"))
    assert clearance.min() >= plan.certificate["min_clearance_mm"] - 1e-6
    doc = json.loads((out / "plan_points.mrk.json").read_text())
    assert doc["@schema"].endswith("markups-schema-v1.0.3.json#")
    fid = doc["markups"][0]
    assert fid["type"] == "Fiducial" and fid["coordinateSystem"] == frame
    target = next(c for c in fid["controlPoints"] if c["label"].startswith("target"))
    assert np.allclose(target["position"], plan.target["point_mm"], atol=1e-9)
    branches = json.loads((out / "branches.mrk.json").read_text())["markups"][0]["controlPoints"]
    assert {"Trachea", "RMB", "LMB"} <= {c["label"] for c in branches}
    line, _, line_space = _read_vtp(out / "centreline.vtp")
    assert line_space == frame and line.GetNumberOfCells() == len(branches)
