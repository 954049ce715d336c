"""The HuBMAP cadaver airway (CCF reference organs, Visible Human Male): organ surfaces, not a lumen.
The merged STL is an organ wall (the trachea a tissue cup around its lumen, the main bronchi
solid); loaded, its airway is derived, the entry is the top of the trachea, and the trachea and
both main bronchi are named, on the clean file and on degraded copies of it; one GLB alone (the
trachea, metres) gives a trachea and an entry; the right main bronchus's far end is out of the
robot's reach for a reason an independent check confirms, a point inside it is planned."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import rng
from realdata import HUBMAP, RAS2LPS, decimate, noisy, real_file

from planner.core.cache import using_cache_dir
from planner.core.errors import InfeasibleError
from planner.model.kinematics import kinematics_for
from planner.planning.insertion import InsertionPlanner, routes_for
from planner.planning.seeds.rrt_connect import FCLChecker, TipIK
from planner.problems.insertion import InsertionSettings
from planner.world.airway.airway import airway_tree
from planner.world.airway.lobar_names import TRACHEA_DIAMETER_MM, TRACHEA_LENGTH_MM
from planner.world.phantom import load_phantom
from planner.world.targets import resolve_target

NAMES = {"Trachea", "RMB", "LMB"}
"""All the merged model has: no lobar bronchi."""


def _hubmap(name: str):
    """The bundled HuBMAP file ``name``."""
    return real_file(f"{HUBMAP}/{name}")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A private disk cache and a folder for the degraded copies."""
    with using_cache_dir(tmp_path_factory.mktemp("cache")):
        yield tmp_path_factory.mktemp("hubmap")


@pytest.fixture(scope="module")
def merged(folder):
    return load_phantom(_hubmap("trachea_mainbronchi.stl"))


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_merged_organ_wall_gives_the_top_of_the_trachea_and_both_main_bronchi(merged):
    ph = merged
    assert sum("organ-wall model" in w and "cup" in w for w in ph.warnings) == 1
    # the entry is the top of the trachea (y up in this model), a flat cut, its axis down the trachea
    assert ph.entry.source == "cap" and ph.entry.origin_mm[1] > 640.0 and ph.entry.axis[1] < -0.85
    assert 2 * ph.entry.radius_mm > TRACHEA_DIAMETER_MM[0]
    # the derived surface's only cut is its mouth: the blocky ends of the solid bronchi are no caps
    assert len(ph.caps) == 1 and np.linalg.norm(ph.caps[0]["centre_mm"] - ph.entry.origin_mm) < 1.0
    tree = ph.tree
    assert set(tree.names()) == NAMES
    t = tree.branch("Trachea")
    assert TRACHEA_DIAMETER_MM[0] <= 2 * t.mean_radius_mm <= TRACHEA_DIAMETER_MM[1]
    assert TRACHEA_LENGTH_MM[0] <= t.length_mm <= TRACHEA_LENGTH_MM[1]
    rmb, lmb = tree.branch("RMB"), tree.branch("LMB")
    assert rmb.length_mm < lmb.length_mm and rmb.mean_radius_mm > lmb.mean_radius_mm
    assert rmb.branching_angle_rad < lmb.branching_angle_rad  # steeper: nearer the trachea's line
    # the right bronchus at -x, as the model's +x is the patient's left: no frame warning; the
    # y-up model is said to be one
    assert rmb.points_mm[-1][0] < lmb.points_mm[-1][0]
    assert not any("patient frame is" in w or "trachea found is" in w for w in tree.warnings)
    assert any("runs along +y" in w for w in tree.warnings)
    assert {s["name"] for s in tree.suggested_targets()} == {"RMB", "LMB"}


def test_from_the_cache_the_same_caps_and_tree(merged):
    """A phantom read back from the disk cache keeps its caps and gives the same tree (without
    them a tree anchors every facet of the bronchi's blocky ends, forking them into 'lobar' stubs)."""
    again = load_phantom(_hubmap("trachea_mainbronchi.stl"))
    assert again.caps is not None and len(again.caps) == len(merged.caps) == 1
    np.testing.assert_array_equal(again.caps[0]["faces"], merged.caps[0]["faces"])
    assert set(airway_tree(again, use_cache=False, frame=("LPS", "default")).names()) == NAMES


@pytest.fixture(scope="module")
def degraded(folder):
    """Two copies, each degraded two ways: 0.1 mm vertex noise read in the other frame (a
    rotation by 180 deg about z, as RAS vs LPS), and decimated to 20k faces written in metres."""
    m = trimesh.load(_hubmap("trachea_mainbronchi.stl"))
    a = noisy(m, rng(21)).apply_transform(RAS2LPS)
    a.export(folder / "noisy_lps.ply")
    b = decimate(m, 20_000).apply_scale(0.001)
    b.export(folder / "decimated_m.obj")
    return {"noisy_lps": (load_phantom(folder / "noisy_lps.ply"), RAS2LPS[:3, :3]),
            "decimated_m": (load_phantom(folder / "decimated_m.obj"), np.eye(3))}


