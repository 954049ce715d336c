"""The tree rooted at the trachea that reaches the entry, the plausibility gate, no bronchus
"reached" with the tube outside the entry, and the margin asked apart from the raised one.

Trees with the defects of real segmentations near the cut (a blob, a larynx, an island) are drawn
by the phantom generator (tests/airway_variants.py); the cut trachea is a real tree's (LIDC-IDRI
0066, bundled). Each mesh is loaded once per module.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import airway_variants as av
import numpy as np
import pytest
from realdata import LIDC_LABEL, decimate, lidc_mesh, real_file

from planner.batch.jobs import BatchSettings, PhantomJob
from planner.batch.worker import plan_phantom
from planner.cli import main
from planner.core.errors import InfeasibleError
from planner.planning.insertion import raised_margin_refusal
from planner.planning.pipeline import refuse_tube_outside_entry
from planner.world.airway.plausibility import (
    GateSettings,
    ImplausibleTreeError,
    assess,
    check_target,
    confidence_of,
)
from planner.world.airway.tree import AirwayTree, Branch
from planner.world.geometry.caps import flat_caps
from planner.world.mesh.ends import airway_ends
from planner.world.phantom import PHANTOM_DIR, load_phantom

# ---- the gate on trees made by hand (closed form)

def _branch(name, parent, start, end, radius=6.0, children=(), **extra):
    p = np.linspace(start, end, 20)
    d = (np.asarray(end, float) - start) / np.linalg.norm(np.asarray(end, float) - start)
    b = Branch(name=name, parent=parent, generation=0 if parent is None else 1, points_mm=p,
               radius_mm=np.full(20, radius), length_mm=float(np.linalg.norm(np.asarray(end, float) - start)),
               min_radius_mm=radius, mean_radius_mm=radius, direction=d, branching_angle_rad=None,
               children=tuple(children))
    return SimpleNamespace(**{**b.__dict__, **extra}) if extra else b


def _tree(trachea_mm=110.0, rmb_dir=(-0.6, 0.0, -0.8), lmb_dir=(0.6, 0.0, -0.8), **rmb_extra):
    top, carina = np.zeros(3), np.array([0.0, 0.0, -trachea_mm])
    t = _branch("Trachea", None, top, carina, 8.0, ("RMB", "LMB"))
    r = _branch("RMB", "Trachea", carina, carina + 25 * np.asarray(rmb_dir), 6.5, **rmb_extra)
    lm = _branch("LMB", "Trachea", carina, carina + 45 * np.asarray(lmb_dir), 5.5)
    return AirwayTree(branches=[t, r, lm], entry_origin_mm=top)


def test_an_anatomical_tree_passes_the_gate():
    v = assess(_tree())
    assert v.ok and not v.reasons and not v.unsure_names
    assert v.line().startswith("plausible")


def test_a_short_trachea_is_refused_with_its_length():
    v = assess(_tree(trachea_mm=12.0))
    assert not v.ok and v.codes == ("short_trachea",)
    assert "12.0 mm" in v.line() and "40 mm" in v.line()
    assert assess(_tree(trachea_mm=12.0), GateSettings(min_trachea_mm=10.0)).ok


def test_main_bronchi_to_one_side_are_refused():
    # the patient-5 failure: the branch called RMB points to the same side as the LMB
    v = assess(_tree(rmb_dir=(0.94, 0.3, -0.14)))
    assert not v.ok and v.codes == ("main_bronchi_one_side",)
    assert "both sides" in v.line()


def test_an_unbranched_lumen_claims_no_anatomy():
    t = _branch("Trachea", None, np.zeros(3), np.array([0.0, 0.0, -30.0]))
    assert assess(AirwayTree(branches=[t], entry_origin_mm=np.zeros(3))).ok


@pytest.mark.parametrize("given, number", [(0.2, 0.2), ("low", 0.3), ("high", 1.0), (None, None)])
def test_confidence_is_read_as_a_number_or_a_word(given, number):
    assert confidence_of(SimpleNamespace(confidence=given)) == number
    assert confidence_of(SimpleNamespace()) is None  # a tree named before confidences existed


def test_a_target_under_an_unsure_name_is_refused_but_a_point_is_not():
    tree = _tree(confidence=0.2)
    v = assess(tree)
    assert v.ok and v.unsure_names == {"RMB": 0.2}
    with pytest.raises(ImplausibleTreeError, match="RMB is not sure"):
        check_target(tree, v, "RMB", "RMB", tree.branch("RMB").points_mm[10])
    check_target(tree, v, "RMB", "-6,0,-120", tree.branch("RMB").points_mm[10])  # X,Y,Z: the user's own point
    check_target(tree, v, "LMB", "LMB", tree.branch("LMB").points_mm[10])


def test_a_trachea_point_is_never_a_bronchus_target():
    tree = _tree()
    with pytest.raises(ImplausibleTreeError, match="lies in the trachea"):
        check_target(tree, assess(tree), "RMB", "RMB", np.array([0.0, 0.0, -50.0]))


# ---- rooting on trees with a blob, a larynx, an island near the cut

def _load(tmp_path_factory, name, branches):
    path = tmp_path_factory.mktemp(name) / f"{name}.stl"
    av.mesh_of(branches).export(path)
    return load_phantom(path)


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """The drawn tree with an island beside its trachea: the loader drops the island, and what
    is left is the clean tree (the reference of the other variants; one load fewer)."""
    return _load(tmp_path_factory, "island", av.with_island(av.clean_branches()))


def _carina(phantom):
    return phantom.tree.branches[0].points_mm[-1]


def _main_bronchi(phantom):
    tree = phantom.tree
    return {n: tree.branch(n).points_mm[-1] for n in tree.branches[0].children}


def _same_main_bronchi(a, b, tol_mm=3.0):
    ma, mb = _main_bronchi(a), _main_bronchi(b)
    assert set(ma) == set(mb) == {"RMB", "LMB"}
    for n in ma:
        assert np.linalg.norm(ma[n] - mb[n]) < tol_mm, n


def test_a_blob_near_the_cut_is_not_the_root(tmp_path_factory, clean):
    # a blob 12 mm below the cut was taken for the trachea's end: the trachea was 16 mm long and
    # the real one was named LMB
    blob = _load(tmp_path_factory, "blob", av.with_blob(av.clean_branches()))
    assert np.linalg.norm(blob.entry.origin_mm - clean.entry.origin_mm) < 2.0
    assert blob.tree.branches[0].length_mm == pytest.approx(clean.tree.branches[0].length_mm, abs=3.0)
    assert np.linalg.norm(_carina(blob) - _carina(clean)) < 3.0
    _same_main_bronchi(blob, clean)
    assert any("not branches" in w for w in blob.tree.warnings)
    assert assess(blob.tree).ok


def test_the_trachea_runs_down_through_a_larynx_to_the_carina(tmp_path_factory, clean):
    larynx = _load(tmp_path_factory, "larynx", av.with_larynx(av.clean_branches(), chamber_mm=28.0, glottis_mm=12.0))
    trachea = larynx.tree.branches[0]
    assert larynx.entry.origin_mm[2] > clean.entry.origin_mm[2] + 30.0  # the cut is through the larynx
    assert np.linalg.norm(_carina(larynx) - _carina(clean)) < 3.0
    # entry to carina: the clean trachea plus the 40 mm of larynx above it
    assert trachea.length_mm == pytest.approx(clean.tree.branches[0].length_mm + 40.0, abs=10.0)
    _same_main_bronchi(larynx, clean)
    assert assess(larynx.tree).ok


def test_an_island_beside_the_trachea_is_dropped_and_the_root_kept(clean):
    drawn = av.mesh_of(av.clean_branches())
    assert any("separate components" in w for w in clean.warnings)
    assert any(f"kept the airway ({len(drawn.faces)} faces)" in w for w in clean.warnings)  # the tree is whole
    assert np.linalg.norm(clean.entry.origin_mm - av.clean_branches()[0].points_mm[0]) < 1.0  # the drawn cut
    assert 100.0 < clean.tree.branches[0].length_mm < 125.0  # the drawn trachea, 108 mm to the drawn carina
    assert set(clean.tree.branches[0].children) == {"RMB", "LMB"} and assess(clean.tree).ok


# ---- espin plan and batch on a real tree whose trachea was cut 10 mm above the carina

@pytest.fixture(scope="module")
def cut_lidc(tmp_path_factory):
    """The LIDC-IDRI 0066 tree (decimated as the other real-data tests do) cut 10 mm above its
    carina, keeping the part below, as an STL without a sidecar."""
    real_file(LIDC_LABEL)
    mesh = decimate(lidc_mesh(), 20_000)
    trachea = airway_ends(mesh, flat_caps(mesh))[0]
    carina, down = trachea.points_mm[-1], trachea.inward
    path = tmp_path_factory.mktemp("cut") / "lidc_cut.stl"
    av.cut_above(mesh, carina - 10.0 * down, -down).export(path)
    return path


def test_plan_refuses_a_trachea_cut_above_the_carina(cut_lidc, tmp_path, capsys):
    rc = main(["plan", "--phantom", str(cut_lidc), "--target", "RMB", "--no-figures", "--no-sweep",
               "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 3
    assert "the trachea is" in err and "mm long" in err and "--entry=X,Y,Z" in err
    assert not (tmp_path / "out" / "plan.json").exists()


def test_plan_json_says_why_the_tree_is_refused(cut_lidc, tmp_path, capsys):
    rc = main(["plan", "--phantom", str(cut_lidc), "--no-figures", "--no-sweep", "--json", "--out", str(tmp_path)])
    error = json.loads(capsys.readouterr().out)["error"]
    assert rc == 3 and error["reason"] == "implausible_tree"
    assert error["tree"]["codes"] == ["short_trachea"] and error["tree"]["trachea_length_mm"] < 40.0


def test_phantom_info_shows_the_verdict_in_one_line(cut_lidc, capsys):
    assert main(["phantom", "info", str(cut_lidc)]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.strip().startswith("tree:")]
    assert len(lines) == 1 and "not anatomical: the trachea is" in lines[0]


def test_batch_gives_the_cut_tree_rows_with_reason_implausible_tree(cut_lidc):
    job = PhantomJob(str(cut_lidc), cut_lidc.name, "k", None, BatchSettings(max_generation=1))
    out = plan_phantom(job)
    assert out["rows"] and {r["reason"] for r in out["rows"]} == {"implausible_tree"}
    assert not any(r["reachable"] for r in out["rows"])
    assert "sidecar" in out["rows"][0]["message"]  # a batch is given the entry in the mesh's sidecar


# ---- never "reached" with the tube outside the entry

@pytest.fixture(scope="module")
def cut_drawn(tmp_path_factory):
    """The drawn tree cut 10 mm above its carina (an STL without a sidecar) and the cut's centre."""
    b = av.clean_branches()
    t = b[0].points_mm
    down = (t[-1] - t[-2]) / np.linalg.norm(t[-1] - t[-2])
    at = t[-1] - 10.0 * down
    path = tmp_path_factory.mktemp("drawn_cut") / "drawn_cut.stl"
    av.cut_above(av.mesh_of(b), at, -down).export(path)
    return path, at


