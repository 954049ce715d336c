"""The airway tree: closed-form oracles (voxel volume, a straight tube) and ground-truth recovery
on generated phantoms (centreline, radii, every branch of generation <= 3 named)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import rng

from planner.core.errors import ConfigError, MeshError
from planner.world.airway.airway import airway_tree, build_tree
from planner.world.airway.naming import compare_with_ground_truth
from planner.world.airway.tree import TreeSettings
from planner.world.generator.generator import generate_phantom, write_phantom
from planner.world.geometry.polyline import polyline_distance
from planner.world.geometry.voxels import voxelize_interior
from planner.world.phantom import DEFAULT_PHANTOM, PHANTOM_DIR, load_phantom


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ESPIN_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def tube():
    """A straight, capped cylinder: radius 4 mm, 60 mm long, along a random direction."""
    m = trimesh.creation.cylinder(radius=4.0, height=60.0, sections=96)
    r = rng(3)
    R = trimesh.transformations.random_rotation_matrix(r.random(3))
    m.apply_transform(R)
    return m, R[:3, 2]


def test_voxel_interior_matches_volume_and_membership(tube):
    m, _ = tube
    inside, lo = voxelize_interior(m, 0.5)
    assert abs(inside.sum() * 0.125 / m.volume - 1) < 0.01
    # the voxel centres marked inside are inside (exact test on a random sample)
    idx = np.argwhere(inside)
    pick = idx[rng(4).choice(len(idx), 300, replace=False)]
    assert m.contains(lo + 0.5 * pick).all()


def test_straight_tube_closed_form(tube):
    m, axis = tube
    tree = build_tree(m, entry_origin_mm=30.0 * axis, entry_axis=-axis)
    assert len(tree.branches) == 1
    b = tree.branches[0]
    # centreline on the axis (through the origin along `axis`), radius 4 (polygon: cos(pi/96))
    off = b.points_mm - np.outer(b.points_mm @ axis, axis)
    assert np.abs(np.linalg.norm(off, axis=1)).max() < 0.1
    r_true = 4.0 * np.cos(np.pi / 96)
    assert abs(b.mean_radius_mm - r_true) < 0.03
    assert abs(b.length_mm - 60.0) < 1.0
    assert abs(abs(b.direction @ axis) - 1) < 1e-3


@pytest.fixture(scope="module")
def default_tree():
    ph = load_phantom(DEFAULT_PHANTOM, use_cache=False)
    return ph, airway_tree(ph, use_cache=False)


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    d = tmp_path_factory.mktemp("fresh")
    mesh, side = generate_phantom(2, 3)
    p, _ = write_phantom(d / "s2.stl", mesh, side)
    ph = load_phantom(p, use_cache=False)
    return ph, airway_tree(ph, use_cache=False)


@pytest.mark.parametrize("which", ["default_tree", "fresh"])
def test_ground_truth_recovered(which, request):
    ph, tree = request.getfixturevalue(which)
    score = compare_with_ground_truth(tree, ph.sidecar["ground_truth"])
    assert score["missing"] == []  # every branch of generation <= 3 found and named
    assert score["centreline_rms_mm"] <= 0.5
    assert score["max_radius_rel_err"] <= 0.10
    names = tree.names()
    for n in ("Trachea", "RMB", "LMB", "RUL", "BI", "RML", "RLL", "LUL", "LLL"):
        assert n in names
    t = tree.branch("Trachea")
    assert t.parent is None and t.generation == 0
    assert tree.branch("RMB").parent == "Trachea" and tree.branch("BI").parent == "RMB"
    assert tree.branch("RML").parent == "BI" and tree.branch("RML").generation == 3


@pytest.mark.parametrize("name", ["bronchus_s007_g4", "bronchus_s008_v2"])
def test_ground_truth_on_deeper_and_more_varied_phantoms(name):
    # one generation deeper, and twice the anatomical spread: still every branch to generation 3,
    # on the centreline within 0.5 mm RMS; radii within 15 % (the 10 % goal is met on the default
    # and seed 2; short segmental stubs that are mostly bifurcation zone miss it, see docs)
    ph = load_phantom(PHANTOM_DIR / f"{name}.stl", use_cache=False)
    score = compare_with_ground_truth(airway_tree(ph, use_cache=False), ph.sidecar["ground_truth"])
    assert score["missing"] == []
    assert score["centreline_rms_mm"] <= 0.5
    assert score["max_radius_rel_err"] <= 0.15


def test_tree_api(default_tree):
    ph, tree = default_tree
    pts, rad = tree.path_to("RML")
    assert pts.shape[1] == 3 and len(pts) == len(rad)
    np.testing.assert_allclose(pts[0], ph.entry.origin_mm, atol=1e-9)  # starts at the entry
    np.testing.assert_allclose(pts[-1], tree.branch("RML").points_mm[-1])
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert steps.max() < 3.0  # one continuous centreline (no jumps between branches)
    with pytest.raises(MeshError, match="branches are: Trachea"):
        tree.branch("RB11")
    for b in tree.branches:
        assert b.min_radius_mm <= b.mean_radius_mm
        assert abs(np.linalg.norm(b.direction) - 1) < 1e-9
        assert len(b.points_mm) == len(b.radius_mm)
        if b.parent:
            np.testing.assert_allclose(b.points_mm[0], tree.branch(b.parent).points_mm[-1])


def test_suggested_targets_respect_the_robot_diameter(default_tree):
    _, tree = default_tree
    t5 = tree.suggested_targets(robot_diameter_mm=5.0)
    t7 = tree.suggested_targets(robot_diameter_mm=7.0)
    n5 = {t["name"] for t in t5}
    assert {t["name"] for t in t7} < n5  # a fatter robot reaches strictly fewer
    for t in t5:
        assert t["min_diameter_mm"] >= 5.0 and 1 <= t["generation"] <= 3
        # every ancestor on the way is wide enough too
        for a in tree.ancestors(t["name"]):
            assert 2 * a.min_radius_mm >= 5.0
    assert {t["name"] for t in tree.suggested_targets(5.0, max_generation=1)} <= {"RMB", "LMB"}


def test_tree_is_cached_on_disk(default_tree, monkeypatch):
    import planner.world.airway.airway as airway_module

    ph, tree = default_tree
    a = airway_tree(ph)  # builds and writes the cache (or finds it from the fixture's build)

    def no_rebuild(*_a, **_k):
        raise AssertionError("the tree was rebuilt instead of read from the cache")

    monkeypatch.setattr(airway_module, "build_tree", no_rebuild)
    b = airway_tree(ph)  # must read it
    with pytest.raises(AssertionError, match="rebuilt"):
        airway_tree(ph, use_cache=False)  # and the guard does bite when the cache is not used
    assert a.names() == b.names() == tree.names()
    for x, y in zip(a.branches, b.branches):
        np.testing.assert_allclose(x.points_mm, y.points_mm)
        assert x.min_radius_mm == y.min_radius_mm


def test_settings_validated():
    with pytest.raises(ConfigError, match="pitch_mm"):
        TreeSettings(pitch_mm=0.0)
    with pytest.raises(ConfigError, match="smooth_window"):
        TreeSettings(smooth_window=0)


def test_oversized_grid_refused(tube):
    m, _ = tube
    with pytest.raises(MeshError, match="voxel grid"):
        build_tree(m, settings=TreeSettings(max_voxels=1000))


def test_anatomical_names_without_ground_truth(tmp_path):
    # Issue 11 changes this (was: systematic ids B1, B2, B1.1 without a sidecar): with no ground
    # truth the names come from the geometry (the right main bronchus is the shorter, wider,
    # steeper one; the more superior daughter takes the first name) and are the generator's own.
    mesh, side = generate_phantom(21, 2)
    p = tmp_path / "anon.stl"
    mesh.export(p)  # no sidecar: no names to borrow
    tree = load_phantom(p).tree
    names = tree.names()
    assert names[0] == "Trachea"
    assert set(names) == {"Trachea", "RMB", "LMB", "RUL", "BI", "LUL", "LLL"}
    assert tree.branch("BI").parent == "RMB" and tree.branch("LLL").generation == 2
    # every found branch runs along the true branch of the same name
    gt = {g["name"]: np.asarray(g["points_mm"]) for g in side["ground_truth"]["branches"]}
    for b in tree.branches:
        core = b.points_mm[b.core[0]:b.core[1]]
        assert np.sqrt(np.mean(polyline_distance(core, gt[b.name]) ** 2)) < 0.5, b.name
    # the generator's frame is LPS: the right main bronchus is towards -x, no frame warning
    assert tree.branch("RMB").points_mm[-1][0] < tree.branch("LMB").points_mm[-1][0]
    assert not any("patient frame" in w for w in tree.warnings)