@pytest.mark.parametrize("name", ["noisy_lps", "decimated_m"])
def test_degraded_copies_give_the_same_entry_and_names(merged, degraded, name):
    ph, back = degraded[name]
    assert any("organ-wall model" in w for w in ph.warnings)
    assert np.linalg.norm(back @ ph.entry.origin_mm - merged.entry.origin_mm) < 2.0
    assert _angle_deg(back @ ph.entry.axis, merged.entry.axis) < 10.0
    assert set(ph.tree.names()) == NAMES
    for n in NAMES:  # the same branch under each name
        d = np.linalg.norm(back @ ph.tree.branch(n).points_mm[-1] - merged.tree.branch(n).points_mm[-1])
        assert d < 8.0, n
    assert ph.units == ("m" if name == "decimated_m" else "mm")


def test_trachea_glb_alone_gives_a_trachea_and_its_entry(merged, folder):
    """One organ of the CCF release: the trachea's wall in metres, open at the top and at the two
    bronchus openings. Its cavity is the trachea; the entry is its top, where the merged one is."""
    ph = load_phantom(_hubmap("3d-vh-m-trachea.glb"))
    assert ph.units == "m"
    assert any("organ-wall model" in w for w in ph.warnings)
    assert np.linalg.norm(ph.entry.origin_mm - merged.entry.origin_mm) < 5.0 and ph.entry.source == "cap"
    t = ph.tree.branch("Trachea")
    assert TRACHEA_DIAMETER_MM[0] <= 2 * t.mean_radius_mm <= TRACHEA_DIAMETER_MM[1]
    assert TRACHEA_LENGTH_MM[0] <= t.length_mm <= TRACHEA_LENGTH_MM[1]
    assert not any("trachea found is" in w for w in ph.tree.warnings)


def test_bronchus_glb_alone_is_one_bronchus_and_says_it_is_no_trachea(folder):
    """The main-bronchus organ holds two separate tubes (left and right, joined only through the
    trachea) and their cartilage: the larger tube is kept, and the 'trachea' it makes is said to
    be implausible, with the numbers and how to give the entry."""
    ph = load_phantom(_hubmap("3d-vh-m-main-bronchus.glb"))
    assert ph.units == "m" and any("separate components" in w for w in ph.warnings)
    assert not any("organ-wall model" in w for w in ph.warnings)  # single-sheet tubes: lumens
    assert any("trachea found is" in w and "--entry" in w for w in ph.tree.warnings)


def test_insertion_to_rmb_true_limit_and_a_point_inside_it_planned(merged, robot):
    """The RMB target (straight ahead of the bronchus's end) is refused because no pose of the
    robot reaches it clear of the wall: the exact inverse kinematics over every bend pair that puts
    the tip on it (an oracle apart from espin's optimiser) finds none clear, while the straight
    rigid tube clears the trachea down to the carina. 8 mm into the bronchus, it plans."""
    settings = InsertionSettings()
    target = resolve_target(merged, "RMB")
    inside = resolve_target(merged, ",".join(f"{v:.3f}" for v in _along(merged.tree.branch("RMB"), 8.0)))
    planner = InsertionPlanner(merged, robot, settings, routes=routes_for([target, inside]))
    trachea = merged.tree.branch("Trachea")
    assert planner.tube_free_depth_mm > trachea.length_mm - 2 * trachea.mean_radius_mm
    with pytest.raises(InfeasibleError) as e:
        planner.plan(target)
    assert e.value.reason == "no_clear_pose" and "at most 41.4°" in str(e.value)
    best = e.value.details  # the closest miss says which way it failed: touching, or clear but short
    assert best["best_clearance_mm"] < settings.margin_mm - 1e-3 or best["best_tip_error_mm"] > settings.tip_tolerance_mm
    kin = kinematics_for(robot)
    check = FCLChecker(planner.collision, kin, planner.entry2phantom, settings.margin_mm)
    ball = target.point_mm + settings.tip_tolerance_mm * np.vstack([np.zeros(3), np.eye(3), -np.eye(3)])
    assert max(_best_clearance(kin, check, planner.entry2phantom, p) for p in ball) < settings.margin_mm
    assert _best_clearance(kin, check, planner.entry2phantom, inside.point_mm) >= settings.margin_mm
    res = planner.plan(inside)
    assert res.certificate["ok"] and res.certificate["min_clearance_mm"] >= settings.margin_mm


def _along(branch, mm: float) -> np.ndarray:
    """(3,) the centreline point ``mm`` along ``branch`` from its start."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(branch.points_mm, axis=0), axis=1))])
    return branch.points_mm[int(np.searchsorted(s, mm))]


def _best_clearance(kin, check: FCLChecker, entry2phantom: np.ndarray, point_mm: np.ndarray) -> float:
    """The largest wall clearance (mm) over the poses whose needle tip is exactly at ``point_mm``:
    every bend pair of a 121 x 121 grid of the bend limits at the point's distance from the
    entry axis, with its closed-form roll and depth."""
    ik = TipIK(kin)
    p = np.linalg.inv(entry2phantom) @ np.append(point_mm, 1.0)
    pairs = ik.bend_pairs(float(np.hypot(p[0], p[1])))
    return max(check.state_clearance(ik.solve(p[:3], th)) for th in pairs)
