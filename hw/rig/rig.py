"""The rig configuration (``hw/data/rig.toml``): bus, servo IDs, calibration, limits, safety.

Loaded into frozen, validated dataclasses like ``planner/robot.py``: a bad or missing value is a
ConfigError naming the key and the allowed range. Degrees in the file, radians inside. The rig
records the sha256 of the robot model it was calibrated for; the executor refuses to run when the
robot (or the plan's robot) differs.

Bend angle <-> ticks for section k is a :class:`planner.model.actuation.TickMap` with
``ticks_per_rad = gain * (tendon_radius_mm / wheel_radius_mm) * ticks_per_rev / (2 pi)``.

A rig has one servo a bending section: two for the paper's robot, three for a 3-section robot
(``hw/data/rig-3section.toml``, its third servo on its own ID beside the stage's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

from hw.bus import servo_facts
from hw.rig.hv import HvConfig, hv_from_dict, hv_to_toml
from hw.rig.stage import StageConfig, stage_from_dict, stage_to_toml
from planner.core.atomic import atomic_write_text
from planner.core.errors import ConfigError
from planner.core.settings_file import read_toml, tomllib
from planner.model.actuation import TickMap
from planner.model.robot import Robot

SECTIONS = ("section1", "section2", "section3")
"""The section names of the servos, in order; a rig has the first 2 or 3 of them."""
SERVO_COUNTS = (2, 3)
"""How many section servos a rig may have (one a bending section of its robot)."""


@dataclass(frozen=True)
class ServoConfig:
    """One section's servo and its calibration."""

    section: str
    """'section1', 'section2' or 'section3'."""
    id: int
    """Dynamixel ID on the bus (0..252)."""
    zero_ticks: int
    """Servo reading with the section straight."""
    direction: int
    """+1 if increasing ticks bends the section towards +theta, else -1."""
    gain: float
    """Measured / nominal ticks per radian of bend (1.0 = the tendon/wheel radius ratio)."""
    backlash_ticks: float
    """Dead band (ticks) between approaching a pose from below and from above."""
    min_ticks: int
    """Lowest goal ever sent; also written to the servo as its CW angle limit / min position."""
    max_ticks: int
    """Highest goal ever sent; also the CCW angle limit / max position."""

    def __post_init__(self):
        where = f"rig.toml: servo '{self.section}'"
        if self.section not in SECTIONS:
            raise ConfigError(f"rig.toml: servo section must be one of {SECTIONS}, got {self.section!r}")
        if not isinstance(self.id, int) or not 0 <= self.id <= 252:
            raise ConfigError(f"{where} id = {self.id!r} must be an integer in [0, 252]")
        if self.direction not in (1, -1):
            raise ConfigError(f"{where} direction = {self.direction!r} must be +1 or -1")
        if not (0.2 <= self.gain <= 5.0):
            raise ConfigError(f"{where} gain = {self.gain!r} is outside [0.2, 5]; recalibrate with 'espin calibrate'")
        if not (0 <= self.backlash_ticks <= 200):
            raise ConfigError(f"{where} backlash_ticks = {self.backlash_ticks!r} is outside [0, 200]")
        lo, hi = servo_facts.SERVO.tick_range
        if not (lo <= self.min_ticks < self.zero_ticks < self.max_ticks <= hi):
            raise ConfigError(f"{where} needs {lo} <= min_ticks < zero_ticks < max_ticks <= {hi}, got "
                              f"{self.min_ticks}, {self.zero_ticks}, {self.max_ticks}")


