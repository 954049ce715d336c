"""Lesions as targets (planner.world.lesion, planner.planning.lesion_route, ``espin plan --lesion``):
closed forms on a straight tube, bad input refused before anything is written, and the five
med-mpd-lidc patients (each a bronchial tree and a nodule label map) planned or refused."""

from __future__ import annotations

import json
import math

import nibabel
import numpy as np
import pytest
import trimesh
from lumens import straight_lumen
from realdata import find_real_file, skip_reason

from planner.batch.rows import read_summary
from planner.cli import main
from planner.core.errors import ConfigError, InfeasibleError, MeshError
from planner.model.robot import load_robot
from planner.planning.lesion_route import (
    LesionRouteSettings,
    candidates,
    check_reached,
    closest_wall,
    plan_lesion,
    rank_bronchi,
    spot_radius_mm,
)
from planner.planning.pipeline import PlanSettings
from planner.world.lesion import parse_point, read_lesion
from planner.world.phantom import load_phantom

RADIUS_MM = 8.0
"""The straight tube's lumen radius, mm (along +z from the entry at the origin, 200 mm long)."""


def _write_tube(path):
    lumen = straight_lumen(radius_mm=RADIUS_MM, length_mm=200.0)
    lumen.mesh.export(path)
    path.with_suffix(".json").write_text(json.dumps({"units": "mm", "entry": {"origin_mm": [0, 0, 0], "axis": [0, 0, 1]}}))
    return path


def _write_sphere(path, centre, radius_mm):
    s = trimesh.creation.icosphere(subdivisions=4, radius=radius_mm)
    s.apply_translation(centre)
    s.export(path)
    return path


@pytest.fixture(scope="module")
def tube(tmp_path_factory):
    d = tmp_path_factory.mktemp("lesion_tube")
    path = _write_tube(d / "tube.stl")
    return d, path, load_phantom(path)


def test_point_texts_with_negatives():
    np.testing.assert_allclose(parse_point("-12.5,3,-0.25"), [-12.5, 3.0, -0.25])
    assert parse_point("lesion.nii.gz") is None and parse_point("1,2") is None
    with pytest.raises(ConfigError):
        parse_point("1,nan,2")


def test_sphere_beside_the_tube_closed_form(tube):
    """A 5 mm sphere centred 20 mm off the axis: the wall point closest to it is (8, 0, z), 7 mm of
    tissue away; the goal is on the axis beside it, 15 mm from it, the needle facing that wall."""
    d, _, phantom = tube
    lesion = read_lesion(str(_write_sphere(d / "sphere.stl", (20.0, 0.0, 150.0), 5.0)), phantom)
    assert lesion.kind == "mesh"
    assert lesion.diameter_mm == pytest.approx(10.0, rel=0.01)
    np.testing.assert_allclose(lesion.centre_mm, [20, 0, 150], atol=0.05)
    wall, dist = closest_wall(phantom, lesion)
    assert dist == pytest.approx(7.0, abs=0.15)
    np.testing.assert_allclose(wall, [RADIUS_MM, 0, 150], atol=0.6)
    bronchi = rank_bronchi(phantom, lesion)
    assert bronchi[0].distance_mm == pytest.approx(7.0, abs=0.5)
    c = candidates(phantom, load_robot(), lesion, bronchi, 0.3)[0]
    assert c.needle_distance_mm == pytest.approx(15.0, abs=0.6)
    assert c.target.point_mm[2] == pytest.approx(150.0, abs=1.5)
    # the needle turned towards the sphere as far as the robot bends (0.8 of 2 x 30 deg off the
    # axis), facing the wall 8 tan(42 deg) mm beyond the goal
    turn = 0.8 * math.radians(60.0)
    np.testing.assert_allclose(c.target.direction, [math.sin(turn), 0, math.cos(turn)], atol=0.02)
    np.testing.assert_allclose(c.wall_mm, [RADIUS_MM, 0, c.target.point_mm[2] + RADIUS_MM / math.tan(turn)], atol=0.3)
    assert c.standoff_mm == pytest.approx(RADIUS_MM / math.sin(turn), abs=0.2)
    assert c.wall_thickness_mm == pytest.approx(math.hypot(12.0, c.wall_mm[2] - 150.0) - 5.0, abs=0.3)


def test_lesion_inside_the_lumen(tube):
    """An endoluminal tumour (3 mm sphere on the wall, mostly inside): no tissue to cross."""
    d, _, phantom = tube
    lesion = read_lesion(str(_write_sphere(d / "inside.stl", (6.0, 0.0, 120.0), 3.0)), phantom)
    _wall, dist = closest_wall(phantom, lesion)
    assert dist == 0.0
    c = candidates(phantom, load_robot(), lesion, rank_bronchi(phantom, lesion), 0.3)[0]
    assert c.needle_distance_mm == pytest.approx(3.0, abs=0.6)
    # the needle turned as far as the robot bends faces the wall just beyond the tumour
    turn = 0.8 * math.radians(60.0)
    assert c.wall_thickness_mm == pytest.approx(math.hypot(2.0, RADIUS_MM / math.tan(turn)) - 3.0, abs=0.3)


