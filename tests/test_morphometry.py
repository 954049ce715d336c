"""Airway morphometry (``espin phantom stats``), the realism table and the calibrated generator.

Closed-form oracles: a hand-made Y-tree gives back the angles, lengths and diameters it was made
with; a straight trachea has no bow and no turn, a circular one the sagitta and the turn of its
arc; a straight tube goes down a capped cylinder to the far cap (less its radius and the margin),
a tilted one to where its axis meets the side wall; the two-sample KS statistic is 0 for one
sample against itself and 1 for disjoint ones. Then the real trees (``$ESPIN_REAL_DATA``, each
loaded once per module through the disk tree cache) against anatomic ranges from the
literature, and the calibrated generator: its shipped phantoms' lobar-angle medians within the
real trees' range (``results/morphometry/real_summary.csv``, the committed summary).
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from realdata import REPO, real_file

from planner.world.airway.patient_frame import patient_frame
from planner.world.airway.tree import AirwayTree, Branch
from planner.world.clearance.collision import CollisionModel
from planner.world.generator.calibrated import draw_calibrated_tree
from planner.world.generator.calibration import (
    SHIPPED_ANATOMY,
    TRIFURCATION_NAME,
    fit_anatomy,
    load_anatomy,
)
from planner.world.generator.generator import generate_phantom, write_phantom
from planner.world.geometry.polyline import arclength
from planner.world.morphometry import (
    LOBAR,
    MorphometrySettings,
    branch_rows,
    reach,
    trachea_shape,
    tube_reach_mm,
)
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom
from planner.world.realism import lobar_angles_in_range, realism_table, spread, values

DOWN = np.array([0.0, 0.0, -1.0])
SHIPPED = ("bronchus_s002", "bronchus_s003", "bronchus_s004", "bronchus_s005", "bronchus_s006",
           "bronchus_s007_g4", "bronchus_s008_v2")
REAL = [f"med-mpd-lidc/patient{i}/bronchialTree.nii.gz" for i in range(1, 6)] + ["lidc-idri-0066/airway_label.nii.gz"]


def _turned(axis, angle_deg: float, towards) -> np.ndarray:
    """``axis`` turned by ``angle_deg`` towards the direction ``towards`` (perpendicular to it)."""
    a = math.radians(angle_deg)
    return math.cos(a) * np.asarray(axis, float) + math.sin(a) * np.asarray(towards, float)


def _branch(name, parent, gen, start, direction, length_mm, diameter_mm, confidence=1.0) -> Branch:
    pts = np.asarray(start, float) + np.outer(np.linspace(0.0, length_mm, 21), direction)
    r = np.full(len(pts), diameter_mm / 2)
    return Branch(name, parent, gen, pts, r, length_mm, diameter_mm / 2, diameter_mm / 2, np.asarray(direction, float),
                  None, (), (0, len(pts)), confidence)


def _y_tree() -> AirwayTree:
    """Trachea down -z; RMB 30 deg to -x, LMB 45 deg to +x; RUL 90 deg off the RMB; RUL_apical
    (segmental) 40 deg off the RUL; a BI named with low confidence."""
    t = _branch("Trachea", None, 0, [0, 0, 0], DOWN, 100.0, 18.0)
    end = t.points_mm[-1]
    rmb_d = _turned(DOWN, 30.0, [-1, 0, 0])
    rmb = _branch("RMB", "Trachea", 1, end, rmb_d, 25.0, 14.0)
    lmb = _branch("LMB", "Trachea", 1, end, _turned(DOWN, 45.0, [1, 0, 0]), 50.0, 12.0)
    side = np.cross(rmb_d, [0, 1, 0])
    rul_d = _turned(rmb_d, 90.0, -side / np.linalg.norm(side))  # up and out, in the RMB's plane
    rul = _branch("RUL", "RMB", 2, rmb.points_mm[-1], rul_d, 15.0, 9.0)
    apical = _branch("RUL_apical", "RUL", 3, rul.points_mm[-1], _turned(rul_d, 40.0, [0, 1, 0]), 8.0, 5.0)
    bi = _branch("BI", "RMB", 2, rmb.points_mm[-1], rmb_d, 20.0, 10.0, confidence=0.2)
    return AirwayTree([t, rmb, lmb, rul, apical, bi], np.zeros(3))


def test_a_y_tree_gives_back_its_angles_lengths_and_diameters():
    rows, dropped = branch_rows(_y_tree(), DOWN, "LPS", "y")
    by = {r["branch"]: r for r in rows}
    assert dropped == ["BI"] and set(by) == {"RMB", "LMB", "RUL", "RUL_apical"}
    assert by["RMB"]["angle_from_parent_deg"] == pytest.approx(30.0, abs=0.01)
    assert by["LMB"]["angle_from_entry_deg"] == pytest.approx(45.0, abs=0.01)
    assert by["RUL"]["angle_from_parent_deg"] == pytest.approx(90.0, abs=0.01)
    assert by["RUL"]["angle_from_entry_deg"] == pytest.approx(120.0, abs=0.01)  # 30 + 90 in one plane
    assert by["RUL_apical"]["angle_from_parent_deg"] == pytest.approx(40.0, abs=0.01)
    assert [by[n]["length_mm"] for n in ("RMB", "LMB", "RUL")] == [25.0, 50.0, 15.0]
    assert [by[n]["diameter_mm"] for n in ("RMB", "LMB", "RUL")] == [14.0, 12.0, 9.0]
    assert (by["RMB"]["level"], by["RUL"]["level"], by["RUL_apical"]["level"]) == ("main", "lobar", "segmental")
    # RAS phantom: the same directions reported in LPS, x and y flipped
    ras = {r["branch"]: r for r in branch_rows(_y_tree(), DOWN, "RAS")[0]}
    assert ras["RMB"]["dir_x_lps"] == pytest.approx(-by["RMB"]["dir_x_lps"])
    assert ras["RMB"]["angle_from_parent_deg"] == by["RMB"]["angle_from_parent_deg"]


def test_a_straight_trachea_has_no_bow_and_no_turn():
    t = _branch("Trachea", None, 0, [0, 0, 0], DOWN, 100.0, 18.0)
    s = trachea_shape(t)
    assert s["trachea_bow_mm"] == 0.0 and s["trachea_turn_deg"] == pytest.approx(0.0, abs=1e-6)
    assert s["trachea_tilt_deg"] == pytest.approx(0.0, abs=1e-6) and s["trachea_z_lps"] == -1.0


def test_a_circular_trachea_has_its_arcs_sagitta_and_turn():
    """Radius of curvature 200 mm over 100 mm of arc (0.5 rad): sagitta 200 (1 - cos 0.25); the
    chords of the first and last 20 mm are 0.05 rad off the end tangents, so they turn 0.4 rad."""
    rc, phi = 200.0, 0.5
    th = np.linspace(0.0, phi, 401)
    pts = np.stack([rc * (1 - np.cos(th)), np.zeros_like(th), -rc * np.sin(th)], axis=1)
    t = Branch("Trachea", None, 0, pts, np.full(len(th), 9.0), rc * phi, 9.0, 9.0, DOWN, None, (), (0, len(th)))
    s = trachea_shape(t)
    assert s["trachea_bow_mm"] == pytest.approx(rc * (1 - math.cos(phi / 2)), abs=0.02)
    assert s["trachea_turn_deg"] == pytest.approx(math.degrees(phi - 20.0 / rc), abs=0.05)
    assert s["trachea_tilt_deg"] == pytest.approx(math.degrees(phi / 2), abs=0.05)  # the chord's
    # the arc bows to -x, across its chord (tilted phi / 2)
    assert (s["bow_x_lps"], s["bow_z_lps"]) == pytest.approx((-math.cos(phi / 2), -math.sin(phi / 2)), abs=1e-3)


@pytest.fixture(scope="module")
def cylinder():
    """A closed cylinder, radius 8 mm, 100 mm long along z, its top cap (the entry) at z = 50."""
    return CollisionModel(trimesh.creation.cylinder(radius=8.0, height=100.0, sections=256))


def test_a_straight_tube_reaches_the_far_end_of_a_straight_trachea(cylinder):
    s = MorphometrySettings(tube_diameter_mm=5.0, margin_mm=0.3, tilt_deg=10.0)
    top = np.array([0.0, 0.0, 50.0])
    # clear of the far cap by the tube's radius and the margin: 100 - 2.5 - 0.3 = 97.2, on a 0.5 mm grid
    assert tube_reach_mm(cylinder, top, DOWN[None], s)[0] == 97.0
    r = reach(cylinder, top, DOWN, s)
    assert r == {"straight_reach_mm": 97.0, "tilted_reach_mm": 97.0, "reach_tilt_deg": 0.0}


def test_a_tilted_tube_stops_where_its_axis_meets_the_side_wall(cylinder):
    """Tilted 10 deg from the axis, the tube's surface meets the wall (less the margin) after
    (8 - 2.5 - 0.3) / sin 10 deg = 29.9 mm."""
    s = MorphometrySettings(tube_diameter_mm=5.0, margin_mm=0.3)
    axis = _turned(DOWN, 10.0, [1, 0, 0])
    got = tube_reach_mm(cylinder, np.array([0.0, 0.0, 50.0]), axis[None], s)[0]
    assert got == pytest.approx((8.0 - 2.8) / math.sin(math.radians(10.0)), abs=0.6)


def test_ks_is_zero_for_one_sample_and_one_for_disjoint_ones():
    real = [{"branch": "RUL", "level": "lobar", "angle_from_parent_deg": v} for v in (70.0, 80.0, 90.0)]
    same = [dict(r) for r in real]
    apart = [{"branch": "RUL", "level": "lobar", "angle_from_parent_deg": v} for v in (20.0, 30.0)]
    table = realism_table((real, []), {"same": (same, []), "apart": (apart, [])})
    row = next(r for r in table if r["group"] == "RUL" and r["feature"] == "angle_from_parent_deg")
    assert row["same_ks"] == 0.0 and row["apart_ks"] == 1.0
    assert row["real_median"] == 80.0 and (row["real_min"], row["real_max"]) == (70.0, 90.0)
    assert row["same_in_range"] and not row["apart_in_range"]
    assert "RUL angle_from_parent_deg" in lobar_angles_in_range(table, "apart")
    assert lobar_angles_in_range(table, "same") == []
    assert spread(values(real, "RUL", "angle_from_parent_deg"))["q25"] == 75.0


def _true_direction(truth: dict, name: str) -> np.ndarray:
    """(3,) the principal direction of a drawn centreline beyond its parent's radius (the part
    outside the bifurcation zone, as the measured core)."""
    b = truth[name]
    p = np.asarray(b["points_mm"], float)
    s = arclength(p)
    r0 = float(np.mean(truth[b["parent"]]["radius_mm"])) if b["parent"] else 0.0
    q = p[s >= min(r0, 0.4 * s[-1])]
    d = np.linalg.svd(q - q.mean(0))[2][0]
    return d if d @ (p[-1] - p[0]) >= 0 else -d


def test_a_generated_phantoms_measured_directions_follow_its_ground_truth():
    """The default phantom through the whole pipeline (mesh, skeleton, names): the main bronchi's
    measured directions within 4 deg of the drawn ones, the lobar ones' within 5 deg in the
    median and 15 deg at worst (a lobar bronchus 2 diameters long has a core of a few mm)."""
    ph = load_phantom(DEFAULT_PHANTOM)
    rows, dropped = branch_rows(ph.tree, ph.entry.axis, patient_frame(ph).name)
    truth = {b["name"]: b for b in ph.sidecar["ground_truth"]["branches"]}
    assert dropped == []
    err = {r["branch"]: math.degrees(math.acos(np.clip(ph.tree.branch(r["branch"]).direction
                                                       @ _true_direction(truth, r["branch"]), -1, 1)))
           for r in rows if r["level"] in ("main", "lobar")}
    assert err["RMB"] < 4.0 and err["LMB"] < 4.0
    lobar = [e for n, e in err.items() if n in LOBAR]
    assert len(lobar) == len(LOBAR) and np.median(lobar) < 5.0 and max(lobar) < 15.0


@pytest.fixture(scope="module")
def real_rows():
    """Branch rows and trachea shape of the six real trees (skipped, saying why, without the data)."""
    out = {}
    for rel in REAL:
        ph = load_phantom(real_file(rel))
        pf = patient_frame(ph)
        rows, _ = branch_rows(ph.tree, ph.entry.axis, pf.name, rel)
        out[rel] = ({r["branch"]: r for r in rows}, trachea_shape(ph.tree.branches[0], pf.name))
    return out


def test_real_trees_have_anatomic_angles(real_rows):
    """Anatomic ranges (Haskin & Goodman 1982: carina 50-100 deg; the RUL leaves the RMB near a
    right angle; the LLL continues the LMB; the LMB longer than the RMB). The right main bronchus
    is steeper than the left against the trachea's mean axis in five, not in LIDC-IDRI 0066, whose
    trachea turns: so only the sum is checked."""
    for rel, (by, shape) in real_rows.items():
        rmb, lmb = by["RMB"]["angle_from_parent_deg"], by["LMB"]["angle_from_parent_deg"]
        assert 15.0 <= min(rmb, lmb) and max(rmb, lmb) <= 65.0, rel
        assert 50.0 <= rmb + lmb <= 100.0, rel
        assert 55.0 <= by["RUL"]["angle_from_parent_deg"] <= 110.0, rel
        assert by["LLL"]["angle_from_parent_deg"] < 30.0 and by["LUL"]["angle_from_parent_deg"] > 45.0, rel
        assert by["LMB"]["length_mm"] > by["RMB"]["length_mm"], rel
        assert 60.0 <= shape["trachea_length_mm"] <= 150.0 and shape["trachea_bow_mm"] > 1.0, rel


def _real_range() -> dict:
    with (REPO / "results" / "morphometry" / "real_summary.csv").open(newline="") as f:
        return {(r["group"], r["feature"]): (float(r["min"]), float(r["max"])) for r in csv.DictReader(f)}


def test_the_shipped_cohorts_lobar_angle_medians_lie_in_the_real_range():
    """Measured on the shipped calibrated phantoms (trees from the disk cache), against the real
    trees' range the committed summary holds."""
    rng_ = _real_range()
    rows = []
    for name in SHIPPED:
        ph = load_phantom(REPO / "phantoms" / f"{name}.stl")
        rows += branch_rows(ph.tree, ph.entry.axis, patient_frame(ph).name, name)[0]
    for g in LOBAR:
        for col in ("angle_from_parent_deg", "angle_from_entry_deg"):
            lo, hi = rng_[(g, col)]
            assert lo <= np.median(values(rows, g, col)) <= hi, f"{g} {col}"


