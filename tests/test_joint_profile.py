"""The joint profile of eqs (1)-(10): closed-form oracles, invariants, closure at the critical N,
the theta -> 0 limits, and the ``espin robot profile`` command."""

from __future__ import annotations

import json
import math

import casadi as ca
import numpy as np
import pytest

from planner.cli import main
from planner.core.errors import ConfigError
from planner.core.tolerances import tol
from planner.model.joint_profile import (
    PAPER_N,
    JointProfile,
    arc_length_through_mm,
    arc_radius_mm,
    circular_arc_length_mm,
    circular_radius_mm,
    circular_upper_origin_mm,
    closing_angle_rad,
    contact_distance_mm,
    contact_midpoint_mm,
    contact_points_mm,
    critical_N,
    mid2base,
    mirror_across_contact_line_mm,
    noncircular_centreline_mm,
    section_centreline_change_mm,
    upper2base,
)
from planner.model.kinematics import arc_transform
from tests.conftest import rng

EPS = 1e-12  # float64 identities on mm-sized numbers


def random_joints(offset: int, n: int = 400):
    """Random (theta (n,), L (n,), N (n,)): rotations within +-pi/4 (both signs), L, N positive."""
    g = rng(offset)
    return g.uniform(-math.pi / 4, math.pi / 4, n), g.uniform(1.0, 10.0, n), g.uniform(0.05, 1.5, n)


# ---- eqs (5)-(10) ---------------------------------------------------------------------------------
def test_contact_distance_is_N_times_L():
    assert contact_distance_mm(3.5, 0.6) == pytest.approx(2.1, abs=EPS)  # the paper's numbers
    assert JointProfile().contact_distance_mm == pytest.approx(2.1, abs=EPS)
    theta, L, N = random_joints(1)
    pl, pr = _points(theta, L, N)
    np.testing.assert_allclose(np.linalg.norm(pr - pl, axis=-1), N * L, rtol=0, atol=EPS * 10)


def _points(theta, L, N):
    """Vectorised over per-sample L and N (contact_points_mm takes scalars, so loop-free via broadcasting)."""
    pm = contact_midpoint_mm(theta, 1.0) * L[:, None]  # Pm scales linearly with L
    u = np.stack([np.cos(theta / 2), np.sin(theta / 2)], -1)
    half = (N * L / 2)[:, None]
    return pm - half * u, pm + half * u


def test_scalar_and_vectorised_contact_points_agree():
    theta, L, N = random_joints(2, 50)
    pl_v, pr_v = _points(theta, L, N)
    for k in range(theta.size):
        pl, pr = contact_points_mm(theta[k], L[k], N[k])
        np.testing.assert_allclose(pl, pl_v[k], atol=EPS * 10)
        np.testing.assert_allclose(pr, pr_v[k], atol=EPS * 10)


def test_contact_points_symmetric_about_Pm():
    theta, L, N = rng(3).uniform(-0.8, 0.8, 300), 3.5, 0.6
    pl, pr = contact_points_mm(theta, L, N)
    pm = contact_midpoint_mm(theta, L)
    np.testing.assert_allclose((pl + pr) / 2, pm, atol=EPS)
    np.testing.assert_allclose(np.linalg.norm(pm - pl, axis=-1), 0.5 * N * L, atol=EPS)
    np.testing.assert_allclose(np.linalg.norm(pr - pm, axis=-1), 0.5 * N * L, atol=EPS)


def test_Pm_lies_on_the_arc_of_radius_R_star_at_arc_length_L():
    theta = rng(4).uniform(-math.pi / 4, math.pi / 4, 300)
    L = 3.5
    R = arc_radius_mm(theta, L)
    np.testing.assert_allclose(R, 2 * L / np.abs(theta), rtol=1e-15)  # eq. (5)
    centre = np.stack([-2 * L / theta, np.zeros_like(theta)], -1)  # left of the base for theta > 0
    pm = contact_midpoint_mm(theta, L)
    np.testing.assert_allclose(np.linalg.norm(pm - centre, axis=-1), R, rtol=1e-12)
    # The arc from the lower origin (0, 0) to Pm subtends theta/2 at the centre: length R |theta|/2 = L.
    angle = np.arccos(np.clip(np.einsum("ij,ij->i", -centre, pm - centre) / R**2, -1, 1))
    np.testing.assert_allclose(R * angle, L, rtol=1e-7)
    # eq. (6) exactly as printed, where it has no 0/0 trouble.
    literal = np.stack([(2 * L / theta) * np.cos(theta / 2) - 2 * L / theta, (2 * L / theta) * np.sin(theta / 2)], -1)
    big = np.abs(theta) > 0.1
    np.testing.assert_allclose(pm[big], literal[big], atol=1e-12)


