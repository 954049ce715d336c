"""Errors a user can cause, with the exit code the CLI returns for each.

Every message is one line that says what is wrong and what to do about it.
"""

from __future__ import annotations


class EspinError(Exception):
    """Base for every user-facing error. ``exit_code`` is what ``espin`` returns."""

    exit_code = 2
    reason = "error"

    def __init__(self, message: str, **details):
        super().__init__(message)
        self.details = details


class ConfigError(EspinError):
    """A settings file (robot.toml, rig.toml) or option has a bad or missing value."""

    exit_code = 2
    reason = "config"


class MeshError(EspinError):
    """A phantom mesh cannot be used (empty, not a surface, no lumen, ...)."""

    exit_code = 3
    reason = "mesh"


class PlanFileError(EspinError):
    """A plan file is missing, unreadable, or does not match the espin.plan/1 schema."""

    exit_code = 4
    reason = "plan_file"


class InfeasibleError(EspinError):
    """Planning found no admissible motion; ``reason`` names why (contract for --json)."""

    exit_code = 5

    def __init__(self, message: str, reason: str, **details):
        super().__init__(message, **details)
        self.reason = reason


class CertificationError(EspinError):
    """A motion failed exact collision certification."""

    exit_code = 6
    reason = "certification"


class SweepLeftOut(EspinError):
    """The insertion was certified and its plan written, but the sweep after it could not be
    planned (``espin plan`` exits with this code after saving the insertion-only plan)."""

    exit_code = 8
    reason = "sweep_left_out"


class HardwareError(EspinError):
    """The serial port or a servo failed; the rig was brought to a safe stop."""

    exit_code = 7
    reason = "hardware"


class Interrupted(EspinError):
    """The user stopped a long run (Ctrl-C); what was finished is kept and the message says how to
    go on (e.g. ``--resume``)."""

    exit_code = 130
    reason = "interrupted"
