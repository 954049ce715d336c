"""The paper's bench experiment as a plan: the robot held straight in a fixture, the jet swept over
a target ellipse on a sheet ``standoff_mm`` ahead, no phantom. Nothing can collide, so the
certificate is the check of every servo limit on the whole-tick knots the plan carries.
"""

from __future__ import annotations

from planner.core.errors import InfeasibleError
from planner.model.robot import Robot
from planner.model.tendon_coupling import held_bends
from planner.plan import Plan, robot_block, seal
from planner.planning.assemble import sweep_segment
from planner.problems.sweep import SweepSettings, limit_violations
from planner.problems.sweep_problem import SweepProblem
from planner.problems.sweep_result import SweepResult

BENCH_CHECKER = "bench-limits"
"""The certificate's checker of a bench plan: servo limits only (there is no wall)."""


def bench_certificate(problem: SweepProblem, result: SweepResult) -> dict:
    """Check every limit again on the held (whole-tick) knots; certificate or InfeasibleError."""
    # Recompute the bends from the integer ticks the plan carries: what the servos will hold.
    held = held_bends(problem.robot, problem.tick_maps, result.ticks)
    bad = limit_violations(result.t_s, held, problem.limits, result.settings.start_theta_rad)
    if bad:
        raise InfeasibleError(f"the rounded sweep breaks a limit ({bad[0]}); lower --speed-mm-s or raise --knot-dt-s",
                              reason="limits")
    return {"ok": True, "checker": BENCH_CHECKER, "min_clearance_mm": None, "samples": int(len(result.t_s))}


def bench_target(settings: SweepSettings) -> dict:
    """The plan's ``target`` block of a bench sweep: the ellipse, the mode and the deposit model."""
    e = settings.ellipse
    block = {
        "kind": "bench_ellipse", "mode": settings.mode, "a_mm": e.a_mm, "b_mm": e.b_mm,
        "centre_mm": [e.centre_u_mm, e.centre_v_mm], "rotation_rad": e.rotation_rad,
        "loops": settings.loops, "speed_mm_s": settings.speed_mm_s,
        "cone_half_angle_rad": settings.deposition.cone_half_angle_rad,
        "mass_rate_g_s": settings.deposition.mass_rate_g_s,
    }
    if settings.mode == "points":
        block.update(points_mm=[list(p) for p in settings.points_mm], dwell_s=settings.dwell_s)
    return block


def bench_plan(robot: Robot, problem: SweepProblem, result: SweepResult) -> Plan:
    """The espin.plan/1 Plan of a solved bench sweep (certified by :func:`bench_certificate`;
    raises before anything is written if a limit breaks)."""
    s = result.settings
    return seal(Plan(
        robot=robot_block(robot), target=bench_target(s), segments=[sweep_segment(result)],
        certificate=bench_certificate(problem, result), metrics=dict(result.metrics),
        solver=dict(result.solver), bench={"standoff_mm": s.standoff_mm},
        calibration={"section1": problem.tick_maps[0].to_dict(), "section2": problem.tick_maps[1].to_dict()},
    ))


def plan_bench(robot: Robot, settings: SweepSettings, problem: SweepProblem | None = None) -> tuple[Plan, SweepResult]:
    """Solve the bench sweep ``settings`` for ``robot`` (``problem``: one built with a rig's tick
    maps and bend-rate cap; default the nominal maps). Returns (plan, result)."""
    problem = problem or SweepProblem(robot)
    result = problem.solve(settings)
    return bench_plan(robot, problem, result), result
