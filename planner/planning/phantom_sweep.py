"""The sweep in a phantom: from the insertion's final pose, over a patch of the airway wall, certified.

The sweep problem itself (:mod:`planner.problems.sweep_problem`) knows only planes: here it runs on
the tangent plane of a :class:`WallPatch`, with the base held where the insertion left it. Then the
jet is ray-cast onto the wall mesh (the wall curves away from its tangent plane, so the aim is
corrected by where the hits land and the tracking re-solved), and the body is certified
collision-free over the whole motion with FCL (:func:`planner.world.clearance.certify.certify_motion`):

    aim check -> solve on the tangent plane -> ray-cast -> aim correction (trace, points) -> certify -> metrics

Start here: ``plan_sweep_in_phantom(robot, phantom, SweepStart(entry2phantom, q), patch) -> PhantomSweep``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from planner.core.errors import CertificationError, ConfigError, InfeasibleError
from planner.model.jet import Jet, jet_for
from planner.model.kinematics import base2phantom_batch
from planner.model.robot import Robot
from planner.plan import Segment
from planner.problems.sweep import Ellipse, SweepSettings
from planner.problems.sweep_paths import Reference
from planner.problems.sweep_problem import SweepProblem
from planner.problems.sweep_result import SweepResult
from planner.world.clearance.certify import certify_motion
from planner.world.clearance.collision import CollisionModel
from planner.world.geometry.ray_hit import RayCaster, first_ray_hit

SPOT_SIZED = 0.0
"""A wall-patch semi-axis of 0: as large as the jet's spot where it lands (see :func:`spot_sized`)."""
DEFAULT_PATCH_MM = (SPOT_SIZED, SPOT_SIZED)
"""Semi-axes of the default wall patch: the jet's spot radius at the final pose's flight to the wall
(its 86 % radius, from the jet model and the deposition cone), so coverage, uniformity and overspray
measure a sweep over at least one spot, not a patch smaller than what the jet sprays at once."""


@dataclass(frozen=True)
class WallPatch:
    """The target on the airway wall: an ellipse on the wall's tangent plane at ``centre_mm``.

    Phantom frame, mm. The patch plane's z axis is ``normal`` (into the lumen, towards the robot);
    its u axis is ``u_axis`` made tangent (default: the phantom axis least aligned with the
    normal), v = z x u. Semi-axis ``a_mm`` lies along u, ``b_mm`` along v.
    """

    centre_mm: tuple
    """(3,) a point on the wall, phantom frame, mm."""
    normal: tuple
    """(3,) unit wall normal pointing into the lumen."""
    a_mm: float = 3.0
    """Semi-axis along u, mm."""
    b_mm: float = 2.0
    """Semi-axis along v, mm."""
    u_axis: tuple | None = None
    """Direction of the a axis (projected onto the plane); None = automatic."""

    def __post_init__(self):
        c, n = np.asarray(self.centre_mm, float), np.asarray(self.normal, float)
        if c.shape != (3,) or n.shape != (3,) or not (np.all(np.isfinite(c)) and np.all(np.isfinite(n))):
            raise ConfigError(f"wall patch centre and normal must be 3 finite numbers each, got {self.centre_mm!r}, {self.normal!r}")
        if np.linalg.norm(n) < 1e-9:
            raise ConfigError("wall patch normal must not be zero")
        # same checks as the bench ellipse; 0 (SPOT_SIZED) is sized from the jet when the sweep is planned
        Ellipse(self.a_mm if self.a_mm != SPOT_SIZED else 1.0, self.b_mm if self.b_mm != SPOT_SIZED else 1.0)

    @classmethod
    def from_target(cls, phantom, name: str, a_mm: float = 3.0, b_mm: float = 2.0) -> WallPatch:
        """The patch centred on a named sidecar target ({'point_mm', 'normal'}) of ``phantom``."""
        if name not in phantom.targets:
            raise ConfigError(f"target {name!r} is not in the phantom's sidecar; known: {', '.join(sorted(phantom.targets)) or 'none'}")
        t = phantom.targets[name]
        return cls(tuple(np.asarray(t["point_mm"], float)), tuple(np.asarray(t["normal"], float)), a_mm, b_mm)

    def plane2phantom(self) -> np.ndarray:
        """(4, 4) pose of the patch plane (origin at the centre, z along the normal)."""
        z = np.asarray(self.normal, float)
        z = z / np.linalg.norm(z)
        if self.u_axis is not None:
            ref = np.asarray(self.u_axis, float)
        else:
            ref = np.eye(3)[int(np.argmin(np.abs(z)))]
        x = ref - z * (ref @ z)
        if np.linalg.norm(x) < 1e-9:
            raise ConfigError("wall patch u_axis is parallel to the normal; give a direction along the wall")
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, np.asarray(self.centre_mm, float)
        return T


