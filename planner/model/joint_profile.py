"""The joint geometry of the paper's Sec. II-B: the non-circular contour of eqs (5)-(10), its
closure condition and critical N, and the circular-joint model of eqs (1)-(4) it replaces.

Planar frame of one joint (the paper's Fig. 4), millimetres and radians:

* ``base`` frame: origin at the lower segment's coordinate origin, ``y`` along its axis towards
  the upper segment, ``x`` to the right. Positive ``theta`` is anticlockwise (the paper's
  convention under eq. (10)), i.e. the joint bends towards ``-x``.
* ``mid`` frame: origin at the midpoint ``Pm`` of the contact line, ``x`` along the line from
  ``P_L`` to ``P_R``, ``y`` along the deflected centreline. It is rotated by ``theta / 2``.

Reading of the equations (docs/joint-profile.md says why): eqs (5)-(9) are taken literally, so the
centreline of one non-circular joint is an arc of length ``2 L`` from the lower segment's origin
to the upper one's, and the contact line crosses it at its middle (arc length ``L`` from each
origin). The contour is the trace of ``P_L(theta)`` and ``P_R(theta)`` in the base frame over
the rotation range ``[-theta_max, theta_max]``. It is *closed* when the two traces meet, which by
mirror symmetry happens on the axis ``x = 0`` at the *closing angle* ``theta_c(N)`` solving
``N = (4 / theta_c) (sec(theta_c / 2) - 1)``; the critical N is the value whose closing angle is
exactly the rotation limit. The circular joint of eqs (1)-(4) is read as a pivot on the axis
half-way between two origins a pitch ``L`` apart, its centreline the arc tangent to both
segment axes at their origins.

Every formula here is written without a 0/0 at ``theta = 0`` (``sin(x)/x`` forms), so the
straight joint is an ordinary point of each function. This is a design and reporting model in
numpy, not the kinematics used for planning (that is :mod:`planner.model.kinematics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from planner.core.errors import ConfigError

PAPER_N = 0.60
"""The normalisation factor the paper reports for its design (Sec. II-B)."""
PAPER_L_MM = 3.5
"""The paper's L, mm (Sec. II-B); S = N L = 2.1 mm."""
PAPER_ROTATION_LIMIT_RAD = math.pi / 4
"""The paper's per-joint rotation range, +-pi/4 "without interference or overlapping"."""


def _sinc(x):
    """sin(x)/x, exact through 0 (numpy's ``sinc`` is the normalised sin(pi x)/(pi x))."""
    return np.sinc(np.asarray(x, dtype=float) / np.pi)


def _rot2(a) -> np.ndarray:
    """(..., 2, 2) planar rotation by ``a`` rad (anticlockwise)."""
    a = np.asarray(a, dtype=float)
    c, s = np.cos(a), np.sin(a)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


# ---- the non-circular joint, eqs (5)-(10) ------------------------------------------------------
def arc_radius_mm(theta_rad, L_mm: float):
    """R* = 2 L / theta, eq. (5): radius of the deflected centreline, mm (``inf`` when straight)."""
    theta = np.asarray(theta_rad, dtype=float)
    with np.errstate(divide="ignore"):
        return np.where(theta == 0.0, np.inf, 2.0 * L_mm / np.where(theta == 0.0, 1.0, np.abs(theta)))


def contact_midpoint_mm(theta_rad, L_mm: float) -> np.ndarray:
    """Pm, eq. (6): (..., 2) midpoint of the contact line in the base frame, mm.

    ``(2L/theta)(cos(theta/2) - 1) = -L (theta/4) sinc(theta/4)^2`` and
    ``(2L/theta) sin(theta/2) = L sinc(theta/2)``: the same numbers without the 0/0 at theta = 0,
    where Pm = (0, L).
    """
    t = np.asarray(theta_rad, dtype=float)
    return np.stack([-L_mm * (t / 4) * _sinc(t / 4) ** 2, L_mm * _sinc(t / 2)], -1)


def contact_points_mm(theta_rad, L_mm: float, N: float) -> tuple[np.ndarray, np.ndarray]:
    """(P_L, P_R), eqs (8) and (9): each (..., 2), base frame, mm.

    Both lie on the line through Pm along (cos(theta/2), sin(theta/2)), which is the centreline's
    normal at Pm, at distance S/2 = N L / 2 either side of it.
    """
    t = np.asarray(theta_rad, dtype=float)
    pm = contact_midpoint_mm(t, L_mm)
    u = np.stack([np.cos(t / 2), np.sin(t / 2)], -1)
    half = 0.5 * contact_distance_mm(L_mm, N)
    return pm - half * u, pm + half * u


