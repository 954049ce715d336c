"""The seeded airway tree of a calibrated phantom: drawn from an anatomy measured on real trees.

The anatomy (:mod:`planner.world.generator.calibration`, ``planner/data/generator_anatomy.toml``)
gives the trachea's length, diameter, chord direction (its tilt to the body axis) and bow, and
per named bronchus of generations 1-3 its mean direction in the LPS patient frame with the spread
of the real trees' directions about it, its length and diameter. Each is drawn about its median
with ``variation`` x the real standard deviation, clipped to the real range (wider above
variation 1). A
bronchus the real trees did not name often enough turns from its parent by the pooled segmental
angle of its lobe, away from its sibling. With the measured share, the bronchus intermedius
trifurcates (a third daughter, the RLL's superior segment). Generations 4 and deeper branch as
in :mod:`planner.world.generator.anatomy` (Weibel, Horsfield).

Frame: LPS millimetres, the trachea's cap centre at the origin, running down the body (-z).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from planner.world.generator.anatomy import (
    MORPHOMETRY,
    DrawnBranch,
    _add_child,
    _centreline,
    _Drawing,
    _narrow_into_junction,
    _rotate,
)
from planner.world.generator.calibration import TREE, TRIFURCATION_NAME
from planner.world.geometry.polyline import unit

B6_DIRECTION_LPS = (-0.3, 0.9, -0.3)
"""The trifurcating BI's third daughter points posteriorly (B6), when the real trees give no direction."""
B6_SPREAD_DEG = 15.0
"""... with this spread, deg."""
STUB_MM = 4.0
"""A daughter runs at least this far past its parent's wall and its own radius: a shorter one
merges into the junction's blend, and the skeleton (of a real segmentation too) finds no branch."""


@dataclasses.dataclass(frozen=True)
class _Draw:
    """The random stream and the spread scale of one calibrated tree."""

    rs: np.random.Generator
    variation: float

    def scalar(self, s: dict) -> float:
        """A value about ``s['median']`` with sd ``variation * s['sd']``, clipped to the real range
        ``s['min']..s['max']`` (widened by half of it per unit of variation above 1), and positive."""
        span = 0.5 * max(self.variation - 1.0, 0.0) * (float(s["max"]) - float(s["min"]))
        lo = max(float(s["min"]) - span, 0.3 * float(s["median"]))
        x = float(s["median"]) + self.variation * float(s["sd"]) * self.rs.standard_normal()
        return float(np.clip(x, lo, float(s["max"]) + span))

    def direction(self, mean, sd_deg: float) -> np.ndarray:
        """A unit direction about ``mean`` (3,): turned by an angle whose RMS is
        ``variation * sd_deg`` about a random axis across it."""
        m = unit(np.asarray(mean, float))
        a = self.rs.standard_normal(2) * math.radians(self.variation * float(sd_deg)) / math.sqrt(2.0)
        e1 = unit(np.cross(m, [1.0, 0, 0] if abs(m[0]) < 0.9 else [0, 1.0, 0]))
        e2 = np.cross(m, e1)
        ang = float(np.hypot(*a))
        if ang < 1e-12:
            return m
        return unit(_rotate(m, unit(a[0] * e2 - a[1] * e1), ang))

    def within_angle(self, parent, d, s: dict) -> np.ndarray:
        """``d`` (3,) turned in its plane with ``parent`` (3,) so that its angle from it lies in the
        real range of ``s`` (an angle_from_parent_deg scalar, widened as :meth:`scalar`'s): parent
        and daughter are drawn about their own mean directions, and without this their
        independent spreads add up to bifurcation angles no real tree has."""
        p, d = unit(np.asarray(parent, float)), unit(np.asarray(d, float))
        span = 0.5 * max(self.variation - 1.0, 0.0) * (float(s["max"]) - float(s["min"]))
        lo, hi = max(float(s["min"]) - span, 0.0), min(float(s["max"]) + span, 179.0)
        now = math.degrees(math.acos(float(np.clip(p @ d, -1.0, 1.0))))
        side = d - (p @ d) * p
        if lo <= now <= hi or np.linalg.norm(side) < 1e-9:
            return d
        a = math.radians(float(np.clip(now, lo, hi)))
        return unit(math.cos(a) * p + math.sin(a) * unit(side))