@dataclass
class PhantomSweep:
    """A sweep planned in a phantom: the bench-style result on the patch's tangent plane, the
    jet ray-cast onto the wall mesh, and the FCL certificate of the body over the whole motion.

    ``q (K, 4)`` = (depth_mm, roll_rad, theta1_rad, theta2_rad) held bends from whole ticks;
    ``hits_mm (K, 3)`` where each knot's jet meets the wall (phantom frame);
    ``footprint_mm (K, 2)`` those hits in patch-plane coordinates; ``certificate`` as in the plan
    contract (from :func:`planner.world.clearance.certify.certify_motion`); ``metrics`` = the tangent-plane
    deposit metrics, tracking recomputed from the ray-cast hits (trace and points: the aim on the
    plane is corrected by the hits and re-solved), ``raycast_gap_max_mm`` (largest distance
    between a wall hit and its tangent-plane footprint) and ``min_clearance_mm``.
    """

    result: SweepResult
    q: np.ndarray
    hits_mm: np.ndarray
    footprint_mm: np.ndarray
    plane2phantom: np.ndarray
    certificate: dict
    metrics: dict
    patch: WallPatch | None = None
    """The patch swept, its SPOT_SIZED semi-axes replaced by the jet's spot radius."""


@dataclass(frozen=True)
class _WallCast:
    """Casts each knot's jet onto the wall mesh, base held at ``base2phantom (4, 4)``."""

    wall: RayCaster
    """The phantom's wall mesh (phantom frame), ready for the few rays of each cast (no r-tree)."""
    jet: Jet
    base2phantom: np.ndarray
    plane2phantom: np.ndarray
    max_gap_mm: float
    """How far a hit may lie from its tangent-plane footprint before the jet counts as landing elsewhere."""

    def locate(self, res: SweepResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Wall hits (K, 3) mm phantom frame (NaN where a ray misses), their patch coordinates
        (K, 2) mm and the gap to the plane footprint (K,) mm (inf for a miss)."""
        B, P_ph = self.base2phantom, self.plane2phantom
        K = len(res.t_s)
        tips, dirs = np.empty((K, 3)), np.empty((K, 3))
        for k in range(K):
            p, d = self.jet.kin.tip(*res.theta_rad[k])
            tips[k], dirs[k] = B[:3, :3] @ p + B[:3, 3], B[:3, :3] @ d
        loc, idx_ray, _ = self.wall.first_hits(tips, dirs)
        hits = np.full((K, 3), np.nan)
        hits[idx_ray] = loc
        plane_pts = (P_ph @ np.column_stack([res.footprint_mm, np.zeros(K), np.ones(K)]).T).T[:, :3]
        gap = np.linalg.norm(hits - plane_pts, axis=1)
        gap[~np.isfinite(gap)] = np.inf
        return hits, ((hits - P_ph[:3, 3]) @ P_ph[:3, :3])[:, :2], gap

    def __call__(self, res: SweepResult) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`locate`, and InfeasibleError 'jet_blocked' when a jet-on knot's jet misses the
        patch (the jet-off lead-in may point anywhere)."""
        hits, fp, gap = self.locate(res)
        bad = res.jet & (gap > self.max_gap_mm)
        if bad.any():
            k = int(np.argmax(bad))
            where = "nowhere on the wall" if not np.isfinite(gap[k]) else f"{gap[k]:.1f} mm off the patch plane"
            raise InfeasibleError(f"at knot {k} (t = {res.t_s[k]:.2f} s) the jet lands {where}: something is in the "
                                  f"way or the wall is not flat over the patch; choose a smaller patch", reason="jet_blocked")
        return hits, fp, gap


def _start_pose(start_q) -> np.ndarray:
    """``start_q`` as a finite (4,) (depth_mm, roll_rad, theta1_rad, theta2_rad), or ConfigError."""
    q0 = np.asarray(start_q, float)
    if q0.shape != (4,) or not np.all(np.isfinite(q0)):
        raise ConfigError(f"start_q must be (depth_mm, roll_rad, theta1_rad, theta2_rad), got {start_q!r}")
    return q0


def spot_sized(patch: WallPatch, jet: Jet, q0: np.ndarray, plane2base: np.ndarray, deposition) -> WallPatch:
    """``patch`` with each SPOT_SIZED semi-axis replaced by the jet's spot radius where it lands:
    the flight from the start pose ``q0`` to the patch plane (``plane2base`` (4, 4)) times the tan
    of the deposit's cone half-angle (the radius holding 86 % of the fibres), mm."""
    if patch.a_mm != SPOT_SIZED and patch.b_mm != SPOT_SIZED:
        return patch
    _, _, flight = jet.footprint(q0[None, 2:], plane2base)
    r = float(flight[0]) * math.tan(deposition.cone_half_angle_rad) if flight[0] > 0 else 1.0  # no flight: jet_misses next
    return replace(patch, a_mm=patch.a_mm if patch.a_mm != SPOT_SIZED else r,
                   b_mm=patch.b_mm if patch.b_mm != SPOT_SIZED else r)


def _patch_settings(jet: Jet, q0: np.ndarray, plane2base: np.ndarray, patch: WallPatch,
                    settings: SweepSettings) -> SweepSettings:
    """``settings`` on the patch's tangent plane from the start bends; InfeasibleError 'jet_misses'
    when the straight-on jet of the start pose does not point at the patch."""
    uv0, d0, s0 = jet.footprint(q0[None, 2:], plane2base)
    d_plane = (plane2base[:3, :3].T @ d0[0])[2]  # jet direction along the patch normal
    if not (s0[0] > 0 and d_plane < -0.2):
        raise InfeasibleError(
            f"from the final pose the jet does not point at the patch (flight {s0[0]:.1f} mm, "
            f"{math.degrees(math.acos(max(-1.0, min(1.0, -d_plane)))):.0f} deg from its normal); choose a target "
            f"the needle faces", reason="jet_misses")
    return replace(settings, ellipse=Ellipse(patch.a_mm, patch.b_mm), plane2base=tuple(plane2base.ravel()),
                   start_theta_rad=(float(q0[2]), float(q0[3])), standoff_mm=float(min(1000.0, max(1.0, s0[0]))))


def _rms_mm(footprint_mm: np.ndarray, reference_mm: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((footprint_mm - reference_mm) ** 2, axis=1))))


