"""Anatomical names on any airway tree, from its geometry, each with a confidence, and the
plausibility of its trachea.

Several cues decide each name together, never one alone: the subtree's volume (the sum of
pi r^2 L over a branch and its descendants), the branch's direction in the patient frame and the
order of the branches. The patient frame comes from the anatomy: superior is up the trachea
(against its direction), the patient's right is the side of the right main bronchus, and anterior
is superior x right (a right-handed patient frame, LPS or RAS).

- Trachea: the root. Of its children the two with the largest subtrees are the main bronchi; the
  right one is the shorter, the wider and the steeper (the smaller angle to the trachea's axis;
  Tu, Inthavong & Ahmadi, Table 3.3 and the carinal-angle studies: right 20-30 deg, left 40-50
  deg); a declared frame (image header, sidecar) is a fourth cue. Any other child (a tracheal
  bronchus) keeps a systematic id.
- Each lobar bifurcation has a continuation (the larger subtree, pointing inferiorly) and a side
  branch chosen by its direction among the rest: RMB -> RUL (superior, lateral) and BI; BI ->
  RML (anterior) and RLL (the continuation, with B6 leaving it posteriorly; in a trifurcation of
  the BI, B6 is the posterior one left, never the RML); LMB -> LUL (superior, anterior) and LLL;
  LLL -> LLL_superior (B6, posterior) and LLL_basal. LUL -> LUL_upper (the most superior) and
  Lingula (the most inferior, anterior).
- Segment names of the RUL (``RUL_apical``, ``RUL_anterior``, ``RUL_posterior``) are given only to
  a child pointing that way; the others, any third child and all deeper branches keep systematic
  ids under their named parent: ``RLL.1``, ``RLL.2`` (more superior first).

The confidence of a name (0..1) is how clearly its cues agree: each cue's margin between the
candidates, squashed to -1..1 by ``tanh(margin / scale)``, averaged by weight, 0.6 and above
counting as certain; a name is never surer than its parent's. :func:`confidence_level` turns it
into high / medium / low.

Branches are the dicts of :mod:`planner.world.airway.branches` (``key``, ``parent``, ``children``,
``points_mm``, ``direction``, ``mean_radius_mm``, ``length_mm``, ``core``); mm, phantom frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.world.airway.name_tables import CHILD_NAMES
from planner.world.geometry.polyline import unit

TRACHEA_DIAMETER_MM = (13.0, 25.0)
"""Adult tracheal lumen on radiographs, men (Breatnach et al., AJR 1984); women 10-21 mm."""
TRACHEA_LENGTH_MM = (90.0, 150.0)
"""Adult trachea, larynx to carina: 10-13 cm, with room for a cut a little below the larynx."""
TRACHEA_MIN_PLAUSIBLE_MM = 40.0
"""A trachea shorter than this (as found from the entry to the carina) is no trachea to name from."""
ENTRY_HINT = "give the entry with --entry X,Y,Z[:AX,AY,AZ] (mm) or \"entry\" in a sidecar NAME.json"
CERTAIN_MARGIN = 0.6
"""A weighted cue margin at or above this is confidence 1."""
LEVELS = ((0.67, "high"), (0.34, "medium"), (0.0, "low"))
"""(lowest confidence, level), highest first."""
LOBAR_NAMES = ("RMB", "LMB", "RUL", "BI", "RML", "RLL", "LUL", "LLL", "Lingula")
"""The names a low confidence is warned about (the lobar level a person decides experiments on)."""


def confidence_level(confidence: float) -> str:
    """'high', 'medium' or 'low' for a name confidence in 0..1."""
    return next(level for lo, level in LEVELS if confidence >= lo)


@dataclass(frozen=True)
class Axes:
    """The patient directions of a tree by its anatomy, unit (3,) in the mesh's frame."""

    superior: np.ndarray
    """Up the trachea."""
    right: np.ndarray
    """Towards the patient's right (the right main bronchus' side), across ``superior``."""
    anterior: np.ndarray
    """``superior x right``."""


