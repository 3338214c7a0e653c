"""Crater populations: production functions, chronology, and sampling of diameters, positions and ages.

References
----------
Neukum, G., Ivanov, B. A., & Hartmann, W. K. (2001). *Space Sci. Rev.* 96, 55-86: eq. 2 (production
    polynomial), Table 1 (lunar coefficients), eq. 5 (lunar chronology).
Ivanov, B. A. (2001). *Space Sci. Rev.* 96, 87-104: Table 3 (Mars coefficients) and the Mars chronology.
Trask, N. J. (1966). Size and spatial distribution of craters estimated from Ranger photographs. JPL TR 32-800:
    the lunar equilibrium N(>D) = 10^-1.1 D^-2 (km, per km^2), the default power law.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .params import TerrainParams

__all__ = ["Population", "power_law_cumulative", "neukum_cumulative", "chronology_n1", "cumulative_density",
           "sample_population"]


def power_law_cumulative(d_m, n1_km2: float, slope: float) -> np.ndarray:
    """``N(>D) = n1_km2 * D_km^-slope`` craters per km^2."""
    return n1_km2 * (np.asarray(d_m, float) / 1e3) ** -slope


def neukum_cumulative(d_m, coefficients) -> np.ndarray:
    """Neukum production function ``N(>D)`` per km^2 for 1 Gyr (Neukum et al. 2001, eq. 2)."""
    x = np.log10(np.asarray(d_m, float) / 1e3)
    return 10.0 ** np.polynomial.polynomial.polyval(x, coefficients)


def chronology_n1(t_gyr, chronology) -> np.ndarray:
    """Crater density ``N(>1 km)`` per km^2 accumulated over ``t_gyr`` (Neukum et al. 2001, eq. 5)."""
    a, b, c = chronology
    t = np.asarray(t_gyr, float)
    return a * np.expm1(b * t) + c * t


def cumulative_density(d_m, params: TerrainParams) -> np.ndarray:
    """Expected ``N(>D)`` per km^2 that ``params`` asks for, over the whole surface age."""
    if params.production == "power_law":
        return power_law_cumulative(d_m, params.power_law_n1_km2, params.power_law_slope)
    k = params.constants
    scale = chronology_n1(params.surface_age_gyr, k.chronology) / 10.0 ** k.neukum_coefficients[0]
    return neukum_cumulative(d_m, k.neukum_coefficients) * scale


@dataclass(frozen=True, eq=False)
class Population:
    """Craters in formation order (oldest first). Arrays of shape (N,).

    Attributes
    ----------
    diameter_m : ndarray
        Fresh rim diameter (m).
    x_m, y_m : ndarray
        Centre (m, world frame).
    age_myr : ndarray
        Time since formation (Myr), non-increasing.
    """

    diameter_m: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    age_myr: np.ndarray

    def __post_init__(self):
        cols = {f: np.asarray(getattr(self, f), float).reshape(-1) for f in ("diameter_m", "x_m", "y_m", "age_myr")}
        n = cols["diameter_m"].shape[0]
        for name, v in cols.items():
            if v.shape[0] != n or not np.all(np.isfinite(v)):
                raise ValueError(f"{name}: expected {n} finite values, got {v.shape[0]} values")
            object.__setattr__(self, name, v)
        if np.any(cols["diameter_m"] <= 0):
            raise ValueError("diameter_m: expected values > 0")
        if np.any(np.diff(cols["age_myr"]) > 0) or np.any(cols["age_myr"] < 0):
            raise ValueError("age_myr: expected non-negative ages in formation order (non-increasing)")

    def __len__(self) -> int:
        return int(self.diameter_m.shape[0])


def _sample_diameters(params: TerrainParams, n: int, rng: np.random.Generator) -> np.ndarray:
    """Inverse-CDF draws from ``N(>D)`` truncated to the diameter range."""
    lo, hi = params.diameter_range_m
    u = rng.random(n)
    if params.production == "power_law":
        b = params.power_law_slope
        a_lo, a_hi = lo ** -b, hi ** -b
        return (a_lo - u * (a_lo - a_hi)) ** (-1.0 / b)
    # The Neukum polynomial has no closed-form inverse: interpolate log D against the CDF on a fine grid.
    log_d = np.linspace(np.log10(lo), np.log10(hi), 4097)
    n_cum = cumulative_density(10.0 ** log_d, params)
    cdf = (n_cum[0] - n_cum) / (n_cum[0] - n_cum[-1])
    return 10.0 ** np.interp(u, cdf, log_d)


def _sample_ages(params: TerrainParams, diameter_m: np.ndarray, lifetime_myr: np.ndarray,
                 rng: np.random.Generator) -> np.ndarray:
    t_max = params.surface_age_gyr * 1e3
    u = rng.random(diameter_m.shape[0])
    if params.age_model == "equilibrium":
        return u * np.minimum(t_max, lifetime_myr)
    if params.production == "power_law":
        return u * t_max
    # Formation rate at look-back time t is dN1/dt: invert the chronology's cumulative count.
    t = np.linspace(0.0, params.surface_age_gyr, 4097)
    n1 = chronology_n1(t, params.constants.chronology)
    return np.interp(u * n1[-1], n1, t) * 1e3


def sample_population(params: TerrainParams, rng: np.random.Generator, lifetime_myr) -> Population:
    """Draw the craters of a tile: a Poisson count, diameters, uniform centres and ages; oldest first.

    Parameters
    ----------
    params : TerrainParams
    rng : numpy.random.Generator
    lifetime_myr : callable
        ``lifetime_myr(diameter_m) -> ndarray``: how long a crater of that size stays visible (Myr); used by the
        "equilibrium" age model.

    Returns
    -------
    Population

    Raises
    ------
    ValueError
        If the expected count exceeds ``params.max_craters``.
    """
    lo, hi = params.diameter_range_m
    area_km2 = (params.width_m / 1e3) ** 2
    with np.errstate(over="ignore", invalid="ignore"):
        n_lo, n_hi = cumulative_density(np.array([lo, hi]), params)
        expected = float((n_lo - n_hi) * area_km2)
    if not np.isfinite(expected):  # a power law too steep for float64 at these diameters
        raise ValueError(f"power_law_slope: expected a slope whose crater density is finite over {lo:g}-{hi:g} m, "
                         f"got {params.power_law_slope:g}")
    if expected > params.max_craters:
        raise ValueError(f"max_craters: expected at least the expected crater count {expected:.0f}, "
                         f"got {params.max_craters} (raise min_diameter_m or lower the density)")
    n = int(rng.poisson(expected))
    d = _sample_diameters(params, n, rng)
    half = params.width_m / 2
    x = rng.uniform(-half, half, n)
    y = rng.uniform(-half, half, n)
    age = _sample_ages(params, d, lifetime_myr(d), rng)
    order = np.argsort(-age, kind="stable")
    return Population(diameter_m=d[order], x_m=x[order], y_m=y[order], age_myr=age[order])
