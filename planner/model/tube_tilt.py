"""The rigid tube's tilt about the entry point, in numbers (numpy only: the executor reads it).

The tube may pivot about the entry origin (``planner.model.kinematics.tilt_rotation``:
``rot_x(tilt_x_rad) @ rot_y(tilt_y_rad)``, then pushed along its own z and rolled about it). The
tilt is constant over a plan: the rig has no tilt actuator, the operator sets it by hand before
pushing. In a plan file it is the pair of knot columns ``tilt_x_rad``/``tilt_y_rad`` of every
segment (absent: 0, the tube on the entry axis, as in plans written without a tilt),
and the phantom block's ``tube_tilt_limit_rad`` records how far the planner was allowed to tilt.

- :data:`MAX_TUBE_TILT_DEG`: the most any plan may tilt the tube (what the robot allows);
- :func:`tilt_angle_rad`: the angle between the tilted tube and the entry axis;
- :func:`tilt_from_axis`: the tilt that points the tube along a direction of the entry frame;
- :func:`segment_tilt` / :func:`plan_tilt`: the tilt a plan's segment (or the whole plan) holds.
"""

from __future__ import annotations

import math

import numpy as np

from planner.plan import TILT_COLUMNS

MAX_TUBE_TILT_DEG = 30.0
"""The most the rigid tube may pivot about the entry point, deg. The tube is held at the entry by
a pivot mount and pushed along its own axis; the planner's model of that (a rotation about the
entry origin, the whole tube certified against the wall, the entry plane where the anatomy
begins) is a small-tilt one, and no option may ask for more than this."""


def tilt_angle_rad(tilt_x_rad, tilt_y_rad):
    """Angle (rad) between the tilted tube and the entry axis: acos(cos tx cos ty), the z-z entry
    of ``rot_x(tx) @ rot_y(ty)``. Numbers or arrays."""
    c = np.cos(tilt_x_rad) * np.cos(tilt_y_rad)
    return np.arccos(np.clip(c, -1.0, 1.0))


def tilt_from_axis(axis_entry) -> tuple[float, float]:
    """(tilt_x_rad, tilt_y_rad) whose tube points along ``axis_entry`` (3,) (entry frame, any
    length, z > 0): the inverse of the z column (sin ty, -sin tx cos ty, cos tx cos ty)."""
    a = np.asarray(axis_entry, float)
    a = a / np.linalg.norm(a)
    return float(math.atan2(-a[1], a[2])), float(math.asin(float(np.clip(a[0], -1.0, 1.0))))


def segment_tilt(knots: dict) -> tuple[float, float]:
    """(tilt_x_rad, tilt_y_rad) at the first knot of a segment's knot table (0, 0 without the columns)."""
    return tuple(float(np.asarray(knots[c], float).ravel()[0]) if c in knots and len(knots[c]) else 0.0
                 for c in TILT_COLUMNS)


def plan_tilt(plan) -> tuple[float, float]:
    """The tilt of a plan (its first segment's); (0, 0) for a plan on the entry axis."""
    return segment_tilt(plan.segments[0].knots) if plan.segments else (0.0, 0.0)


def plan_tilt_limit_rad(plan) -> float:
    """How far the plan's planner was allowed to tilt the tube (its phantom block's
    ``tube_tilt_limit_rad``), rad; 0 when the plan does not say (the tube on the entry axis)."""
    block = plan.phantom or {}
    v = block.get("tube_tilt_limit_rad", 0.0)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else math.nan


_WORDS = {"LPS": (("the patient's left", "the patient's right"), ("posterior", "anterior"), ("superior", "inferior")),
          "RAS": (("the patient's right", "the patient's left"), ("anterior", "posterior"), ("superior", "inferior"))}
"""Per patient frame, the words for +/- each phantom axis."""


def tilt_direction(plan) -> tuple[float, np.ndarray | None]:
    """(angle_rad, towards (3,) unit or None): how far the plan's tube leans from the entry axis and
    the direction (phantom frame, across the entry axis) its inner end leans towards, from the
    recorded poses (the insertion's ``base2phantom`` z axis against the phantom block's entry axis).
    (0, None) for a plan on the entry axis."""
    tilt = plan_tilt(plan)
    ins = plan.segment("insertion") if hasattr(plan, "segment") else None
    if not any(tilt) or ins is None or not plan.phantom or "entry2phantom" not in plan.phantom:
        return 0.0, None
    a0 = np.asarray(plan.phantom["entry2phantom"], float).reshape(4, 4)[:3, 2]
    a = np.asarray(ins.knots["base2phantom"], float).reshape(-1, 4, 4)[0][:3, 2]
    across = a - (a @ a0) * a0
    n = float(np.linalg.norm(across))
    return float(tilt_angle_rad(*tilt)), (across / n if n > 1e-12 else None)


def tilt_instruction(plan) -> str:
    """What the operator must do to the tube before pushing, in words: 'tilt the tube 4.2° about
    the entry point, its inner end towards the patient's right and anterior (phantom direction
    -0.87, -0.50, +0.00)'; or 'keep the tube on the entry axis (no tilt)'."""
    angle, towards = tilt_direction(plan)
    if towards is None:
        return "keep the tube on the entry axis (no tilt)"
    frame = str((plan.phantom or {}).get("frame", "")).upper()
    words = _WORDS.get(frame)
    named = ""
    if words is not None:
        parts = [words[i][0 if towards[i] > 0 else 1] for i in np.argsort(-np.abs(towards)) if abs(towards[i]) > 0.38]
        named = " towards " + " and ".join(parts)
    vec = ", ".join(f"{c:+.2f}" for c in towards)
    where = f"{named} (phantom direction {vec})" if named else f" towards the phantom direction ({vec})"
    return f"tilt the tube {math.degrees(angle):.1f}° about the entry point, its inner end{where}"
