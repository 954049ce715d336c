"""The robot's parameters: a frozen, validated description loaded from ``robot.toml``.

Lengths are millimetres and angles radians inside; the TOML file uses degrees where a person
would (``*_deg`` keys), converted on load. Geometry (centreline layout, base to tip)::

    base piece -> section-1 arc (y-z plane) -> connector -> section-2 arc (x-z plane) -> needle

with 2 or 3 sections (a third follows section 2 after another connector of the same length).
Each section is a circular arc of fixed length ``joints * joint_pitch_mm``: the non-circular
joints of the paper (eqs. 5-10) keep the centreline length constant under bending.

Bending planes: a plane is named by the direction a positive bend moves the section, as an angle
``psi`` from +y towards +x about the section's own z: 'yz' (psi = 0, towards +y), 'xz' (90, +x),
'-yz' (180, -y), '-xz' (270, -x) or 'NNdeg' for any other angle. Section 1's plane is its
``plane`` key; each later section's plane is the one before it rotated about z by
``body.section_plane_offset_deg`` (90 in the paper: perpendicular planes; 0: all sections bend
in one plane). A later section may still name its plane (the shipped file does); it must then be
that rotation up to the sign of its bend (psi mod 180).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

from planner.core.errors import ConfigError
from planner.core.hashing import sha256_json
from planner.core.settings_file import read_toml
from planner.model.servos import DEFAULT_SERVO, ServoModel, servo_model

DEFAULT_ROBOT_TOML = "robot.toml"

PLANE_ANGLES_DEG = {"yz": 0.0, "xz": 90.0, "-yz": 180.0, "-xz": 270.0}
"""Named bending planes -> psi, deg: the direction of a positive bend from +y towards +x."""

PAPER_PLANE_OFFSET_DEG = 90.0
"""The angle between consecutive sections' bending planes in the paper (perpendicular)."""

SECTION_COUNTS = (2, 3)
"""How many bending sections a robot may have."""


def plane_angle_deg(plane: str) -> float:
    """psi (deg, in [0, 360)) of a plane name ('yz', 'xz', '-yz', '-xz', 'NNdeg'); ValueError if
    it is none of them."""
    if plane in PLANE_ANGLES_DEG:
        return PLANE_ANGLES_DEG[plane]
    if isinstance(plane, str) and plane.endswith("deg"):
        v = float(plane[:-3])  # ValueError for a bad number
        if math.isfinite(v):
            return v % 360.0
    raise ValueError(plane)


def plane_for_angle(psi_deg: float) -> str:
    """The plane name of a bend direction ``psi_deg`` (a named plane when it is one)."""
    psi = psi_deg % 360.0
    for name, a in PLANE_ANGLES_DEG.items():
        if abs(psi - a) < 1e-9 or abs(psi - a - 360.0) < 1e-9:
            return name
    return f"{psi:g}deg"


