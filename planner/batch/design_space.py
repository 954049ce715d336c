"""The robot designs of ``espin design``: a grid of changes to robot.toml, and whether each design
can be built at all.

A *field* is a number in robot.toml, named by its dotted key (``body.outer_diameter_mm``,
``sections.bend_limit_deg`` for both sections, ``joint.N``, ...) or by one of the short names a
designer uses (:data:`ALIASES`): ``bend_limit_deg`` (both sections), ``section_length_mm`` (both
sections: a whole number of joints of the robot's pitch), ``outer_diameter_mm`` (the body, the
rigid tube it rides on, and the tendon radius in proportion), ``section_plane_offset_deg`` (the
angle between consecutive sections' bending planes, 0 to 180: the later sections' ``plane`` keys
are dropped so that the offset sets them), ``n_sections`` (2 or 3 bending sections: a third is a
copy of the last one, its plane set by the offset, after another connector; one servo each).
``tube_tilt_deg`` is a planning option, not a robot field (the rigid tube may pivot about the entry
point).

A design the joint cannot build is refused with the reason, from the joint-profile equations
(planner.model.joint_profile): each joint must turn its share of the section's bend within the
angle at which the non-circular contour closes (beyond it the contact traces cross), and the two
contact points, S = N L apart, must lie inside the body.
"""

from __future__ import annotations

import copy
import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import tomli_w

from planner.core.errors import ConfigError, EspinError
from planner.core.hashing import sha256_json
from planner.core.settings_file import read_toml
from planner.model.joint_profile import closing_angle_rad, critical_N
from planner.model.robot import (
    DEFAULT_ROBOT_TOML,
    PAPER_PLANE_OFFSET_DEG,
    SECTION_COUNTS,
    Robot,
    robot_from_dict,
)
from planner.model.tube_tilt import MAX_TUBE_TILT_DEG

ALIASES = {
    "bend_limit_deg": "sections.bend_limit_deg",
    "section_length_mm": "sections.length_mm",
    "outer_diameter_mm": "body.outer_diameter_mm",
    "section_plane_offset_deg": "body.section_plane_offset_deg",
}
"""Short field names -> the robot.toml key they change (see the module docstring)."""

OPTIONAL_FIELDS = {"body.section_plane_offset_deg": PAPER_PLANE_OFFSET_DEG}
"""robot.toml keys a file may leave out (the robot then has this value): they can be varied anyway."""

SECTION_COUNT_FIELD = "n_sections"
"""The field that sets how many [[sections]] the robot has (not a key of robot.toml: its tables)."""

PLANNING_FIELDS = {"tube_tilt_deg": (0.0, MAX_TUBE_TILT_DEG)}
"""Fields that are planning options, not robot parameters, with their allowed range."""


@dataclass(frozen=True)
class Design:
    """One robot design: the values of the varied fields, and the robot they make (or why not)."""

    id: str
    """Short stable name: ``d`` + the first 8 hex digits of the hash of the values."""
    values: tuple[tuple[str, float], ...]
    """(field, value) of every varied field, in the order given on the command line."""
    toml: dict
    """The robot.toml table of the design (degrees and mm, as in the file)."""
    robot: Robot | None
    """The validated robot, or None when the design cannot be built."""
    refusal: str
    """Why the design cannot be built ('' when it can)."""
    tube_tilt_deg: float = 0.0
    """How far the rigid tube may pivot about the entry point, deg (a planning option)."""

    @property
    def buildable(self) -> bool:
        return self.robot is not None

    def value(self, field: str) -> float | None:
        return dict(self.values).get(field)

    def label(self) -> str:
        """'bend_limit_deg=40 section_length_mm=28'."""
        return " ".join(f"{k}={v:g}" for k, v in self.values)


def parse_vary(items: list[str]) -> list[tuple[str, list[float]]]:
    """``['bend_limit_deg=30,40', 'joint.N=0.5,0.6']`` -> [(field, values)], ConfigError naming the
    item that is not FIELD=V1,V2,..."""
    out, seen = [], set()
    for item in items:
        field, sep, vals = item.partition("=")
        field = field.strip()
        try:
            values = [float(v) for v in vals.split(",") if v.strip()]
        except ValueError:
            values = []
        if not sep or not field or not values or not all(math.isfinite(v) for v in values):
            raise ConfigError(f"--vary {item!r}: give FIELD=V1,V2,... with numbers, e.g. bend_limit_deg=30,40,50")
        if field in seen:
            raise ConfigError(f"--vary {field} is given twice; list all its values in one --vary")
        seen.add(field)
        out.append((field, list(dict.fromkeys(values))))
    if not out:
        raise ConfigError("give at least one --vary FIELD=V1,V2,... (e.g. --vary bend_limit_deg=30,40,50)")
    return out


