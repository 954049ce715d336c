"""Turn what a user types after ``--target`` into a goal in the phantom frame.

Accepted forms:

- ``RMB``: a branch name from ``espin phantom info``; the goal is on its centreline at 60 % of
  its length (far enough in to be "in" the branch, short of its next junction);
- ``RMB@0.8``: the same at a chosen fraction of the branch (0..1);
- ``X,Y,Z``: a point in the phantom frame, mm; the route is the branch whose centreline passes
  closest to it;
- a sidecar target name that is not a branch: its wall point, approached from the nearest
  centreline point.

The needle should point along the branch at the goal (the jet then travels down the airway).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError, InfeasibleError
from planner.world.geometry.polyline import arclength, unit

DEFAULT_FRACTION = 0.6


@dataclass(frozen=True)
class ResolvedTarget:
    """A goal with the airway route that leads to it (phantom frame, mm)."""

    name: str
    """What to call it in messages and plan files."""
    branch: str
    """The branch whose route leads there."""
    point_mm: np.ndarray
    """(3,) needle tip goal."""
    direction: np.ndarray
    """(3,) unit: desired needle direction at the goal."""
    route_points_mm: np.ndarray
    """(P, 3) centreline from the entry to the goal."""
    route_radius_mm: np.ndarray
    """(P,) lumen radius along the route."""
    spec: str
    """The text the user gave."""
    patch: dict | None = None
    """Sidecar wall patch of that name ({point_mm, normal}) if there is one (for the sweep)."""

    def to_dict(self) -> dict:
        d = {"name": self.name, "spec": self.spec, "branch": self.branch,
             "point_mm": self.point_mm.tolist(), "direction": self.direction.tolist()}
        if self.patch is not None:
            d["patch"] = {k: np.asarray(v).tolist() for k, v in self.patch.items() if k in ("point_mm", "normal")}
        return d


def _point_on_branch(tree, name: str, fraction: float) -> ResolvedTarget:
    branch = tree.branch(name)
    pts, rad = tree.path_to(name)
    # Position along the branch itself, then cut the full route there.
    s_branch = arclength(branch.points_mm)
    s_goal = fraction * s_branch[-1]
    goal = np.array([np.interp(s_goal, s_branch, branch.points_mm[:, i]) for i in range(3)])
    ahead = np.array([np.interp(min(s_goal + 3.0, s_branch[-1]), s_branch, branch.points_mm[:, i]) for i in range(3)])
    behind = np.array([np.interp(max(s_goal - 3.0, 0.0), s_branch, branch.points_mm[:, i]) for i in range(3)])
    direction = unit(ahead - behind)
    if not np.any(direction):
        direction = unit(branch.direction)
    # Route: from the entry to the closest route point of the goal, then the goal.
    k = int(np.argmin(np.linalg.norm(pts - goal, axis=1)))
    route = np.vstack([pts[: k + 1], goal])
    radius = np.concatenate([rad[: k + 1], [rad[k]]])
    return ResolvedTarget(name=name if fraction == DEFAULT_FRACTION else f"{name}@{fraction:g}", branch=name,
                          point_mm=goal, direction=direction, route_points_mm=route, route_radius_mm=radius,
                          spec=name)


def _nearest_branch(tree, point: np.ndarray) -> tuple[str, float]:
    """(branch name, fraction along it) of the centreline point closest to ``point``."""
    best = None
    for b in tree.branches:
        d = np.linalg.norm(b.points_mm - point, axis=1)
        i = int(np.argmin(d))
        s = arclength(b.points_mm)
        if best is None or d[i] < best[0]:
            best = (d[i], b.name, s[i] / max(s[-1], 1e-9))
    return best[1], best[2]


def resolve_target(phantom, spec: str) -> ResolvedTarget:
    """Resolve ``spec`` (see module docstring) against ``phantom``: ConfigError for a spec that names no
    branch or is no point, InfeasibleError (reason outside_airway) for a point outside the lumen."""
    tree = phantom.tree
    text = spec.strip()
    patch = phantom.targets.get(text) if phantom.targets else None
    if "," in text:
        try:
            point = np.array([float(v) for v in text.split(",")])
        except ValueError:
            point = None
        if point is None or point.shape != (3,):
            raise ConfigError(f"--target {spec!r}: a point must be three numbers X,Y,Z in mm (phantom frame)")
        if not np.all(np.isfinite(point)):
            raise ConfigError(f"--target {spec!r}: target coordinates must be finite numbers (mm)")
        check_inside_airway(phantom, point)
        name, frac = _nearest_branch(tree, point)
        base = _point_on_branch(tree, name, frac)
        k = int(np.argmin(np.linalg.norm(base.route_points_mm - point, axis=1)))
        route = np.vstack([base.route_points_mm[: k + 1], point])
        radius = np.concatenate([base.route_radius_mm[: k + 1], [base.route_radius_mm[k]]])
        return ResolvedTarget(name=f"point({text})", branch=name, point_mm=point, direction=base.direction,
                              route_points_mm=route, route_radius_mm=radius, spec=spec)
    name, at, frac_text = text.partition("@")
    if at and not frac_text:
        raise ConfigError(f"--target {spec!r}: a fraction must follow @ (0 at the branch's start, 1 at its end), "
                          f"e.g. {name}@0.8")
    if frac_text:
        try:
            frac = float(frac_text)
        except ValueError:
            frac = -1.0
        if not 0.0 <= frac <= 1.0:
            raise ConfigError(f"--target {spec!r}: the fraction after @ must be a number in [0, 1]")
    else:
        frac = DEFAULT_FRACTION
    if name in tree.names():
        t = _point_on_branch(tree, name, frac)
        return ResolvedTarget(**{**t.__dict__, "spec": spec, "patch": patch})
    if patch is not None:
        # A wall patch that is not a branch: aim from the nearest centreline point.
        wall_pt = np.asarray(patch["point_mm"], float)
        bname, bfrac = _nearest_branch(tree, wall_pt)
        t = _point_on_branch(tree, bname, bfrac)
        return ResolvedTarget(**{**t.__dict__, "name": text, "spec": spec, "patch": patch,
                                 "direction": unit(wall_pt - t.point_mm)})
    known = tree.names() + sorted(set(phantom.targets or {}) - set(tree.names()))
    near = nearest_names(name, known)
    raise ConfigError(
        f"--target {spec!r} is neither a branch nor a sidecar target of {phantom.path.name}; nearest names: "
        f"{', '.join(near)}{' ...' if len(known) > len(near) else ''} (see `espin phantom info "
        f"{phantom.path.name}`), or give a point X,Y,Z in mm"
    )


def target_name_warnings(phantom, target: ResolvedTarget) -> list[str]:
    """One sentence when ``target`` was given by a branch name espin is not sure of (low
    confidence: the anatomical cues disagreed), saying so and how to check it; else []."""
    if target.spec.strip().partition("@")[0] != target.branch or target.branch not in phantom.tree.names():
        return []  # a point or a sidecar target: no branch name was taken on trust
    b = phantom.tree.branch(target.branch)
    if b.confidence_level != "low":
        return []
    return [f"the target {target.branch} is a name espin is not sure of (confidence {b.name_confidence:.2f}, low): "
            f"the branch planned to may not be the {target.branch}; check it with `espin phantom info "
            f"{phantom.path.name} --locate=X,Y,Z` or give the target as a point X,Y,Z (mm)"]


def nearest_names(text: str, names: list[str], n: int = 10) -> list[str]:
    """The ``n`` names most like ``text``: letters swapped (RBM for RMB) count as the same name,
    then by difflib's similarity, ties in the tree's own order."""
    def likeness(name: str) -> float:
        a, b = text.lower(), name.lower()
        return 1.0 if sorted(a) == sorted(b) else difflib.SequenceMatcher(None, a, b).ratio()

    return sorted(names, key=lambda name: -likeness(name))[:n]


def check_inside_airway(phantom, point_mm: np.ndarray) -> None:
    """InfeasibleError (reason 'outside_airway') unless the point lies inside the lumen surface."""
    mesh = phantom.mesh
    if bool(mesh.contains(np.asarray(point_mm, float)[None])[0]):
        return
    _closest, dist, _tri = mesh.nearest.on_surface(np.asarray(point_mm, float)[None])
    raise InfeasibleError(
        f"target [{point_mm[0]:.1f}, {point_mm[1]:.1f}, {point_mm[2]:.1f}] mm is outside the airway, "
        f"{float(dist[0]):.1f} mm from the nearest lumen point; give a point inside the lumen (phantom frame, mm)",
        reason="outside_airway", distance_mm=float(dist[0]))
