"""The photometric BSDFs against their published formulas, coded here independently with angles."""

import math

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from craternav.render import (HapkeParams, LambertParams, LunarLambertParams, make_bsdf_params, register_bsdfs,
                              select_variant)


@pytest.fixture(scope="module")
def variant():
    v = select_variant()
    register_bsdfs(v)
    return v


def _bsdf(name, **params):
    return mi.load_dict({"type": name, **params})


def _directions(i, e, psi):
    """BSDF-frame unit vectors: viewer (emergence e, azimuth 0) and Sun (incidence i, azimuth psi)."""
    wi = np.stack([np.sin(e), np.zeros_like(e), np.cos(e)], -1)
    wo = np.stack([np.sin(i) * np.cos(psi), np.sin(i) * np.sin(psi), np.cos(i)], -1)
    return wi, wo


def _eval(bsdf, wi, wo):
    si = dr.zeros(mi.SurfaceInteraction3f, len(wi))
    si.wi = mi.Vector3f(*[mi.Float(wi[:, k].astype(np.float32)) for k in range(3)])
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    wo_v = mi.Vector3f(*[mi.Float(wo[:, k].astype(np.float32)) for k in range(3)])
    return np.asarray(bsdf.eval(mi.BSDFContext(), si, wo_v)[0], dtype=float)


# -- Oracles, from the papers, written with the angles i (incidence), e (emergence), psi, g. ------------------

def lunar_lambert_oracle(i, e, g, albedo):
    """McEwen (1991): I/F = A [2 L mu0/(mu0 + mu) + (1 - L) mu0], r = (I/F) / pi."""
    a = np.degrees(g)
    L = 1 - 0.019 * a + 2.42e-4 * a**2 - 1.46e-6 * a**3
    return albedo * (2 * L * np.cos(i) / (np.cos(i) + np.cos(e)) + (1 - L) * np.cos(i)) / np.pi


def hapke_oracle(i, e, psi, g, w, b, c, theta_bar_deg, B0, h):
    """Hapke (1984) eqs. 46-51 with Hapke (2002) H and a double Henyey-Greenstein phase function."""
    def H(x):
        gam = math.sqrt(1 - w)
        r0 = (1 - gam) / (1 + gam)
        return 1 / (1 - w * x * (r0 + (1 - 2 * r0 * x) / 2 * np.log((1 + x) / x)))

    P = ((1 + c) / 2 * (1 - b * b) / (1 - 2 * b * np.cos(g) + b * b) ** 1.5
         + (1 - c) / 2 * (1 - b * b) / (1 + 2 * b * np.cos(g) + b * b) ** 1.5)
    Bg = B0 / (1 + np.tan(g / 2) / h)
    mu0, mu = np.cos(i), np.cos(e)
    if theta_bar_deg == 0:
        mu0e, mue, S = mu0, mu, 1.0
    else:
        tb = math.radians(theta_bar_deg)
        chi = 1 / math.sqrt(1 + math.pi * math.tan(tb) ** 2)
        E1 = lambda x: np.exp(-2 / math.pi / math.tan(tb) / np.tan(x))  # noqa: E731
        E2 = lambda x: np.exp(-1 / math.pi / math.tan(tb) ** 2 / np.tan(x) ** 2)  # noqa: E731
        eta = lambda x: chi * (np.cos(x) + np.sin(x) * math.tan(tb) * E2(x) / (2 - E1(x)))  # noqa: E731
        f = np.exp(-2 * np.tan(psi / 2))
        s2 = np.sin(psi / 2) ** 2
        d1 = 2 - E1(e) - psi / math.pi * E1(i)
        mu0e_1 = chi * (mu0 + np.sin(i) * math.tan(tb) * (np.cos(psi) * E2(e) + s2 * E2(i)) / d1)
        mue_1 = chi * (mu + np.sin(e) * math.tan(tb) * (E2(e) - s2 * E2(i)) / d1)
        S_1 = mue_1 / eta(e) * mu0 / eta(i) * chi / (1 - f + f * chi * mu0 / eta(i))
        d2 = 2 - E1(i) - psi / math.pi * E1(e)
        mu0e_2 = chi * (mu0 + np.sin(i) * math.tan(tb) * (E2(i) - s2 * E2(e)) / d2)
        mue_2 = chi * (mu + np.sin(e) * math.tan(tb) * (np.cos(psi) * E2(i) + s2 * E2(e)) / d2)
        S_2 = mue_2 / eta(e) * mu0 / eta(i) * chi / (1 - f + f * chi * mu / eta(e))
        first = i <= e
        mu0e, mue, S = (np.where(first, mu0e_1, mu0e_2), np.where(first, mue_1, mue_2),
                        np.where(first, S_1, S_2))
    return w / (4 * math.pi) * mu0e / (mu0e + mue) * ((1 + Bg) * P + H(mu0e) * H(mue) - 1) * S


