"""The sweep's lead-in: from the start pose to where the jet goes on, as fast as the limits allow.

Before a trace the footprint must get from where the robot points (the straight pose points at
the ellipse's centre on the bench) to the ellipse; before a points sweep, to the first point.
Nothing should be deposited on the way, so the lead-in is a move with the jet **off** whose only
aim is to be short: a rest-to-rest move in bend space under the servos' bend-rate and
bend-acceleration limits (:class:`planner.problems.sweep.Limits`).

For one section that is the classic trapezoid (or triangle) of a double integrator with bounded
speed and acceleration; both sections start and end at rest, so the pair needs as long as the
slower section, and the other one simply moves more gently over the same time (a rest-to-rest
move admits that: the time-optimal pair is exactly the slower one's time). The knots are the
profile sampled at the sweep's knot spacing, with the bounds tightened by what rounding to
whole ticks can add (as :func:`planner.problems.sweep_nlp.tightened_bounds` does for the NLPs),
then rounded; a last knot repeats the end pose so that the jet-on part starts from rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError
from planner.model.actuation import TickMap
from planner.model.robot import Robot
from planner.model.tendon_coupling import held_bends, section_ticks
from planner.problems.sweep import Limits, limit_violations


@dataclass(frozen=True)
class LeadIn:
    """The jet-off lead-in: ``t_s (L,)`` from 0 at equal steps, ``theta_rad (L, 2)`` held bends
    (whole ticks), ``ticks (L, 2)``, ``theta_continuous_rad (L, 2)`` before rounding. The last knot
    repeats the end pose (at rest there); the jet-on part starts at that pose one step later."""

    t_s: np.ndarray
    theta_rad: np.ndarray
    ticks: np.ndarray
    theta_continuous_rad: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def end_theta_rad(self) -> tuple[float, float]:
        """The held bends the jet-on part starts from, rad."""
        return float(self.theta_rad[-1, 0]), float(self.theta_rad[-1, 1])


def rest_to_rest_s(distance: float, rate: float, accel: float) -> float:
    """Shortest time (s) to move ``distance`` (>= 0) from rest to rest with |speed| <= ``rate`` and
    |acceleration| <= ``accel``: a trapezoid, or a triangle when the move is too short to reach
    ``rate``."""
    if distance <= 0:
        return 0.0
    if distance <= rate * rate / accel:  # never reaches the top speed
        return 2.0 * math.sqrt(distance / accel)
    return distance / rate + rate / accel


def rest_to_rest_position(distance: float, duration: float, accel: float, t) -> np.ndarray:
    """Position (same unit as ``distance``) at times ``t`` of the rest-to-rest move over exactly
    ``duration`` s (>= the shortest) with full ``accel`` ramps and the cruise speed that makes it
    last that long: v = (a T - sqrt(a^2 T^2 - 4 a D)) / 2."""
    t = np.clip(np.asarray(t, float), 0.0, duration)
    if distance <= 0 or duration <= 0:
        return np.zeros_like(t)
    disc = max(0.0, accel * accel * duration * duration - 4.0 * accel * distance)
    v = 0.5 * (accel * duration - math.sqrt(disc))
    ta = v / accel
    return np.where(t < ta, 0.5 * accel * t * t,
                    np.where(t > duration - ta, distance - 0.5 * accel * (duration - t) ** 2,
                             0.5 * accel * ta * ta + v * (t - ta)))


def plan_lead_in(start_rad, end_rad, limits: Limits, tick_maps: tuple[TickMap, TickMap],
                 dt_s: float, robot: Robot | None = None) -> LeadIn | None:
    """The time-optimal jet-off move from the bends ``start_rad (2,)`` (at rest) to ``end_rad (2,)``
    on knots ``dt_s`` apart; None when the two poses hold the same ticks (nothing to move).

    Each section's limits are tightened by one tick of rounding on a step and two on a second
    difference, so the rounded knots keep the limits (the caller checks them again). ``robot``:
    whose tendon coupling the ticks follow (None: each servo alone)."""
    start, end = np.asarray(start_rad, float), np.asarray(end_rad, float)
    ticks_start, ticks_end = _ticks(robot, tick_maps, start[None])[0], _ticks(robot, tick_maps, end[None])[0]
    if np.array_equal(ticks_start, ticks_end):
        return None
    q = 1.01 * np.asarray(limits.bend_per_tick_rad)
    rate = limits.rate_rad_s - q / dt_s
    accel = limits.accel_rad_s2 - 2.0 * q / dt_s**2
    if np.any(rate <= 0) or np.any(accel <= 0):
        raise ConfigError(f"knot spacing {dt_s:.4f} s is too short for whole ticks to keep the servo limits on the "
                          "lead-in; raise --knot-dt-s")
    dist = np.abs(end - start)
    t_min = max(rest_to_rest_s(d, r, a) for d, r, a in zip(dist, rate, accel, strict=True))
    steps = max(1, math.ceil(t_min / dt_s - 1e-9))
    t = np.arange(steps + 2) * dt_s  # the move, then one more knot at rest on the end pose
    T = steps * dt_s
    cont = np.column_stack([start[i] + np.sign(end[i] - start[i]) * rest_to_rest_position(dist[i], T, accel[i], t)
                            for i in range(2)])
    cont[-2:] = end  # land exactly (the profile ends there; this removes float round-off)
    ticks = _ticks(robot, tick_maps, cont)
    held = np.column_stack([tick_maps[i].to_bend(ticks[:, i]) for i in range(2)]) if robot is None \
        else held_bends(robot, tick_maps, ticks)
    return LeadIn(t, held, ticks, cont)


def _ticks(robot: Robot | None, tick_maps, theta_rad) -> np.ndarray:
    """(K, 2) ticks of bends (K, 2): through ``robot``'s tendon coupling, or each servo alone (None)."""
    if robot is None:
        return np.column_stack([tick_maps[i].to_ticks(theta_rad[:, i]) for i in range(2)])
    return section_ticks(robot, tick_maps, theta_rad)



