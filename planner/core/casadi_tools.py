"""CasADi idioms used by every problem: bake an Opti problem into a Function once, and tell
whether a Function can be expanded to SX."""

from __future__ import annotations

import casadi as ca

QUIET_IPOPT = {"print_level": 0, "sb": "yes"}
"""IPOPT options that keep its banner and iteration log off the terminal."""


def bake(opti: ca.Opti, name: str, inputs: list, outputs: list, ipopt: dict | None = None,
         expand: bool = False) -> ca.Function:
    """``opti`` as a Function of ``inputs`` (parameters and initial guesses) -> ``outputs``.

    Built once and called many times: ``Opti.solve()`` rebuilds the NLP on every call (measured 3 s
    against 0.25 s for a re-solve of the insertion). ``expand``: turn the NLP into SX (about 2.5x
    faster per iteration) where every part has an SX form (see :func:`expandable`). Failures do not
    raise: read ``Function.stats()['return_status']``.
    """
    opti.solver("ipopt", {"print_time": False, "error_on_fail": False, "expand": expand},
                {**QUIET_IPOPT, **(ipopt or {})})
    return opti.to_function(name, inputs, outputs)


def expandable(fn: ca.Function) -> bool:
    """Whether ``fn`` has an SX form (a B-spline Function, for one, has none)."""
    try:
        fn(ca.SX.sym("p", fn.size1_in(0), fn.size2_in(0)))
        return True
    except RuntimeError:
        return False