def test_calibrated_drawing_keeps_angles_from_the_parent_in_the_real_range():
    """Drawn (not meshed) trees of 40 seeds: every named bronchus's angle from its parent within
    the calibrated range at variation 1, and the median of each within it too."""
    anatomy = load_anatomy()
    angles: dict = {}
    for seed in range(40):
        tree = {b.name: b for b in draw_calibrated_tree(seed, 3, anatomy)}
        for n, b in tree.items():
            s = anatomy["branches"].get(n, {}).get("angle_from_parent_deg")
            if s and b.parent:
                a = math.degrees(math.acos(np.clip(b.direction @ tree[b.parent].direction, -1, 1)))
                assert s["min"] - 1e-6 <= a <= s["max"] + 1e-6, (seed, n)
                angles.setdefault(n, []).append(a)
    assert set(LOBAR) <= set(angles)


def test_a_bi_trifurcation_share_of_one_gives_three_daughters():
    anatomy = load_anatomy()
    anatomy["variants"] = {"bi_trifurcation_share": 1.0, "bi_trees": 1}
    tree = {b.name: b for b in draw_calibrated_tree(3, 3, anatomy)}
    assert set(tree["BI"].children) == {"RML", "RLL", TRIFURCATION_NAME}
    none = {b.name: b for b in draw_calibrated_tree(3, 3, load_anatomy())}
    assert TRIFURCATION_NAME not in none and len(none["BI"].children) == 2