def _correct_aim(problem: SweepProblem, settings: SweepSettings, result: SweepResult, cast: _WallCast, rounds: int = 3):
    """Shift the aim on the tangent plane by where the ray-cast hits landed and re-solve, while
    that brings the hits closer to the reference. Returns ``(result, hits, footprint, gap)``."""
    hits, fp, gap = cast(result)
    reference = result.reference_mm
    if reference is None:  # fill has no reference to aim at
        return result, hits, fp, gap
    aim = reference.copy()
    for _ in range(rounds):
        aim = aim - (fp - reference)
        ref = Reference(result.t_s, aim, float(result.t_s[1] - result.t_s[0]))
        cand = problem.track(settings, ref, warm_start=result)
        c_hits, c_fp, c_gap = cast(cand)
        if _rms_mm(c_fp, reference) >= _rms_mm(fp, reference) - 1e-6:
            break
        result, hits, fp, gap = cand, c_hits, c_fp, c_gap
    result.reference_mm = reference  # the target on the wall, not the corrected aim
    return result, hits, fp, gap


def _certify(model: CollisionModel, jet: Jet, q: np.ndarray, entry2phantom: np.ndarray, margin_mm: float,
             tilt_rad=(0.0, 0.0)):
    """The FCL certificate of the body over configurations ``q (K, 4)``; CertificationError if it fails."""
    cert = certify_motion(model, jet.kin, q, entry2phantom, margin_mm=margin_mm, tilt_rad=tilt_rad)
    if not cert.ok:
        raise CertificationError(
            f"the body comes within {cert.min_clearance_mm:.2f} mm of the wall during the sweep (needs {margin_mm:g} mm) at "
            f"{cert.where()}; choose a smaller patch or a pose with more room")
    return cert


