"""The airway tree as data: extraction settings, named branches (centreline, radii, statistics)
and the tree that holds them, with its JSON form for the disk cache. Built by
:func:`planner.world.airway.airway.build_tree`; all geometry in mm, phantom frame.

Branch statistics (``min_radius_mm``, ``mean_radius_mm``, ``direction``) are taken over the branch's
*core*: its points more than the junction radius away from either junction, where the lumen is a
tube and not a bifurcation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from planner.core.errors import ConfigError, MeshError
from planner.world.airway.lobar_names import confidence_level
from planner.world.airway.version import AIRWAY_VERSION


@dataclass(frozen=True)
class TreeSettings:
    """How the centreline tree is extracted."""

    pitch_mm: float = 0.5
    """Voxel size, mm. 0.5 mm resolves generation-3 bronchi (radius ~2.9 mm, ~6 voxels across)."""
    spur_mm: float = 1.5
    """A leaf is a spur if its tip reaches less than this beyond the lumen radius at its junction, mm."""
    smooth_window: int = 7
    """Moving-average window (points) applied to skeleton paths to remove voxel staircase."""
    target_voxels: int = 16_000_000
    """On large meshes the pitch grows until the grid has at most this many voxels (a whole-thorax
    segmentation gets ~0.7 mm): cost stays bounded, and since rays re-centre the centreline and
    measure the radii, the pitch only has to resolve the topology of the branches that matter."""
    max_voxels: int = 120_000_000
    """Refuse (MeshError) grids larger than this instead of running out of memory."""

    def __post_init__(self):
        if not 0.1 <= float(self.pitch_mm) <= 3.0:
            raise ConfigError(f"pitch_mm must be in 0.1..3.0 mm, got {self.pitch_mm!r}")
        if not 0.0 <= float(self.spur_mm) <= 20.0:
            raise ConfigError(f"spur_mm must be in 0..20 mm, got {self.spur_mm!r}")
        if not isinstance(self.smooth_window, int) or not 1 <= self.smooth_window <= 51:
            raise ConfigError(f"smooth_window must be an integer 1..51, got {self.smooth_window!r}")
        if int(self.target_voxels) < 1000:
            raise ConfigError(f"target_voxels must be at least 1000, got {self.target_voxels!r}")
        if int(self.max_voxels) < 1000:
            raise ConfigError(f"max_voxels must be at least 1000, got {self.max_voxels!r}")


@dataclass(frozen=True)
class Branch:
    """One airway branch, from its parent junction (or the entry) to its end."""

    name: str
    """Anatomical name (Trachea, RMB, ...) or systematic id (B1.2)."""
    parent: str | None
    """Name of the parent branch (None for the trachea)."""
    generation: int
    """0 for the trachea, parent's + 1 below."""
    points_mm: np.ndarray
    """(M, 3) centreline from the parent junction (or the entry) towards the tip, mm."""
    radius_mm: np.ndarray
    """(M,) lumen radius at each centreline point (distance to the wall), mm."""
    length_mm: float
    """Arc length of ``points_mm``, mm."""
    min_radius_mm: float
    """Smallest radius over the core (away from junctions), mm."""
    mean_radius_mm: float
    """Mean radius over the core, mm."""
    direction: np.ndarray
    """(3,) unit: the core's principal direction, pointing towards the tip."""
    branching_angle_rad: float | None
    """Angle between this branch's direction and its parent's (None for the trachea), rad."""
    children: tuple = ()
    """Names of the child branches."""
    core: tuple = (0, 0)
    """Index range [start, stop) of ``points_mm`` used for the statistics."""
    name_confidence: float = 1.0
    """How sure the name is, 0..1 (how clearly the anatomical cues agreed; 1 for a ground-truth
    name); :func:`planner.world.airway.lobar_names.confidence_level` gives high/medium/low."""

    @property
    def confidence_level(self) -> str:
        """'high', 'medium' or 'low': ``name_confidence`` in words."""
        return confidence_level(self.name_confidence)

    def summary(self) -> dict:
        """The ``espin phantom info --json`` branch object (contract) plus direction/angle and the
        name's confidence."""
        return {
            "name": self.name, "parent": self.parent, "generation": self.generation,
            "length_mm": round(self.length_mm, 3), "min_radius_mm": round(self.min_radius_mm, 3),
            "mean_radius_mm": round(self.mean_radius_mm, 3),
            "direction": [round(float(v), 5) for v in self.direction],
            "branching_angle_deg": None if self.branching_angle_rad is None
            else round(math.degrees(self.branching_angle_rad), 2),
            "confidence": round(float(self.name_confidence), 3), "confidence_level": self.confidence_level,
        }


