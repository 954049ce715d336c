"""RRT-Connect (OMPL) in the insertion's configuration space, as a seed provider.

The space is ``q = (depth_mm, roll_rad, theta1_rad, theta2_rad)`` with the insertion problem's
bounds (depth from the start pose outside the anatomy to the deepest the straight rigid tube may
go; roll in [-pi, pi]; bends within the robot's limits), from a start pose given by the caller. The
goal is a **region**: the needle tip within ``tip_tolerance_mm`` of the target, tested by FK and
sampled by exact inverse kinematics of a random point of the tolerance ball (:class:`TipIK`).
Unlike the insertion NLP it need not keep the depth monotone, the roll fixed or the bend change per
mm bounded, nor point the needle along the branch.

Validity: a state is valid when ``CollisionModel.clearance(body.capsules(q))`` is at least the
margin (the certificate's capsules and FCL queries); a motion is valid when every sample of
``planner.world.clearance.certify.interpolate`` is, decided with the certificate's own Lipschitz bounds
(:class:`FCLChecker`). The simplified path is then certified with ``certify_motion``.

Budget: ``RRTSettings.max_iterations > 0`` stops the search after that many iterations and the
simplification after ``simplify_iterations`` (deterministic for a seed: OMPL's RNG is seeded before
each query's planner is built); ``max_iterations = 0`` uses the wall-clock limits instead (the
benchmark's setting). The path becomes an initial guess of the insertion NLP through
:func:`planner.planning.seeds.guess_from_path`.

OMPL is an optional dependency (the ``bench`` extra): it is imported inside :meth:`RRTConnect.plan`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError
from planner.core.tolerances import tol
from planner.model.body import body_model_for
from planner.model.kinematics import Kinematics, entry_frame
from planner.world.clearance.certify import certify_motion, motion_clears
from planner.world.clearance.collision import CollisionModel


@dataclass(frozen=True)
class RRTSettings:
    """Settings of RRT-Connect. mm, rad, s."""

    max_iterations: int = 0
    """Deterministic budget: search iterations of one query (termination checks, about one per
    RRT-Connect iteration); 0 uses ``time_limit_s`` instead."""
    simplify_iterations: int = 2
    """Deterministic budget of OMPL's path simplification (termination checks; one check lets a
    whole pass run, seconds on a long path), with ``max_iterations > 0``; 0 keeps the raw path."""
    time_limit_s: float = 10.0
    """Wall-clock limit of one query's search, with ``max_iterations = 0``."""
    simplify_time_s: float = 3.0
    """Wall-clock limit of OMPL's path simplification, with ``max_iterations = 0``."""
    range_mm: float = 0.0
    """RRT-Connect extension length in the (mm, rad) Euclidean metric; 0 lets OMPL choose (20 % of the extent)."""
    margin_mm: float = 0.3
    """Least clearance of every capsule (the insertion's margin)."""
    tip_tolerance_mm: float = 1.0
    """Goal region: needle tip within this distance of the target (the insertion's tolerance)."""
    seed: int = 4
    """Seed of OMPL's RNG and of the goal sampler, set before every query."""

    def __post_init__(self):
        for name, v, lo, hi in (("max_iterations", self.max_iterations, 0, 10**9),
                                ("simplify_iterations", self.simplify_iterations, 0, 10**9),
                                ("time_limit_s", self.time_limit_s, 0.01, 3600.0),
                                ("simplify_time_s", self.simplify_time_s, 0.0, 3600.0),
                                ("range_mm", self.range_mm, 0.0, 1e4),
                                ("margin_mm", self.margin_mm, 0.0, 10.0),
                                ("tip_tolerance_mm", self.tip_tolerance_mm, 0.01, 50.0),
                                ("seed", self.seed, 1, 2**31 - 1)):
            if not (lo <= v <= hi):
                raise ConfigError(f"RRT setting {name} = {v!r} is outside [{lo}, {hi}]")

    @property
    def deterministic(self) -> bool:
        """Whether the budget is counted in iterations (not wall-clock)."""
        return self.max_iterations > 0


