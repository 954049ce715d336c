"""Branch names against anatomical landmarks nobody here chose, the patient frame, and which
branch a point is in.

The five med-mpd-lidc trees (``$ESPIN_REAL_DATA/med-mpd-lidc/patientN``: a label map and its
``landmarks.json``, labelled by anatomy independently of espin): every ``high`` landmark lies in
the branch espin gives that name, every ``high`` subtree point in the subtree of the branch
espin gives that lobe's name, from the label map and from its mesh (an STL: no frame, so the frame
is decided from the anatomy), and from degraded copies of the mesh (each degradation on one
patient, to keep the cost down). Each label map is loaded once per session, its mesh and copies
derived from that one load. Plus LIDC-IDRI 0066 (bundled), the naming rules on hand-made trees,
and ``phantom info --locate``.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import trimesh
from conftest import rng
from realdata import (
    RAS2LPS,
    REPO,
    decimate,
    find_real_file,
    noisy,
    real_file,
    skip_reason,
    without_faces,
)

from planner.world.airway.lobar_names import anatomical_names, confidence_level
from planner.world.airway.locate import branch_at, locate
from planner.world.airway.naming import absorb_buds
from planner.world.airway.patient_frame import patient_frame
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom

PATIENTS = [f"patient{i}" for i in range(1, 6)]
LOBAR = ("Trachea", "RMB", "LMB", "RUL", "BI", "RML", "RLL", "LUL", "LLL", "Lingula")
DEGRADED = {"decimated": "patient1", "noise_0.1mm": "patient2", "lps": "patient3", "metres": "patient4",
            "open_end": "patient5"}
"""Each degraded copy of the mesh on one patient (all five patients, all five degradations)."""


def _rel(patient: str, name: str) -> str:
    return f"med-mpd-lidc/{patient}/{name}"


_loaded: dict = {}


def _label_phantom(patient: str):
    """The patient's label map, loaded once per session (skipped, saying why, without the data)."""
    if patient not in _loaded:
        _loaded[patient] = load_phantom(real_file(_rel(patient, "bronchialTree.nii.gz")))
    return _loaded[patient]


def _landmarks(patient: str) -> dict:
    return json.loads(real_file(_rel(patient, "landmarks.json")).read_text())


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    """patient -> the STL of its label map's mesh (marching cubes, RAS mm, no frame in the file)."""
    folder = tmp_path_factory.mktemp("mesh")
    out = {}

    def get(patient):
        if patient not in out:
            p = folder / f"{patient}.stl"
            _label_phantom(patient).mesh.export(p)
            out[patient] = p
        return out[patient]

    return get


def _hits(ph, patient: str, to_copy=None) -> tuple[list, list, list]:
    """(landmark names missed, subtree points missed, every landmark's located branch name) of
    ``ph``; ``to_copy`` (3, 3) maps the landmarks' RAS points into the copy's frame."""
    lm = _landmarks(patient)
    m = np.eye(3) if to_copy is None else to_copy
    tree = ph.tree
    missed, sub_missed, got = [], [], {}
    for name, v in lm["landmarks"].items():
        b, _d, _r = branch_at(tree, m @ np.asarray(v["point_mm"], float))
        got[name] = b.name
        if v["confidence"] == "high" and b.name != name:
            missed.append(f"{name}->{b.name}")
    for name, v in lm.get("subtree_points", {}).items():
        b, _d, _r = branch_at(tree, m @ np.asarray(v["point_mm"], float))
        if v.get("confidence") == "high" and name not in [a.name for a in tree.ancestors(b.name)]:
            sub_missed.append(f"{name}->{b.name}")
    return missed, sub_missed, got