def test_contact_line_is_perpendicular_to_the_centreline_and_bisects_it():
    theta, L, N = rng(5).uniform(-math.pi / 4, math.pi / 4, 300), 3.5, 0.6
    pl, pr = contact_points_mm(theta, L, N)
    tangent = np.stack([-np.sin(theta / 2), np.cos(theta / 2)], -1)  # arc direction at Pm
    np.testing.assert_allclose(np.einsum("ij,ij->i", pr - pl, tangent), 0.0, atol=EPS)
    # The contact line passes through the arc's centre (it is radial) ...
    centre = np.stack([-2 * L / theta, np.zeros_like(theta)], -1)
    d1, d2 = pl - centre, pr - centre
    np.testing.assert_allclose(d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0], 0.0, atol=1e-9)
    # ... and the upper origin is L of arc beyond Pm as the lower origin is before it.
    upper = upper2base(theta, L)[:, :2, 2]
    pm = contact_midpoint_mm(theta, L)
    np.testing.assert_allclose(np.linalg.norm(upper - pm, axis=-1), np.linalg.norm(pm, axis=-1), atol=EPS)
    np.testing.assert_allclose(np.linalg.norm(upper - centre, axis=-1), 2 * L / np.abs(theta), rtol=1e-12)


def test_eq10_maps_the_straight_contact_points_to_the_deflected_ones():
    theta, L, N = rng(6).uniform(-math.pi / 4, math.pi / 4, 200), 3.5, 0.6
    S = N * L
    T = mid2base(theta, L)
    pl, pr = contact_points_mm(theta, L, N)
    np.testing.assert_allclose((T @ np.array([-S / 2, 0, 1]))[:, :2], pl, atol=EPS)
    np.testing.assert_allclose((T @ np.array([S / 2, 0, 1]))[:, :2], pr, atol=EPS)
    # Straight: eq. (10) is the translation to the contact midpoint (0, L).
    np.testing.assert_allclose(mid2base(0.0, L), [[1, 0, 0], [0, 1, L], [0, 0, 1]], atol=EPS)
    # eq. (10) exactly as printed, away from theta = 0.
    t = 0.6
    R = 2 * L / t
    literal = np.array([[math.cos(t / 2), -math.sin(t / 2), R * math.cos(t / 2) - R],
                        [math.sin(t / 2), math.cos(t / 2), R * math.sin(t / 2)], [0, 0, 1]])
    np.testing.assert_allclose(mid2base(t, L), literal, atol=1e-12)


def test_upper_origin_is_the_mirror_of_the_lower_and_centreline_is_constant():
    theta = rng(7).uniform(-math.pi / 4, math.pi / 4, 300)
    L = 3.5
    mirrored = mirror_across_contact_line_mm(np.zeros((theta.size, 2)), theta, L)
    np.testing.assert_allclose(mirrored, upper2base(theta, L)[:, :2, 2], atol=EPS)
    np.testing.assert_allclose(noncircular_centreline_mm(theta, L), 2 * L, atol=1e-12)


def test_chain_of_joints_is_the_kinematics_arc():
    """n non-circular joints of bend theta/n compose to the section arc of planner.model.kinematics
    (length 2 n L), mapped into its y-z plane (paper x = -y, paper y = z)."""
    phi, a = ca.SX.sym("phi"), ca.SX.sym("a")
    arc = ca.Function("arc", [phi, a], [arc_transform("yz", phi, a)])
    L, n = 3.5, 6
    for theta in (-0.5, -1e-7, 0.0, 0.3, 0.52):
        T = np.eye(3)
        for _ in range(n):
            T = T @ upper2base(theta / n, L)
        A = np.array(arc(theta, 2 * n * L))
        np.testing.assert_allclose([-T[0, 2], T[1, 2]], [A[1, 3], A[2, 3]], atol=1e-9)
        np.testing.assert_allclose(math.atan2(T[1, 0], T[0, 0]), theta, atol=1e-12)


def test_arc_through_three_points_oracle():
    # Quarter circle of radius 2: length pi; a straight line: the chord.
    assert arc_length_through_mm([2, 0], [math.sqrt(2), math.sqrt(2)], [0, 2]) == pytest.approx(math.pi, rel=1e-14)
    assert arc_length_through_mm([0, 0], [1, 1], [3, 3]) == pytest.approx(3 * math.sqrt(2), rel=1e-15)


# ---- closure and the critical N ---------------------------------------------------------------
def test_critical_N_closed_form_and_its_inverse():
    t = math.pi / 4
    assert critical_N(t) == pytest.approx((4 / t) * (1 / math.cos(t / 2) - 1), rel=1e-14)
    assert critical_N(t) == pytest.approx(0.41962003036, abs=1e-10)
    for lim in rng(8).uniform(1e-3, 3.0, 40):
        assert closing_angle_rad(critical_N(lim)) == pytest.approx(lim, rel=1e-12)
    # The paper's N = 0.60 closes at about 60.7 deg.
    assert math.degrees(closing_angle_rad(PAPER_N)) == pytest.approx(60.7312, abs=1e-4)