# ---- the validity checker ------------------------------------------------------------------
class FCLChecker:
    """Exact FCL validity of states and motions, the decision form of ``certify_motion``.

    ``state_clearance(q (4,)) -> float`` the least capsule clearance (mm, +inf when nothing is in
    front of the entry plane); ``motion_ok(qa (4,), qb (4,)) -> bool`` True iff every sample of
    ``interpolate(kin, [qa, qb], entry2phantom, step_mm)`` clears the wall by ``margin_mm``, which
    is exactly ``certify_motion(..., margin_mm).ok`` for the two-knot motion. Samples are proven
    clear without a query by the certificate's bound (capsule clearance is 1-Lipschitz in the
    motion of its end points plus its radius change), refined by bisection only where the bound
    falls below the margin, and the first sample found below the margin ends the check.
    """

    def __init__(self, model: CollisionModel, kin: Kinematics, entry2phantom: np.ndarray, margin_mm: float,
                 step_mm: float = tol.certify_step_mm):
        self.model = model
        self.kin = kin
        self.body = body_model_for(kin)
        self.E = np.asarray(entry2phantom, float)
        self.margin_mm = float(margin_mm)
        self.step_mm = float(step_mm)
        self.state_checks = 0
        self.motion_checks = 0
        self._cache: dict[tuple, np.ndarray] = {}

    def capsule_clearance(self, q) -> np.ndarray:
        """(M,) clearance of each capsule at ``q`` (4,), mm (cached: tree nodes are checked again
        as motion end points)."""
        key = tuple(float(x) for x in q)
        c = self._cache.get(key)
        if c is None:
            self.state_checks += 1
            c = self.model.clearance(self.body.capsules(np.asarray(key), self.E)).clearance_mm
            if len(self._cache) > 20000:
                self._cache.clear()
            self._cache[key] = c
        return c

    def state_clearance(self, q) -> float:
        return float(np.min(self.capsule_clearance(q)))

    def state_ok(self, q) -> bool:
        return self.state_clearance(q) >= self.margin_mm

    def motion_ok(self, qa, qb) -> bool:
        """The straight motion qa -> qb clears the wall by the margin at every sample: the same
        samples and Lipschitz bounds as espin's certificate (planner.world.clearance.certify.motion_clears)."""
        self.motion_checks += 1
        if min(self.capsule_clearance(qa).min(), self.capsule_clearance(qb).min()) < self.margin_mm:
            return False
        return motion_clears(self.model, self.kin, np.array([qa, qb], float), self.E, self.margin_mm, self.step_mm)


# ---- the goal region -----------------------------------------------------------------------
class TipIK:
    """Exact inverse kinematics of the needle tip for the straight, rolled, pushed tube.

    In the entry frame the tip is ``Rz(roll) tip_base(theta) + (0, 0, depth)``, so for a point at
    radius rho from the entry axis any bend pair whose tip lies at radius rho in the base frame
    reaches it with a closed-form roll and depth. The bend pairs come from a table of
    tip_base over a (N, N) grid of the bend limits, crossing the level set rho by linear
    interpolation; the final tip is recomputed by FK (so the caller can test the tolerance).
    """

    def __init__(self, kin: Kinematics, grid: int = 121):
        lim1, lim2 = kin.robot.bend_limits_rad
        self.kin = kin
        self.t1 = np.linspace(-lim1, lim1, grid)
        self.t2 = np.linspace(-lim2, lim2, grid)
        T1, T2 = np.meshgrid(self.t1, self.t2, indexing="ij")
        p = np.asarray(kin.tip_fn.map(grid * grid)(np.vstack([T1.ravel(), T2.ravel()]))[0])  # (3, G*G)
        self.rho = np.hypot(p[0], p[1]).reshape(grid, grid)
        self.rho_max = float(self.rho.max())

    def bend_pairs(self, rho: float) -> np.ndarray:
        """(P, 2) bend pairs (theta1, theta2) on the grid's level set ``rho`` (mm)."""
        f = self.rho - rho
        out = []
        # Crossings along theta2 (fixed theta1 rows) and along theta1 (fixed theta2 columns).
        a, b = f[:, :-1], f[:, 1:]
        i, j = np.nonzero((a <= 0) != (b <= 0))
        w = a[i, j] / (a[i, j] - b[i, j])
        out.append(np.column_stack([self.t1[i], self.t2[j] + w * (self.t2[j + 1] - self.t2[j])]))
        a, b = f[:-1, :], f[1:, :]
        i, j = np.nonzero((a <= 0) != (b <= 0))
        w = a[i, j] / (a[i, j] - b[i, j])
        out.append(np.column_stack([self.t1[i] + w * (self.t1[i + 1] - self.t1[i]), self.t2[j]]))
        return np.vstack(out)

    def solve(self, point_entry: np.ndarray, theta: np.ndarray) -> np.ndarray:
        """q (4,) that puts the tip of bends ``theta`` (2,) at ``point_entry`` (3,) as closely as the
        bends' base-frame radius allows (exactly when it equals the point's radius)."""
        tip, _ = self.kin.tip(float(theta[0]), float(theta[1]))
        roll = math.atan2(point_entry[1], point_entry[0]) - math.atan2(tip[1], tip[0])
        roll = (roll + math.pi) % (2 * math.pi) - math.pi
        return np.array([point_entry[2] - tip[2], roll, theta[0], theta[1]])