def anatomical_names(branches: list[dict], frame: str = "LPS", frame_source: str = "default"):
    """({branch key: name}, {branch key: confidence 0..1}, warnings) for every branch (parents
    first in ``branches``). ``frame`` ('LPS' | 'RAS') counts as a cue, and is checked, only when
    ``frame_source`` says it was declared ('header', 'sidecar')."""
    by = {b["key"]: b for b in branches}
    vol = subtree_volumes(branches)
    root = next(b for b in branches if b["parent"] is None)
    names, conf = {root["key"]: "Trachea"}, {root["key"]: trachea_confidence(root)}
    warns: list[str] = []
    superior = -unit(root["direction"])
    up = superior_axis(superior)
    if up != "+z":
        warns.append(f"the trachea runs along {up} (up to the larynx), not +z: this mesh is not in a patient frame with "
                     "z superior (glTF and CCF organ models are y-up); names follow the anatomy, figures are drawn "
                     "up the trachea")
    kids = sorted((by[k] for k in root["children"] if k in by), key=lambda b: -vol[b["key"]])
    axes = None
    if len(kids) >= 2:
        right, left, c, note = _right_and_left(kids[:2], root, superior, frame, frame_source)
        warns += [note] if note else []
        names[right["key"]], names[left["key"]] = "RMB", "LMB"
        conf[right["key"]] = conf[left["key"]] = min(c, conf[root["key"]])
        _number(kids[2:], "Trachea", superior, names, conf, 3, conf[root["key"]])
        axes = _axes(superior, _end(right) - _end(left))
    elif kids:
        names[kids[0]["key"]], conf[kids[0]["key"]] = "Trachea.1", conf[root["key"]]
    for b in branches:  # parents first: each names its children
        if b["key"] in names and b["key"] != root["key"]:
            _name_children(b, [by[k] for k in b["children"] if k in by], names, conf, vol, axes or _axes(superior, None))
    return names, conf, warns + low_confidence_warnings(names, conf)


def subtree_volumes(branches: list[dict]) -> dict:
    """{key: pi r^2 L summed over the branch and its descendants}, mm^3 (children after parents)."""
    vol = {b["key"]: math.pi * float(b["mean_radius_mm"]) ** 2 * float(b["length_mm"]) for b in branches}
    for b in reversed(branches):
        if b["parent"] is not None and b["parent"] in vol:
            vol[b["parent"]] += vol[b["key"]]
    return vol


def trachea_confidence(trachea: dict) -> float:
    """1 for a trachea of an adult's width and at least 40 mm long, else 0.3: every name below
    is only as sure as the root is the trachea."""
    d, length = 2.0 * float(trachea["mean_radius_mm"]), float(trachea["length_mm"])
    ok = TRACHEA_DIAMETER_MM[0] <= d <= TRACHEA_DIAMETER_MM[1] and length >= TRACHEA_MIN_PLAUSIBLE_MM
    return 1.0 if ok else 0.3


def superior_axis(superior: np.ndarray) -> str:
    """The mesh axis nearest the (3,) unit ``superior`` (up the trachea), signed: '+z' in a
    patient frame (LPS, RAS); '+y' for a y-up model."""
    k = int(np.argmax(np.abs(superior)))
    return ("+" if superior[k] > 0 else "-") + "xyz"[k]


def margin(cues) -> float:
    """The weighted mean of ``tanh(raw / scale)`` over ``cues`` [(weight, raw, scale)], raw > 0
    favouring the decision taken: -1..1."""
    w = sum(c[0] for c in cues)
    return sum(wt * math.tanh(raw / sc) for wt, raw, sc in cues) / w if w > 0 else 0.0


def to_confidence(m: float) -> float:
    """A cue margin (-1..1) as a confidence 0..1."""
    return float(np.clip(m / CERTAIN_MARGIN, 0.0, 1.0))


def _axes(superior: np.ndarray, right_raw) -> Axes:
    """The anatomical axes from ``superior`` and the raw right-pointing vector (None: unknown,
    an arbitrary lateral direction is used)."""
    r = np.cross(superior, [1.0, 0, 0] if abs(superior[0]) < 0.9 else [0, 1.0, 0]) if right_raw is None else right_raw
    r = unit(np.asarray(r, float) - (np.asarray(r, float) @ superior) * superior)
    return Axes(superior=superior, right=r, anterior=unit(np.cross(superior, r)))


def _steepness(x: dict, t_dir: np.ndarray) -> float:
    """Angle of a branch (junction -> end of its core) to the trachea's axis, rad."""
    p = x["points_mm"]
    d = unit(p[max(x["core"][1] - 1, 1)] - p[0])
    return float(np.arccos(np.clip(d @ t_dir, -1, 1)))


