"""Anatomical names on any airway tree, from its geometry and the patient frame, and the
plausibility of its trachea.

- The trachea is the root branch; superior is up the trachea (against its direction). A
  patient frame has +z superior; a trachea running along another axis (a y-up glTF or CCF
  organ model) gets a warning saying which.
- Of the trachea's two widest children, the right main bronchus is the shorter, the wider and the
  steeper (the smaller angle to the trachea's axis; Tu, Inthavong & Ahmadi, Table 3.3 and the
  carinal-angle studies: right 20-30 deg, left 40-50 deg). Each of the three votes; the majority
  decides. The patient frame ('LPS': +x is the patient's left; 'RAS': +x is the right) says where
  the right side should be: when it disagrees with the anatomy (a RAS mesh read as LPS, a mirrored
  export) the anatomy decides and a warning says so.
- Below, every bifurcation's pair is named by the children's directions: the one pointing more
  superiorly takes the first name (RUL before BI, RML before RLL, LUL before LLL, LUL_upper before
  Lingula, LLL_superior before LLL_basal, RUL_apical before RUL_anterior), the convention of the
  phantom generator (:data:`planner.world.airway.name_tables.CHILD_NAMES`). Deeper branches, and any third
  child, keep systematic ids under their named parent: ``RLL.1``, ``RLL.2`` (more superior first).

Branches are the dicts of :mod:`planner.world.airway.branches` (``key``, ``parent``, ``children``,
``points_mm``, ``direction``, ``mean_radius_mm``, ``length_mm``, ``core``); mm, phantom frame.
"""

from __future__ import annotations

import numpy as np

from planner.world.airway.name_tables import CHILD_NAMES
from planner.world.geometry.polyline import unit

TRACHEA_DIAMETER_MM = (13.0, 25.0)
"""Adult tracheal lumen on radiographs, men (Breatnach et al., AJR 1984); women 10-21 mm."""
TRACHEA_LENGTH_MM = (90.0, 150.0)
"""Adult trachea, larynx to carina: 10-13 cm, with room for a cut a little below the larynx."""
ENTRY_HINT = "give the entry with --entry X,Y,Z[:AX,AY,AZ] (mm) or \"entry\" in a sidecar NAME.json"


def anatomical_names(branches: list[dict], frame: str = "LPS", frame_source: str = "default"):
    """{branch key: name} for every branch (parents first in ``branches``) and the warnings (the
    frame disagreeing with the anatomy). The root is ``Trachea``."""
    by = {b["key"]: b for b in branches}
    root = next(b for b in branches if b["parent"] is None)
    names = {root["key"]: "Trachea"}
    warns: list[str] = []
    superior = -unit(root["direction"])
    up = superior_axis(superior)
    if up != "+z":
        warns.append(f"the trachea runs along {up} (up to the larynx), not +z: this mesh is not in a patient frame with "
                     "z superior (glTF and CCF organ models are y-up); names follow the anatomy, figures are drawn "
                     "up the trachea")
    kids = [by[k] for k in root["children"] if k in by]
    if len(kids) >= 2:
        main = sorted(kids, key=lambda b: -b["mean_radius_mm"])[:2]
        right, left, note = _right_and_left(main, root, superior, frame, frame_source)
        if note:
            warns.append(note)
        names[right["key"]], names[left["key"]] = "RMB", "LMB"
        _number_rest(kids, main, "Trachea", superior, names)
    elif kids:
        names[kids[0]["key"]] = "Trachea.1"
    for b in branches:  # parents first: each names its children
        if b["key"] not in names or b["key"] == root["key"]:
            continue
        _name_children(b, by, names, superior)
    return names, warns


def superior_axis(superior: np.ndarray) -> str:
    """The mesh axis nearest the (3,) unit ``superior`` (up the trachea), signed: '+z' in a
    patient frame (LPS, RAS); '+y' for a y-up model."""
    k = int(np.argmax(np.abs(superior)))
    return ("+" if superior[k] > 0 else "-") + "xyz"[k]


def _right_and_left(main: list[dict], trachea: dict, superior: np.ndarray, frame: str, frame_source: str):
    """(right, left, warning or '') of the two main bronchi by anatomy, checked against the frame."""
    a, b = main
    t_dir = unit(trachea["direction"])

    def steep(x):  # angle of the branch (junction -> end of its core) to the trachea's axis
        p = x["points_mm"]
        d = unit(p[max(x["core"][1] - 1, 1)] - p[0])
        return float(np.arccos(np.clip(d @ t_dir, -1, 1)))

    votes_a = int(a["length_mm"] < b["length_mm"]) + int(a["mean_radius_mm"] > b["mean_radius_mm"]) \
        + int(steep(a) < steep(b))
    right, left = (a, b) if votes_a >= 2 else (b, a)
    lateral = _end(right) - _end(left)
    lateral -= (lateral @ superior) * superior
    right_dir_x = -1.0 if frame.upper() == "LPS" else 1.0  # where the frame puts the patient's right
    frame_agrees = lateral[0] * right_dir_x > 0
    if frame_agrees:
        return right, left, ""
    side = "+x" if lateral[0] > 0 else "-x"
    other = "RAS" if frame.upper() == "LPS" else "LPS"
    src = {"default": "by default", "sidecar": "from the sidecar", "header": "from the image header"}.get(frame_source,
                                                                                                      frame_source)
    return right, left, (f"the patient frame is {frame.upper()} ({src}), but the right main bronchus by anatomy "
                         f"(shorter, wider, steeper: {right['length_mm']:.0f} vs {left['length_mm']:.0f} mm long, "
                         f"{2 * right['mean_radius_mm']:.1f} vs {2 * left['mean_radius_mm']:.1f} mm across) lies "
                         f"towards {side}: names follow the anatomy; if the mesh is {other}, say \"frame\": "
                         f"\"{other}\" in a sidecar NAME.json")


def _end(b: dict) -> np.ndarray:
    """(3,) the end of a branch's core (where it is still a tube), mm."""
    return b["points_mm"][max(b["core"][1] - 1, 0)]


def _by_superior(kids: list[dict], superior: np.ndarray) -> list[dict]:
    """Children ordered by how superiorly they point (the most superior first)."""
    return sorted(kids, key=lambda k: -float(unit(k["direction"]) @ superior))


def _name_children(b: dict, by: dict, names: dict, superior: np.ndarray) -> None:
    """Name the children of the named branch ``b``: its anatomical pair, else systematic ids."""
    kids = [by[k] for k in b["children"] if k in by]
    if not kids:
        return
    pname = names[b["key"]]
    pair = CHILD_NAMES.get(pname)
    if pair and len(kids) >= 2:
        main = sorted(kids, key=lambda k: -k["mean_radius_mm"])[:2]
        for k, n in zip(_by_superior(main, superior), pair):
            names[k["key"]] = n
        _number_rest(kids, main, pname, superior, names, start=1)
        return
    for i, k in enumerate(_by_superior(kids, superior), start=1):
        names[k["key"]] = f"{pname}.{i}"


def _number_rest(kids: list[dict], named: list[dict], pname: str, superior: np.ndarray, names: dict,
                 start: int = 1) -> None:
    """Systematic ids ``PARENT.i`` for the children not in ``named`` (a third child, a tracheal
    bronchus), numbered after the named ones."""
    rest = [k for k in kids if all(k["key"] != n["key"] for n in named)]
    for i, k in enumerate(_by_superior(rest, superior), start=start + 2):
        names[k["key"]] = f"{pname}.{i}"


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