def tip_in_phantom(kin: Kinematics, q: np.ndarray, entry2phantom: np.ndarray) -> np.ndarray:
    """Needle tip (3,) mm in the phantom frame at configuration ``q`` (4,)."""
    tip, _ = kin.tip(float(q[2]), float(q[3]))
    c, s = math.cos(q[1]), math.sin(q[1])
    p_entry = np.array([c * tip[0] - s * tip[1], s * tip[0] + c * tip[1], tip[2] + q[0]])
    return entry2phantom[:3, :3] @ p_entry + entry2phantom[:3, 3]


# ---- the planner ---------------------------------------------------------------------------
@dataclass
class RRTResult:
    """One RRT-Connect query: found (exact solution), certified, the simplified path, timings."""

    target: str
    found: bool
    ok: bool
    """Found, and the simplified path passed ``certify_motion`` at the margin."""
    status: str
    Q: np.ndarray | None
    """(K, 4) simplified path (depth_mm, roll_rad, theta1_rad, theta2_rad), or None."""
    time_s: float
    """Search + simplification + certification, s."""
    search_time_s: float
    simplify_time_s: float
    certify_time_s: float
    min_clearance_mm: float
    tip_error_mm: float
    state_checks: int
    motion_checks: int
    goal_samples: int


class _Query:
    """One query's OMPL objects (kept alive together: OMPL holds only raw pointers to the Python
    checkers and the goal)."""

    def __init__(self, ob, rrt: RRTConnect, target_mm: np.ndarray, rng: np.random.Generator):
        kin = rrt.kin
        lim1, lim2 = kin.robot.bend_limits_rad
        self.checker = FCLChecker(rrt.model, kin, rrt.entry2phantom, rrt.settings.margin_mm)
        space = ob.RealVectorStateSpace(4)
        bounds = ob.RealVectorBounds(4)
        for i, (lo, hi) in enumerate([rrt.depth_bounds_mm, (-math.pi, math.pi), (-lim1, lim1), (-lim2, lim2)]):
            bounds.setLow(i, lo)
            bounds.setHigh(i, hi)
        space.setBounds(bounds)
        self.space = space
        self.si = si = ob.SpaceInformation(space)
        checker = self.checker

        class Validity(ob.StateValidityChecker):
            def isValid(self, state):
                return checker.state_ok(_q_of(state))

        class Motion(ob.MotionValidator):
            def checkMotion(self, s1, s2, *last_valid):
                return checker.motion_ok(_q_of(s1), _q_of(s2))

        self.validity, self.motion = Validity(si), Motion(si)
        si.setStateValidityChecker(self.validity)
        si.setMotionValidator(self.motion)
        si.setup()
        self.pdef = ob.ProblemDefinition(si)
        start = si.allocState()
        for i in range(4):
            start[i] = float(rrt.start_q[i])
        self.pdef.addStartState(start)
        self.goal = _tip_goal(ob, si, rrt, target_mm, rng)
        self.pdef.setGoal(self.goal)


def _q_of(state) -> np.ndarray:
    return np.array([state[0], state[1], state[2], state[3]])


def _tip_goal(ob, si, rrt: RRTConnect, target_mm: np.ndarray, rng: np.random.Generator):
    """The goal region (needle tip within the tolerance of ``target_mm``, by FK), sampled by exact IK."""
    kin, E, ik, tol_mm = rrt.kin, rrt.entry2phantom, rrt.ik, rrt.settings.tip_tolerance_mm
    target_entry = np.linalg.inv(E) @ np.append(target_mm, 1.0)
    dlo, dhi = rrt.depth_bounds_mm

    class TipGoal(ob.GoalSampleableRegion):
        def __init__(self, si_):
            super().__init__(si_)
            self.setThreshold(tol_mm)
            self.samples = 0
            # The ball of tolerance must hold some reachable radius, or there is nothing to sample.
            self.reachable = math.hypot(target_entry[0], target_entry[1]) - tol_mm <= ik.rho_max

        def distanceGoal(self, state):
            return float(np.linalg.norm(tip_in_phantom(kin, _q_of(state), E) - target_mm))

        def sampleGoal(self, state):
            self.samples += 1
            q = np.array([dhi + 1.0, 0.0, 0.0, 0.0])  # out of bounds unless IK finds one: OMPL discards it
            for _ in range(20):
                # A uniform point of the ball of 0.9 x tolerance, then a bend pair on its level set.
                v = rng.normal(size=3)
                p = target_entry[:3] + v / np.linalg.norm(v) * 0.9 * tol_mm * rng.uniform() ** (1 / 3)
                pairs = ik.bend_pairs(math.hypot(p[0], p[1]))
                if not len(pairs):
                    continue
                cand = ik.solve(p, pairs[rng.integers(len(pairs))])
                if dlo <= cand[0] <= dhi and np.linalg.norm(tip_in_phantom(kin, cand, E) - target_mm) <= tol_mm:
                    q = cand
                    break
            for i in range(4):
                state[i] = float(q[i])

        def maxSampleCount(self):
            return 1_000_000 if self.reachable else 0

    return TipGoal(si)


