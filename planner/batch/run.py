"""Batch evaluation: every phantom mesh in a folder x its targets -> certified plans + one table.

The unit of work is one *phantom*: its preparation (collision model, smooth SDF over the routes of
all its targets, the insertion NLP) costs several seconds, so all targets of a phantom are planned
in the same worker and the batch is parallel over phantoms:

    folder of meshes ─► PhantomJob per mesh ─► plan_phantom() in a worker (local process or Dask)
                                                   │  load ─► targets ─► InsertionPlanner (once)
                                                   │  per target: insertion ─► sweep on the wall
                                                   ▼
    the parent (one writer) ◄─ PhantomOutcome: rows, plans, tree outline
        writes items/<phantom>/<target>.json, plans/<phantom>/<target>.json (atomic),
        then summary.csv (*contract* columns, :data:`SUMMARY_COLUMNS`) and the report.

Workers only read meshes and return plain data; every file is written by the parent, atomically,
as each phantom finishes. ``resume`` skips a phantom whose manifest and item files exist and carry
the same input key (sha256 of mesh, sidecar, robot, settings and :data:`BATCH_VERSION`).

A bad mesh, an unplannable target, or even a crashed worker gives rows with a ``reason``; the
batch goes on. Units: mm, rad, s inside; the CSV uses the units named in its column names.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import time
import traceback
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from planner.core.atomic import atomic_write_json, atomic_write_text
from planner.core.errors import ConfigError, EspinError
from planner.core.hashing import sha256_file, sha256_json, sha256_text

BATCH_VERSION = 1
"""Part of every input key: bump when the rows a batch computes would change for the same inputs."""

ITEM_FORMAT = "espin.batch-item/1"
MANIFEST_FORMAT = "espin.batch-phantom/1"

SUMMARY_COLUMNS = (
    "phantom", "target", "reachable", "reason", "min_clearance_mm", "depth_mm", "plan_time_s", "iterations",
    "coverage", "uniformity_cv", "overspray", "tracking_rms_mm",
)
"""The *contract* columns of summary.csv, in this order (extra columns follow them)."""

EXTRA_COLUMNS = (
    "message", "branch", "generation", "tip_error_mm", "max_bend_deg", "sweep_mode", "sweep_reason",
    "sweep_min_clearance_mm", "sweep_time_s", "prepare_time_s", "plan_file",
)
"""Columns after the contract ones: the reason in words, the sweep's own verdict, timings, the plan."""

ALL_COLUMNS = SUMMARY_COLUMNS + EXTRA_COLUMNS

SWEEP_MODES = ("trace", "fill", "none")


@dataclass(frozen=True)
class BatchSettings:
    """What every phantom of a batch is asked. Millimetres, seconds."""

    targets: tuple = ()
    """Target specs for every phantom (branch names, NAME@fraction, X,Y,Z); () = every branch the
    robot could enter by diameter, generations 1..``max_generation`` (AirwayTree.suggested_targets)."""
    max_generation: int = 3
    """Deepest generation offered as a default target."""
    margin_mm: float = 0.3
    """Least clearance of every body part, insertion and sweep, mm."""
    sweep_mode: str = "trace"
    """Sweep after each reachable insertion: 'trace' (the patch boundary: coverage, uniformity,
    overspray and tracking), 'fill' (no tracking figure) or 'none' (insertion only)."""
    patch_a_mm: float = 1.0
    """Semi-axis of the wall patch the jet sweeps, along its u axis, mm."""
    patch_b_mm: float = 0.75
    """Semi-axis of the wall patch along v, mm."""
    sweep_speed_mm_s: float = 5.0
    """Footprint speed of the sweep on the wall, mm/s."""

    def __post_init__(self):
        if not isinstance(self.targets, tuple) or not all(isinstance(t, str) and t.strip() for t in self.targets):
            raise ConfigError(f"targets must be a tuple of non-empty names, got {self.targets!r}")
        if not isinstance(self.max_generation, int) or not 1 <= self.max_generation <= 7:
            raise ConfigError(f"max_generation must be an integer in 1..7, got {self.max_generation!r}")
        for k, lo, hi in (("margin_mm", 0.0, 5.0), ("patch_a_mm", 0.1, 50.0), ("patch_b_mm", 0.1, 50.0),
                          ("sweep_speed_mm_s", 0.1, 500.0)):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"{k} must be in [{lo}, {hi}], got {v!r}")
        if self.sweep_mode not in SWEEP_MODES:
            raise ConfigError(f"sweep_mode must be one of {'|'.join(SWEEP_MODES)}, got {self.sweep_mode!r}")