@dataclass(frozen=True)
class Rig:
    """The whole rig. Lengths mm, angles rad, times s."""

    robot_sha256: str
    """sha256 of the Robot (planner.model.robot.Robot.sha256) this rig was calibrated for."""
    servos: tuple[ServoConfig, ...]
    """Servo of section 1, of section 2 (and of section 3), in this order."""
    port: str = "/dev/ttyACM0"
    """Serial device of the OpenCM 9.04 (overridden by --port)."""
    baud: int = 1_000_000
    """Bus baud rate, bps."""
    protocol: int = 1
    """Dynamixel protocol of the servos' firmware: 1 or 2."""
    timeout_s: float = 0.010
    """Timeout of one read-back, s."""
    return_delay_us: float = 0.0
    """Return delay written to the servos on connect, us (factory 500)."""
    wheel_radius_mm: float = 6.0
    """Tendon attachment radius on the wheel plates, mm."""
    max_bend_rate_rad_s: float = math.radians(90.0)
    """Fastest section bend rate the executor commands, rad/s (a faster plan is refused)."""
    tracking_tolerance_ticks: int = 15
    """Largest |present - commanded| position before the run stops, ticks."""
    torque_limit_fraction: float = 0.6
    """Torque cap as a fraction of the servo maximum (P1 torque limit, P2 goal PWM)."""
    start_speed_rad_s: float = math.radians(15.0)
    """Section bend rate of the slow move to the start pose, rad/s."""
    stream_rate_hz: float = 200.0
    """Setpoint rate while streaming, Hz."""
    torque_off_on_abort: bool = False
    """After a stop: False = hold the last position with torque on; True = torque off."""
    max_consecutive_timeouts: int = 3
    """Read-backs in a row without an answer before the run stops."""
    max_consecutive_checksum_errors: int = 3
    """Corrupted read-backs in a row before the run stops."""
    depth_step_mm: float = 5.0
    """Tube advance between operator prompts during a manual insertion or retraction, mm."""
    stage: StageConfig | None = None
    """The motorised insertion stage ([stage]); None: the tube is pushed by hand at prompts."""
    hv: HvConfig = field(default_factory=HvConfig)
    """How the high voltage is switched at the plan's jet phases ([hv])."""
    source: str = field(default="<defaults>", compare=False)
    """Where the configuration came from (for messages)."""

    def __post_init__(self):
        if len(self.robot_sha256) != 64 or any(c not in "0123456789abcdef" for c in self.robot_sha256):
            raise ConfigError(f"rig.toml: robot_sha256 must be 64 hex digits, got {self.robot_sha256!r}")
        if len(self.servos) not in SERVO_COUNTS or tuple(s.section for s in self.servos) != SECTIONS[:len(self.servos)]:
            raise ConfigError(f"rig.toml: need two or three [[servos]], section1, section2 (, section3) in order; got "
                              f"{[s.section for s in self.servos]}")
        ids = [s.id for s in self.servos]
        if len(set(ids)) != len(ids):
            twice = next(i for i in ids if ids.count(i) > 1)
            which = "both servos" if len(ids) == 2 else "two servos"
            raise ConfigError(f"rig.toml: {which} have id {twice}; give each section its own ID")
        if self.protocol not in (1, 2):
            raise ConfigError(f"rig.toml: bus.protocol = {self.protocol!r} must be 1 or 2")
        if not 9600 <= self.baud <= 4_500_000:
            raise ConfigError(f"rig.toml: bus.baud = {self.baud!r} is outside [9600, 4500000]")
        checks = (
            ("bus.timeout_ms", self.timeout_s * 1e3, 1.0, 1000.0),
            ("bus.return_delay_us", self.return_delay_us, 0.0, 508.0),
            ("actuation.wheel_radius_mm", self.wheel_radius_mm, 0.5, 100.0),
            ("limits.max_bend_rate_deg_s", math.degrees(self.max_bend_rate_rad_s), 0.1, 2000.0),
            ("limits.tracking_tolerance_ticks", self.tracking_tolerance_ticks, 1, 1000),
            ("limits.torque_limit_percent", self.torque_limit_fraction * 100, 1.0, 100.0),
            ("limits.start_speed_deg_s", math.degrees(self.start_speed_rad_s), 0.1, 360.0),
            ("stream.rate_hz", self.stream_rate_hz, 1.0, 2000.0),
            ("safety.max_consecutive_timeouts", self.max_consecutive_timeouts, 1, 100),
            ("safety.max_consecutive_checksum_errors", self.max_consecutive_checksum_errors, 1, 100),
            ("insertion.depth_step_mm", self.depth_step_mm, 0.1, 500.0),
        )
        for key, v, lo, hi in checks:
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ConfigError(f"rig.toml: '{key}' = {v!r} is outside the allowed range [{lo}, {hi}]")
        taken = {s.id: s.section for s in self.servos}
        if self.stage is not None and self.stage.id in taken:
            raise ConfigError(f"rig.toml: stage.id {self.stage.id} is already {taken[self.stage.id]}'s servo")
        if self.hv.output and (self.hv.board_id in taken or (self.stage is not None and self.hv.board_id == self.stage.id)):
            raise ConfigError(f"rig.toml: hv.board_id {self.hv.board_id} is already a servo's ID")

    @property
    def ids(self) -> list[int]:
        """The bending sections' servo IDs, section 1 first."""
        return [s.id for s in self.servos]

    def bus_ids(self) -> list[int]:
        """Every Dynamixel ID on the bus: the sections', the stage's, the espin board's (hv output)."""
        return self.ids + ([self.stage.id] if self.stage else []) + ([self.hv.board_id] if self.hv.output else [])

    def tick_map(self, robot: Robot, k: int) -> TickMap:
        """TickMap of section ``k`` (0, 1 or 2) for ``robot``."""
        s = self.servos[k]
        return TickMap.for_robot(robot, s.zero_ticks, s.direction, s.gain, s.backlash_ticks,
                                 wheel_radius_mm=self.wheel_radius_mm)

    def tick_maps(self, robot: Robot) -> tuple[TickMap, ...]:
        """The TickMap of every section servo, section 1 first."""
        return tuple(self.tick_map(robot, k) for k in range(len(self.servos)))

    def check_robot(self, robot: Robot) -> None:
        """ConfigError unless this rig was calibrated for ``robot`` (and has a servo a section)."""
        if len(self.servos) != robot.n_sections:
            raise ConfigError(f"{self.source} has {len(self.servos)} section servos but the robot model "
                              f"({robot.source}) has {robot.n_sections} bending sections; pass the matching --rig and --robot "
                              "(hw/data/rig-3section.toml and planner/data/robot-3section.toml for three)")
        if robot.sha256 != self.robot_sha256:
            raise ConfigError(
                f"{self.source} was calibrated for robot {self.robot_sha256[:12]}, but the robot model is "
                f"{robot.sha256[:12]} ({robot.source}); recalibrate with 'espin calibrate' or pass the matching --rig")

    def with_changes(self, **kw) -> Rig:
        return replace(self, **kw)