def test_a_bronchus_reached_with_the_tube_outside_the_entry_is_refused(cut_drawn, tmp_path, capsys):
    # With the entry given, the gate lets the short trachea through (a note), and the RMB, 10 mm
    # past the entry, is reached by the bending sections with the tube's end outside: no plan.
    path, at = cut_drawn
    rc = main(["plan", "--phantom", str(path), f"--entry={at[0]:.3f},{at[1]:.3f},{at[2]:.3f}", "--target", "RMB",
               "--no-figures", "--no-sweep", "--json", "--out", str(tmp_path)])
    cap = capsys.readouterr()
    error = json.loads(cap.out)["error"]
    assert rc == 5 and error["reason"] == "tube_outside_entry", error
    assert error["depth_mm"] < 0.0 and "outside the entry" in error["message"]
    assert not (tmp_path / "plan.json").exists()


def _tree_with_trachea(length_mm: float):
    """A trachea of ``length_mm`` and its two main bronchi, as the refusal reads a tree."""
    trachea = SimpleNamespace(name="Trachea", parent=None, length_mm=length_mm)
    rmb = SimpleNamespace(name="RMB", parent="Trachea", length_mm=25.0)
    by = {"Trachea": trachea, "RMB": rmb}
    return SimpleNamespace(branches=[trachea, rmb], names=lambda: list(by), branch=by.__getitem__)


