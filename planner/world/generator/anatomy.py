"""The seeded airway tree of a procedural phantom, drawn from published morphometry.

Anatomy from the airway morphometry of Weibel (1963) and Horsfield (1994):
diameters and lengths per generation, carinal angle 60 +- 8 deg with the right main bronchus
steeper, shorter and wider than the left, branching angles 28-39 deg, successive bifurcation
planes rotated by about 90 deg. Every number varies with the seed.

Frame: LPS millimetres (x to the patient's left, y posterior, z superior); the trachea runs
towards -z from its cap centre at the origin. Each branch is a gently curved, slightly tapering
centreline with a radius at every point.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planner.world.airway.name_tables import CHILD_NAMES
from planner.world.geometry.polyline import arclength, path_length, unit

# (diameter_mm, length_mm, branching_angle_deg) per generation: means of Weibel and Horsfield
# (Tu, Inthavong & Ahmadi, Tables 3.2-3.3). Generation 0 (trachea) and 1 (main bronchi) are
# drawn separately below because left and right differ.
MORPHOMETRY = {
    2: (8.4, 17.0, 35.0),
    3: (5.85, 8.0, 28.0),
    4: (4.45, 10.8, 35.0),
    5: (3.55, 9.4, 39.0),
    6: (2.85, 7.8, 34.0),
    7: (2.3, 6.6, 36.0),
}


@dataclass
class DrawnBranch:
    """One branch of a drawn tree (mutable while the tree is drawn)."""

    name: str
    parent: str | None
    generation: int
    points_mm: np.ndarray  # (M, 3) centreline from the parent junction to the tip
    radius_mm: np.ndarray  # (M,)
    plane_u: np.ndarray  # (3,) unit, in the plane of this branch's own bifurcation
    children: list = field(default_factory=list)

    @property
    def direction(self) -> np.ndarray:
        d = self.points_mm[-1] - self.points_mm[0]
        return d / np.linalg.norm(d)

    @property
    def length_mm(self) -> float:
        return path_length(self.points_mm)


def _rotate(v: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """Rodrigues rotation of v (3,) about unit ``axis`` by ``angle_rad``."""
    axis = unit(axis)
    return (v * math.cos(angle_rad) + np.cross(axis, v) * math.sin(angle_rad)
            + axis * np.dot(axis, v) * (1 - math.cos(angle_rad)))


def _centreline(start, direction, length_mm, bend_mm, bend_dir, n=None) -> np.ndarray:
    """A gently curved centreline (M, 3): quadratic Bezier from ``start`` along ``direction``,
    its middle pushed sideways by ``bend_mm`` along ``bend_dir`` (perpendicular to direction)."""
    n = n or max(4, int(math.ceil(length_mm / 0.5)) + 1)
    p0 = np.asarray(start, float)
    p2 = p0 + direction * length_mm
    p1 = 0.5 * (p0 + p2) + 2.0 * bend_mm * bend_dir  # Bezier midpoint offset = bend_mm
    t = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - t) ** 2 * p0 + 2 * (1 - t) * t * p1 + t ** 2 * p2


def draw_tree(seed: int, generations: int, variation: float = 1.0, trachea_extra_mm: float = 0.0,
              distal_length_scale: float = 1.0) -> list[DrawnBranch]:
    """The seeded branch list (parents before children), in LPS mm with the cap at the origin.

    ``generations``: deepest generation drawn (0..7); ``variation``: scale of the anatomical
    spread (0 = the mean anatomy); ``trachea_extra_mm``: added trachea length; ``distal_length_scale``:
    length multiplier for generations >= 4 (the fields of ``GeneratorSettings``).
    """
    rs = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB70C]))
    v = float(variation)

    def jitter(mean, sd, lo, hi):
        return float(np.clip(mean + v * sd * rs.standard_normal(), lo, hi))

    # Trachea: diameter 13-25 mm on radiographs (men), length 10-13 cm; it descends slightly
    # posteriorly (+y in LPS).
    d0 = jitter(17.5, 1.6, 13.0, 23.0)
    l0 = jitter(115.0, 8.0, 95.0, 135.0) + float(trachea_extra_mm)
    tilt = math.radians(jitter(6.0, 3.0, 0.0, 14.0))
    dir0 = unit([0.0, math.sin(tilt), -math.cos(tilt)])
    side = unit(np.cross(dir0, [0.0, 1.0, 0.0]))  # ~ +x (patient left), in the coronal plane
    pts0 = _centreline(np.zeros(3), dir0, l0, jitter(0.0, 1.5, -4, 4), side)
    taper0 = jitter(0.95, 0.02, 0.9, 1.0)
    trachea = DrawnBranch("Trachea", None, 0, pts0, np.linspace(d0 / 2, d0 / 2 * taper0, len(pts0)), side)
    branches = [trachea]
    if generations == 0:
        return branches

    # Main bronchi: carinal angle 60 +- 8 deg; the right (-x in LPS) is steeper (closer to the
    # trachea's axis), shorter and wider than the left.
    carina = math.radians(jitter(60.0, 7.8, 45.0, 78.0))
    right_share = jitter(0.40, 0.05, 0.30, 0.48)
    plane_n = unit(np.cross(dir0, side))  # normal of the first (coronal) bifurcation plane
    main = [
        ("RMB", -carina * right_share, jitter(12.2 * 1.08, 0.8, 10.0, 15.5), jitter(30.0, 3.5, 22.0, 37.0)),
        ("LMB", carina * (1 - right_share), jitter(12.2 * 0.94, 0.8, 9.0, 14.0), jitter(47.0, 3.5, 39.0, 56.0)),
    ]
    _narrow_into_junction(trachea, 0.5 * max(m[2] for m in main))
    drawing = _Drawing(branches, rs, v, generations, float(distal_length_scale))
    for name, ang, dia, length in main:
        d = _rotate(dir0, plane_n, ang)  # ang < 0 turns towards -x (patient right in LPS)
        _add_child(drawing, trachea, name, d, dia, length)
    return branches


@dataclass(frozen=True)
class _Drawing:
    """What every branch of one drawn tree shares."""

    branches: list
    """The DrawnBranches so far, parents first (appended to)."""
    rs: np.random.Generator
    """The tree's random stream."""
    variation: float
    """Scale of every random deviation (0: the mean tree)."""
    max_generation: int
    """The deepest generation drawn."""
    distal_scale: float
    """Length factor of generations 4 and deeper."""


