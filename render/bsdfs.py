"""Planetary photometric laws as Mitsuba 3 BSDFs written in Python.

Three laws, each a frozen parameter dataclass plus a Dr.Jit expression of its bidirectional
reflectance ``r(i, e, g)`` (Hapke's notation: radiance = r * J for a collimated irradiance J
normal to the beam). Mitsuba's ``BSDF.eval`` returns the BRDF times the cosine of the
light direction, which is exactly ``r``; so ``eval`` returns ``r``.

In Mitsuba's BSDF frame ``si.wi`` points to the viewer (emergence, mu = cos e) and ``wo`` to
the Sun (incidence, mu0 = cos i).

References
----------
.. [1] McEwen, A. S. (1991), Photometric functions for photoclinometry and other applications,
   Icarus 92, 298-311; USGS ISIS ``LunarLambertMcEwen``.
.. [2] Hapke, B. (1984), Bidirectional reflectance spectroscopy 3. Correction for macroscopic
   roughness, Icarus 59, 41-59 (eqs. 46-51 for the two cases i <= e and e <= i).
.. [3] Hapke, B. (2002), Bidirectional reflectance spectroscopy 5. The coherent backscatter
   opposition effect and anisotropic scattering, Icarus 157, 523-534 (eq. 13: the H function).
.. [4] Hapke, B. (2012), Theory of Reflectance and Emittance Spectroscopy, 2nd ed., Cambridge
   (eq. 6.7: the double Henyey-Greenstein phase function; eq. 9.22: shadow-hiding opposition).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cache

import drjit as dr
import mitsuba as mi

from .checks import check_range


@dataclass(frozen=True)
class LambertParams:
    """Lambert's law: ``r = albedo * mu0 / pi``.

    Parameters
    ----------
    albedo : float
        Hemispherical (Lambert) albedo in [0, 1].
    """

    albedo: float = 0.12

    def __post_init__(self):
        check_range("albedo", self.albedo, 0.0, 1.0)


@dataclass(frozen=True)
class LunarLambertParams:
    """McEwen's Lunar-Lambert law, ``I/F = A [2 L mu0 / (mu0 + mu) + (1 - L) mu0]`` [1]_.

    ``L(alpha) = 1 - 0.019 alpha + 2.42e-4 alpha^2 - 1.46e-6 alpha^3`` (phase angle in degrees),
    McEwen's fit for the Moon; ``r = (I/F) / pi``. The fit is meant for phase angles up to about
    120 deg; beyond, where it would turn negative, the reflectance is clamped at zero.

    Parameters
    ----------
    albedo : float
        ``A``: the radiance factor I/F at normal incidence and emergence, in [0, 1].
    """

    albedo: float = 0.12

    def __post_init__(self):
        check_range("albedo", self.albedo, 0.0, 1.0)


@dataclass(frozen=True)
class HapkeParams:
    """Hapke's model: isotropic multiple scattering, shadow-hiding opposition, roughness.

    ``r = w / (4 pi) * mu0e / (mu0e + mue) * [(1 + B(g)) p(g) + H(mu0e) H(mue) - 1] * S``
    with the rough-surface cosines ``mu0e, mue`` and shadowing ``S`` of Hapke 1984 [2]_, the
    H function of Hapke 2002 [3]_, ``B(g) = B0 / (1 + tan(g/2) / h)`` and the double
    Henyey-Greenstein ``p(g) = (1 + c)/2 (1 - b^2)/(1 - 2b cos g + b^2)^1.5
    + (1 - c)/2 (1 - b^2)/(1 + 2b cos g + b^2)^1.5`` [4]_ (g = 0 is backscatter, so c > 0 favours
    backscattering). Hapke 2002's anisotropic multiple-scattering term and coherent backscatter
    are not modelled. Defaults are lunar-like values (cf. Sato et al. 2014, JGR Planets 119, 1775).

    Parameters
    ----------
    w : float
        Single-scattering albedo in (0, 1].
    b : float
        Henyey-Greenstein lobe width in [0, 1).
    c : float
        Back/forward lobe partition in [-1, 1].
    theta_bar_deg : float
        Mean slope angle of macroscopic roughness, degrees in [0, 60].
    B0 : float
        Shadow-hiding opposition amplitude, >= 0.
    h : float
        Shadow-hiding opposition width, > 0.
    """

    w: float = 0.3
    b: float = 0.25
    c: float = 0.5
    theta_bar_deg: float = 20.0
    B0: float = 1.0
    h: float = 0.06

    def __post_init__(self):
        check_range("w", self.w, 0.0, 1.0, lo_open=True)
        check_range("b", self.b, 0.0, 1.0, hi_open=True)
        check_range("c", self.c, -1.0, 1.0)
        check_range("theta_bar_deg", self.theta_bar_deg, 0.0, 60.0)
        check_range("B0", self.B0, 0.0, 1e6)
        check_range("h", self.h, 0.0, 1e6, lo_open=True)


BSDF_PARAMS = {"lambert": LambertParams, "lunar_lambert": LunarLambertParams, "hapke": HapkeParams}


def make_bsdf_params(name: str, params: dict | None = None):
    """Build the parameter dataclass of the photometric law ``name`` from a plain dict.

    Raises
    ------
    ValueError
        For an unknown law, an unknown key or a value out of range.
    """
    if not (isinstance(name, str) and name in BSDF_PARAMS):
        raise ValueError(f"bsdf: expected one of {sorted(BSDF_PARAMS)}, got {name!r}")
    cls = BSDF_PARAMS[name]
    if not isinstance(params, (dict, type(None))):
        raise ValueError(f"bsdf_params: expected a table of the law's parameters, got {params!r}")
    params = dict(params or {})
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(params) - set(known))
    if unknown:
        raise ValueError(f"bsdf_params: expected keys among {known} for {name!r}, got {unknown[0]!r}")
    return cls(**params)


# ---------------------------------------------------------------------------------------------
# The laws as Dr.Jit expressions of the cosines of incidence, emergence, phase and azimuth.

def lambert_r(mu0, mu, cos_g, cos_psi, p: LambertParams):
    """Lambert's bidirectional reflectance ``albedo * mu0 / pi``."""
    return p.albedo * dr.inv_pi * mu0