@dataclass(frozen=True)
class PhantomJob:
    """One phantom's share of a batch (plain data: it travels to a worker process or a Dask worker)."""

    mesh_path: str
    """The mesh file (absolute; on Dask every worker must see it at this path)."""
    name: str
    """How the phantom is called in the table (its file name)."""
    key: str
    """Input key: sha256 over mesh, sidecar, robot, settings, BATCH_VERSION."""
    robot_toml: str | None
    """robot.toml to plan for (None = the shipped one)."""
    settings: BatchSettings
    """The questions asked."""
    skip_targets: tuple = ()
    """Targets already finished with this key (resume): not planned again."""
    display_path: str = ""
    """The mesh path as the user gave it (recorded in plans and manifests; '' = mesh_path)."""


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


# --------------------------------------------------------------------------- inputs and keys


def find_meshes(folder: str | Path) -> list[Path]:
    """Mesh files directly in ``folder`` (the formats load_phantom reads; sidecars are not meshes),
    sorted by name. ConfigError if the folder is missing or holds none."""
    from planner.world.phantom import FORMATS

    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder} is not a folder; give the folder that holds the phantom meshes")
    meshes = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in FORMATS)
    if not meshes:
        raise ConfigError(f"no mesh files ({', '.join(FORMATS)}) in {folder}; put the phantoms there or "
                          f"make some with 'espin phantom generate --seed 1..5 --out {folder}'")
    return meshes


def safe_name(text: str) -> str:
    """A file-name-safe version of a phantom or target name (keeps letters, digits, . _ @ -)."""
    s = re.sub(r"[^A-Za-z0-9._@-]+", "_", text).strip("._") or "_"
    return s[:120]


def input_key(mesh_path: Path, robot_sha256: str, settings: BatchSettings) -> str:
    """sha256 of everything a phantom's rows depend on: the mesh bytes, its sidecar (if any), the
    robot, the batch settings and :data:`BATCH_VERSION`."""
    side = mesh_path.with_suffix(".json")
    parts = {
        "mesh": sha256_file(mesh_path),
        "sidecar": sha256_file(side) if side.is_file() else None,
        "robot": robot_sha256,
        "settings": asdict(settings),
        "batch_version": BATCH_VERSION,
    }
    return sha256_json(parts)


def item_key(phantom_key: str, target: str) -> str:
    return sha256_text(f"{phantom_key}:{target}")


# --------------------------------------------------------------------------- the worker


def _empty_row(phantom: str, target: str) -> dict:
    return {c: None for c in ALL_COLUMNS} | {"phantom": phantom, "target": target, "reachable": False}


def _tree_outline(tree, step_mm: float = 2.0) -> dict:
    """The airway tree reduced for the report: per branch its centreline every ~``step_mm`` mm."""
    out = []
    for b in tree.branches:
        p = np.asarray(b.points_mm, float)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        keep = np.unique(np.searchsorted(s, np.arange(0.0, s[-1] + step_mm, step_mm)).clip(0, len(p) - 1))
        keep = np.union1d(keep, [0, len(p) - 1])
        out.append({"name": b.name, "parent": b.parent, "generation": int(b.generation),
                    "points_mm": np.round(p[keep], 2).tolist(), "mean_radius_mm": round(float(b.mean_radius_mm), 3),
                    "min_radius_mm": round(float(b.min_radius_mm), 3)})
    return {"branches": out, "entry_origin_mm": np.round(np.asarray(tree.entry_origin_mm, float), 3).tolist()}


def _sweep(robot, phantom, planner, result, settings: BatchSettings):
    """The sweep over the wall patch the final needle faces (planner.planning.assemble). Returns
    ((PhantomSweep, WallPatch), None) or (None, (reason, message))."""
    from planner.core.errors import CertificationError, InfeasibleError
    from planner.planning.assemble import auto_patch, sweep_after
    from planner.problems.sweep import SweepSettings

    try:
        patch = auto_patch(phantom, planner, result.segment, settings.patch_a_mm, settings.patch_b_mm)
        sw = sweep_after(robot, phantom, planner, result, patch,
                         SweepSettings(mode=settings.sweep_mode, speed_mm_s=settings.sweep_speed_mm_s))
    except (InfeasibleError, CertificationError) as e:
        return None, (e.reason, str(e))
    return (sw, patch), None


