"""The procedural bronchus generator: watertight, deterministic, within its morphometry."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from planner.core.errors import ConfigError
from planner.world.generator.anatomy import draw_tree
from planner.world.generator.generator import (
    GeneratorSettings,
    generate_phantom,
    slicer_export_mesh,
    write_phantom,
)
from planner.world.phantom import load_phantom


@pytest.fixture(scope="module")
def gen3():
    return generate_phantom(11, 3)


def _gt(side):
    return {b["name"]: b for b in side["ground_truth"]["branches"]}


def _angle_deg(a, b):
    return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1, 1))))


def test_mesh_is_closed_outward_and_small(gen3, tmp_path):
    mesh, side = gen3
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0  # outward normals
    assert len(mesh.split(only_watertight=False)) == 1
    path, jp = write_phantom(tmp_path / "p.stl", mesh, side)
    assert path.stat().st_size < 3_000_000  # "a few MB at most"
    assert json.loads(jp.read_text())["mesh_sha256"]


def test_same_seed_same_mesh_other_seed_other_mesh():
    m1, s1 = generate_phantom(4, 1)
    m2, s2 = generate_phantom(4, 1)
    m3, _ = generate_phantom(5, 1)
    assert np.array_equal(m1.vertices, m2.vertices) and s1 == s2
    assert m1.vertices.shape != m3.vertices.shape or not np.allclose(m1.vertices, m3.vertices)


@pytest.mark.parametrize("seed", range(20))
def test_tree_within_morphometry(seed):
    # the tree alone (no meshing) for many seeds: cheap
    brs = {b.name: b for b in draw_tree(seed, generations=3)}
    t, rmb, lmb = brs["Trachea"], brs["RMB"], brs["LMB"]
    assert 13.0 <= 2 * t.radius_mm[0] <= 23.0  # radiographic range, men
    assert 95.0 <= t.length_mm <= 135.0
    carina = _angle_deg(rmb.direction, lmb.direction)
    assert 40.0 <= carina <= 82.0
    # the right main bronchus is steeper (closer to the trachea's axis) and shorter
    assert _angle_deg(rmb.direction, t.direction) < _angle_deg(lmb.direction, t.direction)
    assert rmb.length_mm < lmb.length_mm
    assert rmb.direction[0] < 0 < lmb.direction[0]  # LPS: patient right is -x
    for b in brs.values():
        if b.generation == 3:
            assert 4.3 <= 2 * b.radius_mm.max() <= 7.7
        if b.generation == 2:
            assert 6.0 <= 2 * b.radius_mm.max() <= 11.0
        if b.parent and b.generation >= 2:
            ang = _angle_deg(b.direction, brs[b.parent].direction)
            assert 5.0 <= ang <= 60.0
    # successive bifurcation planes are rotated by roughly 90 degrees
    for name in ("RMB", "LMB"):
        kids = [x for x in brs.values() if x.parent == name]
        n_child = np.cross(kids[0].direction, kids[1].direction)
        n_parent = np.cross(rmb.direction, lmb.direction)
        rot = _angle_deg(n_child / np.linalg.norm(n_child), n_parent / np.linalg.norm(n_parent))
        assert 40.0 <= min(rot, 180 - rot) <= 90.0


def test_sidecar_ground_truth_and_targets(gen3):
    mesh, side = gen3
    gt = _gt(side)
    assert side["format"] == "espin.phantom/1" and side["units"] == "mm" and side["frame"] == "LPS"
    expected = {"Trachea", "RMB", "LMB", "RUL", "BI", "RML", "RLL", "LUL", "LLL"}
    assert expected <= set(gt)
    assert sum(b["generation"] == 3 for b in gt.values()) == 8
    for b in gt.values():
        pts = np.asarray(b["points_mm"])
        assert len(pts) == len(b["radius_mm"]) >= 2
        if b["parent"]:
            # a child starts where its parent ends
            assert np.allclose(pts[0], gt[b["parent"]]["points_mm"][-1], atol=1e-3)
    # every target is on the surface and its normal points into the lumen
    for t in side["targets"].values():
        p = np.asarray(t["point_mm"])
        assert abs(mesh.nearest.signed_distance(p[None])[0]) < 1e-3
        inside = p + 0.5 * np.asarray(t["normal"])
        assert mesh.contains(inside[None])[0]
    np.testing.assert_allclose(side["entry"]["origin_mm"], [0, 0, 0], atol=1e-9)


def test_origin_offset_moves_everything():
    m0, s0 = generate_phantom(3, 0)
    m1, s1 = generate_phantom(3, 0, origin_mm=(-10.0, 150.0, -400.0))
    np.testing.assert_allclose(m1.bounds - m0.bounds, [[-10, 150, -400]] * 2, atol=1e-6)
    np.testing.assert_allclose(s1["entry"]["origin_mm"], [-10, 150, -400])


@pytest.mark.parametrize("bad", [dict(generations=9), dict(pitch_mm=0.0), dict(variation=-1.0),
                                 dict(origin_mm=(0, 0)), dict(blend=5.0)])
def test_settings_reject_bad_values(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        GeneratorSettings(**bad)


def test_bad_seed_is_refused():
    with pytest.raises(ConfigError, match="seed"):
        generate_phantom(-1)


def test_slicer_like_export_for_benchmarks_and_batch(tmp_path):
    mesh, side = slicer_export_mesh(101)
    assert mesh.is_watertight
    assert 65_000 <= len(mesh.faces) <= 85_000
    ext = mesh.extents
    assert 150 <= ext[0] <= 220 and 100 <= ext[1] <= 180 and 240 <= ext[2] <= 290
    assert max(b["generation"] for b in side["ground_truth"]["branches"]) == 6
    p = tmp_path / "slicer.stl"
    mesh.export(p)  # as Slicer would: no sidecar, LPS scanner coordinates
    ph = load_phantom(p)
    np.testing.assert_allclose(ph.entry.origin_mm, side["entry"]["origin_mm"], atol=0.5)
