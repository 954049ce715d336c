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
    bends in target-plane coordinates (u, v), ``reference_mm (K, 2)`` or None (fill; NaN on the
    jet-off lead-in), ``theta_continuous_rad (K, 2)`` the solver's bends, ``jet (K,)`` bool: the
    jet is on from that knot to the next. The first ``lead_in_knots`` knots are the jet-off
    lead-in (:mod:`planner.problems.sweep_lead_in`); the deposit, coverage, overspray and
    tracking metrics count only the jet-on knots. ``density_g_m2 (nv, nu)`` on ``grid``;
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
    jet: np.ndarray | None = None
    """(K,) bool, the jet on from each knot to the next (None: on throughout)."""
    lead_in_knots: int = 0
    """How many first knots are the jet-off lead-in."""

    def __post_init__(self):
        if self.jet is None:
            self.jet = np.ones(len(self.t_s), bool)

    @property
    def jet_on_continuous_rad(self) -> np.ndarray:
        """(K - lead_in_knots, 2) the solver's bends after the lead-in (what a warm start re-uses)."""
        return self.theta_continuous_rad[self.lead_in_knots:]