def _plan_dict(robot, phantom, planner, target, result, sweep, display_path: str = "") -> dict:
    """The espin.plan/1 document of one item, assembled exactly as ``espin plan`` does it."""
    from planner.plan import validate_plan_dict
    from planner.planning.assemble import assemble_plan

    sw, patch = sweep if sweep is not None else (None, None)
    d = assemble_plan(robot, phantom, planner, target, result, sw, patch, display_path).to_dict()
    validate_plan_dict(d)
    return d


def _target_specs(phantom, settings: BatchSettings, robot) -> list[tuple[str, int | None]]:
    """(spec, generation or None) for every target of this phantom."""
    if settings.targets:
        return [(t, None) for t in settings.targets]
    sug = phantom.tree.suggested_targets(robot_diameter_mm=robot.outer_diameter_mm, max_generation=settings.max_generation)
    return [(s["name"], int(s["generation"])) for s in sug]


def plan_phantom(job: PhantomJob) -> dict:
    """Plan every target of one phantom (runs in a worker). Never raises for a bad mesh or target:
    each becomes a row with its ``reason``. Returns plain data: {'name', 'key', 'rows' [dict],
    'plans' {target: plan dict}, 'outline' (tree for the report) or None, 'warnings', 'error'
    (None or the mesh-level reason), 'prepare_time_s', 'worker_pid'}."""
    # Each worker is one process on one core: keep BLAS/OpenMP from spawning threads of their own.
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    out = {"name": job.name, "key": job.key, "rows": [], "plans": {}, "outline": None, "warnings": [],
           "error": None, "prepare_time_s": None, "worker_pid": os.getpid(), "targets": [],
           "started_unix": time.time(), "cpu_s": time.process_time()}
    try:
        return _plan_phantom(job, out)
    finally:  # how long the worker was busy with this phantom, and on how much CPU (benchmarks)
        out["busy_s"] = time.time() - out["started_unix"]
        out["cpu_s"] = time.process_time() - out["cpu_s"]