@pytest.mark.parametrize("patient", PATIENTS)
def test_label_map_landmarks_lie_in_the_branches_of_their_names(patient):
    ph = _label_phantom(patient)
    missed, sub_missed, _ = _hits(ph, patient)
    assert not missed and not sub_missed, (missed, sub_missed)
    # the header declares RAS and the anatomy agrees; every lobar name present is sure
    pf = patient_frame(ph)
    assert (pf.name, pf.source) == ("RAS", "header") and "agrees" in pf.evidence
    for b in ph.tree.branches:
        if b.name in LOBAR:
            assert b.confidence_level == "high", (b.name, b.name_confidence)


@pytest.mark.parametrize("patient", PATIENTS)
def test_the_mesh_of_a_label_map_gives_the_same_names_and_decides_the_frame(patient, meshes):
    ph = load_phantom(meshes(patient))
    missed, sub_missed, got = _hits(ph, patient)
    assert not missed and not sub_missed, (missed, sub_missed)
    assert got == _hits(_label_phantom(patient), patient)[2]  # every landmark, medium ones too
    pf = patient_frame(ph)
    assert ph.frame_source == "default" and (pf.name, pf.source) == ("RAS", "anatomy"), pf
    assert "+x" in pf.evidence and "anterior (+y)" in pf.evidence
    assert not any("patient frame is" in w for w in ph.tree.warnings)


def _open_end(ph, depth_mm: float = 3.0) -> trimesh.Trimesh:
    """``ph``'s mesh cut open across the trachea ``depth_mm`` inside its entry: the faces beyond
    the plane (near the entry) removed, the end left uncapped."""
    e = ph.entry
    o = e.origin_mm + depth_mm * e.axis
    v = ph.mesh.vertices
    near = np.linalg.norm(v - e.origin_mm, axis=1) < 3.0 * (e.radius_mm or 10.0) + depth_mm
    beyond = ((v - o) @ e.axis < 0) & near
    return without_faces(ph.mesh, np.nonzero(beyond[ph.mesh.faces].any(1))[0])


def _degraded(kind: str, patient: str, folder) -> tuple:
    """(path of the degraded copy, the (3, 3) map of RAS points into it). The copies start from
    the mesh decimated to 60k faces (cheaper to load; decimated further for "decimated")."""
    lp = _label_phantom(patient)
    mesh = decimate(lp.mesh, 60_000)
    back = None
    if kind == "decimated":
        mesh = decimate(lp.mesh, 25_000)
    elif kind == "noise_0.1mm":
        mesh = noisy(mesh, rng(21))
    elif kind == "lps":
        mesh.apply_transform(RAS2LPS)
        back = RAS2LPS[:3, :3]
    elif kind == "metres":
        mesh.apply_scale(0.001)
    elif kind == "open_end":
        mesh = _open_end(lp)
    p = folder / f"{patient}_{kind}.{'ply' if kind == 'lps' else 'obj' if kind == 'metres' else 'stl'}"
    mesh.export(p)
    return p, back


ROOTING = ("an open trachea end cut across the tube and closed by a fan leaves skeleton spurs at the entry: the "
           "tree is rooted on a stub a few mm long (rooting, in airway.py, not naming)")


@pytest.mark.parametrize("kind", [k if k != "open_end" else pytest.param(k, marks=pytest.mark.xfail(reason=ROOTING))
                                  for k in DEGRADED])
def test_degraded_copies_keep_the_lobar_names(kind, tmp_path):
    patient = DEGRADED[kind]
    path, back = _degraded(kind, patient, tmp_path)
    ph = load_phantom(path)
    missed, sub_missed, _ = _hits(ph, patient, back)
    assert not missed and not sub_missed, (kind, missed, sub_missed)
    assert patient_frame(ph).name == ("LPS" if kind == "lps" else "RAS")
    if kind == "metres":
        assert ph.units == "m"


