"""The result of the insertion problem: the optimiser's knots, resampled on request."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class InsertionSolution:
    """Optimiser knots (K,) each: depth_mm, theta1_rad, theta2_rad; one roll_rad for the whole push
    (and, when the tube may tilt, one ``tilt_rad`` (tilt_x_rad, tilt_y_rad); None when it may not).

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
        if self.tilt_rad is not None:
            out["tilt_x_rad"] = np.full(n, float(self.tilt_rad[0]))
            out["tilt_y_rad"] = np.full(n, float(self.tilt_rad[1]))
        return out