def _random_geometry(n, seed):
    rng = np.random.default_rng(seed)
    i = np.radians(rng.uniform(2, 85, n))
    e = np.radians(rng.uniform(2, 85, n))
    psi = np.radians(rng.uniform(1, 179, n))
    wi, wo = _directions(i, e, psi)
    g = np.arccos(np.clip(np.einsum("ij,ij->i", wi, wo), -1, 1))
    return i, e, psi, g, wi, wo


def test_lambert_matches_formula(variant):
    i, e, psi, g, wi, wo = _random_geometry(200, 0)
    got = _eval(_bsdf("lambert", albedo=0.3), wi, wo)
    np.testing.assert_allclose(got, 0.3 * np.cos(i) / np.pi, rtol=1e-5)


def test_lunar_lambert_matches_mcewen(variant):
    i, e, psi, g, wi, wo = _random_geometry(400, 1)
    keep = np.degrees(g) < 120  # McEwen's polynomial is a fit for phase angles up to ~120 deg
    got = _eval(_bsdf("lunar_lambert", albedo=0.15), wi, wo)
    np.testing.assert_allclose(got[keep], lunar_lambert_oracle(i, e, g, 0.15)[keep], rtol=1e-4, atol=1e-7)
    assert np.all(got >= 0)


@pytest.mark.parametrize("params", [
    dict(w=0.3, b=0.25, c=0.5, theta_bar_deg=20.0, B0=1.0, h=0.06),
    dict(w=0.9, b=0.6, c=-0.4, theta_bar_deg=35.0, B0=2.5, h=0.2),
    dict(w=0.5, b=0.1, c=0.9, theta_bar_deg=0.0, B0=0.0, h=0.1),
])
def test_hapke_matches_formula(variant, params):
    i, e, psi, g, wi, wo = _random_geometry(600, 2)
    got = _eval(_bsdf("hapke", **params), wi, wo)
    want = hapke_oracle(i, e, psi, g, **params)
    assert np.all(np.isfinite(got)) and np.all(got >= 0)
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=1e-7)


def test_hapke_grazing_and_normal_directions_are_finite(variant):
    # Normal incidence/emergence and exact forward/backward azimuths are the limits of the formulas.
    i = np.radians([0.0, 0.0, 30.0, 60.0, 89.9, 45.0, 45.0])
    e = np.radians([0.0, 40.0, 0.0, 60.0, 89.9, 30.0, 30.0])
    psi = np.radians([0.0, 0.0, 0.0, 180.0, 90.0, 0.0, 180.0])
    wi, wo = _directions(i, e, psi)
    got = _eval(_bsdf("hapke"), wi, wo)
    assert np.all(np.isfinite(got)) and np.all(got > 0)
    # The limit at psi -> 0 and psi -> pi is continuous.
    near = _eval(_bsdf("hapke"), *_directions(i[5:], e[5:], np.radians([0.01, 179.99])))
    np.testing.assert_allclose(got[5:], near, rtol=1e-3)


@pytest.mark.parametrize("name", ["lambert", "lunar_lambert", "hapke"])
def test_reciprocity(variant, name):
    # Helmholtz reciprocity: the BRDF r / mu0 is symmetric in the two directions.
    i, e, psi, g, wi, wo = _random_geometry(300, 3)
    b = _bsdf(name)
    forward = _eval(b, wi, wo) / wo[:, 2]
    backward = _eval(b, wo, wi) / wi[:, 2]
    np.testing.assert_allclose(forward, backward, rtol=2e-4)


def test_hapke_h_function_against_chandrasekhar(variant):
    # Conservative isotropic scattering: Chandrasekhar's H(1) = 2.9078; Hapke (2002) claims < 1 % error.
    from craternav.render import hapke_h
    assert abs(float(hapke_h(mi.Float(1.0), 1.0)[0]) - 2.9078) / 2.9078 < 0.01


def test_hapke_conservative_albedo_is_one(variant):
    # w = 1, isotropic, no opposition, smooth: all light comes back, int r mu/mu0 domega = 1 (exact H);
    # Hapke's approximate H keeps that within about 1 %.
    b = _bsdf("hapke", w=1.0, b=0.0, c=0.0, theta_bar_deg=0.0, B0=0.0, h=0.1)
    n = 200
    e = (np.arange(n) + 0.5) / n * (math.pi / 2)
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * math.pi
    E, PHI = np.meshgrid(e, phi)
    for inc in (0.2, 0.8, 1.3):
        wi = np.stack([np.sin(E) * np.cos(PHI), np.sin(E) * np.sin(PHI), np.cos(E)], -1).reshape(-1, 3)
        wo = np.tile([math.sin(inc), 0.0, math.cos(inc)], (len(wi), 1))
        r = _eval(b, wi, wo)
        albedo = np.sum(r * wi[:, 2] / math.cos(inc) * np.sin(E).ravel()) * (math.pi / 2 / n) * (2 * math.pi / (2 * n))
        assert abs(albedo - 1) < 0.015, (inc, albedo)