def test_lidc_0066_keeps_its_names():
    ph = load_phantom(real_file("lidc-idri-0066/airway_label.nii.gz"))
    tree = ph.tree
    assert set(LOBAR) - {"Lingula"} <= set(tree.names())
    ax = {n: tree.branch(n).direction for n in ("RML", "RLL", "RUL")}
    assert ax["RML"][1] > 0.3 > ax["RLL"][1]  # RAS: the RML anterior, the RLL posterior
    assert ax["RUL"][2] > 0.0  # the RUL superior
    assert tree.branch("RMB").points_mm[-1][0] > tree.branch("LMB").points_mm[-1][0]
    pf = patient_frame(ph)
    assert (pf.name, pf.source) == ("RAS", "header") and "agrees" in pf.evidence


# ---- the rules on hand-made trees (no data needed)

def _branch(key, parent, direction, length, radius, children=(), gen=1, start=(0, 0, 0)):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    pts = np.asarray(start, float) + np.linspace(0, length, 12)[:, None] * d
    return {"key": key, "parent": parent, "children": tuple(children), "points_mm": pts, "direction": d,
            "mean_radius_mm": radius, "min_radius_mm": radius, "radius_mm": np.full(12, radius),
            "length_mm": float(length), "core": (2, 10), "generation": gen, "branching_angle_rad": 0.5}


def _lps_tree(bi_children):
    """A tree in LPS (right -x, anterior -y, superior +z) down to the BI's children ``bi_children``
    [(key, direction, length, radius)]."""
    bs = [_branch("t", None, (0, 0, -1), 100, 8, ("r", "l"), 0),
          _branch("r", "t", (-0.5, 0, -0.85), 25, 7, ("rul", "bi")),
          _branch("l", "t", (0.7, 0, -0.7), 50, 5.5, ("lul", "lll")),
          _branch("rul", "r", (-0.9, 0, 0.4), 15, 4.5, (), 2), _branch("bi", "r", (-0.3, 0, -0.95), 25, 5.5,
                                                                         [c[0] for c in bi_children], 2),
          _branch("lul", "l", (0.8, -0.4, 0.4), 15, 4.5, (), 2), _branch("lll", "l", (0.6, 0.3, -0.75), 15, 4.8, (), 2)]
    bs += [_branch(k, "bi", d, length, r, (), 3) for k, d, length, r in bi_children]
    return bs


def test_a_trifurcating_bi_gives_b6_no_lobar_name():
    # BI -> basal trunk (large, inferior), RML (anterior, -y in LPS), B6 (posterior, +y)
    names, conf, _ = anatomical_names(_lps_tree([("basal", (-0.2, 0.1, -0.97), 30, 5.0),
                                                 ("b6", (-0.2, 0.95, 0.1), 12, 3.6),
                                                 ("rml", (-0.4, -0.9, -0.3), 15, 3.0)]), "LPS", "sidecar")
    assert (names["rml"], names["basal"]) == ("RML", "RLL") and names["b6"] == "BI.3"
    assert confidence_level(conf["rml"]) == "high"


def test_the_larger_posterior_daughter_is_the_rll_whatever_points_up():
    # the RML points a little more superiorly than the basal trunk: still the smaller, anterior one
    names, conf, _ = anatomical_names(_lps_tree([("basal", (-0.3, 0.5, -0.8), 30, 5.0),
                                                 ("rml", (-0.3, -0.9, -0.3), 15, 3.0)]))
    assert (names["rml"], names["basal"]) == ("RML", "RLL")
    assert names["r"] == "RMB" and names["rul"] == "RUL" and names["lul"] == "LUL"


def test_cues_that_disagree_give_a_low_confidence_and_a_warning():
    # two daughters of the BI alike in size and both pointing sideways: no anterior one to tell
    names, conf, warns = anatomical_names(_lps_tree([("a", (-1, 0.05, -0.1), 20, 4.0),
                                                     ("b", (-1, -0.05, -0.1), 20, 4.0)]))
    assert {names["a"], names["b"]} == {"RML", "RLL"}
    assert confidence_level(conf["a"]) == "low" and any("not sure" in w and "RML" in w for w in warns)


