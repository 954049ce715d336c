"""Batch throughput: local processes against serial, and the whole shipped set's wall time.

Runs of the real ``planner.batch.run.run_batch`` (real meshes, FCL, CasADi/IPOPT, sweeps) over the
shipped set (``phantoms/``, default targets — the reference batch of ``espin batch phantoms/``),
each into a fresh output folder:

0. a first run on 2 workers as a user meets it (the per-mesh disk caches of trees and SDFs may
   be cold), which warms the caches;
1. **Serial**, ``--workers 1`` in one process (what a user would do without the batch engine);
2. **Parallel**, 2 worker processes: the shipped set's wall time with warm caches (goal <= 60 s).

Parallel efficiency = T_serial / (2 x T_parallel); goal >= 85 %. Each worker process pays its
start-up and the first problem build once (about 5-8 s here), so a small cohort shows a lower
efficiency than a large one; jobs go out largest mesh first. ``--quick``: two phantoms, main
bronchi only, after a warm-up run. The CPU count and load average are recorded:
the machine may be shared, and a busy neighbour costs the parallel run more than the serial one.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its finished children so far."""
    import resource

    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def _timed_batch(folder: Path, out: Path, settings, workers: int):
    """(BatchResult, wall s, CPU s) of one batch; worker processes are reaped when the pool shuts
    down, so their CPU time is counted."""
    from planner.batch.run import RunOptions, run_batch

    c0, t0 = _cpu_s(), time.perf_counter()
    res = run_batch(folder, out, settings, RunOptions(workers=workers, progress=False, report=False))
    return res, time.perf_counter() - t0, _cpu_s() - c0


def run(quick: bool = False) -> dict:
    from planner.batch.jobs import BatchSettings

    shipped = REPO / "phantoms"
    names = sorted(p.name for p in shipped.glob("*.stl"))
    out: dict = {"cpus": os.cpu_count(), "loadavg_1min_before": round(os.getloadavg()[0], 2)}
    with tempfile.TemporaryDirectory(prefix="espin-bench-batch-") as tmp:
        tmp = Path(tmp)
        if quick:  # two phantoms, main bronchi only; a first run warms the per-mesh disk caches
            folder, settings = tmp / "subset", BatchSettings(max_generation=1)
            folder.mkdir()
            for n in names[:2]:
                for f in (shipped / n, (shipped / n).with_suffix(".json")):
                    if f.is_file():
                        shutil.copy(f, folder / f.name)
            _timed_batch(folder, tmp / "warm", settings, 2)
        else:  # the whole shipped set, default targets: the reference batch
            folder, settings = shipped, BatchSettings()
            # First run as a user meets it: the per-mesh disk caches may be cold (a new loader
            # version, a new mesh); it warms them for the two timed runs below.
            _res0, t_first, cpu_first = _timed_batch(folder, tmp / "first", settings, 2)
            out["first_run"] = {"wall_s": round(t_first, 2), "cpu_s": round(cpu_first, 1)}
        res_s, t_serial, cpu_serial = _timed_batch(folder, tmp / "serial", settings, 1)
        res_p, t_par, cpu_par = _timed_batch(folder, tmp / "parallel", settings, 2)
    c = res_p.counts()
    if not quick:
        out["shipped_set"] = {"phantoms": len(names), "items": c["items"], "reachable": c["reachable"],
                              "wall_s": round(t_par, 2), "goal_s": 60.0, "goal_met": t_par <= 60.0,
                              "s_per_item": round(t_par / max(c["items"], 1), 2), "workers": 2, "caches": "warm"}
    same = [(r["target"], r["reachable"], r["reason"]) for r in res_s.rows] == \
           [(r["target"], r["reachable"], r["reason"]) for r in res_p.rows]
    eff = t_serial / (2 * t_par)
    out["throughput"] = {
        "folder": "phantoms/" if not quick else "2 shipped phantoms", "items": c["items"],
        "max_generation": settings.max_generation,
        "serial_s": round(t_serial, 2), "parallel_2_workers_s": round(t_par, 2),
        # CPU time tells a busy machine (same CPU, longer wall) from extra work in the workers
        # (their start-up and first-problem warm-up: more CPU).
        "serial_cpu_s": round(cpu_serial, 1), "parallel_cpu_s": round(cpu_par, 1),
        "serial_cpu_utilisation": round(cpu_serial / t_serial, 2),
        "parallel_cpu_utilisation": round(cpu_par / t_par, 2),
        # Extra CPU the parallel run spends (spawned interpreters, each worker's first problem
        # build): serial CPU / parallel CPU. On an idle machine the wall efficiency tends to this.
        "work_efficiency": round(cpu_serial / cpu_par, 3),
        "speedup": round(t_serial / t_par, 3), "parallel_efficiency": round(eff, 3), "goal_efficiency": 0.85,
        "goal_met": eff >= 0.85, "same_rows": same,
        "serial_items_per_min": round(60 * c["items"] / t_serial, 2),
        "parallel_items_per_min": round(60 * c["items"] / t_par, 2),
    }
    out["loadavg_1min_after"] = round(os.getloadavg()[0], 2)
    return out


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(run(quick="--quick" in __import__("sys").argv), indent=1))
