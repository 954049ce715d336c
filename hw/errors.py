"""What hw raises: the bus's communication failures, a setpoint outside a limit, and an aborted
run. All are :class:`planner.core.errors.HardwareError` (exit code 7, or 130 after Ctrl-C), so the
CLI prints them in one line; ``reason`` is the short name ``--json`` reports.

:class:`StopRun` is the executor's own signal between its parts and never leaves it: the executor
turns it into the safe stop and an :class:`ExecutionAborted`.
"""

from __future__ import annotations

from planner.core.errors import HardwareError


class PortError(HardwareError):
    """The serial port cannot be used (missing, busy, no permission, nothing answering)."""

    reason = "port"


class PortVanished(HardwareError):
    """The serial device went away while in use."""

    reason = "port_vanished"


class BusTimeout(HardwareError):
    """No complete status packet within the timeout."""

    reason = "timeout"


class BusChecksumError(HardwareError):
    """Bytes arrived but no packet verified (checksum/CRC)."""

    reason = "checksum"


class LimitError(HardwareError):
    """A setpoint lies outside the rig's or the robot's limits (never clamped)."""

    reason = "limit"


class ExecutionAborted(HardwareError):
    """The run stopped before the end; the rig was brought to a safe stop. ``details`` carry the
    summary; ``exit_code`` is 7, or 130 after Ctrl-C."""

    reason = "aborted"

    def __init__(self, message: str, exit_code: int = 7, **details):
        super().__init__(message, **details)
        self.exit_code = exit_code


class StopRun(Exception):
    """Internal to the executor: a fault that ends the run. ``fault`` is a short name (the log's
    ``fault`` field), ``servo`` an ID or None, ``exit_code`` what the aborted run returns."""

    def __init__(self, message: str, fault: str, servo: int | None = None, exit_code: int = 7):
        super().__init__(message)
        self.fault = fault
        self.servo = servo
        self.exit_code = exit_code