def _wall_metrics(result: SweepResult, footprint_mm: np.ndarray, gap_mm: np.ndarray, min_clearance_mm: float) -> dict:
    """The plane metrics with tracking measured on the wall (the hits' patch coordinates), over
    the jet-on knots."""
    metrics = dict(result.metrics)
    on = result.jet
    if result.reference_mm is not None:
        err = np.linalg.norm(footprint_mm[on] - result.reference_mm[on], axis=1)
        metrics["tracking_rms_mm"] = float(np.sqrt(np.mean(err**2)))
        metrics["tracking_max_mm"] = float(err.max())
        metrics["tracking_limit_rms_mm"] = None  # the whole-tick limit is a plane notion; see the plane value
    metrics["raycast_gap_max_mm"] = float(gap_mm[on].max())
    metrics["min_clearance_mm"] = float(min_clearance_mm)
    return metrics


@dataclass(frozen=True)
class SweepStart:
    """Where the insertion left the robot, which the sweep holds."""

    entry2phantom: np.ndarray
    """(4, 4) the entry frame of the insertion."""
    q: tuple
    """(4,) the insertion's final (depth_mm, roll_rad, theta1_rad, theta2_rad); depth and roll are
    held through the sweep, the bends start there at rest."""
    tilt_rad: tuple = (0.0, 0.0)
    """The rigid tube's tilt about the entry point (tilt_x_rad, tilt_y_rad), held as the insertion left it."""


@dataclass(frozen=True)
class SweepChecks:
    """How a sweep in a phantom is rounded and certified."""

    tick_maps: tuple | None = None
    """The calibration the knots are rounded to (default: nominal)."""
    margin_mm: float = 0.0
    """Clearance the certificate requires, mm."""
    collision_model: CollisionModel | None = None
    """A prebuilt :class:`planner.world.clearance.collision.CollisionModel` (default: built from the phantom)."""
    max_gap_mm: float | None = None
    """How far a knot's wall hit may lie from its tangent-plane footprint before the jet counts as
    landing elsewhere (default: max(2 mm, the smaller semi-axis))."""


