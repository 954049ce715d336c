"""Forward kinematics against closed forms and invariants."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from conftest import rng
from hypothesis import given, settings
from hypothesis import strategies as st

from planner.core.tolerances import tol
from planner.model.kinematics import base2entry, entry_frame, kinematics_for
from planner.model.robot import load_robot


def test_straight_robot_tip_on_z(robot, kin):
    p, d = kin.tip(0.0, 0.0)
    np.testing.assert_allclose(p, [0, 0, robot.total_length_mm], atol=tol.length_mm)
    np.testing.assert_allclose(d, [0, 0, 1], atol=tol.angle_rad)


@pytest.mark.parametrize("theta_deg", [-30.0, -7.5, 0.003, 12.0, 30.0])
def test_section1_alone_is_the_closed_form_arc(robot, kin, theta_deg):
    th = math.radians(theta_deg)
    b, l1 = robot.base_length_mm, robot.sections[0].arc_length_mm
    rest = robot.connector_length_mm + robot.sections[1].arc_length_mm + robot.needle_length_mm
    # Arc of length l1 bent by th in the y-z plane, then a straight piece along the bent axis.
    R = l1 / th
    arc_end = np.array([0.0, R * (1 - math.cos(th)), b + R * math.sin(th)])
    axis = np.array([0.0, math.sin(th), math.cos(th)])
    p, d = kin.tip(th, 0.0)
    np.testing.assert_allclose(p, arc_end + rest * axis, atol=1e-7)
    np.testing.assert_allclose(d, axis, atol=1e-9)


@pytest.mark.parametrize("theta_deg", [-30.0, 20.0])
def test_section2_alone_bends_towards_x(robot, kin, theta_deg):
    th = math.radians(theta_deg)
    l2, n = robot.sections[1].arc_length_mm, robot.needle_length_mm
    z0 = robot.base_length_mm + robot.sections[0].arc_length_mm + robot.connector_length_mm
    R = l2 / th
    expect = np.array([R * (1 - math.cos(th)), 0.0, z0 + R * math.sin(th)]) + n * np.array([math.sin(th), 0, math.cos(th)])
    p, _ = kin.tip(0.0, th)
    np.testing.assert_allclose(p, expect, atol=1e-7)


def test_small_angle_branch_is_continuous(kin):
    # The Taylor switch at tol.small_angle_rad must not show as a jump.
    e = tol.small_angle_rad
    a, _ = kin.tip(e * (1 - 1e-9), -e * (1 - 1e-9))
    b, _ = kin.tip(e * (1 + 1e-9), -e * (1 + 1e-9))
    # Moving by 2e-13 rad moves the tip by ~1e-11 mm; a branch mismatch would show far above that.
    assert np.linalg.norm(a - b) < 1e-10


@settings(max_examples=60, deadline=None)
@given(t1=st.floats(-0.5236, 0.5236), t2=st.floats(-0.5236, 0.5236))
def test_centreline_length_is_constant(t1, t2):
    robot = load_robot()
    kin = kinematics_for(robot)
    assert kin.centreline_length_mm(t1, t2, samples=2001) == pytest.approx(robot.total_length_mm, abs=1e-3)


def test_bending_planes_are_perpendicular(kin):
    # Section 1 moves the tip in y only, section 2 in x only (from straight): planes are perpendicular.
    p1, _ = kin.tip(0.3, 0.0)
    p2, _ = kin.tip(0.0, 0.3)
    assert abs(p1[0]) < 1e-12 and p1[1] > 0
    assert abs(p2[1]) < 1e-12 and p2[0] > 0
    J, _ = kin.tip_jac_fn([1e-3, 1e-3])
    J = np.asarray(J)
    assert abs(J[:2, 0] @ J[:2, 1]) < 1e-6 * np.linalg.norm(J[:2, 0]) * np.linalg.norm(J[:2, 1])


def test_jacobians_equal_finite_differences(kin):
    g = rng(1)
    h = tol.fd_step
    for _ in range(10):
        th = g.uniform(-0.5, 0.5, 2)
        Jp, Jd = (np.asarray(m) for m in kin.tip_jac_fn(th))
        Jb = np.asarray(kin.body_jac_fn(th))
        for i in range(2):
            e = np.zeros(2)
            e[i] = h
            pp, dp = kin.tip(*(th + e))
            pm, dm = kin.tip(*(th - e))
            np.testing.assert_allclose(Jp[:, i], (pp - pm) / (2 * h), rtol=tol.jacobian_rel, atol=1e-6)
            np.testing.assert_allclose(Jd[:, i], (dp - dm) / (2 * h), rtol=tol.jacobian_rel, atol=1e-8)
            fb = (kin.body_points(*(th + e)) - kin.body_points(*(th - e))) / (2 * h)
            np.testing.assert_allclose(Jb[:, i], fb.reshape(-1),
                                       rtol=tol.jacobian_rel, atol=1e-6)


def test_segment_frames_are_rigid_and_consecutive(robot, kin):
    F = kin.segment_frames(0.4, -0.3)
    assert F.shape == (13, 4, 4)
    for T in F:
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(F[0], np.eye(4), atol=1e-12)  # S0 at the base frame
    # Distances between consecutive origins within a section are chords of the joint arcs: <= pitch.
    d = np.linalg.norm(np.diff(F[:, :3, 3], axis=0), axis=1)
    assert np.all(d <= np.diff(robot.segment_arclengths_mm()) + 1e-9)


def test_body_points_start_at_base_and_end_at_tip(kin):
    pts = kin.body_points(0.2, 0.1)
    np.testing.assert_allclose(pts[0], 0.0, atol=1e-12)
    np.testing.assert_allclose(pts[-1], kin.tip(0.2, 0.1)[0], atol=1e-12)
    assert np.all(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= 1.0 + 1e-9)


def test_entry_frame_and_base_pose():
    g = rng(2)
    axis = g.normal(size=3)
    T = entry_frame([1.0, 2.0, 3.0], axis)
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T[:3, 2], axis / np.linalg.norm(axis), atol=1e-12)
    B = np.asarray(base2entry(25.0, 0.7))
    np.testing.assert_allclose(B[:3, 3], [0, 0, 25.0], atol=1e-12)
    np.testing.assert_allclose(B[:3, 2], [0, 0, 1], atol=1e-12)  # roll keeps the axis


def test_cli_fk_json():
    out = subprocess.run([sys.executable, "-m", "planner.cli", "robot", "fk", "--theta1-deg", "20", "--theta2-deg", "-10", "--json"],
                         capture_output=True, text=True, check=True)
    d = json.loads(out.stdout)
    assert len(d["tip_mm"]) == 3 and np.linalg.norm(d["tip_dir"]) == pytest.approx(1.0)
    assert d["centreline_length_mm"] == pytest.approx(72.3, abs=1e-3)
