"""Bends that follow the measured depth: how far along an insertion (or retraction) phase the
bends may be, given where the tube really is.

The stage is commanded by the clock (the goal of the current time). The bends are not: they are
the plan's bends at plan time ``s``, and ``s`` advances only as far as the *measured* depth
allows: the largest ``s`` up to the clock's such that on the way there the plan's depth never
runs ahead of the measurement (for a retraction, never behind it) by more than ``tolerance_mm``.
Where the plan holds its depth while the bends change, ``s`` moves on with the clock as long as
the tube is there. A stage that is slow, stalls or slips therefore holds the bends back; it
never runs them ahead of the tube. ``s`` never goes back.
"""

from __future__ import annotations

import numpy as np


class DepthFollower:
    """The bends' plan time along one phase with setpoint times ``t_s (M,)`` and depths
    ``depth_mm (M,)``; insertion when the depth rises, retraction when it falls."""

    def __init__(self, t_s, depth_mm, tolerance_mm: float):
        self.t = np.asarray(t_s, float)
        self.d = np.asarray(depth_mm, float)
        self.sign = 1.0 if self.d[-1] >= self.d[0] else -1.0
        """+1: the depth must not exceed the measurement (+ tolerance); -1: not fall below it."""
        self.tol = float(tolerance_mm)
        self.s = 0.0
        """The bends' plan time, s from the phase's start."""
        self.k = 0
        """The setpoint interval [k, k + 1] that holds ``s``."""

    def _depth(self, s: float) -> float:
        return float(np.interp(s, self.t, self.d))

    def lead_mm(self, measured_mm: float) -> float:
        """How far the bends' plan depth is ahead of the tube (in the phase's direction), mm."""
        return self.sign * (self._depth(self.s) - measured_mm)

    def advance(self, s_clock: float, measured_mm: float) -> float:
        """Move ``s`` on towards ``s_clock`` as far as ``measured_mm`` allows; return it."""
        limit = measured_mm + self.sign * self.tol
        ok = (lambda d: d <= limit + 1e-12) if self.sign > 0 else (lambda d: d >= limit - 1e-12)
        target = min(float(s_clock), float(self.t[-1]))
        while self.s < target:
            k = self.k
            t_end = min(self.t[k + 1], target) if k + 1 < len(self.t) else target
            d_end = self._depth(t_end)
            if ok(d_end):
                self.s = t_end
                if t_end >= self.t[min(k + 1, len(self.t) - 1)] and k + 1 < len(self.t) - 1:
                    self.k = k + 1
                continue
            # the depth crosses the limit inside this stretch: stop where it does (it is linear)
            d_now = self._depth(self.s)
            if d_end != d_now and ok(d_now):
                self.s += (t_end - self.s) * (limit - d_now) / (d_end - d_now)
            break
        return self.s

    @property
    def done(self) -> bool:
        return self.s >= self.t[-1] - 1e-12
