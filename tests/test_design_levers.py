"""The design levers of robot.toml against closed forms: the angle between the sections' bending
planes (``body.section_plane_offset_deg``), the tube tilt range, and a third bending section."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from planner.batch.design_space import designs, parse_vary
from planner.core.errors import ConfigError
from planner.core.settings_file import read_toml
from planner.model.body import body_model_for
from planner.model.kinematics import kinematics_for
from planner.model.robot import DEFAULT_ROBOT_TOML, load_robot, robot_from_dict
from planner.model.tube_tilt import MAX_TUBE_TILT_DEG
from planner.planning.pipeline import insertion_settings


def shipped_table() -> dict:
    table, _ = read_toml(None, "planner", DEFAULT_ROBOT_TOML)
    return copy.deepcopy(table)


def robot_with(offset_deg: float | None = None, sections: int = 2, drop_planes: bool = True):
    """The shipped robot with the plane offset and the number of sections changed (a third
    section is a copy of the second)."""
    t = shipped_table()
    if offset_deg is not None:
        t["body"]["section_plane_offset_deg"] = offset_deg
    while len(t["sections"]) < sections:
        t["sections"].append({**t["sections"][-1], "name": f"section{len(t['sections']) + 1}"})
    if drop_planes:
        for s in t["sections"][1:]:
            s.pop("plane", None)
    t["body"]["segments"] = 1 + sum(s["joints"] for s in t["sections"])
    return robot_from_dict(t, source="test")


def _axis_angle(axis, angle) -> np.ndarray:
    k = np.asarray(axis, float)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def chain_oracle(robot, theta, psi_deg) -> tuple[np.ndarray, np.ndarray]:
    """Tip (3,) and direction (3,) of base -> arcs (each bending towards psi from +y to +x, in its
    own frame) with connectors between them -> needle, composed with numpy rotations."""
    R, p = np.eye(3), np.array([0.0, 0.0, robot.base_length_mm])
    for k, (sec, th, psi) in enumerate(zip(robot.sections, theta, np.radians(psi_deg), strict=True)):
        if k > 0:
            p = p + R[:, 2] * robot.connector_length_mm
        u = np.array([math.sin(psi), math.cos(psi), 0.0])
        rad = sec.arc_length_mm / th
        p = p + R @ (rad * (1 - math.cos(th)) * u + rad * math.sin(th) * np.array([0.0, 0.0, 1.0]))
        R = R @ _axis_angle(np.cross([0.0, 0.0, 1.0], u), th)
    return p + R[:, 2] * robot.needle_length_mm, R[:, 2]


# ---- the angle between the bending planes ------------------------------------------------------
def test_default_offset_is_the_paper_and_leaves_the_robot_as_it_was(robot):
    assert robot.section_plane_offset_rad == math.pi / 2
    assert [s.plane for s in robot.sections] == ["yz", "xz"]
    assert "section_plane_offset_rad" not in robot.to_dict()  # the hash of every existing plan holds
    same = robot_with(90.0)
    assert same.sha256 == robot.sha256 and [s.plane for s in same.sections] == ["yz", "xz"]


def test_offset_zero_bends_both_sections_in_one_plane_closed_form():
    robot = robot_with(0.0)
    assert [s.plane for s in robot.sections] == ["yz", "yz"]
    kin = kinematics_for(robot)
    b, l1, c, l2, n = (robot.base_length_mm, robot.sections[0].arc_length_mm, robot.connector_length_mm,
                       robot.sections[1].arc_length_mm, robot.needle_length_mm)
    for t1, t2 in [(0.4, 0.3), (-0.5, 0.2), (0.52, 0.52)]:
        # two coplanar arcs in the y-z plane: lateral y and axial z of each piece at heading phi
        y = l1 / t1 * (1 - math.cos(t1)) + c * math.sin(t1) + l2 / t2 * (math.cos(t1) - math.cos(t1 + t2)) \
            + n * math.sin(t1 + t2)
        z = b + l1 / t1 * math.sin(t1) + c * math.cos(t1) + l2 / t2 * (math.sin(t1 + t2) - math.sin(t1)) \
            + n * math.cos(t1 + t2)
        p, d = kin.tip(t1, t2)
        np.testing.assert_allclose(p, [0.0, y, z], atol=1e-9)
        np.testing.assert_allclose(d, [0.0, math.sin(t1 + t2), math.cos(t1 + t2)], atol=1e-12)  # bends add


@pytest.mark.parametrize("offset_deg", [90.0, 45.0, 120.0, 180.0])
def test_offset_rotates_section2_plane_closed_form(offset_deg):
    robot = robot_with(offset_deg)
    kin = kinematics_for(robot)
    for t1, t2 in [(0.3, -0.4), (-0.2, 0.5)]:
        p, d = kin.tip(t1, t2)
        q, e = chain_oracle(robot, (t1, t2), (0.0, offset_deg))
        np.testing.assert_allclose(p, q, atol=1e-9)
        np.testing.assert_allclose(d, e, atol=1e-12)
    # from straight, section 2 moves the tip along (sin offset, cos offset) in x-y
    p, _ = kin.tip(0.0, 0.3)
    lateral = p[:2] / np.linalg.norm(p[:2])
    np.testing.assert_allclose(lateral, [math.sin(math.radians(offset_deg)), math.cos(math.radians(offset_deg))],
                               atol=1e-12)
    assert kin.centreline_length_mm(0.4, -0.5, samples=2001) == pytest.approx(robot.total_length_mm, abs=1e-3)


def test_offset_90_is_the_shipped_kinematics_exactly(kin):
    other = kinematics_for(robot_with(90.0))
    for th in [(0.3, -0.4), (0.52, 0.1)]:
        assert np.array_equal(other.tip(*th)[0], kin.tip(*th)[0])
        assert np.array_equal(other.body_points(*th), kin.body_points(*th))


def test_body_points_of_a_coplanar_robot_stay_in_its_plane():
    robot = robot_with(0.0)
    kin = kinematics_for(robot)
    bm = body_model_for(kin)
    E = np.eye(4)
    pts = bm.body_points([20.0, 0.0, 0.45, -0.3], E)
    assert np.abs(pts[:, 0]).max() < 1e-9  # no x anywhere: both sections bend in y-z
    caps = bm.capsules([20.0, 0.0, 0.45, 0.45], E)
    tip, _ = kin.tip(0.45, 0.45)
    body_end = caps.p1_mm[[i for i, part in enumerate(caps.parts) if part == "needle"][0]]
    np.testing.assert_allclose(body_end, tip + [0.0, 0.0, 20.0], atol=1e-9)


@pytest.mark.parametrize("bad", [-10.0, 181.0, float("nan"), "ninety"])
def test_bad_offset_is_a_one_line_error(bad):
    with pytest.raises(ConfigError) as e:
        robot_with(bad)
    assert "section_plane_offset_deg" in str(e.value) and "\n" not in str(e.value)


def test_a_named_plane_that_disagrees_with_the_offset_is_refused():
    with pytest.raises(ConfigError, match="section2.*drop its 'plane' key"):
        robot_with(0.0, drop_planes=False)  # the shipped file names section 2 'xz'
    swapped = shipped_table()  # x-z then y-z: perpendicular too, the offset holds
    swapped["sections"][0]["plane"], swapped["sections"][1]["plane"] = "xz", "yz"
    assert [s.plane for s in robot_from_dict(swapped).sections] == ["xz", "yz"]


def test_design_sweep_varies_the_offset_and_refuses_a_bad_one():
    grid = designs(parse_vary(["section_plane_offset_deg=0,45,90,200"]))
    planes = [[s.plane for s in d.robot.sections] if d.robot else None for d in grid]
    assert planes[:3] == [["yz", "yz"], ["yz", "45deg"], ["yz", "xz"]]
    assert grid[2].robot.sha256 == load_robot().sha256  # 90 is the shipped robot
    assert not grid[3].buildable and "section_plane_offset_deg" in grid[3].refusal


# ---- the tube tilt range ----------------------------------------------------------------------
def test_design_sweep_tilts_the_tube_up_to_20_deg_and_refuses_beyond_the_limit():
    grid = designs(parse_vary(["tube_tilt_deg=0,10,20"]))
    assert [d.tube_tilt_deg for d in grid] == [0.0, 10.0, 20.0] and all(d.buildable for d in grid)
    assert insertion_settings(tube_tilt_deg=20.0).max_tilt_rad == pytest.approx(math.radians(20.0))
    with pytest.raises(ConfigError) as e:
        designs(parse_vary([f"tube_tilt_deg=10,{MAX_TUBE_TILT_DEG + 5:g}"]))
    assert "tube_tilt_deg" in str(e.value) and f"{MAX_TUBE_TILT_DEG:g}" in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(ConfigError, match="--tube-tilt-deg"):
        insertion_settings(tube_tilt_deg=MAX_TUBE_TILT_DEG + 1)


# ---- a third bending section ------------------------------------------------------------------
def planar_chain(robot, theta) -> tuple[float, float, float]:
    """(y, z, heading) of the needle tip of a robot whose sections all bend in the y-z plane:
    base, then each arc (radius L/theta) and the connector after it, then the needle."""
    y, z, h = 0.0, robot.base_length_mm, 0.0
    for k, (sec, t) in enumerate(zip(robot.sections, theta, strict=True)):
        if k > 0:
            y, z = y + robot.connector_length_mm * math.sin(h), z + robot.connector_length_mm * math.cos(h)
        rad = sec.arc_length_mm / t
        y, z, h = y + rad * (math.cos(h) - math.cos(h + t)), z + rad * (math.sin(h + t) - math.sin(h)), h + t
    n = robot.needle_length_mm
    return y + n * math.sin(h), z + n * math.cos(h), h


def test_three_sections_are_a_longer_robot_with_a_third_servo():
    robot = robot_with(None, 3)
    assert robot.n_sections == 3 and [s.plane for s in robot.sections] == ["yz", "xz", "-yz"]
    assert robot.segments == 19 and len(robot.segment_arclengths_mm()) == 19
    two = load_robot()
    extra = robot.connector_length_mm + robot.sections[2].arc_length_mm
    assert robot.total_length_mm == pytest.approx(two.total_length_mm + extra)
    assert robot.segment_arclengths_mm()[:13] == two.segment_arclengths_mm()  # the first 13 origins hold
    assert robot.sha256 != two.sha256


def test_three_coplanar_sections_make_a_planar_arc_chain_closed_form():
    robot = robot_with(0.0, 3)
    kin = kinematics_for(robot)
    for theta in [(0.3, 0.3, 0.3), (0.5, -0.2, 0.4), (-0.1, 0.25, -0.45)]:
        y, z, h = planar_chain(robot, theta)
        p, d = kin.tip(*theta)
        np.testing.assert_allclose(p, [0.0, y, z], atol=1e-9)
        np.testing.assert_allclose(d, [0.0, math.sin(h), math.cos(h)], atol=1e-12)
    assert kin.centreline_length_mm(0.5, -0.2, 0.4, samples=3001) == pytest.approx(robot.total_length_mm, abs=1e-3)


@pytest.mark.parametrize("offset_deg", [90.0, 60.0])
def test_three_sections_at_an_offset_against_rotation_matrices(offset_deg):
    robot = robot_with(offset_deg, 3)
    kin = kinematics_for(robot)
    for theta in [(0.3, -0.4, 0.5), (-0.2, 0.5, -0.35)]:
        p, d = kin.tip(*theta)
        q, e = chain_oracle(robot, theta, (0.0, offset_deg, 2 * offset_deg))
        np.testing.assert_allclose(p, q, atol=1e-9)
        np.testing.assert_allclose(d, e, atol=1e-12)


def test_bending_only_the_third_section_is_one_circular_arc():
    """theta = (0, 0, t): straight up to section 3, which is an arc of radius L3/t in its plane
    (-y at the paper's offset, 180 deg from section 1's), then the straight needle."""
    robot = robot_with(None, 3)
    kin = kinematics_for(robot)
    bm = body_model_for(kin)
    t, depth = 0.45, 12.0
    L3 = robot.sections[2].arc_length_mm
    rad = L3 / t
    z0 = robot.total_length_mm - robot.needle_length_mm - L3  # where section 3 starts
    p, d = kin.tip(0.0, 0.0, t)
    np.testing.assert_allclose(p, [0.0, -(rad * (1 - math.cos(t)) + 3.0 * math.sin(t)),
                                   z0 + rad * math.sin(t) + 3.0 * math.cos(t)], atol=1e-9)
    np.testing.assert_allclose(d, [0.0, -math.sin(t), math.cos(t)], atol=1e-12)
    # the body model's dense points on section 3 lie on that circle (phantom = entry frame here)
    pts = bm.body_points([depth, 0.0, 0.0, 0.0, t], np.eye(4))
    on3 = (kin.body_s_mm > z0) & (kin.body_s_mm < z0 + L3)
    u = kin.body_s_mm[on3] - z0
    expect = np.c_[np.zeros_like(u), -rad * (1 - np.cos(u / rad)), depth + z0 + rad * np.sin(u / rad)]
    np.testing.assert_allclose(pts[on3], expect, atol=1e-9)
    assert on3.sum() >= L3 - 1 and np.abs(pts[kin.body_s_mm <= z0, :2]).max() < 1e-12  # straight before it
    caps = bm.capsules([depth, 0.0, 0.0, 0.0, t], np.eye(4))
    parts = list(caps.parts)
    assert parts.count("S17") == 1 and "S18" not in parts and parts[-2:] == ["needle", "rigid_tube"]
    np.testing.assert_allclose(caps.p1_mm[parts.index("needle")], p + [0.0, 0.0, depth], atol=1e-9)


def test_a_two_section_configuration_is_refused_by_a_three_section_body():
    bm = body_model_for(kinematics_for(robot_with(None, 3)))
    with pytest.raises(ConfigError, match=r"\(K, 5\) = \(depth_mm, roll_rad, theta1_rad, theta2_rad, theta3_rad\)"):
        bm.capsules([10.0, 0.0, 0.1, 0.2], np.eye(4))


@pytest.fixture(scope="module")
def wide_tube():
    from lumens import straight_lumen

    from planner.world.clearance.collision import CollisionModel
    L = straight_lumen(radius_mm=15.0, length_mm=150.0, sections=48, step_mm=5.0)
    return L, CollisionModel(L.wall, L.mesh)


def test_three_section_certificate_in_a_straight_tube_closed_form(wide_tube):
    """Three coplanar bends of one sign, held at depth 10 mm in a centred round tube of radius R:
    the lateral offset grows monotonically to the tip, so the closest point is the body's distal
    end (R - y_end - r) or the needle tip (R - y_tip - r_needle), from the planar chain."""
    from planner.world.clearance.certify import certify_brute_force, certify_motion
    L, cm = wide_tube
    robot = robot_with(0.0, 3)
    kin = kinematics_for(robot)
    theta = (0.08, 0.06, 0.1)
    y_tip, _, h = planar_chain(robot, theta)
    y_end = y_tip - robot.needle_length_mm * math.sin(h)
    expect = min(L.radius_mm - y_end - robot.radius_mm, L.radius_mm - y_tip - robot.needle_diameter_mm / 2)
    Q = np.array([[10.0, 0.0, *theta], [10.0, 0.0, *theta]])
    cert = certify_motion(cm, kin, Q, L.entry2phantom, margin_mm=1.0)
    sagitta = max(s.arc_length_mm / s.joints * abs(t) / s.joints / 8 for s, t in zip(robot.sections, theta, strict=True))
    assert cert.ok and expect - L.facet_mm - sagitta - 1e-9 <= cert.min_clearance_mm <= expect + 1e-9
    assert not certify_motion(cm, kin, Q, L.entry2phantom, margin_mm=expect + 0.01).ok
    # a motion of all five coordinates: branch and bound finds the brute-force minimum
    Q = np.array([[0.0, 0.0, 0.0, 0.0, 0.0], [20.0, 0.4, 0.1, -0.12, 0.15], [25.0, -0.2, -0.1, 0.1, -0.08]])
    cert = certify_motion(cm, kin, Q, L.entry2phantom)
    C, S = certify_brute_force(cm, kin, Q, L.entry2phantom)
    assert S.shape[1] == 5 and cert.samples == len(S) and np.isclose(cert.min_clearance_mm, C.min(), atol=1e-12)


def test_design_sweep_varies_the_section_count():
    grid = designs(parse_vary(["n_sections=2,3"]))
    assert [d.robot.n_sections for d in grid] == [2, 3] and all(d.buildable for d in grid)
    assert grid[0].robot.sha256 == load_robot().sha256  # 2 is the shipped robot
    three = grid[1].robot
    assert [s.plane for s in three.sections] == ["yz", "xz", "-yz"] and three.segments == 19
    assert three.sections[2].joints == three.sections[1].joints
    # with the offset varied too, the third plane follows it; with the bend limit, every section has it
    grid = designs(parse_vary(["n_sections=3", "section_plane_offset_deg=0", "bend_limit_deg=50"]))
    assert [s.plane for s in grid[0].robot.sections] == ["yz", "yz", "yz"]
    assert grid[0].robot.bend_limits_rad == pytest.approx((math.radians(50),) * 3)


def test_both_section_counts_of_a_design_grid_are_plannable():
    from planner.planning.insertion import check_plannable
    for d in designs(parse_vary(["n_sections=2,3"])):
        check_plannable(d.robot)  # raises for a section count the insertion planner does not plan


# ---- a refused design along each new field -------------------------------------------------------
def _one_line(reason: str) -> bool:
    return bool(reason) and "\n" not in reason


def test_a_third_section_the_joint_cannot_bend_is_refused_by_the_joint_equations(tmp_path):
    """A base robot whose third section has 2 joints for +-30 deg: 15 deg a joint. With N = 0.1
    the contour closes at 11.4 deg (planner.model.joint_profile), so the 3-section design is
    refused naming section 3 and the critical N, and the same robot with 2 sections is built."""
    import tomli_w
    t, _ = read_toml(None, "planner", "robot-3section.toml")
    t["sections"][2]["joints"] = 2
    t["body"]["segments"] = 1 + 6 + 6 + 2
    path = tmp_path / "robot.toml"
    path.write_text(tomli_w.dumps(t))
    grid = designs(parse_vary(["n_sections=2,3", "joint.N=0.1"]), path)
    assert grid[0].buildable and grid[0].robot.n_sections == 2
    assert not grid[1].buildable and _one_line(grid[1].refusal)
    assert grid[1].refusal.startswith("section3 needs 15.0° a joint for ±30° over 2 joints, beyond the ±11.4°")
    assert "N >= 0.13" in grid[1].refusal


@pytest.mark.parametrize("vary, words", [
    (["n_sections=4"], "n_sections = 4: a robot has 2 or 3 bending sections"),
    (["n_sections=2.5"], "n_sections = 2.5: a robot has 2 or 3 bending sections"),
    (["section_plane_offset_deg=-5"], "section_plane_offset_deg"),
    (["section_plane_offset_deg=190"], "= 190.0 is outside the allowed range [0.0, 180.0]"),
    (["n_sections=3", "bend_limit_deg=300"], "bend_limit_deg"),
])
def test_each_new_field_has_refused_designs_with_a_one_line_reason(vary, words):
    (d,) = designs(parse_vary(vary))
    assert not d.buildable and _one_line(d.refusal) and words in d.refusal


def test_a_tilt_beyond_the_tubes_range_is_refused_before_any_design_runs():
    over = MAX_TUBE_TILT_DEG + 0.5
    with pytest.raises(ConfigError) as e:
        designs(parse_vary([f"tube_tilt_deg=20,{over:g}"]))
    assert _one_line(str(e.value)) and f"tube_tilt_deg: {over:g} is outside [0, {MAX_TUBE_TILT_DEG:g}]" in str(e.value)


# ---- the tendons of one section run through the sections before it ---------------------------------
def _tendon_length_mm(robot, theta, k: int, samples: int = 401) -> float:
    """Length of section k's pull tendon, from the base to the end of section k: the curve at
    tendon_radius_mm from the centreline in direction psi_k of every frame on the way (from the
    FK's frames, chord-summed)."""
    import casadi as ca

    from planner.model.kinematics import frame_at_arclength
    from planner.model.robot import plane_angle_deg
    end = robot.base_length_mm + sum(s.arc_length_mm for s in robot.sections[:k + 1]) + k * robot.connector_length_mm
    S = np.linspace(0.0, end, samples)
    th = ca.SX.sym("t", robot.n_sections)
    F = ca.Function("f", [th], [ca.horzcat(*[frame_at_arclength(robot, float(s), *[th[i] for i in range(robot.n_sections)])
                                            for s in S])])
    T = np.asarray(F(list(theta))).reshape(4, samples, 4).transpose(1, 0, 2)  # (S, 4, 4)
    psi = math.radians(plane_angle_deg(robot.sections[k].plane))
    offset = robot.tendon_radius_mm * np.array([math.sin(psi), math.cos(psi), 0.0])
    pts = T[:, :3, 3] + T[:, :3, :3] @ offset
    return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())


