"""Certification of a motion: exact FCL clearance of the whole body on a fine interpolation.

A motion is a sequence of configurations ``Q`` (K, 4) = (depth_mm, roll_rad, theta1_rad,
theta2_rad), interpolated linearly between knots. The interpolation is refined until no body
point moves more than ``step_mm`` (``tol.certify_step_mm`` = 0.25 mm) between two consecutive
samples; the certificate is the exact minimum clearance over all those samples and all capsules
(planner.model.body, planner.world.clearance.collision), with where it happens.

Exact, but not brute force. Clearance of a capsule is 1-Lipschitz in the motion of its axis end
points (plus the change of its radius), so between two evaluated samples i < j of one capsule the
clearance of any sample m in between is at least ``max(c_i - D(i, m), c_j - D(m, j))``, D the
summed end-point motion. Intervals whose bound cannot beat the smallest clearance found so far are
dropped; the others are bisected, best bound first (Piyavskii-style branch and bound). The minimum
so found equals the minimum over every sample, and every sample dropped is proven to be at least
that far from the wall; ``samples`` counts all of them, ``exact_queries`` the FCL queries made.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field

import numpy as np

from planner.core.errors import ConfigError
from planner.core.tolerances import tol
from planner.model.body import RIGID_TUBE, body_model_for, check_configurations
from planner.model.kinematics import Kinematics
from planner.world.clearance.collision import CHECKER, Capsules, CollisionModel


@dataclass(frozen=True)
class Certificate:
    """The verdict on a motion. ``to_dict()`` gives the plan contract keys and the details."""

    ok: bool
    """True when the minimum clearance is at least ``margin_mm``."""
    checker: str
    """What computed it (library and method)."""
    min_clearance_mm: float
    """Smallest signed clearance of any capsule at any sample, mm (negative: penetration)."""
    samples: int
    """Configurations on the certified interpolation (knots included)."""
    margin_mm: float
    """Required clearance, mm."""
    knot: int
    """Index of the knot interval [knot, knot + 1] holding the minimum (the last knot: K - 1)."""
    t: float
    """Interpolation parameter in [0, 1) within that interval."""
    part: str
    """Body part at the minimum: 'S0'..'S12', 'needle' or 'rigid_tube'."""
    q: tuple[float, float, float, float]
    """Configuration at the minimum (depth_mm, roll_rad, theta1_rad, theta2_rad)."""
    body_mm: tuple[float, float, float]
    """Witness on the body surface (phantom frame)."""
    wall_mm: tuple[float, float, float]
    """Witness on the wall (phantom frame); ``|body_mm - wall_mm| = |min_clearance_mm|``."""
    step_mm: float
    """Largest body-point motion between consecutive samples that was allowed, mm."""
    exact_queries: int
    """FCL distance queries made (the rest of the samples were bounded, see the module docstring)."""
    time_s: float = field(default=0.0, compare=False)

    def where(self) -> str:
        """One line: where the minimum clearance is."""
        b = self.body_mm
        return f"knot {self.knot} + {self.t:.2f}, {self.part}, body point ({b[0]:.2f}, {b[1]:.2f}, {b[2]:.2f}) mm"

    def to_dict(self) -> dict:
        """Plain JSON types; non-finite numbers (nothing in front of the entry) become None."""

        def num(x):
            x = float(x)
            return x if math.isfinite(x) else None

        return {
            "ok": bool(self.ok),
            "checker": self.checker,
            "min_clearance_mm": num(self.min_clearance_mm),
            "samples": int(self.samples),
            "margin_mm": float(self.margin_mm),
            "where": {
                "knot": int(self.knot), "t": float(self.t), "part": self.part,
                "q": [num(x) for x in self.q],
                "body_mm": [num(x) for x in self.body_mm], "wall_mm": [num(x) for x in self.wall_mm],
            },
            "step_mm": float(self.step_mm),
            "exact_queries": int(self.exact_queries),
            "time_s": float(self.time_s),
        }


def interpolate(kin: Kinematics, Q: np.ndarray, entry2phantom: np.ndarray, step_mm: float, tilt_rad=(0.0, 0.0)):
    """Fine interpolation of knots ``Q`` (K, 2 + n): samples (S, 2 + n), their knot index (S,) and
    parameter t (S,), such that no body point moves more than ``step_mm`` between samples (the
    tube tilted by ``tilt_rad`` (tilt_x_rad, tilt_y_rad) about the entry origin throughout).

    Body-point motion between two configurations is bounded by the motion of the dense centreline
    samples plus the body radius times the summed change of roll and bends (a surface point sits
    at most one radius from the centreline, on a frame rotated by at most that angle); the rigid
    tube's points move by the change of depth plus its radius times the change of roll.
    """
    bm = body_model_for(kin)
    robot = kin.robot
    r_max = max(robot.radius_mm, robot.rigid_tube_diameter_mm / 2)
    K = len(Q)
    if K == 1:
        return Q.copy(), np.zeros(1, int), np.zeros(1)
    n_sub = np.ones(K - 1, int)
    for _ in range(8):
        t_list = [np.arange(n) / n for n in n_sub]
        knot = np.concatenate([np.full(n, k) for k, n in enumerate(n_sub)] + [[K - 1]])
        t = np.concatenate(t_list + [[0.0]])
        nxt = np.minimum(knot + 1, K - 1)
        S = Q[knot] + (Q[nxt] - Q[knot]) * t[:, None]
        pts = bm.points_batch(S, entry2phantom, tilt_rad).transpose(2, 0, 1)  # (3, S, P)
        move = np.linalg.norm(np.diff(pts, axis=1), axis=0).max(axis=1)
        dq = np.abs(np.diff(S, axis=0))
        turn = dq[:, 1]  # roll and every bend, summed in order
        for k in range(2, dq.shape[1]):
            turn = turn + dq[:, k]
        move = np.maximum(move, dq[:, 0]) + r_max * turn
        # Worst step within each knot interval; refine the intervals that are too coarse.
        worst = np.zeros(K - 1)
        np.maximum.at(worst, knot[:-1], move)
        if np.all(worst <= step_mm * (1 + 1e-9)):
            return S, knot, t
        n_sub = np.where(worst > step_mm, np.ceil(n_sub * worst / step_mm * 1.05).astype(int), n_sub)
    raise ConfigError("certification: the motion could not be interpolated finely enough (does it jump?)")


def certify_motion(model: CollisionModel, kin: Kinematics, Q, entry2phantom, margin_mm: float = 0.0,
                   step_mm: float = tol.certify_step_mm, tilt_rad=(0.0, 0.0)) -> Certificate:
    """Certify the motion through configurations ``Q`` (K, 4), or (K, 5) for a 3-section robot,
    in the phantom of ``model``.

    ``entry2phantom`` (4, 4) places the entry frame; ``margin_mm`` is the clearance the verdict
    requires (ok means min clearance >= margin_mm); ``step_mm`` bounds body-point motion between
    checks; ``tilt_rad`` (tilt_x_rad, tilt_y_rad) the rigid tube's tilt about the entry origin,
    held over the whole motion (the whole tube, to the entry plane, is certified). Returns a
    :class:`Certificate`.
    """
    t0 = time.perf_counter()
    Q = check_configurations(Q, kin.robot.n_sections)
    if not (math.isfinite(margin_mm)):
        raise ConfigError(f"margin_mm must be finite, got {margin_mm}")
    if not (0 < step_mm <= 5.0):
        raise ConfigError(f"step_mm = {step_mm} is outside (0, 5] mm")
    E = np.asarray(entry2phantom, float)
    S, knot_of, t_of = interpolate(kin, Q, E, step_mm, tilt_rad)
    caps = body_model_for(kin).capsules(S, E, tilt_rad)
    q0 = model.queries
    search = _MinimumSearch(model, caps)
    search.run(search.chains(S, kin.robot.rigid_tube_length_mm))
    best, n_s = search.best, len(S)
    s, m = best["s"], best["m"]
    if not math.isfinite(best["c"]):
        # Nothing of the body is in front of the entry plane at any sample.
        return Certificate(True, CHECKER, math.inf, n_s, float(margin_mm), 0, 0.0, "none", tuple(Q[0]),
                           (math.nan,) * 3, (math.nan,) * 3, step_mm, model.queries - q0, time.perf_counter() - t0)
    return Certificate(
        ok=bool(best["c"] >= margin_mm), checker=CHECKER, min_clearance_mm=best["c"], samples=int(n_s),
        margin_mm=float(margin_mm), knot=int(knot_of[s]), t=float(t_of[s]), part=caps.parts[m],
        q=tuple(float(x) for x in S[s]), body_mm=tuple(float(x) for x in best["body"]),
        wall_mm=tuple(float(x) for x in best["wall"]), step_mm=float(step_mm),
        exact_queries=int(model.queries - q0), time_s=time.perf_counter() - t0,
    )


class _MinimumSearch:
    """The branch and bound of the module docstring over the capsules ``caps`` (S samples, M
    capsules): exact clearances ``c`` (S, M) where evaluated (NaN elsewhere) and the ``best``
    {'c', 's', 'm', 'body', 'wall'} found so far."""

    def __init__(self, model: CollisionModel, caps: Capsules):
        self.model = model
        self.caps = caps
        n_s, n_m = caps.radius_mm.shape
        # Per capsule, the bound on its clearance change between consecutive samples.
        step = np.maximum(np.linalg.norm(np.diff(caps.p0_mm, axis=0), axis=2),
                          np.linalg.norm(np.diff(caps.p1_mm, axis=0), axis=2)) + np.abs(np.diff(caps.radius_mm, axis=0))
        self.cum = np.vstack([np.zeros((1, n_m)), np.cumsum(step, axis=0)])  # (S, M)
        self.c = np.full((n_s, n_m), np.nan)
        self.best = {"c": np.inf, "s": 0, "m": 0, "body": (np.nan,) * 3, "wall": (np.nan,) * 3}

    def evaluate(self, pairs: list[tuple[int, int]]) -> None:
        """Exact clearance of the (sample, capsule) ``pairs``, in one batch of queries."""
        caps = self.caps
        s_idx = np.array([p[0] for p in pairs])
        m_idx = np.array([p[1] for p in pairs])
        sub = Capsules(caps.p0_mm[s_idx, m_idx], caps.p1_mm[s_idx, m_idx], caps.radius_mm[s_idx, m_idx],
                       caps.active[s_idx, m_idx], tuple(caps.parts[m] for m in m_idx))
        cl = self.model.clearance(sub)
        self.c[s_idx, m_idx] = cl.clearance_mm
        i = int(np.argmin(cl.clearance_mm))
        if cl.clearance_mm[i] < self.best["c"]:
            self.best.update(c=float(cl.clearance_mm[i]), s=int(s_idx[i]), m=int(m_idx[i]),
                             body=tuple(cl.body_mm[i]), wall=tuple(cl.wall_mm[i]))

    def bound(self, m: int, i: int, j: int) -> float:
        """Lower bound on the clearance of capsule m at samples strictly between i and j."""
        ci, cj = self.c[i, m], self.c[j, m]
        D = self.cum[j, m] - self.cum[i, m]
        fi, fj = math.isfinite(ci), math.isfinite(cj)
        if fi and fj:
            return min(ci, cj, 0.5 * (ci + cj - D))
        if fi:
            return ci - D
        if fj:
            return cj - D
        return -math.inf  # inactive at both ends: no bound, look inside

    def chains(self, S: np.ndarray, rigid_tube_length_mm: float) -> list[int]:
        """The capsules whose samples must be searched (``S`` (S, 4) the samples): all but the
        rigid tube when one query settles it.

        The rigid tube lies on its axis (the entry axis, or one line through the entry origin when
        tilted: the tilt is held over a motion) from the entry plane to the base: at any sample it is
        a sub-segment of the tube at the deepest sample, so (while that one is not penetrating, i.e.
        no tube is ever wholly outside) its clearance there is the tube's minimum: one query."""
        caps = self.caps
        chains = list(range(caps.radius_mm.shape[1]))
        m_tube = caps.parts.index(RIGID_TUBE) if RIGID_TUBE in caps.parts else None
        if m_tube is not None and np.any(caps.active[:, m_tube]) and S[:, 0].max() <= rigid_tube_length_mm:
            deepest = int(np.argmax(np.where(caps.active[:, m_tube], S[:, 0], -np.inf)))
            self.evaluate([(deepest, m_tube)])
            if self.c[deepest, m_tube] >= 0:
                chains.remove(m_tube)
        return chains

    def run(self, chains: list[int], below_mm: float | None = None, batch_size: int = 256) -> None:
        """Evaluate both ends of every chain, then bisect the intervals whose bound could beat the
        best clearance, best bound first, ``batch_size`` midpoints a batch. With ``below_mm`` the
        search only decides whether some sample comes closer than that: intervals whose bound is
        not below it are dropped, and it stops as soon as one sample is."""
        n_s = self.c.shape[0]
        ends = sorted({0, n_s - 1})
        self.evaluate([(s, m) for s in ends for m in chains])
        heap: list[tuple[float, int, int, int]] = []
        if n_s > 2:
            for m in chains:
                heapq.heappush(heap, (self.bound(m, 0, n_s - 1), m, 0, n_s - 1))

        def worth(lb: float) -> bool:
            if below_mm is None:
                return lb < self.best["c"]
            return lb < below_mm <= self.best["c"]

        while heap and worth(heap[0][0]):
            batch = []
            while heap and worth(heap[0][0]) and len(batch) < batch_size:
                batch.append(heapq.heappop(heap))
            mids = [((i + j) // 2, m) for _, m, i, j in batch]
            self.evaluate(mids)
            for (_, m, i, j), (mid, _) in zip(batch, mids, strict=True):
                for a, b in ((i, mid), (mid, j)):
                    if b - a > 1:
                        lb = self.bound(m, a, b)
                        if worth(lb):
                            heapq.heappush(heap, (lb, m, a, b))


def motion_clears(model: CollisionModel, kin: Kinematics, Q, entry2phantom, margin_mm: float,
                  step_mm: float = tol.certify_step_mm, tilt_rad=(0.0, 0.0)) -> bool:
    """Whether every sample of the motion through ``Q`` (K, 4) clears the wall by ``margin_mm``: the
    yes/no version of :func:`certify_motion` (same samples, same bounds), which stops at the first
    sample closer than the margin and never refines an interval that cannot be. For sampling
    planners that ask this of many short motions."""
    Q = check_configurations(Q, kin.robot.n_sections)
    E = np.asarray(entry2phantom, float)
    S, _, _ = interpolate(kin, Q, E, step_mm, tilt_rad)
    search = _MinimumSearch(model, body_model_for(kin).capsules(S, E, tilt_rad))
    search.run(list(range(search.c.shape[1])), below_mm=float(margin_mm), batch_size=64)
    return bool(search.best["c"] >= margin_mm)


def certify_brute_force(model: CollisionModel, kin: Kinematics, Q, entry2phantom, step_mm: float = tol.certify_step_mm,
                        tilt_rad=(0.0, 0.0)):
    """Reference: exact clearance of every capsule at every sample (S, M) and the samples (S, 4).
    Slow; for tests and benchmarks of :func:`certify_motion`."""
    Q = check_configurations(Q, kin.robot.n_sections)
    E = np.asarray(entry2phantom, float)
    S, _, _ = interpolate(kin, Q, E, step_mm, tilt_rad)
    return model.clearance(body_model_for(kin).capsules(S, E, tilt_rad)).clearance_mm, S


__all__ = ["Certificate", "certify_motion", "motion_clears", "certify_brute_force", "interpolate", "RIGID_TUBE"]