def test_fitting_gives_back_the_medians_and_ranges_it_was_given():
    rows = [{"branch": "RUL", "parent": "RMB", "level": "lobar", "angle_from_parent_deg": a, "length_mm": 10.0 + a / 10,
             "diameter_mm": 9.0, "dir_x_lps": -1.0, "dir_y_lps": 0.0, "dir_z_lps": 0.0} for a in (70.0, 80.0, 90.0)]
    trees = [{"trachea_length_mm": v, "trachea_diameter_mm": 17.0, "trachea_bow_mm": 5.0, "trachea_tilt_deg": 10.0,
              "trachea_x_lps": 0.0, "trachea_y_lps": 0.0, "trachea_z_lps": -1.0, "bow_x_lps": 1.0, "bow_y_lps": 0.0,
              "bow_z_lps": 0.0, "bi_daughters": 2} for v in (90.0, 100.0, 110.0)]
    a = fit_anatomy(rows, trees)
    rul = a["branches"]["RUL"]
    assert rul["angle_from_parent_deg"] == {"median": 80.0, "sd": 10.0, "min": 70.0, "max": 90.0, "n": 3}
    assert rul["direction_lps"] == [-1.0, 0.0, 0.0] and rul["direction_sd_deg"] == 0.0
    assert a["trachea"]["length_mm"]["median"] == 100.0 and a["trachea"]["direction_lps"] == [0.0, 0.0, -1.0]
    assert a["variants"]["bi_trifurcation_share"] == 0.0 and "direction_lps" not in a["branches"]["LUL"]