def _plan_phantom(job: PhantomJob, out: dict) -> dict:
    from planner.core.errors import InfeasibleError
    from planner.model.robot import load_robot
    from planner.planning.insertion import InsertionPlanner, routes_for
    from planner.world.phantom import load_phantom
    from planner.world.targets import resolve_target

    st = job.settings

    def fail_all(reason: str, message: str):
        row = _empty_row(job.name, "")
        row.update(reason=reason, message=message)
        out["rows"] = [row]
        out["error"] = reason

    robot = load_robot(job.robot_toml)
    try:
        phantom = load_phantom(job.mesh_path)
        out["warnings"] = list(phantom.warnings)
        tree = phantom.tree
        out["outline"] = _tree_outline(tree)
        out["entry"] = {"origin_mm": np.asarray(phantom.entry.origin_mm).tolist(),
                        "axis": np.asarray(phantom.entry.axis).tolist(), "source": phantom.entry.source}
        specs = _target_specs(phantom, st, robot)
    except EspinError as e:
        fail_all(e.reason, str(e))
        return out
    except Exception as e:  # a mesh that breaks the loader in an unforeseen way must not stop the batch
        fail_all("error", f"{type(e).__name__}: {e}".splitlines()[0])
        return out
    if not specs:
        fail_all("no_targets", f"no branch of generation 1..{st.max_generation} is wider than the "
                               f"{robot.outer_diameter_mm:g} mm robot along its whole path")
        return out
    out["targets"] = [s for s, _g in specs]
    gens = {b.name: b.generation for b in tree.branches}
    resolved, rows = [], []
    for spec, gen in specs:
        row = _empty_row(job.name, spec)
        row["sweep_mode"] = st.sweep_mode
        if spec in job.skip_targets:
            row["reason"] = "_resumed"
            rows.append((row, None))
            continue
        try:
            t = resolve_target(phantom, spec)
            row["branch"] = t.branch
            row["generation"] = gen if gen is not None else gens.get(t.branch)
            row["_point_mm"] = np.round(t.point_mm, 3).tolist()
            rows.append((row, t))
            resolved.append(t)
        except EspinError as e:
            row.update(reason="no_target" if e.reason in ("mesh", "config") else e.reason, message=str(e))
            rows.append((row, None))
    planner = None
    if resolved:
        try:
            planner = InsertionPlanner(phantom, robot, _insertion_settings(st), routes=routes_for(phantom, resolved))
            out["prepare_time_s"] = planner.prepare_time_s
        except EspinError as e:
            for row, t in rows:
                if t is not None:
                    row.update(reason=e.reason, message=str(e))
            resolved = []
    for row, t in rows:
        if t is None or planner is None:
            continue
        row["prepare_time_s"] = planner.prepare_time_s
        t0 = time.perf_counter()
        try:
            result = planner.plan(t)
        except InfeasibleError as e:
            row.update(reason=e.reason, message=str(e), plan_time_s=time.perf_counter() - t0)
            continue
        except EspinError as e:
            row.update(reason=e.reason, message=str(e), plan_time_s=time.perf_counter() - t0)
            continue
        except Exception as e:  # a solver crash on one target: report it, plan the next one
            row.update(reason="error", message=f"{type(e).__name__}: {e}".splitlines()[0],
                       plan_time_s=time.perf_counter() - t0)
            traceback.print_exc()
            continue
        m = result.metrics
        row.update(reachable=True, reason="", message="", min_clearance_mm=m["min_clearance_mm"],
                   depth_mm=m["depth_mm"], plan_time_s=m["plan_time_s"], iterations=int(result.solver["iterations"]),
                   tip_error_mm=m["tip_error_mm"], max_bend_deg=m["max_bend_deg"])
        sweep = None
        if st.sweep_mode != "none":
            t1 = time.perf_counter()
            try:
                sweep, why = _sweep(robot, phantom, planner, result, st)
            except Exception as e:  # the sweep is the second question: its failure keeps the insertion
                sweep, why = None, ("error", f"{type(e).__name__}: {e}".splitlines()[0])
            row["sweep_time_s"] = time.perf_counter() - t1
            if sweep is None:
                row["sweep_reason"], row["message"] = why
            else:
                sm = sweep[0].metrics
                row.update(coverage=sm.get("coverage"), uniformity_cv=sm.get("uniformity_cv"),
                           overspray=sm.get("overspray"), tracking_rms_mm=sm.get("tracking_rms_mm"),
                           sweep_min_clearance_mm=sm.get("min_clearance_mm"), sweep_reason="")
        try:
            out["plans"][row["target"]] = _plan_dict(robot, phantom, planner, t, result, sweep, job.display_path)
        except Exception as e:  # a plan that does not fit the schema is a bug to report, not a result
            row.update(reachable=False, reason="error", message=f"plan file not written: {type(e).__name__}: {e}"[:300])
    out["rows"] = [r for r, _t in rows]
    return out


def _insertion_settings(st: BatchSettings):
    from planner.problems.insertion import InsertionSettings

    base = InsertionSettings()
    if st.margin_mm == base.margin_mm:
        return base
    # As espin plan --margin-mm does: keep the comfort band above the margin.
    return InsertionSettings(margin_mm=st.margin_mm, comfort_mm=max(base.comfort_mm, st.margin_mm + 0.5))


# --------------------------------------------------------------------------- files


def _phantom_dir(out_dir: Path, name: str) -> Path:
    return out_dir / "items" / safe_name(name)


def _manifest_path(out_dir: Path, name: str) -> Path:
    return _phantom_dir(out_dir, name) / "_phantom.json"


def _item_path(out_dir: Path, phantom: str, target: str) -> Path:
    return _phantom_dir(out_dir, phantom) / f"{safe_name(target)}.json"


def _plan_path(out_dir: Path, phantom: str, target: str) -> Path:
    return out_dir / "plans" / safe_name(phantom) / f"{safe_name(target)}.json"


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def finished_rows(out_dir: Path, name: str, key: str) -> tuple[list | None, set]:
    """Resume check for one phantom: (its rows, if every item is on disk with this key, else None;
    the targets whose item file is there with this key)."""
    man = _read_json(_manifest_path(out_dir, name))
    if not man or man.get("format") != MANIFEST_FORMAT or man.get("key") != key:
        return None, set()
    if man.get("error"):
        return [man["error_row"]], set()
    rows, done = [], set()
    for t in man.get("targets", []):
        item = _read_json(_item_path(out_dir, name, t))
        if item and item.get("format") == ITEM_FORMAT and item.get("key") == item_key(key, t):
            rows.append(item["row"])
            done.add(t)
    return (rows if len(done) == len(man.get("targets", [])) else None), done


