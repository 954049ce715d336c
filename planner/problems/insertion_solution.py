"""The result of the insertion problem: the optimiser's knots, resampled on request."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class InsertionSolution:
    """Optimiser knots (K,) each: depth_mm, theta1_rad, theta2_rad (and theta3_rad for a 3-section
    robot); one roll_rad for the whole push (and, when the tube may tilt, one ``tilt_rad``
    (tilt_x_rad, tilt_y_rad); None when it may not).

    ``min_sdf_clearance_mm`` is the smallest smooth-SDF clearance of the body samples inside the
    anatomy (the certificate's exact value comes later, from FCL); ``tip_error_mm`` the distance of
    the final needle tip from the target, phantom frame.
    """

    depth_mm: np.ndarray
    roll_rad: float
    theta1_rad: np.ndarray
    theta2_rad: np.ndarray
    status: str
    iterations: int
    solve_time_s: float
    min_sdf_clearance_mm: float
    tip_error_mm: float
    stats: dict = field(default_factory=dict)
    tilt_rad: tuple[float, float] | None = None
    """The tube's tilt about the entry point for the whole push (None: on the entry axis, the
    problem had no tilt; the plan then has no tilt columns)."""
    theta3_rad: np.ndarray | None = None
    """The third section's bends (K,) rad; None for a 2-section robot."""

    @property
    def bends_rad(self) -> np.ndarray:
        """(n, K) the bends of the n sections at each knot, rad."""
        return np.vstack(_bend_rows(self))

    def sample(self, step_mm: float) -> dict[str, np.ndarray]:
        """Resample the knots every ``step_mm`` of depth (linear in depth): columns (M,) (with
        ``tilt_x_rad``/``tilt_y_rad``, constant, when the tube tilts)."""
        d0, d1 = float(self.depth_mm[0]), float(self.depth_mm[-1])
        n = max(2, int(math.ceil((d1 - d0) / step_mm)) + 1)
        d = np.linspace(d0, d1, n)
        out = {
            "depth_mm": d,
            "roll_rad": np.full(n, self.roll_rad),
            "theta1_rad": np.interp(d, self.depth_mm, self.theta1_rad),
            "theta2_rad": np.interp(d, self.depth_mm, self.theta2_rad),
        }
        if self.theta3_rad is not None:
            out["theta3_rad"] = np.interp(d, self.depth_mm, self.theta3_rad)
        if self.tilt_rad is not None:
            out["tilt_x_rad"] = np.full(n, float(self.tilt_rad[0]))
            out["tilt_y_rad"] = np.full(n, float(self.tilt_rad[1]))
        return out

    def as_guess(self) -> InitialGuess:
        """This solution's knots as a start of the same insertion problem."""
        return InitialGuess(self.depth_mm, self.theta1_rad, self.theta2_rad, self.roll_rad, self.tilt_rad,
                            self.theta3_rad)


@dataclass(frozen=True)
class InitialGuess:
    """A start of the insertion NLP in its own variables: K knots at base depths ``depth_mm`` (K,)
    (increasing, mm; they become the problem's depth schedule), the bends ``theta1_rad``,
    ``theta2_rad`` (K,) at each (and ``theta3_rad`` (K,) for a 3-section robot), one ``roll_rad``
    and, for a problem that may tilt the tube, ``tilt_rad`` (tilt_x_rad, tilt_y_rad). A sampling or search planner's path becomes one through
    :func:`planner.planning.seeds.guess_from_path`."""

    depth_mm: np.ndarray
    theta1_rad: np.ndarray
    theta2_rad: np.ndarray
    roll_rad: float
    tilt_rad: tuple[float, float] | None = None
    theta3_rad: np.ndarray | None = None

    @property
    def bends_rad(self) -> np.ndarray:
        """(n, K) the guess's bends, rad."""
        return np.vstack(_bend_rows(self))

    def check(self, knots: int, tilted: bool, n_sections: int = 2) -> None:
        """ValueError unless the guess fits a problem of ``knots`` knots and ``n_sections`` bends
        (with tilt variables when ``tilted``)."""
        if (self.theta3_rad is not None) != (n_sections == 3):
            raise ValueError(f"initial guess has {2 if self.theta3_rad is None else 3} bends, the problem {n_sections}")
        for name in ("depth_mm", "theta1_rad", "theta2_rad") + (("theta3_rad",) if n_sections == 3 else ()):
            a = np.asarray(getattr(self, name), float)
            if a.shape != (knots,):
                raise ValueError(f"initial guess {name} has shape {a.shape}, the problem has ({knots},) knots")
            if not np.all(np.isfinite(a)):
                raise ValueError(f"initial guess {name} is not finite")
        if not np.all(np.diff(np.asarray(self.depth_mm, float)) > 0):
            raise ValueError("initial guess depth_mm must increase from knot to knot")
        if not math.isfinite(float(self.roll_rad)):
            raise ValueError(f"initial guess roll_rad = {self.roll_rad!r} is not finite")
        if tilted != (self.tilt_rad is not None):
            need = "a tilt (tilt_x_rad, tilt_y_rad)" if tilted else "no tilt"
            raise ValueError(f"initial guess: this problem needs {need}")
        if self.tilt_rad is not None and np.shape(self.tilt_rad) != (2,):
            raise ValueError(f"initial guess tilt_rad has shape {np.shape(self.tilt_rad)}, expected (2,)")


def _bend_rows(knots) -> list[np.ndarray]:
    """[theta1_rad, theta2_rad(, theta3_rad)] of a solution or guess, each (K,) float."""
    rows = [knots.theta1_rad, knots.theta2_rad] + ([] if knots.theta3_rad is None else [knots.theta3_rad])
    return [np.asarray(r, float) for r in rows]
