"""How the sections' tendons couple: what each servo must wind for a set of section bends.

A section's antagonistic tendon pair lies in its bending plane, at angle ``psi_k`` about the
body's axis (:mod:`planner.model.robot`), and runs through every section before it at that same
angle (the frames do not twist). Bending section j by ``theta_j`` shortens a tendon at angle
``delta`` from its bending direction by ``r_t cos(delta) theta_j`` (the constant-length centreline
of the non-circular joints; :mod:`planner.model.actuation` for j = k). So section k's servo must
wind the *wheel bend*

    phi_k = sum_{j <= k} cos(psi_k - psi_j) theta_j,        phi = C @ theta

to hold the bends theta: C is lower triangular with a unit diagonal. For the paper's two sections
in perpendicular planes C is the identity (each servo alone, as the tick maps assume); with the
planes at 0 deg section 2 winds theta1 + theta2, and a third section at 90 deg runs through section
1's plane the other way round (cos 180 = -1): phi3 = theta3 - theta1.

Ticks of a section are its TickMap of ``phi_k`` (not of ``theta_k``); the bends a set of ticks
holds are C^-1 of the maps' bends.
"""

from __future__ import annotations

import math

import numpy as np

from planner.model.robot import Robot, plane_angle_deg


def _cos_deg(a_deg: float) -> float:
    """cos of an angle in degrees, exactly 0 and +-1 at multiples of 90 deg."""
    q = a_deg / 90.0
    if abs(q - round(q)) < 1e-12:
        return (1.0, 0.0, -1.0, 0.0)[int(round(q)) % 4]
    return math.cos(math.radians(a_deg))


def coupling_matrix(robot: Robot) -> np.ndarray:
    """(n, n) C with phi = C @ theta (see the module docstring); n = robot.n_sections."""
    psi = [plane_angle_deg(s.plane) for s in robot.sections]
    n = len(psi)
    return np.array([[_cos_deg(psi[k] - psi[j]) if j <= k else 0.0 for j in range(n)] for k in range(n)])


def is_uncoupled(robot: Robot) -> bool:
    """Whether each servo drives its section alone (C is the identity: the paper's robot)."""
    return bool(np.array_equal(coupling_matrix(robot), np.eye(robot.n_sections)))


def wheel_bends(robot: Robot, theta_rad) -> np.ndarray:
    """(..., n) the wheel bends phi each servo must wind for section bends ``theta_rad`` (..., n),
    rad. An uncoupled robot's bends are returned as they are (no arithmetic, so no round-off)."""
    th = np.asarray(theta_rad, float)
    if is_uncoupled(robot):
        return th
    return th @ coupling_matrix(robot).T


def bends_from_wheel(robot: Robot, phi_rad) -> np.ndarray:
    """(..., n) the section bends theta that wheel bends ``phi_rad`` (..., n) hold, rad (C^-1)."""
    phi = np.asarray(phi_rad, float)
    if is_uncoupled(robot):
        return phi
    return np.linalg.solve(coupling_matrix(robot), phi.reshape(-1, robot.n_sections).T).T.reshape(phi.shape)


def section_ticks(robot: Robot, tick_maps, theta_rad) -> np.ndarray:
    """(K, n) int64 servo ticks for section bends ``theta_rad`` (K, n): each section's map of its
    wheel bend."""
    phi = np.atleast_2d(wheel_bends(robot, theta_rad))
    return np.column_stack([tick_maps[k].to_ticks(phi[:, k]) for k in range(phi.shape[1])])


def held_bends(robot: Robot, tick_maps, ticks) -> np.ndarray:
    """(K, n) the section bends (rad) that servo ticks (K, n) hold."""
    t = np.atleast_2d(np.asarray(ticks))
    phi = np.column_stack([tick_maps[k].to_bend(t[:, k]) for k in range(t.shape[1])])
    return bends_from_wheel(robot, phi)
