"""What a batch asks of each phantom, and the keys that make a finished phantom resumable.

The unit of work is one *phantom*: its preparation (collision model, smooth SDF over the routes of
all its targets, the insertion NLP) costs seconds, so every target of a phantom is planned by the
same worker. A :class:`PhantomJob` is plain data that travels to a local process or a Dask worker.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

from planner.core.errors import ConfigError
from planner.core.hashing import settings_fields, sha256_file, sha256_json, sha256_text
from planner.model.tube_tilt import MAX_TUBE_TILT_DEG
from planner.planning.phantom_sweep import DEFAULT_PATCH_MM, SPOT_SIZED
from planner.planning.pipeline import PlanSettings, insertion_settings
from planner.problems.sweep import SweepSettings
from planner.world.mesh.readers import is_mesh_file, supported_suffixes
from planner.world.mesh.sidecar import sidecar_path

BATCH_VERSION = 2
"""Part of every input key: bump when the rows a batch computes would change for the same inputs."""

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
    patch_a_mm: float = DEFAULT_PATCH_MM[0]
    """Semi-axis of the wall patch the jet sweeps, along its u axis, mm (0: the jet's spot radius
    where it lands, planner.planning.phantom_sweep.DEFAULT_PATCH_MM)."""
    patch_b_mm: float = DEFAULT_PATCH_MM[1]
    """Semi-axis of the wall patch along v, mm (0: the jet's spot radius)."""
    sweep_speed_mm_s: float = 5.0
    """Footprint speed of the sweep on the wall, mm/s."""
    tube_tilt_deg: float = 0.0
    """How far the rigid tube may pivot about the entry point, deg (0: on the entry axis)."""

    def __post_init__(self):
        if not isinstance(self.targets, tuple) or not all(isinstance(t, str) and t.strip() for t in self.targets):
            raise ConfigError(f"targets must be a tuple of non-empty names, got {self.targets!r}")
        if not isinstance(self.max_generation, int) or not 1 <= self.max_generation <= 7:
            raise ConfigError(f"max_generation must be an integer in 1..7, got {self.max_generation!r}")
        for k, lo, hi in (("margin_mm", 0.0, 5.0), ("patch_a_mm", 0.1, 50.0), ("patch_b_mm", 0.1, 50.0),
                          ("sweep_speed_mm_s", 0.1, 500.0)):
            v = getattr(self, k)
            if k.startswith("patch_") and v == SPOT_SIZED:
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"{k} must be in [{lo}, {hi}], got {v!r}")
        if not (isinstance(self.tube_tilt_deg, (int, float)) and 0.0 <= self.tube_tilt_deg <= MAX_TUBE_TILT_DEG):
            raise ConfigError(f"tube_tilt_deg must be in [0, {MAX_TUBE_TILT_DEG:g}], got {self.tube_tilt_deg!r}")
        if self.sweep_mode not in SWEEP_MODES:
            raise ConfigError(f"sweep_mode must be one of {'|'.join(SWEEP_MODES)}, got {self.sweep_mode!r}")

    def plan_settings(self) -> PlanSettings:
        """The settings of the one pipeline (planner.planning.pipeline) for every target."""
        sweep = None if self.sweep_mode == "none" else SweepSettings(mode=self.sweep_mode,
                                                                      speed_mm_s=self.sweep_speed_mm_s)
        return PlanSettings(insertion=insertion_settings(self.margin_mm, self.tube_tilt_deg), sweep=sweep,
                            patch_a_mm=self.patch_a_mm, patch_b_mm=self.patch_b_mm)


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


def find_meshes(folder: str | Path) -> list[Path]:
    """Mesh files directly in ``folder`` (the formats load_phantom reads; sidecars are not meshes),
    sorted by name. ConfigError if the folder is missing or holds none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"{folder} is not a folder; give the folder that holds the phantom meshes")
    # a mesh-like name that cannot be read (a dangling or looping link, a folder) is kept: its
    # phantom gets a row with reason 'mesh' instead of vanishing from the table
    meshes = sorted(p for p in folder.iterdir() if is_mesh_file(p))
    if not meshes:
        raise ConfigError(f"no mesh files ({', '.join(supported_suffixes())}) in {folder}; put the phantoms there or "
                          f"make some with 'espin phantom generate --seed 1..5 --out {folder}'")
    return meshes


def absolute_mesh_path(path: Path) -> str:
    """``path`` with its links resolved, or made absolute where they cannot be (a link loop)."""
    try:
        return str(path.resolve())
    except (OSError, RuntimeError):
        return str(path.absolute())


def mesh_bytes(path: str | Path) -> int:
    """The size of a mesh file, 0 when it cannot be read."""
    try:
        return Path(path).stat().st_size
    except OSError:
        return 0


def safe_name(text: str) -> str:
    """A file-name-safe version of a phantom or target name (keeps letters, digits, . _ @ -)."""
    s = re.sub(r"[^A-Za-z0-9._@-]+", "_", text).strip("._") or "_"
    return s[:120]


def input_key(mesh_path: Path, robot_sha256: str, settings: BatchSettings) -> str:
    """sha256 of everything a phantom's rows depend on: the mesh bytes, its sidecar (if any), the
    robot, the batch settings and :data:`BATCH_VERSION`. An untilted batch's settings are hashed
    without ``tube_tilt_deg`` (its default), so the keys of untilted batches do not depend on it."""
    side = sidecar_path(mesh_path)
    asked = settings_fields(settings, omit_if_default=("tube_tilt_deg",))
    return sha256_json({
        "mesh": _sha256_or_error(mesh_path),
        "sidecar": sha256_file(side) if side.is_file() else None,
        "robot": robot_sha256,
        "settings": asked,
        "batch_version": BATCH_VERSION,
    })


def _sha256_or_error(path: Path) -> str:
    """sha256 of a file, or what stops it being read (its job then ends in a 'mesh' row)."""
    try:
        return sha256_file(path)
    except OSError as e:
        return f"unreadable: {e.strerror or e}"


def item_key(phantom_key: str, target_spec: str) -> str:
    """The key of one phantom x target item."""
    return sha256_text(f"{phantom_key}:{target_spec}")
