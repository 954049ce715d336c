"""Airway models that are organ walls, not lumens (anatomical atlases, CCF reference organs):
detected from the geometry (sustained ring sections along the long axis) and replaced by their
airway (the cavity, the solid tubes), tested on voxel sets with closed-form answers and on
synthetic organ models built in tests/organs.py: a thick-walled trachea cup on solid bronchi, and
the organ wall of a generated phantom's lumen. The real HuBMAP organs are in test_real_hubmap.py.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import rng
from organs import cup_model, organ_wall_of
from scipy.spatial.transform import Rotation

from planner.core.cache import using_cache_dir
from planner.core.errors import MeshError
from planner.figures.phantom import anatomical_views, render_organ_sections
from planner.world.mesh.organ_wall import MIN_CAVITY_MM, MIN_RUN_MM, detect_organ_wall
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom

H = 0.5
"""Voxel pitch of the closed-form voxel sets, mm."""


def _tube(length_mm: float, outer_mm: float, inner_mm: float, floor_mm: float = 0.0) -> np.ndarray:
    """Voxels (long axis first) of a tube along axis 0: tissue between radii ``inner_mm`` and
    ``outer_mm`` (inner 0: a solid rod), closed by a floor ``floor_mm`` thick at its start."""
    n = int(length_mm / H)
    m = int(2 * outer_mm / H) + 8
    y, z = np.meshgrid((np.arange(m) - m / 2 + 0.5) * H, (np.arange(m) - m / 2 + 0.5) * H, indexing="ij")
    r = np.hypot(y, z)
    ring = (r <= outer_mm) & (r >= inner_mm)
    vox = np.zeros((n + 8, m, m), bool)
    vox[4:n + 4] = ring
    vox[4:4 + int(floor_mm / H)] = r <= outer_mm
    return vox


def test_a_ring_tube_is_an_organ_wall_with_its_wall_and_cavity():
    found, cav = detect_organ_wall(_tube(80.0, 11.0, 8.0, floor_mm=3.0), H)
    assert found is not None
    assert abs(found.cavity_diameter_mm - 16.0) < 0.6  # a 16 mm hole
    assert abs(found.wall_mm - 3.0) < 0.6  # a 3 mm wall
    assert abs(found.ring_run_mm - 77.0) < 1.5  # 80 mm less the floor
    assert found.open_ends == (False, True)  # a cup: closed by its floor, open at the far end


@pytest.mark.parametrize("what, vox", [
    ("solid rod", _tube(80.0, 9.0, 0.0)),
    ("a pit, not a tube: rings over less than two cavity diameters", _tube(0.9 * 2 * 16.0, 11.0, 8.0, floor_mm=3.0)),
    ("a ring shorter than the shortest run", _tube(0.9 * MIN_RUN_MM, 3.0, 1.2, floor_mm=1.0)),
    ("pores narrower than an airway", _tube(80.0, 9.0, 0.45 * MIN_CAVITY_MM)),
])
def test_lumens_and_near_misses_are_not_organ_walls(what, vox):
    assert detect_organ_wall(vox, H)[0] is None, what


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One private disk cache for the module."""
    with using_cache_dir(tmp_path_factory.mktemp("cache")):
        yield tmp_path_factory.mktemp("organs")


@pytest.fixture(scope="module")
def cup(cache):
    model = cup_model(pitch_mm=0.6)
    model.mesh.export(cache / "cup.stl")
    return model, load_phantom(cache / "cup.stl")


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def test_cup_on_solid_bronchi_gives_the_cavity_as_trachea_and_the_solids_as_bronchi(cup):
    model, ph = cup
    assert sum("organ-wall model" in w for w in ph.warnings) == 1
    # the entry is the cup's mouth, not the end of a bronchus
    assert np.linalg.norm(ph.entry.origin_mm - model.mouth_mm) < 2.0 and ph.entry.source == "cap"
    assert _angle_deg(ph.entry.axis, [0, 0, -1]) < 10.0
    tree = ph.tree
    assert set(tree.names()) == {"Trachea", "RMB", "LMB"}
    t = tree.branch("Trachea")
    assert abs(2 * t.mean_radius_mm - 2 * model.cavity_radius_mm) < 2.0  # the cavity, not the 22 mm organ
    assert abs(t.length_mm - np.linalg.norm(model.mouth_mm - model.carina_mm)) < 8.0
    rmb, lmb = tree.branch("RMB"), tree.branch("LMB")
    assert np.linalg.norm(rmb.points_mm[-1] - model.right_tip_mm) < 6.0
    assert np.linalg.norm(lmb.points_mm[-1] - model.left_tip_mm) < 6.0
    assert rmb.length_mm < lmb.length_mm and rmb.mean_radius_mm > lmb.mean_radius_mm
    assert not tree.warnings  # a plausible trachea, the right bronchus at -x as LPS says