@pytest.mark.parametrize("offset_deg, sections, C", [
    (90.0, 2, [[1, 0], [0, 1]]),
    (0.0, 2, [[1, 0], [1, 1]]),
    (90.0, 3, [[1, 0, 0], [0, 1, 0], [-1, 0, 1]]),
    (60.0, 3, [[1, 0, 0], [0.5, 1, 0], [-0.5, 0.5, 1]]),
])
def test_each_servo_winds_its_tendon_through_the_sections_before_it(offset_deg, sections, C):
    """The wheel bend phi = C theta (planner.model.tendon_coupling) against the tendon's length
    measured on the FK: bending shortens section k's pull tendon by tendon_radius_mm * phi_k."""
    from planner.model.tendon_coupling import (
        bends_from_wheel,
        coupling_matrix,
        is_uncoupled,
        wheel_bends,
    )
    robot = robot_with(offset_deg, sections)
    np.testing.assert_allclose(coupling_matrix(robot), C, atol=1e-15)
    assert is_uncoupled(robot) == (np.array(C) == np.eye(sections)).all()
    theta = np.array([0.35, -0.25, 0.3][:sections])
    phi = wheel_bends(robot, theta)
    np.testing.assert_allclose(bends_from_wheel(robot, phi), theta, atol=1e-15)
    straight = np.zeros(sections)
    for k in range(sections):
        pull = _tendon_length_mm(robot, straight, k) - _tendon_length_mm(robot, theta, k)
        assert pull == pytest.approx(robot.tendon_radius_mm * phi[k], abs=2e-3)


