"""``espin phantom info``: the entry, the branches and the reachable targets of an airway mesh."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from planner.cli.common import finite_float, print_json
from planner.cli.lesion_options import add_lesion_arguments, lesion_info, lesion_info_lines
from planner.core.errors import ConfigError
from planner.world.airway.locate import locate, parse_point
from planner.world.airway.naming import compare_with_ground_truth
from planner.world.airway.patient_frame import patient_frame
from planner.world.airway.plausibility import assess
from planner.world.mesh.entry import parse_entry
from planner.world.mesh.readers import formats_help
from planner.world.phantom import load_phantom

EXAMPLE = "espin phantom info phantoms/default.stl --json"


def add_arguments(p) -> None:
    p.add_argument("mesh", metavar="MESH", help=f"airway surface or label map ({formats_help()}); sidecar NAME.json optional")
    p.add_argument("--entry", metavar="X,Y,Z[:AX,AY,AZ]", default=None,
                   help="where the robot enters, mm (the centre of the trachea's end) and optionally the direction "
                        "into the trachea; overrides the detected entry and the sidecar's")
    p.add_argument("--robot-diameter-mm", type=finite_float, default=5.0, help="robot outer diameter for targets, mm (default 5)")
    p.add_argument("--max-generation", type=int, default=3, help="deepest generation offered as a target (default 3)")
    p.add_argument("--out", metavar="DIR", default=None, help="also write a figure DIR/<name>_tree.png")
    p.add_argument("--locate", metavar="X,Y,Z", action="append", default=[],
                   help="which branch holds this point (mm, the file's own frame, as a CT viewer shows it); "
                        "repeatable; write --locate=X,Y,Z when X is negative")
    p.add_argument("--json", action="store_true", help="print one JSON object (the contract)")
    add_lesion_arguments(p, plan=False)


def phantom_info(ph, robot_diameter_mm: float = 5.0, max_generation: int = 3, located=None) -> dict:
    """The contract object of ``espin phantom info --json``; ``located``: points (N, 3) mm to
    locate in the tree (the ``located`` list)."""
    tree = ph.tree
    targets = tree.suggested_targets(robot_diameter_mm=robot_diameter_mm, max_generation=max_generation)
    info = {
        "path": str(ph.path),
        "sha256": ph.sha256,
        "units": ph.units,
        "faces": int(len(ph.mesh.faces)),
        "extent_mm": np.ptp(ph.mesh.bounds, axis=0).round(3).tolist(),
        "entry": {"origin_mm": np.round(ph.entry.origin_mm, 4).tolist(), "axis": np.round(ph.entry.axis, 6).tolist(),
                  "source": ph.entry.source,
                  "radius_mm": None if ph.entry.radius_mm is None else round(float(ph.entry.radius_mm), 3)},
        "frame": patient_frame(ph).to_dict(),
        "branches": [b.summary() for b in tree.branches],
        "targets": [{k: (np.round(v, 4).tolist() if isinstance(v, (list, np.ndarray)) and k.endswith("mm") else v)
                     for k, v in t.items()} for t in targets],
        "warnings": list(ph.warnings) + list(tree.warnings),
        "plausibility": assess(tree).to_json(),
    }
    if located is not None and len(located):
        info["located"] = [x.to_dict() for x in locate(ph, located)]
    gt = (ph.sidecar or {}).get("ground_truth")
    if gt:
        sc = compare_with_ground_truth(tree, gt, max_generation=max_generation)
        info["ground_truth_score"] = {
            "missing": sc["missing"],
            "centreline_rms_mm": None if sc["centreline_rms_mm"] is None else round(sc["centreline_rms_mm"], 4),
            "centreline_max_mm": None if sc["centreline_max_mm"] is None else round(sc["centreline_max_mm"], 4),
            "max_radius_rel_err": None if sc["max_radius_rel_err"] is None else round(sc["max_radius_rel_err"], 4),
        }
    return info


def run(args) -> int:
    if args.robot_diameter_mm <= 0:
        raise ConfigError(f"--robot-diameter-mm must be positive, got {args.robot_diameter_mm}")
    points = [parse_point(t) for t in args.locate]
    ph = load_phantom(args.mesh, entry=parse_entry(args.entry) if args.entry else None)
    info = phantom_info(ph, args.robot_diameter_mm, args.max_generation, points)
    if getattr(args, "lesion", None):  # the lesion and the bronchi nearest to it
        info["lesion"] = lesion_info(ph, args.lesion)
    if args.out:
        from planner.figures.phantom import render_phantom  # matplotlib only when drawing

        info["figure"] = str(render_phantom(ph, Path(args.out) / f"{Path(args.mesh).stem}_tree.png",
                                            args.robot_diameter_mm))
    if args.json:
        print_json(info)
        return 0
    _print_text(info, args)
    return 0


def _print_text(info: dict, args) -> None:
    """The human-readable ``phantom info``."""
    e, f = info["entry"], info["frame"]
    print(f"{info['path']}  ({info['units']}, {info['faces']} faces, extent "
          f"{' x '.join(f'{v:.0f}' for v in info['extent_mm'])} mm, sha256 {info['sha256'][:12]})")
    print(f"  entry ({e['source']}): origin_mm [{', '.join(f'{v:.2f}' for v in e['origin_mm'])}], "
          f"axis [{', '.join(f'{v:.3f}' for v in e['axis'])}]")
    print(f"  patient frame {f['name']}, {f['how']}: {f['evidence']}")
    print(f"  {'branch':16s} {'parent':12s} gen  length_mm  min_radius_mm  mean_radius_mm  angle_deg  confidence")
    for b in info["branches"]:
        ang = "" if b["branching_angle_deg"] is None else f"{b['branching_angle_deg']:.1f}"
        print(f"  {b['name']:16s} {str(b['parent'] or '-'):12s} {b['generation']:3d}  {b['length_mm']:9.1f}  "
              f"{b['min_radius_mm']:13.2f}  {b['mean_radius_mm']:14.2f}  {ang:>9s}  "
              f"{b['confidence']:.2f} {b['confidence_level']}")
    names = ", ".join(t["name"] + ("" if t["confidence_level"] != "low" else " (name: low confidence)")
                      for t in info["targets"]) or "none"
    print(f"  targets for a {args.robot_diameter_mm:g} mm robot: {names}")
    print(f"  tree: {info['plausibility']['line']}")
    for x in info.get("located", []):
        where = "inside the lumen" if x["inside_lumen"] else "OUTSIDE the lumen"
        print(f"  point [{', '.join(f'{v:.2f}' for v in x['point_mm'])}] mm: in {x['branch']} (confidence "
              f"{x['confidence']:.2f} {x['confidence_level']}), {x['distance_to_centreline_mm']:.1f} mm from its "
              f"centreline (radius there {x['radius_mm']:.1f} mm), {where}")
    if "ground_truth_score" in info:
        g = info["ground_truth_score"]
        print(f"  vs the sidecar's ground truth (generation <= {args.max_generation}): missing "
              f"{', '.join(g['missing']) or 'none'}; centreline RMS {g['centreline_rms_mm']:.2f} mm "
              f"(max {g['centreline_max_mm']:.2f}); mean radii within {100 * g['max_radius_rel_err']:.1f} %")
    if "lesion" in info:
        print("\n".join(lesion_info_lines(info["lesion"])))
    for w in info["warnings"]:
        print(f"  warning: {w}")
    if info.get("figure"):
        print(f"  figure: {info['figure']}")
