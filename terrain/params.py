"""Terrain parameters and the per-body constants they select.

References
----------
Pike, R. J. (1977). Size-dependence in the shape of fresh impact craters on the Moon. In *Impact and Explosion
    Cratering*, 489-509. (Lunar depth, rim-height, floor and central-peak laws.)
Garvin, J. B., & Frawley, J. J. (1998). Geometric properties of Martian impact craters: preliminary results from
    the Mars Orbiter Laser Altimeter. *GRL* 25(24), 4405-4408. (Mars depth laws, 8 km transition.)
Neukum, G., Ivanov, B. A., & Hartmann, W. K. (2001). Cratering records in the inner solar system in relation to
    the lunar reference system. *Space Sci. Rev.* 96, 55-86. (Lunar production and chronology functions.)
Ivanov, B. A. (2001). Mars/Moon cratering rate ratio estimates. *Space Sci. Rev.* 96, 87-104. (Mars ones.)
Fassett, C. I., & Thomson, B. J. (2014). Crater degradation on the lunar maria: topographic diffusion and the
    rate of erosion on the Moon. *JGR Planets* 119, 2255-2271. (Diffusivity ~5.5 m^2/Myr.)
Rosenburg, M. A., et al. (2011). Global surface slopes and roughness of the Moon from LOLA. *JGR* 116, E02001.
    (Hurst exponents 0.7-0.95.)
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, fields

import numpy as np

__all__ = ["TerrainParams", "BodyConstants", "BODIES", "PRODUCTION_FUNCTIONS", "AGE_MODELS"]


@dataclass(frozen=True)
class BodyConstants:
    """Crater laws of one body. Power laws are ``coef * D_km ** exp`` in km.

    Attributes
    ----------
    depth_simple, depth_complex : (coef, exp)
        Fresh rim-to-floor depth.
    rim_simple, rim_complex : (coef, exp)
        Fresh rim height above the pre-impact surface.
    floor_simple, floor_complex : (coef, exp)
        Floor diameter (capped at 0.9 D).
    peak_complex : (coef, exp)
        Central-peak height above the floor (complex craters).
    transition_diameter_m : float
        Simple-to-complex transition diameter.
    neukum_coefficients : tuple of 12 floats
        ``log10 N(>D) = sum a_n (log10 D_km)^n`` per km^2 for 1 Gyr.
    neukum_range_km : (float, float)
        Diameters over which the production function is defined.
    chronology : (a, b, c)
        ``N(1 km) per km^2 = a (exp(b t) - 1) + c t`` with ``t`` in Gyr.
    """

    name: str
    depth_simple: tuple[float, float]
    depth_complex: tuple[float, float]
    rim_simple: tuple[float, float]
    rim_complex: tuple[float, float]
    floor_simple: tuple[float, float]
    floor_complex: tuple[float, float]
    peak_complex: tuple[float, float]
    transition_diameter_m: float
    neukum_coefficients: tuple[float, ...]
    neukum_range_km: tuple[float, float]
    chronology: tuple[float, float, float]


_MOON_NEUKUM = (-3.0876, -3.557528, 0.781027, 1.021521, -0.156012, -0.444058, 0.019977, 0.086850, -0.005874,
                -0.006809, 8.25e-4, 5.54e-5)
_MARS_NEUKUM = (-3.384, -3.197, 1.257, 0.7915, -0.4861, -0.3630, 0.1016, 6.756e-2, -1.181e-2, -4.753e-3, 6.233e-4,
                5.805e-5)

BODIES: dict[str, BodyConstants] = {
    # Pike 1977 (lunar fresh craters); floors and peaks as in DOMAIN.md's SimpleMoon summary.
    "moon": BodyConstants(
        name="moon", depth_simple=(0.196, 1.010), depth_complex=(1.044, 0.301), rim_simple=(0.036, 1.014),
        rim_complex=(0.236, 0.399), floor_simple=(0.200, 1.143), floor_complex=(0.187, 1.249),
        peak_complex=(0.032, 0.900), transition_diameter_m=15_000.0, neukum_coefficients=_MOON_NEUKUM,
        neukum_range_km=(0.01, 1000.0), chronology=(5.44e-14, 6.93, 8.38e-4)),
    # Garvin and Frawley 1998 depths and transition; rim heights keep the lunar rim/depth ratio at each size
    # (an assumption: MOLA rim-height laws are not in DOMAIN.md); floors and peaks as on the Moon.
    "mars": BodyConstants(
        name="mars", depth_simple=(0.14, 0.90), depth_complex=(0.25, 0.49),
        rim_simple=(0.14 * 0.036 / 0.196, 0.90 + 1.014 - 1.010),
        rim_complex=(0.25 * 0.236 / 1.044, 0.49 + 0.399 - 0.301),
        floor_simple=(0.200, 1.143), floor_complex=(0.187, 1.249), peak_complex=(0.032, 0.900),
        transition_diameter_m=8_000.0, neukum_coefficients=_MARS_NEUKUM, neukum_range_km=(0.015, 362.0),
        chronology=(2.68e-14, 6.93, 4.13e-4)),
}

#: Largest DEM side (cells): a 16384^2 tile would peak near 6 GB while it is made (scaled from bench_terrain's
#: 0.36 GB at 4096^2).
MAX_SIZE_PX = 16384

PRODUCTION_FUNCTIONS = ("power_law", "neukum")
AGE_MODELS = ("equilibrium", "production")


def _check(ok: bool, name: str, expected: str, value) -> None:
    if not ok:
        raise ValueError(f"{name}: expected {expected}, got {value!r}")


def _is_real(v) -> bool:
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def _is_one_of(v, names) -> bool:
    return isinstance(v, str) and v in names


#: The largest cell (m): a tile of them spans a body's size, and beyond it heights overflow.
MAX_SPACING_M = 1e6


@dataclass(frozen=True)
class TerrainParams:
    """Everything that shapes a terrain tile, with lunar defaults sized for the default scene.

    The default tile (1024 x 1024 cells at 2 m, 2.05 km across) covers the ~1.7 km that a 45 deg camera sees from
    2000 m altitude.

    Parameters
    ----------
    size_px : int
        Cells along each side of the square DEM (>= 16).
    spacing_m : float
        Cell size (m, > 0).
    body : {"moon", "mars"}
        Selects the morphology laws, transition diameter, production and chronology functions (`BODIES`).
    production : {"power_law", "neukum"}
        Size-frequency distribution the craters are drawn from.
    power_law_slope : float
        Cumulative slope ``b`` of ``N(>D) = power_law_n1_km2 * D_km^-b`` (> 0; 2 is the lunar small-crater
        equilibrium).
    power_law_n1_km2 : float
        ``N(>1 km)`` per km^2 of the power law (> 0; default 10^-1.1, Trask's lunar equilibrium).
    surface_age_gyr : float
        Age of the surface (Gyr, > 0; <= 4.5 with the Neukum chronology). Sets the Neukum crater count and the
        oldest crater age.
    age_model : {"equilibrium", "production"}
        How crater ages are drawn. "production": formation times over the surface age (uniform in time for the
        power law, following the chronology for Neukum), so old small craters diffuse away and the visible
        population is what survives. "equilibrium": the drawn population is the *visible* one, each crater's
        age uniform over its visible lifetime (capped by the surface age), giving every size a mix of fresh to
        subdued craters.
    min_diameter_m, max_diameter_m : float or None
        Diameter range of the drawn craters (m). ``None``: 4 cells (or where the Neukum function starts, if
        larger) and 0.4 of the tile width. Must satisfy ``2 * spacing_m <= min < max <= tile width``.
    max_craters : int
        Refuse populations whose expected size exceeds this (guards against an exploding production function).
    hurst : float
        Hurst exponent of the fractal base relief, in (0, 1].
    relief_rms_m : float
        RMS height difference of the base relief between points ``relief_baseline_m`` apart (m, >= 0).
    relief_baseline_m : float
        Baseline of ``relief_rms_m`` (m, > 0).
    texture_wavelength_m : float
        The relief's part at wavelengths below this (m, >= 0) is regolith texture laid over the craters after
        they are stamped (so crater floors are as rough as the plains); the rest is overprinted by the craters.
        0 lets the craters overprint all of it.
    diffusivity_m2_myr : float
        Topographic diffusivity that degrades craters with age (m^2/Myr, >= 0; 5.5 on the lunar maria).
    min_visible_depth_fraction : float
        Craters degraded below this fraction of their fresh depth are erased (not stamped), in (0, 1).
    transition_diameter_m : float or None
        Simple-to-complex transition (m, > 0); ``None`` takes the body's.
    """

    size_px: int = 1024
    spacing_m: float = 2.0
    body: str = "moon"
    production: str = "power_law"
    power_law_slope: float = 2.0
    power_law_n1_km2: float = 10 ** -1.1
    surface_age_gyr: float = 3.5
    age_model: str = "equilibrium"
    min_diameter_m: float | None = None
    max_diameter_m: float | None = None
    max_craters: int = 2_000_000
    hurst: float = 0.8
    relief_rms_m: float = 0.5
    relief_baseline_m: float = 17.0
    texture_wavelength_m: float = 16.0
    diffusivity_m2_myr: float = 5.5
    min_visible_depth_fraction: float = 0.2
    transition_diameter_m: float | None = None

    def __post_init__(self):
        for f in fields(self):  # numpy scalars as the Python numbers they are, for the checks and terrain.json
            v = getattr(self, f.name)
            if isinstance(v, np.generic):
                object.__setattr__(self, f.name, v.item())
        _check(_is_int(self.size_px) and 16 <= self.size_px <= MAX_SIZE_PX, "size_px",
               f"an integer in [16, {MAX_SIZE_PX}]", self.size_px)
        _check(_is_real(self.spacing_m) and 0 < self.spacing_m <= MAX_SPACING_M, "spacing_m",
               f"a number in (0, {MAX_SPACING_M:g}]", self.spacing_m)
        _check(_is_one_of(self.body, BODIES), "body", f"one of {sorted(BODIES)}", self.body)
        _check(_is_one_of(self.production, PRODUCTION_FUNCTIONS), "production", f"one of {list(PRODUCTION_FUNCTIONS)}",
               self.production)
        _check(_is_one_of(self.age_model, AGE_MODELS), "age_model", f"one of {list(AGE_MODELS)}", self.age_model)
        _check(_is_real(self.power_law_slope) and self.power_law_slope > 0, "power_law_slope",
               "a finite number > 0", self.power_law_slope)
        _check(_is_real(self.power_law_n1_km2) and self.power_law_n1_km2 > 0, "power_law_n1_km2",
               "a finite number > 0", self.power_law_n1_km2)
        top_age = 4.5 if self.production == "neukum" else math.inf
        _check(_is_real(self.surface_age_gyr) and 0 < self.surface_age_gyr <= top_age, "surface_age_gyr",
               f"a number in (0, {top_age}]", self.surface_age_gyr)
        width = self.size_px * self.spacing_m
        for name in ("min_diameter_m", "max_diameter_m"):
            v = getattr(self, name)
            _check(v is None or (_is_real(v) and 2 * self.spacing_m <= v <= width), name,
                   f"None or a diameter in [2 cells = {2 * self.spacing_m:g}, tile width = {width:g}] m", v)
        d_lo, d_hi = self.diameter_range_m
        if self.min_diameter_m is None and self.max_diameter_m is not None:  # name the one that was given
            _check(d_lo < d_hi, "max_diameter_m", f"more than the minimum diameter {d_lo:g} m", d_hi)
        _check(d_lo < d_hi, "min_diameter_m", f"less than the maximum diameter {d_hi:g} m", d_lo)
        if self.production == "neukum":
            lo_km, hi_km = BODIES[self.body].neukum_range_km
            _check(lo_km * 1e3 <= d_lo, "min_diameter_m",
                   f">= {lo_km * 1e3:g} m, where the {self.body} Neukum production function starts", d_lo)
            _check(d_hi <= hi_km * 1e3, "max_diameter_m",
                   f"<= {hi_km * 1e3:g} m, where the {self.body} Neukum production function ends", d_hi)
        _check(_is_int(self.max_craters) and self.max_craters > 0, "max_craters", "an integer > 0", self.max_craters)
        _check(_is_real(self.hurst) and 0 < self.hurst <= 1, "hurst", "a number in (0, 1]", self.hurst)
        _check(_is_real(self.relief_rms_m) and self.relief_rms_m >= 0, "relief_rms_m", "a finite number >= 0",
               self.relief_rms_m)
        # The relief is scaled by its RMS deviation at this baseline, which must fit on the tile.
        _check(_is_real(self.relief_baseline_m) and 0 < self.relief_baseline_m <= width / 2, "relief_baseline_m",
               f"a number in (0, half the tile width = {width / 2:g}] m (its default, 17 m, needs a tile of 34 m)",
               self.relief_baseline_m)
        _check(_is_real(self.texture_wavelength_m) and self.texture_wavelength_m >= 0, "texture_wavelength_m",
               "a finite number >= 0", self.texture_wavelength_m)
        _check(_is_real(self.diffusivity_m2_myr) and self.diffusivity_m2_myr >= 0, "diffusivity_m2_myr",
               "a finite number >= 0", self.diffusivity_m2_myr)
        _check(_is_real(self.min_visible_depth_fraction) and 0 < self.min_visible_depth_fraction < 1,
               "min_visible_depth_fraction", "a number in (0, 1)", self.min_visible_depth_fraction)
        t = self.transition_diameter_m
        _check(t is None or (_is_real(t) and t > 0), "transition_diameter_m", "None or a finite number > 0", t)

    @property
    def width_m(self) -> float:
        """Tile width (m): ``size_px * spacing_m``."""
        return self.size_px * self.spacing_m

    @property
    def diameter_range_m(self) -> tuple[float, float]:
        """``(min, max)`` crater diameter (m) with the ``None`` defaults resolved."""
        lo = 4 * self.spacing_m
        if self.production == "neukum":
            lo = max(lo, BODIES[self.body].neukum_range_km[0] * 1e3)
        lo = lo if self.min_diameter_m is None else float(self.min_diameter_m)
        hi = 0.4 * self.width_m if self.max_diameter_m is None else float(self.max_diameter_m)
        return lo, hi

    @property
    def constants(self) -> BodyConstants:
        """The body's crater laws."""
        return BODIES[self.body]

    @property
    def transition_m(self) -> float:
        """Simple-to-complex transition diameter (m) in effect."""
        t = self.transition_diameter_m
        return self.constants.transition_diameter_m if t is None else float(t)
