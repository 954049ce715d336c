"""The plan file (contract ``espin.plan/1``): types, JSON schema validation, atomic load/save.

A plan for a robot of three bending sections is ``espin.plan/2``: the same file with the columns
``theta3_rad`` and ``ticks3`` on every segment and a ``section3`` tick map in its calibration
block (:data:`FORMAT_3`). A plan without them is ``espin.plan/1``, written exactly as before, so
every 2-section plan and reader is unchanged; a /1 reader refuses a /2 file by its format.

A plan is a list of segments (``insertion`` then ``sweep``), each a table of equal-length knot
columns (``t_s``, ``depth_mm``, ``roll_rad``, ``theta1_rad``, ``theta2_rad``, ``ticks1``,
``ticks2``, plus ``tip_mm``/``base2phantom`` for insertion and ``footprint_mm`` for sweep), and the
certificate that exact FCL collision checking gave it. JSON only, never pickle.

Jet phases: an optional boolean column ``jet`` says, per knot, whether the high voltage (the
electrospinning jet) is on from that knot to the next; the executor switches it at the changes.
A segment without the column has its kind's default (:data:`JET_DEFAULT`: off during an
insertion, on during a sweep), so a plan without the column reads the same; readers that do
not know the column ignore it (the schema allows extra columns), which is why the format stays
``espin.plan/1``. The sweep
planner writes it for every sweep: its lead-in from the start pose to the target is jet-off.

Tube tilt: optional constant columns ``tilt_x_rad``/``tilt_y_rad`` on every segment of a plan
whose rigid tube pivots about the entry point (``base2phantom = entry2phantom @
base2entry(depth_mm, roll_rad, tilt_x_rad, tilt_y_rad)``, planner.model.kinematics), and the
phantom block's ``tube_tilt_limit_rad`` (how far the planner was allowed to tilt it) and
``frame`` (LPS/RAS, for the operator's words). Absent, the tilt is 0: the tube on the entry axis,
so an untilted plan needs no new columns and the format stays ``espin.plan/1``. A
reader that does not know the columns but recomputes ``base2phantom`` from depth and roll finds
a tilted plan inconsistent and refuses it, rather than certifying a tube the plan does not hold
(see docs/planning.md).

The certificate's digest (``certificate.digest``, :func:`plan_digest`): sha256 over a canonical
JSON of what the certificate vouches for, every knot of every segment, the robot (sha256 and
parameters), the phantom (mesh sha256, units, entry frame, tilt limit, frame) or the bench, the
tick calibration and the certificate's own fields. Edit any of these after certification and the
digest no longer matches: ``espin check`` says so and ``espin execute`` refuses the file. The mesh
paths (``path``, ``path_abs``, ``path_rel``) are outside it: a mesh may move, its sha256 may not.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path

import jsonschema
import numpy as np

from planner.core.atomic import atomic_write_json, plain
from planner.core.errors import PlanFileError
from planner.core.hashing import sha256_json
from planner.core.version import __version__

FORMAT = "espin.plan/1"
FORMAT_3 = "espin.plan/2"
"""The format of a plan for a 3-section robot (:data:`THIRD_SECTION_COLUMNS` on every segment)."""
FORMATS = (FORMAT, FORMAT_3)
SCALAR_COLUMNS = ("t_s", "depth_mm", "roll_rad", "theta1_rad", "theta2_rad")
INT_COLUMNS = ("ticks1", "ticks2", "ticks3")
THIRD_SECTION_COLUMNS = ("theta3_rad", "ticks3")
"""The columns a 3-section plan (``espin.plan/2``) adds to every segment."""
BOOL_COLUMNS = ("jet",)
TILT_COLUMNS = ("tilt_x_rad", "tilt_y_rad")
"""Optional constant columns of a plan whose tube is tilted about the entry point (absent: 0)."""
JET_DEFAULT = {"insertion": False, "sweep": True}
"""Whether the jet is on at a knot of a segment that has no ``jet`` column, by kind."""
REQUIRED_COLUMNS = SCALAR_COLUMNS + INT_COLUMNS[:2]
KIND_COLUMNS = {"insertion": ("tip_mm", "base2phantom"), "sweep": ("footprint_mm",)}
MESH_PATH_KEYS = ("path", "path_abs", "path_rel")
"""The phantom block's paths of the mesh: as given, absolute, relative to the plan file's folder.
Not in the digest (the mesh is identified by its sha256)."""


@lru_cache(maxsize=1)
def plan_schema() -> dict:
    """The JSON Schema of espin.plan/1 (planner/data/plan.schema.json)."""
    return json.loads(resources.files("planner").joinpath("data").joinpath("plan.schema.json").read_text())


def bend_columns(knots: dict, n_sections: int) -> np.ndarray:
    """(K, n) float: the columns ``theta1_rad`` .. ``theta{n}_rad`` of a knot table ``knots``, rad."""
    return np.column_stack([np.asarray(knots[f"theta{k + 1}_rad"], float) for k in range(n_sections)])

@dataclass
class Segment:
    """One motion segment. ``knots`` maps column name -> numpy array with the knot index first:
    scalars (K,), ``tip_mm`` (K, 3), ``base2phantom`` (K, 4, 4), ``footprint_mm`` (K, 2)."""

    kind: str
    knots: dict[str, np.ndarray]

    def __post_init__(self):
        if self.kind not in KIND_COLUMNS:
            raise PlanFileError(f"segment kind must be 'insertion' or 'sweep', got {self.kind!r}")
        missing = [c for c in REQUIRED_COLUMNS + KIND_COLUMNS[self.kind] if c not in self.knots]
        third = [c for c in THIRD_SECTION_COLUMNS if c in self.knots]
        if third:
            missing += [c for c in THIRD_SECTION_COLUMNS if c not in self.knots]
        if missing:
            raise PlanFileError(f"{self.kind} segment lacks knot columns {missing}")
        self.knots = {k: np.asarray(v) for k, v in self.knots.items()}
        lengths = {k: len(v) for k, v in self.knots.items()}
        if len(set(lengths.values())) != 1:
            raise PlanFileError(f"{self.kind} segment columns differ in length: {lengths}")
        if self.kind == "insertion":
            self.knots["base2phantom"] = self.knots["base2phantom"].reshape(-1, 4, 4)

    def __len__(self) -> int:
        return len(self.knots["t_s"])

    @property
    def n_sections(self) -> int:
        """Bending sections the segment drives: 3 with ``theta3_rad``, else 2."""
        return 3 if "theta3_rad" in self.knots else 2

    def bends(self) -> np.ndarray:
        """(K, n) float: the bends ``theta1_rad``, ``theta2_rad`` (, ``theta3_rad``) at each knot, rad."""
        return bend_columns(self.knots, self.n_sections)

    @property
    def jet(self) -> np.ndarray:
        """(K,) bool: the jet on from each knot to the next (the column, or the kind's default)."""
        if "jet" in self.knots:
            return np.asarray(self.knots["jet"], bool)
        return np.full(len(self), JET_DEFAULT[self.kind], bool)

    def to_dict(self) -> dict:
        out = {}
        for k, v in self.knots.items():
            if k in INT_COLUMNS:
                out[k] = [int(x) for x in v]
            elif k in BOOL_COLUMNS:
                out[k] = [bool(x) for x in v]
            elif k == "base2phantom":
                out[k] = np.asarray(v, float).reshape(len(v), 16).tolist()
            else:
                out[k] = np.asarray(v, float).tolist()
        return {"kind": self.kind, "knots": out}

    @classmethod
    def from_dict(cls, d: dict) -> Segment:
        knots = {}
        for k, v in d["knots"].items():
            arr = np.asarray(v, dtype=np.int64 if k in INT_COLUMNS else bool if k in BOOL_COLUMNS else float)
            if k == "base2phantom":
                arr = arr.reshape(-1, 4, 4)
            knots[k] = arr
        return cls(kind=d["kind"], knots=knots)


@dataclass
class Plan:
    """A whole plan. ``robot`` = {sha256, parameters, source}; ``phantom`` = {path, sha256, units,
    entry2phantom} or ``bench`` = {standoff_mm}; ``certificate`` = {ok, checker, min_clearance_mm,
    samples, ...}."""

    robot: dict
    target: dict
    segments: list[Segment]
    certificate: dict
    metrics: dict = field(default_factory=dict)
    solver: dict = field(default_factory=dict)
    phantom: dict | None = None
    bench: dict | None = None
    calibration: dict | None = None
    created_utc: str = field(default_factory=lambda: _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))

    def segment(self, kind: str) -> Segment | None:
        """The first segment of ``kind`` or None."""
        return next((s for s in self.segments if s.kind == kind), None)

    def __post_init__(self):
        counts = {s.n_sections for s in self.segments}
        if len(counts) > 1:
            raise PlanFileError("plan segments disagree on the bending sections: some carry theta3_rad, some do not")

    @property
    def n_sections(self) -> int:
        """Bending sections the plan drives: 3 when its segments carry ``theta3_rad``, else 2."""
        return self.segments[0].n_sections if self.segments else 2

    @property
    def format(self) -> str:
        """``espin.plan/1`` for 2 sections, ``espin.plan/2`` for 3."""
        return FORMAT_3 if self.n_sections == 3 else FORMAT

    def to_dict(self) -> dict:
        d = {
            "format": self.format,
            "espin_version": __version__,
            "created_utc": self.created_utc,
            "robot": self.robot,
            "target": self.target,
            "segments": [s.to_dict() for s in self.segments],
            "certificate": self.certificate,
            "metrics": self.metrics,
            "solver": self.solver,
        }
        for k in ("phantom", "bench", "calibration"):
            if getattr(self, k) is not None:
                d[k] = getattr(self, k)
        return plain(d)

    @classmethod
    def from_dict(cls, d: dict) -> Plan:
        validate_plan_dict(d)
        return cls(
            robot=d["robot"], target=d["target"], segments=[Segment.from_dict(s) for s in d["segments"]],
            certificate=d["certificate"], metrics=d.get("metrics", {}), solver=d.get("solver", {}),
            phantom=d.get("phantom"), bench=d.get("bench"), calibration=d.get("calibration"),
            created_utc=d.get("created_utc", ""),
        )


