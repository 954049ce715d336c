"""A warm ``espin plan`` (default phantom, default target, insertion + sweep) as a whole command,
before and after the start-up work, in one run.

"Before" is the code at :data:`BEFORE_REF` (the last commit that drew the figures by default and
tore the interpreter down at exit; ``$ESPIN_BENCH_BEFORE_REF`` names another), unpacked with
``git archive`` into a temporary folder; "after" is this checkout. Every variant runs as a fresh
``python -m planner.cli`` process from its own folder, round by round interleaved (so the load of
the shared machine hits them alike), after one warm-up run each: the disk cache (mesh, tree, SDF)
is warm and shared, and Python's byte-code is cached (``PYTHONPYCACHEPREFIX`` in the temporary
folder), as in an installed espin; one variant runs without cached byte-code, as in a checkout
where ``PYTHONDONTWRITEBYTECODE`` is set. The breakdown comes from each run's own
``summary.json`` timings; ``exit`` is the wall time after them (the interpreter's teardown).
"""

from __future__ import annotations

import io
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

from benchmarks.output import bench_out_dir
from planner.core.atomic import atomic_write_text, read_json_or_none

BEFORE_REF = "5e4d479"
"""The commit measured as "before" (default; ``$ESPIN_BENCH_BEFORE_REF`` overrides it)."""
GOAL_S = 1.5
"""A warm ``espin plan`` of the default target, wall seconds."""
ROOT = Path(__file__).resolve().parents[1]
PLAN_STAGES = ("collision_s", "sdf_s", "tube_free_s", "problem_s", "final_pose_s", "nlp_s", "certify_s",
               "segment_s", "sweep_s", "assemble_s")
"""The summary's timings that make up "plan" (preparing the problems, solving, certifying, the sweep)."""
VARIANTS = {  # name: (which code, extra arguments, cached byte-code)
    "before (figures drawn, the default then)": ("before", [], True),
    "before --no-figures": ("before", ["--no-figures"], True),
    "after --no-figures": ("after", ["--no-figures"], True),
    "after (figures drawn, the default)": ("after", [], True),
    "after --no-figures, byte-code not cached": ("after", ["--no-figures"], False),
}


def run(quick: bool = False) -> dict:
    """Medians of each variant's wall time and breakdown, ratios to "before", the load average."""
    rounds = 3 if quick else 7
    ref = os.environ.get("ESPIN_BENCH_BEFORE_REF", BEFORE_REF)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="espin-warm-plan-") as tmp:
        tmp = Path(tmp)
        roots = {"before": _unpack(ref, tmp / "before"), "after": ROOT}
        runs = {name: [] for name in VARIANTS}
        for name in VARIANTS:
            _once(name, roots, tmp)  # warm: disk cache, byte-code, file cache
        for _ in range(rounds):
            for name in VARIANTS:
                runs[name].append(_once(name, roots, tmp))
    variants = {name: _medians(r) for name, r in runs.items()}
    base = variants["before (figures drawn, the default then)"]["wall_s"]
    for v in variants.values():
        v["ratio_to_before"] = round(v["wall_s"] / base, 3)
    after = variants["after --no-figures"]["wall_s"]
    out = {"what": "warm `espin plan` (default phantom and target, insertion + sweep), fresh process, median wall s",
           "before_ref": ref, "rounds": rounds, "variants": variants, "goal_s": GOAL_S,
           "goal_met": after <= GOAL_S,
           "load_avg_1_5_15min": {"start": [round(x, 2) for x in load_before],
                                  "end": [round(x, 2) for x in os.getloadavg()]}}
    atomic_write_text(bench_out_dir() / "startup.md", markdown(out))
    return out


def _unpack(ref: str, folder: Path) -> Path:
    """The files of ``ref`` that ``espin plan`` needs (planner, hw, phantoms) in ``folder``."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", ref, "planner", "hw", "phantoms"],
                         check=True, capture_output=True).stdout
    folder.mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(folder, filter="data")
    return folder


def _once(name: str, roots: dict, tmp: Path) -> dict:
    """One run of variant ``name``: wall s and the summary's timings grouped."""
    code, extra, bytecode = VARIANTS[name]
    out = tmp / "out" / code
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX")}
    env.update({"ESPIN_CACHE_DIR": str(tmp / "cache"), "MPLBACKEND": "Agg"})
    env.update({"PYTHONPYCACHEPREFIX": str(tmp / "pyc")} if bytecode else {"PYTHONDONTWRITEBYTECODE": "1"})
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "planner.cli", "plan", "--out", str(out), *extra], cwd=roots[code],
                   env=env, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    t = (read_json_or_none(out / "summary.json") or {}).get("timings", {})
    plan = sum(t.get(k) or 0.0 for k in PLAN_STAGES)
    return {"wall_s": wall, "import_s": t.get("start_s") or 0.0, "load_s": t.get("load_s", 0.0), "plan_s": plan,
            "problem_build_s": t.get("problem_s", 0.0), "sweep_s": t.get("sweep_s") or 0.0,
            "save_s": (t.get("write_s") or 0.0) + (t.get("figures_s") or 0.0), "figures_s": t.get("figures_s", 0.0),
            "exit_s": max(0.0, wall - t.get("total_s", wall))}


def _medians(rows: list[dict]) -> dict:
    """Each field's median over the rounds, and the wall time's spread."""
    med = {k: round(statistics.median(r[k] for r in rows), 3) for k in rows[0]}
    walls = sorted(r["wall_s"] for r in rows)
    med["wall_min_max_s"] = [round(walls[0], 3), round(walls[-1], 3)]
    return med


def markdown(res: dict) -> str:
    """The figures as a Markdown table (results/bench/startup.md)."""
    cols = ("wall_s", "import_s", "load_s", "plan_s", "problem_build_s", "sweep_s", "save_s", "exit_s",
            "ratio_to_before")
    lines = [f"# Warm `espin plan`, before ({res['before_ref']}) and after", "",
             f"Default phantom and target, insertion + sweep; fresh process, median of {res['rounds']} interleaved "
             f"rounds (s). Load average (1/5/15 min) {res['load_avg_1_5_15min']['start']} at the start, "
             f"{res['load_avg_1_5_15min']['end']} at the end, on a 2-core machine shared with other jobs. "
             "`import`: the interpreter and the imports; `plan`: the collision model to the assembled plan, "
             "`problem_build` and `sweep` included; `save`: plan.json and any figures; `exit`: after the last "
             "timing to the process gone.", "",
             "| variant | " + " | ".join(c.removesuffix("_s") for c in cols) + " | wall min-max |",
             "|---|" + "---|" * (len(cols) + 1)]
    for name, v in res["variants"].items():
        lo, hi = v["wall_min_max_s"]
        lines.append(f"| {name} | " + " | ".join(f"{v[c]:.2f}" for c in cols) + f" | {lo:.2f}-{hi:.2f} |")
    verdict = "met" if res["goal_met"] else "missed"
    lines += ["", f"Goal: the default `espin plan` <= {res['goal_s']} s: {verdict}.", ""]
    return "\n".join(lines)
