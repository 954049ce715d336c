"""Insertion planning (issue 4): espin's planner against OMPL RRT-Connect + path simplification,
on the same targets, in one run, with the same exact FCL validity checker.

What is compared, per target (the main and lobar bronchi of the shipped phantoms that the 5 mm
robot can enter by diameter, ``AirwayTree.suggested_targets``):

- **espin**: ``InsertionPlanner.plan(target)`` (CasADi/IPOPT on the smooth SDF, resampled at 1 mm,
  certified by ``certify_motion``, margin raised and re-solved if needed). Its time includes the
  certification; the one-off per-phantom preparation (FCL model, SDF, NLP build) is reported
  separately.
- **RRT-Connect** (OMPL, ``ompl.geometric.RRTConnect``) in the same configuration space
  ``q = (depth_mm, roll_rad, theta1_rad, theta2_rad)`` with espin's bounds (depth from the start
  pose outside the anatomy to the deepest the straight rigid tube may go; roll in [-pi, pi]; bends
  within the robot's limits), from espin's start pose (needle 1 mm behind the entry plane,
  straight). The goal is a **region**: needle tip within ``tip_tolerance_mm`` of the target, tested
  by FK (:class:`TipGoal`); it is sampled by exact inverse kinematics of a random point of the
  tolerance ball (depth and roll are closed-form once the bends are chosen, see
  :class:`TipIK`). Unlike espin the RRT does not have to keep the depth monotone, the roll fixed or
  the bend change per mm bounded, nor point the needle along the branch; those are relaxations in
  its favour and the path metrics show what it does with them.
  Validity: a state is valid when ``CollisionModel.clearance(body.capsules(q))`` is at least the
  margin (the same capsules and FCL queries as the certificate); a motion is valid when every
  sample of ``planner.world.certify.interpolate`` (no body point moves more than 0.25 mm between samples)
  is, decided with the certificate's own Lipschitz bounds (:class:`FCLChecker`). The simplified
  path is then certified with ``certify_motion``; a path that fails it counts as a failure.
  RRT's time includes goal sampling, the search, simplification and certification; its
  preparation (its own FCL model and the IK table) is reported separately.

Path metrics (both planners, :func:`path_metrics`): the motion is densified and re-parametrised by
the needle tip's travel ``s`` (mm, phantom frame), then sampled every 1 mm of ``s``; roughness is
the sum of squared second differences of (theta1, theta2) on that grid per mm of travel, and the
largest bend change per mm of travel; also total bend travel, roll travel and depth travelled
backwards.

Goals of the issue: success rate at least RRT-Connect's, >= 3x faster, more clearance, smoother
bends, median <= 0.5 s per target including certification. ``met`` says which hold.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.insertion_goals import goals, goals_table, whole_command
from benchmarks.output import bench_out_dir
from planner.core.cache import using_cache_dir
from planner.core.errors import ConfigError, EspinError
from planner.core.tolerances import tol
from planner.model.body import body_model_for
from planner.model.kinematics import Kinematics, entry_frame, kinematics_for
from planner.world.certify import certify_motion, interpolate, motion_clears
from planner.world.collision import CollisionModel

FIG_DIR = bench_out_dir()  # the harness's --out (imported after it is set)
TARGET_NAMES = ("RMB", "LMB", "BI", "RUL", "RML", "RLL", "LUL", "LLL")
"""Main and lobar bronchi (and the bronchus intermedius), in this order."""
QUICK_PHANTOMS = ("phantoms/default.stl",)
QUICK_TARGETS = 3


@dataclass(frozen=True)
class RRTSettings:
    """Settings of the RRT-Connect baseline. mm, rad, s."""

    time_limit_s: float = 10.0
    """Wall-clock limit of one RRT-Connect query (search only)."""
    simplify_time_s: float = 3.0
    """Wall-clock limit of OMPL's path simplification of a found path."""
    range_mm: float = 0.0
    """RRT-Connect extension length in the (mm, rad) Euclidean metric; 0 lets OMPL choose (20 % of the extent)."""
    margin_mm: float = 0.3
    """Least clearance of every capsule (the same as espin's margin)."""
    tip_tolerance_mm: float = 1.0
    """Goal region: needle tip within this distance of the target (espin's tolerance)."""
    seed: int = 4
    """Seed of OMPL's RNG (set once per process) and of the goal sampler."""

    def __post_init__(self):
        for name, v, lo, hi in (("time_limit_s", self.time_limit_s, 0.01, 3600.0),
                                ("simplify_time_s", self.simplify_time_s, 0.0, 3600.0),
                                ("range_mm", self.range_mm, 0.0, 1e4),
                                ("margin_mm", self.margin_mm, 0.0, 10.0),
                                ("tip_tolerance_mm", self.tip_tolerance_mm, 0.01, 50.0)):
            if not (lo <= v <= hi):
                raise ConfigError(f"RRT setting {name} = {v!r} is outside [{lo}, {hi}]")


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
        samples and Lipschitz bounds as espin's certificate (planner.world.certify.motion_clears)."""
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


