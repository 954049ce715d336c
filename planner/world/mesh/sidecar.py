"""The sidecar ``NAME.json`` beside a mesh ``NAME.stl``: what the mesh file cannot say.

It may give ``units`` ('mm' or 'm'), ``frame`` ('LPS' or 'RAS': which way the patient's left,
posterior and superior point), ``label`` (the airway's value in a multi-label map), the ``entry``
{``origin_mm``, optional ``axis``}, named ``targets`` {name: {``point_mm``, ``normal``}},
``provenance`` and (for generated phantoms) ``ground_truth``;
coordinates in a sidecar are always millimetres in the phantom frame (the names say so), whatever
unit the mesh file uses.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from planner.core.errors import MeshError
from planner.world.mesh.readers import mesh_stem


def sidecar_path(mesh_path: str | Path) -> Path:
    """``NAME.json`` beside ``NAME.stl`` (any mesh extension; ``NAME.nii.gz`` and ``NAME.seg.nrrd``
    too)."""
    p = Path(mesh_path)
    return p.with_name(mesh_stem(p) + ".json")


def read_sidecar(mesh_path: str | Path) -> dict | None:
    """The parsed ``NAME.json`` beside ``mesh_path``, or None; MeshError if it is malformed."""
    jp = sidecar_path(mesh_path)
    if not jp.is_file():
        return None
    try:
        side = json.loads(jp.read_text())
    except (OSError, ValueError) as e:
        raise MeshError(f"sidecar {jp.name} is not valid JSON ({e}); fix or delete it") from e
    if not isinstance(side, dict):
        raise MeshError(f"sidecar {jp.name} must hold a JSON object, not {type(side).__name__}")
    units = side.get("units")
    if units is not None and units not in ("mm", "m"):
        raise MeshError(f"sidecar {jp.name}: units must be 'mm' or 'm', got {units!r}")
    frame = side.get("frame")
    if frame is not None and str(frame).upper() not in ("LPS", "RAS"):
        raise MeshError(f"sidecar {jp.name}: frame must be 'LPS' or 'RAS', got {frame!r}")
    label = side.get("label")
    if label is not None and (isinstance(label, bool) or not isinstance(label, int)):
        raise MeshError(f"sidecar {jp.name}: label must be an integer (the airway's value in the label map), got {label!r}")
    _check_entry(side.get("entry"), jp.name)
    _check_targets(side.get("targets") or {}, jp.name)
    return side


def _check_entry(entry: dict | None, name: str) -> None:
    if entry is None:
        return
    try:
        o = np.asarray(entry["origin_mm"], float).reshape(3)
        a = np.asarray(entry.get("axis") if entry.get("axis") is not None else [0, 0, 1.0], float).reshape(3)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise MeshError(f"sidecar {name}: entry needs origin_mm [x, y, z] (and optionally axis [x, y, z])") from e
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(a)) and np.linalg.norm(a) > 1e-9):
        raise MeshError(f"sidecar {name}: entry origin_mm/axis must be finite and axis non-zero")


def _check_targets(targets: dict, name: str) -> None:
    for tname, t in targets.items():
        try:
            np.asarray(t["point_mm"], float).reshape(3)
            if "normal" in t and t["normal"] is not None:
                np.asarray(t["normal"], float).reshape(3)
        except (KeyError, TypeError, ValueError) as e:
            raise MeshError(f"sidecar {name}: target {tname!r} needs point_mm [x, y, z] (and optional normal)") from e


def sidecar_targets(side: dict | None) -> dict:
    """name -> {'point_mm': (3,), 'normal': (3,) unit or None} of the sidecar's targets."""
    out = {}
    for name, t in ((side or {}).get("targets") or {}).items():
        n = t.get("normal")
        n = None if n is None else np.asarray(n, float) / max(np.linalg.norm(n), 1e-12)
        out[name] = {"point_mm": np.asarray(t["point_mm"], float), "normal": n}
    return out
