"""Batch throughput: local processes against serial, and the whole shipped set's wall time.

Three runs of the real ``planner.batch.run_batch`` (real meshes, FCL, CasADi/IPOPT, sweeps), in one
process, each into a fresh output folder:

1. **Shipped set** (``phantoms/``, default targets, 2 workers) — the reference batch a user runs
   with ``espin batch phantoms/``. Goal: <= 60 s. It also warms the per-mesh caches (tree, SDF),
   so the next two runs compare like with like.
2. **Serial** (``--workers 1``, in one process: what a user would do without the batch engine)
   over a subset of phantoms,
3. **Parallel** (2 worker processes) over the same subset.

Parallel efficiency = T_serial / (2 x T_parallel); goal >= 85 %. One phantom is the unit of work
(its preparation is shared by its targets), so with few phantoms the slowest one bounds the
parallel run; the jobs go out largest mesh first. The CPU count and load average are recorded:
the machine may be shared, and a busy neighbour costs the parallel run more than the serial one.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _timed_batch(folder: Path, out: Path, settings, workers: int):
    from planner.batch import run_batch

    t0 = time.perf_counter()
    res = run_batch(folder, out, settings, workers=workers, progress=False, report=False)
    return res, time.perf_counter() - t0


def run(quick: bool = False) -> dict:
    from planner.batch import BatchSettings

    shipped = REPO / "phantoms"
    names = sorted(p.name for p in shipped.glob("*.stl"))
    subset = names[:2] if quick else names[:4]
    sub_settings = BatchSettings(max_generation=1) if quick else BatchSettings(max_generation=2)
    out: dict = {"cpus": os.cpu_count(), "loadavg_1min_before": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory(prefix="espin-bench-batch-") as tmp:
        tmp = Path(tmp)
        if not quick:
            res, t_all = _timed_batch(shipped, tmp / "all", BatchSettings(), 2)
            c = res.counts()
            out["shipped_set"] = {"phantoms": len(names), "items": c["items"], "reachable": c["reachable"],
                                  "wall_s": round(t_all, 2), "goal_s": 60.0, "goal_met": t_all <= 60.0,
                                  "s_per_item": round(t_all / max(c["items"], 1), 2), "workers": 2}
        folder = tmp / "subset"
        folder.mkdir()
        for n in subset:
            for f in (shipped / n, (shipped / n).with_suffix(".json")):
                if f.is_file():
                    shutil.copy(f, folder / f.name)
        if quick:  # warm the caches the full run warms with the shipped set
            _timed_batch(folder, tmp / "warm", sub_settings, 2)
        res_s, t_serial = _timed_batch(folder, tmp / "serial", sub_settings, 1)
        res_p, t_par = _timed_batch(folder, tmp / "parallel", sub_settings, 2)
        same = [(r["target"], r["reachable"], r["reason"]) for r in res_s.rows] == \
               [(r["target"], r["reachable"], r["reason"]) for r in res_p.rows]
        eff = t_serial / (2 * t_par)
        out["throughput"] = {
            "phantoms": len(subset), "items": len(res_s.rows), "max_generation": sub_settings.max_generation,
            "serial_s": round(t_serial, 2), "parallel_2_workers_s": round(t_par, 2),
            "speedup": round(t_serial / t_par, 3), "parallel_efficiency": round(eff, 3), "goal_efficiency": 0.85,
            "goal_met": eff >= 0.85, "same_rows": same,
            "serial_items_per_min": round(60 * len(res_s.rows) / t_serial, 2),
            "parallel_items_per_min": round(60 * len(res_p.rows) / t_par, 2),
        }
    out["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
    return out


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(run(quick="--quick" in __import__("sys").argv), indent=1))