def test_the_paper_robot_ticks_are_each_sections_own():
    from planner.model.actuation import default_tick_maps
    from planner.model.tendon_coupling import section_ticks
    robot = load_robot()
    maps = default_tick_maps(robot)
    th = np.array([[0.3, -0.2], [-0.5, 0.51]])
    assert np.array_equal(section_ticks(robot, maps, th), np.column_stack([maps[0].to_ticks(th[:, 0]),
                                                                         maps[1].to_ticks(th[:, 1])]))
    coplanar = robot_with(0.0)
    assert np.array_equal(section_ticks(coplanar, maps, th)[:, 1], maps[1].to_ticks(th[:, 0] + th[:, 1]))


def test_robot_fk_takes_a_third_bend_for_a_three_section_robot(capsys):
    import json
    from importlib import resources

    from planner.cli import main
    path = str(resources.files("planner").joinpath("data").joinpath("robot-3section.toml"))
    assert main(["robot", "fk", "--robot", path, "--theta1-deg", "10", "--theta2-deg", "-15", "--theta3-deg", "20",
                 "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    robot = load_robot(path)
    p, d = chain_oracle(robot, np.radians([10.0, -15.0, 20.0]), (0.0, 90.0, 180.0))
    np.testing.assert_allclose(out["tip_mm"], p, atol=1e-9)
    np.testing.assert_allclose(out["tip_dir"], d, atol=1e-12)
    assert main(["robot", "fk", "--theta3-deg", "5"]) == 2
    assert "has 2 sections" in capsys.readouterr().err


def test_espin_design_over_the_section_count_plans_both(tmp_path):
    """One phantom, one target: both designs are planned (the 3-section one by the same NLP), each
    row a measured answer, and the report and summary are written for both."""
    import shutil
    from pathlib import Path

    from planner.batch.design_run import run_design
    from planner.batch.jobs import BatchSettings
    from planner.batch.run import RunOptions
    src = Path(__file__).resolve().parent.parent / "phantoms"
    d = tmp_path / "in"
    d.mkdir()
    for suffix in (".stl", ".json"):
        shutil.copy(src / f"bronchus_s005{suffix}", d)
    res = run_design(d, tmp_path / "out", parse_vary(["n_sections=2,3"]), BatchSettings(targets=("RMB",), sweep_mode="none"),
                     RunOptions(workers=1, progress=False))
    two, three = res.designs
    for design in (two, three):
        rows = [r for r in res.rows if r["design"] == design.id]
        assert [r["target"] for r in rows] == ["RMB"]
        assert rows[0]["reachable"] or rows[0]["reason"] in ("solver_failed", "no_clear_pose", "bend_limit",
                                                             "out_of_reach", "rigid_tube", "lumen_narrow")
    import csv
    with open(res.paths["summary_csv"]) as f:
        summary = list(csv.DictReader(f))
    assert [r["n_sections"] for r in summary] == ["2", "3"] and all(r["reach"] != "" for r in summary)
    assert res.paths["report_html"].is_file()
