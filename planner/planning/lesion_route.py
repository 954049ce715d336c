"""A lesion to a certified plan: the bronchus that ends closest to it, the needle aimed at the
wall facing it, the jet swept over that wall.

    rank_bronchi     every branch by how close its lumen comes to the lesion (through tissue)
    candidates       per branch, the deepest point of its route the robot fits that is closest to
                     the lesion; the needle aimed at the wall point facing the lesion from there
    plan_lesion      the candidates in order of needle-to-lesion distance, each planned by the one
                     pipeline (:class:`planner.planning.pipeline.PhantomPlanner`), stopping at the
                     first certified plan (at most ``LesionRouteSettings.candidates`` tried)

The needle-to-lesion distance is measured from the planned needle tip to the lesion's boundary;
the wall thickness crossed is the distance from the wall point the needle faces to the lesion.
When the closest candidates are all refused, the trachea's point closest to the lesion is tried
last, so that a refusal can name a bronchus the robot reaches and how far it stays. A
plan whose needle stays farther than ``reached_within_mm`` from the lesion is refused
(InfeasibleError 'lesion_out_of_reach'), naming the bronchus it reached and the distance; when no
candidate is certified the refusal (``lesion_unreachable``) names each one tried and why.
Millimetres in the phantom frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from planner.core.errors import CertificationError, ConfigError, InfeasibleError
from planner.model.deposition import DepositionModel
from planner.model.robot import Robot
from planner.planning.pipeline import PhantomPlan, PhantomPlanner, PlanSettings
from planner.world.geometry.polyline import unit
from planner.world.lesion import Lesion
from planner.world.targets import ResolvedTarget


@dataclass(frozen=True)
class LesionRouteSettings:
    """How a lesion is planned to."""

    candidates: int = 6
    """At most this many bronchi are planned to, in order of needle-to-lesion distance (each costs a plan)."""
    reached_within_mm: float = 50.0
    """A plan whose needle tip stays farther than this from the lesion is refused, mm (how far a
    tool through the wall may go is the clinician's call: set it with --lesion-within-mm)."""
    fit_clearance_mm: float = 0.5
    """The robot goes only where the lumen's radius exceeds its own by this much, mm."""

    turn_share: float = 0.8
    """The needle is aimed at the lesion at most this share of the robot's two bend limits off the
    route's direction (a needle turned further than the sections bend faces no wall it can reach)."""

    def __post_init__(self):
        if not 0.0 <= self.turn_share <= 1.0:
            raise ConfigError(f"turn_share must be in [0, 1], got {self.turn_share!r}")
        if not (isinstance(self.candidates, int) and 1 <= self.candidates <= 50):
            raise ConfigError(f"lesion candidates must be an integer in 1..50, got {self.candidates!r}")
        if not (math.isfinite(self.reached_within_mm) and self.reached_within_mm > 0):
            raise ConfigError(f"--lesion-within-mm must be a positive number (mm), got {self.reached_within_mm!r}")
        if not (math.isfinite(self.fit_clearance_mm) and self.fit_clearance_mm >= 0):
            raise ConfigError(f"fit_clearance_mm must be >= 0, got {self.fit_clearance_mm!r}")


@dataclass(frozen=True)
class Bronchus:
    """A branch and how close its lumen comes to the lesion."""

    name: str
    distance_mm: float
    """Least distance from the branch's lumen (centreline less radius) to the lesion, mm (0: touching or inside)."""
    point_mm: np.ndarray
    """(3,) its centreline point closest to the lesion."""


@dataclass(frozen=True)
class Candidate:
    """A goal the robot fits, in one bronchus, with the needle aimed at the wall facing the lesion."""

    target: ResolvedTarget
    """The goal as the pipeline takes it (its ``patch`` is the facing wall point and normal)."""
    needle_distance_mm: float
    """Goal (needle tip) to the lesion, mm."""
    wall_mm: np.ndarray
    """(3,) the wall point the needle faces (towards the lesion)."""
    wall_thickness_mm: float
    """That wall point to the lesion through tissue, mm (0 when the lesion is there)."""
    standoff_mm: float
    """Goal to the facing wall point: the jet's flight, mm."""


@dataclass
class LesionPlan:
    """The lesion planned to: the route, the plan, and what the user reads."""

    lesion: Lesion
    bronchi: list
    """Every :class:`Bronchus`, nearest first."""
    closest_wall_mm: np.ndarray
    """(3,) the point of the whole airway wall closest to the lesion."""
    closest_wall_distance_mm: float
    """Its distance to the lesion through tissue, mm (0: the lesion touches or is inside the lumen)."""
    chosen: Candidate
    done: PhantomPlan
    tried: list = field(default_factory=list)
    """[(candidate, error)] of the candidates refused before the chosen one."""

    @property
    def needle_tip_mm(self) -> np.ndarray:
        """(3,) the planned needle tip at the end of the insertion."""
        return np.asarray(self.done.insertion.segment.knots["tip_mm"][-1], float)

    @property
    def needle_distance_mm(self) -> float:
        """Planned needle tip to the lesion, mm."""
        return float(self.lesion.distance_mm(self.needle_tip_mm[None])[0])

    def to_dict(self) -> dict:
        """The ``lesion`` object of ``--json`` and summary.json."""
        c, near = self.chosen, self.bronchi[0]
        d = {**self.lesion.to_dict(), "nearest_bronchus": near.name, "nearest_bronchus_distance_mm": round(near.distance_mm, 3),
             "closest_wall_mm": np.round(self.closest_wall_mm, 3).tolist(),
             "closest_wall_distance_mm": round(self.closest_wall_distance_mm, 3),
             "bronchus": c.target.branch, "needle_tip_mm": np.round(self.needle_tip_mm, 3).tolist(),
             "needle_distance_mm": round(self.needle_distance_mm, 3), "facing_wall_mm": np.round(c.wall_mm, 3).tolist(),
             "wall_thickness_mm": round(c.wall_thickness_mm, 3),
             "tried": [{"bronchus": t.target.branch, "reason": getattr(e, "reason", "certification"), "message": str(e)}
                       for t, e in self.tried]}
        p = self.done.patch
        if p is not None:
            centre = np.asarray(p.centre_mm, float)
            d["landing"] = {"centre_mm": np.round(centre, 3).tolist(), "a_mm": p.a_mm, "b_mm": p.b_mm,
                            "lesion_distance_mm": round(float(self.lesion.distance_mm(centre[None])[0]), 3)}
        return d


def rank_bronchi(phantom, lesion: Lesion) -> list[Bronchus]:
    """Every branch of ``phantom.tree`` by the least distance from its lumen to the lesion, nearest first."""
    out = []
    for b in phantom.tree.branches:
        d = lesion.distance_mm(b.points_mm) - np.asarray(b.radius_mm, float)
        i = int(np.argmin(d))
        out.append(Bronchus(b.name, float(max(d[i], 0.0)), np.asarray(b.points_mm[i], float)))
    return sorted(out, key=lambda x: x.distance_mm)


def closest_wall(phantom, lesion: Lesion) -> tuple[np.ndarray, float]:
    """(point (3,), distance mm) of the airway wall closest to the lesion; distance 0 when the
    lesion reaches into the lumen."""
    pts = np.asarray(lesion.boundary_mm, float)
    d, _ = phantom.wall.vertex_tree.query(pts)
    near = np.argsort(d)[: min(len(d), 32)]  # the vertex distance is within a vertex spacing of the true one
    q, dist, _ = phantom.mesh.nearest.on_surface(pts[near])
    k = int(np.argmin(dist))
    # a lesion reaching into the lumen has its points nearest the wall, or its centre, inside it
    if phantom.mesh.contains(np.vstack([pts[near], lesion.centre_mm])).any():
        return q[k], 0.0
    return np.asarray(q[k], float), float(max(dist[k] - lesion.pad_mm, 0.0))


def _branch_of(tree, point: np.ndarray, names: list[str]) -> str:
    """Which of ``names`` (a route's branches) holds ``point`` (by the nearest centreline point)."""
    return min(names, key=lambda n: float(np.min(np.linalg.norm(tree.branch(n).points_mm - point, axis=1))))


def _aim(route_mm: np.ndarray, k: int, towards: np.ndarray, max_turn_rad: float) -> np.ndarray:
    """(3,) unit needle direction at route point ``k``: ``towards`` (unit), turned back towards the
    route's own direction there so that it is at most ``max_turn_rad`` from it."""
    ahead = unit(route_mm[min(k + 1, len(route_mm) - 1)] - route_mm[max(k - 1, 0)])
    angle = math.acos(float(np.clip(ahead @ towards, -1.0, 1.0)))
    if angle <= max_turn_rad or not np.any(ahead):
        return towards
    side = unit(towards - ahead * (ahead @ towards))
    if not np.any(side):
        return ahead
    return math.cos(max_turn_rad) * ahead + math.sin(max_turn_rad) * side


def _candidate(phantom, lesion: Lesion, name: str, fit_mm: float, max_turn_rad: float) -> Candidate | None:
    """The goal on the route to branch ``name`` that the robot fits (radius >= ``fit_mm`` all the
    way) closest to the lesion, the needle aimed at the lesion as far as the robot turns
    (``max_turn_rad`` off the route) and the wall point it faces; None when the robot fits none of it."""
    tree = phantom.tree
    pts, rad = tree.path_to(name)
    narrow = np.flatnonzero(np.asarray(rad, float)[1:] < fit_mm)
    end = len(pts) if not len(narrow) else int(narrow[0]) + 1
    if end < 2:
        return None
    d = lesion.distance_mm(pts[:end])
    k = int(np.argmin(d))
    goal = np.asarray(pts[k], float)
    aim = _aim(pts, k, unit(lesion.nearest_mm(goal[None])[0] - goal), max_turn_rad)
    hit = phantom.wall.ray(goal, aim)
    if hit is None:
        return None
    wall, normal = np.asarray(hit[0], float), np.asarray(hit[1], float)
    branch = _branch_of(tree, goal, [b.name for b in tree.ancestors(name)])
    target = ResolvedTarget(name=f"lesion via {branch}", branch=branch, point_mm=goal, direction=aim,
                            route_points_mm=np.asarray(pts[: k + 1], float), route_radius_mm=np.asarray(rad[: k + 1], float),
                            spec=lesion.spec, patch={"point_mm": wall, "normal": normal})
    return Candidate(target, float(d[k]), wall, float(lesion.distance_mm(wall[None])[0]),
                     float(np.linalg.norm(wall - goal)))


def candidates(phantom, robot: Robot, lesion: Lesion, bronchi: list[Bronchus], margin_mm: float,
               settings: LesionRouteSettings = LesionRouteSettings()) -> list[Candidate]:
    """Distinct goals the robot fits, one per branch at most (a branch it cannot enter gives the
    point of its route closest to the lesion before it), by needle-to-lesion distance."""
    fit = robot.radius_mm + max(margin_mm, 0.0) + settings.fit_clearance_mm
    out: list[Candidate] = []
    for b in bronchi:
        c = _candidate(phantom, lesion, b.name, fit, settings.turn_share * float(sum(robot.bend_limits_rad)))
        if c is None or any(np.linalg.norm(c.target.point_mm - o.target.point_mm) < 1.0 for o in out):
            continue
        out.append(c)
    return sorted(out, key=lambda c: c.needle_distance_mm)


def spot_radius_mm(standoff_mm: float, model: DepositionModel = DepositionModel()) -> float:
    """Radius of the jet's spot (2 sigma, 86 % of the deposit) after a flight of ``standoff_mm``, mm."""
    return 2.0 * float(model.sigma_mm(standoff_mm))


def patch_settings(settings: PlanSettings, standoff_mm: float) -> PlanSettings:
    """``settings`` with the swept patch at least the jet's spot at ``standoff_mm``."""
    r = spot_radius_mm(standoff_mm)
    return replace(settings, patch_a_mm=max(settings.patch_a_mm, r), patch_b_mm=max(settings.patch_b_mm, r))


def plan_lesion(phantom, robot: Robot, settings: PlanSettings, lesion: Lesion,
                route: LesionRouteSettings = LesionRouteSettings(), display_path: str = "") -> tuple[LesionPlan, PhantomPlanner]:
    """The certified plan to the bronchus that ends closest to ``lesion`` (see the module
    docstring), and the prepared planner. InfeasibleError 'lesion_unreachable' or
    'lesion_out_of_reach' (one line, naming the bronchi) when there is none within reach."""
    bronchi = rank_bronchi(phantom, lesion)
    wall_pt, wall_d = closest_wall(phantom, lesion)
    ranked = candidates(phantom, robot, lesion, bronchi, settings.insertion.margin_mm, route)
    cands = ranked[: route.candidates]
    # the last resort when the closest ones are all refused: the trachea's point closest to the
    # lesion, which the robot nearly always reaches, so the refusal can name a reachable bronchus
    root = next((c for c in ranked if phantom.tree.branch(c.target.branch).parent is None), None)
    if root is not None and root not in cands:
        cands.append(root)
    near = bronchi[0]
    if not cands:
        raise InfeasibleError(f"the robot ({robot.outer_diameter_mm:g} mm) fits no bronchus on the way to the lesion; "
                              f"the nearest is {near.name}, {near.distance_mm:.1f} mm from it", reason="lesion_unreachable",
                              bronchus=near.name, distance_mm=near.distance_mm)
    prepared = PhantomPlanner(phantom, robot, settings, [c.target for c in cands], display_path)
    tried = []
    for c in cands:
        prepared.settings = patch_settings(settings, c.standoff_mm)  # the patch holds this candidate's jet spot
        try:
            done = prepared.plan(c.target)
        except (InfeasibleError, CertificationError) as e:
            tried.append((c, e))
            continue
        result = LesionPlan(lesion, bronchi, wall_pt, wall_d, c, done, tried)
        check_reached(result, route)
        return result, prepared
    listed = "; ".join(f"{c.target.branch} ({c.needle_distance_mm:.1f} mm): {getattr(e, 'reason', 'certification')}"
                       for c, e in tried)
    raise InfeasibleError(f"no route to the lesion: the {len(tried)} closest bronchi the robot fits were refused "
                          f"({listed}); the nearest bronchus is {near.name}, {near.distance_mm:.1f} mm from the lesion",
                          reason="lesion_unreachable", bronchus=cands[0].target.branch,
                          distance_mm=cands[0].needle_distance_mm)


def check_reached(result: LesionPlan, route: LesionRouteSettings) -> None:
    """InfeasibleError 'lesion_out_of_reach' when the certified plan leaves the needle farther
    than ``route.reached_within_mm`` from the lesion."""
    d, near = result.needle_distance_mm, result.bronchi[0]
    if d <= route.reached_within_mm:
        return
    raise InfeasibleError(
        f"no bronchus near the lesion is reachable (nearest: {near.name}, {near.distance_mm:.1f} mm from it); the "
        f"closest reachable is {result.chosen.target.branch}, which leaves the needle {d:.1f} mm from the lesion "
        f"(more than --lesion-within-mm {route.reached_within_mm:g})", reason="lesion_out_of_reach",
        bronchus=result.chosen.target.branch, distance_mm=d, nearest_bronchus=near.name)