def validate_plan_dict(d: dict) -> None:
    """Raise PlanFileError (one line: where and what) unless ``d`` follows espin.plan/1 (or /2)."""
    if not isinstance(d, dict) or d.get("format") not in FORMATS:
        got = d.get("format") if isinstance(d, dict) else type(d).__name__
        raise PlanFileError(f"not an espin plan: format is {got!r}, expected {FORMAT!r} (or {FORMAT_3!r})")
    validator = jsonschema.Draft202012Validator(plan_schema())
    err = jsonschema.exceptions.best_match(validator.iter_errors(d))
    if err is not None:
        where = "/".join(str(p) for p in err.absolute_path) or "<top>"
        raise PlanFileError(f"plan does not match {d['format']} at {where}: {err.message[:200]}")
    for i, s in enumerate(d["segments"]):
        lengths = {k: len(v) for k, v in s["knots"].items()}
        if len(set(lengths.values())) != 1:
            raise PlanFileError(f"plan segment {i} ({s['kind']}): knot columns differ in length {lengths}")


def _digest_body(d: dict) -> dict:
    """What the digest covers, from a plan's ``to_dict()``."""
    phantom = d.get("phantom")
    return {
        "format": d["format"],
        "robot": {k: d["robot"].get(k) for k in ("sha256", "parameters")},
        "segments": d["segments"],
        "phantom": None if phantom is None else {k: v for k, v in phantom.items() if k not in MESH_PATH_KEYS},
        "bench": d.get("bench"),
        "calibration": d.get("calibration"),
        "certificate": {k: v for k, v in d["certificate"].items() if k != "digest"},
    }