def lunar_lambert_r(mu0, mu, cos_g, cos_psi, p: LunarLambertParams):
    """McEwen's Lunar-Lambert bidirectional reflectance (see `LunarLambertParams`) [1]_."""
    alpha = dr.acos(dr.clip(cos_g, -1.0, 1.0)) * (180.0 / dr.pi)
    big_l = 1.0 + alpha * (-0.019 + alpha * (2.42e-4 + alpha * -1.46e-6))
    i_over_f = p.albedo * (2.0 * big_l * mu0 / (mu0 + mu) + (1.0 - big_l) * mu0)
    return dr.maximum(i_over_f, 0.0) * dr.inv_pi


def _tan_half(cos_x):
    """tan(x/2) from cos x, without forming x (tan near pi/2 is ill-conditioned in float32)."""
    return dr.sqrt(dr.maximum(1.0 - cos_x, 0.0) / dr.maximum(1.0 + cos_x, 1e-12))


def hapke_h(x, w):
    """Hapke 2002's approximation to Chandrasekhar's H function, eq. 13 of [3]_."""
    gamma = math.sqrt(1.0 - w)
    r0 = (1.0 - gamma) / (1.0 + gamma)
    x = dr.maximum(x, 1e-6)
    return 1.0 / (1.0 - w * x * (r0 + 0.5 * (1.0 - 2.0 * r0 * x) * dr.log((1.0 + x) / x)))


