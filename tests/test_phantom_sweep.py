"""The sweep in a phantom (planner/planning/phantom_sweep.py): the jet ray-cast onto the wall mesh,
the aim corrected by the hits, the body certified with FCL, and its one-line errors."""

from __future__ import annotations

import numpy as np
import pytest

from planner.core.errors import CertificationError, InfeasibleError
from planner.model.actuation import default_tick_maps
from planner.model.jet import jet_for
from planner.model.kinematics import base2phantom_batch, entry_frame
from planner.planning.assemble import sweep_segment
from planner.planning.phantom_sweep import SweepChecks, SweepStart, WallPatch, plan_sweep_in_phantom
from planner.problems.sweep import SweepSettings
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom


@pytest.fixture(scope="module")
def phantom_scene(robot):
    """The default phantom, a pose inside the trachea, and the wall patch its straight jet hits
    (tangent plane fitted to the wall vertices within 3 mm)."""
    ph = load_phantom(DEFAULT_PHANTOM)
    E = entry_frame(ph.entry.origin_mm, ph.entry.axis)
    q0 = (40.0, 0.0, -0.1, 0.05)
    B = base2phantom_batch(E, q0[0], q0[1])[0]
    p, d = jet_for(robot).kin.tip(q0[2], q0[3])
    tip, dd = B[:3, :3] @ p + B[:3, 3], B[:3, :3] @ d
    loc, _, _ = ph.wall_mesh.ray.intersects_location([tip], [dd], multiple_hits=False)
    near = ph.wall_mesh.vertices[np.linalg.norm(ph.wall_mesh.vertices - loc[0], axis=1) < 3.0]
    n = np.linalg.svd(near - near.mean(0))[2][2]
    n = n if n @ dd < 0 else -n
    return ph, E, q0, WallPatch(tuple(loc[0]), tuple(n), 2.0, 1.5)


def test_phantom_sweep_is_ray_cast_and_certified(robot, phantom_scene):
    ph, E, q0, patch = phantom_scene
    r = plan_sweep_in_phantom(robot, ph, SweepStart(E, q0), patch, SweepSettings(mode="trace", speed_mm_s=5.0))
    k = sweep_segment(r.result, r.footprint_mm, r.q[0, 0], r.q[0, 1]).knots
    assert np.all(k["depth_mm"] == q0[0]) and np.all(k["roll_rad"] == q0[1])
    assert k["theta1_rad"][0] == pytest.approx(q0[2], abs=default_tick_maps(robot)[0].bend_per_tick_rad)
    # The jet goes on after a jet-off lead-in from the start pose to the trace; the segment says so.
    on = r.result.jet
    assert np.array_equal(k["jet"], on) and not on[0] and on[-1]
    assert np.all(on[r.result.lead_in_knots:]) and not np.any(on[:r.result.lead_in_knots])
    # The hits of the jet-on knots are on the wall mesh, and near the patch's tangent plane.
    _, dist, _ = ph.wall_mesh.nearest.on_surface(r.hits_mm[on])
    assert np.max(dist) < 1e-6
    assert r.metrics["raycast_gap_max_mm"] < 2.0
    assert r.certificate["ok"] and r.certificate["min_clearance_mm"] > 0
    assert r.certificate["samples"] >= len(r.result.t_s)
    # Tracking is measured on the wall (the hits) over the jet-on knots, within a couple of ticks' footprint.
    err = np.linalg.norm(r.footprint_mm[on] - r.result.reference_mm[on], axis=1)
    assert r.metrics["tracking_rms_mm"] == pytest.approx(np.sqrt(np.mean(err**2)))
    assert r.metrics["tracking_rms_mm"] < 2 * r.metrics["tick_footprint_mm"]


def test_phantom_sweep_errors(robot, phantom_scene):
    ph, E, q0, patch = phantom_scene
    turned = WallPatch(patch.centre_mm, tuple(-np.asarray(patch.normal)), 2.0, 1.5)
    with pytest.raises(InfeasibleError, match="does not point at the patch") as e:
        plan_sweep_in_phantom(robot, ph, SweepStart(E, q0), turned)
    assert e.value.reason == "jet_misses"
    with pytest.raises(CertificationError, match="within .* mm of the wall"):
        plan_sweep_in_phantom(robot, ph, SweepStart(E, q0), patch, SweepSettings(speed_mm_s=5.0),
                              SweepChecks(margin_mm=5.0))
