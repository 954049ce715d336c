"""Deposition model: mass rate from the paper's solution, spot shape and mass conservation, metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planner.core.errors import ConfigError
from planner.model.deposition import (
    DepositionModel,
    Grid,
    deposit_map,
    deposition_metrics,
    spot_kernel,
)
from tests.conftest import rng


def test_mass_rate_of_15wt_pvp_in_ethanol_at_half_a_ml_per_hour():
    m = DepositionModel()
    # Ideal mixing: 1 g of solution is 0.15 g PVP (0.15 / 1.2 mL) and 0.85 g ethanol (0.85 / 0.789 mL).
    rho = 1.0 / (0.15 / 1.2 + 0.85 / 0.789)
    assert m.solution_density_g_ml == pytest.approx(rho, rel=1e-12)
    assert 0.82 < rho < 0.85
    assert m.mass_rate_g_s == pytest.approx(0.5 / 3600 * rho * 0.15, rel=1e-12)
    assert m.mass_rate_g_s * 3600 == pytest.approx(0.0624, abs=5e-4)  # g/h


def test_cone_half_angle_sets_the_spread():
    m = DepositionModel(cone_half_angle_rad=math.radians(8.0))
    # The cone's radius at 120 mm is 2 sigma.
    assert 2 * m.sigma_mm(120.0) == pytest.approx(120.0 * math.tan(math.radians(8.0)), rel=1e-12)


@pytest.mark.parametrize("bad", [dict(cone_half_angle_rad=0.0), dict(flow_rate_ml_h=-1.0), dict(polymer_mass_fraction=1.2),
                                 dict(solvent_density_g_ml=0.0)])
def test_bad_model_values_are_rejected_naming_the_field(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        DepositionModel(**bad)


def _unit_dir(tilt_u, tilt_v):
    d = np.array([math.tan(tilt_u), math.tan(tilt_v), 1.0])
    return d / np.linalg.norm(d)


@pytest.mark.parametrize("tilt", [(0.0, 0.0), (0.4, 0.0), (0.3, -0.35)])
def test_spot_integrates_to_one_and_stretches_along_the_incidence(tilt):
    d = _unit_dir(*tilt)
    sigma = 5.0
    h = 0.1
    x = np.arange(-60, 60 + h, h)
    U, V = np.meshgrid(x, x)
    k = spot_kernel(U, V, d[0], d[1], d[2], sigma, np.exp)
    assert k.sum() * h * h == pytest.approx(1.0, abs=1e-6)
    # Second moment along the in-plane jet direction is sigma^2 / cos^2(gamma), across it sigma^2.
    cosg = d[2]
    # Normal incidence: any in-plane direction will do.
    dxy = d[:2] / np.linalg.norm(d[:2]) if np.linalg.norm(d[:2]) > 0 else np.array([1.0, 0.0])
    along = U * dxy[0] + V * dxy[1]
    across = -U * dxy[1] + V * dxy[0]
    assert (k * along**2).sum() * h * h == pytest.approx(sigma**2 / cosg**2, rel=1e-4)
    assert (k * across**2).sum() * h * h == pytest.approx(sigma**2, rel=1e-4)


def test_deposit_map_conserves_mass():
    model = DepositionModel()
    g = rng(10)
    S = 40
    fp = g.uniform(-20, 20, size=(S, 2))
    d = np.array([_unit_dir(*t) for t in g.uniform(-0.3, 0.3, size=(S, 2))])
    L = g.uniform(110, 140, size=S)
    dt = g.uniform(0.05, 0.5, size=S)
    grid = Grid.around(np.array([-90.0, -90.0]), np.array([90.0, 90.0]), 0.5)
    rho = deposit_map(grid, fp, d, L, dt, model)
    mass_g = rho.sum() * grid.cell_area_mm2 / 1e6
    assert mass_g == pytest.approx(model.mass_rate_g_s * dt.sum(), rel=1e-4)


def test_metrics_of_known_maps():
    grid = Grid.around(np.array([-10.0, -10.0]), np.array([10.0, 10.0]), 1.0)
    U, V = grid.mesh()
    inside = U**2 + V**2 <= 25
    # Uniform 2 g/m^2 inside, nothing outside: every cell reaches the mean, CV 0, and overspray is
    # whatever mass was emitted beyond the map's mass.
    rho = np.where(inside, 2.0, 0.0)
    mass_in = 2.0 * inside.sum() * 1.0 / 1e6
    m = deposition_metrics(rho, inside, 1.0, emitted_mass_g=mass_in / 0.8)
    assert (m.coverage, m.uniformity_cv) == (1.0, 0.0)
    assert m.overspray == pytest.approx(0.2, abs=1e-12)
    # Half the target cells at 0: coverage 1/2 (the other half reach 2x the mean), CV = 1.
    half = inside & (U < 0)
    rho2 = np.where(half, 2.0, 0.0)
    m2 = deposition_metrics(rho2, inside, 1.0, emitted_mass_g=1.0)
    assert m2.coverage == pytest.approx(half.sum() / inside.sum())
    assert m2.uniformity_cv == pytest.approx(np.std(rho2[inside]) / np.mean(rho2[inside]))


def test_bad_grid_and_empty_target_are_config_errors():
    with pytest.raises(ConfigError, match="cell_mm"):
        Grid.around(np.zeros(2), np.ones(2), 0.0)
    with pytest.raises(ConfigError, match="covers no grid cell"):
        deposition_metrics(np.ones((3, 3)), np.zeros((3, 3), bool), 1.0, 1.0)