def hapke_roughness(mu0, mu, cos_psi, theta_bar_deg: float):
    """Effective cosines and shadowing of a rough surface, Hapke 1984 eqs. 46-51 [2]_.

    Returns
    -------
    (mu0e, mue, S)
    """
    tb = math.tan(math.radians(theta_bar_deg))
    cot_tb = 1.0 / tb
    chi = 1.0 / math.sqrt(1.0 + math.pi * tb * tb)
    sin_i = dr.sqrt(dr.maximum(1.0 - mu0 * mu0, 0.0))
    sin_e = dr.sqrt(dr.maximum(1.0 - mu * mu, 0.0))
    # cot of a zero angle is +inf and makes E1 = E2 = 0 exactly, as the limit does.
    cot_i = mu0 / dr.maximum(sin_i, 1e-12)
    cot_e = mu / dr.maximum(sin_e, 1e-12)
    e1_i = dr.exp(-2.0 / math.pi * cot_tb * cot_i)
    e1_e = dr.exp(-2.0 / math.pi * cot_tb * cot_e)
    e2_i = dr.exp(-1.0 / math.pi * cot_tb * cot_tb * cot_i * cot_i)
    e2_e = dr.exp(-1.0 / math.pi * cot_tb * cot_tb * cot_e * cot_e)
    eta_i = chi * (mu0 + sin_i * tb * e2_i / (2.0 - e1_i))
    eta_e = chi * (mu + sin_e * tb * e2_e / (2.0 - e1_e))
    psi = dr.acos(dr.clip(cos_psi, -1.0, 1.0))
    sin2_half = 0.5 * (1.0 - cos_psi)
    f_psi = dr.exp(-2.0 * _tan_half(cos_psi))
    # Case i <= e (eqs. 46-48).
    den_a = 2.0 - e1_e - psi / math.pi * e1_i
    mu0e_a = chi * (mu0 + sin_i * tb * (cos_psi * e2_e + sin2_half * e2_i) / den_a)
    mue_a = chi * (mu + sin_e * tb * (e2_e - sin2_half * e2_i) / den_a)
    s_a = mue_a / eta_e * mu0 / eta_i * chi / (1.0 - f_psi + f_psi * chi * mu0 / eta_i)
    # Case e <= i (eqs. 49-51).
    den_b = 2.0 - e1_i - psi / math.pi * e1_e
    mu0e_b = chi * (mu0 + sin_i * tb * (e2_i - sin2_half * e2_e) / den_b)
    mue_b = chi * (mu + sin_e * tb * (cos_psi * e2_i + sin2_half * e2_e) / den_b)
    s_b = mue_b / eta_e * mu0 / eta_i * chi / (1.0 - f_psi + f_psi * chi * mu / eta_e)
    i_le_e = mu0 >= mu
    return (dr.select(i_le_e, mu0e_a, mu0e_b), dr.select(i_le_e, mue_a, mue_b),
            dr.select(i_le_e, s_a, s_b))


def hapke_r(mu0, mu, cos_g, cos_psi, p: HapkeParams):
    """Hapke's bidirectional reflectance (see `HapkeParams`) [2]_ [3]_ [4]_."""
    if p.theta_bar_deg > 0.0:
        mu0e, mue, shadow = hapke_roughness(mu0, mu, cos_psi, p.theta_bar_deg)
    else:
        mu0e, mue, shadow = mu0, mu, 1.0
    b2 = p.b * p.b
    phase = (0.5 * (1.0 + p.c) * (1.0 - b2) * dr.rsqrt(1.0 - 2.0 * p.b * cos_g + b2) ** 3
             + 0.5 * (1.0 - p.c) * (1.0 - b2) * dr.rsqrt(1.0 + 2.0 * p.b * cos_g + b2) ** 3)
    opposition = p.B0 / (1.0 + _tan_half(cos_g) / p.h)
    multiple = hapke_h(mu0e, p.w) * hapke_h(mue, p.w) - 1.0
    return (p.w / (4.0 * math.pi) * mu0e / (mu0e + mue)
            * ((1.0 + opposition) * phase + multiple) * shadow)


