"""Planning on real anatomy: a batch over a folder of a real mesh whose trachea end is
not a flat cap, a corrupt mesh, a damaged label map and a non-mesh file finishes with a row for
each mesh; the real mesh's right main bronchus gets a certified insertion; its rough end is opened
in the frame of the entry's axis; espin plan's default
target and its insertion-only outcome (exit code 8)."""

from __future__ import annotations

import csv
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import rng
from realdata import decimate, lidc_mesh, rough_cap

from planner.batch.jobs import BatchSettings
from planner.batch.run import RunOptions, run_batch
from planner.cli.plan import _sweep_left_out
from planner.core.cache import using_cache_dir
from planner.core.errors import InfeasibleError, SweepLeftOut
from planner.model.robot import load_robot
from planner.plan import load_plan
from planner.problems.insertion import InsertionSettings
from planner.world.clearance.collision import CollisionModel
from planner.world.mesh.entry import PLANE_TOL_MM
from planner.world.phantom import load_phantom


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("realbatch")
    with using_cache_dir(root / "cache"):
        d = root / "in"
        d.mkdir()
        mesh = decimate(lidc_mesh(), 20_000)
        rough_cap(mesh, rng(5), 1.5).export(d / "lidc_rough.stl")  # the cut is not flat
        (d / "corrupt.stl").write_text("solid x\nfacet normal 0 0 1\nendsolid\n")
        (d / "label.nii.gz").write_bytes(b"\x1f\x8b not a label map")
        (d / "notes.txt").write_text("not a mesh\n")
        yield d, root


def test_batch_over_real_and_broken_files(folder):
    d, root = folder
    ph = load_phantom(d / "lidc_rough.stl")
    assert ph.entry.source == "end"  # not detected as a flat cap: opened by the entry disk
    res = run_batch(d, root / "out", BatchSettings(targets=("RMB",), sweep_mode="none"),
                    RunOptions(workers=1, progress=False, report=False))
    rows = {r["phantom"]: r for r in csv.DictReader(open(res.summary_csv))}
    assert set(rows) == {"lidc_rough.stl", "corrupt.stl", "label.nii.gz"}  # a row per mesh, notes.txt ignored
    assert rows["corrupt.stl"]["reason"] == "mesh" and rows["label.nii.gz"]["reason"] == "mesh"
    rmb = rows["lidc_rough.stl"]
    assert rmb["reachable"] == "true" and float(rmb["insertion_clearance_mm"]) >= 0.3, (rmb["reason"], rmb["message"])
    plan = load_plan(next((root / "out" / "plans").rglob("*.json")))
    assert plan.certificate["ok"]
    # the rigid tube passed through the entry plane: its base starts at the entry, inside the cap
    E = np.asarray(plan.phantom["entry2phantom"]).reshape(4, 4)
    np.testing.assert_allclose(E[:3, 3], ph.entry.origin_mm, atol=1e-9)


def test_rough_end_opened_in_the_entry_axis_frame(folder):
    d, _ = folder
    ph = load_phantom(d / "lidc_rough.stl")
    e = ph.entry
    assert e.source == "end"
    # the entry cap, as entry.py defines it, in the frame of the axis the entry carries (the tube's,
    # about 10 deg off the trachea's tangent at this cut): no wall face is left in the entry disk
    # at or outside the entry plane the robot passes through
    c = np.asarray(ph.wall_mesh.triangles_center) - e.origin_mm
    along = c @ e.axis
    radial = np.linalg.norm(c - np.outer(along, e.axis), axis=1)
    left = (along <= PLANE_TOL_MM) & (along >= -3.0 * e.radius_mm - 2.0) & (radial <= e.radius_mm + 1.0)
    assert not left.any(), (along[left], radial[left])
    # so the rigid tube's end clears the wall at the entry origin by more than the default margin
    robot = load_robot()
    clear = CollisionModel.from_phantom(ph).point_signed_distance(e.origin_mm[None])[0] - robot.rigid_tube_diameter_mm / 2
    assert clear > InsertionSettings().margin_mm + 1.0, clear


def test_default_target_and_insertion_only_outcome(folder):
    d, _ = folder
    ph = load_phantom(d / "lidc_rough.stl")
    from planner.cli.plan import default_target

    assert default_target(ph, load_robot(), SimpleNamespace(json=True)) == "RMB"
    done = SimpleNamespace(sweep_error=InfeasibleError("the jet misses the wall", reason="jet_misses"))
    e = _sweep_left_out(done, SimpleNamespace(name="RMB"))
    assert isinstance(e, SweepLeftOut) and e.exit_code == 8 and "\n" not in str(e)
    assert "without a sweep" in str(e) and "jet_misses" in str(e)
    assert _sweep_left_out(SimpleNamespace(sweep_error=None), goal=None) is None