def join_lead_in(settings, lead: LeadIn | None, main, limits: Limits, footprint_of):
    """The whole sweep: ``lead`` (jet off) then ``main`` (the SweepResult of the jet-on part,
    starting at rest on the lead-in's end pose, at the same knot spacing). ``settings`` are the
    sweep's own (from the lead-in's start pose); ``footprint_of(theta (N, 2)) -> (N, 2) mm`` maps
    bends to footprints on the target plane. The limits are checked again on the joined knots;
    the deposit and its metrics stay the jet-on part's; duration, knots and the bend rate become
    the whole motion's, and ``lead_in_s``, ``lead_in_knots``, ``jet_on_s`` are added."""
    if lead is None:
        main.metrics.update(lead_in_s=0.0, lead_in_knots=0, jet_on_s=main.metrics["duration_s"])
        return main
    n = len(lead.t_s) - 1  # the lead-in's last knot is the jet-on part's first pose
    dt = float(main.t_s[1] - main.t_s[0])
    if abs(float(lead.t_s[1] - lead.t_s[0]) - dt) > 1e-12:
        raise ValueError("the lead-in and the jet-on part must share their knot spacing")
    t = np.concatenate([lead.t_s[:n], lead.t_s[n] + main.t_s])
    theta = np.vstack([lead.theta_rad[:n], main.theta_rad])
    ref = None if main.reference_mm is None else np.vstack([np.full((n, 2), np.nan), main.reference_mm])
    metrics = dict(main.metrics)
    metrics.update(duration_s=float(t[-1]), knots=int(len(t)),
                   max_bend_rate_deg_s=math.degrees(np.abs(np.diff(theta, axis=0)).max() / dt),
                   lead_in_s=float(t[n]), lead_in_knots=int(n), jet_on_s=float(main.t_s[-1]))
    return type(main)(
        settings, t, theta, np.vstack([lead.ticks[:n], main.ticks]),
        np.vstack([footprint_of(lead.theta_rad[:n]), main.footprint_mm]), ref,
        np.vstack([lead.theta_continuous_rad[:n], main.theta_continuous_rad]), main.grid, main.density_g_m2,
        metrics, main.solver, limit_violations(t, theta, limits, settings.start_theta_rad), main.limits,
        jet=np.concatenate([np.zeros(n, bool), main.jet]), lead_in_knots=int(n))