def plan_sweep_in_phantom(robot: Robot, phantom, start: SweepStart, patch: WallPatch,
                          settings: SweepSettings | None = None, checks: SweepChecks = SweepChecks()) -> PhantomSweep:
    """Plan a sweep over a wall patch from the insertion's final pose ``start`` and certify it.

    ``phantom``: a :class:`planner.world.phantom.Phantom` (its ``wall_mesh`` is ray-cast and certified
    against); ``patch``: the goal; ``settings``: mode, speed, loops, ... (its ellipse, start pose,
    plane and standoff are replaced from the patch and the pose; default SweepSettings());
    ``checks``: rounding and certification.

    Raises InfeasibleError (reason 'jet_misses', 'unreachable', 'jet_blocked', 'limits') or
    CertificationError (the body would touch the wall), each with one line saying why.
    """
    tilt_rad, margin_mm, collision_model = start.tilt_rad, checks.margin_mm, checks.collision_model
    q0 = _start_pose(start.q)
    E = np.asarray(start.entry2phantom, float)
    B = base2phantom_batch(E, q0[0], q0[1], *map(float, tilt_rad))[0]
    P_ph = patch.plane2phantom()
    jet = jet_for(robot)
    settings = settings or SweepSettings()
    patch = spot_sized(patch, jet, q0, np.linalg.inv(B) @ P_ph, settings.deposition)
    settings = _patch_settings(jet, q0, np.linalg.inv(B) @ P_ph, patch, settings)
    problem = SweepProblem(robot, checks.tick_maps)
    limit = checks.max_gap_mm if checks.max_gap_mm is not None else max(2.0, min(patch.a_mm, patch.b_mm))
    cast = _WallCast(RayCaster(phantom.wall_mesh), jet, B, P_ph, limit)
    problem.check_target(settings)
    lead, main_settings = problem.lead_in(settings)  # jet off: aimed on the plane, not on the wall
    main, _, _, _ = _correct_aim(problem, main_settings, problem.solve_main(main_settings), cast)
    result = problem.join(settings, lead, main)
    hits, fp, gap = cast(result)
    # jet-off knots may miss the wall: their footprint is the tangent plane's
    fp = np.where(np.isfinite(fp), fp, result.footprint_mm)
    if result.violations:
        raise InfeasibleError(f"the rounded sweep breaks a limit ({result.violations[0]})", reason="limits")
    K = len(result.t_s)
    q = np.column_stack([np.full(K, q0[0]), np.full(K, q0[1]), result.theta_rad])
    cert = _certify(collision_model or CollisionModel.from_phantom(phantom), jet, q, E, margin_mm, tilt_rad)
    return PhantomSweep(result, q, hits, fp, P_ph, cert.to_dict(), _wall_metrics(result, fp, gap, cert.min_clearance_mm),
                        patch)


def final_pose(segment: Segment) -> np.ndarray:
    """(4,) last (depth_mm, roll_rad, theta1_rad, theta2_rad) of an insertion segment."""
    k = segment.knots
    return np.array([k["depth_mm"][-1], k["roll_rad"][-1], k["theta1_rad"][-1], k["theta2_rad"][-1]], float)


def auto_patch(phantom, kin, segment: Segment, a_mm: float, b_mm: float) -> WallPatch:
    """The wall patch where the needle points at the end of the insertion: the first wall hit of
    the jet's ray, with the wall's normal turned into the lumen. InfeasibleError 'jet_misses' if
    the needle faces no wall."""
    q = final_pose(segment)
    B = segment.knots["base2phantom"][-1]
    tip = segment.knots["tip_mm"][-1]
    aim = B[:3, :3] @ kin.tip(q[2], q[3])[1]
    hit = first_ray_hit(phantom.wall_mesh, tip, aim)  # one ray: no r-tree of the whole wall to build
    if hit is None:
        raise InfeasibleError("the needle points out of the airway at the end of the insertion: no wall ahead to "
                              "spin onto; pick --patch NAME from the sidecar or another --target", reason="jet_misses")
    n = -np.asarray(phantom.wall_mesh.face_normals[hit[1]], float)  # outward surface: inward is minus
    return WallPatch(tuple(hit[0]), tuple(n / np.linalg.norm(n)), a_mm, b_mm)


def sweep_after(robot, phantom, insertion_planner, result, patch: WallPatch, settings: SweepSettings) -> PhantomSweep:
    """The certified sweep over ``patch`` from the final pose of ``result`` (an InsertionResult),
    with the insertion's margin and collision model."""
    start = SweepStart(insertion_planner.entry2phantom, tuple(final_pose(result.segment)),
                       result.solution.tilt_rad or (0.0, 0.0))
    checks = SweepChecks(margin_mm=insertion_planner.settings.margin_mm, collision_model=insertion_planner.collision)
    return plan_sweep_in_phantom(robot, phantom, start, patch, settings, checks)
