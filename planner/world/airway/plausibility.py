"""Is this airway tree anatomical enough to plan in by its names? The plausibility gate.

A tree rooted in the wrong place (a blob, a larynx, a trachea cut just above the carina) still
has a "trachea" and "main bronchi", and a plan to "RMB" would go where those names point. The
gate looks at what must hold for the names to mean anything:

- the trachea (the root branch, from the entry to the carina) is at least
  :attr:`GateSettings.min_trachea_mm` long (an adult's is 90-150 mm; a scan's cut takes a little);
- the carina divides into two main bronchi that leave it to both sides: their directions, seen
  along the trachea's axis, point apart (more than :attr:`GateSettings.min_apart_deg`);
- the main-bronchus and lobar names are sure enough: a branch's ``confidence`` (when the namer
  gives one: a number 0..1 or 'high'/'medium'/'low') at least :attr:`GateSettings.min_confidence`.

An unbranched lumen (a tube) has no carina to check and passes: it claims no anatomy. The first
two are about the tree (:attr:`Verdict.ok`); the third about the names of some branches
(:attr:`Verdict.unsure_names`): a target under such a name is refused, others are not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planner.core.errors import MeshError
from planner.world.geometry.polyline import unit

LOBAR = ("RMB", "LMB", "RUL", "BI", "RML", "RLL", "LUL", "LLL")
"""The names whose confidence the gate checks."""

_WORDS = {"high": 1.0, "medium": 0.7, "low": 0.3}
"""Worded confidences as numbers."""


class ImplausibleTreeError(MeshError):
    """The airway tree is not anatomical (or a target lies under a name espin is not sure of)."""

    reason = "implausible_tree"


@dataclass(frozen=True)
class GateSettings:
    """What the gate asks of a tree."""

    min_trachea_mm: float = 40.0
    """Shortest trachea (entry to carina) taken as one, mm."""
    min_apart_deg: float = 90.0
    """Least angle between the two main bronchi's directions seen along the trachea's axis, deg."""
    min_confidence: float = 0.5
    """Least confidence (0..1) of a main-bronchus or lobar name."""

    def __post_init__(self):
        if not 0.0 <= float(self.min_trachea_mm) <= 200.0:
            raise ValueError(f"min_trachea_mm must be in 0..200 mm, got {self.min_trachea_mm!r}")
        if not 0.0 <= float(self.min_apart_deg) <= 180.0:
            raise ValueError(f"min_apart_deg must be in 0..180 deg, got {self.min_apart_deg!r}")
        if not 0.0 <= float(self.min_confidence) <= 1.0:
            raise ValueError(f"min_confidence must be in 0..1, got {self.min_confidence!r}")


@dataclass(frozen=True)
class Verdict:
    """What the gate found."""

    ok: bool
    """The trachea and carina are anatomical (names aside)."""
    reasons: tuple = ()
    """Why not, one phrase each ('the trachea is 7.6 mm long (at least 40 mm expected)')."""
    codes: tuple = ()
    """Short names of the reasons: 'short_trachea', 'main_bronchi_one_side'."""
    unsure_names: dict = field(default_factory=dict)
    """{name: confidence 0..1} of main-bronchus and lobar names below the threshold."""
    trachea_length_mm: float | None = None
    """The trachea's length, mm (None for an unbranched lumen)."""

    def line(self) -> str:
        """One line: 'plausible' or what is wrong."""
        parts = list(self.reasons)
        if self.unsure_names:
            parts.append("names not sure: " + ", ".join(f"{n} ({c:.2f})" for n, c in self.unsure_names.items()))
        if not parts:
            return f"plausible (trachea {self.trachea_length_mm:.0f} mm, main bronchi to both sides)" \
                if self.trachea_length_mm is not None else "plausible (an unbranched lumen: no carina to check)"
        return ("not anatomical: " if not self.ok else "plausible tree; ") + "; ".join(parts)

    def to_json(self) -> dict:
        """The verdict for ``--json``: ok, line, reasons, codes, unsure_names, trachea_length_mm."""
        return {"ok": self.ok, "line": self.line(), "reasons": list(self.reasons), "codes": list(self.codes),
                "unsure_names": {k: round(v, 3) for k, v in self.unsure_names.items()},
                "trachea_length_mm": None if self.trachea_length_mm is None else round(self.trachea_length_mm, 2)}


def confidence_of(branch) -> float | None:
    """A branch's name confidence as a number 0..1, or None when the namer gives none."""
    c = getattr(branch, "confidence", None)
    if c is None:
        return None
    if isinstance(c, str):
        return _WORDS.get(c.strip().lower())
    try:
        return float(c)
    except (TypeError, ValueError):
        return None


