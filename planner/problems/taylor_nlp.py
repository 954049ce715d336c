"""An Opti problem whose clearance comes from a numeric signed-distance model, solved by the NLP
solver of :mod:`planner.problems.solver` with exact derivatives that CasADi generates in SX.

Why. The smooth SDF is a B-spline over a grid (:mod:`planner.world.clearance.sdf`); ``casadi.bspline`` has
no SX form, so an NLP that calls it cannot be expanded, and the exact Hessian of the Lagrangian went
through the MX B-spline node, point by point: 13 ms of every 20 ms iteration of the default
insertion. Here the problem sees the SDF only through its *second-order Taylor model at the
iterate itself*: at every point ``p_i`` of a body sample,

    sdf(p) ~ v_i + g_i . (p - p0_i) + 1/2 (p - p0_i)' H_i (p - p0_i),   p0_i = p_i(x)

with ``(v_i, g_i, H_i)`` the SDF's value, gradient and Hessian at ``p0_i``, evaluated in numpy for
all points at once (:class:`LocalSDF`). At ``p = p0`` the model and its first two derivatives equal
the SDF's, so f, g, their gradients and the Hessian of the Lagrangian that the solver receives are the
exact ones of the original problem; only where they come from changes. The problem is stated with
the model's numbers as parameters (``model_parameters``), expanded to SX, differentiated once; at
solve time those parameters are recomputed from every iterate the solver evaluates (``nlpsol`` options
``grad_f``, ``jac_g``, ``hess_lag`` supply the derivatives, so CasADi never differentiates through
the numeric model).
"""

from __future__ import annotations

from typing import Protocol

import casadi as ca
import numpy as np

from planner.problems.solver import SolverSettings


