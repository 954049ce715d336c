"""Forward kinematics of the 2- or 3-section robot, written once in CasADi.

Frames (a contract: plans and the rig rely on them): the base frame sits at the distal end of the rigid tube with z along
the tube towards the tip. Section 1 bends in the y-z plane (theta1 > 0 towards +y), section 2 in
its own x-z plane (theta2 > 0 towards +x) with the paper's plane offset of 90 deg; in general
each section's plane is the previous one's rotated about the local z by the robot's
``section_plane_offset_rad`` (:mod:`planner.model.robot`). The straight robot's needle tip is at
(0, 0, total_length_mm).

Every number the planner uses (tips, body points, Jacobians) comes from these expressions through
``casadi.Function`` objects, so values and gradients can never disagree. Numeric wrappers return
numpy arrays; the same Functions accept CasADi symbols inside optimisation problems.
"""

from __future__ import annotations

import functools
from functools import lru_cache

import casadi as ca
import numpy as np

from planner.core.tolerances import tol
from planner.model.robot import Robot, plane_angle_deg


def sinc(x):
    """sin(x)/x, smooth through 0 (Taylor series below ``tol.small_angle_rad``)."""
    return ca.if_else(ca.fabs(x) < tol.small_angle_rad, 1 - x**2 / 6 + x**4 / 120, ca.sin(x) / x)


def translation_z(d):
    """(4, 4) homogeneous translation by ``d`` mm along z (a number or a CasADi symbol)."""
    return ca.vertcat(ca.horzcat(1, 0, 0, 0), ca.horzcat(0, 1, 0, 0), ca.horzcat(0, 0, 1, d), ca.horzcat(0, 0, 0, 1))


def rot_x(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0, 0), ca.horzcat(0, c, -s, 0), ca.horzcat(0, s, c, 0), ca.horzcat(0, 0, 0, 1))


def rot_y(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s, 0), ca.horzcat(0, 1, 0, 0), ca.horzcat(-s, 0, c, 0), ca.horzcat(0, 0, 0, 1))


def rot_z(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0, 0), ca.horzcat(s, c, 0, 0), ca.horzcat(0, 0, 1, 0), ca.horzcat(0, 0, 0, 1))


def arc_transform(plane: str, phi, a):
    """(4, 4) pose of the end of a circular arc of length ``a`` mm bent by ``phi`` rad.

    ``plane='yz'``: bends towards +y (rotation about -x); ``'xz'``: towards +x (about +y); any other
    plane (psi from +y towards +x, :func:`planner.model.robot.plane_angle_deg`) is the 'yz' arc
    rotated about z: ``rot_z(-psi) @ arc_yz @ rot_z(psi)``, so the frame does not twist.
    Position (1 - cos phi) / phi * a = a * (phi/2) * sinc(phi/2)^2 lateral, a * sinc(phi) axial.
    """
    lateral = a * (phi / 2) * sinc(phi / 2) ** 2
    axial = a * sinc(phi)
    if plane == "yz":
        T = rot_x(-phi)
        T[1, 3] = lateral
    elif plane == "xz":
        T = rot_y(phi)
        T[0, 3] = lateral
    else:
        T = rot_x(-phi)
        T[1, 3] = lateral
        T[2, 3] = axial
        return _rot_z_exact(-plane_angle_deg(plane)) @ T @ _rot_z_exact(plane_angle_deg(plane))
    T[2, 3] = axial
    return T