def _check_range(key: str, value, lo: float, hi: float, *, lo_open: bool = False) -> float:
    """Return ``value`` as float or raise ConfigError naming ``key`` and the allowed range."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"robot.toml: '{key}' must be a number, got {value!r}") from None
    bad = (v <= lo if lo_open else v < lo) or v > hi or not math.isfinite(v)
    if bad:
        left = "(" if lo_open else "["
        raise ConfigError(f"robot.toml: '{key}' = {value!r} is outside the allowed range {left}{lo}, {hi}]")
    return v


@dataclass(frozen=True)
class Section:
    """One tendon-driven bending section (a circular arc of fixed length)."""

    name: str
    """'section1' (proximal), 'section2', 'section3' (distal of three)."""
    plane: str
    """Bending plane in the section's own base frame: 'yz' (bends to +y), 'xz' (to +x), '-yz',
    '-xz' or 'NNdeg' (towards the direction NN deg from +y towards +x); see the module docstring."""
    joints: int
    """Number of non-circular joints in the section."""
    bend_limit_rad: float
    """Largest |bend| of the whole section, rad (paper Fig. 7: about 30 deg)."""
    arc_length_mm: float
    """Centreline length of the section, mm (constant under bending)."""

    def __post_init__(self):
        try:
            plane_angle_deg(self.plane)
        except ValueError:
            raise ConfigError(f"robot.toml: section '{self.name}' plane must be 'yz', 'xz', '-yz', '-xz' or an angle "
                              f"such as '45deg', got {self.plane!r}") from None
        if self.joints < 1:
            raise ConfigError(f"robot.toml: section '{self.name}' joints must be >= 1, got {self.joints}")


@dataclass(frozen=True)
class Robot:
    """Parameters of the continuum robot (2 or 3 sections). All lengths mm, all angles rad."""

    name: str
    segments: int
    """Rigid segments S0..S(n-1); the paper's robot has 13."""
    outer_diameter_mm: float
    lumen_diameter_mm: float
    joint_pitch_mm: float
    """L: distance between adjacent segment origins along the centreline (paper: 3.5 mm)."""
    base_length_mm: float
    """Straight piece from the rigid tube's distal end to the first joint."""
    connector_length_mm: float
    """Straight S6 connector between the sections."""
    needle_length_mm: float
    needle_diameter_mm: float
    rigid_tube_length_mm: float
    rigid_tube_diameter_mm: float
    N: float
    """Contact-line normalisation S = N * L, eq. (7)."""
    joint_limit_rad: float
    """Geometric rotation limit of one joint (paper: pi/4)."""
    sections: tuple[Section, ...]
    """The bending sections, base to tip (2 or 3)."""
    tendon_radius_mm: float
    """Radius at which the tendons pass through the segments."""
    wheel_radius_mm: float
    """Radius at which the tendons are fixed on the motor wheel plate."""
    ticks_per_rev: int
    """Encoder ticks per wheel turn: must be its servo model's (``actuation.ticks_per_rev``)."""
    motor_max_speed_rad_s: float
    motor_max_accel_rad_s2: float
    source: str = field(default="<defaults>", compare=False)
    """Where the parameters came from (path), for messages only."""
    servo: str = DEFAULT_SERVO
    """The section servos' model (``actuation.servo``, a file of ``planner/data/servos/``)."""
    section_plane_offset_rad: float = math.pi / 2
    """Angle, rad in [0, pi], by which each section's bending plane is rotated about its own z from
    the one before (``body.section_plane_offset_deg``; the paper's pi/2: perpendicular planes)."""

    def __post_init__(self):
        if len(self.sections) not in SECTION_COUNTS:
            raise ConfigError(f"robot.toml: {len(self.sections)} [[sections]] given; a robot has 2 or 3 bending sections")
        if not (0.0 <= self.section_plane_offset_rad <= math.pi + 1e-12):
            raise ConfigError(f"robot.toml: 'body.section_plane_offset_deg' = {math.degrees(self.section_plane_offset_rad):g} "
                              f"is outside [0, 180]")
        self._check_planes()
        if self.segments != 1 + sum(s.joints for s in self.sections):
            raise ConfigError(
                f"robot.toml: 'segments' = {self.segments} must equal 1 + the joints of all sections "
                f"({1 + sum(s.joints for s in self.sections)})"
            )
        for s in self.sections:
            if s.bend_limit_rad > s.joints * self.joint_limit_rad + 1e-12:
                raise ConfigError(
                    f"robot.toml: section '{s.name}' bend_limit_deg = {math.degrees(s.bend_limit_rad):.1f} exceeds "
                    f"its joints' geometric limit {math.degrees(s.joints * self.joint_limit_rad):.1f} deg"
                )
        if self.lumen_diameter_mm >= self.outer_diameter_mm:
            raise ConfigError("robot.toml: 'lumen_diameter_mm' must be smaller than 'outer_diameter_mm'")
        if self.tendon_radius_mm >= self.outer_diameter_mm / 2:
            raise ConfigError("robot.toml: 'tendon_radius_mm' must lie inside the body (< outer_diameter_mm / 2)")
        model = self.servo_model
        if self.ticks_per_rev != model.ticks_per_rev:
            raise ConfigError(f"robot.toml: actuation.ticks_per_rev = {self.ticks_per_rev} disagrees with the {model.name}'s "
                              f"{model.ticks_per_rev} ticks per turn (planner/data/servos/{model.key}.toml)")

    def _check_planes(self) -> None:
        """ConfigError unless each later section's plane is the previous one's rotated by the
        offset, up to the sign of its bend (psi mod 180)."""
        off = math.degrees(self.section_plane_offset_rad)
        for prev, sec in zip(self.sections[:-1], self.sections[1:], strict=True):
            gap = (plane_angle_deg(sec.plane) - plane_angle_deg(prev.plane) - off) % 180.0
            if min(gap, 180.0 - gap) > 1e-6:
                raise ConfigError(f"robot.toml: section '{sec.name}' plane {sec.plane!r} is not section '{prev.name}''s "
                                  f"{prev.plane!r} rotated by section_plane_offset_deg = {off:g}; drop its 'plane' key "
                                  f"(the offset sets it) or change the offset")

    @property
    def n_sections(self) -> int:
        """How many bending sections (2 or 3): the length of every bend vector ``theta``."""
        return len(self.sections)

    @property
    def servo_model(self) -> ServoModel:
        """The facts of the section servos' model (tick range, zero, ticks per turn, tables)."""
        return servo_model(self.servo)

    # ---- derived geometry -------------------------------------------------------------
    @property
    def radius_mm(self) -> float:
        return self.outer_diameter_mm / 2

    @property
    def body_length_mm(self) -> float:
        """Printed body from the tube end to the tip of the last section (paper: 69.3 mm)."""
        length = self.base_length_mm + self.sections[0].arc_length_mm
        for sec in self.sections[1:]:
            length = length + self.connector_length_mm + sec.arc_length_mm
        return length

    @property
    def total_length_mm(self) -> float:
        """Centreline length from the base frame to the needle tip."""
        return self.body_length_mm + self.needle_length_mm

    @property
    def bend_limits_rad(self) -> tuple[float, ...]:
        """Largest |bend| of each section, rad, base to tip."""
        return tuple(s.bend_limit_rad for s in self.sections)

    @property
    def contact_distance_mm(self) -> float:
        """S = N * L, the distance between the two contact points of a joint, eq. (7)."""
        return self.N * self.joint_pitch_mm

    def segment_arclengths_mm(self) -> list[float]:
        """Centreline arclength (mm, from the base frame) of the proximal origin of each segment
        S0..S12 (S0..S18 with a third section): S0, then one a joint of each section."""
        out = [0.0]
        start = self.base_length_mm
        for k, sec in enumerate(self.sections):
            if k > 0:  # past the section before and the connector after it
                start = start + self.sections[k - 1].arc_length_mm + self.connector_length_mm
            out += [start + (j + 1) * sec.arc_length_mm / sec.joints for j in range(sec.joints)]
        return out

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("source")
        if d["servo"] == DEFAULT_SERVO:  # the shipped model leaves every robot's hash as it is
            d.pop("servo")
        if d["section_plane_offset_rad"] == math.pi / 2:  # the paper's planes leave every robot's hash as it is
            d.pop("section_plane_offset_rad")
        d["sections"] = [asdict(s) for s in self.sections]
        return d

    @property
    def sha256(self) -> str:
        """Hash of the parameters (not of the file's formatting): identifies the robot in plans and rigs."""
        return sha256_json(self.to_dict())


