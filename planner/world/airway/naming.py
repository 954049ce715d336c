"""Branch names and the ground truth: every found branch takes the name of the ground-truth
centreline it runs along (the sidecar's ``ground_truth`` of a generated phantom, Hungarian
assignment), else a systematic id; without a ground truth, the anatomical names of
:mod:`planner.world.airway.lobar_names` (any tree); and the score of a tree against that ground truth.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

from planner.world.airway.lobar_names import anatomical_names
from planner.world.airway.tree import AirwayTree
from planner.world.geometry.polyline import polyline_distance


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
    Parents and children are renamed too. Returns (branches, warnings)."""
    if not ground_truth:
        key2name, warns = anatomical_names(branches, frame, frame_source)
        return _rename(branches, key2name), warns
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
    return _rename(branches, key2name), warns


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