# ---- the baseline --------------------------------------------------------------------------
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


class RRTConnectBaseline:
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
        self.rng = np.random.default_rng(settings.seed)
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
        from ompl import base as ob
        from ompl import geometric as og

        st = self.settings
        kin, E = self.kin, self.entry2phantom
        lim1, lim2 = kin.robot.bend_limits_rad
        t_start = time.perf_counter()
        checker = FCLChecker(self.model, kin, E, st.margin_mm)
        space = ob.RealVectorStateSpace(4)
        bounds = ob.RealVectorBounds(4)
        for i, (lo, hi) in enumerate([self.depth_bounds_mm, (-math.pi, math.pi), (-lim1, lim1), (-lim2, lim2)]):
            bounds.setLow(i, lo)
            bounds.setHigh(i, hi)
        space.setBounds(bounds)
        si = ob.SpaceInformation(space)

        def q_of(state) -> np.ndarray:
            return np.array([state[0], state[1], state[2], state[3]])

        class Validity(ob.StateValidityChecker):
            def isValid(self, state):
                return checker.state_ok(q_of(state))

        class Motion(ob.MotionValidator):
            def checkMotion(self, s1, s2, *last_valid):
                return checker.motion_ok(q_of(s1), q_of(s2))

        target_mm = np.asarray(target_mm, float)
        target_entry = np.linalg.inv(E) @ np.append(target_mm, 1.0)
        ik, rng, tol_mm = self.ik, self.rng, st.tip_tolerance_mm
        dlo, dhi = self.depth_bounds_mm
        samples = [0]

        class TipGoal(ob.GoalSampleableRegion):
            """Needle tip within the tolerance of the target (FK); sampled by exact IK."""

            def __init__(self, si_):
                super().__init__(si_)
                self.setThreshold(tol_mm)
                rho = math.hypot(target_entry[0], target_entry[1])
                # The ball of tolerance must hold some reachable radius, or there is nothing to sample.
                self.reachable = rho - tol_mm <= ik.rho_max

            def distanceGoal(self, state):
                return float(np.linalg.norm(tip_in_phantom(kin, q_of(state), E) - target_mm))

            def sampleGoal(self, state):
                samples[0] += 1
                q = None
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
                if q is None:
                    q = np.array([dhi + 1.0, 0.0, 0.0, 0.0])  # out of bounds: OMPL discards it
                for i in range(4):
                    state[i] = float(q[i])

            def maxSampleCount(self):
                return 1_000_000 if self.reachable else 0

        validity = Validity(si)
        motion = Motion(si)
        si.setStateValidityChecker(validity)
        si.setMotionValidator(motion)
        si.setup()
        pdef = ob.ProblemDefinition(si)
        start = si.allocState()
        for i in range(4):
            start[i] = float(self.start_q[i])
        pdef.addStartState(start)
        goal = TipGoal(si)
        pdef.setGoal(goal)
        planner = og.RRTConnect(si)
        if st.range_mm > 0:
            planner.setRange(float(st.range_mm))
        planner.setProblemDefinition(pdef)
        planner.setup()
        t0 = time.perf_counter()
        status = str(planner.solve(float(st.time_limit_s)))
        search_s = time.perf_counter() - t0
        found = bool(pdef.hasExactSolution()) and not pdef.hasApproximateSolution()
        Q, simplify_s, certify_s, clearance, tip_err, ok = None, 0.0, 0.0, math.nan, math.nan, False
        if found:
            path = pdef.getSolutionPath()
            t0 = time.perf_counter()
            og.PathSimplifier(si, goal).simplify(path, float(st.simplify_time_s))
            simplify_s = time.perf_counter() - t0
            Q = np.array([q_of(path.getState(i)) for i in range(path.getStateCount())])
            t0 = time.perf_counter()
            cert = certify_motion(self.model, kin, Q, E, margin_mm=st.margin_mm)
            certify_s = time.perf_counter() - t0
            clearance, ok = cert.min_clearance_mm, cert.ok
            tip_err = float(np.linalg.norm(tip_in_phantom(kin, Q[-1], E) - target_mm))
        return RRTResult(name, found, ok, status, Q, time.perf_counter() - t_start, search_s, simplify_s, certify_s,
                         float(clearance), tip_err, checker.state_checks, checker.motion_checks, samples[0])