@pytest.mark.parametrize("trachea_mm, refused", [(20.0, True), (39.9, True), (40.0, False), (72.0, False)])
def test_the_tube_outside_the_entry_is_refused_only_beyond_an_implausible_trachea(trachea_mm, refused):
    """A robot longer than a short real trachea (two 35 mm sections: 100 mm) reaches a main bronchus
    with the tube's end 14 mm outside the entry: a plan. Beyond a trachea shorter than the gate's
    40 mm the same insertion is the sign of a tree rooted wrong."""
    phantom = SimpleNamespace(tree=_tree_with_trachea(trachea_mm))
    result = SimpleNamespace(metrics={"depth_mm": -14.0})
    target = SimpleNamespace(name="RMB", branch="RMB")
    if refused:
        with pytest.raises(InfeasibleError) as e:
            refuse_tube_outside_entry(phantom, target, result)
        assert e.value.reason == "tube_outside_entry" and e.value.details["depth_mm"] == -14.0
    else:
        refuse_tube_outside_entry(phantom, target, result)
    refuse_tube_outside_entry(phantom, target, SimpleNamespace(metrics={"depth_mm": 0.0}))  # the tube entered


# ---- the margin asked and the margin raised for the exact check

def test_the_raised_margin_is_said_apart_from_the_asked_one():
    e = InfeasibleError("target RLL: every final pose that reaches it comes closer than 0.47 mm to the wall",
                        "no_clear_pose", turn_deg=32.6)
    out = raised_margin_refusal(e, 0.30, 0.466, [{"margin_mm": 0.3, "min_clearance_mm": 0.23, "ok": False}])
    assert out.reason == "no_clear_pose" and out.details["turn_deg"] == 32.6
    assert out.details["margin_mm"] == 0.30 and out.details["raised_margin_mm"] == pytest.approx(0.466)
    assert "0.47 mm (the margin raised for the exact check" in str(out) and "0.30 mm asked" in str(out)