def test_a_bud_on_the_right_main_bronchus_is_no_bifurcation():
    bs = _lps_tree([("basal", (-0.2, 0.3, -0.9), 30, 5.0), ("rml", (-0.4, -0.9, -0.3), 15, 3.0)])
    by = {b["key"]: b for b in bs}
    # the RMB first gives a 6 mm, 2.6 mm wide blind bud, then runs on to the RUL and BI
    by["r"]["children"] = ("bud", "r2")
    end = by["r"]["points_mm"][-1]
    bud = _branch("bud", "r", (0, 1, 0), 6, 1.3, (), 2, end)
    r2 = _branch("r2", "r", (-0.5, 0, -0.85), 10, 7, ("rul", "bi"), 2, end)
    for k in ("rul", "bi"):
        by[k]["parent"], by[k]["generation"] = "r2", 3
    for k in ("basal", "rml"):
        by[k]["generation"] = 4
    bs = bs[:2] + [bud, r2] + bs[2:]
    out, warns = absorb_buds(bs)
    assert {b["key"] for b in out} == set(by) and any("bud" in w for w in warns)
    names, _, _ = anatomical_names(out)
    assert names["rul"] == "RUL" and names["bi"] == "BI" and names["rml"] == "RML"
    assert {b["key"]: b["generation"] for b in out}["rml"] == 3


# ---- the query and the command

def test_locate_on_the_default_phantom():
    ph = load_phantom(DEFAULT_PHANTOM)
    tree = ph.tree
    rmb = tree.branch("RMB")
    mid = rmb.points_mm[len(rmb.points_mm) // 2]
    here, far = locate(ph, [mid, mid + [0, 0, 500.0]])
    assert here.branch == "RMB" and here.inside_lumen and here.distance_to_centreline_mm < 0.5
    assert not far.inside_lumen and far.distance_to_centreline_mm > 100
    # a point just inside a child, next to its junction, is the child's
    rul = tree.branch("RUL")
    near = rul.points_mm[min(3, len(rul.points_mm) - 1)]
    assert branch_at(tree, near)[0].name == "RUL"


def test_phantom_info_locate_json_takes_negative_coordinates():
    ph = load_phantom(DEFAULT_PHANTOM)
    p = ph.tree.branch("LMB").points_mm[5]
    arg = ",".join(f"{v:.3f}" for v in p)
    out = subprocess.run([sys.executable, "-m", "planner.cli", "phantom", "info", str(DEFAULT_PHANTOM), "--json",
                          f"--locate={arg}", "--locate=-1000,0,0"], capture_output=True, text=True, cwd=REPO,
                         check=True)
    info = json.loads(out.stdout)
    a, b = info["located"]
    assert a["branch"] == "LMB" and a["inside_lumen"] and a["point_mm"] == pytest.approx(list(p), abs=1e-3)
    assert set(a) >= {"point_mm", "branch", "confidence", "distance_to_centreline_mm", "inside_lumen"}
    assert b["point_mm"][0] == -1000 and not b["inside_lumen"]
    assert info["frame"]["source"] == "sidecar" and all("confidence" in x for x in info["branches"])


def test_skip_reason_names_the_variable():
    if find_real_file(_rel("patient1", "landmarks.json")) is None:
        assert "ESPIN_REAL_DATA" in skip_reason(_rel("patient1", "landmarks.json"))


def test_a_declared_frame_the_anatomy_contradicts_is_said_in_one_line():
    bs = _lps_tree([("basal", (-0.2, 0.3, -0.9), 30, 5.0), ("rml", (-0.4, -0.9, -0.3), 15, 3.0)])
    names, conf, warns = anatomical_names(bs, "RAS", "sidecar")  # an LPS tree declared RAS
    said = [w for w in warns if "patient frame is RAS (from the sidecar)" in w]
    assert len(said) == 1 and "-x" in said[0] and names["r"] == "RMB"
    assert conf["r"] <= anatomical_names(bs, "LPS", "sidecar")[1]["r"]  # the frame cue counted against
    assert not any("patient frame" in w for w in anatomical_names(bs, "LPS", "sidecar")[2])
