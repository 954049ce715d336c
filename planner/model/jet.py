"""The electrospinning jet at the bench: a straight jet along the needle axis, and where it lands.

Model: the cone at the tip restrains the jet, so it leaves the needle tip along the needle
axis and flies straight. The bench target plane (*contract*) is perpendicular to the *straight* robot's
axis, ``standoff_mm`` beyond the straight needle tip, i.e. the plane ``z = total_length_mm +
standoff_mm`` of the base frame. Plane coordinates (*contract*): ``u`` along base x, ``v`` along
base y, origin on the straight axis. The footprint is the jet's intersection with that plane.
In a phantom the plane is the tangent plane of the target patch on the airway wall, placed by
its ``plane2base`` pose; the same Functions serve both.

Everything here is built on :mod:`planner.model.kinematics` as CasADi expressions, so the same
``casadi.Function`` serves the optimiser (symbols) and the numbers (arrays).

To first order the map is diagonal: section 2 bends towards +x, so ``u`` follows ``theta2``; section
1 towards +y, so ``v`` follows ``theta1`` with a longer lever (the whole distal part swings).
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from planner.core.errors import ConfigError, InfeasibleError
from planner.model.kinematics import Kinematics, kinematics_for
from planner.model.robot import Robot


def bench_plane2base(robot: Robot, standoff_mm: float) -> np.ndarray:
    """plane2base (4, 4) of the bench target plane: axes parallel to the base frame's, origin on
    the straight axis ``standoff_mm`` beyond the straight needle tip."""
    T = np.eye(4)
    T[2, 3] = robot.total_length_mm + float(standoff_mm)
    return T


class Jet:
    """The jet of one robot. Build with :func:`jet_for` (cached per robot).

    A target plane is given by ``plane2base`` (4, 4): its origin and axes (u, v, normal) in the
    base frame. Every numeric method also accepts a number instead, the bench standoff in mm
    (:func:`bench_plane2base`).

    CasADi Functions (``theta`` = [theta1, theta2] rad):

    - ``footprint_fn(theta, plane2base) -> (footprint_mm (2,), dir (3,), jet_length_mm (1,))``:
      where the jet meets the plane in plane coordinates (u, v), the unit jet direction in the base
      frame, and the flight distance from the needle tip to the footprint.
    - ``footprint_jac_fn(theta, plane2base) -> J (2, 2)``: d(u, v)/d(theta1, theta2), mm/rad.
    """

    def __init__(self, kin: Kinematics):
        self.kin = kin
        self.robot = kin.robot
        th = ca.SX.sym("theta", 2)
        P = ca.SX.sym("plane2base", 4, 4)
        p, d = kin.tip_fn(th)
        R, o = P[:3, :3], P[:3, 3]
        p_pl = R.T @ (p - o)  # tip in the plane frame
        d_pl = R.T @ d
        # Ray p + s d meets the plane z_pl = 0 at s = -p_z / d_z (plane frame). The bend limits keep
        # d_z well away from 0 for the targets we accept (cos 60 deg = 0.5 at the bench).
        s = -p_pl[2] / d_pl[2]
        uv = p_pl[:2] + s * d_pl[:2]
        self.footprint_fn = ca.Function(
            "footprint", [th, P], [uv, d, s], ["theta", "plane2base"], ["footprint_mm", "dir", "jet_length_mm"]
        )
        self.footprint_jac_fn = ca.Function(
            "footprint_jac", [th, P], [ca.jacobian(uv, th)], ["theta", "plane2base"], ["J"]
        )
        self._maps: dict[int, tuple[ca.Function, ca.Function]] = {}

    def plane(self, plane) -> np.ndarray:
        """plane2base (4, 4) for a plane given as (4, 4) or as a bench standoff in mm."""
        if np.ndim(plane) == 0:
            return bench_plane2base(self.robot, float(plane))
        P = np.asarray(plane, float)
        if P.shape != (4, 4):
            raise ConfigError(f"plane2base must be (4, 4), got shape {P.shape}")
        return P

    def _mapped(self, n: int):
        if n not in self._maps:
            self._maps[n] = (self.footprint_fn.map(n), self.footprint_jac_fn.map(n))
        return self._maps[n]

    # ---- numeric wrappers ------------------------------------------------------------
    def footprint(self, theta_rad, plane):
        """Footprints of bends ``theta_rad (N, 2)`` on ``plane`` (plane2base or bench standoff mm):
        returns ``footprint_mm (N, 2)``, ``dir (N, 3)`` (unit, base frame), ``jet_length_mm (N,)``."""
        th = np.atleast_2d(np.asarray(theta_rad, float))
        f, _ = self._mapped(len(th))
        uv, d, s = f(th.T, self.plane(plane))
        return np.asarray(uv).T, np.asarray(d).T, np.asarray(s).ravel()

    def jacobian(self, theta_rad, plane) -> np.ndarray:
        """d(u, v)/d(theta1, theta2) at bends ``theta_rad (N, 2)``: ``(N, 2, 2)`` mm/rad."""
        th = np.atleast_2d(np.asarray(theta_rad, float))
        _, j = self._mapped(len(th))
        J = np.asarray(j(th.T, self.plane(plane)))  # (2, 2N), blocks side by side
        return J.reshape(2, len(th), 2).transpose(1, 0, 2)

    def bend_for_footprint(self, uv_mm, plane, theta0_rad=None, iterations: int = 30):
        """Bends ``theta_rad (N, 2)`` whose footprints on ``plane`` are ``uv_mm (N, 2)`` (damped
        Newton on the exact map, no bend limits), from ``theta0_rad`` ((2,) or (N, 2); default: the
        small-angle guess on a bench plane, else straight). Returns ``(theta_rad, residual_mm (N,))``;
        points the robot cannot reach at all keep a large residual (callers check it)."""
        uv = np.atleast_2d(np.asarray(uv_mm, float))
        if theta0_rad is not None:
            th = np.array(np.broadcast_to(np.asarray(theta0_rad, float), uv.shape))
        elif np.ndim(plane) == 0:
            g_u, g_v = small_angle_gains_mm_per_rad(self.robot, float(plane))
            th = np.column_stack([uv[:, 1] / g_v, uv[:, 0] / g_u])
        else:
            th = np.zeros_like(uv)
        P = self.plane(plane)
        for _ in range(iterations):
            f, _, _ = self.footprint(th, P)
            r = uv - f
            if np.max(np.abs(r)) < 1e-10:
                break
            J = self.jacobian(th, P)
            step = np.linalg.solve(J, r[:, :, None])[:, :, 0]
            # Damp steps so a far guess cannot jump past +-90 deg where the plane is not hit.
            step = np.clip(step, -0.2, 0.2)
            th = th + step
        f, _, _ = self.footprint(th, P)
        return th, np.linalg.norm(uv - f, axis=1)

    def reachable_boundary_mm(self, plane, limits_rad=None, n_side: int = 60) -> np.ndarray:
        """Closed polygon ``(4 * n_side, 2)`` (u, v) mm: the image of the boundary of the bend box
        ``|theta_i| <= limits_rad[i]``. The map is one-to-one on the box, so this is the boundary of
        the region the footprint can reach."""
        l1, l2 = self.robot.bend_limits_rad if limits_rad is None else limits_rad
        s = np.linspace(-1.0, 1.0, n_side, endpoint=False)
        edges = [
            np.column_stack([np.full_like(s, -l1), s * l2]),
            np.column_stack([s * l1, np.full_like(s, l2)]),
            np.column_stack([np.full_like(s, l1), -s * l2]),
            np.column_stack([-s * l1, np.full_like(s, -l2)]),
        ]
        uv, _, _ = self.footprint(np.vstack(edges), plane)
        return uv


def small_angle_gains_mm_per_rad(robot: Robot, standoff_mm: float) -> tuple[float, float]:
    """First-order footprint gains ``(du/dtheta2, dv/dtheta1)`` at the straight pose, mm/rad.

    Section 2 (arc a2, then the needle n) tilts the jet by theta2 about its own base: its arc
    midpoint moves like a2/2, the needle and the flight to the plane like n + standoff. Section 1
    swings everything after its arc midpoint: a1/2 + connector + a2 + n + standoff. Used for
    initial guesses and as the closed form the tests compare the exact map with.
    """
    s1, s2 = robot.sections
    g_u = s2.arc_length_mm / 2 + robot.needle_length_mm + standoff_mm
    g_v = s1.arc_length_mm / 2 + robot.connector_length_mm + s2.arc_length_mm + robot.needle_length_mm + standoff_mm
    return g_u, g_v


def tick_footprint_mm(jet: Jet, theta_rad, plane, bend_per_tick_rad: tuple[float, float]) -> float:
    """The footprint resolution of one servo tick: the largest footprint displacement (mm) one
    tick of either section causes at any of the bends ``theta_rad (N, 2)`` on ``plane``."""
    J = jet.jacobian(theta_rad, plane)  # (N, 2, 2): columns are d/dtheta1, d/dtheta2
    col = np.linalg.norm(J, axis=1) * np.asarray(bend_per_tick_rad)[None, :]
    return float(col.max())


def check_reachable(jet: Jet, uv_mm, standoff_mm, tol_mm: float = 1e-6):
    """Bends ``(N, 2)`` for footprints ``uv_mm (N, 2)``, or InfeasibleError(reason='unreachable')
    if any needs more than the bend limits (the message names the first offending point)."""
    th, res = jet.bend_for_footprint(uv_mm, standoff_mm)
    lim = np.asarray(jet.robot.bend_limits_rad)
    bad = (res > tol_mm) | np.any(np.abs(th) > lim + 1e-12, axis=1)
    if np.any(bad):
        i = int(np.argmax(bad))
        u, v = np.atleast_2d(uv_mm)[i]
        raise InfeasibleError(
            f"footprint ({u:.1f}, {v:.1f}) mm at standoff {standoff_mm:g} mm needs bends beyond the "
            f"+-{np.degrees(lim[0]):.0f}/+-{np.degrees(lim[1]):.0f} deg limits; move it towards the axis",
            reason="unreachable",
        )
    return th


@lru_cache(maxsize=8)
def jet_for(robot: Robot) -> Jet:
    """The (cached) Jet of ``robot``."""
    return Jet(kinematics_for(robot))