@dataclass(frozen=True)
class AirwayTree:
    """The branches of an airway, parents before children, the trachea first."""

    branches: list
    """list of Branch."""
    entry_origin_mm: np.ndarray
    """(3,) where the centreline starts (the entry), mm."""
    settings: TreeSettings = field(default_factory=TreeSettings)
    """How it was extracted."""
    warnings: list = field(default_factory=list)
    """Loops broken, spurs pruned beyond the usual, ..."""
    target_points: dict = field(default_factory=dict)
    """name -> {'point_mm', 'normal'}: the wall point straight ahead of each branch end (or {})."""

    def names(self) -> list[str]:
        return [b.name for b in self.branches]

    def branch(self, name: str) -> Branch:
        """The branch called ``name``; MeshError listing the valid names otherwise."""
        for b in self.branches:
            if b.name == name:
                return b
        raise MeshError(f"no branch {name!r} in this airway; branches are: {', '.join(self.names())}")

    def ancestors(self, name: str) -> list[Branch]:
        """Branches from the trachea down to ``name`` (inclusive)."""
        chain = [self.branch(name)]
        while chain[-1].parent is not None:
            chain.append(self.branch(chain[-1].parent))
        return chain[::-1]

    def path_to(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """Centreline from the entry to the end of branch ``name``: (points_mm (P, 3), radius_mm (P,))."""
        pts, rad = [], []
        for i, b in enumerate(self.ancestors(name)):
            s = 0 if i == 0 else 1  # a child's first point is its parent's last (the junction)
            pts.append(b.points_mm[s:])
            rad.append(b.radius_mm[s:])
        return np.vstack(pts), np.concatenate(rad)

    def suggested_targets(self, robot_diameter_mm: float = 5.0, max_generation: int = 3) -> list[dict]:
        """Branches the robot could enter by diameter: generation 1..``max_generation`` whose whole
        path from the entry is wider than ``robot_diameter_mm`` (core minimum radius). Each is
        {'name', 'branch', 'generation', 'point_mm' (the wall point ahead of the branch end, else the
        centreline end), 'normal' (inward, or None), 'approach_mm' (centreline end), 'min_diameter_mm'
        (narrowest core diameter on the way), 'name_confidence', 'confidence_level'}."""
        if robot_diameter_mm <= 0:
            raise ConfigError(f"robot_diameter_mm must be positive, got {robot_diameter_mm!r}")
        out = []
        for b in self.branches:
            if not 1 <= b.generation <= max_generation:
                continue
            narrowest = min(2 * a.min_radius_mm for a in self.ancestors(b.name))
            if narrowest < robot_diameter_mm:
                continue
            tp = self.target_points.get(b.name)
            out.append({
                "name": b.name, "branch": b.name, "generation": b.generation,
                "point_mm": (tp["point_mm"] if tp else b.points_mm[-1]).tolist(),
                "normal": None if not tp or tp.get("normal") is None else np.asarray(tp["normal"]).tolist(),
                "approach_mm": b.points_mm[b.core[1] - 1].tolist(),
                "min_diameter_mm": round(float(narrowest), 3),
                "name_confidence": round(float(b.name_confidence), 3), "confidence_level": b.confidence_level,
            })
        return out

    # ---- (de)serialisation for the disk cache (JSON, no pickle)
    def to_json(self) -> dict:
        return {
            "version": AIRWAY_VERSION,
            "entry_origin_mm": self.entry_origin_mm.tolist(),
            "warnings": list(self.warnings),
            "target_points": {k: {"point_mm": np.asarray(v["point_mm"]).tolist(),
                                  "normal": None if v.get("normal") is None else np.asarray(v["normal"]).tolist()}
                              for k, v in self.target_points.items()},
            "branches": [{
                "name": b.name, "parent": b.parent, "generation": b.generation,
                "points_mm": b.points_mm.tolist(), "radius_mm": b.radius_mm.tolist(),
                "length_mm": b.length_mm, "min_radius_mm": b.min_radius_mm, "mean_radius_mm": b.mean_radius_mm,
                "direction": b.direction.tolist(), "branching_angle_rad": b.branching_angle_rad,
                "children": list(b.children), "core": list(b.core), "name_confidence": b.name_confidence}
                for b in self.branches],
        }

    @classmethod
    def from_json(cls, d: dict, settings: TreeSettings) -> AirwayTree:
        brs = [Branch(name=b["name"], parent=b["parent"], generation=b["generation"],
                      points_mm=np.asarray(b["points_mm"], float), radius_mm=np.asarray(b["radius_mm"], float),
                      length_mm=b["length_mm"], min_radius_mm=b["min_radius_mm"], mean_radius_mm=b["mean_radius_mm"],
                      direction=np.asarray(b["direction"], float), branching_angle_rad=b["branching_angle_rad"],
                      children=tuple(b["children"]), core=tuple(b["core"]),
                      name_confidence=float(b["name_confidence"])) for b in d["branches"]]
        tps = {k: {"point_mm": np.asarray(v["point_mm"], float),
                   "normal": None if v["normal"] is None else np.asarray(v["normal"], float)}
               for k, v in d.get("target_points", {}).items()}
        return cls(branches=brs, entry_origin_mm=np.asarray(d["entry_origin_mm"], float), settings=settings,
                   warnings=list(d.get("warnings", [])), target_points=tps)
