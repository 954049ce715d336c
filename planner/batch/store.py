"""A batch's files: per phantom a manifest and one item file per target, per reachable target its
plan; all written by the parent process (one writer), each atomically, as each phantom finishes.

    out/items/<phantom>/_phantom.json       manifest: key, targets, tree outline, entry, warnings
    out/items/<phantom>/<target>.json       the row and the goal point, with the item key
    out/plans/<phantom>/<target>.json       the espin.plan/1 document

The manifest is written last, so a phantom counts as finished (``--resume``) only when every file
it lists is on disk with the same input key.
"""

from __future__ import annotations

from pathlib import Path

from planner.batch.jobs import PhantomJob, item_key, safe_name
from planner.core.atomic import atomic_write_json, plain, read_json_or_none
from planner.plan import with_mesh_paths

ITEM_FORMAT = "espin.batch-item/1"
MANIFEST_FORMAT = "espin.batch-phantom/1"


def phantom_dir(out_dir: Path, name: str) -> Path:
    return out_dir / "items" / safe_name(name)


def manifest_path(out_dir: Path, name: str) -> Path:
    return phantom_dir(out_dir, name) / "_phantom.json"


def item_path(out_dir: Path, phantom: str, target_spec: str) -> Path:
    return phantom_dir(out_dir, phantom) / f"{safe_name(target_spec)}.json"


def plan_path(out_dir: Path, phantom: str, target_spec: str) -> Path:
    return out_dir / "plans" / safe_name(phantom) / f"{safe_name(target_spec)}.json"


def finished_rows(out_dir: Path, name: str, key: str) -> tuple[list | None, set]:
    """Resume check for one phantom: (its rows, if every item is on disk with this key, else None;
    the targets whose item file is there with this key)."""
    man = read_json_or_none(manifest_path(out_dir, name))
    if not man or man.get("format") != MANIFEST_FORMAT or man.get("key") != key:
        return None, set()
    if man.get("error"):
        return [man["error_row"]], set()
    rows, done = [], set()
    for t in man.get("targets", []):
        item = read_json_or_none(item_path(out_dir, name, t))
        if item and item.get("format") == ITEM_FORMAT and item.get("key") == item_key(key, t):
            rows.append(item["row"])
            done.add(t)
    return (rows if len(done) == len(man.get("targets", [])) else None), done


def write_outcome(out_dir: Path, job: PhantomJob, outcome: dict) -> list[dict]:
    """Write one phantom's plans, items and manifest (each atomically; the manifest last, so a
    phantom counts as finished only when everything it lists is on disk). Returns its rows."""
    name = job.name
    rows = []
    for row in outcome["rows"]:
        if row.get("reason") == "_resumed":
            item = read_json_or_none(item_path(out_dir, name, row["target"]))
            rows.append(item["row"] if item else {**row, "reason": "error", "message": "resumed item vanished"})
            continue
        plan = outcome["plans"].get(row["target"])
        if plan is not None:
            pp = plan_path(out_dir, name, row["target"])
            atomic_write_json(pp, with_mesh_paths(plan, pp), indent=None)  # the mesh relative to the plan file too
            row["plan_file"] = str(pp.relative_to(out_dir))
        point = row.pop("_point_mm", None)
        if outcome["error"] is None:
            atomic_write_json(item_path(out_dir, name, row["target"]),
                              plain({"format": ITEM_FORMAT, "key": item_key(job.key, row["target"]),
                                         "phantom_key": job.key, "point_mm": point, "row": row}))
        rows.append(row)
    manifest = {"format": MANIFEST_FORMAT, "key": job.key, "name": name, "mesh_path": job.display_path or job.mesh_path,
                "targets": outcome.get("targets", []), "outline": outcome.get("outline"),
                "entry": outcome.get("entry"), "warnings": outcome.get("warnings", []),
                "prepare_time_s": outcome.get("prepare_time_s"), "busy_s": outcome.get("busy_s"),
                "cpu_s": outcome.get("cpu_s"), "worker_pid": outcome.get("worker_pid"), "error": outcome["error"],
                "error_row": rows[0] if outcome["error"] else None}
    atomic_write_json(manifest_path(out_dir, name), plain(manifest))
    return rows
