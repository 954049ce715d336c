"""``espin phantom generate``: seeded procedural bronchus phantoms (mesh + sidecar NAME.json)."""

from __future__ import annotations

import re
import sys
from pathlib import Path

from planner.cli.common import finite_float, print_json
from planner.core.errors import ConfigError
from planner.core.out_folder import check_writable
from planner.world.generator.generator import generate_phantom, slicer_export_mesh, write_phantom

EXAMPLE = "espin phantom generate --seed 1..6 --out cohort/"


def add_arguments(p) -> None:
    p.add_argument("--seed", required=True, help="a seed N, or a range A..B (inclusive) writing one file each")
    p.add_argument("--generations", type=int, default=3, help="deepest generation meshed, 0-7 (default 3: segmental)")
    p.add_argument("--pitch-mm", type=finite_float, default=None, help="marching-cubes grid spacing, mm (default 0.9)")
    p.add_argument("--variation", type=finite_float, default=1.0, help="scale of the anatomical variation, 0-3 (default 1)")
    p.add_argument("--anatomy", choices=("weibel", "calibrated"), default="weibel",
                   help="weibel: published morphometry (the paper-like teaching phantom, default); calibrated: "
                        "generations 0-3 drawn from medians and spreads measured on six patient CT trees "
                        "(planner/data/generator_anatomy.toml; the shipped cohort bronchus_s002..s008)")
    p.add_argument("--slicer-like", action="store_true",
                   help="a realistic 3D Slicer-style export instead: 6 generations, long trachea, LPS scanner "
                        "offset, ~75k faces (for benchmarks and batch tests; --generations/--pitch-mm ignored)")
    p.add_argument("--out", required=True, metavar="PATH",
                   help="PATH.stl (.obj/.ply/.off) for one seed, or a folder (files bronchus_sNNN.stl)")
    p.add_argument("--force", action="store_true", help="replace meshes and sidecars that already exist")
    p.add_argument("--json", action="store_true", help="print one JSON object listing the files written")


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


def _check_outputs(outs: list[Path], force: bool) -> None:
    """ConfigError before any work when a file cannot be written, or (without ``force``) when a
    mesh or its sidecar NAME.json is there already."""
    for out in outs[:1] + outs[-1:]:  # the same folder for every seed: its first and last names
        check_writable(out, "--out")
    if force:
        return
    there = [p for out in outs for p in (out, out.with_suffix(".json")) if p.exists()]
    if there:
        more = f" and {len(there) - 1} more" if len(there) > 1 else ""
        raise ConfigError(f"--out: {there[0]}{more} exists already; give --force to replace it, or another --out")


def run(args) -> int:
    seeds = parse_seeds(args.seed)
    outs = _targets_for(Path(args.out), seeds)
    _check_outputs(outs, args.force)
    kw = {}
    if args.pitch_mm is not None:
        kw["pitch_mm"] = args.pitch_mm
    written = []
    for seed, out in zip(seeds, outs):
        try:
            if args.slicer_like:
                mesh, side = slicer_export_mesh(seed)
            else:
                mesh, side = generate_phantom(seed, args.generations, variation=args.variation, anatomy=args.anatomy, **kw)
        except ConfigError as e:
            raise ConfigError(f"{e}; see espin phantom generate --help") from None
        cmd = f"espin phantom generate --seed {seed} " + (
            "--slicer-like" if args.slicer_like else f"--generations {args.generations}"
            + (f" --pitch-mm {args.pitch_mm:g}" if args.pitch_mm is not None else "")
            + (f" --variation {args.variation:g}" if args.variation != 1.0 else "")
            + (f" --anatomy {args.anatomy}" if args.anatomy != "weibel" else "")) + f" --out {out}"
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
