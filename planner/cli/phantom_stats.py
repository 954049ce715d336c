"""``espin phantom stats``: morphometry of airway trees (angles, lengths, diameters per main,
lobar and segmental bronchus; trachea shape and straight-tube reach per tree), as tables and
distribution figures, beside a real cohort (the realism table) and as the generator's
calibration."""

from __future__ import annotations

import time
from pathlib import Path

from planner.cli.common import finite_float, print_json
from planner.core.atomic import atomic_write_text
from planner.core.errors import ConfigError
from planner.figures.morphometry import draw_morphometry
from planner.world.generator.calibration import fit_anatomy, write_anatomy
from planner.world.mesh.readers import formats_help, is_mesh_file
from planner.world.morphometry import BRANCH_COLUMNS, TREE_COLUMNS, MorphometrySettings, measure
from planner.world.phantom import load_phantom
from planner.world.realism import (
    features,
    lobar_angles_in_range,
    markdown,
    read_csv,
    realism_table,
    spread,
    values,
    write_csv,
)

EXAMPLE = ("espin phantom stats $ESPIN_REAL_DATA/med-mpd-lidc/*/bronchialTree.nii.gz "
           "$ESPIN_REAL_DATA/lidc-idri-0066/airway_label.nii.gz --name real --out results/morphometry\n"
           "  espin phantom stats phantoms/bronchus_s00*.stl --name calibrated --real results/morphometry/real.csv "
           "--before results/morphometry/before.csv --out results/morphometry")


def add_arguments(p) -> None:
    p.add_argument("paths", metavar="PATH", nargs="+",
                   help=f"airway meshes or label maps ({formats_help()}), folders of them, or a NAME.csv a previous "
                        "run wrote (read back instead of measured)")
    p.add_argument("--name", default="cohort", help="the cohort's name: the files NAME.csv, NAME_trees.csv (default cohort)")
    p.add_argument("--out", metavar="DIR", default="results/phantom_stats", help="where the tables and figures go")
    p.add_argument("--real", metavar="CSV", default=None,
                   help="a real cohort's NAME.csv (its NAME_trees.csv beside it): also write realism.csv and .md, this cohort "
                        "against it, median, quartiles, range and the Kolmogorov-Smirnov statistic per feature")
    p.add_argument("--before", metavar="CSV", default=None,
                   help="with --real: an earlier cohort's NAME.csv shown beside this one (e.g. before calibration)")
    p.add_argument("--calibrate", metavar="OUT.toml", default=None,
                   help="fit the generator's calibrated anatomy to these trees and write it (planner/data/"
                        "generator_anatomy.toml is the shipped one)")
    p.add_argument("--tube-diameter-mm", type=finite_float, default=5.0,
                   help="the straight rigid tube whose reach down the trachea is measured, mm (default 5)")
    p.add_argument("--tilt-deg", type=finite_float, default=10.0,
                   help="the tilted reach: deepest within this angle of the entry axis, deg (default 10)")
    p.add_argument("--json", action="store_true", help="print one JSON object: trees, branches, summary, realism")


def mesh_paths(paths: list[str]) -> list[Path]:
    """The files named, folders expanded to the mesh files in them (not recursive), in order."""
    out = []
    for t in paths:
        p = Path(t)
        if p.is_dir():
            out += sorted(f for f in p.iterdir() if f.is_file() and is_mesh_file(f))
        elif p.is_file():
            out.append(p)
        else:
            raise ConfigError(f"no file or folder {t}: give airway meshes, label maps or folders of them")
    if not out:
        raise ConfigError(f"no airway meshes in {' '.join(paths)}: give files of the formats {formats_help()}")
    return out


def labels(files: list[Path]) -> list[str]:
    """A short name per file: its stem, or folder/stem when stems repeat (patientN/bronchialTree)."""
    stems = [f.name.split(".")[0] for f in files]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{f.parent.name}/{s}" for f, s in zip(files, stems)]


