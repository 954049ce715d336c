"""Refusal certificates: what a proof of "no push (or no clear final pose) at resolution r" records,
and its re-check.

A refusal of the push search (:mod:`planner.planning.seeds.push_search`) or the final-pose search
(:mod:`planner.planning.seeds.pose_search`) is a computation anyone can repeat: the certificate holds
the settings that reproduce it (the phantom and its sha256, the robot's sha256, the target, the
routes the smooth SDF was built around, the insertion and search settings) and its results (the
resolution, the bounds, the sha256 of the explored frontier and of the SDF's coefficients), sealed
by a sha256 of all of it. :func:`recheck` rebuilds the SDF, re-runs the search and says whether the
same verdict and frontier come out; a certificate whose seal does not match its content (a changed
hash or setting) is rejected before anything is run.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np

from planner.core.errors import ConfigError
from planner.core.hashing import sha256_json
from planner.model.robot import Robot
from planner.planning.seeds.pose_search import search_final_pose
from planner.planning.seeds.push_search import PushSearchSettings
from planner.problems.insertion import InsertionSettings, InsertionTarget

FORMAT = "espin.refusal/1"
KINDS = ("push", "pose")
"""What was refused: 'push' (no push, ``no_push_at_resolution``), 'pose' (no clear final pose)."""


def certificate(owner, target, kind: str, outcome, method: str = "push", clear: bool = True) -> dict:
    """The sealed certificate of a refusal by ``owner`` (an InsertionPlanner) of ``target`` (a
    ResolvedTarget): ``kind`` in :data:`KINDS`, ``outcome`` the search's Outcome / PoseOutcome,
    ``method`` the search that proved it ('push' or 'pose'), ``clear`` whether the push search
    looked for clear chains too."""
    if kind not in KINDS:
        raise ValueError(f"refusal kind {kind!r} is not one of {KINDS}")
    phantom = owner.phantom
    body = {
        "format": FORMAT,
        "kind": kind,
        "method": method,
        "clear": bool(clear),
        "phantom": {"path": str(getattr(phantom, "path", "")), "sha256": phantom.sha256},
        "robot_sha256": owner.robot.sha256,
        "target": {"name": target.name, "spec": target.spec, "point_mm": _exact(target.point_mm),
                   "direction": _exact(target.direction)},
        "routes": list(owner.route_names),
        "entry2phantom": _exact(owner.entry2phantom),
        "insertion": _plain(asdict(owner.settings)),
        "search": _plain(asdict(owner.search.settings)),
        "resolution": outcome.resolution,
        "bounds_mm": outcome.bounds_mm,
        "orientations": int(outcome.orientations),
        "frontier_sha256": outcome.frontier_sha256,
        "sdf_sha256": owner.search_sdf_sha256,
    }
    return {**body, "sha256": sha256_json(body)}


def sealed(cert: dict) -> bool:
    """Whether the certificate's seal matches its content."""
    body = {k: v for k, v in cert.items() if k != "sha256"}
    return cert.get("sha256") == sha256_json(body)


def load_certificate(path: str | Path) -> dict:
    """A refusal certificate from a file: the certificate itself, an ``espin plan --json`` error or a
    batch item file (``items/PHANTOM/TARGET.json``, its row) that holds one under ``refusal``.
    ConfigError when there is none."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"refusal certificate {path}: cannot be read ({e})") from e
    nodes = [data] + ([data.get("error"), data.get("row")] if isinstance(data, dict) else [])
    for node in nodes:
        if isinstance(node, dict):
            cert = node.get("refusal", node)
            if isinstance(cert, str):
                cert = json.loads(cert)
            if isinstance(cert, dict) and cert.get("format") == FORMAT:
                return cert
    raise ConfigError(f"{path} holds no refusal certificate ({FORMAT})")


def recheck(cert: dict, phantom, robot: Robot, build_planner) -> dict:
    """Re-run the refusal ``cert`` on ``phantom`` with ``robot``: {'ok', 'reproduced', 'findings'}.

    ``build_planner(phantom, robot, insertion settings, search settings, route names)`` returns the
    InsertionPlanner to search with (the caller resolves the route names into routes)."""
    findings = []
    if not sealed(cert):  # before anything is loaded or run
        return {"ok": False, "reproduced": False, "findings": ["the certificate's sha256 does not match its content "
                                                               "(it was changed after it was made)"]}
    if phantom.sha256 != cert["phantom"]["sha256"]:
        findings.append(f"the phantom's sha256 {phantom.sha256[:12]} is not the certificate's {cert['phantom']['sha256'][:12]}")
    if robot.sha256 != cert["robot_sha256"]:
        findings.append("the robot is not the certificate's (its sha256 differs)")
    if findings:
        return {"ok": False, "reproduced": False, "findings": findings}
    owner = build_planner(phantom, robot, _settings(InsertionSettings, cert["insertion"]),
                            _settings(PushSearchSettings, cert["search"]), cert["routes"])
    if owner.search_sdf_sha256 != cert["sdf_sha256"]:
        return {"ok": False, "reproduced": False, "findings": ["the smooth SDF rebuilt from the routes differs from the "
                                                               "certificate's"]}
    t = cert["target"]
    goal = InsertionTarget(t["name"], np.asarray(t["point_mm"], float), np.asarray(t["direction"], float))
    outcome = run_search(owner, goal, cert["method"], cert["clear"])
    if outcome.status != "refused":
        findings.append(f"the search now answers '{outcome.status}', not a refusal")
    elif outcome.frontier_sha256 != cert["frontier_sha256"]:
        findings.append("the search refuses again, but its explored frontier differs from the certificate's")
    return {"ok": not findings, "reproduced": not findings, "findings": findings,
            "resolution": outcome.resolution, "frontier_sha256": outcome.frontier_sha256, "time_s": outcome.time_s}


def run_search(owner, goal: InsertionTarget, method: str, clear: bool = True):
    """The search ``method`` ('pose' or 'push') for ``goal`` as ``owner`` runs it (the same rolls)."""
    if method not in KINDS:
        raise ConfigError(f"refusal certificate: unknown search {method!r}")
    scene = owner.search_scene(goal)
    rolls = owner.library_rolls(scene, goal)
    if method == "pose":
        return search_final_pose(owner.search, scene, goal, owner.settings.margin_mm, rolls)
    return owner.search.run(scene, goal, owner.settings.margin_mm, rolls, clear=clear)


def _settings(cls, values: dict):
    """A frozen settings object of ``cls`` from a certificate's plain values (unknown keys refused)."""
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ConfigError(f"refusal certificate: unknown {cls.__name__} fields {unknown}")
    return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items()})


def _plain(d: dict) -> dict:
    """Settings values as JSON numbers (non-finite floats as strings, tuples as lists)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, float) and not math.isfinite(v):
            v = str(v)
        out[k] = list(v) if isinstance(v, tuple) else v
    return out


def _exact(a) -> list:
    """Floats as JSON numbers that read back to the same float64 (a re-run must see the same target)."""
    return np.asarray(a, float).tolist()