def plan_digest(plan: Plan) -> str:
    """Hex sha256 of the canonical JSON of what ``plan``'s certificate certifies (the module's
    docstring says what that is); the same before saving and after loading."""
    return sha256_json(_digest_body(plan.to_dict()))


def seal(plan: Plan) -> Plan:
    """Store :func:`plan_digest` in ``plan``'s certificate (in place; returns ``plan``): call it
    last, when the plan holds everything its certificate was made for."""
    plan.certificate = {**plan.certificate, "digest": plan_digest(plan)}
    return plan


def digest_state(plan: Plan) -> str:
    """'ok' (the digest matches the content), 'missing' (a plan made before certificates carried
    one) or 'mismatch' (the plan was changed after certification)."""
    recorded = (plan.certificate or {}).get("digest")
    if recorded is None:
        return "missing"
    return "ok" if recorded == plan_digest(plan) else "mismatch"


DIGEST_MISMATCH = "the certificate's digest does not match the plan's content: it was changed after certification"
"""The finding (and the refusal) for a plan whose digest does not match."""


def check_digest(plan: Plan, name: str = "PLAN") -> None:
    """PlanFileError (exit 4, one line naming ``espin check``) unless ``plan``'s digest matches its
    content; ``name`` is the plan file as the user gave it."""
    state = digest_state(plan)
    if state == "mismatch":
        raise PlanFileError(f"{name}: {DIGEST_MISMATCH}; run 'espin check {name}' to see what is wrong, or plan again")
    if state == "missing":
        raise PlanFileError(f"{name}: the certificate carries no digest (an older espin made it), so nothing binds it "
                            f"to these knots; run 'espin check {name} --seal' to re-certify it and record one, "
                            "or plan again")