def test_point_lesion_and_spot_sized_patch(tube):
    _, _, phantom = tube
    lesion = read_lesion("12,0,100", phantom)
    assert lesion.kind == "point" and lesion.diameter_mm == 0.0
    assert float(lesion.distance_mm([[0, 0, 100]])[0]) == pytest.approx(12.0)
    # the spot (2 sigma) at 8 mm of flight: 8 tan(8 deg)
    assert spot_radius_mm(8.0) == pytest.approx(8.0 * math.tan(math.radians(8.0)))


def test_phantom_info_reports_the_lesion(tube, capsys):
    """``phantom info --lesion=X,Y,Z`` (a negative X): the wall 12 mm from the point, the tube nearest."""
    _, path, _ = tube
    assert main(["phantom", "info", str(path), "--lesion=-20,0,150", "--json"]) == 0
    les = json.loads(capsys.readouterr().out)["lesion"]
    assert les["kind"] == "point" and les["closest_wall_distance_mm"] == pytest.approx(12.0, abs=0.05)
    assert les["nearest_bronchi"][0]["distance_mm"] == pytest.approx(12.0, abs=0.1)


@pytest.fixture(scope="module")
def beside_plan(tube, tmp_path_factory):
    d, path, _ = tube
    out = tmp_path_factory.mktemp("lesion_plan") / "out"
    sphere = _write_sphere(d / "beside.stl", (20.0, 0.0, 150.0), 5.0)
    code = main(["plan", "--phantom", str(path), "--lesion", str(sphere), "--out", str(out), "--json",
                 "--figures"])
    return code, out


def test_plan_to_the_sphere_beside_the_tube(beside_plan, capsys):
    code, out = beside_plan
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    les = summary["lesion"]
    assert summary["certificate"]["ok"] is True
    assert les["closest_wall_distance_mm"] == pytest.approx(7.0, abs=0.15)
    assert les["nearest_bronchus_distance_mm"] == pytest.approx(7.0, abs=0.5)
    # the needle tip within the tip tolerance of the goal on the axis, 15 mm from the sphere
    assert les["needle_distance_mm"] == pytest.approx(15.0, abs=1.5)
    # the patch holds the jet's spot; in a tube this narrow the robot cannot turn its needle to the
    # side wall, so the jet lands ahead, never nearer the lesion than the closest wall
    assert les["landing"]["a_mm"] >= spot_radius_mm(RADIUS_MM - 1.5)
    assert les["landing"]["lesion_distance_mm"] >= les["closest_wall_distance_mm"] - 0.3
    assert (out / "lesion.png").is_file()


def test_lesion_beyond_every_reach_is_refused(tube, tmp_path, capsys):
    """55 mm from the axis of a straight tube: no robot's needle gets within 50 mm of it."""
    d, path, _ = tube
    sphere = _write_sphere(d / "far.stl", (60.0, 0.0, 150.0), 5.0)
    out = tmp_path / "out"
    code = main(["plan", "--phantom", str(path), "--lesion", str(sphere), "--out", str(out), "--no-sweep", "--json"])
    assert code == 5
    err = json.loads(capsys.readouterr().out)["error"]
    assert err["reason"] == "lesion_out_of_reach"
    assert "leaves the needle 5" in err["message"] and "Trachea" in err["message"]
    assert not out.exists()


def _nifti(path, data, affine):
    nibabel.save(nibabel.Nifti1Image(data.astype(np.uint8), affine), str(path))
    return path


def test_bad_lesions_refused_in_one_line(tube, tmp_path):
    _, _, phantom = tube
    with pytest.raises(MeshError, match="no labelled voxel"):
        read_lesion(str(_nifti(tmp_path / "empty.nii.gz", np.zeros((8, 8, 8)), np.eye(4))), phantom)
    blob = np.zeros((10, 10, 10))
    blob[4:7, 4:7, 4:7] = 1
    far = np.eye(4)
    far[:3, 3] = [500.0, 500.0, 500.0]  # another grid: nowhere near the airway
    with pytest.raises(ConfigError, match="another frame or grid"):
        read_lesion(str(_nifti(tmp_path / "far.nii.gz", blob, far)), phantom)
    big = np.diag([12.0, 12.0, 12.0, 1.0])  # 12 mm voxels
    lung = np.zeros((10, 10, 10))
    lung[1:9, 1:9, 1:9] = 1  # 8^3 voxels of 12 mm: 885 mL, larger than a lobe
    with pytest.raises(ConfigError, match="larger than a lung lobe"):
        read_lesion(str(_nifti(tmp_path / "lung.nii.gz", lung, big)), phantom)


