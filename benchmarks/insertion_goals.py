"""The insertion planner's goals (planning at the speed of a sampling planner's raw search, and
never weaker than it), evaluated on one run of ``bench_insertion`` and printed as a table.

Every goal is a row: what is asked, the figure measured, met or missed. The figures come from the
same run as RRT-Connect's (ratios are what survive a busy machine); the whole-command goal from two
``espin plan`` runs in subprocesses (:func:`whole_command`); the batch goal from the batch
benchmark's last figures (``results/bench/batch.json``), which runs separately.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.output import bench_out_dir

REFERENCE_PLAN_CLEARANCE_MM = 1.2955806110017845
"""The reference certified minimum clearance of the default ``espin plan`` (commit 32dac6a): the
plan must keep at least this much."""


def whole_command(runs: int = 2) -> dict:
    """Warm ``espin plan`` (the default phantom and target, insertion + sweep), as a user runs it:
    one run to warm the disk caches, then ``runs`` as it is (figures drawn) and ``runs`` with
    ``--no-figures``; the fastest of each (wall, outside the process) and its ``timings`` from
    summary.json. (:mod:`benchmarks.warm_plan` measures the same command before and after, as medians.)"""
    out: dict = {}
    with tempfile.TemporaryDirectory(prefix="espin-bench-plan-") as tmp:
        cmd = [sys.executable, "-m", "planner.cli", "plan", "--out", tmp]
        subprocess.run(cmd, check=True, capture_output=True)
        for key, extra in (("figures", []), ("no_figures", ["--no-figures"])):
            best = None
            for _ in range(runs):
                t0 = time.perf_counter()
                subprocess.run(cmd + extra, check=True, capture_output=True)
                wall = time.perf_counter() - t0
                summary = json.loads((Path(tmp) / "summary.json").read_text())
                if best is None or wall < best["wall_s"]:
                    best = {"wall_s": wall, "timings": summary.get("timings"),
                            "certificate_min_clearance_mm": summary["certificate"]["min_clearance_mm"]}
            out[key] = best
    return out


def _row(goal: str, figure: str, met: bool | None) -> dict:
    return {"goal": goal, "figure": figure, "met": met}


def _median(x):
    return statistics.median(x) if x else None


def _speed(out: dict, rows: list[dict]) -> list[dict]:
    e, ratio = out["espin"], out["espin_vs_rrt"]
    med, p90 = e["time_s_succeeded"]["median"], e["time_s_succeeded"]["p90"]
    both = [r for r in rows if r["espin"]["ok"] and r["rrt"]["ok"]]
    e_both = _median([r["espin"]["time_s"] for r in both])
    search = _median([r["rrt"]["search_time_s"] for r in both])
    fast = ratio.get("rrt_over_espin_time_median")
    return [
        _row("median per solved target <= 0.3 s (certification included)",
             f"{med:.3f} s" if med is not None else "none solved", med is not None and med <= 0.3),
        _row("<= RRT-Connect's search-alone median, same targets",
             f"espin {e_both:.3f} s vs search {search:.3f} s (search / espin {search / e_both:.2f})" if both else "none",
             bool(both) and e_both <= search),
        _row(">= 4x faster than RRT-Connect + simplification", f"{fast:.1f}x (median per-target ratio)" if fast else "none",
             bool(fast) and fast >= 4.0),
        _row("p90 <= 0.6 s", f"{p90:.3f} s" if p90 is not None else "none", p90 is not None and p90 <= 0.6),
    ]


def _whole(out: dict) -> list[dict]:
    w = out.get("whole_command") or {}
    fig, nofig = w.get("figures"), w.get("no_figures")
    rows = [_row("warm `espin plan` (insertion + sweep; --no-figures) <= 1.5 s",
                 f"{nofig['wall_s']:.2f} s ({fig['wall_s']:.2f} s with the figures)" if fig and nofig else "not run",
                 bool(nofig) and nofig["wall_s"] <= 1.5)]
    if nofig:
        c = nofig["certificate_min_clearance_mm"]
        rows.append(_row("default plan's certificate unchanged or better",
                         f"{c:.6f} mm (reference: {REFERENCE_PLAN_CLEARANCE_MM:.6f} mm)",
                         c >= REFERENCE_PLAN_CLEARANCE_MM - 1e-9))
    return rows


def _never_weaker(rows: list[dict]) -> list[dict]:
    per: dict[str, list[int]] = {}
    for r in rows:
        n = per.setdefault(r["phantom"], [0, 0])
        n[0] += bool(r["espin"]["ok"])
        n[1] += bool(r["rrt"]["ok"])
    worse = [p for p, (e, r) in per.items() if e < r]
    only_rrt = [f"{r['phantom']} {r['target']}" for r in rows if r["rrt"]["ok"] and not r["espin"]["ok"]]
    return [
        _row("success rate >= RRT-Connect's on every phantom",
             f"{len(per) - len(worse)} / {len(per)} phantoms" + (f" (fewer on {', '.join(worse)})" if worse else ""),
             not worse),
        _row("no target RRT-Connect solves and espin does not",
             ", ".join(only_rrt) if only_rrt else "none", not only_rrt),
    ]


def _quality(out: dict) -> list[dict]:
    ratio = out["espin_vs_rrt"]
    more = ratio.get("espin_more_clearance_fraction")
    rough = ratio.get("espin_over_rrt_roughness_median")
    return [
        _row("more clearance than RRT-Connect on >= 90 % of the common targets",
             f"{100 * more:.0f} %" if more is not None else "none", more is not None and more >= 0.9),
        _row("roughness <= RRT-Connect's", f"{rough:.2f}x (median per-target ratio)" if rough is not None else "none",
             rough is not None and rough <= 1.0),
    ]


def _cold(prep: list[dict]) -> list[dict]:
    cold = [p["espin_prepare_s"] for p in prep]
    cached = [p["espin_prepare_cached_s"] for p in prep]
    return [
        _row("phantom preparation cold <= 2 s (median over phantoms)",
             f"{_median(cold):.2f} s (max {max(cold):.2f} s)", _median(cold) <= 2.0),
        _row("phantom preparation cached <= 0.2 s (median)", f"{_median(cached):.3f} s", _median(cached) <= 0.2),
    ]


def _batch() -> list[dict]:
    path = bench_out_dir() / "batch.json"
    try:
        b = json.loads(path.read_text())
        first = b["first_run"]["wall_s"]
    except (OSError, KeyError, ValueError):
        return [_row("`espin batch phantoms/ --workers 2` <= 60 s cold", "not measured (run --only batch)", None)]
    return [_row("`espin batch phantoms/ --workers 2` <= 60 s cold",
                 f"{first:.1f} s (bench_batch's first run, load {b.get('loadavg_1min_before')})", first <= 60.0)]


def goals(out: dict, rows: list[dict], prep: list[dict]) -> list[dict]:
    """Every goal of the insertion planner: rows of {goal, figure, met} (met None: not measured in this run)."""
    return _speed(out, rows) + _whole(out) + _never_weaker(rows) + _quality(out) + _cold(prep) + _batch()


def goals_table(rows: list[dict], out: dict) -> str:
    """The goals as a markdown table, with the machine's load."""
    mark = {True: "met", False: "**missed**", None: "not measured"}
    lines = [f"Insertion goals ({os.cpu_count()} cores, load {out.get('loadavg_1min_before')} -> "
             f"{out.get('loadavg_1min_after')}):", "", "| goal | figure | |", "|---|---|---|"]
    lines += [f"| {r['goal']} | {r['figure']} | {mark[r['met']]} |" for r in rows]
    return "\n".join(lines)