def _right_and_left(main: list[dict], trachea: dict, superior: np.ndarray, frame: str, frame_source: str):
    """(right, left, confidence, warning or '') of the two main bronchi by anatomy, with the
    declared frame as one more cue, and a warning when the anatomy disagrees with it."""
    a, b = main
    t_dir = unit(trachea["direction"])
    cues = [(1.0, math.log(b["length_mm"] / max(a["length_mm"], 1e-6)), math.log(1.5)),
            (1.0, math.log(a["mean_radius_mm"] / max(b["mean_radius_mm"], 1e-6)), math.log(1.2)),
            (1.0, _steepness(b, t_dir) - _steepness(a, t_dir), 0.25)]
    declared = frame_source in ("header", "sidecar") and frame.upper() in ("LPS", "RAS")
    right_x = -1.0 if frame.upper() == "LPS" else 1.0  # where the frame puts the patient's right
    lateral_ab = _end(a) - _end(b)
    lateral_ab -= (lateral_ab @ superior) * superior
    if declared:
        cues.append((1.0, right_x * lateral_ab[0] / max(np.linalg.norm(lateral_ab), 1e-9), 0.5))
    m = margin(cues)
    right, left = (a, b) if m >= 0 else (b, a)
    conf = to_confidence(abs(m))
    lateral = _end(right) - _end(left)
    if not declared or lateral[0] * right_x > 0:
        return right, left, conf, ""
    side = "+x" if lateral[0] > 0 else "-x"
    other = "RAS" if frame.upper() == "LPS" else "LPS"
    src = {"sidecar": "from the sidecar", "header": "from the image header"}[frame_source]
    return right, left, conf, (
        f"the patient frame is {frame.upper()} ({src}), but the right main bronchus by anatomy (shorter, wider, "
        f"steeper: {right['length_mm']:.0f} vs {left['length_mm']:.0f} mm long, {2 * right['mean_radius_mm']:.1f} vs "
        f"{2 * left['mean_radius_mm']:.1f} mm across) lies towards {side}: names follow the anatomy; if the mesh is "
        f"{other}, say \"frame\": \"{other}\" in a sidecar NAME.json")


def _end(b: dict) -> np.ndarray:
    """(3,) the end of a branch's core (where it is still a tube), mm."""
    return b["points_mm"][max(b["core"][1] - 1, 0)]


def _by_superior(kids: list[dict], superior: np.ndarray) -> list[dict]:
    """Children ordered by how superiorly they point (the most superior first)."""
    return sorted(kids, key=lambda k: -float(unit(k["direction"]) @ superior))


# Lobar bifurcations: parent -> (side branch, continuation, the side branch's direction score),
# the names from the generator's table (its first child is the side branch). The continuation is
# the largest subtree pointing inferiorly; the side branch the best scored of the rest.
_LOBAR = {
    "RMB": (*CHILD_NAMES["RMB"], lambda u, ax: u @ ax.superior + 0.5 * (u @ ax.right)),
    "BI": (*CHILD_NAMES["BI"], lambda u, ax: u @ ax.anterior),
    "LMB": (*CHILD_NAMES["LMB"], lambda u, ax: u @ ax.superior + u @ ax.anterior),
    "LLL": (*CHILD_NAMES["LLL"], lambda u, ax: -(u @ ax.anterior) + 0.5 * (u @ ax.superior)),
}
LUL_NAMES = CHILD_NAMES["LUL"]
"""(upper division, lingula)."""
_RUL_SEGMENTS = ((CHILD_NAMES["RUL"][0], lambda u, ax: u @ ax.superior),
                 (CHILD_NAMES["RUL"][1], lambda u, ax: u @ ax.anterior),
                 ("RUL_posterior", lambda u, ax: -(u @ ax.anterior)))
"""RUL segment names and the direction each must point (score >= SEGMENT_MIN_SCORE)."""
SEGMENT_MIN_SCORE = 0.45
"""A segment name goes only to a child pointing at least this much (cosine) its name's way."""


def _name_children(b: dict, kids: list[dict], names: dict, conf: dict, vol: dict, ax: Axes) -> None:
    """Name the children of the named branch ``b``, with their confidences."""
    if not kids:
        return
    pname = names[b["key"]]
    parent_conf = conf[b["key"]]
    if pname in _LOBAR and len(kids) >= 2:
        named = _lobar_pair(kids, _LOBAR[pname], names, conf, vol, ax)
    elif pname == "LUL" and len(kids) >= 2:
        named = _lul_pair(kids, names, conf, ax)
    elif pname == "RUL":
        named = _rul_segments(kids, names, conf, ax)
    else:
        named = []
    for k in named:
        conf[k["key"]] = min(conf[k["key"]], parent_conf)
    rest = [k for k in kids if all(k is not n for n in named)]
    _number(rest, pname, ax.superior, names, conf, len(named) + 1 if pname != "RUL" else 1, parent_conf,
            taken=set(names.values()))


def _lobar_pair(kids: list[dict], rule, names: dict, conf: dict, vol: dict, ax: Axes) -> list[dict]:
    """Name the side branch and the continuation of a lobar bifurcation; returns them."""
    side_name, cont_name, score = rule
    u = {k["key"]: unit(k["direction"]) for k in kids}
    total = sum(vol[k["key"]] for k in kids)
    # the continuation: the largest subtree (by its share) pointing inferiorly
    cont = max(kids, key=lambda k: vol[k["key"]] / total - 0.25 * float(u[k["key"]] @ ax.superior))
    rest = [k for k in kids if k is not cont]
    ranked = sorted(rest, key=lambda k: -score(u[k["key"]], ax))
    side = ranked[0]
    cues = [(1.0, math.log(vol[cont["key"]] / max(vol[side["key"]], 1e-9)), math.log(2.0)),
            (1.0, score(u[side["key"]], ax) - score(u[cont["key"]], ax), 0.5)]
    c = to_confidence(margin(cues))
    if len(ranked) > 1:  # a trifurcation: the side branch must also beat the other side branch
        c = min(c, to_confidence(math.tanh((score(u[side["key"]], ax) - score(u[ranked[1]["key"]], ax)) / 0.3)))
    names[side["key"]], names[cont["key"]] = side_name, cont_name
    conf[side["key"]] = conf[cont["key"]] = c
    return [side, cont]


