"""Batch evaluation: every phantom mesh in a folder x its targets -> certified plans + one table.

    folder of meshes ─► PhantomJob per mesh ─► worker.plan_phantom (local process or Dask)
    the parent (one writer) ◄─ outcome: rows, plans, tree outline
        store: items/, plans/, manifests (atomic) ─► summary.csv (contract columns) ─► report

``resume`` skips a phantom whose manifest and item files exist with the same input key (sha256 of
mesh, sidecar, robot, settings and the batch version). A bad mesh, an unplannable target or a
crashed worker gives rows with a ``reason``; the batch goes on. Units: mm, rad, s inside; the
CSV uses the units named in its column names.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from tqdm import tqdm

from planner.batch import store
from planner.batch.executors import run_dask, run_processes, run_serial
from planner.batch.jobs import (
    BATCH_VERSION,
    BatchSettings,
    PhantomJob,
    absolute_mesh_path,
    find_meshes,
    input_key,
    mesh_bytes,
)
from planner.batch.report import write_report
from planner.batch.rows import empty_row, read_summary, summary_csv_text
from planner.core.atomic import atomic_write_json, atomic_write_text, plain, read_json_or_none
from planner.core.errors import ConfigError, Interrupted
from planner.model.robot import load_robot


@dataclass(frozen=True)
class RunOptions:
    """How a batch (or a design sweep) is run, as opposed to what it plans (:class:`BatchSettings`):
    none of these enter a phantom's input key, so changing them never invalidates a resume."""

    robot_toml: str | None = None
    """The robot.toml to plan with (None: the shipped robot)."""
    workers: int | None = None
    """Local worker processes (None: the CPU count; 1: plan in this process)."""
    scheduler: str | None = None
    """A Dask scheduler address (tcp://HOST:PORT) to run on instead of local workers."""
    resume: bool = False
    """Keep the phantoms already finished with the same inputs."""
    progress: bool = True
    """Show a progress bar on stderr."""
    report: bool = True
    """Write report.html, report.md and figures/."""

    def __post_init__(self):
        if self.workers is not None and (not isinstance(self.workers, int) or self.workers < 1):
            raise ConfigError(f"--workers must be a positive integer, got {self.workers!r}")


@dataclass
class BatchResult:
    """What :func:`run_batch` did. ``rows`` in summary order (phantom file name, then target order)."""

    out_dir: Path
    rows: list
    summary_csv: Path
    report: dict
    """{'html': Path, 'md': Path, 'figures': [Path, ...]} (empty if the report was not written)."""
    phantoms_run: int
    """Phantoms planned in this run (the others were resumed from their files)."""
    phantoms_resumed: int
    items_run: int
    items_resumed: int
    wall_time_s: float
    executor: str
    """'serial', 'processes:N' or 'dask:URL'."""

    def counts(self) -> dict:
        reach = sum(1 for r in self.rows if r["reachable"])
        return {"items": len(self.rows), "reachable": reach, "unreachable": len(self.rows) - reach}


def _jobs(meshes: list[Path], out_dir: Path, robot, robot_toml, settings: BatchSettings, resume: bool):
    """(jobs to run, rows resumed per phantom name, items resumed)."""
    jobs, resumed_rows, items_resumed = [], {}, 0
    for m in meshes:
        job = PhantomJob(absolute_mesh_path(m), m.name, input_key(m, robot.sha256, settings),
                         str(Path(robot_toml).resolve()) if robot_toml else None, settings, display_path=str(m))
        if resume:
            rows, done = store.finished_rows(out_dir, m.name, job.key)
            if rows is not None:
                resumed_rows[m.name] = rows
                items_resumed += len(rows)
                continue
            if done:
                items_resumed += len(done)
                job = replace(job, skip_targets=tuple(sorted(done)))
        jobs.append(job)
    # Largest mesh first (longest-processing-time first): the last phantom to start is a short one,
    # so workers finish together. Rows are sorted by name afterwards anyway.
    jobs.sort(key=lambda j: -mesh_bytes(j.mesh_path))
    return jobs, resumed_rows, items_resumed


def _dispatch(jobs, on_done, workers: int | None, scheduler: str | None) -> str:
    """Run ``jobs`` on the executor the options ask for; returns its name."""
    if scheduler:
        run_dask(jobs, scheduler, on_done)
        return f"dask:{scheduler}"
    n = workers or os.cpu_count() or 1
    n = max(1, min(n, len(jobs))) if jobs else 1
    if n == 1:
        run_serial(jobs, on_done)
        return "serial"
    run_processes(jobs, n, on_done)
    return f"processes:{n}"