def _budget(ob, iterations: int):
    """A PlannerTerminationCondition that ends after ``iterations`` checks."""
    count = [0]

    def done() -> bool:
        count[0] += 1
        return count[0] > iterations

    return ob.PlannerTerminationCondition(done)


class RRTConnect:
    """OMPL RRT-Connect (+ PathSimplifier) in one lumen; :meth:`plan` per target.

    ``model`` the lumen's FCL model, ``entry2phantom`` (4, 4), ``depth_bounds_mm`` (lo, hi) of the
    base depth, ``start_q`` (4,) the start configuration. :meth:`for_phantom` builds one for a
    phantom and times that preparation (``prepare_time_s``).
    """

    def __init__(self, model: CollisionModel, kin: Kinematics, entry2phantom: np.ndarray,
                 depth_bounds_mm: tuple[float, float], start_q, settings: RRTSettings = RRTSettings()):
        t0 = time.perf_counter()
        lo, hi = (float(x) for x in depth_bounds_mm)
        if not lo < hi:
            raise ConfigError(f"depth bounds ({lo}, {hi}) mm are empty; the upper bound must exceed the lower")
        self.kin = kin
        self.settings = settings
        self.entry2phantom = np.asarray(entry2phantom, float)
        self.model = model
        self.ik = TipIK(kin)
        self.depth_bounds_mm = (lo, hi)
        self.start_q = np.asarray(start_q, float)
        self.prepare_time_s = time.perf_counter() - t0

    @classmethod
    def for_phantom(cls, phantom, kin: Kinematics, depth_bounds_mm, start_q, settings: RRTSettings = RRTSettings()):
        t0 = time.perf_counter()
        model = CollisionModel.from_phantom(phantom)
        out = cls(model, kin, entry_frame(phantom.entry.origin_mm, phantom.entry.axis), depth_bounds_mm, start_q, settings)
        out.prepare_time_s = time.perf_counter() - t0
        return out

    def plan(self, name: str, target_mm: np.ndarray) -> RRTResult:
        """Plan to the needle-tip goal ``target_mm`` (3,) in the phantom frame."""
        # OMPL is an optional heavy dependency (the bench extra): only a query needs it.
        from ompl import base as ob  # optional, see above
        from ompl import geometric as og  # optional, see above
        from ompl import util as ou  # optional, see above

        st = self.settings
        t_start = time.perf_counter()
        ou.setLogLevel(ou.LOG_NONE)  # reseeding after the first query logs an error; the seed still takes
        ou.RNG.setSeed(st.seed)  # before the planner and the simplifier are built: their RNGs follow it
        target_mm = np.asarray(target_mm, float)
        query = _Query(ob, self, target_mm, np.random.default_rng(st.seed))
        search = og.RRTConnect(query.si)
        if st.range_mm > 0:
            search.setRange(float(st.range_mm))
        search.setProblemDefinition(query.pdef)
        search.setup()
        t0 = time.perf_counter()
        budget = _budget(ob, st.max_iterations) if st.deterministic else float(st.time_limit_s)
        status = str(search.solve(budget))
        search_s = time.perf_counter() - t0
        found = bool(query.pdef.hasExactSolution()) and not query.pdef.hasApproximateSolution()
        Q, simplify_s, certify_s, clearance, tip_err, ok = None, 0.0, 0.0, math.nan, math.nan, False
        if found:
            path = query.pdef.getSolutionPath()
            t0 = time.perf_counter()
            if not st.deterministic:
                og.PathSimplifier(query.si, query.goal).simplify(path, float(st.simplify_time_s))
            elif st.simplify_iterations:
                og.PathSimplifier(query.si, query.goal).simplify(path, _budget(ob, st.simplify_iterations))
            simplify_s = time.perf_counter() - t0
            Q = np.array([_q_of(path.getState(i)) for i in range(path.getStateCount())])
            t0 = time.perf_counter()
            cert = certify_motion(self.model, self.kin, Q, self.entry2phantom, margin_mm=st.margin_mm)
            certify_s = time.perf_counter() - t0
            clearance, ok = cert.min_clearance_mm, cert.ok
            tip_err = float(np.linalg.norm(tip_in_phantom(self.kin, Q[-1], self.entry2phantom) - target_mm))
        checker = query.checker
        return RRTResult(name, found, ok, status, Q, time.perf_counter() - t_start, search_s, simplify_s, certify_s,
                         float(clearance), tip_err, checker.state_checks, checker.motion_checks, query.goal.samples)
