"""``espin check --refusal FILE``: re-run a refusal certificate (:mod:`planner.planning.refusal`) on
its phantom and say whether it reproduces."""

from __future__ import annotations

from pathlib import Path

from planner.core.errors import ConfigError
from planner.model.robot import Robot
from planner.planning.insertion import InsertionPlanner, routes_for
from planner.planning.refusal import load_certificate, recheck, sealed
from planner.world.phantom import load_phantom
from planner.world.targets import resolve_target


def check_refusal(path: str | Path, robot: Robot, phantom_path: str | None = None) -> dict:
    """{'ok', 'reproduced', 'findings', 'reason', ...} for the certificate in ``path`` (its phantom
    from ``phantom_path`` when it moved)."""
    cert = load_certificate(path)
    where = phantom_path or cert.get("phantom", {}).get("path", "")
    if not sealed(cert):
        return {**recheck(cert, None, robot, None), "kind": cert.get("kind")}
    if not where or not Path(where).exists():
        raise ConfigError(f"the certificate's phantom {where!r} is not there; give it with --phantom MESH")
    phantom = load_phantom(where)
    out = recheck(cert, phantom, robot, _planner_for)
    return {**out, "kind": cert["kind"], "target": cert["target"]["name"], "resolution_claimed": cert["resolution"]}


def _planner_for(phantom, robot: Robot, insertion, search, route_names) -> InsertionPlanner:
    """The InsertionPlanner whose smooth SDF covers the routes to ``route_names`` (as the planner
    that refused built it)."""
    targets = [resolve_target(phantom, name) for name in route_names if name]
    return InsertionPlanner(phantom, robot, insertion, routes=routes_for(targets) or None, search=search)
