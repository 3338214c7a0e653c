"""Crater shapes: fresh radial profiles by diameter, and their degradation by topographic diffusion.

A crater is a radial profile ``P(r)`` relative to the pre-impact surface's best-fit plane, and a replacement weight
``w(r)`` (1 inside the rim, falling to 0 at 1.5 R) that says how much of the old surface the crater removes:
``new = w * plane + (1 - w) * old + P``. Degradation diffuses both ``P`` and ``w`` for the crater's age.

References
----------
Pike, R. J. (1977). Size-dependence in the shape of fresh impact craters on the Moon. (Depth, rim height, floor
    and central-peak laws; BODIES in params.py.)
Fassett, C. I., et al. (2014) and the cratermaker SimpleMoon model (Minton et al.): exterior rim uplift falling
    as (r/R)^-4.2.
McGetchin, T. R., Settle, M., & Head, J. W. (1973). Radial thickness variation in impact crater ejecta. *EPSL*
    20, 226-236: ejecta thickness 0.14 R^0.74 m at the rim, decaying as (r/R)^-3.
Fassett, C. I., & Thomson, B. J. (2014). *JGR Planets* 119, 2255-2271: degradation as linear diffusion
    dh/dt = kappa lap(h), whose Green's function is a Gaussian of variance 2 kappa t per axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import i0e

from .params import TerrainParams

__all__ = ["CraterShapes", "crater_shapes", "fresh_profile", "replacement_weight", "radial_diffusion",
           "DegradedProfile", "degraded_profiles", "window_radius", "depth_fraction_curve", "RIM_DROP",
           "EJECTA_DECAY", "OUTER_RADIUS", "REPLACE_RADIUS"]

RIM_DROP = 4.2       # exterior rim uplift ~ (r/R)^-4.2
EJECTA_DECAY = 3.0   # ejecta thickness ~ (r/R)^-3
OUTER_RADIUS = 3.0   # profile tapered to zero between 2 R and 3 R
REPLACE_RADIUS = 1.5  # the old surface shows through again beyond 1.5 R
WALL_RIM_SLOPE = 1.5  # wall slope at the rim, in units of the mean wall slope (cubic Hermite wall)


def _law(coef_exp, d_km):
    coef, exp = coef_exp
    return coef * d_km ** exp


@dataclass(frozen=True, eq=False)
class CraterShapes:
    """Fresh shape of each crater; arrays of shape (N,) (or scalars for one crater).

    Attributes
    ----------
    radius_m : rim radius R.
    rim_height_m : rim crest height above the pre-impact surface.
    depth_m : rim-to-floor depth.
    floor_fraction : floor radius / R.
    peak_height_m : central-peak height above the floor (0 for simple craters).
    ejecta_m : ejecta thickness at the rim (part of the rim height).
    complex_ : whether above the simple-to-complex transition.
    """

    radius_m: np.ndarray
    rim_height_m: np.ndarray
    depth_m: np.ndarray
    floor_fraction: np.ndarray
    peak_height_m: np.ndarray
    ejecta_m: np.ndarray
    complex_: np.ndarray

    def __getitem__(self, i) -> "CraterShapes":
        return CraterShapes(*(getattr(self, f)[i] for f in self.__dataclass_fields__))


def crater_shapes(diameter_m, params: TerrainParams) -> CraterShapes:
    """Fresh shapes from the body's morphometric laws (D in km inside the laws).

    References
    ----------
    Pike (1977) for the Moon; Garvin and Frawley (1998) for Mars depths; McGetchin et al. (1973) for ejecta.
    """
    d = np.asarray(diameter_m, float)
    d_km = d / 1e3
    k = params.constants
    cx = d >= params.transition_m
    depth = np.where(cx, _law(k.depth_complex, d_km), _law(k.depth_simple, d_km)) * 1e3
    rim = np.where(cx, _law(k.rim_complex, d_km), _law(k.rim_simple, d_km)) * 1e3
    floor_d = np.where(cx, _law(k.floor_complex, d_km), _law(k.floor_simple, d_km)) * 1e3
    floor_fraction = np.minimum(floor_d, 0.9 * d) / d
    # A central peak stays below half the depth so that the rim remains the crest of the profile.
    peak = np.where(cx, np.minimum(_law(k.peak_complex, d_km) * 1e3, 0.5 * depth), 0.0)
    ejecta = np.minimum(0.14 * (d / 2) ** 0.74, 0.5 * rim)
    return CraterShapes(radius_m=d / 2, rim_height_m=rim, depth_m=depth, floor_fraction=floor_fraction,
                        peak_height_m=peak, ejecta_m=ejecta, complex_=cx)


def fresh_profile(rho: np.ndarray, s: CraterShapes) -> np.ndarray:
    """Height (m) of a fresh crater above the pre-impact plane at ``rho = r / R``.

    Flat floor (with a cosine central peak of base radius half the floor's for complex craters); a cubic
    Hermite wall rising from the floor with zero slope to the rim with WALL_RIM_SLOPE times the mean wall slope;
    outside, uplift and ejecta, ``(h - e) rho^-4.2 + e rho^-3``, tapered to zero between 2 R and 3 R.
    The fields of ``s`` broadcast against ``rho`` (scalars for one crater, (B, 1) columns for a batch).
    """
    rho = np.asarray(rho, float)
    h, f = np.asarray(s.rim_height_m, float), np.asarray(s.floor_fraction, float)
    floor_z = h - s.depth_m
    t = np.clip((rho - f) / (1.0 - f), 0.0, 1.0)
    m = WALL_RIM_SLOPE
    out = floor_z + (h - floor_z) * ((3 - m) * t ** 2 + (m - 2) * t ** 3)
    peak_r = 0.5 * f
    q = np.clip(rho / np.where(peak_r > 0, peak_r, 1.0), 0.0, 1.0)
    out = out + s.peak_height_m * np.cos(0.5 * np.pi * q) ** 2
    e = s.ejecta_m
    outside = rho > 1.0
    ro = np.where(outside, rho, 1.0)
    ext = (h - e) * ro ** -RIM_DROP + e * ro ** -EJECTA_DECAY
    taper = np.where(ro <= 2.0, 1.0, 0.5 * (1.0 + np.cos(np.pi * np.clip(ro - 2.0, 0.0, 1.0))))
    return np.where(outside, ext * taper, out)


def replacement_weight(rho: np.ndarray) -> np.ndarray:
    """Fraction of the old surface a fresh crater replaces: 1 inside the rim, smoothstep to 0 at 1.5 R."""
    q = np.clip((np.asarray(rho, float) - 1.0) / (REPLACE_RADIUS - 1.0), 0.0, 1.0)
    return 1.0 - q * q * (3.0 - 2.0 * q)


_KERNEL_STEPS = 4     # radial grid step = sigma / _KERNEL_STEPS
_KERNEL_HALF = 5 * _KERNEL_STEPS  # band half-width: 5 sigma
_kernel_rows = np.zeros((0, 2 * _KERNEL_HALF + 1))


def _diffusion_kernel(n: int) -> np.ndarray:
    """Rows 0..n-1 of the banded radial Gaussian kernel on the grid ``r_k = k sigma / _KERNEL_STEPS``.

    In units of the grid step the kernel depends on nothing else, so one table (grown on demand) serves every
    crater.
    """
    global _kernel_rows
    if _kernel_rows.shape[0] < n:
        q2 = float(_KERNEL_STEPS) ** 2
        j = np.arange(max(n, 2 * _kernel_rows.shape[0], 1024), dtype=float)[:, None]
        k = j + np.arange(-_KERNEL_HALF, _KERNEL_HALF + 1)[None, :]
        wgt = np.where(k >= 0, (k / q2) * np.exp(-(j - k) ** 2 / (2 * q2)) * i0e(np.abs(j * k) / q2), 0.0)
        _kernel_rows = wgt / wgt.sum(axis=1, keepdims=True)
    return _kernel_rows[:n]


def radial_diffusion(values: np.ndarray) -> np.ndarray:
    """Convolve radially symmetric 2-D fields with a Gaussian of std sigma, sampled at ``r_k = k sigma / 4``.

    ``g(rho) = int f(r) (r / s^2) exp(-(rho^2 + r^2) / 2 s^2) I0(rho r / s^2) dr`` (the 2-D Gaussian in polar
    form), evaluated on a band of +-5 sigma with ``i0e`` for stability; rows are normalised so constants are
    kept. Values are taken as zero beyond the grid.

    Parameters
    ----------
    values : ndarray, shape (..., N)
        Fields sampled at ``r_k = k sigma / 4``.

    References
    ----------
    The azimuthal integral of a 2-D Gaussian: int_0^2pi exp(x cos t) dt = 2 pi I0(x) (Abramowitz and Stegun
    9.6.16).
    """
    n = values.shape[-1]
    pad = [(0, 0)] * (values.ndim - 1) + [(_KERNEL_HALF, _KERNEL_HALF)]
    windows = np.lib.stride_tricks.sliding_window_view(np.pad(values, pad), 2 * _KERNEL_HALF + 1, axis=-1)
    return np.einsum("...nk,nk->...n", windows, _diffusion_kernel(n))


def window_radius(radius_m: float, sigma_m: float) -> float:
    """Radius (m) beyond which a crater of diffusion length ``sigma_m`` leaves the surface unchanged."""
    return OUTER_RADIUS * radius_m + 4.0 * sigma_m


@dataclass(frozen=True, eq=False)
class DegradedProfile:
    """A crater's profile after diffusion, tabulated at ``r = k * dr``.

    Attributes
    ----------
    dr : float
    height : ndarray, profile P (m above the pre-impact plane)
    weight : ndarray, replacement weight w
    crest_radius_m : float, radius of the rim crest
    rim_height_m : float, crest height above the pre-impact plane
    depth_m : float, crest minus the lowest point inside it
    """

    dr: float
    height: np.ndarray
    weight: np.ndarray
    crest_radius_m: float
    rim_height_m: float
    depth_m: float


def degraded_profiles(s: CraterShapes, sigma_m, chunk: int = 256) -> list[DegradedProfile]:
    """Diffuse each crater's profile and replacement weight by its ``sigma_m`` (> 0) and find its crest.

    Each is tabulated every sigma / 4 out to `window_radius` (the diffused profile is smooth on that scale);
    craters are processed in batches of similar table length.

    Parameters
    ----------
    s : CraterShapes, fields of shape (B,)
    sigma_m : array_like, shape (B,)
    chunk : int
        Batch size.

    Returns
    -------
    list of DegradedProfile, in the order of ``s``.
    """
    radius = np.asarray(s.radius_m, float)
    sigma = np.asarray(sigma_m, float)
    dr = sigma / _KERNEL_STEPS
    n = np.ceil(window_radius(radius, sigma) / dr).astype(np.intp) + 1
    order = np.argsort(n, kind="stable")
    out: list = [None] * n.shape[0]
    for start in range(0, n.shape[0], chunk):
        idx = order[start:start + chunk]
        k = np.arange(int(n[idx].max()))[None, :]
        r = k * dr[idx, None]
        rho = r / radius[idx, None]
        sub = CraterShapes(*(np.asarray(getattr(s, f))[idx, None] for f in CraterShapes.__dataclass_fields__))
        g, w = radial_diffusion(np.stack([fresh_profile(rho, sub), replacement_weight(rho)]))
        valid = k < n[idx, None]
        i = np.argmax(np.where(valid, g, -np.inf), axis=1)
        rows = np.arange(idx.shape[0])
        g_top = g[rows, i]
        ic = np.clip(i, 1, n[idx] - 2)
        gl, gc, gr = g[rows, ic - 1], g[rows, ic], g[rows, ic + 1]
        den = gl - 2 * gc + gr
        # Parabolic refinement of the crest between grid nodes where the top is an interior maximum.
        refine = (i == ic) & (den < 0)
        shift = np.where(refine, 0.5 * (gl - gr) / np.where(refine, den, 1.0), 0.0)
        crest = (i + shift) * dr[idx]
        depth = g_top - np.where(k <= i[:, None], g, np.inf).min(axis=1)
        for b, c in enumerate(idx):
            out[c] = DegradedProfile(dr=float(dr[c]), height=g[b, :n[c]], weight=w[b, :n[c]],
                                     crest_radius_m=float(crest[b]), rim_height_m=float(g_top[b]),
                                     depth_m=float(depth[b]))
    return out


def depth_fraction_curve(diameter_m: float, params, sigma_ratios) -> np.ndarray:
    """Depth kept by a crater (fraction of fresh) after diffusion by ``sigma = ratio * R``, for each ratio."""
    ratios = np.asarray(sigma_ratios, float)
    s = crater_shapes(np.full(ratios.shape[0], float(diameter_m)), params)
    profiles = degraded_profiles(s, ratios * s.radius_m)
    return np.array([p.depth_m for p in profiles]) / s.depth_m
