"""Branch names and the ground truth: every found branch takes the name of the ground-truth
centreline it runs along (the sidecar's ``ground_truth`` of a generated phantom, Hungarian
assignment), else a systematic id; without a ground truth, the anatomical names of
:mod:`planner.world.airway.lobar_names` (any tree), after the buds near the carina are folded
into the bronchus they sit on; and the score of a tree against that ground truth.

Every branch dict gets ``name_confidence`` (0..1): 1 for a name the ground truth gives, the
anatomical rules' confidence otherwise, a systematic id its parent's.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from planner.world.airway.lobar_names import anatomical_names, subtree_volumes
from planner.world.airway.tree import AirwayTree
from planner.world.geometry.polyline import path_length, polyline_distance, unit

BUD_MAX_PARENT_GENERATION = 2
"""Buds are looked for on the trachea, the main bronchi and the lobar bronchi (where a bud taken
for a bifurcation shifts every name below it)."""
BUD_RADIUS_RATIO = 0.4
"""A bud is narrower than this fraction of its sibling's mean radius ..."""
BUD_VOLUME_RATIO = 0.05
"""... holds less than this fraction of its sibling's subtree volume ..."""
BUD_MAX_LENGTH_MM = 15.0
"""... is shorter than this and has no children."""


def match_ground_truth(branches: list, ground_truth: dict) -> dict:
    """Assign found branches to ground-truth branches by the mean distance of each found core to each
    true centreline (Hungarian assignment). Returns {found key/name: (gt name, mean distance mm)}."""
    gts = ground_truth.get("branches", [])
    if not gts or not branches:
        return {}
    cost = np.zeros((len(branches), len(gts)))
    for i, b in enumerate(branches):
        core = b["points_mm"][b["core"][0]:b["core"][1]]
        for j, gt in enumerate(gts):
            cost[i, j] = polyline_distance(core, np.asarray(gt["points_mm"], float)).mean()
    rows, cols = linear_sum_assignment(cost)
    out = {}
    for i, j in zip(rows, cols):
        r = float(np.mean(gts[j]["radius_mm"]))
        if cost[i, j] <= max(2.0, 0.6 * r):
            out[branches[i]["key"]] = (gts[j]["name"], float(cost[i, j]))
    return out


def name_branches(branches: list, ground_truth: dict | None, frame: str = "LPS", frame_source: str = "default"):
    """Name the branch dicts (parents first) in place: with a ground truth, the name a branch runs
    along, else ``B1``, ``B2``, ``B1.1``, ... (siblings widest first); without one, anatomical
    names from the geometry and the patient ``frame`` ('LPS' or 'RAS', from ``frame_source``).
    Parents and children are renamed too; each gets ``name_confidence``. Without a ground truth,
    blind buds near the carina are folded into their bronchus first (:func:`absorb_buds`), so the
    list returned may be shorter. Returns (branches, warnings)."""
    if not ground_truth:
        branches, warns = absorb_buds(branches)
        key2name, conf, warns2 = anatomical_names(branches, frame, frame_source)
        for b in branches:
            b["name_confidence"] = round(float(conf[b["key"]]), 3)
        return _rename(branches, key2name), warns + warns2
    warns = []
    key2name = {}
    matched = match_ground_truth(branches, ground_truth)
    used = set()
    for b in branches:  # parent-first
        if b["key"] in matched and matched[b["key"]][0] not in used:
            name = matched[b["key"]][0]
        elif b["parent"] is None:
            name = "Trachea"
        else:
            pname = key2name[b["parent"]]
            base = "B" if pname == "Trachea" else pname + "."
            sibs = sorted((x for x in branches if x["parent"] == b["parent"]),
                          key=lambda x: (-round(x["mean_radius_mm"], 1), tuple(np.round(x["direction"], 3))))
            idx = [x["key"] for x in sibs].index(b["key"]) + 1
            name = f"{base}{idx}"
            while name in used:
                name += "'"
            warns.append(f"branch {name} has no counterpart in the sidecar ground truth")
        key2name[b["key"]] = name
        used.add(name)
        b["name_confidence"] = 1.0 if b["key"] in matched or b["parent"] is None else 0.5
    return _rename(branches, key2name), warns


def absorb_buds(branches: list[dict]) -> tuple[list[dict], list[str]]:
    """Fold blind buds into the bronchus they sit on: where a branch of generation <= 2 has two
    children and one of them is a short childless stub, much narrower and far smaller than the
    other (:data:`BUD_RADIUS_RATIO`, :data:`BUD_VOLUME_RATIO`, :data:`BUD_MAX_LENGTH_MM`), the bud
    is dropped and the other child joins its parent as one branch (a bud on the right main
    bronchus is not its first bifurcation). Returns (branches parents first, one warning per bud)."""
    warns = []
    changed = True
    while changed:
        changed = False
        by = {b["key"]: b for b in branches}
        vol = subtree_volumes(branches)
        for p in branches:
            kids = [by[k] for k in p["children"] if k in by]
            if p["generation"] > BUD_MAX_PARENT_GENERATION or len(kids) != 2:
                continue
            bud, cont = sorted(kids, key=lambda k: vol[k["key"]])
            if (bud["children"] or bud["length_mm"] >= BUD_MAX_LENGTH_MM
                    or bud["mean_radius_mm"] >= BUD_RADIUS_RATIO * cont["mean_radius_mm"]
                    or vol[bud["key"]] >= BUD_VOLUME_RATIO * vol[cont["key"]]):
                continue
            at = np.round(bud["points_mm"][0], 1).tolist()
            warns.append(f"a blind bud {bud['length_mm']:.0f} mm long, {2 * bud['mean_radius_mm']:.1f} mm across, at "
                         f"{at} mm is left out of the tree (a side pocket of its bronchus, not a bifurcation)")
            branches = _join(branches, p, cont, bud)
            changed = True
            break
    return branches, warns