# ---- path metrics --------------------------------------------------------------------------
def path_metrics(kin: Kinematics, Q: np.ndarray, entry2phantom: np.ndarray, grid_mm: float = 1.0) -> dict:
    """Smoothness of a motion through knots ``Q`` (K, 4), linear between knots.

    The motion is densified (``interpolate``, 0.25 mm body motion), re-parametrised by needle-tip
    travel ``s`` (mm) and sampled every ``grid_mm`` of ``s``. Returns tip_path_mm,
    bend_d2_sumsq_per_mm_rad2 (sum over the grid of ||theta[k+1] - 2 theta[k] + theta[k-1]||^2,
    divided by the tip travel), max_bend_change_deg_per_mm (largest |delta theta| of either
    section between grid points), bend_travel_deg (sum of |d theta1| + |d theta2|),
    roll_travel_deg and depth_backtrack_mm (depth travelled backwards).
    """
    S, _, _ = interpolate(kin, np.asarray(Q, float), entry2phantom, tol.certify_step_mm)
    tips = np.stack([tip_in_phantom(kin, q, entry2phantom) for q in S])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tips, axis=0), axis=1))])
    keep = np.concatenate([[True], np.diff(s) > 1e-9])  # drop repeated samples (no tip motion)
    s, S = s[keep], S[keep]
    n = max(3, int(math.floor(s[-1] / grid_mm)) + 1)
    g = np.linspace(0.0, s[-1], n)
    th = np.column_stack([np.interp(g, s, S[:, 2]), np.interp(g, s, S[:, 3])])
    d2 = th[2:] - 2 * th[1:-1] + th[:-2]
    dQ = np.diff(np.asarray(Q, float), axis=0)
    return {
        "tip_path_mm": float(s[-1]),
        "bend_d2_sumsq_per_mm_rad2": float(np.sum(d2**2) / max(s[-1], 1e-9)),
        "max_bend_change_deg_per_mm": float(math.degrees(np.max(np.abs(np.diff(th, axis=0)))) / (g[1] - g[0])),
        "bend_travel_deg": float(math.degrees(np.sum(np.abs(dQ[:, 2:])))),
        "roll_travel_deg": float(math.degrees(np.sum(np.abs(dQ[:, 1])))),
        "depth_backtrack_mm": float(np.sum(np.maximum(-dQ[:, 0], 0.0))),
    }


# ---- the benchmark -------------------------------------------------------------------------
def _targets(phantom, robot, limit: int | None):
    from planner.world.targets import resolve_target

    enterable = {t["name"] for t in phantom.tree.suggested_targets(robot_diameter_mm=2 * robot.radius_mm, max_generation=3)}
    names = [n for n in TARGET_NAMES if n in enterable]
    return [resolve_target(phantom, n) for n in (names[:limit] if limit else names)]


def _stats(x: list[float]) -> dict:
    if not x:
        return {"n": 0, "median": None, "p90": None}
    return {"n": len(x), "median": float(statistics.median(x)), "p90": float(np.percentile(x, 90))}


