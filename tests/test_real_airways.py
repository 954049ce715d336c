"""Real airway exports, end to end: a patient CT tree (LIDC-IDRI 0066, its marching-cubes STL
under ``$ESPIN_REAL_DATA``) and the degraded copies real exports look like. Each copy
must give the clean original's entry (within 2 mm and 10 deg) and its names."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import rng
from realdata import (
    LIDC_STL,
    RAS2LPS,
    decimate,
    fan_cap,
    hollow,
    noisy,
    open_end,
    real_file,
    rough_cap,
    tilted_cut,
)

from planner.core.cache import using_cache_dir
from planner.figures.phantom import figure_frame
from planner.world.airway.lobar_names import TRACHEA_DIAMETER_MM, TRACHEA_LENGTH_MM
from planner.world.airway.patient_frame import patient_frame
from planner.world.phantom import load_phantom

NAMED = {"Trachea", "RMB", "LMB", "RUL", "BI", "LUL", "LLL"}
"""The names a tree to generation 2 must have (the lobar bronchi)."""


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One private disk cache for the module (the degraded copies are loaded once each)."""
    with using_cache_dir(tmp_path_factory.mktemp("cache")):
        yield


@pytest.fixture(scope="module")
def lidc_full(cache):
    return load_phantom(real_file(LIDC_STL))


@pytest.fixture(scope="module")
def small(cache, tmp_path_factory):
    """(folder, the LIDC tree decimated to 20k faces, its Phantom): the clean original of the copies."""
    folder = tmp_path_factory.mktemp("real")
    mesh = decimate(trimesh.load(real_file(LIDC_STL)), 20_000)
    mesh.export(folder / "clean.stl")
    return folder, mesh, load_phantom(folder / "clean.stl")


def _angle_deg(a, b) -> float:
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def _gen2(ph) -> dict:
    return {b.name: b for b in ph.tree.branches if b.generation <= 2}


def test_full_patient_tree_entry_trachea_and_names(lidc_full):
    ph = lidc_full
    tree = ph.tree
    # the trachea's flat top (z superior, RAS scanner coordinates), its axis down the trachea
    assert ph.entry.source == "cap" and abs(ph.entry.origin_mm[2] - 477.8) < 1.0
    assert ph.entry.axis[2] < -0.8
    t = tree.branch("Trachea")
    assert TRACHEA_DIAMETER_MM[0] <= 2 * t.mean_radius_mm <= TRACHEA_DIAMETER_MM[1]
    assert TRACHEA_LENGTH_MM[0] <= t.length_mm <= TRACHEA_LENGTH_MM[1]
    assert NAMED | {"RML", "RLL"} <= set(tree.names())
    # the file is RAS (NIfTI world) but nothing says so: the anatomy puts the right main bronchus
    # at +x (the shorter, wider one), so the frame is decided as RAS, without a warning
    rmb, lmb = tree.branch("RMB"), tree.branch("LMB")
    assert rmb.points_mm[-1][0] > lmb.points_mm[-1][0]
    assert rmb.length_mm < lmb.length_mm and rmb.mean_radius_mm > lmb.mean_radius_mm
    assert (patient_frame(ph).name, patient_frame(ph).source) == ("RAS", "anatomy")
    assert not any("patient frame is" in w for w in tree.warnings)
    # deeper branches keep systematic ids under their named parent
    deep = [b for b in tree.branches if b.generation >= 4]
    assert deep and all(b.name.startswith(b.parent + ".") for b in deep)
    assert {"RMB", "LMB", "BI"} <= {s["name"] for s in tree.suggested_targets()}
    # the tree figure labels the axes by the anatomy when no frame was declared: RAS words
    assert ph.frame_source == "default" and figure_frame(ph, tree) == ("RAS", "by the bronchi")
    assert not any("organ-wall" in w for w in ph.warnings) and not any("runs along" in w for w in tree.warnings)


def _copies(mesh):
    r = rng(11)
    return {
        "open_end": (open_end(mesh), None),
        "few_large_triangles": (fan_cap(mesh), None),
        "rough_cap": (rough_cap(mesh, r), None),
        "tilted_cap": (tilted_cut(mesh), None),
        "hollow_wall": (hollow(mesh), None),
        "noise_0.1mm": (noisy(mesh, r), None),
        "lps": (mesh.copy().apply_transform(RAS2LPS), RAS2LPS[:3, :3]),
        "metres": (mesh.copy().apply_scale(0.001), None),
    }


@pytest.fixture(scope="module")
def degraded(small):
    folder, mesh, _ = small
    out = {}
    for name, (m, back) in _copies(mesh).items():
        ext = {"lps": ".ply", "metres": ".obj", "hollow_wall": ".stl"}.get(name, ".stl")
        p = folder / f"{name}{ext}"
        m.export(p)
        out[name] = (load_phantom(p), back)
    return out


@pytest.mark.parametrize("name", ["open_end", "few_large_triangles", "rough_cap", "tilted_cap", "hollow_wall",
                                  "noise_0.1mm", "lps", "metres"])
def test_degraded_copy_same_entry_and_names(small, degraded, name):
    clean = small[2]
    ph, back = degraded[name]
    o, a = ph.entry.origin_mm, ph.entry.axis
    if back is not None:  # the LPS copy: compare in the original's frame
        o, a = back @ o, back @ a
    d = o - clean.entry.origin_mm
    along = float(d @ clean.entry.axis)
    # the same tube's centre within 2 mm; the entry plane along it within 2.5 mm (a rough cut
    # moves where the lumen stops being a full tube)
    assert np.linalg.norm(d - along * clean.entry.axis) < 2.0 and abs(along) < 2.5
    assert _angle_deg(a, clean.entry.axis) < 10.0
    got, want = _gen2(ph), _gen2(clean)
    assert set(got) == set(want) == NAMED
    for n in NAMED:  # the same branch under each name, not just the same labels
        end = got[n].points_mm[-1] if back is None else back @ got[n].points_mm[-1]
        assert np.linalg.norm(end - want[n].points_mm[-1]) < 8.0, n
    # the entry cap is not part of the wall, whatever the end looked like
    assert len(ph.cap_faces) > 0 and len(ph.wall_mesh.faces) == len(ph.mesh.faces) - len(ph.cap_faces)


def test_degraded_copies_say_what_was_done(degraded):
    assert any("hollow phantom" in w for w in degraded["hollow_wall"][0].warnings)
    assert any("open boundary" in w for w in degraded["open_end"][0].warnings)
    assert degraded["metres"][0].units == "m"
    # in LPS the right main bronchus is at -x: the frame is decided as LPS, no frame warning
    assert not any("patient frame" in w for w in degraded["lps"][0].tree.warnings)
    assert patient_frame(degraded["lps"][0]).name == "LPS"
    # a lumen, however degraded (the hollow phantom's outer wall is a separate surface), is no organ wall
    assert not any("organ-wall" in w for ph, _ in degraded.values() for w in ph.warnings)
