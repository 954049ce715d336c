"""Where the polymer lands: the electrospun deposit on the target plane, in g/m^2.

Spot model. The jet leaves the needle tip along its axis (unit ``dir``), flies ``jet_length_mm`` to
its footprint ``f`` on the plane, and the fibres spread in a cone of half-angle ``alpha`` around it
(the whipping envelope, narrowed by the paper's cone). Across the jet the mass is an isotropic
Gaussian with ``sigma = jet_length * tan(alpha) / 2``, so the cone's circle holds 86 % of it
(``1 - e^-2``). On a plane hit obliquely (``cos(gamma) = dir_z``) the spot stretches by
``1 / cos(gamma)`` along the jet's in-plane direction; for an in-plane offset ``r = x - f``:

    k(r) = dir_z / (2 pi sigma^2) * exp(-(|r|^2 - (r . dir_xy)^2) / (2 sigma^2))     [1/mm^2]

which integrates to 1 over the plane (the quadratic form is ``r_perp^2 + (r_par cos gamma)^2``;
written this way it has no 0/0 at normal incidence). The formula is written once,
:func:`spot_kernel`, with plain arithmetic, so the same code gives numpy numbers and CasADi
expressions for the optimiser.

Mass rate (paper, Sec. II-C and IV): 15 wt% PVP in ethanol at 0.5 mL/h. Assumed densities: ethanol
0.789 g/mL, PVP 1.20 g/mL, ideal mixing (volumes add), so the solution is 0.832 g/mL and the
polymer rate 0.0624 g/h = 1.73e-5 g/s; the solvent evaporates in flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planner.core.errors import ConfigError

MM2_PER_M2 = 1e6


@dataclass(frozen=True)
class DepositionModel:
    """Spot spread and polymer mass rate of the jet."""

    cone_half_angle_rad: float = math.radians(8.0)
    """Half-angle of the cone holding 86 % (2 sigma) of the deposit, rad. Default 8 deg: a 34 mm
    spot at 12 cm, an assumption for the cone-restrained jet; calibrate it by spinning onto paper
    with the robot still: alpha = atan(spot diameter / (2 * distance))."""
    flow_rate_ml_h: float = 0.5
    """Solution feed of the syringe pump, mL/h (paper: 0.5)."""
    polymer_mass_fraction: float = 0.15
    """Polymer share of the solution by mass (paper: 15 wt% PVP)."""
    solvent_density_g_ml: float = 0.789
    """Density of the solvent, g/mL (ethanol at 20 C)."""
    polymer_density_g_ml: float = 1.20
    """Density of the dissolved polymer, g/mL (PVP powder, ~1.2)."""

    def __post_init__(self):
        if not 0.0 < self.cone_half_angle_rad < math.radians(60.0):
            raise ConfigError(f"cone_half_angle_rad must be in (0, 60 deg), got {self.cone_half_angle_rad!r}")
        if not self.flow_rate_ml_h > 0:
            raise ConfigError(f"flow_rate_ml_h must be > 0, got {self.flow_rate_ml_h!r}")
        if not 0.0 < self.polymer_mass_fraction < 1.0:
            raise ConfigError(f"polymer_mass_fraction must be in (0, 1), got {self.polymer_mass_fraction!r}")
        for k in ("solvent_density_g_ml", "polymer_density_g_ml"):
            if not getattr(self, k) > 0:
                raise ConfigError(f"{k} must be > 0, got {getattr(self, k)!r}")

    @property
    def solution_density_g_ml(self) -> float:
        """Solution density from ideal mixing: 1 / (w / rho_p + (1 - w) / rho_s), g/mL."""
        w = self.polymer_mass_fraction
        return 1.0 / (w / self.polymer_density_g_ml + (1 - w) / self.solvent_density_g_ml)

    @property
    def mass_rate_g_s(self) -> float:
        """Polymer reaching the target per second, g/s (all solvent evaporates)."""
        return self.flow_rate_ml_h / 3600.0 * self.solution_density_g_ml * self.polymer_mass_fraction

    def sigma_mm(self, jet_length_mm):
        """Gaussian spread across the jet after flying ``jet_length_mm``, mm (works on symbols)."""
        return jet_length_mm * (math.tan(self.cone_half_angle_rad) / 2.0)


def spot_kernel(du, dv, dir_x, dir_y, dir_z, sigma, exp):
    """Areal density (1/mm^2) at plane offset (du, dv) mm from a footprint, per unit mass.

    ``dir_*`` is the unit jet direction (base frame), ``sigma`` the spread (mm), ``exp`` the
    exponential of the array library in use (``numpy.exp`` or ``casadi.exp``). Broadcasts.
    """
    along = du * dir_x + dv * dir_y
    q = du * du + dv * dv - along * along
    return dir_z / (2 * math.pi * sigma * sigma) * exp(-q / (2 * sigma * sigma))


@dataclass(frozen=True)
class Grid:
    """A regular grid of cell centres on the target plane: ``u_mm (nu,)``, ``v_mm (nv,)``;
    maps are indexed ``[iv, iu]`` (rows along v) so they plot with ``imshow(origin='lower')``."""

    u_mm: np.ndarray
    v_mm: np.ndarray

    @property
    def cell_mm(self) -> float:
        return float(self.u_mm[1] - self.u_mm[0])

    @property
    def cell_area_mm2(self) -> float:
        return self.cell_mm**2

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """(U, V) each (nv, nu)."""
        return np.meshgrid(self.u_mm, self.v_mm)

    @classmethod
    def around(cls, lo_mm, hi_mm, cell_mm: float) -> Grid:
        """Cells of size ``cell_mm`` covering the box [lo, hi] (each (2,) u, v in mm)."""
        if not cell_mm > 0:
            raise ConfigError(f"cell_mm must be > 0, got {cell_mm!r}")
        nu = int(np.ceil((hi_mm[0] - lo_mm[0]) / cell_mm)) + 1
        nv = int(np.ceil((hi_mm[1] - lo_mm[1]) / cell_mm)) + 1
        return cls(lo_mm[0] + cell_mm * np.arange(nu), lo_mm[1] + cell_mm * np.arange(nv))


def deposit_map(grid: Grid, footprint_mm, dir_, jet_length_mm, dt_s, model: DepositionModel,
                cutoff_sigma: float = 5.0) -> np.ndarray:
    """Deposited polymer (nv, nu) in g/m^2 from jet samples.

    ``footprint_mm (S, 2)``, ``dir_ (S, 3)`` unit jet directions, ``jet_length_mm (S,)`` and
    ``dt_s (S,)``: each sample stands for ``dt_s`` seconds of spinning at that footprint. Only the
    cells within ``cutoff_sigma`` spreads of a footprint are summed (the rest is < 4e-6 of the peak).
    """
    f = np.atleast_2d(np.asarray(footprint_mm, float))
    d = np.atleast_2d(np.asarray(dir_, float))
    sig = model.sigma_mm(np.asarray(jet_length_mm, float))
    mass = model.mass_rate_g_s * np.asarray(dt_s, float)
    out = np.zeros((len(grid.v_mm), len(grid.u_mm)))
    u0, v0, h = grid.u_mm[0], grid.v_mm[0], grid.cell_mm
    for k in range(len(f)):
        reach = cutoff_sigma * sig[k] / max(d[k, 2], 1e-3)
        iu = slice(max(0, int((f[k, 0] - reach - u0) / h)), max(0, int(np.ceil((f[k, 0] + reach - u0) / h)) + 1))
        iv = slice(max(0, int((f[k, 1] - reach - v0) / h)), max(0, int(np.ceil((f[k, 1] + reach - v0) / h)) + 1))
        du = grid.u_mm[iu][None, :] - f[k, 0]
        dv = grid.v_mm[iv][:, None] - f[k, 1]
        if du.size == 0 or dv.size == 0:
            continue
        out[iv, iu] += mass[k] * spot_kernel(du, dv, d[k, 0], d[k, 1], d[k, 2], sig[k], np.exp)
    return out * MM2_PER_M2


@dataclass(frozen=True)
class DepositionMetrics:
    """How well a deposit fits its target region (all shares in [0, 1])."""

    coverage: float
    """Share of the target's cells reaching >= 50 % of the mean density inside the target."""
    uniformity_cv: float
    """Coefficient of variation (std / mean) of the density over the target's cells."""
    overspray: float
    """Share of the emitted polymer mass landing outside the target (off the grid counts as outside)."""
    mean_density_g_m2: float
    """Mean density over the target's cells, g/m^2."""
    emitted_mass_g: float
    """Polymer mass spun, g."""

    def to_dict(self) -> dict:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


def deposition_metrics(density_g_m2: np.ndarray, inside: np.ndarray, cell_area_mm2: float,
                       emitted_mass_g: float) -> DepositionMetrics:
    """Metrics of a map ``density_g_m2 (nv, nu)`` for the target cells ``inside (nv, nu) bool``."""
    if not np.any(inside):
        raise ConfigError("the target covers no grid cell; use a finer grid")
    rho = density_g_m2[inside]
    mean = float(rho.mean())
    mass_in = float(rho.sum()) * cell_area_mm2 / MM2_PER_M2
    cv = float(rho.std() / mean) if mean > 0 else float("inf")
    return DepositionMetrics(
        coverage=float(np.mean(rho >= 0.5 * mean)) if mean > 0 else 0.0,
        uniformity_cv=cv,
        overspray=float(min(1.0, max(0.0, 1.0 - mass_in / emitted_mass_g))),
        mean_density_g_m2=mean,
        emitted_mass_g=float(emitted_mass_g),
    )