def test_cli_refuses_a_bad_lesion_with_nothing_written(tube, tmp_path, capsys):
    _, path, _ = tube
    out = tmp_path / "out"
    assert main(["plan", "--phantom", str(path), "--lesion", str(tmp_path / "missing.nii.gz"), "--out", str(out)]) == 2
    assert main(["plan", "--phantom", str(path), "--lesion=-900,0,0", "--out", str(out)]) == 2
    assert not out.exists()


# ---- the med-mpd-lidc patients -----------------------------------------------------------

PATIENTS = {
    # patient: (nodule diameter mm, the bronchus nearest to it, its distance mm)
    1: (2.8, "RML.2.1.2", 38.6),
    2: (11.6, "RUL_posterior.2.2", 35.7),  # the nodule lies posterior (RAS y 120 against the carina's 165)
}
"""Two of the five patients in the suite (label maps are slow to load cold); all five, with the
shipped robot and the recommended design, are in docs/lesions.md."""


@pytest.fixture(scope="module", params=sorted(PATIENTS))
def patient(request):
    rel = f"med-mpd-lidc/patient{request.param}"
    tree, nodule = find_real_file(f"{rel}/bronchialTree.nii.gz"), find_real_file(f"{rel}/nodule.nii.gz")
    if tree is None or nodule is None:
        pytest.skip(skip_reason(f"{rel}/bronchialTree.nii.gz"))
    phantom = load_phantom(tree)
    return request.param, phantom, read_lesion(str(nodule), phantom), nodule


def test_patient_nodule_and_nearest_bronchus(patient):
    n, phantom, lesion, nodule = patient
    diameter, nearest, distance = PATIENTS[n]
    assert lesion.kind == "label map" and lesion.diameter_mm == pytest.approx(diameter, abs=0.1)
    # target.txt is the nodule's point (RAS mm, the label map's frame): inside the lesion read
    assert float(lesion.distance_mm(np.loadtxt(nodule.with_name("target.txt"))[None])[0]) < 0.5
    bronchi = rank_bronchi(phantom, lesion)
    assert bronchi[0].name == nearest and bronchi[0].distance_mm == pytest.approx(distance, abs=0.5)
    _wall, d = closest_wall(phantom, lesion)
    assert 30.0 < d < 50.0  # peripheral: 32-46 mm from the segmented airway


def test_patient_plan_or_refusal_naming_the_closest_reachable(patient):
    """The shipped robot reaches none of the bronchi near these nodules: the candidate nearest is
    refused, the trachea is certified; a plan within 1000 mm is written, within 50 mm refused,
    naming the trachea and the needle's distance."""
    _n, phantom, lesion, _ = patient
    robot = load_robot()
    settings = PlanSettings(sweep=None)
    lp, _ = plan_lesion(phantom, robot, settings, lesion, LesionRouteSettings(candidates=1, reached_within_mm=1000.0))
    assert lp.done.plan.certificate["ok"] is True
    assert lp.chosen.target.branch == "Trachea" and len(lp.tried) == 1
    assert lp.needle_distance_mm > 80.0
    with pytest.raises(InfeasibleError, match=r"closest reachable is Trachea, which leaves the needle \d+\.\d mm") as e:
        check_reached(lp, LesionRouteSettings(reached_within_mm=50.0))
    assert e.value.reason == "lesion_out_of_reach"
    assert e.value.details["distance_mm"] == pytest.approx(lp.needle_distance_mm)


def test_batch_plans_the_sidecar_lesion(tmp_path):
    """A sidecar's ``lesion`` (here a point 14 mm off the axis) gives the mesh a ``lesion`` row
    with the lesion columns, and the report a lesion section."""
    folder = tmp_path / "cohort"
    folder.mkdir()
    mesh = _write_tube(folder / "tube.stl")
    side = json.loads(mesh.with_suffix(".json").read_text())
    mesh.with_suffix(".json").write_text(json.dumps({**side, "lesion": [14.0, 0.0, 120.0]}))
    out = tmp_path / "out"
    assert main(["batch", str(folder), "--targets", "Trachea@0.5", "--sweep", "none", "--workers", "1",
                 "--out", str(out), "--no-progress"]) == 0
    rows = read_summary(out / "summary.csv")
    row = next(r for r in rows if r["target"] == "lesion")
    assert row["reachable"] is True and row["branch"] == "Trachea"
    assert row["lesion_distance_mm"] == pytest.approx(14.0, abs=1.5)
    assert row["lesion_reached_within_mm"] == 50.0 and row["lesion_nearest_bronchus"] == "Trachea"
    assert "## Lesions" in (out / "report.md").read_text()
