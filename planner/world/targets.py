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

from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError, MeshError
from planner.world.polyline import arclength, unit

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
    """Resolve ``spec`` (see module docstring) against ``phantom``; MeshError/ConfigError otherwise."""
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
        name, frac = _nearest_branch(tree, point)
        base = _point_on_branch(tree, name, frac)
        k = int(np.argmin(np.linalg.norm(base.route_points_mm - point, axis=1)))
        route = np.vstack([base.route_points_mm[: k + 1], point])
        radius = np.concatenate([base.route_radius_mm[: k + 1], [base.route_radius_mm[k]]])
        return ResolvedTarget(name=f"point({text})", branch=name, point_mm=point, direction=base.direction,
                              route_points_mm=route, route_radius_mm=radius, spec=spec)
    name, _, frac_text = text.partition("@")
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
    raise MeshError(
        f"--target {spec!r} is neither a branch nor a sidecar target of {phantom.path.name}; "
        f"branches: {', '.join(tree.names())}; or give a point X,Y,Z in mm"
    )
