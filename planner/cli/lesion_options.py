"""The lesion options of ``espin plan`` and ``espin phantom info``, and the lines they print.

``--lesion FILE|X,Y,Z``: a label map (NIfTI, NRRD) or a mesh of the lesion in the airway's world
frame, or a point in mm (``--lesion=X,Y,Z`` when X is negative). ``espin plan`` then plans to
the bronchus that ends closest to it (:mod:`planner.planning.lesion_route`) instead of
``--target``.
"""

from __future__ import annotations

import numpy as np

from planner.core.errors import ConfigError
from planner.planning.lesion_route import (
    LesionPlan,
    LesionRouteSettings,
    closest_wall,
    rank_bronchi,
)
from planner.world.lesion import Lesion, read_lesion


def add_lesion_arguments(p, plan: bool = True) -> None:
    """``--lesion`` (and for ``plan`` the route's settings) on parser ``p``."""
    p.add_argument("--lesion", metavar="FILE|X,Y,Z", default=None,
                   help="a lesion: label map (NIfTI, NRRD) or mesh in the airway's frame, or a point in mm "
                        "(--lesion=X,Y,Z when X is negative)" + ("; plans to the bronchus that ends closest to it "
                                                                 "instead of --target" if plan else ""))
    if plan:
        d = LesionRouteSettings()
        p.add_argument("--lesion-within-mm", metavar="MM", type=float, default=d.reached_within_mm,
                       help=f"refuse a plan whose needle stays farther than MM from the lesion (default {d.reached_within_mm:g})")
        p.add_argument("--lesion-candidates", metavar="N", type=int, default=d.candidates,
                       help=f"plan to at most the N bronchi closest to the lesion, stopping at the first certified (default {d.candidates})")


def route_settings_from_args(args) -> LesionRouteSettings:
    """The route's settings from ``espin plan``'s options."""
    if getattr(args, "target", None):
        raise ConfigError("--lesion plans to the bronchus closest to the lesion: drop --target, or drop --lesion")
    return LesionRouteSettings(candidates=args.lesion_candidates, reached_within_mm=args.lesion_within_mm)


def lesion_lines(lesion: Lesion) -> list[str]:
    """The lesion's size and position, one line."""
    c = lesion.centre_mm
    size = "a point" if lesion.kind == "point" else f"{lesion.diameter_mm:.1f} mm across ({lesion.volume_mm3:.0f} mm³, {lesion.kind})"
    return [f"  lesion: {size} at [{c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}] mm"]


def route_lines(lp: LesionPlan) -> list[str]:
    """What ``espin plan --lesion`` prints about the route (after the plan's own lines)."""
    d = lp.to_dict()
    near = lp.bronchi[0]
    lines = lesion_lines(lp.lesion)
    lines.append(f"  nearest bronchus {near.name}, {near.distance_mm:.1f} mm from the lesion through tissue; "
                 f"the closest airway wall {lp.closest_wall_distance_mm:.1f} mm")
    lines.append(f"  chosen bronchus {lp.chosen.target.branch}: needle {d['needle_distance_mm']:.1f} mm from the lesion, "
                 f"facing a wall {lp.chosen.wall_thickness_mm:.1f} mm thick to it")
    if "landing" in d:
        g = d["landing"]
        c = g["centre_mm"]
        lines.append(f"  the jet lands on a {g['a_mm']:.2g} x {g['b_mm']:.2g} mm wall patch at [{c[0]:.1f}, {c[1]:.1f}, "
                     f"{c[2]:.1f}] mm, {g['lesion_distance_mm']:.1f} mm from the lesion")
    for t in d["tried"]:
        lines.append(f"  tried first: {t['bronchus']} ({t['reason']})")
    return lines


def lesion_info(phantom, spec: str, n_bronchi: int = 5) -> dict:
    """The ``lesion`` object of ``espin phantom info --lesion``: the lesion, the airway wall closest
    to it, and the ``n_bronchi`` bronchi whose lumen comes closest (no planning)."""
    lesion = read_lesion(spec, phantom)
    wall, dist = closest_wall(phantom, lesion)
    bronchi = rank_bronchi(phantom, lesion)[:n_bronchi]
    return {**lesion.to_dict(), "closest_wall_mm": np.round(wall, 3).tolist(), "closest_wall_distance_mm": round(dist, 3),
            "nearest_bronchi": [{"name": b.name, "distance_mm": round(b.distance_mm, 3)} for b in bronchi],
            "notes": list(lesion.notes)}


def lesion_info_lines(d: dict) -> list[str]:
    """What ``espin phantom info --lesion`` prints about it."""
    c = d["centre_mm"]
    size = "a point" if d["kind"] == "point" else f"{d['diameter_mm']:.1f} mm across ({d['volume_mm3']:.0f} mm³, {d['kind']})"
    near = ", ".join(f"{b['name']} {b['distance_mm']:.1f} mm" for b in d["nearest_bronchi"])
    return [f"  lesion: {size} at [{c[0]:.1f}, {c[1]:.1f}, {c[2]:.1f}] mm; the airway wall "
            f"{d['closest_wall_distance_mm']:.1f} mm from it through tissue",
            f"  nearest bronchi: {near}"]