def _make_out_dir(out_dir: Path) -> None:
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"cannot create the output folder {out_dir} ({e.strerror}); choose another --out") from None


def run_batch(folder: str | Path, out_dir: str | Path, settings: BatchSettings = BatchSettings(),
              options: RunOptions = RunOptions()) -> BatchResult:
    """Plan every mesh in ``folder`` x its targets; write ``out_dir``/summary.csv, items/, plans/
    and (``options.report``) report.html, report.md and figures/. Returns a BatchResult.

    Local workers are *spawned* (fresh interpreters, no CasADi or thread state inherited), so a
    script that calls this with ``options.workers > 1`` needs the usual ``if __name__ == "__main__":``
    guard."""
    t_start = time.perf_counter()
    meshes = find_meshes(folder)
    out_dir = Path(out_dir)
    _make_out_dir(out_dir)
    robot = load_robot(options.robot_toml)
    jobs, results, items_resumed = _jobs(meshes, out_dir, robot, options.robot_toml, settings, options.resume)
    n_resumed = len(results)
    items_run = 0
    bar = tqdm(total=len(meshes), initial=n_resumed, desc="espin batch", unit="phantom", file=sys.stderr,
               dynamic_ncols=True) if options.progress else None

    def on_done(job: PhantomJob, outcome: dict | None, err: BaseException | None):
        nonlocal items_run
        if outcome is None:  # nothing written: a resume plans this phantom again
            row = empty_row(job.name, "")
            row.update(reason="worker_failed",
                       message=f"the worker planning {job.name} failed: {type(err).__name__}: {err}".splitlines()[0])
            results[job.name] = [row]
        else:
            results[job.name] = store.write_outcome(out_dir, job, outcome)
            items_run += sum(1 for r in outcome["rows"] if r.get("reason") != "_resumed")
        if bar is not None:
            all_rows = [r for rs in results.values() for r in rs]
            bar.set_postfix_str(f"{sum(r['reachable'] for r in all_rows)}/{len(all_rows)} reachable", refresh=False)
            bar.update(1)

    try:
        executor = _dispatch(jobs, on_done, options.workers, options.scheduler)
    except KeyboardInterrupt:
        done = len(results) - n_resumed
        raise Interrupted(f"interrupted after {done + n_resumed} of {len(meshes)} phantoms ({done} planned in this run, "
                          f"their plans and rows are in {out_dir}); rerun with --resume to plan the other "
                          f"{len(meshes) - done - n_resumed}") from None
    finally:
        if bar is not None:
            bar.close()
    rows = [r for m in meshes for r in results.get(m.name, [])]
    summary = atomic_write_text(out_dir / "summary.csv", summary_csv_text(rows))
    meta = {"folder": str(folder), "robot_sha256": robot.sha256, "robot_source": robot.source,
            "settings": asdict(settings), "executor": executor, "wall_time_s": time.perf_counter() - t_start,
            "phantoms": len(meshes), "phantoms_run": len(jobs), "phantoms_resumed": n_resumed,
            "batch_version": BATCH_VERSION}
    rep = _report(out_dir, rows, meta) if options.report else {}
    atomic_write_json(out_dir / "batch.json", plain({**meta, "wall_time_s": time.perf_counter() - t_start,
                                                     "items_run": items_run, "items_resumed": items_resumed}))
    return BatchResult(out_dir, rows, summary, rep, len(jobs), n_resumed, items_run, items_resumed,
                       time.perf_counter() - t_start, executor)


def _report(out_dir: Path, rows: list[dict], meta: dict) -> dict:
    names = list(dict.fromkeys(r["phantom"] for r in rows))
    phantoms = {n: read_json_or_none(store.manifest_path(out_dir, n)) or {"name": n} for n in names}
    points = {}
    for r in rows:
        it = read_json_or_none(store.item_path(out_dir, r["phantom"], r["target"])) if r["target"] else None
        if it and it.get("point_mm") is not None:
            points[(r["phantom"], r["target"])] = it["point_mm"]
    return write_report(out_dir, rows, phantoms, meta, points)


def rebuild_report(out_dir: str | Path) -> dict:
    """Write the report of a finished batch again from its files (summary.csv, items/, batch.json),
    e.g. after a change to the report code; no planning. Returns report paths as write_report."""
    out_dir = Path(out_dir)
    if not (out_dir / "summary.csv").is_file():
        raise ConfigError(f"{out_dir} holds no summary.csv; run 'espin batch DIR --out {out_dir}' first")
    meta = read_json_or_none(out_dir / "batch.json") or {}
    return _report(out_dir, read_summary(out_dir / "summary.csv"), meta)