_LAWS = {LambertParams: lambert_r, LunarLambertParams: lunar_lambert_r, HapkeParams: hapke_r}


def local_angles(wi, wo):
    """Cosines (mu0, mu, cos g, cos psi) of a BSDF-frame pair (viewer ``wi``, Sun ``wo``).

    psi is the azimuth between the planes of incidence and emergence; where either direction
    is the normal it is undefined and taken as 0 (every law is continuous there).
    """
    mu = mi.Frame3f.cos_theta(wi)
    mu0 = mi.Frame3f.cos_theta(wo)
    cos_g = dr.dot(wi, wo)
    planar = wi.x * wo.x + wi.y * wo.y
    norm2 = (wi.x * wi.x + wi.y * wi.y) * (wo.x * wo.x + wo.y * wo.y)
    cos_psi = dr.select(norm2 > 1e-14, planar * dr.rsqrt(dr.maximum(norm2, 1e-30)), 1.0)
    return mu0, mu, cos_g, dr.clip(cos_psi, -1.0, 1.0)


@cache
def register_bsdfs(variant: str) -> type:
    """Define the Python BSDF classes for the active variant and register them by name.

    Registered names are the keys of `BSDF_PARAMS`; a scene dict ``{"type": "hapke", "w": 0.3}``
    then loads the law with those parameters. Cached per variant, since a Python BSDF subclasses
    the variant's ``mi.BSDF``.

    Returns
    -------
    type
        The BSDF class (one class, parametrised by the law's dataclass).
    """
    if mi.variant() != variant:
        raise ValueError(f"variant: expected the active Mitsuba variant {mi.variant()!r}, got {variant!r}")

    class PhotometricBSDF(mi.BSDF):
        """A one-sided diffuse-like BSDF whose ``eval`` is a photometric law's r(i, e, g)."""

        def __init__(self, props, params):
            mi.BSDF.__init__(self, props)
            self.params = params
            self.law = _LAWS[type(params)]
            flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
            self.m_flags = flags
            self.m_components = [flags]

        def eval(self, ctx, si, wo, active=True):
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(wo) > 0)
            value = self.law(*local_angles(si.wi, wo), self.params)
            return mi.Spectrum(dr.select(ok, value, 0.0))

        def pdf(self, ctx, si, wo, active=True):
            ok = active & (mi.Frame3f.cos_theta(si.wi) > 0) & (mi.Frame3f.cos_theta(wo) > 0)
            return dr.select(ok, mi.warp.square_to_cosine_hemisphere_pdf(wo), 0.0)

        def eval_pdf(self, ctx, si, wo, active=True):
            return self.eval(ctx, si, wo, active), self.pdf(ctx, si, wo, active)

        def sample(self, ctx, si, sample1, sample2, active=True):
            # Cosine-weighted sampling: these laws are all close to Lambertian in shape.
            bs = mi.BSDFSample3f()
            bs.wo = mi.warp.square_to_cosine_hemisphere(sample2)
            bs.pdf = mi.warp.square_to_cosine_hemisphere_pdf(bs.wo)
            bs.eta = 1.0
            bs.sampled_type = mi.UInt32(+mi.BSDFFlags.DiffuseReflection)
            bs.sampled_component = mi.UInt32(0)
            value = self.eval(ctx, si, bs.wo, active)
            ok = active & (bs.pdf > 0)
            return bs, dr.select(ok, value / dr.maximum(bs.pdf, 1e-12), 0.0)

        def to_string(self):
            return f"PhotometricBSDF[{self.params}]"

    for name, params_cls in BSDF_PARAMS.items():
        def factory(props, _cls=params_cls):
            values = {key: props[key] for key in props.keys()}
            return PhotometricBSDF(props, _cls(**values))
        mi.register_bsdf(name, factory)
    return PhotometricBSDF