def _num(table: dict, key: str, where: str, default=None):
    if key not in table:
        if default is not None:
            return default
        raise ConfigError(f"rig.toml: missing key '{where}{key}'; copy it from the shipped hw/data/rig.toml")
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"rig.toml: '{where}{key}' must be a number, got {v!r}")
    return v


def _int(table: dict, key: str, where: str, default=None) -> int:
    v = _num(table, key, where, default)
    if int(v) != v:
        raise ConfigError(f"rig.toml: '{where}{key}' must be an integer, got {v!r}")
    return int(v)


def rig_from_dict(cfg: dict, source: str = "<dict>") -> Rig:
    """Build and validate a Rig from parsed TOML (degrees in ``*_deg*`` keys)."""
    if "robot_sha256" not in cfg:
        raise ConfigError("rig.toml: missing 'robot_sha256'; copy it from `espin robot info --json`")
    bus = cfg.get("bus", {})
    act = cfg.get("actuation", {})
    lim = cfg.get("limits", {})
    stream = cfg.get("stream", {})
    safety = cfg.get("safety", {})
    ins = cfg.get("insertion", {})
    servos = cfg.get("servos")
    if not isinstance(servos, list) or len(servos) not in SERVO_COUNTS:
        raise ConfigError("rig.toml: two or three [[servos]] tables are required (section1, section2[, section3])")
    svs = []
    for i, s in enumerate(servos):
        w = f"servos[{i}]."
        direction = _int(s, "direction", w)
        svs.append(ServoConfig(
            section=str(s.get("section", SECTIONS[i])), id=_int(s, "id", w), zero_ticks=_int(s, "zero_ticks", w),
            direction=direction, gain=float(_num(s, "gain", w, 1.0)),
            backlash_ticks=float(_num(s, "backlash_ticks", w, 0.0)),
            min_ticks=_int(s, "min_ticks", w), max_ticks=_int(s, "max_ticks", w)))
    torque_off = safety.get("torque_off_on_abort", False)
    if not isinstance(torque_off, bool):
        raise ConfigError(f"rig.toml: 'safety.torque_off_on_abort' must be true or false, got {torque_off!r}")
    if "stage_id" in ins:
        raise ConfigError("rig.toml: 'insertion.stage_id' has moved: an insertion stage is a [stage] table with its id, "
                          "mm_per_rev, travel (min_mm, max_mm) and homing; copy it from the shipped hw/data/rig.toml")
    stage = stage_from_dict(cfg["stage"]) if "stage" in cfg else None
    hv = hv_from_dict(cfg.get("hv", {}))
    return Rig(
        robot_sha256=str(cfg["robot_sha256"]),
        servos=tuple(svs),
        port=str(bus.get("port", "/dev/ttyACM0")),
        baud=_int(bus, "baud", "bus.", 1_000_000),
        protocol=_int(bus, "protocol", "bus.", 1),
        timeout_s=_num(bus, "timeout_ms", "bus.", 10) / 1e3,
        return_delay_us=float(_num(bus, "return_delay_us", "bus.", 0.0)),
        wheel_radius_mm=float(_num(act, "wheel_radius_mm", "actuation.")),
        max_bend_rate_rad_s=math.radians(_num(lim, "max_bend_rate_deg_s", "limits.")),
        tracking_tolerance_ticks=_int(lim, "tracking_tolerance_ticks", "limits."),
        torque_limit_fraction=_num(lim, "torque_limit_percent", "limits.") / 100,
        start_speed_rad_s=math.radians(_num(lim, "start_speed_deg_s", "limits.")),
        stream_rate_hz=float(_num(stream, "rate_hz", "stream.", 200.0)),
        torque_off_on_abort=torque_off,
        max_consecutive_timeouts=_int(safety, "max_consecutive_timeouts", "safety.", 3),
        max_consecutive_checksum_errors=_int(safety, "max_consecutive_checksum_errors", "safety.", 3),
        depth_step_mm=float(_num(ins, "depth_step_mm", "insertion.", 5.0)),
        stage=stage, hv=hv,
        source=source,
    )


