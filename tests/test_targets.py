"""--target parsing against the shipped default phantom."""

from __future__ import annotations

import numpy as np
import pytest

from planner.core.errors import ConfigError, InfeasibleError
from planner.world.phantom import DEFAULT_PHANTOM, load_phantom
from planner.world.targets import resolve_target


@pytest.fixture(scope="module")
def phantom():
    return load_phantom(DEFAULT_PHANTOM)


def _arclength(p):
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def test_branch_name_is_60_percent_along_it(phantom):
    t = resolve_target(phantom, "RMB")
    b = phantom.tree.branch("RMB")
    s = _arclength(b.points_mm)
    k = int(np.argmin(np.linalg.norm(b.points_mm - t.point_mm, axis=1)))
    assert s[k] / s[-1] == pytest.approx(0.6, abs=0.05)
    assert np.linalg.norm(t.direction) == pytest.approx(1.0)
    assert t.direction @ b.direction > 0.8  # along the branch, towards its end
    # The route starts at the entry and ends at the goal.
    np.testing.assert_allclose(t.route_points_mm[-1], t.point_mm)
    assert np.linalg.norm(t.route_points_mm[0] - phantom.entry.origin_mm) < 5.0
    assert len(t.route_radius_mm) == len(t.route_points_mm)


def test_fraction_moves_the_goal_along_the_branch(phantom):
    near, far = resolve_target(phantom, "RMB@0.2"), resolve_target(phantom, "RMB@0.9")
    assert _arclength(far.route_points_mm)[-1] > _arclength(near.route_points_mm)[-1] + 5.0


def test_point_target_uses_the_nearest_branch(phantom):
    p = resolve_target(phantom, "RMB").point_mm
    t = resolve_target(phantom, ",".join(f"{v:.3f}" for v in p))
    assert t.branch == "RMB"
    np.testing.assert_allclose(t.point_mm, np.round(p, 3))


@pytest.mark.parametrize("spec,err,words", [
    ("NOPE", ConfigError, "espin phantom info"), ("RMB@1.5", ConfigError, "[0, 1]"), ("RMB@", ConfigError, "must follow @"),
    ("1,2", ConfigError, "three numbers"), ("a,b,c", ConfigError, "three numbers"),
    ("nan,nan,nan", ConfigError, "finite numbers"), ("inf,0,-100", ConfigError, "finite numbers"),
    ("1000,1000,1000", InfeasibleError, "outside the airway"), ("200,0,-100", InfeasibleError, "outside the airway")])
def test_bad_targets_are_one_line_errors(phantom, spec, err, words):
    """A mistyped name, a bare @, a non-finite or wrong-length point is the user's option error
    (exit 2); a point outside the lumen is an infeasible target (exit 5) that says how far out."""
    with pytest.raises(err) as e:
        resolve_target(phantom, spec)
    assert "\n" not in str(e.value) and words in str(e.value)


def test_a_mistyped_branch_lists_the_ten_nearest_names(phantom):
    with pytest.raises(ConfigError) as e:
        resolve_target(phantom, "RBM")
    listed = str(e.value).split("nearest names: ")[1].split(" (see")[0].rstrip(" .").split(", ")
    assert len(listed) == 10 and listed[0] == "RMB"


def test_the_outside_distance_is_the_distance_to_the_wall(phantom):
    """Closed form: a point straight out along the entry axis, 30 mm behind the entry cap."""
    p = phantom.entry.origin_mm - 30.0 * phantom.entry.axis
    with pytest.raises(InfeasibleError) as e:
        resolve_target(phantom, ",".join(f"{v:.6f}" for v in p))
    assert e.value.reason == "outside_airway" and e.value.details["distance_mm"] == pytest.approx(30.0, abs=0.5)
