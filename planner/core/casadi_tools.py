"""CasADi idioms used by every problem: bake an Opti problem into a Function once."""

from __future__ import annotations

import casadi as ca


def bake(opti: ca.Opti, name: str, inputs: list, outputs: list, solver: tuple[str, dict, dict]) -> ca.Function:
    """``opti`` as a Function of ``inputs`` (parameters and initial guesses) -> ``outputs``.

    Built once and called many times: ``Opti.solve()`` rebuilds the NLP on every call (measured 3 s
    against 0.25 s for a re-solve of the insertion). ``solver`` is ``(name, plugin options, solver
    options)`` for ``Opti.solver`` (``planner.problems.solver.SolverSettings.opti_args``); with
    ``error_on_fail`` off there, failures do not raise: read ``Function.stats()``.
    """
    opti.solver(*solver)
    return opti.to_function(name, inputs, outputs)
