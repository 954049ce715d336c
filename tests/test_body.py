"""The robot body as capsules in the phantom frame (planner.model.body)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import rng

from planner.core.errors import ConfigError
from planner.model.body import RIGID_TUBE, body_model_for
from planner.model.kinematics import base2entry, entry_frame


@pytest.fixture(scope="module")
def bm(kin):
    return body_model_for(kin)


def random_entry(g) -> np.ndarray:
    axis = g.normal(size=3)
    return entry_frame(g.uniform(-50, 50, 3), axis)


def test_straight_body_lies_on_entry_axis_with_tube_back_to_entry_plane(bm, robot):
    E = random_entry(rng(1))
    depth = 37.0
    caps = bm.capsules([depth, 0.3, 0.0, 0.0], E)
    z = E[:3, 2]
    for p in (caps.p0_mm, caps.p1_mm):
        rel = p - E[:3, 3]
        # On the axis: no component orthogonal to z.
        assert np.allclose(rel - np.outer(rel @ z, z), 0, atol=1e-9)
    tube = caps.parts.index(RIGID_TUBE)
    assert np.isclose((caps.p0_mm[tube] - E[:3, 3]) @ z, depth)
    assert np.isclose((caps.p1_mm[tube] - E[:3, 3]) @ z, 0.0, atol=1e-9)
    assert np.isclose(caps.radius_mm[tube], robot.rigid_tube_diameter_mm / 2)
    # Straight: no sagitta, body radius exactly; the last capsule is the needle ending at the tip.
    body = [i for i, p in enumerate(caps.parts) if p.startswith("S")]
    assert np.allclose(caps.radius_mm[body], robot.radius_mm)
    assert caps.parts[-2] == "needle"
    assert np.isclose((caps.p1_mm[-2] - E[:3, 3]) @ z, depth + robot.total_length_mm)


def test_capsule_chain_is_continuous_and_matches_fk(bm, kin):
    g = rng(2)
    E = random_entry(g)
    for _ in range(5):
        q = np.array([g.uniform(0, 80), g.uniform(-3, 3), *g.uniform(-0.5, 0.5, 2)])
        caps = bm.capsules(q, E)
        n_body = len(caps) - 1
        assert np.allclose(caps.p1_mm[: n_body - 1], caps.p0_mm[1:n_body], atol=1e-9)
        B2P = E @ np.asarray(base2entry(q[0], q[1]))
        tip = (B2P @ np.append(kin.tip(q[2], q[3])[0], 1))[:3]
        assert np.allclose(caps.p1_mm[n_body - 1], tip, atol=1e-9)


def test_capsules_contain_the_bent_body(bm, kin):
    """Every dense centreline sample lies within (radius - body radius) of some capsule axis: the
    sagitta inflation makes the capsules contain the tube around the arcs."""
    g = rng(3)
    E = np.eye(4)
    for _ in range(5):
        q = np.array([20.0, g.uniform(-1, 1), *g.uniform(-0.6, 0.6, 2)])
        caps = bm.capsules(q, E)
        pts = bm.body_points(q, E)
        a, b = caps.p0_mm[:-1], caps.p1_mm[:-1]
        ab = b - a
        t = np.clip(np.einsum("pmk,mk->pm", pts[:, None] - a[None], ab) / np.einsum("mk,mk->m", ab, ab), 0, 1)
        d = np.linalg.norm(pts[:, None] - (a[None] + t[..., None] * ab[None]), axis=2)
        slack = caps.radius_mm[:-1][None] - np.where(np.array(caps.parts[:-1]) == "needle", kin.robot.needle_diameter_mm / 2, kin.robot.radius_mm)[None]
        assert np.all(np.min(d - slack, axis=1) <= 1e-9)


def test_behind_entry_plane_is_clipped_or_inactive(bm):
    E = entry_frame([1.0, 2.0, 3.0], [0, 1.0, 0])
    caps = bm.capsules([-20.0, 0.0, 0.0, 0.0], E)
    ze = lambda p: (p - E[:3, 3]) @ E[:3, 2]  # noqa: E731
    assert not caps.active[caps.parts.index(RIGID_TUBE)]
    act = caps.active
    assert np.all(ze(caps.p0_mm[act]) >= -1e-9) and np.all(ze(caps.p1_mm[act]) >= -1e-9)
    assert not act.all() and act.any()


def test_batch_equals_single(bm):
    g = rng(4)
    E = random_entry(g)
    Q = np.column_stack([g.uniform(0, 60, 7), g.uniform(-1, 1, 7), g.uniform(-0.5, 0.5, 7), g.uniform(-0.5, 0.5, 7)])
    batch = bm.capsules(Q, E)
    for k in range(len(Q)):
        one = bm.capsules(Q[k], E)
        assert np.allclose(batch.config(k).p0_mm, one.p0_mm) and np.allclose(batch.config(k).radius_mm, one.radius_mm)


def test_symbolic_points_match_numeric(bm, kin):
    import casadi as ca

    E = random_entry(rng(5))
    q = ca.MX.sym("q", 4)
    f = ca.Function("f", [q], [bm.points_fn(q, E)])
    qn = np.array([12.0, 0.4, 0.3, -0.2])
    assert np.allclose(np.asarray(f(qn)).T, bm.body_points(qn, E))
    assert bm.point_radius_mm.shape == (len(kin.body_s_mm),)
    tube = np.asarray(ca.Function("t", [q], [bm.tube_points(q, E, spacing_mm=5.0)])(qn))
    ze = (tube.T - E[:3, 3]) @ E[:3, 2]
    assert np.all(ze >= -1e-9) and np.isclose(ze.max(), 12.0)


@pytest.mark.parametrize("bad", [np.zeros(3), np.full(4, np.nan), np.zeros((2, 5))])
def test_bad_configurations_raise(bm, bad):
    with pytest.raises(ConfigError):
        bm.capsules(bad, np.eye(4))


def test_bad_entry_frame_raises(bm):
    with pytest.raises(ConfigError):
        bm.capsules(np.zeros(4), np.diag([2.0, 1, 1, 1]))