def _set(table: dict, key: str, value: float, source: str) -> None:
    """Set dotted ``key`` of a robot.toml table (``sections.X`` sets X in every section)."""
    parts = key.split(".")
    if parts[0] == "sections" and len(parts) == 2:
        for s in table["sections"]:
            if parts[1] == "length_mm":
                joints = value / table["body"]["joint_pitch_mm"]
                if abs(joints - round(joints)) > 1e-9 or round(joints) < 1:
                    raise ConfigError(f"section_length_mm = {value:g} is not a whole number of "
                                      f"{table['body']['joint_pitch_mm']:g} mm joints")
                s["joints"] = int(round(joints))
            elif parts[1] in s and isinstance(s[parts[1]], (int, float)) and not isinstance(s[parts[1]], bool):
                s[parts[1]] = _like(s[parts[1]], value, key)
            else:
                raise ConfigError(f"--vary {key}: sections have no numeric field {parts[1]!r} ({source})")
        table["body"]["segments"] = 1 + sum(s["joints"] for s in table["sections"])
        return
    node = table
    for p in parts[:-1]:
        node = node.get(p) if isinstance(node, dict) else None
        if not isinstance(node, dict):
            raise ConfigError(f"--vary {key}: no table {p!r} in {source}")
    leaf = parts[-1]
    if leaf not in node and key in OPTIONAL_FIELDS:
        node[leaf] = float(OPTIONAL_FIELDS[key])
    if key == "body.section_plane_offset_deg":
        for sec in table["sections"][1:]:  # the offset sets the later sections' planes
            sec.pop("plane", None)
    if leaf not in node or isinstance(node[leaf], bool) or not isinstance(node[leaf], (int, float)):
        raise ConfigError(f"--vary {key}: not a numeric field of {source} (fields look like body.outer_diameter_mm)")
    node[leaf] = _like(node[leaf], value, key)


def _set_section_count(table: dict, value: float) -> None:
    """Give ``table`` ``value`` [[sections]]: drop the distal ones, or append copies of the last
    (named sectionK, no ``plane`` key so that the plane offset sets its plane)."""
    if value != int(value) or int(value) not in SECTION_COUNTS:
        raise ConfigError(f"n_sections = {value:g}: a robot has 2 or 3 bending sections (one servo each at the rig)")
    secs = table["sections"]
    if int(value) != len(secs):  # the design's robot.toml says what it is
        table["name"] = f"{table.get('name', 'robot')} ({int(value)} sections)"
    del secs[int(value):]
    while len(secs) < int(value):
        extra = {k: v for k, v in secs[-1].items() if k != "plane"}
        secs.append({**extra, "name": f"section{len(secs) + 1}"})
    table["body"]["segments"] = 1 + sum(s["joints"] for s in secs)


def _like(old, value: float, key: str):
    """``value`` as the type the file holds (an integer field stays an integer)."""
    if isinstance(old, int):
        if value != int(value):
            raise ConfigError(f"--vary {key}: {value:g} must be a whole number")
        return int(value)
    return float(value)


def apply(base: dict, changes: list[tuple[str, float]], source: str) -> dict:
    """A copy of robot.toml table ``base`` with ``changes`` (field, value) made."""
    table = copy.deepcopy(base)
    for field, value in changes:
        if field == SECTION_COUNT_FIELD:
            _set_section_count(table, value)
            continue
        key = ALIASES.get(field, field)
        _set(table, key, value, source)
        if key == "body.outer_diameter_mm":
            # The rigid tube is sized to the body it carries, and the tendon lumens keep their place
            # between the central lumen and the wall.
            old = base["body"]["outer_diameter_mm"]
            table["body"]["rigid_tube_diameter_mm"] = float(value)
            table["actuation"]["tendon_radius_mm"] = float(base["actuation"]["tendon_radius_mm"] * value / old)
    return table


