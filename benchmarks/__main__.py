"""``python -m benchmarks [--quick] [--json] [--only NAME,...]``: run every ``benchmarks/bench_*.py``.

Each module exposes ``run(quick: bool) -> dict`` returning its figures (plain JSON types; ratios
against the alternatives a user would pick, measured in the same run). Figures are written to
``results/bench/<name>.json`` and printed, as one JSON object with ``--json``.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import pkgutil
import sys
import time
from pathlib import Path

from benchmarks.output import ENV
from planner.core.atomic import atomic_write_json

OUT_DIR = Path("results/bench")
QUICK_OUT_DIR = Path("results/tmp/bench")


def discover() -> list[str]:
    import benchmarks

    return sorted(m.name for m in pkgutil.iter_modules(benchmarks.__path__) if m.name.startswith("bench_"))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="smaller problem sizes (a minute or two in all)")
    ap.add_argument("--json", action="store_true", help="print all figures as one JSON object")
    ap.add_argument("--only", default="", help="comma-separated benchmark names (e.g. bench_stream)")
    ap.add_argument("--out", default=None,
                    help="folder for the figures (default results/bench; with --quick results/tmp/bench, so a quick "
                         "run never overwrites the committed figures)")
    args = ap.parse_args(argv)
    names = discover()
    if args.only:
        wanted = {n if n.startswith("bench_") else "bench_" + n for n in args.only.split(",")}
        names = [n for n in names if n in wanted]
    out = Path(args.out) if args.out else (QUICK_OUT_DIR if args.quick else OUT_DIR)
    os.environ[ENV] = str(out)  # read by each bench module (benchmarks/output.py) when imported below
    figures = {}
    for name in names:
        t0 = time.perf_counter()
        module = importlib.import_module(f"benchmarks.{name}")
        result = module.run(quick=args.quick)
        result = {"quick": args.quick, "wall_s": round(time.perf_counter() - t0, 3), **result}
        atomic_write_json(out / f"{name.removeprefix('bench_')}.json", result)
        figures[name] = result
        if not args.json:
            print(f"{name}: {json.dumps(result)}", flush=True)
    if args.json:
        print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