def run(quick: bool = False) -> dict:
    from ompl import util as ou

    from planner.model.robot import load_robot
    from planner.problems.insertion import InsertionSettings
    from planner.world.phantom import load_phantom

    load_before = os.getloadavg()[0]
    rrt_settings = RRTSettings()
    ou.setLogLevel(ou.LOG_ERROR)
    ou.RNG.setSeed(rrt_settings.seed)
    robot = load_robot()
    kin = kinematics_for(robot)
    settings = InsertionSettings()
    phantoms = QUICK_PHANTOMS if quick else tuple(sorted(str(p) for p in Path("phantoms").glob("*.stl")))
    rows, prep = [], []
    with tempfile.TemporaryDirectory(prefix="espin-bench-insertion-") as cache:
        for path in phantoms:
            phantom = load_phantom(path)
            targets = _targets(phantom, robot, QUICK_TARGETS if quick else None)
            espin, espin_prep = _prepare_espin(phantom, robot, settings, targets, Path(cache))
            d0 = -robot.total_length_mm - settings.start_clearance_mm
            rrt = RRTConnectBaseline.for_phantom(phantom, kin, (d0, espin.tube_free_depth_mm), [d0, 0.0, 0.0, 0.0],
                                                 rrt_settings)
            prep.append({"phantom": Path(path).name, **espin_prep, "rrt_prepare_s": rrt.prepare_time_s,
                         "targets": [t.name for t in targets]})
            for target in targets:
                rows.append({"phantom": Path(path).name, "target": target.name,
                             "espin": _espin_row(espin, kin, target), "rrt": _rrt_row(rrt, kin, target)})
    out = {"loadavg_1min_before": round(load_before, 2), **summarise(rows, prep, rrt_settings, settings)}
    out["whole_command"] = whole_command()
    out["goals"] = goals(out, rows, prep)
    print(goals_table(out["goals"], out), file=sys.stderr, flush=True)
    try:
        out["figure"] = str(figure(rows, FIG_DIR / "insertion_vs_rrt.png"))
    except Exception as e:  # a figure must never hide the numbers
        out["figure"] = {"error": str(e)}
    return _rounded(out)


def _prepare_espin(phantom, robot, settings, targets, cache: Path):
    """espin's planner for ``phantom`` and its preparation times: cold (a fresh disk cache, the SDF
    built from the mesh; the NLP itself is built once per process, see ``problem_build_s``) and
    cached (the same again, the SDF read from that cache)."""
    from planner.planning.insertion import InsertionPlanner, routes_for
    from planner.problems.insertion_nlp import insertion_problem_for

    first_problem = insertion_problem_for.cache_info().currsize == 0
    with using_cache_dir(cache / Path(phantom.path).stem):
        cold = InsertionPlanner(phantom, robot, settings, routes=routes_for(targets))
        cached = InsertionPlanner(phantom, robot, settings, routes=routes_for(targets))
    return cached, {"espin_prepare_s": cold.prepare_time_s, "espin_prepare_cached_s": cached.prepare_time_s,
                    "espin_prepare_timings": cold.timings, "espin_prepare_cached_timings": cached.timings,
                    "problem_built_here": first_problem}


def _espin_row(espin, kin, target) -> dict:
    t0 = time.perf_counter()
    try:
        res = espin.plan(target)
    except EspinError as e:
        return {"ok": False, "time_s": time.perf_counter() - t0, "reason": getattr(e, "reason", type(e).__name__),
                "message": str(e)}
    elapsed = time.perf_counter() - t0
    Q = np.column_stack([res.segment.knots[k] for k in ("depth_mm", "roll_rad", "theta1_rad", "theta2_rad")])
    return {"ok": True, "time_s": elapsed, "certify_time_s": res.certificate.get("time_s"),
            "timings": res.solver.get("timings"),
            "min_clearance_mm": res.certificate["min_clearance_mm"],
            "tip_error_mm": res.metrics["tip_error_mm"], "solves": len(res.solver["attempts"]),
            "iterations": res.solver["iterations"], "final_q": Q[-1].tolist(),
            **path_metrics(kin, Q, espin.entry2phantom), "Q": Q}


def _rrt_row(rrt, kin, target) -> dict:
    r = rrt.plan(target.name, target.point_mm)
    row = {"ok": r.ok, "found": r.found, "status": r.status, "time_s": r.time_s,
           "search_time_s": r.search_time_s, "simplify_time_s": r.simplify_time_s,
           "certify_time_s": r.certify_time_s, "state_checks": r.state_checks,
           "motion_checks": r.motion_checks, "goal_samples": r.goal_samples}
    if r.found:
        row.update(min_clearance_mm=r.min_clearance_mm, tip_error_mm=r.tip_error_mm,
                   knots=len(r.Q), final_q=r.Q[-1].tolist(), **path_metrics(kin, r.Q, rrt.entry2phantom), Q=r.Q)
    return row