def _get(table: dict, key: str, where: str):
    if key not in table:
        raise ConfigError(f"robot.toml: missing key '{where}{key}'; copy it from the shipped planner/data/robot.toml")
    return table[key]


def _section_from_dict(s: dict, i: int, pitch_mm: float, offset_deg: float, prev: Section | None) -> Section:
    """Section ``i`` of the [[sections]] tables; a later section without a ``plane`` key gets the
    previous one's rotated by ``offset_deg``."""
    where = f"sections[{i}]."
    joints = _get(s, "joints", where)
    if not isinstance(joints, int) or not 1 <= joints <= 50:
        raise ConfigError(f"robot.toml: '{where}joints' = {joints!r} must be an integer in [1, 50]")
    if prev is None or "plane" in s:
        plane = str(_get(s, "plane", where))
    else:
        plane = plane_for_angle(plane_angle_deg(prev.plane) + offset_deg)
    return Section(
        name=str(s.get("name", f"section{i + 1}")),
        plane=plane,
        joints=joints,
        bend_limit_rad=math.radians(_check_range(where + "bend_limit_deg", _get(s, "bend_limit_deg", where), 0.0, 180.0, lo_open=True)),
        arc_length_mm=joints * pitch_mm,
    )


def robot_from_dict(cfg: dict, source: str = "<dict>") -> Robot:
    """Build and validate a Robot from the parsed TOML structure (degrees in ``*_deg`` keys)."""
    body = _get(cfg, "body", "")
    joint = _get(cfg, "joint", "")
    act = _get(cfg, "actuation", "")
    secs = _get(cfg, "sections", "")
    if not isinstance(secs, list) or len(secs) not in SECTION_COUNTS:
        raise ConfigError("robot.toml: two or three [[sections]] tables are required (section1, section2[, section3])")
    pitch = _check_range("body.joint_pitch_mm", _get(body, "joint_pitch_mm", "body."), 0.5, 50.0)
    offset_deg = _check_range("body.section_plane_offset_deg",
                              body.get("section_plane_offset_deg", PAPER_PLANE_OFFSET_DEG), 0.0, 180.0)
    sections = []
    for i, s in enumerate(secs):
        sections.append(_section_from_dict(s, i, pitch, offset_deg, sections[-1] if sections else None))
    segments = _get(body, "segments", "body.")
    if not isinstance(segments, int):
        raise ConfigError(f"robot.toml: 'body.segments' must be an integer, got {segments!r}")
    rng = _check_range
    return Robot(
        name=str(cfg.get("name", "robot")),
        segments=segments,
        outer_diameter_mm=rng("body.outer_diameter_mm", _get(body, "outer_diameter_mm", "body."), 0.5, 30.0),
        lumen_diameter_mm=rng("body.lumen_diameter_mm", _get(body, "lumen_diameter_mm", "body."), 0.0, 29.0),
        joint_pitch_mm=pitch,
        base_length_mm=rng("body.base_length_mm", _get(body, "base_length_mm", "body."), 0.0, 500.0),
        connector_length_mm=rng("body.connector_length_mm", _get(body, "connector_length_mm", "body."), 0.0, 500.0),
        needle_length_mm=rng("body.needle_length_mm", _get(body, "needle_length_mm", "body."), 0.0, 100.0),
        needle_diameter_mm=rng("body.needle_diameter_mm", _get(body, "needle_diameter_mm", "body."), 0.01, 10.0),
        rigid_tube_length_mm=rng("body.rigid_tube_length_mm", _get(body, "rigid_tube_length_mm", "body."), 0.0, 2000.0),
        rigid_tube_diameter_mm=rng("body.rigid_tube_diameter_mm", _get(body, "rigid_tube_diameter_mm", "body."), 0.5, 30.0),
        N=rng("joint.N", _get(joint, "N", "joint."), 0.0, 2.0, lo_open=True),
        joint_limit_rad=math.radians(rng("joint.joint_limit_deg", _get(joint, "joint_limit_deg", "joint."), 0.0, 90.0, lo_open=True)),
        sections=tuple(sections),
        tendon_radius_mm=rng("actuation.tendon_radius_mm", _get(act, "tendon_radius_mm", "actuation."), 0.0, 15.0, lo_open=True),
        wheel_radius_mm=rng("actuation.wheel_radius_mm", _get(act, "wheel_radius_mm", "actuation."), 0.0, 100.0, lo_open=True),
        ticks_per_rev=int(rng("actuation.ticks_per_rev", _get(act, "ticks_per_rev", "actuation."), 16, 1 << 20)),
        motor_max_speed_rad_s=rng("actuation.motor_max_speed_rpm", _get(act, "motor_max_speed_rpm", "actuation."), 0.0, 1000.0, lo_open=True) * 2 * math.pi / 60,
        motor_max_accel_rad_s2=rng("actuation.motor_max_accel_rad_s2", _get(act, "motor_max_accel_rad_s2", "actuation."), 0.0, 1e5, lo_open=True),
        source=source,
        servo=str(act.get("servo", DEFAULT_SERVO)),
        section_plane_offset_rad=math.radians(offset_deg),
    )


def load_robot(path: str | Path | None = None) -> Robot:
    """Load robot.toml from ``path`` (or the shipped default) and validate it.

    Raises ConfigError with a one-line message for a missing file, bad TOML, or a bad value.
    """
    cfg, source = read_toml(path, "planner", DEFAULT_ROBOT_TOML)
    return robot_from_dict(cfg, source=source)