def _lul_pair(kids: list[dict], names: dict, conf: dict, ax: Axes) -> list[dict]:
    """The upper division (most superior) and the lingula (most inferior, anterior) of the LUL."""
    u = {k["key"]: unit(k["direction"]) for k in kids}

    def ling(k):
        return -float(u[k["key"]] @ ax.superior) + 0.5 * float(u[k["key"]] @ ax.anterior)

    ranked = sorted(kids, key=lambda k: -ling(k))
    lingula = ranked[0]
    upper = max(ranked[1:], key=lambda k: float(u[k["key"]] @ ax.superior))
    c = to_confidence(margin([(1.0, float((u[upper["key"]] - u[lingula["key"]]) @ ax.superior), 0.5),
                              (0.5, float(u[lingula["key"]] @ ax.anterior), 0.5)]))
    if len(ranked) > 2:
        c = min(c, to_confidence(math.tanh((ling(lingula) - ling(ranked[1])) / 0.3)))
    names[upper["key"]], names[lingula["key"]] = LUL_NAMES
    conf[upper["key"]] = conf[lingula["key"]] = c
    return [upper, lingula]


def _rul_segments(kids: list[dict], names: dict, conf: dict, ax: Axes) -> list[dict]:
    """Segment names for the RUL's children that point their name's way (each name once)."""
    named, left = [], list(kids)
    for seg, score in _RUL_SEGMENTS:
        if not left:
            break
        ranked = sorted(left, key=lambda k: -score(unit(k["direction"]), ax))
        s0 = score(unit(ranked[0]["direction"]), ax)
        if s0 < SEGMENT_MIN_SCORE:
            continue
        s1 = score(unit(ranked[1]["direction"]), ax) if len(ranked) > 1 else -1.0
        names[ranked[0]["key"]] = seg
        conf[ranked[0]["key"]] = min(to_confidence(math.tanh((s0 - SEGMENT_MIN_SCORE + 0.15) / 0.3)),
                                     to_confidence(math.tanh((s0 - s1) / 0.3)))
        named.append(ranked[0])
        left.remove(ranked[0])
    return named


def _number(rest: list[dict], pname: str, superior: np.ndarray, names: dict, conf: dict, start: int,
            parent_conf: float, taken: set | None = None) -> None:
    """Systematic ids ``PARENT.i`` (more superior first, from ``start``) for the children in
    ``rest``; they are as sure as their parent."""
    taken = taken or set()
    i = start
    for k in _by_superior(rest, superior):
        while f"{pname}.{i}" in taken:
            i += 1
        names[k["key"]], conf[k["key"]] = f"{pname}.{i}", parent_conf
        i += 1


def low_confidence_warnings(names: dict, conf: dict) -> list[str]:
    """One sentence listing the lobar names below medium confidence, or []."""
    low = [(names[k], c) for k, c in conf.items() if names[k] in LOBAR_NAMES and confidence_level(c) == "low"]
    if not low:
        return []
    listed = ", ".join(f"{n} ({c:.2f})" for n, c in sorted(low))
    return [f"names espin is not sure of (low confidence): {listed}; check where they are (espin phantom info "
            f"--locate X,Y,Z) before planning to them"]


def trachea_warnings(trachea: dict) -> list[str]:
    """Sentences for a trachea outside the adult range (13-25 mm across, 90-150 mm long), naming
    the numbers and how to give the entry; [] when plausible."""
    d = 2.0 * float(trachea["mean_radius_mm"])
    length = float(trachea["length_mm"])
    (dlo, dhi), (llo, lhi) = TRACHEA_DIAMETER_MM, TRACHEA_LENGTH_MM
    bad = []
    if not dlo <= d <= dhi:
        bad.append(f"{d:.1f} mm across (an adult's is {dlo:g}-{dhi:g} mm)")
    if not llo <= length <= lhi:
        bad.append(f"{length:.0f} mm long (an adult's is {llo:g}-{lhi:g} mm, larynx to carina)")
    if not bad:
        return []
    return [f"the trachea found is {' and '.join(bad)}: if that is not this airway's trachea, the entry is "
            f"wrong; {ENTRY_HINT}"]
