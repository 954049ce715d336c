"""The NLP solver, chosen and named in one place.

Every problem of this package (the insertion NLP, the final-pose problem, the sweep's tracking and
fill NLPs) is stated in CasADi without naming a solver; the solver and its options come from a
:class:`SolverSettings` (the rockit model: ``ocp.solver('ipopt', opts)`` apart from the
statement). This module is the only one that knows the solver's name, how espin's settings
become its options, and what its return statuses mean:

- :meth:`SolverSettings.opti_args` for ``casadi.Opti.solver`` (through
  :func:`planner.core.casadi_tools.bake`), :meth:`SolverSettings.nlpsol_args` for
  ``casadi.nlpsol``;
- :func:`outcome` reads a solve's ``stats()`` in espin's words (:class:`Outcome`);
- :attr:`SolverSettings.label` is the plan's ``solver.method`` prefix.

The solver is IPOPT (interior point, exact or limited-memory Hessian). Another CasADi solver plugs
in here: a ``name``, its branch in :meth:`SolverSettings.options` and :data:`_VERDICTS`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import casadi as ca

from planner.core import interrupt

OPTIMAL = "optimal"
"""Converged to the requested tolerance."""
ACCEPTABLE = "acceptable"
"""Converged to the looser acceptable tolerance."""
ITERATION_LIMIT = "iteration_limit"
"""Stopped at the iteration limit; the last iterate may still satisfy every constraint."""
INFEASIBLE = "infeasible"
"""The solver declared the constraints locally infeasible."""
FAILED = "failed"
"""Any other stop (restoration failure, numerical trouble, ...)."""

_VERDICTS = {
    "ipopt": {
        "Solve_Succeeded": OPTIMAL,
        "Solved_To_Acceptable_Level": ACCEPTABLE,
        "Maximum_Iterations_Exceeded": ITERATION_LIMIT,
        "Infeasible_Problem_Detected": INFEASIBLE,
    },
}
"""Per solver: its return status -> espin's verdict (anything unlisted is FAILED)."""


@dataclass(frozen=True)
class SolverSettings:
    """Which NLP solver solves a problem, and how. None leaves an option at the solver's default."""

    name: str = "ipopt"
    """The CasADi NLP plugin."""
    max_iter: int | None = None
    """Iteration limit."""
    tol: float | None = None
    """Convergence tolerance (the solver's scaled NLP error)."""
    acceptable_tol: float | None = None
    """Looser tolerance at which a solve that stalls counts as converged ("acceptable")."""
    acceptable_iter: int | None = None
    """How many consecutive acceptable iterates end the solve."""
    adaptive_barrier: bool = False
    """Adaptive barrier-parameter updates (True) instead of the monotone default."""
    quasi_newton: bool = False
    """A limited-memory quasi-Newton Hessian instead of the exact one."""
    linear_solver: str | None = None
    """The sparse linear solver inside the NLP solver (e.g. 'mumps')."""
    print_level: int = 0
    """Verbosity of the solver's iteration log, 0 (silent) .. 12."""

    def __post_init__(self):
        if self.name not in _VERDICTS:
            raise ValueError(f"solver {self.name!r} is not supported (known: {', '.join(_VERDICTS)})")
        if self.max_iter is not None and self.max_iter < 1:
            raise ValueError(f"solver max_iter = {self.max_iter!r} must be at least 1")
        for field, v in (("tol", self.tol), ("acceptable_tol", self.acceptable_tol)):
            if v is not None and not v > 0:
                raise ValueError(f"solver {field} = {v!r} must be positive")
        if not 0 <= self.print_level <= 12:
            raise ValueError(f"solver print_level = {self.print_level!r} is outside [0, 12]")

    @property
    def label(self) -> str:
        """The plan's name of the method: 'casadi-opti-<solver>'."""
        return f"casadi-opti-{self.name}"

    def options(self) -> dict:
        """The solver's own options (its names, its values); ``name`` is checked against
        :data:`_VERDICTS`, so each solver there has its branch here."""
        opts = {"print_level": self.print_level, "sb": "yes"}  # sb: no banner on the terminal
        named = {"max_iter": self.max_iter, "tol": self.tol, "acceptable_tol": self.acceptable_tol,
                 "acceptable_iter": self.acceptable_iter, "linear_solver": self.linear_solver}
        opts.update({k: v for k, v in named.items() if v is not None})
        if self.adaptive_barrier:
            opts["mu_strategy"] = "adaptive"
        if self.quasi_newton:
            opts["hessian_approximation"] = "limited-memory"
        return opts

    def opti_args(self, expand: bool = False) -> tuple[str, dict, dict]:
        """``(name, plugin options, solver options)`` for ``casadi.Opti.solver``; failures do not
        raise (read :func:`outcome`)."""
        return self.name, {"print_time": False, "error_on_fail": False, "expand": expand,
                           "iteration_callback": stop_on_signal()}, self.options()

    def nlpsol_args(self, plugin_options: dict) -> tuple[str, dict]:
        """``(name, options)`` for ``casadi.nlpsol``: ``plugin_options`` with the solver's own under
        its name; failures do not raise."""
        return self.name, {**plugin_options, "print_time": False, "error_on_fail": False,
                           "iteration_callback": stop_on_signal(), self.name: self.options()}

    def with_max_iter(self, max_iter: int) -> SolverSettings:
        """The same settings with another iteration limit."""
        return replace(self, max_iter=max_iter)