def contact_distance_mm(L_mm: float, N: float) -> float:
    """S = N L, eq. (7), mm."""
    return N * L_mm


def mid2base(theta_rad, L_mm: float) -> np.ndarray:
    """(..., 3, 3) homogeneous matrix of eq. (10): mid frame -> base frame.

    Applied to the straight contact points ``(-S/2, 0)`` and ``(S/2, 0)`` (their coordinates in
    the frame at the contact-line midpoint of the straight joint) it gives P_L and P_R.
    """
    t = np.asarray(theta_rad, dtype=float)
    T = np.zeros(t.shape + (3, 3))
    T[..., :2, :2] = _rot2(t / 2)
    T[..., :2, 2] = contact_midpoint_mm(t, L_mm)
    T[..., 2, 2] = 1.0
    return T


def upper2base(theta_rad, L_mm: float) -> np.ndarray:
    """(..., 3, 3) pose of the upper segment's frame in the base frame.

    The upper origin is the mirror image of the lower one across the contact line (that is what
    "perpendicular to the centreline and dividing it into two equal parts" means), so it sits on
    the arc of radius R* at arc length 2 L, rotated by theta:
    ``(R*(cos theta - 1), R* sin theta) = (-2L (theta/2) sinc(theta/2)^2, 2L sinc(theta))``.
    """
    t = np.asarray(theta_rad, dtype=float)
    T = np.zeros(t.shape + (3, 3))
    T[..., :2, :2] = _rot2(t)
    T[..., 0, 2] = -2 * L_mm * (t / 2) * _sinc(t / 2) ** 2
    T[..., 1, 2] = 2 * L_mm * _sinc(t)
    T[..., 2, 2] = 1.0
    return T


def arc_length_through_mm(a_mm, b_mm, c_mm) -> np.ndarray:
    """Length of the circular arc from ``a`` through ``b`` to ``c`` (each (..., 2) mm), mm.

    Computed from the three points alone (their circumcircle): the path turns by ``alpha`` at
    ``b`` (the angle between ``b - a`` and ``c - b``), the arc subtends ``2 alpha`` and its radius
    is ``|c - a| / (2 sin alpha)``, so its length is ``|c - a| alpha / sin(alpha)``. Collinear
    points give the chord.
    """
    a, b, c = (np.asarray(p, dtype=float) for p in (a_mm, b_mm, c_mm))
    u, v = b - a, c - b
    cross = u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]
    alpha = np.arctan2(np.abs(cross), (u * v).sum(-1))
    return np.linalg.norm(c - a, axis=-1) / _sinc(alpha)


def mirror_across_contact_line_mm(points_mm, theta_rad, L_mm: float) -> np.ndarray:
    """(..., 2) reflection of base-frame points across the contact line P_L-P_R, mm."""
    m2b = mid2base(theta_rad, L_mm)
    rot, pm = m2b[..., :2, :2], m2b[..., :2, 2]
    in_mid = np.einsum("...ji,...j->...i", rot, np.asarray(points_mm, dtype=float) - pm)
    return np.einsum("...ij,...j->...i", rot, in_mid * np.array([1.0, -1.0])) + pm


def noncircular_centreline_mm(theta_rad, L_mm: float) -> np.ndarray:
    """Centreline length of one non-circular joint, origin to origin, mm (2 L at every theta).

    Measured, not assumed: the arc through the lower origin, Pm of eq. (6) and the upper origin,
    found as the lower origin's mirror image across the contact line of eq. (10).
    """
    t = np.asarray(theta_rad, dtype=float)
    lower = np.zeros(t.shape + (2,))
    upper = mirror_across_contact_line_mm(lower, t, L_mm)
    return arc_length_through_mm(lower, contact_midpoint_mm(t, L_mm), upper)


# ---- closure and the critical N ----------------------------------------------------------------
def critical_N(rotation_limit_rad: float = PAPER_ROTATION_LIMIT_RAD) -> float:
    """The N whose contour closes exactly at the rotation limit theta_max (dimensionless).

    The traces of P_L and P_R are mirror images in x, so they first meet on x = 0, where
    P_L(-theta_c) has x = 0: ``N = (4/theta_c)(sec(theta_c/2) - 1)``, written as
    ``(theta/2) sinc(theta/4)^2 / cos(theta/2)`` (-> 0 as theta -> 0). Independent of L.
    """
    t = float(rotation_limit_rad)
    if not 0.0 <= t < math.pi:
        raise ConfigError(f"joint rotation limit {math.degrees(t):.3g} deg must be in [0, 180) deg")
    return float((t / 2) * _sinc(t / 4) ** 2 / math.cos(t / 2))