def test_stats_on_a_missing_path_is_one_line_and_exit_2(tmp_path):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, "-m", "planner.cli", "phantom", "stats", str(tmp_path / "none.stl"),
                        "--out", str(out)], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "no file or folder" in p.stderr
    assert not out.exists()


def test_the_shipped_calibrated_phantom_is_what_its_command_makes(tmp_path):
    """bronchus_s002 regenerated by its sidecar's command gives the same mesh bytes, and the
    sidecar names the anatomy file it was drawn from by its sha256."""
    shipped = json.loads((REPO / "phantoms" / "bronchus_s002.json").read_text())["provenance"]
    assert "--anatomy calibrated" in shipped["command"] and shipped["settings"]["anatomy"] == "calibrated"
    mesh_path, _ = write_phantom(tmp_path / "bronchus_s002.stl", *generate_phantom(2, 3, anatomy="calibrated"))
    assert mesh_path.read_bytes() == (REPO / "phantoms" / "bronchus_s002.stl").read_bytes()
    assert shipped["anatomy_sha256"] == hashlib.sha256(SHIPPED_ANATOMY.read_bytes()).hexdigest()


def test_stats_reads_tables_back_and_writes_the_realism_table(tmp_path):
    """The committed generated tables read back (no mesh measured): the old cohort as the
    reference, the calibrated one against it; realism.csv/.md and both figures written, and the
    calibrated lobar angles flagged outside the old cohort's range (it turns far more)."""
    res = tmp_path / "res"
    p = subprocess.run([sys.executable, "-m", "planner.cli", "phantom", "stats",
                        str(REPO / "results" / "morphometry" / "calibrated.csv"), "--name", "calibrated",
                        "--real", str(REPO / "results" / "morphometry" / "before.csv"), "--out", str(res), "--json"],
                       capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert len(out["trees"]) == 7 and "RUL angle_from_parent_deg" in out["lobar_angles_outside_real_range"]
    names = {f.name for f in res.iterdir()}
    assert {"realism.csv", "realism.md", "morphometry_branches.png", "morphometry_trees.png"} <= names
    assert (res / "realism.md").read_text().startswith("| group | feature | real median")