def draw_calibrated_tree(seed: int, generations: int, anatomy: dict, variation: float = 1.0,
                         trachea_extra_mm: float = 0.0, distal_length_scale: float = 1.0) -> list[DrawnBranch]:
    """The seeded branch list (parents before children) of ``anatomy`` (a calibrated anatomy
    dict), in LPS mm with the cap at the origin; the other arguments as :func:`draw_tree`'s."""
    dr = _Draw(np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA1B])), float(variation))
    t = anatomy["trachea"]
    length = dr.scalar(t["length_mm"]) + float(trachea_extra_mm)
    d0 = dr.scalar(t["diameter_mm"])
    down = dr.direction(t["direction_lps"], t["direction_sd_deg"])
    bow_dir = dr.direction(t["bow_direction_lps"], t["bow_direction_sd_deg"])
    bow_dir = unit(bow_dir - (bow_dir @ down) * down)
    pts = _centreline(np.zeros(3), down, length, dr.scalar(t["bow_mm"]), bow_dir)
    side = unit(np.cross(down, [0.0, 1.0, 0.0]))
    trachea = DrawnBranch("Trachea", None, 0, pts, np.linspace(d0 / 2, d0 / 2 * 0.95, len(pts)), side)
    branches = [trachea]
    if generations == 0:
        return branches
    drawing = _Drawing(branches, dr.rs, dr.variation, generations, float(distal_length_scale))
    _children(drawing, dr, trachea, anatomy)
    return branches


def _kids(name: str, anatomy: dict, dr: _Draw) -> list[str]:
    """The named daughters of ``name`` in the calibrated tree (a third one of a trifurcating BI)."""
    kids = [n for n, p in TREE if p == name]
    if name == "BI" and dr.rs.random() < float(anatomy.get("variants", {}).get("bi_trifurcation_share", 0.0)):
        kids.append(TRIFURCATION_NAME)
    return kids


def _children(drawing: _Drawing, dr: _Draw, parent: DrawnBranch, anatomy: dict) -> None:
    """Draw the named daughters of ``parent`` and, below them, theirs (generic beyond generation 3)."""
    names = _kids(parent.name, anatomy, dr)
    if not names or parent.generation >= drawing.max_generation:
        return
    drawn = [(n, *_dimensions(n, parent, anatomy, dr)) for n in names]
    directions = {}
    for n, _dia, _len in drawn:
        e = anatomy["branches"].get(n, {})
        if "direction_lps" in e:
            d = dr.direction(e["direction_lps"], e["direction_sd_deg"])
            directions[n] = dr.within_angle(parent.direction, d, e["angle_from_parent_deg"])
        elif n == TRIFURCATION_NAME:
            directions[n] = dr.direction(B6_DIRECTION_LPS, B6_SPREAD_DEG)
    for n, _dia, _len in drawn:
        if n not in directions:
            directions[n] = _turned(parent, n, [directions[k] for k in directions], anatomy, dr)
    _narrow_into_junction(parent, 0.5 * max(d for _n, d, _l in drawn))
    for n, dia, length in drawn:
        gen = parent.generation + 1
        named_below = any(p == n for _k, p in TREE) and gen < 3
        stop = dataclasses.replace(drawing, max_generation=gen) if named_below else drawing
        _add_child(stop, parent, n, directions[n], dia, length)
        if named_below:
            _children(drawing, dr, drawing.branches[-1], anatomy)


def _dimensions(name: str, parent: DrawnBranch, anatomy: dict, dr: _Draw) -> tuple[float, float]:
    """(diameter_mm, length_mm) of the bronchus ``name``: its own measured ones, else the pooled
    segmental ones of its lobe, else Weibel's for its generation; the length at least
    :data:`STUB_MM` past the parent's wall and the daughter's own radius."""
    e = anatomy["branches"].get(name, {})
    seg = anatomy.get("segmental", {}).get(parent.name, {})
    out = []
    for key, k in (("diameter_mm", 0), ("length_mm", 1)):
        s = e.get(key) or seg.get(key)
        out.append(dr.scalar(s) if s else MORPHOMETRY[min(parent.generation + 1, 7)][k])
    floor = float(parent.radius_mm[-1]) + 0.5 * out[0] + STUB_MM
    return out[0], max(out[1], floor)


def _turned(parent: DrawnBranch, name: str, others: list, anatomy: dict, dr: _Draw) -> np.ndarray:
    """A direction turned from ``parent``'s by the lobe's pooled segmental angle (or Weibel's),
    away from the mean of its siblings' ``others`` (in the parent's bifurcation plane without them)."""
    e = anatomy["branches"].get(name, {})
    s = e.get("angle_from_parent_deg") or anatomy.get("segmental", {}).get(parent.name, {}).get("angle_from_parent_deg")
    angle = math.radians(dr.scalar(s) if s else MORPHOMETRY[min(parent.generation + 1, 7)][2])
    d = parent.direction
    away = -np.mean(others, axis=0) if others else parent.plane_u
    away = away - (away @ d) * d
    if np.linalg.norm(away) < 1e-6:
        away = parent.plane_u - (parent.plane_u @ d) * d
    return unit(math.cos(angle) * d + math.sin(angle) * unit(away))