def _add_child(drawing: _Drawing, parent: DrawnBranch, name: str, direction, dia_mm: float, length_mm: float):
    """Append the branch ``name`` (unit ``direction`` (3,), diameter and length in mm) and,
    recursively, its descendants."""
    branches, rs, v = drawing.branches, drawing.rs, drawing.variation
    max_gen, distal_scale = drawing.max_generation, drawing.distal_scale
    gen = parent.generation + 1
    # Bifurcation plane of this branch's own children: rotated ~90 deg from the parent's plane.
    n_parent = np.cross(parent.direction, parent.plane_u)
    u = n_parent - np.dot(n_parent, direction) * direction
    if np.linalg.norm(u) < 1e-6:
        u = parent.plane_u - np.dot(parent.plane_u, direction) * direction
    u = _rotate(unit(u), direction, math.radians(v * 12.0 * rs.standard_normal()))
    bend_dir = unit(np.cross(direction, u))
    pts = _centreline(parent.points_mm[-1], direction, length_mm,
                      v * 0.04 * length_mm * rs.standard_normal(), bend_dir)
    taper = float(np.clip(0.96 + v * 0.02 * rs.standard_normal(), 0.9, 1.0))
    br = DrawnBranch(name, parent.name, gen, pts, np.linspace(dia_mm / 2, dia_mm / 2 * taper, len(pts)), u)
    parent.children.append(name)
    branches.append(br)
    if gen >= max_gen:
        return
    g = gen + 1
    mean_d, mean_l, mean_angle = MORPHOMETRY[g]
    # Asymmetric dichotomy: the major daughter continues closer to the parent's axis.
    major_share = float(np.clip(0.42 + v * 0.06 * rs.standard_normal(), 0.3, 0.5))
    total = math.radians(2 * float(np.clip(mean_angle + v * 5.0 * rs.standard_normal(), 20.0, 50.0)))
    kids = []
    for sign, share in ((1.0, major_share), (-1.0, 1.0 - major_share)):
        d = unit(_rotate(direction, np.cross(direction, u), sign * total * share))
        dia = float(np.clip(mean_d * (1.0 + v * 0.07 * rs.standard_normal()), 0.75 * mean_d, 1.25 * mean_d))
        if share < 0.5:
            dia *= 1.04  # the straighter daughter is the wider one
        length = float(np.clip(mean_l * (1.0 + v * 0.12 * rs.standard_normal()), 0.7 * mean_l, 1.4 * mean_l))
        if g >= 4:
            length *= distal_scale
        kids.append((d, dia, length))
    # Name by anatomy: the daughter pointing more superiorly is the "upper" one.
    kids.sort(key=lambda k: -k[0][2])
    names = CHILD_NAMES.get(name, (f"{name}.1", f"{name}.2"))
    _narrow_into_junction(br, 0.5 * max(k[1] for k in kids))
    for (d, dia, length), child in zip(kids, names):
        _add_child(drawing, br, child, d, dia, length)


def _narrow_into_junction(br: DrawnBranch, r_child_mm: float) -> None:
    """Let a parent narrow over its last ~radius towards its wider daughter (x 1.1), as bronchi do
    at a flow divider; without it the parent's round end bulges past the daughters' origins."""
    r_end = 1.1 * r_child_mm
    if r_end >= br.radius_mm[-1]:
        return
    s = arclength(br.points_mm)
    zone = min(0.35 * s[-1], float(br.radius_mm[-1]))
    w = np.clip((s - (s[-1] - zone)) / zone, 0.0, 1.0)
    w = w * w * (3 - 2 * w)  # smoothstep: no kink where the narrowing starts
    br.radius_mm = br.radius_mm * (1 - w) + r_end * w