def _rot_z_exact(psi_deg: float) -> ca.DM:
    """(4, 4) numeric rotation about z by ``psi_deg``, with exact 0 and +-1 at multiples of 90 deg."""
    q = psi_deg / 90.0
    if abs(q - round(q)) < 1e-12:
        c, s = [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0)][int(round(q)) % 4]
    else:
        c, s = np.cos(np.radians(psi_deg)), np.sin(np.radians(psi_deg))
    return ca.DM([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def _pieces(robot: Robot) -> list[tuple[float, tuple[str, int] | None]]:
    """The centreline, base to needle tip, as (length_mm, None for straight | (plane, section)):
    base piece, section 1, then a connector and the next section for each later one, needle."""
    out = [(robot.base_length_mm, None)]
    for k, sec in enumerate(robot.sections):
        if k > 0:
            out.append((robot.connector_length_mm, None))
        out.append((sec.arc_length_mm, (sec.plane, k)))
    return out + [(robot.needle_length_mm, None)]


def _piece_step(length_mm: float, arc, a, theta):
    """(4, 4) motion along ``a`` mm (number or symbol) of a piece of ``length_mm``."""
    if arc is None:
        return translation_z(a)
    plane, k = arc
    return arc_transform(plane, theta[k] * (a / length_mm), a)


def frame_at_arclength(robot: Robot, s_mm: float, *theta):
    """(4, 4) CasADi pose in the base frame of the centreline point at arclength ``s_mm``.

    ``s_mm`` is a number in [0, total_length_mm]; ``theta`` the bends theta1, theta2[, theta3]
    (one per section; numbers or symbols).
    """
    if len(theta) != robot.n_sections:
        raise ValueError(f"frame_at_arclength: {len(theta)} bends for a {robot.n_sections}-section robot")
    theta1 = theta[0]
    T = ca.SX.eye(4) if isinstance(theta1, ca.SX) else ca.MX.eye(4)
    remaining = float(s_mm)
    for length, arc in _pieces(robot):
        if length <= 0:
            continue
        a = min(remaining, length)
        T = T @ _piece_step(length, arc, a, theta)
        remaining -= a
        if remaining <= 0:
            break
    return T


def body_sample_arclengths(robot: Robot, spacing_mm: float = 1.0) -> np.ndarray:
    """(K,) arclengths (mm) of the body samples: every segment origin plus points at most
    ``spacing_mm`` apart, ending at the needle tip."""
    knots = set(np.round(robot.segment_arclengths_mm(), 9))
    knots |= {robot.body_length_mm, robot.total_length_mm}
    n = int(np.ceil(robot.total_length_mm / spacing_mm))
    knots |= set(np.round(np.linspace(0.0, robot.total_length_mm, n + 1), 9))
    return np.array(sorted(knots))


class Kinematics:
    """CasADi kinematics of one robot. Build with :func:`kinematics_for` (cached per robot).

    Functions (all take ``theta`` = [theta1, theta2(, theta3)] rad as an (n,) vector, n the robot's
    sections), each built on first use
    (building the body's graphs takes ~0.1 s that ``espin robot fk`` need not pay):

    - ``tip_pose_fn(theta) -> tip2base (4, 4)``
    - ``tip_fn(theta) -> (tip_mm (3,), tip_dir (3,))`` needle tip position and unit direction
    - ``tip_jac_fn(theta) -> (J_tip (3, n), J_dir (3, n))``
    - ``body_fn(theta) -> points_mm (3, K)`` centreline samples at ``self.body_s_mm``
    - ``frames_fn(theta) -> one pose (4, 4) a segment``: segment frames S0..S12 at their proximal origin
    """

    def __init__(self, robot: Robot, body_spacing_mm: float = 1.0):
        self.robot = robot
        self.body_s_mm = body_sample_arclengths(robot, body_spacing_mm)

    @functools.cached_property
    def _theta(self) -> ca.SX:
        return ca.SX.sym("theta", self.robot.n_sections)

    def _bends(self) -> list:
        """The entries of the symbolic theta, one a section."""
        th = self._theta
        return [th[k] for k in range(self.robot.n_sections)]

    @functools.cached_property
    def tip_pose_fn(self) -> ca.Function:
        th = self._theta
        tip = frame_at_arclength(self.robot, self.robot.total_length_mm, *self._bends())
        return ca.Function("tip_pose", [th], [tip], ["theta"], ["tip2base"])

    @functools.cached_property
    def tip_fn(self) -> ca.Function:
        th = self._theta
        tip = self.tip_pose_fn(th)
        return ca.Function("tip", [th], [tip[:3, 3], tip[:3, 2]], ["theta"], ["tip_mm", "tip_dir"])

    @functools.cached_property
    def tip_jac_fn(self) -> ca.Function:
        th = self._theta
        p_tip, d_tip = self.tip_fn(th)
        return ca.Function("tip_jac", [th], [ca.jacobian(p_tip, th), ca.jacobian(d_tip, th)], ["theta"],
                           ["J_tip", "J_dir"])

    @functools.cached_property
    def body_fn(self) -> ca.Function:
        th = self._theta
        pts = [frame_at_arclength(self.robot, s, *self._bends())[:3, 3] for s in self.body_s_mm]
        return ca.Function("body", [th], [ca.horzcat(*pts)], ["theta"], ["points_mm"])

    @functools.cached_property
    def body_jac_fn(self) -> ca.Function:
        th = self._theta
        return ca.Function("body_jac", [th], [ca.jacobian(ca.vec(self.body_fn(th)), th)], ["theta"], ["J_body"])

    @functools.cached_property
    def frames_fn(self) -> ca.Function:
        th = self._theta
        frames = [frame_at_arclength(self.robot, s, *self._bends()) for s in self.robot.segment_arclengths_mm()]
        return ca.Function("frames", [th], frames)

    # ---- numeric wrappers ---------------------------------------------------------------
    def tip(self, *theta: float) -> tuple[np.ndarray, np.ndarray]:
        """Needle tip position (3,) mm and unit direction (3,) in the base frame, for bends
        theta1, theta2[, theta3] rad."""
        p, d = self.tip_fn(list(theta))
        return np.asarray(p).ravel(), np.asarray(d).ravel()

    def tip_pose(self, *theta: float) -> np.ndarray:
        """tip2base (4, 4)."""
        return np.asarray(self.tip_pose_fn(list(theta)))

    def body_points(self, *theta: float) -> np.ndarray:
        """Centreline samples (K, 3) mm in the base frame, base to needle tip."""
        return np.asarray(self.body_fn(list(theta))).T

    def segment_frames(self, *theta: float) -> np.ndarray:
        """Segment frames S0..S12 (or more) as (segments, 4, 4) segment2base."""
        return np.stack([np.asarray(F) for F in self.frames_fn(list(theta))])

    def centreline_points(self, *theta: float, samples: int = 4001) -> np.ndarray:
        """(samples, 3) centreline points mm, evenly spaced in arclength from the base to the tip.

        One small Function per piece of the centreline, of (theta, distance into the piece),
        mapped over the samples that fall in it: cheap to build for any number of samples."""
        s = np.linspace(0.0, self.robot.total_length_mm, samples)
        out = np.empty((samples, 3))
        start = 0.0
        prefix = np.eye(4)
        theta = [float(t) for t in theta]
        for j, (length, arc) in enumerate(_pieces(self.robot)):
            if length <= 0:
                continue
            end = start + length
            take = (s >= start) & (s <= end) if j == 0 else (s > start) & (s <= end)
            step = _piece_step_fn(length, arc, len(theta))
            if take.any():
                n = int(take.sum())
                ends = np.asarray(step.map(n)(theta, (s[take] - start)[None])).reshape(4, n, 4)[:, :, 3]  # (4, n)
                out[take] = (prefix @ ends)[:3].T
            prefix = prefix @ np.asarray(step(theta, length))
            start = end
        return out

    def centreline_length_mm(self, *theta: float, samples: int = 4001) -> float:
        """Length of the centreline, measured as the chord sum of a dense FK sampling (mm)."""
        pts = self.centreline_points(*theta, samples=samples)
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


@lru_cache(maxsize=16)
def _piece_step_fn(length_mm: float, arc, n_theta: int = 2) -> ca.Function:
    """(theta (n_theta,), a) -> (4, 4) motion ``a`` mm into one centreline piece of ``length_mm``."""
    th, a = ca.SX.sym("theta", n_theta), ca.SX.sym("a")
    return ca.Function("piece_step", [th, a], [_piece_step(length_mm, arc, a, th)])


@lru_cache(maxsize=8)
def kinematics_for(robot: Robot) -> Kinematics:
    """The (cached) Kinematics of ``robot``; its Functions are built when first used."""
    return Kinematics(robot)


# ---- base pose ---------------------------------------------------------------------------
def tilt_rotation(tilt_x_rad, tilt_y_rad):
    """(4, 4) rotation of the rigid tube about the entry origin: ``rot_x(tilt_x) @ rot_y(tilt_y)``.

    Its z column, (sin ty, -sin tx cos ty, cos tx cos ty) in the entry frame, is the tilted tube's
    axis; the angle from the entry axis is acos(cos tx cos ty) (:func:`planner.model.tube_tilt.
    tilt_angle_rad`). Numbers or CasADi symbols."""
    return rot_x(tilt_x_rad) @ rot_y(tilt_y_rad)


def base2entry(depth_mm, roll_rad, tilt_x_rad=0.0, tilt_y_rad=0.0):
    """(4, 4) pose of the base frame in the entry frame.

    The tube pivots (small tilt) about the entry origin, is pushed ``depth_mm`` along its own z and
    rolled by ``roll_rad`` about it. Works for numbers and CasADi symbols.
    """
    return tilt_rotation(tilt_x_rad, tilt_y_rad) @ translation_z(depth_mm) @ rot_z(roll_rad)


def base2phantom(entry2phantom, depth_mm, roll_rad, tilt_x_rad=0.0, tilt_y_rad=0.0):
    """(4, 4) pose of the base frame in the phantom: the entry frame tilted about its origin by
    ``tilt_x_rad``/``tilt_y_rad``, pushed ``depth_mm`` along the tube's z and rolled by ``roll_rad``
    about it (numbers or CasADi symbols; the plan's ``base2phantom``)."""
    return entry2phantom @ base2entry(depth_mm, roll_rad, tilt_x_rad, tilt_y_rad)


def tube2phantom(entry2phantom, tilt_x_rad: float = 0.0, tilt_y_rad: float = 0.0) -> np.ndarray:
    """(4, 4) numbers: the frame of the tilted tube at the pivot (origin at the entry point, z
    along the tube inwards) in the phantom, ``entry2phantom @ tilt_rotation(tilt_x, tilt_y)``.
    With it in place of the entry frame, ``base2phantom(tube2phantom(E, tx, ty), d, roll)`` is
    ``base2phantom(E, d, roll, tx, ty)``. Zero tilt returns ``entry2phantom`` itself (as floats)."""
    E = np.asarray(entry2phantom, float)
    if tilt_x_rad == 0.0 and tilt_y_rad == 0.0:
        return E
    return E @ np.asarray(_tilt_fn()(float(tilt_x_rad), float(tilt_y_rad)))


def base2phantom_batch(entry2phantom, depth_mm, roll_rad, tilt_x_rad: float = 0.0,
                       tilt_y_rad: float = 0.0) -> np.ndarray:
    """(K, 4, 4) :func:`base2phantom` of ``entry2phantom (4, 4)`` for depths and rolls (K,) and one
    tilt of the tube for all of them (rad): the base2entry poses in one mapped CasADi call (a
    Python loop of calls costs ~1 ms a knot), then one numpy product with the (tilted) entry frame
    (the plan's recorded poses are computed this way)."""
    d = np.atleast_1d(np.asarray(depth_mm, float))
    r = np.atleast_1d(np.asarray(roll_rad, float))
    K = len(d)
    b2e = np.asarray(_base2entry_fn().map(K)(d[None], r[None])).reshape(4, K, 4).transpose(1, 0, 2)
    return tube2phantom(entry2phantom, tilt_x_rad, tilt_y_rad) @ b2e


@lru_cache(maxsize=1)
def _base2entry_fn() -> ca.Function:
    d, r = ca.SX.sym("depth_mm"), ca.SX.sym("roll_rad")
    return ca.Function("base2entry", [d, r], [base2entry(d, r)])


@lru_cache(maxsize=1)
def _tilt_fn() -> ca.Function:
    tx, ty = ca.SX.sym("tilt_x_rad"), ca.SX.sym("tilt_y_rad")
    return ca.Function("tilt_rotation", [tx, ty], [tilt_rotation(tx, ty)])


def entry_frame(origin_mm, axis) -> np.ndarray:
    """entry2phantom (4, 4): origin at the entry point, z along the inward ``axis``.

    x is the phantom x axis made orthogonal to z (or phantom y when z is nearly x), so the frame is
    deterministic for a given entry.
    """
    z = np.asarray(axis, float)
    z = z / np.linalg.norm(z)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - z * (ref @ z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, np.asarray(origin_mm, float)
    return T
