"""Seed providers: planners whose path, turned into an
:class:`~planner.problems.insertion_solution.InitialGuess`, starts the insertion NLP
(``InsertionNLP.solve(..., initial_guess=)``) where its own warm start does not reach.

- :mod:`planner.planning.seeds.rrt_connect`: OMPL RRT-Connect with exact FCL validity (optional:
  needs ``ompl``), probabilistically complete; its budget is counted in iterations for a
  deterministic answer, or in seconds for the benchmark.

A provider returns a path ``Q`` (M, 4) of configurations (depth_mm, roll_rad, theta1_rad,
theta2_rad) from the start pose to the goal; :func:`guess_from_path` resamples it onto the NLP's knots.
"""

from __future__ import annotations

import numpy as np

from planner.problems.insertion import wrap_angle
from planner.problems.insertion_nlp import knot_fractions
from planner.problems.insertion_solution import InitialGuess


def guess_from_path(Q: np.ndarray, knots: int, tilted: bool = False, samples: int = 2000) -> InitialGuess:
    """An initial guess of ``knots`` knots from a path ``Q`` (M, 4), linear between its rows.

    The knots sit at the NLP's own depth fractions between the path's first and last depth; the
    path is densified to ``samples`` points and, where its depth goes back, read along its deepest
    depth so far (the NLP's depth only increases). The roll is the path's last (one roll for the
    whole push, wrapped into (-pi, pi]); a ``tilted`` problem gets the untilted tube (0, 0).
    ValueError when the path has fewer than two rows or does not go deeper."""
    Q = np.asarray(Q, float)
    if Q.ndim != 2 or Q.shape[1] != 4 or len(Q) < 2:
        raise ValueError(f"a path is (M >= 2, 4) configurations, got shape {Q.shape}")
    d0, d1 = float(Q[0, 0]), float(Q[-1, 0])
    if not d1 > d0:
        raise ValueError(f"the path ends at depth {d1:.1f} mm, not deeper than its start {d0:.1f} mm")
    u = np.linspace(0.0, len(Q) - 1.0, samples)
    dense = np.column_stack([np.interp(u, np.arange(len(Q)), Q[:, i]) for i in range(4)])
    deepest = np.maximum.accumulate(dense[:, 0])
    depth_so_far, first = np.unique(deepest, return_index=True)
    depth = d0 + (d1 - d0) * knot_fractions(knots)
    th1 = np.interp(depth, depth_so_far, dense[first, 2])
    th2 = np.interp(depth, depth_so_far, dense[first, 3])
    return InitialGuess(depth, th1, th2, wrap_angle(float(Q[-1, 1])), (0.0, 0.0) if tilted else None)
