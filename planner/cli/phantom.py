"""``espin phantom generate|info``: make bronchus phantoms, look at any airway mesh."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import numpy as np

from planner.cli.common import add_command, print_json
from planner.core.errors import ConfigError


def register(sub) -> None:
    p = sub.add_parser("phantom", help="generate bronchus phantoms; inspect an airway mesh (entry, branches, targets)",
                       description="Generate procedural bronchus phantoms or inspect an airway mesh.")
    psub = p.add_subparsers(dest="phantom_command", metavar="PHANTOM_COMMAND", required=True)

    g = add_command(psub, "generate", "write seeded bronchus phantom(s) (mesh + sidecar NAME.json)",
                    "espin phantom generate --seed 1..6 --out cohort/")
    g.add_argument("--seed", required=True, help="a seed N, or a range A..B (inclusive) writing one file each")
    g.add_argument("--generations", type=int, default=3, help="deepest generation meshed, 0-7 (default 3: segmental)")
    g.add_argument("--pitch-mm", type=float, default=None, help="marching-cubes grid spacing, mm (default 0.9)")
    g.add_argument("--variation", type=float, default=1.0, help="scale of the anatomical variation, 0-3 (default 1)")
    g.add_argument("--slicer-like", action="store_true",
                   help="a realistic 3D Slicer-style export instead: 6 generations, long trachea, LPS scanner "
                        "offset, ~75k faces (for benchmarks and batch tests; --generations/--pitch-mm ignored)")
    g.add_argument("--out", required=True, metavar="PATH",
                   help="PATH.stl (.obj/.ply/.off) for one seed, or a folder (files bronchus_sNNN.stl)")
    g.add_argument("--json", action="store_true", help="print one JSON object listing the files written")
    g.set_defaults(func=run_generate)

    i = add_command(psub, "info", "entry, branches and reachable targets of an airway mesh",
                    "espin phantom info phantoms/default.stl --json")
    i.add_argument("mesh", metavar="MESH", help="STL/OBJ/PLY/OFF/VTK/VTP airway surface (sidecar NAME.json optional)")
    i.add_argument("--robot-diameter-mm", type=float, default=5.0, help="robot outer diameter for targets, mm (default 5)")
    i.add_argument("--max-generation", type=int, default=3, help="deepest generation offered as a target (default 3)")
    i.add_argument("--out", metavar="DIR", default=None, help="also write a figure DIR/<name>_tree.png")
    i.add_argument("--json", action="store_true", help="print one JSON object (the contract)")
    i.set_defaults(func=run_info)


def parse_seeds(text: str) -> list[int]:
    """'7' -> [7]; '1..6' -> [1, ..., 6]. ConfigError for anything else."""
    m = re.fullmatch(r"\s*(\d+)\s*(?:\.\.\s*(\d+)\s*)?", text)
    if not m:
        raise ConfigError(f"--seed must be a non-negative integer N or a range A..B, got {text!r}")
    a = int(m.group(1))
    b = int(m.group(2)) if m.group(2) is not None else a
    if b < a:
        raise ConfigError(f"--seed range {text!r} is empty; write the smaller seed first (e.g. 1..6)")
    if b - a >= 10_000:
        raise ConfigError(f"--seed range {text!r} has {b - a + 1} seeds; at most 10000 at once")
    return list(range(a, b + 1))


def _targets_for(mesh_path: Path, seeds: list[int]) -> list[Path]:
    suffixes = {".stl", ".obj", ".ply", ".off"}
    if len(seeds) == 1 and mesh_path.suffix.lower() in suffixes:
        return [mesh_path]
    if mesh_path.suffix.lower() in suffixes:
        raise ConfigError(f"--out {mesh_path} is a file but --seed gives {len(seeds)} seeds; give a folder")
    return [mesh_path / f"bronchus_s{s:03d}.stl" for s in seeds]


def run_generate(args) -> int:
    from planner.world.generator import generate_phantom, slicer_export_mesh, write_phantom

    seeds = parse_seeds(args.seed)
    outs = _targets_for(Path(args.out), seeds)
    kw = {}
    if args.pitch_mm is not None:
        kw["pitch_mm"] = args.pitch_mm
    written = []
    for seed, out in zip(seeds, outs):
        try:
            if args.slicer_like:
                mesh, side = slicer_export_mesh(seed)
            else:
                mesh, side = generate_phantom(seed, args.generations, variation=args.variation, **kw)
        except ValueError as e:
            raise ConfigError(f"{e}; see espin phantom generate --help") from e
        cmd = f"espin phantom generate --seed {seed} " + (
            "--slicer-like" if args.slicer_like else f"--generations {args.generations}"
            + (f" --pitch-mm {args.pitch_mm:g}" if args.pitch_mm is not None else "")
            + (f" --variation {args.variation:g}" if args.variation != 1.0 else "")) + f" --out {out}"
        side["provenance"]["command"] = cmd
        mp, jp = write_phantom(out, mesh, side)
        written.append({"seed": seed, "mesh": str(mp), "sidecar": str(jp), "faces": int(len(mesh.faces)),
                        "bytes": mp.stat().st_size})
        if not args.json:
            print(f"{mp}  seed {seed}, {len(mesh.faces)} faces, {mp.stat().st_size / 1e6:.2f} MB "
                  f"(+ {jp.name})", file=sys.stderr if len(seeds) > 1 else sys.stdout, flush=True)
    if args.json:
        print_json({"written": written})
    return 0


def phantom_info(ph, robot_diameter_mm: float = 5.0, max_generation: int = 3) -> dict:
    """The contract object of ``espin phantom info --json``."""
    tree = ph.tree
    targets = tree.suggested_targets(robot_diameter_mm=robot_diameter_mm, max_generation=max_generation)
    info = {
        "path": str(ph.path),
        "sha256": ph.sha256,
        "units": ph.units,
        "faces": int(len(ph.mesh.faces)),
        "extent_mm": np.ptp(ph.mesh.bounds, axis=0).round(3).tolist(),
        "entry": {"origin_mm": np.round(ph.entry.origin_mm, 4).tolist(), "axis": np.round(ph.entry.axis, 6).tolist(),
                  "source": ph.entry.source},
        "branches": [b.summary() for b in tree.branches],
        "targets": [{k: (np.round(v, 4).tolist() if isinstance(v, (list, np.ndarray)) and k.endswith("mm") else v)
                     for k, v in t.items()} for t in targets],
        "warnings": list(ph.warnings) + list(tree.warnings),
    }
    gt = (ph.sidecar or {}).get("ground_truth")
    if gt:
        from planner.world.naming import compare_with_ground_truth

        sc = compare_with_ground_truth(tree, gt, max_generation=max_generation)
        info["ground_truth_score"] = {
            "missing": sc["missing"],
            "centreline_rms_mm": None if sc["centreline_rms_mm"] is None else round(sc["centreline_rms_mm"], 4),
            "centreline_max_mm": None if sc["centreline_max_mm"] is None else round(sc["centreline_max_mm"], 4),
            "max_radius_rel_err": None if sc["max_radius_rel_err"] is None else round(sc["max_radius_rel_err"], 4),
        }
    return info


def run_info(args) -> int:
    from planner.world.phantom import load_phantom

    if args.robot_diameter_mm <= 0:
        raise ConfigError(f"--robot-diameter-mm must be positive, got {args.robot_diameter_mm}")
    ph = load_phantom(args.mesh)
    info = phantom_info(ph, args.robot_diameter_mm, args.max_generation)
    fig = None
    if args.out:
        from planner.figures.phantom import render_phantom

        fig = render_phantom(ph, Path(args.out) / f"{Path(args.mesh).stem}_tree.png", args.robot_diameter_mm)
        info["figure"] = str(fig)
    if args.json:
        print_json(info)
        return 0
    e = info["entry"]
    print(f"{info['path']}  ({info['units']}, {info['faces']} faces, extent "
          f"{' x '.join(f'{v:.0f}' for v in info['extent_mm'])} mm, sha256 {info['sha256'][:12]})")
    print(f"  entry ({e['source']}): origin_mm [{', '.join(f'{v:.2f}' for v in e['origin_mm'])}], "
          f"axis [{', '.join(f'{v:.3f}' for v in e['axis'])}]")
    print(f"  {'branch':16s} {'parent':12s} gen  length_mm  min_radius_mm  mean_radius_mm  angle_deg")
    for b in info["branches"]:
        ang = "" if b["branching_angle_deg"] is None else f"{b['branching_angle_deg']:.1f}"
        print(f"  {b['name']:16s} {str(b['parent'] or '-'):12s} {b['generation']:3d}  {b['length_mm']:9.1f}  "
              f"{b['min_radius_mm']:13.2f}  {b['mean_radius_mm']:14.2f}  {ang:>9s}")
    names = ", ".join(t["name"] for t in info["targets"]) or "none"
    print(f"  targets for a {args.robot_diameter_mm:g} mm robot: {names}")
    if "ground_truth_score" in info:
        g = info["ground_truth_score"]
        print(f"  vs the sidecar's ground truth (generation <= {args.max_generation}): missing "
              f"{', '.join(g['missing']) or 'none'}; centreline RMS {g['centreline_rms_mm']:.2f} mm "
              f"(max {g['centreline_max_mm']:.2f}); mean radii within {100 * g['max_radius_rel_err']:.1f} %")
    for w in info["warnings"]:
        print(f"  warning: {w}")
    if fig:
        print(f"  figure: {fig}")
    return 0