def measured(files: list[Path], s: MorphometrySettings) -> tuple[list, list, float]:
    """(branch rows, tree rows, wall time s) of the trees in ``files`` (CSV tables read back)."""
    t0 = time.perf_counter()
    branches, trees = [], []
    tables = [f for f in files if f.suffix.lower() == ".csv"]
    meshes = [f for f in files if f.suffix.lower() != ".csv"]
    for t in tables:
        branches += read_csv(t)
        trees += read_csv(t.with_name(t.stem + "_trees.csv"))
    for f, label in zip(meshes, labels(meshes)):
        rows, tree = measure(load_phantom(f), s, label)
        branches += rows
        trees.append(tree)
    return branches, trees, time.perf_counter() - t0


def summary(branches: list, trees: list) -> list[dict]:
    """Median, quartiles and range of every feature of one cohort."""
    out = []
    for group, column in features():
        v = values(trees if group == "tree" else branches, group, column)
        if len(v):
            out.append({"group": group, "feature": column, **{k: round(x, 2) if isinstance(x, float) else x
                                                              for k, x in spread(v).items()}})
    return out


def run(args) -> int:
    s = MorphometrySettings(tube_diameter_mm=args.tube_diameter_mm, tilt_deg=args.tilt_deg)
    files = mesh_paths(args.paths)
    branches, trees, wall_s = measured(files, s)
    out = Path(args.out)
    write_csv(out / f"{args.name}.csv", branches, BRANCH_COLUMNS)
    write_csv(out / f"{args.name}_trees.csv", trees, TREE_COLUMNS)
    summ = summary(branches, trees)
    write_csv(out / f"{args.name}_summary.csv", summ)
    cohorts = {args.name: (branches, trees)}
    result = {"name": args.name, "trees": trees, "branches": branches, "summary": summ, "wall_time_s": round(wall_s, 2),
              "names_dropped": sum(int(t["names_dropped"] or 0) for t in trees)}
    if args.real:
        real = _table(args.real)
        others = {"before": _table(args.before)} if args.before else {}
        others[args.name] = (branches, trees)
        table = realism_table(real, others)
        write_csv(out / "realism.csv", table)
        atomic_write_text(out / "realism.md", markdown(table, list(others)))
        result["realism"] = table
        result["lobar_angles_outside_real_range"] = lobar_angles_in_range(table, args.name)
        cohorts = {"real": real, **others}
    result["figures"] = [str(p) for p in draw_morphometry(cohorts, out)]
    if args.calibrate:
        result["calibration"] = str(write_anatomy(args.calibrate, fit_anatomy(branches, trees)))
    if args.json:
        print_json(result)
        return 0
    _print(result, out)
    return 0


def _table(path: str) -> tuple[list, list]:
    p = Path(path)
    return read_csv(p), read_csv(p.with_name(p.stem + "_trees.csv"))


def _print(result: dict, out: Path) -> None:
    print(f"{len(result['trees'])} trees, {len(result['branches'])} bronchi measured, {result['names_dropped']} "
          f"names dropped (confidence below high), {result['wall_time_s']:.1f} s; tables and figures in {out}/")
    for r in result["summary"]:
        if r["group"] in ("tree", "RUL", "BI", "RML", "RLL", "LUL", "LLL", "Lingula") and r["feature"] != "diameter_mm":
            print(f"  {r['group']:8s} {r['feature']:24s} median {r['median']:7.1f}  IQR {r['q25']:.1f}..{r['q75']:.1f}"
                  f"  range {r['min']:.1f}..{r['max']:.1f}  (n={r['n']})")
    if "realism" in result:
        bad = result["lobar_angles_outside_real_range"]
        print("lobar angle medians outside the real range: " + (", ".join(bad) if bad else "none"))
    if "calibration" in result:
        print(f"calibrated anatomy written to {result['calibration']}")