def closing_angle_rad(N: float) -> float:
    """theta_c(N) > 0 at which the traces of P_L and P_R meet (inverse of :func:`critical_N`), rad.

    critical_N is increasing on [0, pi) and unbounded, so every N > 0 has exactly one closing angle.
    """
    if not (N > 0 and math.isfinite(N)):
        raise ConfigError(f"N = {N!r} must be a positive number (S = N L, eq. (7))")
    hi = math.pi * (1 - 1e-12)
    return float(brentq(lambda t: critical_N(t) - N, 0.0, hi, xtol=1e-15, rtol=4 * np.finfo(float).eps))


@dataclass(frozen=True)
class JointProfile:
    """One non-circular joint of the paper, eqs (5)-(10)."""

    L_mm: float = PAPER_L_MM
    """The paper's L, mm: origin to contact line along the centreline (origin to origin = 2 L)."""
    N: float = PAPER_N
    """Normalisation factor of eq. (7): the contact points are S = N L apart."""
    rotation_limit_rad: float = PAPER_ROTATION_LIMIT_RAD
    """The joint's rotation range is [-limit, +limit], rad (paper: pi/4)."""

    def __post_init__(self):
        if not (self.L_mm > 0 and math.isfinite(self.L_mm)):
            raise ConfigError(f"L = {self.L_mm!r} mm must be a positive length (try --L-mm 3.5)")
        if not (self.N > 0 and math.isfinite(self.N)):
            raise ConfigError(f"N = {self.N!r} must be a positive number (try --N 0.6)")
        if not 0 < self.rotation_limit_rad < math.pi:
            raise ConfigError(
                f"joint rotation limit {math.degrees(self.rotation_limit_rad):.3g} deg must be in (0, 180) deg")

    @classmethod
    def for_robot(cls, robot, *, L_mm: float | None = None, N: float | None = None) -> JointProfile:
        """The robot's joint (its ``joint_pitch_mm`` as L, its N and per-joint limit), overridable."""
        return cls(L_mm=robot.joint_pitch_mm if L_mm is None else L_mm,
                   N=robot.N if N is None else N, rotation_limit_rad=robot.joint_limit_rad)

    @property
    def contact_distance_mm(self) -> float:
        """S = N L, mm."""
        return contact_distance_mm(self.L_mm, self.N)

    @property
    def critical_N(self) -> float:
        return critical_N(self.rotation_limit_rad)

    @property
    def closing_angle_rad(self) -> float:
        return closing_angle_rad(self.N)

    @property
    def closed(self) -> bool:
        """True when the traces of P_L and P_R meet within the rotation range (N <= critical N)."""
        return self.closing_angle_rad <= self.rotation_limit_rad

    @property
    def dome_height_mm(self) -> float:
        """How far the contour rises above the straight joint's contact line y = L, mm.

        The next segment carries the same contour mirrored across the contact line (that mirror
        symmetry is what keeps the centreline at 2 L), so two segments cut to this contour overlap
        by twice this height between the contact points of the straight joint; see
        docs/joint-profile.md.
        """
        return float(self.contour_mm()[:, 1].max() - self.L_mm)

    def trace(self, samples: int = 721, limit_rad: float | None = None) -> ContourTrace:
        """Contact points sampled over [-limit, limit] (default: the rotation range)."""
        lim = self.rotation_limit_rad if limit_rad is None else float(limit_rad)
        theta = np.linspace(-lim, lim, samples)
        left, right = contact_points_mm(theta, self.L_mm, self.N)
        return ContourTrace(theta_rad=theta, left_mm=left, right_mm=right)

    def contour_mm(self, samples: int = 721) -> np.ndarray:
        """(M, 2) the lower segment's closed contour, left to right, base frame, mm.

        The left flank is P_L(theta) for theta from theta_max down to -theta_c (where it meets the
        axis), then P_R from theta_c down to -theta_max: the part of each trace beyond the meeting
        point is cut off. For an open contour (N > critical N) the traces stop at +-theta_max and
        the returned outline has a gap at x = 0 (the two halves are still joined by a straight
        line; :attr:`closed` says which case holds).
        """
        tc = min(self.closing_angle_rad, self.rotation_limit_rad)
        t_left = np.linspace(self.rotation_limit_rad, -tc, samples)
        t_right = np.linspace(tc, -self.rotation_limit_rad, samples)
        left, _ = contact_points_mm(t_left, self.L_mm, self.N)
        _, right = contact_points_mm(t_right, self.L_mm, self.N)
        return np.concatenate([left, right[1:] if self.closed else right])


