"""How far the bending sections can turn the needle away from the rigid tube's axis.

Section i bends by theta_i (rad, within its limit) towards the direction ``psi_i`` of its plane in
its own base frame (:func:`planner.model.robot.plane_angle_deg`): a rotation by theta_i about
``z x u_i`` with ``u_i = (sin psi_i, cos psi_i, 0)``. The needle's direction in the base frame is the
product of those rotations applied to +z; the straight pieces between sections do not turn it.

For two sections whose planes are ``psi`` apart, ``cos(turn) = cos t1 cos t2 - sin t1 sin t2 cos psi``,
so the largest turn is ``acos(cos l1 cos l2 - sin l1 sin l2 |cos psi|)``: ``l1 + l2`` in one plane,
``acos(cos l1 cos l2)`` in perpendicular planes. Any section count is handled on a grid of bends
(every limit included), which attains the closed form for two.
"""

from __future__ import annotations

import math

import numpy as np

from planner.model.robot import Robot, plane_angle_deg

GRID_POINTS = 25
"""Bends per section on the search grid (odd: 0 and both limits are on it)."""


def _rotations(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(T, 3, 3) rotations by ``theta`` (T,) rad about the unit ``axis`` (3,) (Rodrigues)."""
    K = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def max_needle_turn_rad(robot: Robot, limits_rad=None, points: int = GRID_POINTS) -> float:
    """Largest angle, rad in [0, pi], between the needle and the tube's axis (+z of the base frame)
    over every bend within ``limits_rad`` (n,) (default the robot's bend limits; module docstring)."""
    limits = robot.bend_limits_rad if limits_rad is None else limits_rad
    per_section = []
    for sec, limit in zip(robot.sections, limits, strict=True):
        psi = math.radians(plane_angle_deg(sec.plane))
        u = np.array([math.sin(psi), math.cos(psi), 0.0])
        per_section.append(_rotations(np.cross([0.0, 0.0, 1.0], u), np.linspace(-limit, limit, points)))
    directions = np.array([0.0, 0.0, 1.0])[None, :]
    for R in reversed(per_section):  # R_1 (R_2 (... z)): apply the distal section first
        directions = np.einsum("tij,mj->tmi", R, directions).reshape(-1, 3)
    return float(math.acos(float(np.clip(directions[:, 2].min(), -1.0, 1.0))))


def two_section_turn_rad(limit1_rad: float, limit2_rad: float, plane_offset_rad: float) -> float:
    """The closed form of the module docstring for two sections, rad."""
    c = math.cos(limit1_rad) * math.cos(limit2_rad) - math.sin(limit1_rad) * math.sin(limit2_rad) * abs(
        math.cos(plane_offset_rad))
    return math.acos(max(-1.0, min(1.0, c)))