def test_closed_exactly_at_the_critical_N():
    """The polyline traces (no closed form used) cross just below the critical N and not above."""
    for lim in (math.pi / 4, math.pi / 6, 1.2):
        nc = critical_N(lim)
        below = JointProfile(N=nc * (1 - 1e-9), rotation_limit_rad=lim)
        above = JointProfile(N=nc * (1 + 1e-9), rotation_limit_rad=lim)
        assert below.closed and not above.closed
        hits = below.trace(1001).intersections_mm()
        assert len(hits) == 1
        meet, _ = contact_points_mm(-below.closing_angle_rad, below.L_mm, below.N)
        np.testing.assert_allclose(hits[0], meet, atol=1e-6)
        assert abs(hits[0][0]) < 1e-12  # on the axis, by mirror symmetry
        assert len(above.trace(1001).intersections_mm()) == 0
    # Well below: the traces cross inside the range; the critical N is independent of L.
    for L in (1.0, 3.5, 7.0):
        assert len(JointProfile(L_mm=L, N=0.3).trace(501).intersections_mm()) == 1
        assert JointProfile(L_mm=L).critical_N == critical_N(math.pi / 4)


def test_closed_contour_is_continuous_and_mirror_symmetric():
    p = JointProfile(N=0.35)
    c = p.contour_mm(301)
    np.testing.assert_allclose(c[::-1] * [-1, 1], c, atol=1e-12)
    assert np.abs(np.diff(c, axis=0)).max() < 0.05  # no jump at the apex
    assert c[:, 1].max() - p.L_mm == pytest.approx(p.dome_height_mm)
    open_ = JointProfile(N=0.6).contour_mm(301)
    assert np.linalg.norm(open_[301] - open_[300]) > 0.3  # the gap at the apex of an open contour


# ---- eqs (1)-(4) ------------------------------------------------------------------------------------
def test_circular_joint_against_direct_pivot_geometry():
    """Pivot on the axis half-way between origins L apart; the centreline is the circle tangent to
    both segment axes at their origins. Compare eqs (1)-(4) with that construction."""
    L = 3.5
    for theta in rng(9).uniform(-math.pi / 4, math.pi / 4, 50):
        upper = np.array([0, L / 2]) + (L / 2) * np.array([-math.sin(theta), math.cos(theta)])
        np.testing.assert_allclose(circular_upper_origin_mm(theta, L), upper, atol=EPS)
        # Circle centre: on the lower normal (y = 0) and on the upper normal through `upper`.
        n_up = np.array([math.cos(theta), math.sin(theta)])
        k = -upper[1] / n_up[1]
        centre = upper + k * n_up
        R = np.linalg.norm(centre)
        assert np.linalg.norm(upper - centre) == pytest.approx(R, rel=1e-12)
        assert circular_radius_mm(theta, L) == pytest.approx(R, rel=1e-12)
        assert circular_arc_length_mm(theta, L) == pytest.approx(R * abs(theta), rel=1e-12)
        # Eqs (1)-(4) as printed.
        Rp = L / (2 * math.tan(abs(theta) / 2))
        assert circular_arc_length_mm(theta, L) == pytest.approx(L * theta / (2 * math.tan(theta / 2)), rel=1e-12)
        np.testing.assert_allclose(
            circular_upper_origin_mm(theta, L),
            [L / (2 * math.tan(theta / 2)) * (math.cos(theta) - 1), L / (2 * math.tan(theta / 2)) * math.sin(theta)],
            atol=1e-12)
        assert Rp == pytest.approx(circular_radius_mm(theta, L), rel=1e-12)


def test_section_centreline_change_both_joint_types():
    L, n = 3.5, 6
    th = np.radians(np.linspace(-30, 30, 61))
    circ = section_centreline_change_mm(th, n, L, "circular")
    assert (circ <= 1e-15).all() and circ[30] == 0.0  # shortens, symmetric in sign
    np.testing.assert_allclose(circ, circ[::-1], atol=1e-15)
    # Per joint L (1 - (phi/2) cot(phi/2)) = L phi^2/12 + L phi^4/720 + ...; the section: n of them.
    small = 1e-3
    phi = small / n
    assert -section_centreline_change_mm(small, n, L, "circular") == pytest.approx(n * L * (phi**2 / 12 + phi**4 / 720), rel=1e-9)
    np.testing.assert_allclose(section_centreline_change_mm(th, n, L, "non-circular"), 0.0, atol=1e-12)
    # For the paper's section (6 joints, +-30 deg) even circular joints stay under the 0.1 mm it measured.
    assert 0.01 < -circ.min() < 0.1
    with pytest.raises(ConfigError, match="kind"):
        section_centreline_change_mm(0.1, n, L, "elliptic")
    with pytest.raises(ConfigError, match="joints"):
        section_centreline_change_mm(0.1, 0, L, "circular")