def with_mesh_paths(d: dict, plan_path: str | Path) -> dict:
    """Plan dict ``d`` with its phantom block's ``path_rel``: the mesh (``path_abs``) relative to
    the folder of ``plan_path``, where the plan file goes (unchanged without a phantom or
    ``path_abs``, or when no relative path exists, another drive)."""
    ph = d.get("phantom")
    if not ph or not ph.get("path_abs"):
        return d
    try:
        rel = os.path.relpath(ph["path_abs"], Path(plan_path).absolute().parent)
    except ValueError:
        return d
    return {**d, "phantom": {**ph, "path_rel": Path(rel).as_posix()}}


def save_plan(plan: Plan, path: str | Path) -> Path:
    """Validate and write atomically (temporary file + rename), with the mesh's path relative to
    the plan file (:func:`with_mesh_paths`). PlanFileError for a sealed plan whose digest no
    longer matches: espin never writes a certificate for other knots than it certified."""
    if digest_state(plan) == "mismatch":
        raise PlanFileError(f"not writing {path}: {DIGEST_MISMATCH}")
    d = with_mesh_paths(plan.to_dict(), path)
    validate_plan_dict(d)
    return atomic_write_json(path, d)


def load_plan(path: str | Path) -> Plan:
    """Read and validate a plan file; PlanFileError with a one-line reason otherwise."""
    p = Path(path)
    if not p.is_file():
        raise PlanFileError(f"plan file not found: {p}; make one with 'espin plan'")
    try:
        d = json.loads(p.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PlanFileError(f"{p}: not valid JSON ({e}); the file is damaged, plan again") from None
    return Plan.from_dict(d)


def robot_block(robot) -> dict:
    """The ``robot`` block of a plan for a planner.model.robot.Robot."""
    return {"sha256": robot.sha256, "parameters": robot.to_dict(), "source": robot.source}
