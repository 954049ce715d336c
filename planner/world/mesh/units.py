"""The unit a mesh file is in: 'mm' or 'm', declared by its sidecar or told from its size (an
adult airway tree spans 100-300 mm, so a mesh 0.05-0.6 units across is in metres)."""

from __future__ import annotations

from planner.core.errors import MeshError

AIRWAY_SPAN_MM = (40.0, 600.0)
"""Largest bounding-box extent of a plausible airway mesh in mm (a lone trachea to a whole tree)."""


def detect_units(extent: float, declared: str | None, name: str) -> tuple[str, float, list[str]]:
    """(units, scale to mm, warnings) from the largest bbox extent in file units; ``declared`` is
    the sidecar's ``units`` (or None), ``name`` the file name for messages."""
    if declared == "mm":
        return "mm", 1.0, []
    if declared == "m":
        return "m", 1000.0, [f"{name}: units 'm' from the sidecar: scaled by 1000 to mm"]
    lo, hi = AIRWAY_SPAN_MM
    if lo <= extent <= hi:
        return "mm", 1.0, []
    if lo / 1000.0 <= extent <= hi / 1000.0:
        return "m", 1000.0, [f"{name}: spans {extent:.3g} units, an airway tree in metres: scaled by 1000 to mm"]
    raise MeshError(f"{name} spans {extent:.4g} units across: neither an airway in mm ({lo:g}-{hi:g}) nor in m; "
                    "give \"units\" in a sidecar NAME.json")