@dataclass(frozen=True)
class Outcome:
    """How a solve ended, in espin's words."""

    status: str
    """The solver's own return status (kept for the plan and the messages)."""
    verdict: str
    """OPTIMAL, ACCEPTABLE, ITERATION_LIMIT, INFEASIBLE or FAILED."""
    iterations: int
    """Iterations spent (-1 when the solver did not say)."""
    success: bool
    """The solver's own success flag."""

    @property
    def converged(self) -> bool:
        """Converged, to the tolerance or to the acceptable one."""
        return self.success or self.verdict == ACCEPTABLE


def outcome(stats: dict, settings: SolverSettings) -> Outcome:
    """The :class:`Outcome` of a solve from its CasADi ``stats()`` dict; KeyboardInterrupt when the
    solve was stopped by Ctrl-C or SIGTERM (its iterate is never used)."""
    interrupt.check()
    status = stats.get("return_status", "unknown")
    return Outcome(status, _VERDICTS[settings.name].get(status, FAILED), int(stats.get("iter_count", -1)),
                   bool(stats.get("success", False)))


class _StopOnSignal(ca.Callback):
    """The solver's iteration callback: 1 (stop now) once SIGINT or SIGTERM was received, else 0.
    It reads none of the iterate (its inputs are empty), so one serves every problem."""

    def __init__(self):
        ca.Callback.__init__(self)
        self.construct("espin_stop_on_signal", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity(0, 0)

    def eval(self, arg):
        return [0 if interrupt.requested() is None else 1]


_STOP: list = []


def stop_on_signal() -> ca.Callback:
    """The one :class:`_StopOnSignal` of this process (CasADi keeps a reference, not a copy: it
    must outlive every solver that uses it)."""
    if not _STOP:
        _STOP.append(_StopOnSignal())
    return _STOP[0]


DEFAULT = SolverSettings()
"""The solver with its own defaults, silent."""
INSERTION = SolverSettings(max_iter=400, tol=1e-6, acceptable_tol=1e-4, adaptive_barrier=True)
"""The insertion NLP (its iteration limit is ``InsertionSettings.max_iter``). The adaptive barrier
takes half the iterations of the monotone one on the shipped phantoms (636 -> 324 over 14 targets),
the same certified clearances to 1e-3 mm."""
FINAL_POSE = SolverSettings(max_iter=300, tol=1e-8)
"""The final-pose problem (one configuration, solved from several starts)."""
TRACKING = DEFAULT
"""The sweep's tracking NLP."""
FILL = SolverSettings(max_iter=300, tol=1e-6, acceptable_tol=1e-4, acceptable_iter=5, quasi_newton=True)
"""The sweep's fill NLP (its deposit's exact Hessian is dense and costly: quasi-Newton)."""