def test_a_refusal_after_a_raised_margin_quotes_both(tmp_path, capsys):
    # The shipped default phantom's RLL for a robot with 28 mm sections: the first solve's plan
    # comes 0.23 mm from the wall (0.30 mm asked), the margin is raised and no pose clears that.
    toml = (real := (PHANTOM_DIR.parent / "planner" / "data" / "robot.toml")).read_text()
    toml = toml.replace("segments = 13 ", "segments = 17 ").replace("joints = 6 ", "joints = 8 ")
    assert toml != real.read_text()
    robot = tmp_path / "robot.toml"
    robot.write_text(toml)
    rc = main(["plan", "--phantom", str(PHANTOM_DIR / "default.stl"), "--target", "RLL", "--robot", str(robot),
               "--no-figures", "--no-sweep", "--json", "--out", str(tmp_path / "out")])
    error = json.loads(capsys.readouterr().out)["error"]
    if rc == 0 or "raised_margin_mm" not in error:
        pytest.skip("this target no longer needs a raised margin (the planner changed): choose another")
    assert error["margin_mm"] == pytest.approx(0.30)
    assert error["raised_margin_mm"] > error["margin_mm"]
    assert f"{error['raised_margin_mm']:.2f} mm (the margin raised for the exact check" in error["message"]
    assert "0.30 mm asked" in error["message"]
