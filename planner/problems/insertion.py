"""The insertion problem, stated: the bend sequence that carries the robot through the airway to a target.

What is asked (stated in CasADi; the NLP solver is chosen in :mod:`planner.problems.solver`):

- The rigid tube is pushed along its axis (the paper pushes it by hand), so the plan is
  indexed by depth: K knots at depths d_k from a start depth (robot outside) to a final depth
  ``d_end`` chosen first by the final-pose problem. The tube's roll about its axis is one variable
  for the whole insertion (set once before pushing; it can be fixed instead).
- With ``max_tilt_rad > 0`` the tube may pivot about the entry point: its tilt (tilt_x, tilt_y,
  ``planner.model.kinematics.tilt_rotation``) is two more variables for the whole insertion,
  like the roll, within ``max_tilt_rad`` of the entry axis, and the straight tube from the entry
  to the base must clear the wall by the margin too (:mod:`planner.problems.insertion_tube`).
  With ``max_tilt_rad = 0`` (the default) the problem is the untilted one, unchanged.
- At every knot the section bends (theta1_k, theta2_k, and theta3_k for a 3-section robot) are
  free within the bend limits, change by at most ``max_bend_change_deg_per_mm`` per mm of
  insertion, and keep every body sample at least ``margin_mm`` from the wall (smooth B-spline
  SDF of the lumen; FCL certifies afterwards).
- At the last knot the needle tip is within ``tip_tolerance_mm`` of the target.
- Objective: a squared hinge below a comfortable clearance, smooth bends (first and second
  differences), a little tendon effort, and the needle pointing along the target direction.

The optimiser sees a subsampled body; the verdict is always FCL's, on the dense 1 mm plan
(``planner.world.clearance.certify``). If certification fails the margin is raised and the problem solved again.

Where the parts live (statement, method, result kept apart):

- here: :class:`InsertionSettings`, :class:`Scene` (what the problem needs of a phantom: a distance
  function, no mesh), :class:`InsertionTarget`, and :func:`check_route_width`;
- :mod:`planner.problems.insertion_nlp`: the transcription, :class:`~planner.problems.insertion_nlp.InsertionNLP`
  (knots, variables, constraints, objective; built once, solved many times);
- :mod:`planner.problems.insertion_final_pose`: the small last-knot problem that warm-starts it and
  says why a target cannot be reached;
- :mod:`planner.problems.insertion_solution`: the result, :class:`~planner.problems.insertion_solution.InsertionSolution`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError, InfeasibleError
from planner.model.robot import Robot
from planner.model.tube_tilt import MAX_TUBE_TILT_DEG


@dataclass(frozen=True)
class InsertionSettings:
    """Settings of the insertion problem. mm, rad, s."""

    margin_mm: float = 0.3
    """Hard lower bound on the clearance of every body part (optimiser and certificate)."""
    comfort_mm: float = 1.5
    """Clearance below which the objective starts to push the body away from the wall."""
    knots: int = 24
    """Optimiser knots along the insertion (the plan file is resampled every ``plan_step_mm``)."""
    plan_step_mm: float = 1.0
    """Depth step of the plan file's knots."""
    tip_tolerance_mm: float = 1.0
    """Largest distance of the final needle tip from the target."""
    max_bend_change_deg_per_mm: float = 4.0
    """Largest change of either bend per mm of insertion."""
    insertion_speed_mm_s: float = 2.0
    """Nominal pushing speed, used for the plan's time stamps."""
    body_spacing_mm: float = 4.0
    """Spacing of the body samples the optimiser sees (the certificate uses the exact capsules)."""
    fixed_roll_rad: float | None = None
    """Fix the tube's roll to this value (rad); None lets the optimiser choose it."""
    start_clearance_mm: float = 1.0
    """The first knot puts the needle tip this far behind the entry plane (robot outside)."""
    w_clearance: float = 10.0
    """Weight of the squared clearance hinge below ``comfort_mm`` (mm^-2, averaged over the knots)."""
    w_smooth1: float = 20.0
    """Weight of the squared first differences of the bends between knots (rad^-2)."""
    w_smooth2: float = 200.0
    """Weight of the squared second differences of the bends between knots (rad^-2)."""
    w_effort: float = 0.05
    """Weight of the squared bends, a little tendon effort (rad^-2, averaged over the knots)."""
    w_direction: float = 2.0
    """Weight of 1 - cos(angle between the final needle direction and the target direction)."""
    max_iter: int = 400
    """The NLP solver's iteration limit of the full insertion problem."""
    certify_retries: int = 3
    """How often the margin is raised and the problem re-solved after a failed certificate."""
    max_tilt_rad: float = 0.0
    """How far the rigid tube may pivot about the entry point, rad (the angle between its axis and
    the entry axis); 0 keeps it on the entry axis (the problem without tilt variables)."""
    w_tilt: float = 2.0
    """Weight of the squared tilt angles (rad^-2): the tilt is set by hand, so none where none helps."""

    def __post_init__(self):
        checks = {
            "margin_mm": (self.margin_mm, 0.0, 10.0),
            "comfort_mm": (self.comfort_mm, self.margin_mm, 50.0),
            "knots": (self.knots, 4, 2000),
            "plan_step_mm": (self.plan_step_mm, 0.05, 20.0),
            "tip_tolerance_mm": (self.tip_tolerance_mm, 0.01, 50.0),
            "max_bend_change_deg_per_mm": (self.max_bend_change_deg_per_mm, 0.01, 90.0),
            "insertion_speed_mm_s": (self.insertion_speed_mm_s, 0.01, 100.0),
            "body_spacing_mm": (self.body_spacing_mm, 0.2, 20.0),
            "max_tilt_rad": (self.max_tilt_rad, 0.0, math.radians(MAX_TUBE_TILT_DEG) + 1e-12),
        }
        for name, (v, lo, hi) in checks.items():
            if not (lo <= v <= hi):
                raise ConfigError(f"insertion setting {name} = {v!r} is outside [{lo}, {hi}]")