class LocalSDF(Protocol):
    """A signed distance (positive inside the lumen, mm) evaluated numerically for many points."""

    def evaluate(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(value (M,) mm, gradient (M, 3), Hessian (M, 3, 3) 1/mm) at points (M, 3), phantom frame."""
        ...


class FunctionSDF:
    """:class:`LocalSDF` of a CasADi Function p (3, 1) -> sdf (1, 1) that has an SX form (a closed-form
    lumen in the tests): value, gradient and Hessian through mapped SX Functions."""

    def __init__(self, fn: ca.Function):
        p = ca.SX.sym("p", 3)
        v = fn(p)
        H, g = ca.hessian(v, p)
        self._fn = ca.Function("sdf_vgh", [p], [v, g, ca.reshape(H, 9, 1)])
        self._maps: dict[int, ca.Function] = {}

    def evaluate(self, points_mm: np.ndarray):
        P = np.asarray(points_mm, float).reshape(-1, 3)
        f = self._maps.get(len(P))
        if f is None:
            f = self._maps[len(P)] = self._fn.map(len(P))
        v, g, H = f(P.T)
        return np.asarray(v).ravel(), np.asarray(g).T, np.asarray(H).T.reshape(-1, 3, 3)


class LocalSDFs:
    """Scenes' clearance models as :class:`LocalSDF`: a model with ``evaluate`` as it is, a CasADi
    Function through a :class:`FunctionSDF` (built once per Function)."""

    def __init__(self):
        self._made: dict[int, tuple[ca.Function, FunctionSDF]] = {}

    def __call__(self, clearance) -> LocalSDF:
        if hasattr(clearance, "evaluate"):
            return clearance
        made = self._made.get(id(clearance))
        if made is None or made[0] is not clearance:
            made = self._made[id(clearance)] = (clearance, FunctionSDF(clearance))
        return made[1]


class SDFModel:
    """The Opti parameters of the Taylor model at M points, and the model's value there.

    ``value(points)`` (1, M) is the model's expression at points (3, M) of the problem (MX of its
    variables); the parameters are ``p0`` (3, M) the expansion points, ``v`` (1, M), ``g`` (3, M),
    ``h`` (6, M) the Hessian's upper triangle (xx, yy, zz, xy, xz, yz). Declare it after every
    other parameter (its block must be the last of ``opti.p``).
    """

    def __init__(self, opti: ca.Opti, m: int):
        self.m = m
        self.p0 = opti.parameter(3, m)
        self.v = opti.parameter(1, m)
        self.g = opti.parameter(3, m)
        self.h = opti.parameter(6, m)

    @property
    def size(self) -> int:
        return 13 * self.m

    def value(self, points) -> ca.MX:
        d = points - self.p0
        h = self.h
        quad = (h[0, :] * d[0, :] ** 2 + h[1, :] * d[1, :] ** 2 + h[2, :] * d[2, :] ** 2
                + 2 * (h[3, :] * d[0, :] * d[1, :] + h[4, :] * d[0, :] * d[2, :] + h[5, :] * d[1, :] * d[2, :]))
        return self.v + ca.sum1(self.g * d) + 0.5 * quad

    @staticmethod
    def numbers(points_mm: np.ndarray, sdf: LocalSDF) -> np.ndarray:
        """The model's parameter block (13 M,) at points (3, M), in Opti's order (p0, v, g, h, each
        column-major)."""
        P = np.asarray(points_mm, float).reshape(3, -1)
        v, g, H = sdf.evaluate(P.T)
        h = np.stack([H[:, 0, 0], H[:, 1, 1], H[:, 2, 2], H[:, 0, 1], H[:, 0, 2], H[:, 1, 2]])
        return np.concatenate([P.ravel(order="F"), v, g.T.ravel(order="F"), h.ravel(order="F")])


class _ModelAt(ca.Callback):
    """CasADi Function points (3, M) -> the model's parameter block (13 M, 1) of the SDF ``sdf`` (set
    before each solve); no derivatives (the derivative functions hold the block fixed). Keeps its
    last answer: the solver evaluates f, g and their derivatives at the same iterate."""

    def __init__(self, m: int):
        ca.Callback.__init__(self)
        self.m = m
        self._sdf: LocalSDF | None = None
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self.construct(f"sdf_model_{m}", {})

    @property
    def sdf(self) -> LocalSDF | None:
        return self._sdf

    @sdf.setter
    def sdf(self, sdf: LocalSDF) -> None:
        if sdf is not self._sdf:
            self._sdf, self._last = sdf, None

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(3, self.m)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(13 * self.m, 1)

    def has_eval_buffer(self):
        return True  # raw buffers, no DM in or out: a DM round trip cost ~0.4 ms a call

    def eval_buffer(self, arg, res):
        P = np.frombuffer(arg[0], dtype=np.float64)
        if self._last is None or not np.array_equal(self._last[0], P):
            self._last = (P.copy(), SDFModel.numbers(P.reshape(self.m, 3).T, self.sdf))
        np.frombuffer(res[0], dtype=np.float64)[:] = self._last[1]
        return 0


class TaylorNLP:
    """``opti`` (stated with an :class:`SDFModel` ``model`` whose expansion points are ``points``, an
    MX expression of the variables and the other parameters) as an NLP solver of ``solver``.

    ``solve(p, x0, sdf) -> (x, stats)``: ``p`` the other parameters (``opti.p`` without the
    model's block, in declaration order), ``x0`` the initial ``opti.x``, ``sdf`` the signed
    distance of this solve. Nothing of the anatomy is in the built problem: one TaylorNLP serves
    every phantom.
    """

    def __init__(self, opti: ca.Opti, model: SDFModel, points, solver: SolverSettings, name: str):
        nx, n_all = opti.nx, opti.np
        n_user = n_all - model.size
        self.n_user = n_user
        X, Pu, Pm = ca.SX.sym("x", nx), ca.SX.sym("p", n_user), ca.SX.sym("m", model.size)
        fg = ca.Function("fg", [opti.x, opti.p], [opti.f, opti.g]).expand()
        f, g = fg(X, ca.vertcat(Pu, Pm))
        ng = g.shape[0]
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", ng)
        hess, _ = ca.hessian(lam_f * f + ca.dot(lam_g, g), X)
        sx = {
            "fg": ca.Function("nlp_fg", [X, Pu, Pm], [f, g]),
            "grad": ca.Function("nlp_grad", [X, Pu, Pm], [f, ca.gradient(f, X)]),
            "jac": ca.Function("nlp_jac", [X, Pu, Pm], [g, ca.jacobian(g, X)]),
            "hess": ca.Function("nlp_hess", [X, Pu, Pm, lam_f, lam_g], [ca.triu(hess)]),
        }
        pts = ca.Function("points", [opti.x, opti.p], [points]).expand()
        # The expansion points do not depend on the model's block: zeros there.
        self._points = ca.Function("points_x", [X, Pu], [pts(X, ca.vertcat(Pu, ca.DM.zeros(model.size)))])
        self._model = _ModelAt(model.m)
        x, p = ca.MX.sym("x", nx), ca.MX.sym("p", n_user)
        lf, lg = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", ng)
        m = self._model(self._points(x, p))
        f_mx, g_mx = sx["fg"](x, p, m)
        opts = {
            "grad_f": ca.Function("nlp_grad_f", [x, p], list(sx["grad"](x, p, m)), ["x", "p"], ["f", "grad_f_x"]),
            "jac_g": ca.Function("nlp_jac_g", [x, p], list(sx["jac"](x, p, m)), ["x", "p"], ["g", "jac_g_x"]),
            "hess_lag": ca.Function("nlp_hess_l", [x, p, lf, lg], [sx["hess"](x, p, m, lf, lg)],
                                    ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
            # Never differentiate f and g through the numeric model: no multiplier post-processing.
            "no_nlp_grad": True, "calc_lam_p": False, "calc_lam_x": False, "calc_f": False, "calc_g": False,
        }
        plugin, opts = solver.nlpsol_args(opts)
        self.settings = solver
        self.solver = ca.nlpsol(name, plugin, {"x": x, "p": p, "f": f_mx, "g": g_mx}, opts)
        self._bounds = ca.Function("bounds", [opti.p], [opti.lbg, opti.ubg])
        self._model_size = model.size

    def solve(self, p: np.ndarray, x0: np.ndarray, sdf: LocalSDF):
        """The solver from ``x0`` (nx,) with the parameters ``p`` (n_user,) in the signed distance
        ``sdf``: (x (nx,), stats dict)."""
        self._model.sdf = sdf
        p = np.asarray(p, float).ravel()
        lbg, ubg = self._bounds(np.concatenate([p, np.zeros(self._model_size)]))
        out = self.solver(x0=np.asarray(x0, float).ravel(), p=p, lbg=lbg, ubg=ubg)
        return np.asarray(out["x"]).ravel(), self.solver.stats()