# ---- theta -> 0 ---------------------------------------------------------------------------------
def test_smooth_through_theta_zero():
    L, N = 3.5, 0.6
    for t in (0.0, 1e-300, 1e-12, -1e-12):
        np.testing.assert_allclose(contact_midpoint_mm(t, L), [-L * t / 4, L], atol=1e-15)
        pl, pr = contact_points_mm(t, L, N)
        np.testing.assert_allclose(pl, [-N * L / 2, L], atol=1e-12)
        np.testing.assert_allclose(pr, [N * L / 2, L], atol=1e-12)
        np.testing.assert_allclose(upper2base(t, L), [[1, 0, 0], [0, 1, 2 * L], [0, 0, 1]], atol=1e-11)
        assert circular_arc_length_mm(t, L) == pytest.approx(L, abs=1e-15)
        np.testing.assert_allclose(circular_upper_origin_mm(t, L), [0, L], atol=1e-11)
        assert noncircular_centreline_mm(t, L) == pytest.approx(2 * L, abs=1e-12)
        assert np.isfinite(section_centreline_change_mm(t, 6, L, "circular"))
    assert arc_radius_mm(0.0, L) == np.inf and circular_radius_mm(0.0, L) == np.inf
    assert critical_N(0.0) == 0.0
    # Continuity: the first-order Taylor terms match just off zero.
    h = tol.small_angle_rad
    np.testing.assert_allclose(contact_midpoint_mm(h, L), [-L * h / 4, L * (1 - h**2 / 24)], atol=1e-14)
    assert critical_N(h) == pytest.approx(h / 2, rel=1e-7)


# ---- settings and the command -----------------------------------------------------------------------
@pytest.mark.parametrize("kw, match", [({"N": 0.0}, "N = 0.0"), ({"N": float("nan")}, "N = nan"),
                                       ({"L_mm": -1.0}, "L = -1.0"), ({"rotation_limit_rad": 4.0}, "rotation limit")])
def test_bad_settings_name_the_value(kw, match):
    with pytest.raises(ConfigError, match=match):
        JointProfile(**kw)


def test_for_robot_uses_the_robot_joint(robot):
    p = JointProfile.for_robot(robot)
    assert (p.L_mm, p.N, p.rotation_limit_rad) == (robot.joint_pitch_mm, robot.N, robot.joint_limit_rad)
    assert p.contact_distance_mm == pytest.approx(robot.contact_distance_mm)


def test_cli_profile_json_and_figures(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["robot", "profile", "--json", "--out", str(out)]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["contact_distance_mm"] == pytest.approx(2.1)
    assert d["critical_N"] == pytest.approx(critical_N(math.pi / 4))
    assert d["closed"] is False and d["closing_angle_deg"] == pytest.approx(60.7312, abs=1e-4)
    assert d["max_centreline_change_noncircular_mm"] < 1e-12 < d["max_centreline_change_circular_mm"] < 0.1
    for path in d["figures"].values():
        with open(path, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    pts = np.loadtxt(d["contour_csv"], delimiter=",", skiprows=2)
    np.testing.assert_allclose(pts, JointProfile().contour_mm(361), atol=1e-6)
    summary = json.loads(open(d["summary_json"]).read())
    assert summary["critical_N"] == d["critical_N"] and "joint_contour.csv" in summary["files"]
    assert main(["robot", "profile", "--json", "--no-figures", "--N", "0.4", "--L-mm", "7"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["closed"] is True and d["contact_distance_mm"] == pytest.approx(2.8) and "figures" not in d


def test_cli_profile_bad_value_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "figs"
    assert main(["robot", "profile", "--N", "-0.5", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "N = -0.5" in err[0]
    assert not out.exists()


def test_committed_results_match_the_model(capsys):
    """Golden file: results/paper/joint_profile.json is what ``espin robot profile --out
    results/paper`` writes today (regenerate it when the model changes on purpose)."""
    from pathlib import Path

    golden = json.loads((Path(__file__).resolve().parents[1] / "results/paper/joint_profile.json").read_text())
    assert main(["robot", "profile", "--json", "--no-figures"]) == 0
    fresh = json.loads(capsys.readouterr().out)
    for key, value in golden.items():
        if key == "files":
            continue
        if isinstance(value, float):
            assert fresh[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
        else:
            assert fresh[key] == value, key


def test_cli_profile_out_under_a_file_is_a_clear_error(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert main(["robot", "profile", "--out", str(blocker / "figs")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0] and "writable" in err[0]