def assess(tree, settings: GateSettings | None = None) -> Verdict:
    """The gate's verdict on an :class:`~planner.world.airway.tree.AirwayTree`."""
    s = settings or GateSettings()
    trachea = tree.branches[0]
    unsure = {}
    for b in tree.branches:
        c = confidence_of(b)
        if b.name in LOBAR and c is not None and c < s.min_confidence:
            unsure[b.name] = c
    kids = [tree.branch(k) for k in trachea.children]
    if not kids:
        return Verdict(True, unsure_names=unsure)
    reasons, codes = [], []
    if trachea.length_mm < s.min_trachea_mm:
        reasons.append(f"the trachea is {trachea.length_mm:.1f} mm long from the entry to the carina "
                       f"(at least {s.min_trachea_mm:.0f} mm expected)")
        codes.append("short_trachea")
    apart = _main_bronchi_apart_deg(tree, trachea, kids)
    if apart is None:
        reasons.append("the carina does not divide into two main bronchi")
        codes.append("no_carina")
    elif apart < s.min_apart_deg:
        reasons.append(f"the main bronchi do not leave the carina to both sides ({apart:.0f}° apart around the "
                       f"trachea's axis, more than {s.min_apart_deg:.0f}° expected)")
        codes.append("main_bronchi_one_side")
    return Verdict(not reasons, tuple(reasons), tuple(codes), unsure, trachea.length_mm)


def _main_bronchi_apart_deg(tree, trachea, kids: list) -> float | None:
    """Angle between the two main bronchi's directions projected across the trachea's axis, deg
    (the branches named RMB and LMB, else the trachea's two widest children); None without two,
    or when one runs along the axis."""
    names = {b.name: b for b in kids}
    pair = [names[n] for n in ("RMB", "LMB") if n in names]
    if len(pair) < 2:
        pair = sorted(kids, key=lambda b: -b.mean_radius_mm)[:2]
    if len(pair) < 2:
        return None
    axis = unit(trachea.direction)
    across = []
    for b in pair:
        d = unit(b.direction)
        p = d - (d @ axis) * axis
        if np.linalg.norm(p) < math.sin(math.radians(5.0)):
            return 0.0  # straight on down the trachea: to neither side
        across.append(unit(p))
    return math.degrees(math.acos(float(np.clip(across[0] @ across[1], -1.0, 1.0))))


ENTRY_OPTION = "--entry=X,Y,Z"
"""How ``espin plan`` is given the entry (with '=' so that a negative X reads as a value)."""
ENTRY_SIDECAR = '"entry": {"origin_mm": [X, Y, Z]} in a sidecar NAME.json'
"""How a mesh of a batch is given the entry."""


def refusal(verdict: Verdict, where: str, entry_mm, how: str = ENTRY_OPTION) -> str:
    """The one line an implausible tree is refused with (``where``: the file's name, ``entry_mm``
    (3,): the entry espin found), saying how to give the entry (``how``)."""
    x, y, z = (float(v) for v in np.asarray(entry_mm, float))
    return (f"{where}: the airway tree is {verdict.line()}; the entry espin found ({x:.1f},{y:.1f},{z:.1f}) may not "
            f"be the trachea's end: give it with {how} (mm, the centre of the trachea's cut end) and plan again")


def check_target(tree, verdict: Verdict, target_branch: str, target_spec: str, goal_mm) -> None:
    """ImplausibleTreeError when a target named ``target_spec`` (its route's branch
    ``target_branch``; goal ``goal_mm`` (3,)) is under a name espin is not sure of, or is a point
    of the trachea under a bronchus's name."""
    chain = [b.name for b in tree.ancestors(target_branch)]
    unsure = [n for n in chain if n in verdict.unsure_names]
    if unsure and not _is_point(target_spec):
        raise ImplausibleTreeError(
            f"--target {target_spec}: the name {unsure[-1]} is not sure (confidence "
            f"{verdict.unsure_names[unsure[-1]]:.2f}); check it with `espin phantom info` and give the target as "
            "X,Y,Z (mm) or a branch whose name is sure")
    trachea = tree.branches[0]
    if target_branch != trachea.name and not _is_point(target_spec) and _in_trachea(tree, goal_mm):
        raise ImplausibleTreeError(
            f"--target {target_spec}: its goal lies in the trachea, not in {target_branch}: the tree is rooted "
            f"wrong; give the entry with {ENTRY_OPTION} (mm)")


def _is_point(spec: str) -> bool:
    return "," in str(spec)


def _in_trachea(tree, point_mm) -> bool:
    """Whether ``point_mm`` (3,) is nearest the trachea's centreline, more than one trachea
    radius above the carina."""
    p = np.asarray(point_mm, float)
    trachea = tree.branches[0]
    best = min(tree.branches, key=lambda b: float(np.min(np.linalg.norm(b.points_mm - p, axis=1))))
    if best.name != trachea.name:
        return False
    return float(np.linalg.norm(p - trachea.points_mm[-1])) > max(trachea.mean_radius_mm, 1.0)