def _join(branches: list[dict], p: dict, cont: dict, bud: dict) -> list[dict]:
    """``branches`` without ``bud`` and ``cont``, ``p`` running on along ``cont`` (in place)."""
    n0 = len(p["points_mm"]) - 1  # cont's first point is p's last
    pts = np.vstack([p["points_mm"], cont["points_mm"][1:]])
    rad = np.concatenate([p["radius_mm"], cont["radius_mm"][1:]])
    i0, i1 = p["core"][0], n0 + cont["core"][1]
    core_pts = pts[i0:i1]
    _, _, vt = np.linalg.svd(core_pts - core_pts.mean(0))
    d = unit(vt[0] if vt[0] @ (pts[-1] - pts[0]) >= 0 else -vt[0])
    p.update(points_mm=pts, radius_mm=rad, length_mm=path_length(pts), min_radius_mm=float(rad[i0:i1].min()),
             mean_radius_mm=float(rad[i0:i1].mean()), direction=d, children=tuple(cont["children"]), core=(i0, i1),
             axis_core=(p.get("axis_core", (i0, i1))[0], n0 + cont.get("axis_core", cont["core"])[1]))
    by = {b["key"]: b for b in branches}
    for k in cont["children"]:
        c = by[k]
        c["parent"] = p["key"]
        c["branching_angle_rad"] = float(np.arccos(np.clip(unit(c["direction"]) @ d, -1, 1)))
    below = list(cont["children"])
    while below:  # one generation up for everything below cont
        c = by[below.pop()]
        c["generation"] -= 1
        below.extend(c["children"])
    gone = {cont["key"], bud["key"]}
    return [b for b in branches if b["key"] not in gone]


def _rename(branches: list, key2name: dict) -> list:
    """Set ``name``, ``parent`` and ``children`` of the branch dicts from {key: name}."""
    for b in branches:
        b["name"] = key2name[b["key"]]
        b["parent"] = None if b["parent"] is None else key2name[b["parent"]]
        b["children"] = tuple(key2name[c] for c in b["children"])
    return branches


def compare_with_ground_truth(tree: AirwayTree, ground_truth: dict, max_generation: int = 3) -> dict:
    """Score a tree against a generator's ground truth (the sidecar's ``ground_truth``).

    For every true branch of generation <= ``max_generation``: is there a found branch of that name;
    the distance of each of its found centreline points to the true centreline tree (the union of
    all true branch centrelines), leaving out the bifurcation zones (within the parent's mean radius
    of a true junction, where no centreline is unique and the found junction may sit a few mm
    from the true one); the
    relative error of the mean radius (found core vs true). Returns {'missing': [names],
    'centreline_rms_mm', 'centreline_max_mm', 'radius_rel_err': {name: e}, 'max_radius_rel_err',
    'per_branch': {name: {'rms_mm', 'radius_rel_err'}}}.
    """
    gts = {b["name"]: b for b in ground_truth.get("branches", [])}
    found = {b.name: b for b in tree.branches}
    junctions = []  # (point, radius) of every true junction
    for g in gts.values():
        if g.get("children"):
            junctions.append((np.asarray(g["points_mm"][-1], float), float(np.mean(g["radius_mm"]))))
    all_gt = [np.asarray(g["points_mm"], float) for g in gts.values()]
    missing, per, all_d = [], {}, []
    for name, g in gts.items():
        if g["generation"] > max_generation:
            continue
        if name not in found:
            missing.append(name)
            continue
        b = found[name]
        pts = b.points_mm
        keep = np.ones(len(pts), bool)
        for jp, jr in junctions:
            keep &= np.linalg.norm(pts - jp, axis=1) > jr
        d = (np.min([polyline_distance(pts[keep], poly) for poly in all_gt], axis=0) if keep.any()
             else np.zeros(0))
        all_d.append(d)
        r_true = float(np.mean(g["radius_mm"]))
        e = b.mean_radius_mm / r_true - 1.0
        per[name] = {"rms_mm": float(np.sqrt(np.mean(d ** 2))) if len(d) else None, "radius_rel_err": float(e),
                     "points": int(len(d))}
    d = np.concatenate(all_d) if all_d else np.zeros(0)
    errs = {k: v["radius_rel_err"] for k, v in per.items()}
    return {
        "missing": missing,
        "centreline_rms_mm": float(np.sqrt(np.mean(d ** 2))) if len(d) else None,
        "centreline_max_mm": float(d.max()) if len(d) else None,
        "radius_rel_err": errs,
        "max_radius_rel_err": max((abs(e) for e in errs.values()), default=None),
        "per_branch": per,
    }
