"""Loading airway meshes: formats, units, repair, entry detection, bad meshes, sidecars, cache."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from planner.core.cache import cache_dir
from planner.core.errors import MeshError
from planner.world.clearance.collision import CollisionModel
from planner.world.generator.generator import generate_phantom, write_phantom
from planner.world.geometry.caps import flat_caps
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ESPIN_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def gen1():
    """Trachea + main bronchi in LPS scanner coordinates (a CT-like offset)."""
    return generate_phantom(21, 1, origin_mm=(-12.5, 160.0, -480.0))


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_default_phantom_loads_with_its_sidecar():
    ph = load_phantom(DEFAULT_PHANTOM)
    assert ph.units == "mm" and ph.entry.source == "sidecar"
    assert ph.mesh.is_watertight and not ph.wall_mesh.is_watertight
    assert len(ph.wall_mesh.faces) == len(ph.mesh.faces) - len(ph.cap_faces) > 0
    assert {"RMB", "LMB", "RUL"} <= set(ph.targets)
    assert len(ph.sha256) == 64


def test_entry_detected_without_sidecar_in_lps_mm(gen1, tmp_path):
    mesh, side = gen1
    p = tmp_path / "airway.stl"
    mesh.export(p)  # no sidecar: everything derived
    ph = load_phantom(p)
    assert ph.units == "mm" and ph.entry.source == "cap" and ph.sidecar is None
    np.testing.assert_allclose(ph.entry.origin_mm, side["entry"]["origin_mm"], atol=0.3)
    assert _angle_deg(ph.entry.axis, side["entry"]["axis"]) < 2.0
    # the removed cap is the trachea's, and it is flat at the cut
    cap_pts = ph.mesh.triangles_center[ph.cap_faces]
    normal = np.linalg.svd(cap_pts - cap_pts.mean(0))[2][-1]
    assert np.abs((cap_pts - ph.entry.origin_mm) @ normal).max() < 0.25  # flat_caps' plane tolerance
    assert abs(np.sqrt(ph.mesh.area_faces[ph.cap_faces].sum() / np.pi) - 17.5 / 2) < 2.5  # trachea-sized
    assert min(_angle_deg(normal, ph.entry.axis), _angle_deg(-normal, ph.entry.axis)) < 20.0  # across the trachea


def test_entry_detected_in_metres_and_ras(gen1, tmp_path):
    mesh, side = gen1
    m = mesh.copy()
    m.apply_transform(np.diag([-1.0, -1.0, 1.0, 1.0]))  # LPS -> RAS
    m.apply_scale(0.001)  # metres
    p = tmp_path / "airway_m.ply"
    m.export(p)
    ph = load_phantom(p)
    assert ph.units == "m" and any("metres" in w for w in ph.warnings)
    want = np.array(side["entry"]["origin_mm"]) * [-1, -1, 1]
    np.testing.assert_allclose(ph.entry.origin_mm, want, atol=0.3)
    assert _angle_deg(ph.entry.axis, np.array(side["entry"]["axis"]) * [-1, -1, 1]) < 2.0


def test_tilted_cut_axis_follows_the_trachea_not_the_cap(tmp_path):
    # trachea tilted 6-14 deg from the axial cut: the cap normal is not the trachea's axis
    mesh, side = generate_phantom(8, 1)
    ph_axis = np.asarray(side["entry"]["axis"])
    p = tmp_path / "a.stl"
    mesh.export(p)
    ph = load_phantom(p)
    gt_dir = np.asarray(side["ground_truth"]["branches"][0]["direction"])
    assert _angle_deg(ph.entry.axis, gt_dir) < 2.0
    assert _angle_deg(ph_axis, gt_dir) < 2.0


def test_vtk_via_meshio(gen1, tmp_path):
    import meshio

    mesh, side = gen1
    p = tmp_path / "airway.vtk"
    meshio.write(str(p), meshio.Mesh(mesh.vertices, [("triangle", mesh.faces)]))
    ph = load_phantom(p)
    np.testing.assert_allclose(ph.entry.origin_mm, side["entry"]["origin_mm"], atol=0.3)


def test_extra_components_dropped_with_warning(gen1, tmp_path):
    mesh, _ = gen1
    blob = trimesh.creation.icosphere(subdivisions=2, radius=3.0)
    blob.apply_translation(mesh.bounds[1] + 10.0)
    p = tmp_path / "two.stl"
    trimesh.util.concatenate([mesh, blob]).export(p)
    ph = load_phantom(p)
    assert any("components" in w for w in ph.warnings)
    assert len(ph.mesh.faces) == len(mesh.faces)


def test_open_hole_is_closed_with_warning(gen1, tmp_path):
    mesh, side = gen1
    caps = flat_caps(mesh)
    small = caps[-1]  # a bronchus cut: remove it, leaving an open loop
    keep = np.ones(len(mesh.faces), bool)
    keep[small["faces"]] = False
    holed = trimesh.Trimesh(mesh.vertices, mesh.faces[keep], process=True)
    assert not holed.is_watertight
    p = tmp_path / "holed.stl"
    holed.export(p)
    ph = load_phantom(p)
    assert ph.mesh.is_watertight and any("open boundary" in w for w in ph.warnings)
    np.testing.assert_allclose(ph.entry.origin_mm, side["entry"]["origin_mm"], atol=0.3)


def test_sidecar_entry_units_and_targets(gen1, tmp_path):
    mesh, side = gen1
    p, _ = write_phantom(tmp_path / "s.stl", mesh, side)
    ph = load_phantom(p)
    assert ph.entry.source == "sidecar" and len(ph.cap_faces) > 0
    assert set(ph.targets) == set(side["targets"])
    t = next(iter(ph.targets.values()))
    assert t["point_mm"].shape == (3,) and abs(np.linalg.norm(t["normal"]) - 1) < 1e-9
    # a sidecar declaring metres wins over the heuristic
    m = mesh.copy()
    m.apply_scale(0.001)
    q = tmp_path / "sm.stl"
    m.export(q)
    (tmp_path / "sm.json").write_text(json.dumps({"units": "m"}))
    assert load_phantom(q).units == "m"


@pytest.mark.parametrize("content,match", [
    ('{"units": "inch"}', "units must be"),
    ('{"entry": {"origin_mm": [0, 0]}}', "entry needs"),
    ("{not json", "not valid JSON"),
    ('{"targets": {"x": {"normal": [0, 0, 1]}}}', "point_mm"),
])
def test_bad_sidecar_is_refused(gen1, tmp_path, content, match):
    mesh, _ = gen1
    p = tmp_path / "b.stl"
    mesh.export(p)
    (tmp_path / "b.json").write_text(content)
    with pytest.raises(MeshError, match=match):
        load_phantom(p)


def _write(tmp_path, name, data: bytes):
    p = tmp_path / name
    p.write_bytes(data)
    return p


def test_bad_meshes_give_one_line_errors(tmp_path):
    import meshio

    cases = []
    cases.append((tmp_path / "missing.stl", "no such mesh file"))
    cases.append((_write(tmp_path, "empty.stl", b""), "empty"))
    cases.append((_write(tmp_path, "zero.stl", b"\0" * 80 + (0).to_bytes(4, "little")), "empty|no triangle|no usable"))
    cases.append((_write(tmp_path, "x.xyz", b"1 2 3\n"), "unsupported mesh format"))
    sheet = trimesh.Trimesh([[0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0]], [[0, 1, 2], [0, 2, 3]])
    sheet.export(tmp_path / "sheet.stl")
    cases.append((tmp_path / "sheet.stl", "encloses no lumen"))
    tiny = trimesh.creation.box((1.0, 1.0, 1.0))
    tiny.export(tmp_path / "tiny.stl")
    cases.append((tmp_path / "tiny.stl", "neither an airway in mm"))
    pc = trimesh.PointCloud(np.random.default_rng(0).random((50, 3)) * 100)
    pc.export(tmp_path / "cloud.ply")
    cases.append((tmp_path / "cloud.ply", "no triangle surface|empty"))
    pts = np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100.0]])
    meshio.write(str(tmp_path / "tet.vtk"), meshio.Mesh(pts, [("tetra", np.array([[0, 1, 2, 3]]))]))
    cases.append((tmp_path / "tet.vtk", "not a surface"))
    for path, match in cases:
        with pytest.raises(MeshError, match=match) as ei:
            load_phantom(path)
        assert "\n" not in str(ei.value)


def test_rounded_end_without_flat_cap_is_still_the_entry(tmp_path):
    # Issue 11 changes this (was: source 'tree'): a capsule-ended tube has no cap anywhere; its end
    # is found by anatomy and the entry is where the lumen stops being a full tube, on the axis:
    # radius 6 mm, so 0.8 x 6 = 4.8 mm is reached sqrt(36 - 4.8^2) = 3.6 mm into the hemisphere.
    tube = trimesh.creation.capsule(height=80.0, radius=6.0, count=[24, 24])
    p = tmp_path / "capsule.stl"
    tube.export(p)
    ph = load_phantom(p)
    assert ph.entry.source == "end" and any("not a flat cap" in w for w in ph.warnings)
    assert abs(abs(ph.entry.axis[2]) - 1.0) < 0.05
    assert abs(abs(ph.entry.origin_mm[2]) - 43.6) < 1.0 and np.linalg.norm(ph.entry.origin_mm[:2]) < 0.5
    # the dome beyond the entry plane is opened: no wall face there, every other face kept
    assert len(ph.cap_faces) > 0 and len(ph.wall_mesh.faces) == len(ph.mesh.faces) - len(ph.cap_faces)
    beyond = (ph.wall_mesh.triangles_center - ph.entry.origin_mm) @ ph.entry.axis < -0.5
    assert not beyond.any()


def test_repaired_mesh_is_cached_by_hash(gen1, tmp_path, monkeypatch):
    import planner.world.mesh.load as load_module

    mesh, _ = gen1
    p = tmp_path / "c.stl"
    mesh.export(p)
    a = load_phantom(p)
    files = list(cache_dir().glob("mesh-*.npz"))
    assert len(files) == 1

    def no_reading(*_a, **_k):
        raise AssertionError("the mesh was read and repaired again instead of taken from the cache")

    monkeypatch.setattr(load_module, "read_mesh", no_reading)
    b = load_phantom(p)  # must come from the cache
    with pytest.raises(AssertionError, match="again"):
        load_phantom(p, use_cache=False)  # and the guard does bite when the cache is not used
    assert np.array_equal(a.mesh.faces, b.mesh.faces) and np.allclose(a.entry.axis, b.entry.axis)
    assert np.array_equal(a.cap_faces, b.cap_faces)


def test_entry_and_caps_survive_vertex_noise(tmp_path):
    # segmentations are not exactly planar at their cuts: 0.03 mm per-vertex jitter
    mesh, side = generate_phantom(2, 3)
    noisy = mesh.copy()
    noisy.vertices = noisy.vertices + np.random.default_rng(7).normal(scale=0.03, size=noisy.vertices.shape)
    ends = [np.asarray(b["points_mm"][-1]) for b in side["ground_truth"]["branches"] if not b["children"]]
    caps = flat_caps(noisy)
    assert len(caps) == len(ends) + 1  # every cut end and the trachea, nothing else
    p = tmp_path / "noisy.stl"
    noisy.export(p)
    ph = load_phantom(p)
    np.testing.assert_allclose(ph.entry.origin_mm, side["entry"]["origin_mm"], atol=0.5)
    assert _angle_deg(ph.entry.axis, side["entry"]["axis"]) < 3.0


def test_collision_models_of_a_phantom_share_its_one_wall():
    # one wall representation: every model of a phantom queries the phantom's cleaned Wall
    ph = load_phantom(DEFAULT_PHANTOM)
    a, b = CollisionModel.from_phantom(ph), CollisionModel.from_phantom(ph)
    assert a.wall is b.wall is ph.wall
    assert len(a.wall.faces) == len(ph.wall_mesh.faces)  # the repaired wall has no degenerate face
    assert a.queries == b.queries == 0