def load_rig(path: str | Path | None = None) -> Rig:
    """Load rig.toml from ``path`` (or the shipped hw/data/rig.toml) and validate it."""
    cfg, source = read_toml(path, "hw", "rig.toml")
    try:
        return rig_from_dict(cfg, source)
    except ConfigError as e:
        raise ConfigError(str(e).replace("rig.toml:", f"{source}:", 1)) from None


def _f(x: float) -> str:
    return repr(float(round(x, 6)))


def rig_to_toml(rig: Rig, header: str = "") -> str:
    """TOML text of ``rig`` that :func:`load_rig` reads back to an equal Rig."""
    lines = ["# espin rig configuration (hw/rig.py); mm, degrees and ticks."]
    lines += [f"# {h}" for h in header.splitlines() if h.strip()]
    lines += [f'robot_sha256 = "{rig.robot_sha256}"', "", "[bus]", f'port = "{rig.port}"', f"baud = {rig.baud}",
              f"protocol = {rig.protocol}", f"timeout_ms = {_f(rig.timeout_s * 1e3)}",
              f"return_delay_us = {_f(rig.return_delay_us)}", "", "[actuation]",
              f"wheel_radius_mm = {_f(rig.wheel_radius_mm)}", "", "[limits]",
              f"max_bend_rate_deg_s = {_f(math.degrees(rig.max_bend_rate_rad_s))}",
              f"tracking_tolerance_ticks = {rig.tracking_tolerance_ticks}",
              f"torque_limit_percent = {_f(rig.torque_limit_fraction * 100)}",
              f"start_speed_deg_s = {_f(math.degrees(rig.start_speed_rad_s))}", "", "[stream]",
              f"rate_hz = {_f(rig.stream_rate_hz)}", "", "[safety]",
              f"torque_off_on_abort = {'true' if rig.torque_off_on_abort else 'false'}",
              f"max_consecutive_timeouts = {rig.max_consecutive_timeouts}",
              f"max_consecutive_checksum_errors = {rig.max_consecutive_checksum_errors}", "", "[insertion]",
              f"depth_step_mm = {_f(rig.depth_step_mm)}", ""] + hv_to_toml(rig.hv)
    if rig.stage is not None:
        lines += [""] + stage_to_toml(rig.stage)
    for s in rig.servos:
        lines += ["", "[[servos]]", f'section = "{s.section}"', f"id = {s.id}", f"zero_ticks = {s.zero_ticks}",
                  f"direction = {s.direction}", f"gain = {_f(s.gain)}", f"backlash_ticks = {_f(s.backlash_ticks)}",
                  f"min_ticks = {s.min_ticks}", f"max_ticks = {s.max_ticks}"]
    return "\n".join(lines) + "\n"


def save_rig(rig: Rig, path: str | Path, header: str = "") -> Path:
    """Write ``rig`` to ``path`` atomically (whole file or nothing)."""
    text = rig_to_toml(rig, header)
    rig_from_dict(tomllib.loads(text))  # never write a file that would not load
    return atomic_write_text(path, text)
