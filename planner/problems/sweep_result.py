"""The result of the sweep problem: whole-tick knots, footprints, the deposit and its metrics."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planner.model.deposition import Grid
from planner.problems.sweep import Limits, SweepSettings


@dataclass
class SweepResult:
    """A solved sweep, after rounding to ticks.

    Knot tables (K knots, equal steps): ``t_s (K,)`` s, ``theta_rad (K, 2)`` rad = the bends the
    servos will hold (after rounding), ``ticks (K, 2)`` int, ``footprint_mm (K, 2)`` of the rounded
    bends in target-plane coordinates (u, v), ``reference_mm (K, 2)`` or None (fill),
    ``theta_continuous_rad (K, 2)`` the solver's bends. ``density_g_m2 (nv, nu)`` on ``grid``;
    ``metrics`` and ``solver`` as they go into the plan.
    """

    settings: SweepSettings
    t_s: np.ndarray
    theta_rad: np.ndarray
    ticks: np.ndarray
    footprint_mm: np.ndarray
    reference_mm: np.ndarray | None
    theta_continuous_rad: np.ndarray
    grid: Grid
    density_g_m2: np.ndarray
    metrics: dict
    solver: dict
    violations: list[str]
    """Limit violations of the held knots (empty for every result :meth:`planner.problems.sweep_problem.SweepProblem.solve` returns
    without error in normal use; the plan is certified only if it is empty)."""
    limits: Limits
    """The limits the knots were checked against."""