@dataclass(frozen=True)
class ContourTrace:
    """Contact points sampled over a range of joint rotations."""

    theta_rad: np.ndarray
    """(n,) joint rotation, rad, increasing."""
    left_mm: np.ndarray
    """(n, 2) P_L(theta) in the base frame, mm."""
    right_mm: np.ndarray
    """(n, 2) P_R(theta) in the base frame, mm."""

    def intersections_mm(self) -> np.ndarray:
        """(k, 2) points where the polyline of P_L crosses the polyline of P_R, mm.

        A direct check of the closure condition that does not use its closed form.
        """
        a0, a1 = self.left_mm[:-1], self.left_mm[1:]
        b0, b1 = self.right_mm[:-1], self.right_mm[1:]
        # Bounding-box prefilter, then the exact segment-segment test on the few candidates.
        lo_a, hi_a = np.minimum(a0, a1), np.maximum(a0, a1)
        lo_b, hi_b = np.minimum(b0, b1), np.maximum(b0, b1)
        ov = ((lo_a[:, None] <= hi_b[None]) & (lo_b[None] <= hi_a[:, None])).all(-1)
        i, j = np.nonzero(ov)
        if i.size == 0:
            return np.zeros((0, 2))
        p, r = a0[i], a1[i] - a0[i]
        q, s = b0[j], b1[j] - b0[j]
        den = r[:, 0] * s[:, 1] - r[:, 1] * s[:, 0]
        qp = q - p
        ok = np.abs(den) > 1e-300
        den = np.where(ok, den, 1.0)
        t = (qp[:, 0] * s[:, 1] - qp[:, 1] * s[:, 0]) / den
        u = (qp[:, 0] * r[:, 1] - qp[:, 1] * r[:, 0]) / den
        hit = ok & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
        return p[hit] + t[hit, None] * r[hit]


# ---- the circular joint, eqs (1)-(4) ------------------------------------------------------------
def circular_radius_mm(theta_rad, pitch_mm: float):
    """R = L / (2 tan(theta/2)), eq. (1), mm (``inf`` when straight)."""
    t = np.abs(np.asarray(theta_rad, dtype=float))
    with np.errstate(divide="ignore"):
        return np.where(t == 0.0, np.inf, pitch_mm / (2 * np.tan(np.where(t == 0.0, 1.0, t) / 2)))


def circular_arc_length_mm(theta_rad, pitch_mm: float):
    """Arc AB = L theta / (2 tan(theta/2)), eq. (2), mm; written ``L cos(theta/2) / sinc(theta/2)``
    (= L when straight)."""
    t = np.asarray(theta_rad, dtype=float)
    return pitch_mm * np.cos(t / 2) / _sinc(t / 2)


def circular_upper_origin_mm(theta_rad, pitch_mm: float) -> np.ndarray:
    """(x, y) of eqs (3) and (4): (..., 2) upper origin in the base frame, mm.

    ``R (cos theta - 1) = -(L/2) sin theta`` and ``R sin theta = L cos^2(theta/2)``.
    """
    t = np.asarray(theta_rad, dtype=float)
    return np.stack([-0.5 * pitch_mm * np.sin(t), pitch_mm * np.cos(t / 2) ** 2], -1)


# ---- a section of joints: the paper's Sec. III-B experiment -----------------------------------
def section_centreline_change_mm(section_bend_rad, joints: int, pitch_mm: float, kind: str) -> np.ndarray:
    """Change of a section's centreline length against straight, mm, for a bend shared evenly.

    ``kind='circular'``: eq. (2) per joint of pitch L (negative: the centreline shortens, and a
    tube through the lumen slides out of the tip by this much). ``kind='non-circular'``: the
    measured arc of :func:`noncircular_centreline_mm` with origin-to-origin length ``pitch_mm``
    (L = pitch / 2 in eqs (5)-(10)).
    """
    if not isinstance(joints, (int, np.integer)) or joints < 1:
        raise ConfigError(f"joints = {joints!r} must be a positive integer")
    per_joint = np.asarray(section_bend_rad, dtype=float) / joints
    if kind == "circular":
        one = circular_arc_length_mm(per_joint, pitch_mm)
    elif kind == "non-circular":
        one = noncircular_centreline_mm(per_joint, pitch_mm / 2)
    else:
        raise ConfigError(f"joint kind {kind!r} must be 'circular' or 'non-circular'")
    return joints * (one - pitch_mm)