def summarise(rows: list[dict], prep: list[dict], rrt_settings: RRTSettings, settings) -> dict:
    """The figures of the run: per planner, ratios on the targets both solved, goals met."""
    out: dict = {"cpus": os.cpu_count(), "loadavg_1min_after": round(os.getloadavg()[0], 2),
                 "settings": {"margin_mm": settings.margin_mm, "tip_tolerance_mm": settings.tip_tolerance_mm,
                              "rrt_time_limit_s": rrt_settings.time_limit_s,
                              "rrt_simplify_time_s": rrt_settings.simplify_time_s,
                              "rrt_range": rrt_settings.range_mm or "ompl default", "rrt_seed": rrt_settings.seed}}
    n = len(rows)
    for who in ("espin", "rrt"):
        ok = [r[who] for r in rows if r[who]["ok"]]
        out[who] = {
            "targets": n, "succeeded": len(ok), "success_rate": len(ok) / n if n else None,
            "time_s_all": _stats([r[who]["time_s"] for r in rows]),
            "time_s_succeeded": _stats([o["time_s"] for o in ok]),
            **({"search_time_s_succeeded": _stats([o["search_time_s"] for o in ok]),
                "simplify_time_s_succeeded": _stats([o["simplify_time_s"] for o in ok])} if who == "rrt" else {}),
            "min_clearance_mm_median": _stats([o["min_clearance_mm"] for o in ok])["median"],
            "bend_d2_sumsq_per_mm_rad2_median": _stats([o["bend_d2_sumsq_per_mm_rad2"] for o in ok])["median"],
            "max_bend_change_deg_per_mm_median": _stats([o["max_bend_change_deg_per_mm"] for o in ok])["median"],
        }
    out["espin"]["prepare_s_per_phantom"] = _stats([p["espin_prepare_s"] for p in prep])
    out["espin"]["prepare_cached_s_per_phantom"] = _stats([p["espin_prepare_cached_s"] for p in prep])
    out["rrt"]["prepare_s_per_phantom"] = _stats([p["rrt_prepare_s"] for p in prep])
    both = [r for r in rows if r["espin"]["ok"] and r["rrt"]["ok"]]
    ratio = {"targets_both_solved": len(both)}
    if both:
        def med(f):
            return float(statistics.median([f(r) for r in both]))

        ratio.update(
            rrt_over_espin_time_median=med(lambda r: r["rrt"]["time_s"] / r["espin"]["time_s"]),
            rrt_search_only_over_espin_time_median=med(lambda r: r["rrt"]["search_time_s"] / r["espin"]["time_s"]),
            espin_minus_rrt_clearance_mm_median=med(lambda r: r["espin"]["min_clearance_mm"] - r["rrt"]["min_clearance_mm"]),
            espin_over_rrt_roughness_median=med(lambda r: r["espin"]["bend_d2_sumsq_per_mm_rad2"]
                                                / max(r["rrt"]["bend_d2_sumsq_per_mm_rad2"], 1e-12)),
            espin_over_rrt_max_bend_change_median=med(lambda r: r["espin"]["max_bend_change_deg_per_mm"]
                                                      / max(r["rrt"]["max_bend_change_deg_per_mm"], 1e-12)),
            espin_more_clearance_fraction=sum(r["espin"]["min_clearance_mm"] > r["rrt"]["min_clearance_mm"] for r in both) / len(both),
        )
    out["espin_vs_rrt"] = ratio
    e, r = out["espin"], out["rrt"]
    out["met"] = {
        "success_rate_ge_rrt": n > 0 and e["succeeded"] >= r["succeeded"],
        "ge_3x_faster": bool(both) and ratio["rrt_over_espin_time_median"] >= 3.0,
        "more_clearance": bool(both) and ratio["espin_minus_rrt_clearance_mm_median"] > 0,
        "smoother_bends": bool(both) and ratio["espin_over_rrt_roughness_median"] < 1,
        "median_le_0.5s": e["time_s_succeeded"]["median"] is not None and e["time_s_succeeded"]["median"] <= 0.5,
    }
    out["phantoms"] = prep
    out["rows"] = [{"phantom": x["phantom"], "target": x["target"],
                    "espin": {k: v for k, v in x["espin"].items() if k != "Q"},
                    "rrt": {k: v for k, v in x["rrt"].items() if k != "Q"}} for x in rows]
    return out