@dataclass(frozen=True)
class Scene:
    """What the insertion problem needs of a phantom, in the phantom frame (mm).

    ``clearance_fn`` is the signed distance to the lumen wall, positive inside: an object with
    ``evaluate(points (M, 3)) -> (value (M,), gradient (M, 3), Hessian (M, 3, 3))`` (a
    :class:`~planner.problems.taylor_nlp.LocalSDF`, e.g. the B-spline SDF of
    :mod:`planner.world.clearance.sdf`), or a CasADi Function p (3, 1) -> (1, 1) with an SX form (a
    closed-form lumen). ``route_points_mm`` (P, 3) and ``route_radius_mm`` (P,) are the airway
    centreline from the entry to the target (warm start and diagnosis).
    """

    entry2phantom: np.ndarray
    """(4, 4) pose of the entry frame (origin at the entry, z along the inward axis) in the phantom."""
    clearance_fn: object
    route_points_mm: np.ndarray
    route_radius_mm: np.ndarray
    tube_free_depth_mm: float = math.inf
    """Deepest base depth at which the straight rigid tube still clears the wall by the margin (on
    the entry axis; with a tilt allowed, the deepest of any tilt within the limit)."""
    tube_tilt_rad: tuple = (0.0, 0.0)
    """(tilt_x_rad, tilt_y_rad) of the tube that goes deepest (the one ``tube_free_depth_mm`` is
    measured along; (0, 0) without tilt): a start of the tilted final-pose problem."""

    @property
    def entry_origin(self) -> np.ndarray:
        """(3,) the entry point, phantom frame, mm."""
        return self.entry2phantom[:3, 3]

    @property
    def entry_axis(self) -> np.ndarray:
        """(3,) the unit inward entry axis (the rigid tube's direction), phantom frame."""
        return self.entry2phantom[:3, 2]


@dataclass(frozen=True)
class InsertionTarget:
    """Where the needle tip must end (phantom frame)."""

    name: str
    """The target's name, as the messages and the plan give it."""
    point_mm: np.ndarray
    """(3,) the point the needle tip must reach, phantom frame, mm."""
    direction: np.ndarray
    """(3,) unit vector the needle should point along at the end (the branch direction)."""


def wrap_angle(a: float) -> float:
    """``a`` rad as the same angle in (-pi, pi]; an angle already there is returned as it is (the
    wrap's rounding, 1e-16, would move a sweep's figures: the sweep is that sensitive)."""
    return a if -math.pi < a <= math.pi else math.pi - (math.pi - a) % (2 * math.pi)


ENTRY_SKIP_MM = 5.0
"""Route points this close to the entry lie on the cap's rim, not in the lumen: not checked for width."""


def check_route_width(scene: Scene, robot: Robot, margin_mm: float) -> None:
    """Refuse when the centreline to the target is narrower than the robot anywhere past the
    entry cap's rim (InfeasibleError 'lumen_narrow' naming the first narrow point)."""
    pts, rad = scene.route_points_mm, scene.route_radius_mm
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    bad = np.nonzero((s > ENTRY_SKIP_MM) & (rad < robot.radius_mm + margin_mm))[0]
    if len(bad):
        p, r = pts[bad[0]], float(rad[bad[0]])
        raise InfeasibleError(
            f"the lumen is narrower than the robot at [{p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}] mm "
            f"(radius {r:.2f} mm < robot radius {robot.radius_mm:.2f} mm + margin {margin_mm:.2f} mm)",
            reason="lumen_narrow", point_mm=p.tolist(), radius_mm=r,
        )