def buildability(robot: Robot) -> str:
    """'' if the joint of ``robot`` can make its sections' bends, else why not (one line)."""
    s = robot.contact_distance_mm
    if s >= robot.outer_diameter_mm:
        return (f"the joint's contact points are S = N L = {s:.2f} mm apart, wider than the "
                f"{robot.outer_diameter_mm:g} mm body")
    theta_c = closing_angle_rad(robot.N)
    for sec in robot.sections:
        per_joint = sec.bend_limit_rad / sec.joints
        if per_joint > theta_c:
            return (f"{sec.name} needs {math.degrees(per_joint):.1f}° a joint for ±{math.degrees(sec.bend_limit_rad):g}° "
                    f"over {sec.joints} joints, beyond the ±{math.degrees(theta_c):.1f}° at which the N = {robot.N:g} "
                    f"contour closes; use more joints or N >= {critical_N(per_joint):.3f}")
    return ""


def joint_parameters(robot: Robot) -> dict:
    """What a designer prints: N, S = N L, the contour's closing angle, the per-joint rotation the
    sections need, and the critical N for that rotation."""
    per_joint = max(s.bend_limit_rad / s.joints for s in robot.sections)
    return {"N": robot.N, "L_mm": robot.joint_pitch_mm, "S_mm": robot.contact_distance_mm,
            "closing_angle_deg": math.degrees(closing_angle_rad(robot.N)),
            "per_joint_rotation_deg": math.degrees(per_joint), "critical_N_for_it": critical_N(per_joint),
            "joints_per_section": [s.joints for s in robot.sections],
            "outer_diameter_mm": robot.outer_diameter_mm, "tendon_radius_mm": robot.tendon_radius_mm}


def check_fields(base: dict, vary: list[tuple[str, list[float]]], source: str) -> None:
    """ConfigError for a field that robot.toml does not have (a typo is the user's, not a design's)."""
    for field, _values in vary:
        if field in PLANNING_FIELDS or field == SECTION_COUNT_FIELD:
            continue
        key = ALIASES.get(field, field)
        parts = key.split(".")
        if parts[0] == "sections" and len(parts) == 2:
            if parts[1] != "length_mm" and not all(parts[1] in s for s in base.get("sections", [])):
                raise ConfigError(f"--vary {field}: the sections of {source} have no field {parts[1]!r}")
            continue
        node = base
        for p in parts:
            node = node.get(p) if isinstance(node, dict) else None
        if node is None and key in OPTIONAL_FIELDS:
            continue
        if node is None or isinstance(node, (bool, dict, list, str)):
            raise ConfigError(f"--vary {field}: {source} has no numeric field {key!r}; name one such as "
                              f"bend_limit_deg, section_length_mm, outer_diameter_mm, section_plane_offset_deg, n_sections, joint.N, "
                              f"body.needle_length_mm "
                              f"or tube_tilt_deg")


def designs(vary: list[tuple[str, list[float]]], robot_toml: str | Path | None = None) -> list[Design]:
    """Every combination of the varied values, as Designs (refused ones included, with the reason)."""
    base, source = read_toml(robot_toml, "planner", DEFAULT_ROBOT_TOML)
    check_fields(base, vary, source)
    out = []
    for combo in itertools.product(*[[(f, v) for v in vals] for f, vals in vary]):
        robot_changes = [(f, v) for f, v in combo if f not in PLANNING_FIELDS]
        tilt = 0.0
        for f, v in combo:
            if f in PLANNING_FIELDS:
                lo, hi = PLANNING_FIELDS[f]
                if not lo <= v <= hi:
                    raise ConfigError(f"--vary {f}: {v:g} is outside [{lo:g}, {hi:g}]")
                tilt = v
        ident = "d" + sha256_json([list(c) for c in combo])[:8]
        try:
            table = apply(base, robot_changes, source)
            robot = robot_from_dict(table, source=f"design {ident}")
            refusal = buildability(robot)
        except EspinError as e:  # e.g. a bend limit beyond the joints' geometric range
            table, robot, refusal = apply_unchecked(base), None, str(e).removeprefix("robot.toml: ")
        out.append(Design(ident, tuple(combo), table, None if refusal else robot, refusal, tilt))
    return out


def apply_unchecked(base: dict) -> dict:
    """The base table, for a design whose changes could not be applied (it is refused anyway)."""
    return copy.deepcopy(base)


def robot_toml_text(design: Design) -> str:
    """The design's robot.toml, ready to pass to ``espin plan --robot``."""
    header = f"# espin design {design.id}: {design.label()} (made by 'espin design')\n"
    return header + tomli_w.dumps(design.toml)