def figure(rows: list[dict], out_path: Path) -> Path:
    """Time, clearance and roughness of every target either planner solved, and the bend paths of
    the solved target that bends most. Targets neither solved are counted in the title."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from planner.core.atomic import atomic_write_bytes

    shown = [r for r in rows if r["espin"]["ok"] or r["rrt"]["ok"]]
    labels = [f"{r['phantom'].removesuffix('.stl').removeprefix('bronchus_')} {r['target']}" for r in shown]
    x = np.arange(len(shown))
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    n_e = sum(r["espin"]["ok"] for r in rows)
    n_r = sum(r["rrt"]["ok"] for r in rows)
    fig.suptitle(f"{len(rows)} targets: espin solved {n_e}, RRT-Connect {n_r}; the {len(rows) - len(shown)} "
                 "neither solved are left out (espin's reason for each is in insertion.json)", fontsize=10)

    def bars(ax, key, ylabel, log=False, floor=None):
        for k, (who, colour) in enumerate((("espin", "C0"), ("rrt", "C1"))):
            vals = [r[who].get(key, np.nan) if (r[who]["ok"] or key == "time_s") else np.nan for r in shown]
            if floor is not None:
                vals = [max(v, floor) for v in vals]
            ax.bar(x + (k - 0.5) * 0.4, vals, 0.4, color=colour, label="espin" if who == "espin" else "RRT-Connect + simplify")
            for xi, r in zip(x, shown, strict=True):
                if not r[who]["ok"]:
                    ax.annotate("×", (xi + (k - 0.5) * 0.4, 0), xycoords=("data", "axes fraction"), ha="center",
                                va="bottom", color=colour, fontsize=12)
        ax.set_xticks(x, labels, fontsize=7, rotation=90)
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
        ax.grid(axis="y", alpha=0.3)

    bars(axes[0, 0], "time_s", "time per target (s), incl. certification", log=True)
    search = [r["rrt"]["search_time_s"] if r["rrt"]["found"] else np.nan for r in shown]
    axes[0, 0].plot(x + 0.2, search, "k_", markersize=10, mew=2, label="RRT-Connect search alone")
    axes[0, 0].axhline(0.5, color="0.4", lw=0.8, ls=":", label="goal 0.5 s")
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title("planning time (× = failed)")
    bars(axes[0, 1], "min_clearance_mm", "certified min clearance (mm)")
    axes[0, 1].set_title("minimum clearance (FCL certificate; margin 0.3 mm)")
    bars(axes[1, 0], "bend_d2_sumsq_per_mm_rad2", "Σ‖Δ²θ‖² per mm of tip travel (rad²)", log=True, floor=1e-10)
    axes[1, 0].set_title("bend-path roughness (1 mm grid of tip travel; floor 1e-10)")
    ax = axes[1, 1]
    both = [r for r in shown if r["espin"]["ok"] and r["rrt"]["ok"]]
    if both:
        r = max(both, key=lambda r: r["espin"]["bend_travel_deg"])
        for who, style in (("espin", "-"), ("rrt", "--")):
            Q = r[who]["Q"]
            d = np.concatenate([[0.0], np.cumsum(np.abs(np.diff(Q[:, 0])))])
            ax.plot(d, np.degrees(Q[:, 2]), "C2" + style, label=f"{who} θ1")
            ax.plot(d, np.degrees(Q[:, 3]), "C3" + style, label=f"{who} θ2")
            ax.plot(d, np.degrees(Q[:, 1] - Q[-1, 1]), "0.5", ls=style, lw=0.8, label=f"{who} roll − final roll")
        ax.set_xlabel("depth travelled (mm)")
        ax.set_ylabel("angle (deg)")
        ax.set_title(f"bend paths, {r['phantom'].removesuffix('.stl')} {r['target']}")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(out_path, buf.getvalue())
    return out_path


def _rounded(x):
    if isinstance(x, dict):
        return {k: _rounded(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_rounded(v) for v in x]
    if isinstance(x, float):
        return float(f"{x:.4g}") if math.isfinite(x) else None
    return x