def _write_outcome(out_dir: Path, job: PhantomJob, outcome: dict) -> list[dict]:
    """Write one phantom's plans, items and manifest (each atomically; the manifest last, so a
    phantom counts as finished only when everything it lists is on disk). Returns its rows."""
    name = job.name
    rows = []
    for row in outcome["rows"]:
        if row.get("reason") == "_resumed":
            item = _read_json(_item_path(out_dir, name, row["target"]))
            rows.append(item["row"] if item else {**row, "reason": "error", "message": "resumed item vanished"})
            continue
        plan = outcome["plans"].get(row["target"])
        if plan is not None:
            pp = _plan_path(out_dir, name, row["target"])
            atomic_write_json(pp, plan, indent=None)
            row["plan_file"] = str(pp.relative_to(out_dir))
        point = row.pop("_point_mm", None)
        if outcome["error"] is None:
            atomic_write_json(_item_path(out_dir, name, row["target"]),
                              _jsonable({"format": ITEM_FORMAT, "key": item_key(job.key, row["target"]),
                                         "phantom_key": job.key, "point_mm": point, "row": row}))
        rows.append(row)
    manifest = {"format": MANIFEST_FORMAT, "key": job.key, "name": name, "mesh_path": job.display_path or job.mesh_path,
                "targets": outcome.get("targets", []), "outline": outcome.get("outline"),
                "entry": outcome.get("entry"), "warnings": outcome.get("warnings", []),
                "prepare_time_s": outcome.get("prepare_time_s"), "busy_s": outcome.get("busy_s"),
                "cpu_s": outcome.get("cpu_s"), "worker_pid": outcome.get("worker_pid"), "error": outcome["error"],
                "error_row": rows[0] if outcome["error"] else None}
    atomic_write_json(_manifest_path(out_dir, name), _jsonable(manifest))
    return rows


def _jsonable(x):
    from planner.cli.common import to_jsonable

    return to_jsonable(x)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.6g}"
    return str(v).replace("\n", " ")