def test_sampling_weight_is_eval_over_pdf(variant):
    b = _bsdf("hapke")
    n = 2000
    si = dr.zeros(mi.SurfaceInteraction3f, n)
    si.wi = dr.normalize(mi.Vector3f(0.3, 0.1, 0.8))
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    sampler = mi.load_dict({"type": "independent"})
    sampler.seed(0, n)
    ctx = mi.BSDFContext()
    bs, weight = b.sample(ctx, si, sampler.next_1d(), sampler.next_2d())
    value, pdf = b.eval_pdf(ctx, si, bs.wo)
    np.testing.assert_allclose(np.asarray(weight[0]) * np.asarray(pdf), np.asarray(value[0]), rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(np.asarray(bs.pdf), np.asarray(b.pdf(ctx, si, bs.wo)), rtol=1e-6)


def test_below_horizon_is_black(variant):
    wi = np.array([[0.0, 0.0, 1.0], [0.0, 0.6, -0.8]])
    wo = np.array([[0.0, 0.6, -0.8], [0.0, 0.0, 1.0]])
    for name in ("lambert", "lunar_lambert", "hapke"):
        assert np.all(_eval(_bsdf(name), wi, wo) == 0)


def test_params_validated():
    assert make_bsdf_params("hapke", {"w": 0.5}) == HapkeParams(w=0.5)
    assert make_bsdf_params("lambert") == LambertParams()
    assert make_bsdf_params("lunar_lambert", {"albedo": 0.2}) == LunarLambertParams(albedo=0.2)
    with pytest.raises(ValueError, match="bsdf: .*'phong'"):
        make_bsdf_params("phong")
    with pytest.raises(ValueError, match="bsdf_params: .*'albedo'"):
        make_bsdf_params("hapke", {"albedo": 0.3})
    with pytest.raises(ValueError, match=r"bsdf: .*\['hapke'\]"):  # a list is no law's name (once a TypeError)
        make_bsdf_params(["hapke"])
    with pytest.raises(ValueError, match="bsdf_params: expected a table of the law's parameters, got 'w=0.5'"):
        make_bsdf_params("hapke", "w=0.5")
    with pytest.raises(ValueError, match="w: "):
        HapkeParams(w=0.0)
    with pytest.raises(ValueError, match="theta_bar_deg"):
        HapkeParams(theta_bar_deg=75)
    with pytest.raises(ValueError, match="albedo"):
        LambertParams(albedo=1.5)


@pytest.mark.parametrize("name", ["lambert", "lunar_lambert", "hapke"])
def test_stock_path_tracer_under_uniform_sky_gives_the_albedo(variant, name):
    # Mitsuba's own path tracer (BSDF sampling + emitter sampling + MIS) under a sky of radiance 1 must
    # return the directional-hemispherical reflectance int r(wi, wo) domega_o: checks sample/pdf/eval together.
    scene = mi.load_dict({
        "type": "scene",
        "integrator": {"type": "path", "max_depth": 2},
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}},
        "plane": {"type": "rectangle", "to_world": mi.ScalarTransform4f().scale(100.0), "bsdf": {"type": name}},
        "sensor": {"type": "perspective", "fov": 2.0,
                   "to_world": mi.ScalarTransform4f().look_at(origin=[0, -30, 30], target=[0, 0, 0], up=[0, 0, 1]),
                   "film": {"type": "hdrfilm", "width": 4, "height": 4, "pixel_format": "luminance"},
                   "sampler": {"type": "independent", "sample_count": 4096}},
    })
    measured = float(np.mean(np.asarray(mi.render(scene, seed=1))))
    n = 200
    theta = (np.arange(n) + 0.5) / n * (math.pi / 2)
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * math.pi
    T, P = np.meshgrid(theta, phi)
    wo = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    wi = np.tile([0.0, -math.sqrt(0.5), math.sqrt(0.5)], (len(wo), 1))
    albedo = np.sum(_eval(_bsdf(name), wi, wo) * np.sin(T).ravel()) * (math.pi / 2 / n) * (math.pi / n)
    assert measured == pytest.approx(albedo, rel=0.01)
