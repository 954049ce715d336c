"""A resolution-complete search over the push: a path that seeds the insertion NLP, or a proof that
no push exists at a stated resolution.

The push has few degrees of freedom: the depth (only increasing), two bends that change by at most
``rate`` (the bend-rate limit, rad per mm) as the tube is pushed, and a roll and tilt held for the
whole push. For every *orientation* (a roll, and a tilt when the tube may tilt: from the final-pose
library and a grid over the allowed range) the search works on a lattice:

- bends ``theta_i = k_i h`` on a grid of step ``h`` over the bend limits;
- depth layers ``d_k = d0 + k dd`` from the start pose (robot outside) to the deepest the straight
  rigid tube allows, ``dd = h / rate`` (at most ``max_depth_step_mm``), so that one layer changes
  either bend by at most one grid step: a state's successors are its 3 x 3 neighbours one layer on;
- a goal state has the needle tip within the tolerance of the target.

It runs *backwards* from the goal states, one depth layer at a time, every candidate state of a layer
(the neighbours of the layer beyond) evaluated on the smooth SDF in one numpy pass, and stops when the
set of states that can reach the goal contains the straight robot at a depth to which the straight
push is clear (or the start itself), or becomes empty.

Each state's body is tested twice against the SDF ``s`` (the B-spline the NLP uses, spline error at
most ``eps`` = ``sdf_error_mm`` from the true distance inside its band). Body centreline samples
``j`` every ``body_step_mm`` (arclength ``s_j``, radius ``r_j``), with ``l1(s), l2(s)`` the largest
motion of the point at ``s`` per radian of each bend (the arclength from the bending arc's elements,
``s - mid_i`` beyond section i, ``(s - a_i)^2 / (2 A_i)`` within it):

- **clear** (certifiable): for every pair of consecutive samples a, b ahead of the entry plane,
  ``(s(p_a) + s(p_b) - |s_b - s_a|) / 2 - max(r_a, r_b) - 2 sag - delta_b >= margin + eps``, with
  ``delta_j = dd / 2 + (l1(s_j) + l2(s_j)) h / 2`` the body's motion over half a lattice cell and
  ``sag`` the chord sagitta of one joint piece at the bend limit. The true distance is 1-Lipschitz,
  so every point of the body's tube between the samples, at every configuration within half a cell
  of the state, is ``margin`` clear of the wall; FCL's capsules lie within ``2 sag`` of that tube.
  A transition moves at most one cell, so the motion between two clear states lies in their two
  cells: a path of clear states passes ``certify_motion`` at the margin.
- **not blocked** (possible): every sample surely ahead of the entry plane has
  ``s(p_j) - r_j >= margin``.

A *path* is a chain of clear states (it seeds the NLP, and is itself certifiable). A *refusal* is
the proof that no chain of not-blocked states reaches the goal for any orientation: then no push at
a roll of the grid, whose every body sample keeps ``margin + eps + Delta_j`` from the wall
(``Delta_j = (l1(s_j) + l2(s_j)) h``: the state rounded down onto the lattice is within one cell) and
ends with the tip within ``tolerance + dd + (l1 + l2)(tip) h``, exists. Between the two (a chain of
possible states but none of clear ones) the answer is "tight at this resolution": the search refines
the bend step (``refine_step_deg``) there, and gives the possible chain as a seed.

The lumen is the SDF's: outside its band around the routes the SDF is pessimistic (in the wall), so
a refusal is about pushes whose body stays in that band, which is where the NLP looks too. The
rigid tube is held to the depth where it meets the wall (exact FCL on the entry axis, the smooth SDF
along a tilted one).

Certificate: the settings and the hash of each orientation's frontier (the packed bits of every
explored layer's possible set, with its layer index), one sha256 over them all; re-running the search
with the same settings reproduces it (:mod:`planner.planning.refusal`).
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from planner.core.casadi_buffer import Chunked
from planner.core.errors import ConfigError
from planner.core.tolerances import tol
from planner.model.body import body_radius_mm, centreline_in_phantom_fn
from planner.model.kinematics import frame_at_arclength, tube2phantom
from planner.model.robot import Robot
from planner.model.tube_tilt import tilt_angle_rad
from planner.problems.insertion import InsertionSettings, InsertionTarget, Scene, wrap_angle
from planner.problems.insertion_tube import tube_depths
from planner.problems.taylor_nlp import LocalSDFs
from planner.world.clearance.sdf import SmoothSDF
from planner.world.clearance.sdf_spline import Tricubic

FORMAT = "espin.push-search/1"
REFINED_ORIENTATIONS = 3
"""How many orientations tight at ``bend_step_deg`` are refined (the first, in the search's order)."""


@dataclass(frozen=True)
class PushSearchSettings:
    """Settings of the push search: the resolution a refusal is stated at. mm, deg."""

    bend_step_deg: float = 1.0
    """Bend grid step at which a refusal is proved, deg (the depth layers follow, ``dd = h / rate``)."""
    coarse_step_deg: float = 2.0
    """A coarser bend step tried first for a path (0: none); it never refuses."""
    refine_step_deg: float = 0.5
    """A finer step tried for the orientations that are tight at ``bend_step_deg`` (0: none)."""
    roll_step_deg: float = 5.0
    """Roll grid over (-90, 90] deg (with the bends' sign, every roll), besides the library's rolls."""
    tilt_step_deg: float = 2.0
    """Tilt grid step (rings about the entry axis), when the tube may tilt."""
    body_step_mm: float = 0.5
    """Spacing of the body's centreline samples, mm."""
    sdf_error_mm: float = tol.sdf_vs_fcl_mm
    """Largest error of the smooth SDF against the exact distance inside its band, mm (0 for a
    closed-form lumen)."""
    max_depth_step_mm: float = 1.0
    """Largest depth layer step, mm (the layers are ``h / rate`` apart when that is less)."""
    max_states: int = 400_000
    """Budget of evaluated states over one search (deterministic); beyond it no refusal is claimed."""

    def __post_init__(self):
        for name, v, lo, hi in (("bend_step_deg", self.bend_step_deg, 0.05, 10.0),
                                ("coarse_step_deg", self.coarse_step_deg, 0.0, 20.0),
                                ("refine_step_deg", self.refine_step_deg, 0.0, 10.0),
                                ("roll_step_deg", self.roll_step_deg, 0.1, 90.0),
                                ("tilt_step_deg", self.tilt_step_deg, 0.1, 20.0),
                                ("body_step_mm", self.body_step_mm, 0.05, 5.0),
                                ("sdf_error_mm", self.sdf_error_mm, 0.0, 5.0),
                                ("max_depth_step_mm", self.max_depth_step_mm, 0.01, 10.0),
                                ("max_states", self.max_states, 1000, 10**9)):
            if not (lo <= v <= hi):
                raise ConfigError(f"push search setting {name} = {v!r} is outside [{lo}, {hi}]")
        if self.coarse_step_deg and self.coarse_step_deg <= self.bend_step_deg:
            raise ConfigError(f"coarse_step_deg {self.coarse_step_deg} must exceed bend_step_deg {self.bend_step_deg} (or be 0)")
        if self.refine_step_deg and self.refine_step_deg >= self.bend_step_deg:
            raise ConfigError(f"refine_step_deg {self.refine_step_deg} must be below bend_step_deg {self.bend_step_deg} (or be 0)")


# ---- the body on the lattice ------------------------------------------------------------------
def _lever_mm(robot: Robot, s: np.ndarray) -> np.ndarray:
    """(2, P) largest motion (mm per rad) of the centreline point at arclength ``s`` (P,) per bend."""
    a1 = robot.base_length_mm
    spans = [(a1, robot.sections[0].arc_length_mm),
             (a1 + robot.sections[0].arc_length_mm + robot.connector_length_mm, robot.sections[1].arc_length_mm)]
    out = []
    for a, A in spans:
        inside = np.clip(s - a, 0.0, A) ** 2 / (2 * A) if A > 0 else np.zeros_like(s)
        out.append(np.where(s >= a + A, s - (a + A / 2), inside))
    return np.array(out)


@dataclass(frozen=True)
class SearchBody:
    """The body as the search sees it: centreline samples ``s_mm`` (P,) base to tip with radius
    ``r_mm`` (P,), levers ``lever_mm`` (2, P) (mm per rad of each bend), the sagitta ``sag_mm`` of one
    joint piece at the bend limit, the largest lateral offset ``lateral_mm`` (P,) from the tube axis;
    ``sub`` (S,) every fourth sample (and the last), with ``sub_r_mm`` (S-1,) the largest radius
    between consecutive ones: a first, cheaper pass of both tests."""

    robot: Robot
    s_mm: np.ndarray
    r_mm: np.ndarray
    lever_mm: np.ndarray
    sag_mm: float
    lateral_mm: np.ndarray
    sub: np.ndarray
    sub_r_mm: np.ndarray


@lru_cache(maxsize=4)
def search_body(robot: Robot, step_mm: float) -> SearchBody:
    """The (cached) :class:`SearchBody` of ``robot`` with samples at most ``step_mm`` apart (and at the
    end of the body, where the radius changes)."""
    L = robot.total_length_mm
    s = np.unique(np.r_[np.linspace(0.0, L, int(math.ceil(L / step_mm)) + 1), robot.body_length_mm])
    pitch = robot.joint_pitch_mm
    phi = max(robot.bend_limits_rad) / max(min(sec.joints for sec in robot.sections), 1)
    sag = pitch * (1 - math.cos(phi / 2)) / phi if phi > 1e-9 else 0.0
    r = body_radius_mm(robot, s)
    sub = np.unique(np.r_[np.arange(0, len(s), 4), len(s) - 1])
    sub_r = np.array([r[a:b + 1].max() for a, b in zip(sub[:-1], sub[1:])])
    return SearchBody(robot, s, r, _lever_mm(robot, s), sag, np.maximum(0.0, s - robot.base_length_mm), sub, sub_r)


@dataclass(frozen=True)
class BendGrid:
    """Bends on a grid of step ``h_rad``: ``theta`` (n,) rad, the body samples ``points`` (n, n, P, 3)
    and the needle tip ``tip`` (n, n, 3) in the base frame (depth 0, roll 0), ``centre`` the index of 0."""

    h_rad: float
    theta: np.ndarray
    points: np.ndarray
    tip: np.ndarray
    centre: int


@lru_cache(maxsize=6)
def bend_grid(robot: Robot, step_mm: float, h_deg: float) -> BendGrid:
    """The (cached) :class:`BendGrid` of ``robot`` at ``h_deg`` (its body samples ``step_mm`` apart).

    The FK is a product of pieces: the samples before section 2 depend on theta1 alone, those after
    its start are ``A(theta1) @ b(theta2)`` (A the frame at section 2's start, b the point in it), so
    3 n FK calls (not n^2) give all n^2 configurations."""
    body = search_body(robot, step_mm)
    h = math.radians(h_deg)
    c = int(math.floor(min(robot.bend_limits_rad) / h + 1e-9))
    theta = h * np.arange(-c, c + 1)
    n, P = len(theta), len(body.s_mm)
    a2 = robot.base_length_mm + robot.sections[0].arc_length_mm + robot.connector_length_mm
    fn = Chunked(centreline_in_phantom_fn(robot, body.s_mm), 64)
    zeros = np.zeros(n)
    along1 = fn(np.vstack([zeros, zeros, theta, zeros]), np.eye(4))[0].reshape(3, n, P).transpose(1, 2, 0)
    along2 = fn(np.vstack([zeros, zeros, zeros, theta]), np.eye(4))[0].reshape(3, n, P).transpose(1, 2, 0)
    A = _frames_at(robot, a2, theta)  # (n, 4, 4) section 2's start for each theta1
    A0_inv = np.linalg.inv(_frames_at(robot, a2, np.zeros(1))[0])
    b = along2 @ A0_inv[:3, :3].T + A0_inv[:3, 3]  # (n theta2, P, 3) in section 2's start frame
    points = np.einsum("aij,bpj->abpi", A[:, :3, :3], b) + A[:, None, None, :3, 3]
    before = body.s_mm <= a2 + 1e-9
    points[:, :, before] = along1[:, None, before]
    return BendGrid(h, theta, points, points[:, :, -1, :].copy(), c)


def _frames_at(robot: Robot, s_mm: float, theta1: np.ndarray) -> np.ndarray:
    """(n, 4, 4) the frame at arclength ``s_mm`` (before section 2) for bends ``theta1`` (n,), theta2 = 0."""
    th = ca.SX.sym("theta", 2)
    f = ca.Function("frame_at", [th], [frame_at_arclength(robot, s_mm, th[0], th[1])])
    return np.stack([np.asarray(f([float(t), 0.0])) for t in theta1])


# ---- the SDF as numbers ---------------------------------------------------------------------
class SDFValues:
    """Signed distance values (M,) of points (M, 3) mm: the B-spline's value alone (no derivatives)
    for a :class:`~planner.world.clearance.sdf.SmoothSDF`, clamped outside its domain the same way;
    any other clearance function through :class:`~planner.problems.taylor_nlp.LocalSDFs`."""

    def __init__(self, clearance_fn):
        self.smooth = isinstance(clearance_fn, SmoothSDF)
        if self.smooth:
            f = clearance_fn
            self._tricubic = Tricubic(f.coeffs, f.origin_mm, f.spacing_mm)
            self._lo, self._hi = f.lo_mm, f.hi_mm
            self.digest = hashlib.sha256(np.ascontiguousarray(f.coeffs).tobytes()).hexdigest()
        elif hasattr(clearance_fn, "evaluate"):
            self._local = clearance_fn.evaluate
            self.digest = ""
        else:  # a CasADi Function p (3, 1) -> (1, 1): its value alone, mapped (no derivatives)
            chunked = Chunked(clearance_fn, 2048)
            self._local = lambda P: (chunked(np.ascontiguousarray(P.T))[0].ravel(),)
            self.digest = ""
        self.evaluations = 0

    def __call__(self, P: np.ndarray) -> np.ndarray:
        self.evaluations += len(P)
        if not self.smooth:
            return self._local(P)[0]
        pc = np.clip(P, self._lo, self._hi)
        v = self._tricubic.value(pc)
        r = P - pc
        out = np.einsum("ij,ij->i", r, r)
        return np.where(out > 0, v - (np.sqrt(out + 1e-6) - 1e-3), v)


# ---- one search -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Orientation:
    """A roll and tilt held for the whole push, rad."""

    roll_rad: float
    tilt_rad: tuple[float, float] = (0.0, 0.0)


@dataclass
class Outcome:
    """The answer of :meth:`PushSearch.run`.

    ``status``: 'clear' (``path`` is a chain of clear states), 'tight' (``path`` is a chain of
    possible states only, or None), 'refused' (a proof: no chain of possible states, for any
    orientation); ``no_pose``: no possible goal state at all (the final pose is refused with it)."""

    status: str
    path: np.ndarray | None
    """(M, 4) configurations (depth_mm, roll_rad, theta1_rad, theta2_rad), depth increasing."""
    tilt_rad: tuple[float, float]
    resolution: dict
    """bend_step_deg, depth_step_mm, roll_step_deg (and tilt_step_deg) at which the answer holds."""
    frontier_sha256: str
    orientations: int
    states: int
    time_s: float
    no_pose: bool = False
    bounds_mm: dict = field(default_factory=dict)
    """The bounds of the module docstring at that resolution: ``clear_extra_mm`` (largest added to
    the margin for a clear state), ``claim_extra_mm`` (a refusal's Delta at the distal body)."""


@dataclass
class _Question:
    """One target's fixed data: the target in the phantom, margin, tolerance, depth range, the SDF."""

    scene: Scene
    target: InsertionTarget
    margin_mm: float
    tol_mm: float
    d0_mm: float
    dmax_mm: float
    sdf: SDFValues


@dataclass
class _Frame:
    """An orientation on one grid: the rotation of the body's samples into the phantom (without
    depth), applied only to the states a test asks for (most of the grid is never tested)."""

    o: Orientation
    R: np.ndarray
    """(3, 3) base axes at roll ``o.roll_rad`` and tilt ``o.tilt_rad`` in the phantom."""
    points: np.ndarray
    """(n, n, P, 3) the grid's body samples in the base frame (:attr:`BendGrid.points`)."""
    rot_tip: np.ndarray
    """(n, n, 3) R @ tip (phantom axes; add ``origin + d axis``)."""
    axis: np.ndarray
    origin: np.ndarray
    axis_dot: float
    dmax_mm: float
    entry_axis: np.ndarray
    """(3,) the entry axis (the axial coordinate's direction)."""
    axial0: float
    """The base's coordinate along the entry axis at depth 0, mm."""

    def points_at(self, idx: np.ndarray) -> np.ndarray:
        """(C, P, 3) the samples of the states ``idx`` (C, 2) rotated into the phantom (no depth)."""
        return self.points[idx[:, 0], idx[:, 1]] @ self.R.T

    def axial_at(self, rot: np.ndarray) -> np.ndarray:
        """(C, P) the entry-axis coordinate at depth 0 of rotated samples ``rot`` (C, P, 3)."""
        return rot @ self.entry_axis + self.axial0

    _tip_terms: tuple | None = None

    def tip_error_sq(self, target_mm: np.ndarray, d_mm: float) -> np.ndarray:
        """(n, n) squared distance, mm^2, from the tip at base depth ``d_mm`` to ``target_mm`` (the
        same target at every call): |rel + d axis|^2 = |rel|^2 + 2 d rel.axis + d^2, the two grid
        terms computed once (the axis is a unit vector)."""
        if self._tip_terms is None:
            rel = self.rot_tip + (self.origin - np.asarray(target_mm, float))
            self._tip_terms = (np.einsum("ijk,ijk->ij", rel, rel), rel @ self.axis)
        a, b = self._tip_terms
        return a + (2.0 * d_mm) * b + d_mm * d_mm


class PushSearch:
    """The push search for one robot, insertion settings and search settings (build once; :meth:`run`
    per target)."""

    def __init__(self, robot: Robot, insertion: InsertionSettings, settings: PushSearchSettings = PushSearchSettings()):
        self.robot = robot
        self.insertion = insertion
        self.settings = settings
        self.rate_rad_mm = math.radians(insertion.max_bend_change_deg_per_mm)
        self.body = search_body(robot, settings.body_step_mm)

    # -- the lattice's numbers --
    def depth_step_mm(self, h_rad: float) -> float:
        return min(self.settings.max_depth_step_mm, h_rad / self.rate_rad_mm)

    def _deltas(self, h_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """(delta (P,) the half-cell motion bound, Delta (P,) the one-cell claim bound) at step ``h_rad``."""
        lev = self.body.lever_mm.sum(axis=0)
        return self.depth_step_mm(h_rad) / 2 + lev * h_rad / 2, lev * h_rad

    def resolution(self, h_rad: float) -> dict:
        out = {"bend_step_deg": round(math.degrees(h_rad), 6), "depth_step_mm": round(self.depth_step_mm(h_rad), 6),
               "roll_step_deg": self.settings.roll_step_deg}
        if self.insertion.max_tilt_rad > 0:
            out["tilt_step_deg"] = self.settings.tilt_step_deg
        return out

    def bounds(self, h_rad: float) -> dict:
        """The bounds of the module docstring at step ``h_rad``, mm: ``clear_extra_mm`` (the most a
        clear state adds to the margin), ``claim_extra_mm`` (a refusal's Delta + eps at the distal
        body), ``roll_extra_mm`` (how far the distal body moves between two rolls of the grid, half
        a step: a refusal is for the grid's rolls)."""
        delta, Delta = self._deltas(h_rad)
        body = self.body.s_mm <= self.robot.body_length_mm + 1e-9
        st = self.settings
        return {"clear_extra_mm": round(float(delta.max() + st.body_step_mm / 2 + 2 * self.body.sag_mm
                                              + st.sdf_error_mm), 4),
                "claim_extra_mm": round(float(Delta[body].max() + st.sdf_error_mm), 4),
                "roll_extra_mm": round(float(self.body.lateral_mm[body].max()) * math.radians(st.roll_step_deg) / 2, 4)}

    def orientations(self, scene: Scene, library_rolls=()) -> list[Orientation]:
        """The library's rolls first (in their order), then the roll grid; every tilt of the grid."""
        st = self.settings
        step = math.radians(st.roll_step_deg)
        grid = [wrap_angle(-math.pi / 2 + step * (k + 1)) for k in range(int(round(math.pi / step)))]
        rolls, seen = [], set()
        for r in list(library_rolls) + grid:
            key = round(float(r), 9)
            if key not in seen:
                seen.add(key)
                rolls.append(float(r))
        return [Orientation(r, t) for t in self.tilts(scene) for r in rolls]

    def tilts(self, scene: Scene) -> list[tuple[float, float]]:
        """(0, 0), the scene's deepest tilt, then rings of ``tilt_step_deg`` out to the limit."""
        lim = self.insertion.max_tilt_rad
        if lim <= 0:
            return [(0.0, 0.0)]
        out = [(0.0, 0.0), tuple(float(x) for x in scene.tube_tilt_rad)]
        step = math.radians(self.settings.tilt_step_deg)
        for k in range(1, int(math.floor(lim / step + 1e-9)) + 1):
            m = 8 * k
            a = np.linspace(0.0, 2 * math.pi, m, endpoint=False)
            out += [(float(k * step * math.cos(x)), float(k * step * math.sin(x))) for x in a]
        kept = []
        for t in out:
            if tilt_angle_rad(*t) <= lim + 1e-9 and t not in kept:
                kept.append(t)
        return kept

    # -- one target --
    def run(self, scene: Scene, target: InsertionTarget, margin_mm: float | None = None,
            library_rolls=(), clear: bool = True) -> Outcome:
        """Search every orientation for a push to ``target`` (coarse first for a path, then at
        ``bend_step_deg`` for every orientation, the first tight ones refined); see the module
        docstring. ``clear=False`` looks for possible chains only (no clear final pose exists, so no
        clear chain can): a refusal or a possible chain, sooner."""
        t0 = time.perf_counter()
        st, ins = self.settings, self.insertion
        margin = ins.margin_mm if margin_mm is None else float(margin_mm)
        q = _Question(scene, target, margin, ins.tip_tolerance_mm, -self.robot.total_length_mm - ins.start_clearance_mm,
                      min(float(scene.tube_free_depth_mm), 1e4), SDFValues(scene.clearance_fn))
        orients = self.orientations(scene, library_rolls)
        run = _Run(self, q, t0)
        run.need_clear = clear
        if st.coarse_step_deg and clear:
            for o in orients[:max(len(library_rolls), 1)]:
                found = run.one(o, math.radians(st.coarse_step_deg))
                if found.status == "clear":
                    return run.outcome(found, math.radians(st.coarse_step_deg))
        h = math.radians(st.bend_step_deg)
        tight = []
        for o in orients:
            found = run.one(o, h, claim=True)
            if found.status == "clear":
                return run.outcome(found, h)
            if found.status != "refused":
                tight.append((o, found))
        if tight and st.refine_step_deg and not run.over_budget:
            h_fine = math.radians(st.refine_step_deg)
            still = []
            for o, coarse in tight[:REFINED_ORIENTATIONS]:
                found = run.one(o, h_fine, claim=True)
                if found.status == "clear":
                    return run.outcome(found, h_fine)
                if found.status != "refused":
                    still.append((o, found if found.path is not None else coarse))
            tight = still + tight[REFINED_ORIENTATIONS:]
        if tight or run.over_budget:
            best = next((f for _o, f in tight if f.path is not None), None)
            return run.outcome(best or _Found("tight", None, (0.0, 0.0)), h, status="tight")
        return run.outcome(_Found("refused", None, (0.0, 0.0)), h, status="refused")


@dataclass
class _Found:
    """One orientation's answer: 'clear', 'tight' or 'refused', with a chain (M, 4) when there is one."""

    status: str
    path: np.ndarray | None
    tilt_rad: tuple[float, float]
    any_pose: bool = False


class _Run:
    """The state of one :meth:`PushSearch.run`: the frontier digest, the state count, the caches of
    the straight push per tilt and grid."""

    def __init__(self, search: PushSearch, q: _Question, t0: float):
        self.s = search
        self.q = q
        self.t0 = t0
        self.digest = hashlib.sha256()
        self.states = 0
        self.orientations = 0
        self.any_pose = False
        self.need_clear = True
        self._straight: dict = {}
        self._dmax: dict = {}

    @property
    def over_budget(self) -> bool:
        return self.states > self.s.settings.max_states

    def outcome(self, found: _Found, h_rad: float, status: str | None = None) -> Outcome:
        s = self.s
        return Outcome(status or found.status, found.path, found.tilt_rad, s.resolution(h_rad),
                       self.digest.hexdigest(), self.orientations, self.states, time.perf_counter() - self.t0,
                       no_pose=(status == "refused" and not self.any_pose), bounds_mm=s.bounds(h_rad))

    # -- geometry of an orientation --
    def dmax(self, tilt: tuple[float, float]) -> float:
        """Deepest base depth for the tube at ``tilt``: the scene's (exact FCL) on the entry axis or
        at the scene's deepest tilt; along another tilt, the smooth SDF's (planner.problems.insertion_tube)."""
        if tilt not in self._dmax:
            q = self.q
            if not any(tilt) or tuple(tilt) == tuple(q.scene.tube_tilt_rad):
                self._dmax[tilt] = q.dmax_mm
            else:
                from_sdf = _tube_depth(q, self.s.robot, tilt)
                self._dmax[tilt] = min(from_sdf, 1e4)
        return self._dmax[tilt]

    def frame(self, o: Orientation, g: BendGrid) -> _Frame:
        E = np.asarray(self.q.scene.entry2phantom, float)
        F = tube2phantom(E, *o.tilt_rad) if any(o.tilt_rad) else E
        c, sn = math.cos(o.roll_rad), math.sin(o.roll_rad)
        R = F[:3, :3] @ np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
        e, eo = E[:3, 2], E[:3, 3]
        return _Frame(o, R, g.points, g.tip @ R.T, F[:3, 2].copy(), F[:3, 3].copy(), float(F[:3, 2] @ e),
                      self.dmax(o.tilt_rad), e.copy(), float((F[:3, 3] - eo) @ e))

    # -- the two tests of the module docstring --
    def classify(self, fr: _Frame, h_rad: float, d_mm, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(possible (C,) bool, clear margin (C,) mm: the clear test's left side minus ``margin +
        eps``, >= 0 when clear) of the states ``idx`` (C, 2) grid indices at depth ``d_mm`` (a
        number, or (C,) one per state).

        First on every fourth sample (:attr:`SearchBody.sub`): a state is blocked when one of them
        is, clear when their pairs' bound is (it covers the samples between them); only the others
        are tested on every sample."""
        body = self.s.body
        self.states += len(idx)
        d = np.broadcast_to(np.asarray(d_mm, float), (len(idx),))[:, None]
        rot = fr.points_at(idx)
        pts = rot + (fr.origin + d[:, :, None] * fr.axis)  # (C, P, 3)
        ax = fr.axial_at(rot) + d * fr.axis_dot  # (C, P)
        sub = body.sub
        possible, clear = self._tests(pts[:, sub], ax[:, sub], h_rad, sub, body.sub_r_mm)
        rest = np.nonzero(possible & (clear < 0))[0]
        if len(rest):
            every = np.arange(len(body.s_mm))
            r_pair = np.maximum(body.r_mm[:-1], body.r_mm[1:])
            p_full, c_full = self._tests(pts[rest], ax[rest], h_rad, every, r_pair)
            possible[rest], clear[rest] = p_full, c_full
        clear[~possible] = -np.inf
        return possible, clear

    def _tests(self, pts: np.ndarray, ax: np.ndarray, h_rad: float, which: np.ndarray, r_pair: np.ndarray):
        """The two tests on the samples ``which`` (S,) of the body: ``pts`` (C, S, 3), their axial
        coordinates ``ax`` (C, S), ``r_pair`` (S-1,) the radius to use between consecutive ones."""
        s, q = self.s, self.q
        body, st = s.body, s.settings
        delta, Delta = (a[which] for a in s._deltas(h_rad))
        need = ax > -(float(delta.max()) + float(np.diff(body.s_mm[which]).max(initial=0.0)))
        v = np.full(ax.shape, 1e3)
        if need.any():
            v[need] = q.sdf(pts[need])
        ahead = ax > Delta[None, :]
        possible = np.min(np.where(ahead, v - body.r_mm[which][None, :], np.inf), axis=1) >= q.margin_mm
        gap = np.diff(body.s_mm[which])
        pair = (v[:, :-1] + v[:, 1:] - gap[None, :]) / 2 - r_pair[None, :] - 2 * body.sag_mm - delta[None, 1:]
        counted = np.maximum(ax[:, :-1], ax[:, 1:]) > -delta[None, 1:]
        clear = np.min(np.where(counted, pair, np.inf), axis=1) - st.sdf_error_mm - q.margin_mm
        return possible, clear

    def straight(self, fr: _Frame, g: BendGrid, h_rad: float, layers: int) -> tuple[np.ndarray, np.ndarray]:
        """(clear prefix (K,), possible prefix (K,)): whether the straight robot is clear / possible
        at every layer up to k (the straight body does not depend on the roll: one per tilt and grid)."""
        key = (fr.o.tilt_rad, round(h_rad, 12), layers)
        if key not in self._straight:
            dd = self.s.depth_step_mm(h_rad)
            idx = np.full((layers, 2), g.centre)
            P, clear = self.classify(fr, h_rad, self.q.d0_mm + dd * np.arange(layers), idx)
            C = clear >= 0
            self._straight[key] = (np.logical_and.accumulate(P & C), np.logical_and.accumulate(P))
        return self._straight[key]

    def goals(self, fr: _Frame, h_rad: float, d_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """(strict (n, n), loose (n, n)) goal masks at depth ``d_mm``: the tip within the tolerance;
        within the refusal's widened tolerance (module docstring)."""
        err_sq = fr.tip_error_sq(self.q.target.point_mm, d_mm)
        tol, loose = self.q.tol_mm, self.q.tol_mm + self.loose_extra(h_rad)
        return err_sq <= tol * tol, err_sq <= loose * loose

    def loose_extra(self, h_rad: float) -> float:
        """How far beyond the tolerance a refusal's goal reaches, mm: a layer and one cell of the
        tip's lever (the state rounded onto the lattice)."""
        s = self.s
        return s.depth_step_mm(h_rad) + float(s.body.lever_mm[:, -1].sum()) * h_rad


    # -- one orientation --
    def one(self, o: Orientation, h_rad: float, claim: bool = False) -> _Found:
        """The backward search of the module docstring for orientation ``o`` on the grid of step
        ``h_rad``; with ``claim`` its frontier enters the digest (a refusal rests on it)."""
        s = self.s
        g = bend_grid(s.robot, s.settings.body_step_mm, math.degrees(h_rad))
        lat = _Lattice(self.frame(o, g), g, h_rad, s.depth_step_mm(h_rad))
        top = int(math.floor((lat.fr.dmax_mm - self.q.d0_mm) / lat.dd + 1e-9))
        along = lat.fr.rot_tip @ lat.fr.axis
        zt = float((self.q.target.point_mm - lat.fr.origin) @ lat.fr.axis)
        reach = self.q.tol_mm + self.loose_extra(h_rad)
        k_hi = min(top, int(math.floor((zt - along.min() + reach - self.q.d0_mm) / lat.dd)))
        k_lo = max(0, int(math.ceil((zt - along.max() - reach - self.q.d0_mm) / lat.dd)))
        if top < 1 or k_hi < k_lo:
            return self._record(claim, o, h_rad, [], _Found("refused", None, o.tilt_rad))
        self.orientations += 1
        lat.straight = self.straight(lat.fr, g, h_rad, k_hi + 1)
        walk = _Walk(len(g.theta))
        for k in range(k_hi, -1, -1):
            self._layer(lat, walk, k, k >= k_lo)
            if walk.reached[0] is not None or self.over_budget:
                break
            if not self.need_clear and walk.reached[1] is not None:
                break
            if k < k_lo and not walk.Bc.any() and (walk.reached[1] is not None or not walk.Bm.any()):
                break
        self.any_pose = self.any_pose or walk.any_pose
        return self._record(claim, o, h_rad, walk.frontier, self._answer(lat, walk))

    def _layer(self, lat: _Lattice, walk: _Walk, k: int, goal_layer: bool) -> None:
        """One layer of the backward search: its candidates (the next layer's sets grown by one cell,
        and its goal states) classified, the sets of ``walk`` updated, the start looked for."""
        d = self.q.d0_mm + k * lat.dd
        n = walk.n
        strict, loose = self.goals(lat.fr, lat.h, d) if goal_layer else (None, None)
        cand_c = _dilate(walk.Bc) | (strict if strict is not None and self.need_clear else False)
        searching_m = walk.reached[1] is None
        cand_m = _dilate(walk.Bm) | (loose if loose is not None else False) if searching_m else cand_c
        M = np.full((n, n), -np.inf)
        P = np.zeros((n, n), bool)
        if cand_m.any():
            idx = np.argwhere(cand_m)
            P[idx[:, 0], idx[:, 1]], M[idx[:, 0], idx[:, 1]] = self.classify(lat.fr, lat.h, d, idx)
        if loose is not None and searching_m:
            walk.any_pose = walk.any_pose or bool((loose & P).any())
        walk.Bm, walk.Bc = cand_m & P, cand_c & P & (M >= 0)
        walk.layers[k] = (walk.Bc, walk.Bm, M, strict, loose)
        if searching_m:
            walk.frontier.append((k, np.packbits(walk.Bm).tobytes()))
        for which, B in ((0, walk.Bc), (1, walk.Bm)):
            if walk.reached[which] is None and B.any():
                walk.reached[which] = self._approach(lat, k, B, M, which)

    def _approach(self, lat: _Lattice, k: int, B: np.ndarray, M: np.ndarray, which: int):
        """(k, state, rows) when the start reaches state (i, j) of ``B`` at layer ``k``: the straight
        push, then a ramp of one cell per layer into the state (tried for the state nearest the
        straight robot, every fourth layer and at the start), all clear (``which`` 0) or possible (1);
        None otherwise. ``rows`` (R, 3) (depth, theta1, theta2) of the approach, up to the state."""
        g, c, dd, d0 = lat.g, lat.g.centre, lat.dd, self.q.d0_mm
        idx = np.argwhere(B)
        cheb = np.max(np.abs(idx - c), axis=1)
        best = idx[int(np.argmin(cheb * 1e3 - np.clip(M[idx[:, 0], idx[:, 1]], -1e2, 1e2)))]
        m = int(max(abs(best[0] - c), abs(best[1] - c)))
        if k - m < 0 or not lat.straight[which][k - m] or (m > 0 and k % 4 and k - m > 0):
            return None
        t = np.arange(1, m + 1)
        ramp = np.column_stack([c + np.round((best[0] - c) * t / m), c + np.round((best[1] - c) * t / m)]).astype(int) \
            if m else np.zeros((0, 2), int)
        if m:
            possible, clear = self.classify(lat.fr, lat.h, d0 + (k - m + t) * dd, ramp)
            if not (possible.all() if which else (clear >= 0).all()):
                return None
        rows = [(d0, 0.0, 0.0)] + ([(d0 + (k - m) * dd, 0.0, 0.0)] if k - m > 0 else [])
        rows += [(d0 + (k - m + tt) * dd, g.theta[a], g.theta[b]) for tt, (a, b) in zip(t, ramp)]
        return k, (int(best[0]), int(best[1])), rows

    def _answer(self, lat: _Lattice, walk: _Walk) -> _Found:
        """The orientation's answer from its layers: the clear chain, else the possible one, else refused."""
        tilt = lat.fr.o.tilt_rad
        for which, status in ((0, "clear"), (1, "tight")):
            if walk.reached[which] is not None:
                return _Found(status, self._chain(lat, walk, which), tilt)
        return _Found("tight" if self.over_budget else "refused", None, tilt)

    def _chain(self, lat: _Lattice, walk: _Walk, which: int) -> np.ndarray:
        """(M, 4) the approach to the reached state then, layer by layer, the successor in the set
        (``which`` 0: clear, 1: possible) with the most room, until a goal state."""
        k, (i, j), rows = walk.reached[which]
        rows = list(rows)
        if not rows or rows[-1][0] < self.q.d0_mm + k * lat.dd - 1e-9:
            rows.append((self.q.d0_mm + k * lat.dd, lat.g.theta[i], lat.g.theta[j]))
        n, layers = walk.n, walk.layers
        while True:
            goal = layers[k][3 + which]
            if goal is not None and goal[i, j] or k + 1 not in layers:
                break
            B, M = layers[k + 1][which], layers[k + 1][2]
            lo_i, hi_i, lo_j, hi_j = max(i - 1, 0), min(i + 2, n), max(j - 1, 0), min(j + 2, n)
            room = np.where(B[lo_i:hi_i, lo_j:hi_j], M[lo_i:hi_i, lo_j:hi_j], -np.inf)
            a, b = np.unravel_index(int(np.argmax(room)), room.shape)
            i, j, k = lo_i + a, lo_j + b, k + 1
            rows.append((self.q.d0_mm + k * lat.dd, lat.g.theta[i], lat.g.theta[j]))
        R = np.array(rows)
        return np.column_stack([R[:, 0], np.full(len(R), lat.fr.o.roll_rad), R[:, 1], R[:, 2]])

    def _record(self, claim: bool, o: Orientation, h_rad: float, frontier: list, found: _Found) -> _Found:
        """Add the orientation's frontier to the digest (when it counts for a claim); return ``found``."""
        if claim:
            self.digest.update(repr((round(o.roll_rad, 12), tuple(round(t, 12) for t in o.tilt_rad),
                                     round(h_rad, 12), found.status)).encode())
            for k, bits in frontier:
                self.digest.update(k.to_bytes(4, "little") + bits)
        return found


@dataclass
class _Lattice:
    """One orientation on one grid: its frame, the grid, bend step ``h`` rad, layer step ``dd`` mm,
    the straight push's (possible prefix, clear prefix) per layer."""

    fr: _Frame
    g: BendGrid
    h: float
    dd: float
    straight: tuple = ()


class _Walk:
    """The backward search's sets: clear ``Bc`` and possible ``Bm`` (n, n) of the last layer, every
    layer's (Bc, Bm, clear margin, strict goals, loose goals), the frontier for the digest, and
    where the start was reached (clear, possible): (layer, state, approach rows) or None."""

    def __init__(self, n: int):
        self.n = n
        self.Bc = np.zeros((n, n), bool)
        self.Bm = np.zeros((n, n), bool)
        self.layers: dict[int, tuple] = {}
        self.frontier: list[tuple[int, bytes]] = []
        self.reached: list = [None, None]
        self.any_pose = False


def _tube_depth(q: _Question, robot: Robot, tilt) -> float:
    """Deepest base depth (mm) of the straight tube along ``tilt`` by the smooth SDF (the margin met)."""
    from_sdf = LocalSDFs()(q.scene.clearance_fn)
    depth, _ = tube_depths(from_sdf, q.scene.entry2phantom, np.array([tilt]), robot.rigid_tube_diameter_mm / 2,
                           q.margin_mm, robot.rigid_tube_length_mm)
    return float(depth[0])


def _dilate(B: np.ndarray) -> np.ndarray:
    """``B`` (n, n) bool grown by one cell in each direction and diagonally (the 3 x 3 neighbours)."""
    D = B.copy()
    D[1:] |= B[:-1]
    D[:-1] |= B[1:]
    E = D.copy()
    E[:, 1:] |= D[:, :-1]
    E[:, :-1] |= D[:, 1:]
    return E