def summary_csv_text(rows: list[dict]) -> str:
    """summary.csv: the contract columns, then :data:`EXTRA_COLUMNS`; one row per phantom x target
    (one row with an empty target for a phantom that could not be used). Booleans as true/false,
    missing values empty, floats to 6 significant digits."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(ALL_COLUMNS)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in ALL_COLUMNS])
    return buf.getvalue()


def read_summary(path: str | Path) -> list[dict]:
    """summary.csv back as dicts with types: reachable bool, numbers float (iterations, generation
    int), empty cells None."""
    ints = {"iterations", "generation"}
    text_cols = {"phantom", "target", "reason", "message", "branch", "sweep_mode", "sweep_reason", "plan_file"}
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            d = {}
            for k, v in r.items():
                if k == "reachable":
                    d[k] = v == "true"
                elif k in text_cols:
                    d[k] = v
                elif v == "":
                    d[k] = None
                elif k in ints:
                    d[k] = int(v)
                else:
                    d[k] = float(v)
            rows.append(d)
    return rows


# --------------------------------------------------------------------------- executors


def _env_one_thread() -> dict:
    """Set one BLAS/OpenMP thread for worker processes started from now on; returns what to restore."""
    old = {}
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        old[var] = os.environ.get(var)
        os.environ[var] = "1"
    return old


def _restore_env(old: dict) -> None:
    for var, v in old.items():
        if v is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = v


def _run_serial(jobs, on_done):
    for job in jobs:
        try:
            on_done(job, plan_phantom(job), None)
        except Exception as e:  # pragma: no cover - plan_phantom catches what it can
            on_done(job, None, e)


def _run_processes(jobs, workers: int, on_done):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    old = _env_one_thread()
    try:
        # spawn: a clean interpreter per worker (no threads or CasADi state inherited from the parent)
        ex = ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        try:
            futs = {ex.submit(plan_phantom, j): j for j in jobs}
            for fut in as_completed(futs):
                try:
                    out, err = fut.result(), None
                except Exception as e:  # a worker died (segfault, out of memory): its phantom gets a row
                    out, err = None, e
                on_done(futs[fut], out, err)
        except BaseException:
            # Ctrl-C or a failing write: drop the queued phantoms instead of waiting for them all;
            # what was written so far stays valid for --resume.
            ex.shutdown(wait=False, cancel_futures=True)
            raise
        ex.shutdown(wait=True)
    finally:
        _restore_env(old)


def _run_dask(jobs, scheduler: str, on_done):
    try:
        from distributed import Client, as_completed
    except ImportError as e:
        raise ConfigError(f"--scheduler needs Dask distributed ({e}); install it with pip install 'dask[distributed]'") from None
    import uuid

    def unreachable(e: BaseException) -> ConfigError:
        return ConfigError(f"cannot reach the Dask scheduler at {scheduler} ({type(e).__name__}: {e}); start one with "
                           f"'dask scheduler' and workers with 'OMP_NUM_THREADS=1 dask worker {scheduler} --nthreads 1'")

    m = re.fullmatch(r"tcp://([^:/]+):(\d+)/?", scheduler.strip())
    if m:  # a closed port is refused at once; Client() would wait for its whole timeout first
        import socket

        try:
            socket.create_connection((m.group(1), int(m.group(2))), timeout=5).close()
        except OSError as e:
            raise unreachable(e) from None
    try:
        client = Client(scheduler, timeout=20, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise unreachable(e) from None
    try:
        with client.as_current():
            # pure=False and a fresh key: the same job twice must run twice; one future per phantom.
            run_id = uuid.uuid4().hex[:8]
            futs = {client.submit(plan_phantom, j, pure=False, key=f"espin-batch-{run_id}-{safe_name(j.name)}"): j
                    for j in jobs}
            for fut in as_completed(list(futs)):
                try:
                    out, err = fut.result(), None
                except Exception as e:
                    out, err = None, e
                on_done(futs[fut], out, err)
    finally:
        client.close()


# --------------------------------------------------------------------------- the batch


def run_batch(folder: str | Path, out_dir: str | Path, settings: BatchSettings = BatchSettings(), *,
              robot_toml: str | None = None, workers: int | None = None, scheduler: str | None = None,
              resume: bool = False, progress: bool = True, report: bool = True) -> BatchResult:
    """Plan every mesh in ``folder`` x its targets; write ``out_dir``/summary.csv, items/, plans/,
    report.html, report.md and figures/. ``workers``: local processes (default: the CPU count;
    1 = in this process); ``scheduler``: a Dask scheduler address (tcp://HOST:PORT) instead.
    ``resume``: keep phantoms already finished with the same inputs. Returns a BatchResult.

    Local workers are *spawned* (fresh interpreters, no CasADi or thread state inherited), so a
    script that calls this with ``workers > 1`` needs the usual ``if __name__ == "__main__":`` guard."""
    from planner.model.robot import load_robot

    t_start = time.perf_counter()
    meshes = find_meshes(folder)
    if workers is not None and (not isinstance(workers, int) or workers < 1):
        raise ConfigError(f"--workers must be a positive integer, got {workers!r}")
    out_dir = Path(out_dir)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ConfigError(f"cannot create the output folder {out_dir} ({e.strerror}); choose another --out") from None
    robot = load_robot(robot_toml)
    names = [m.name for m in meshes]
    dup = {n for n in names if names.count(n) > 1}
    if dup:  # pragma: no cover - one folder cannot hold two files of one name
        raise ConfigError(f"two meshes named {sorted(dup)[0]}")
    by_name, jobs, resumed_rows = {}, [], {}
    items_resumed = 0
    for m in meshes:
        key = input_key(m, robot.sha256, settings)
        job = PhantomJob(str(m.resolve()), m.name, key, str(Path(robot_toml).resolve()) if robot_toml else None, settings,
                         display_path=str(m))
        by_name[m.name] = job
        if resume:
            rows, done = finished_rows(out_dir, m.name, key)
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
    jobs.sort(key=lambda j: -Path(j.mesh_path).stat().st_size)
    results: dict[str, list] = dict(resumed_rows)
    items_run = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(meshes), initial=len(resumed_rows), desc="espin batch", unit="phantom",
                   file=__import__("sys").stderr, dynamic_ncols=True)

    def on_done(job: PhantomJob, outcome: dict | None, err: BaseException | None):
        nonlocal items_run
        if outcome is None:
            row = _empty_row(job.name, "")
            row.update(reason="worker_failed", message=f"the worker planning {job.name} failed: "
                                                        f"{type(err).__name__}: {err}".splitlines()[0])
            rows = [row]  # nothing written: a resume plans this phantom again
        else:
            rows = _write_outcome(out_dir, job, outcome)
            items_run += sum(1 for r in outcome["rows"] if r.get("reason") != "_resumed")
        results[job.name] = rows
        if bar is not None:
            all_rows = [r for rs in results.values() for r in rs]
            bar.set_postfix_str(f"{sum(r['reachable'] for r in all_rows)}/{len(all_rows)} reachable", refresh=False)
            bar.update(1)

    if scheduler:
        executor = f"dask:{scheduler}"
        _run_dask(jobs, scheduler, on_done)
    else:
        n = workers or os.cpu_count() or 1
        n = max(1, min(n, len(jobs))) if jobs else 1
        if n == 1:
            executor = "serial"
            _run_serial(jobs, on_done)
        else:
            executor = f"processes:{n}"
            _run_processes(jobs, n, on_done)
    if bar is not None:
        bar.close()
    rows = [r for m in meshes for r in results.get(m.name, [])]
    summary = atomic_write_text(out_dir / "summary.csv", summary_csv_text(rows))
    wall = time.perf_counter() - t_start
    meta = {"folder": str(folder), "robot_sha256": robot.sha256, "robot_source": robot.source,
            "settings": asdict(settings), "executor": executor, "wall_time_s": wall,
            "phantoms": len(meshes), "phantoms_run": len(jobs), "phantoms_resumed": len(resumed_rows),
            "batch_version": BATCH_VERSION}
    rep = _report(out_dir, rows, meta) if report else {}
    atomic_write_json(out_dir / "batch.json", _jsonable({**meta, "wall_time_s": time.perf_counter() - t_start,
                                                         "items_run": items_run, "items_resumed": items_resumed}))
    return BatchResult(out_dir, rows, summary, rep, len(jobs), len(resumed_rows), items_run, items_resumed,
                       time.perf_counter() - t_start, executor)


def _report(out_dir: Path, rows: list[dict], meta: dict) -> dict:
    from planner.batch.report import write_report

    names = list(dict.fromkeys(r["phantom"] for r in rows))
    phantoms = {n: _read_json(_manifest_path(out_dir, n)) or {"name": n} for n in names}
    points = {}
    for r in rows:
        it = _read_json(_item_path(out_dir, r["phantom"], r["target"])) if r["target"] else None
        if it and it.get("point_mm") is not None:
            points[(r["phantom"], r["target"])] = it["point_mm"]
    return write_report(out_dir, rows, phantoms, meta, points)


def rebuild_report(out_dir: str | Path) -> dict:
    """Write the report of a finished batch again from its files (summary.csv, items/, batch.json),
    e.g. after a change to planner/report.py; no planning. Returns report paths as write_report."""
    out_dir = Path(out_dir)
    if not (out_dir / "summary.csv").is_file():
        raise ConfigError(f"{out_dir} holds no summary.csv; run 'espin batch DIR --out {out_dir}' first")
    meta = _read_json(out_dir / "batch.json") or {}
    return _report(out_dir, read_summary(out_dir / "summary.csv"), meta)


# --------------------------------------------------------------------------- reference figures


GOLDEN_FILE = "golden.json"
"""Key figures of a reference batch, kept beside its summary.csv and checked by the tests."""


def key_figures(rows: list[dict]) -> dict:
    """What a reference batch must keep showing: per phantom the targets, which are reachable
    and why the others are not, and the median certified clearance; over the batch the counts."""
    per = {}
    for r in rows:
        p = per.setdefault(r["phantom"], {"targets": [], "reachable": [], "reasons": {}, "clearance_mm": []})
        p["targets"].append(r["target"])
        if r["reachable"]:
            p["reachable"].append(r["target"])
            p["clearance_mm"].append(r["min_clearance_mm"])
        else:
            p["reasons"][r["target"]] = r["reason"]
    for p in per.values():
        c = p.pop("clearance_mm")
        p["median_clearance_mm"] = round(float(np.median(c)), 3) if c else None
    reach = [r for r in rows if r["reachable"]]
    return {"format": "espin.batch-golden/1", "columns": list(ALL_COLUMNS), "items": len(rows),
            "reachable": len(reach), "phantoms": per}


def write_golden(out_dir: str | Path) -> Path:
    """Record the key figures of the batch in ``out_dir`` (after a change meant to alter them)."""
    out_dir = Path(out_dir)
    return atomic_write_json(out_dir / GOLDEN_FILE, key_figures(read_summary(out_dir / "summary.csv")))
