"""benchmarks.bench_search: its summary counts what the rows say, and its robot is the design answer."""

from __future__ import annotations

import math

import pytest

from benchmarks.bench_search import design_robot, summarise


def _row(answer, espin_s, rrt_ok, rrt_s):
    return {"espin": {"answer": answer, "time_s": espin_s}, "rrt": {"ok": rrt_ok, "time_s": rrt_s}}


def test_the_summary_counts_answers_where_the_optimiser_failed():
    rows = [_row("planned", 0.2, True, 4.0), _row("proof", 1.0, False, 10.0), _row("tight", 30.0, False, 10.0),
            _row("searched", 5.0, True, 6.0), _row("other", 0.5, False, 10.0)]
    s = summarise(rows)
    assert s["targets"] == 5 and s["nlp_failed"] == 4
    assert s["espin_answers"] == {"planned": 1, "searched": 1, "proof": 1, "tight": 1, "other": 1}
    assert s["nlp_failed_espin_actionable"] == 2  # the proof and the searched path
    assert s["nlp_failed_rrt_found"] == 1 and s["rrt_found_all"] == 2 and s["espin_reached_all"] == 2
    assert s["nlp_failed_espin_time_s_median"] == pytest.approx((1.0 + 5.0) / 2)
    # the ratios 0.1, 3, 5/6 and 0.05 of the four failed rows: their median
    assert s["nlp_failed_espin_over_rrt_time_median"] == pytest.approx((0.1 + 5 / 6) / 2)


def test_the_benchmarked_robot_is_two_coplanar_sixty_degree_sections():
    robot = design_robot()
    assert robot.n_sections == 2 and robot.section_plane_offset_rad == 0.0
    assert [math.degrees(b) for b in robot.bend_limits_rad] == pytest.approx([60.0, 60.0])
    assert robot.radius_mm == pytest.approx(2.0)