def test_cup_turned_and_in_metres_gives_the_same_airway(cup, cache):
    """The rule looks at the model's own long axis, not the file's axes, and at any units."""
    model, ph = cup
    rot = Rotation.from_rotvec(rng(3).normal(size=3) * 0.6).as_matrix()
    m = model.mesh.copy()
    m.vertices = (m.vertices @ rot.T) * 0.001
    m.export(cache / "cup_turned_m.obj")
    turned = load_phantom(cache / "cup_turned_m.obj")
    assert turned.units == "m" and any("organ-wall model" in w for w in turned.warnings)
    back = rot.T
    assert np.linalg.norm(back @ turned.entry.origin_mm - ph.entry.origin_mm) < 2.0
    assert _angle_deg(back @ turned.entry.axis, ph.entry.axis) < 10.0
    for n in ("Trachea", "RMB", "LMB"):
        assert np.linalg.norm(back @ turned.tree.branch(n).points_mm[-1] - ph.tree.branch(n).points_mm[-1]) < 6.0, n


@pytest.fixture(scope="module")
def generated(cache):
    """The default shipped phantom (a generated lumen, its sidecar's entry and names)."""
    return load_phantom(DEFAULT_PHANTOM)


def test_organ_wall_of_a_generated_phantom_gives_its_lumen_tree(cache, generated):
    """A generated lumen wrapped in a 2.5 mm tissue shell, open at the trachea and closed over
    every distal cut (no sidecar): the derived airway has the lumen's entry and, by anatomy, its
    generator's names to the lobar bronchi."""
    lumen = generated
    wall = organ_wall_of(lumen.mesh, lumen.entry.origin_mm, lumen.entry.axis, wall_mm=2.5)
    wall.export(cache / "wall.stl")
    ph = load_phantom(cache / "wall.stl")
    assert any("organ-wall model" in w and "2." in w for w in ph.warnings)
    assert np.linalg.norm(ph.entry.origin_mm - lumen.entry.origin_mm) < 2.0
    assert _angle_deg(ph.entry.axis, lumen.entry.axis) < 10.0
    got = {b.name: b for b in ph.tree.branches if b.generation <= 2}
    want = {b.name: b for b in lumen.tree.branches if b.generation <= 2}
    assert set(got) == set(want) == {"Trachea", "RMB", "LMB", "RUL", "BI", "LUL", "LLL"}
    for n in ("Trachea", "RMB", "LMB"):
        assert np.linalg.norm(got[n].points_mm[-1] - want[n].points_mm[-1]) < 4.0, n
        assert abs(got[n].mean_radius_mm - want[n].mean_radius_mm) < 0.6, n


def test_a_lumen_is_left_as_it_is(generated):
    ph = generated
    assert not any("organ-wall" in w for w in ph.warnings)
    assert len(ph.mesh.faces) == len(trimesh.load(DEFAULT_PHANTOM).faces)


def test_figure_views_follow_the_frame_and_the_trachea():
    lps = anatomical_views("LPS", np.array([0.0, 0.1, 0.99]))
    ras = anatomical_views("RAS", np.array([0.0, 0.0, 1.0]))
    assert "patient left" in lps[0].xlabel and not lps[0].flip_i  # +x left: the right on the viewer's left
    assert "patient right" in ras[0].xlabel and ras[0].flip_i and ras[1].flip_i  # RAS flipped to the same view
    assert "posterior" in lps[1].xlabel and "anterior" in ras[1].xlabel
    yup = anatomical_views("LPS", np.array([0.05, 0.9, 0.4]))  # a y-up organ model: z is not superior
    assert (yup[0].i, yup[0].j) == (0, 1) and "up the trachea" in yup[0].ylabel
    assert not any("patient" in v.xlabel for v in yup)


def test_sections_figure_of_an_organ_model_and_none_of_a_lumen(cup, cache):
    out = render_organ_sections(cache / "cup.stl", cache / "cup_sections.png")
    assert out.stat().st_size > 10_000
    with pytest.raises(MeshError, match="lumen, not an organ-wall model"):
        render_organ_sections(DEFAULT_PHANTOM, cache / "lumen_sections.png")
