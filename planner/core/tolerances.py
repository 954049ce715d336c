"""One tolerance object shared by the code and the tests (like trimesh's ``constants.tol``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Tolerances:
    length_mm: float = 1e-9
    """Geometric identities computed in float64 (closed forms vs FK), mm."""
    angle_rad: float = 1e-9
    """Angles compared in float64, rad."""
    jacobian_rel: float = 1e-5
    """Relative agreement of analytic Jacobians with central finite differences."""
    fd_step: float = 1e-6
    """Finite-difference step for Jacobian checks (rad or mm)."""
    sdf_vs_fcl_mm: float = 0.05
    """Smooth signed-distance model vs exact FCL distance inside the narrow band, mm."""
    certify_step_mm: float = 0.25
    """Largest motion of any body point between two certified configurations, mm."""
    small_angle_rad: float = 1e-4
    """Below this |theta| the arc formulas switch to their Taylor series (no 0/0)."""


tol = Tolerances()
