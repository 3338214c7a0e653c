"""Terrain generation: the catalogue agrees with the DEM, populations, morphology laws, determinism, bad input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from craternav.terrain import Population, TerrainParams, generate, grid_origin, sample_population, stamp_craters
from craternav.terrain.catalogue import bilinear
from craternav.terrain.morphology import crater_shapes, degraded_profiles, fresh_profile, radial_diffusion
from craternav.terrain.population import chronology_n1, cumulative_density
from craternav.terrain.relief import fractal_relief, rms_deviation

SMALL = dict(size_px=256)


@pytest.fixture(scope="module")
def tile():
    return generate(TerrainParams(**SMALL), seed=11)


def _cells(terrain):
    h, w = terrain.dem.shape
    x0, y0 = terrain.origin_m
    return x0 + np.arange(w) * terrain.spacing_m, y0 - np.arange(h) * terrain.spacing_m


def _measured(terrain, i):
    """Independent measurements on DEM cells (no bilinear rays): crest radius, annulus plane normal, rim z."""
    c = terrain.catalogue
    sp = terrain.spacing_m
    xs, ys = _cells(terrain)
    cx, cy, r_cat = c.x[i], c.y[i], c.radius[i]
    near = (np.abs(xs - cx) < 1.8 * r_cat + 2 * sp)[None, :] & (np.abs(ys - cy) < 1.8 * r_cat + 2 * sp)[:, None]
    rows, cols = np.nonzero(near)
    dx, dy = xs[cols] - cx, ys[rows] - cy
    r = np.hypot(dx, dy)
    zc = terrain.dem[rows, cols].astype(float)
    above = zc - (c.z[i] - (c.nx[i] * dx + c.ny[i] * dy) / c.nz[i])
    bins = np.arange(0.5 * r_cat, 1.6 * r_cat, 0.5 * sp)
    idx = np.digitize(r, bins)
    means = np.array([above[idx == k].mean() if np.any(idx == k) else -np.inf for k in range(1, len(bins))])
    crest = 0.5 * (bins[:-1] + bins[1:])[int(np.argmax(means))]
    ring = np.abs(r - r_cat) < 0.75 * sp
    a = np.column_stack([np.ones(ring.sum()), dx[ring], dy[ring]])
    coef = np.linalg.lstsq(a, zc[ring], rcond=None)[0]
    n = np.array([-coef[1], -coef[2], 1.0])
    return crest, n / np.linalg.norm(n), coef[0]


# --- the catalogue agrees with the DEM -------------------------------------------------------------------------

def test_surviving_craters_are_a_usable_map(tile):
    s = tile.surviving
    assert len(s) >= 50
    assert np.all(np.isfinite(s.centers)) and np.all(np.isfinite(s.normals))
    np.testing.assert_allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-9)
    assert np.all(s.nz > 0)
    assert not np.any(s.destroyed | s.erased | s.obscured) and np.all(s.in_tile)
    x_lo, x_hi, y_lo, y_hi = tile.extent_m
    assert np.all((s.x - s.radius >= x_lo) & (s.x + s.radius <= x_hi))
    assert np.all((s.y - s.radius >= y_lo) & (s.y + s.radius <= y_hi))


def test_depth_at_centre_matches_rim(tile):
    s = tile.surviving
    simple = ~s.complex
    measured = s.z[simple] - tile.height_at(s.x[simple], s.y[simple])
    rel = np.abs(measured - s.depth[simple]) / s.depth[simple]
    assert np.median(rel) < 0.02
    assert np.mean(rel < 0.1) >= 0.95
    assert np.all(measured > 0)


def test_rim_position_matches_diameter(tile):
    c = tile.catalogue
    sp = tile.spacing_m
    idx = np.flatnonzero(c.surviving & (c.radius >= 3 * sp))
    assert len(idx) >= 30
    err = np.array([abs(_measured(tile, i)[0] - c.radius[i]) for i in idx])
    tol = np.maximum(1.5 * sp, 0.15 * c.radius[idx])
    assert np.mean(err <= tol) >= 0.95
    assert np.median(err) <= sp


def test_rim_normals_and_heights_match_surface(tile):
    c = tile.catalogue
    idx = np.flatnonzero(c.surviving & (c.radius >= 3 * tile.spacing_m))
    ang, dz = [], []
    for i in idx:
        _, n, z = _measured(tile, i)
        ang.append(np.degrees(np.arccos(np.clip(n @ c.normals[i], -1, 1))))
        dz.append(abs(z - c.z[i]) / c.depth[i])
    assert np.percentile(ang, 95) < 1.0
    assert np.percentile(dz, 95) < 0.1
    # The normals carry real information: the rims are tilted by the relief, by degrees, not all vertical.
    assert np.percentile(np.degrees(np.arccos(c.nz[idx])), 90) > 1.0


def test_destroyed_and_overprinting():
    params = TerrainParams(**SMALL, relief_rms_m=0.0)
    shape = (params.size_px, params.size_px)
    # A small old crater under the rim of a big young one is destroyed; the young one survives.
    dem = np.zeros(shape, np.float32)
    cat = stamp_craters(dem, Population([30.0, 120.0], [55.0, 0.0], [0.0, 0.0], [0.0, 0.0]), params)
    assert cat.destroyed.tolist() == [True, False] and cat.surviving.tolist() == [False, True]
    # A small young crater on the flat floor of a big old one: both rims stand.
    dem = np.zeros(shape, np.float32)
    cat = stamp_craters(dem, Population([200.0, 16.0], [0.0, 2.0], [0.0, -1.0], [0.0, 0.0]), params)
    assert cat.surviving.tolist() == [True, True]
    # Formation order matters: the later crater's floor is below the earlier one's at the young centre.
    assert cat.z[1] < cat.z[0]


def test_erased_craters_are_not_on_the_map():
    params = TerrainParams(**SMALL, production="neukum", age_model="production", min_diameter_m=12.0,
                           surface_age_gyr=1.0, diffusivity_m2_myr=0.05)
    c = generate(params, seed=3).catalogue
    assert c.erased.sum() > 0
    assert np.all(c.depth_fraction[c.erased] < params.min_visible_depth_fraction)
    assert not np.any(c.surviving & c.erased)
    assert c.surviving.sum() > 0


def test_craters_that_diffusion_flattens_to_a_point_are_erased_not_a_singular_rim_plane():
    """At the default diffusivity, an old small crater's profile peaks at its centre: a crest of radius 0, whose
    rim plane's 64 samples fall on one point (np.linalg.solve raised on it, for every seed)."""
    params = TerrainParams(**SMALL, production="neukum", age_model="production")
    c = generate(params, seed=0).catalogue
    # 3.5 Gyr at 5.5 m^2/Myr flatten nearly every crater of this tile (16-102 m).
    assert c.erased.sum() > 0.99 * len(c.erased) and not np.any(c.surviving & c.erased)


# --- populations ---------------------------------------------------------------------------------------------

def _cumulative_slope(d, lo, hi):
    """Least-squares slope of log N(>D) against log D over the sample's diameters in [lo, hi]."""
    d = np.sort(d)[::-1]
    n = np.arange(1, d.size + 1)
    m = (d >= lo) & (d <= hi)
    return -np.polyfit(np.log10(d[m]), np.log10(n[m]), 1)[0]


@pytest.mark.parametrize("slope", [1.6, 2.0, 2.8])
def test_power_law_population_follows_slope(slope):
    params = TerrainParams(size_px=4096, spacing_m=2.0, min_diameter_m=20.0, max_diameter_m=2000.0,
                           power_law_slope=slope, power_law_n1_km2=0.1)
    pop = sample_population(params, np.random.default_rng(5), lambda d: np.full(d.shape, 1.0))
    area = (params.width_m / 1e3) ** 2
    expected = area * float(np.subtract(*cumulative_density([20.0, 2000.0], params)))
    assert abs(len(pop) - expected) < 5 * np.sqrt(expected)
    fitted = _cumulative_slope(pop.diameter_m, 20.0, 200.0)
    assert abs(fitted - slope) < 4 * slope / np.sqrt(len(pop)) + 0.02
    assert pop.diameter_m.min() >= 20.0 and pop.diameter_m.max() <= 2000.0


def test_neukum_population_follows_production_function():
    params = TerrainParams(size_px=4096, spacing_m=2.0, production="neukum", age_model="production",
                           min_diameter_m=10.0, max_diameter_m=1000.0, surface_age_gyr=0.5)
    pop = sample_population(params, np.random.default_rng(9), lambda d: np.full(d.shape, np.inf))
    d = np.sort(pop.diameter_m)
    n_lo, n_hi = cumulative_density([10.0, 1000.0], params)
    cdf = (n_lo - cumulative_density(d, params)) / (n_lo - n_hi)
    ks = np.max(np.abs(cdf - np.arange(1, d.size + 1) / d.size))
    assert ks < 1.63 / np.sqrt(d.size)
    # The cumulative slope over 10-40 m is the production function's there (about -3.1), not a fixed power law.
    lo, hi = 10.0, 40.0
    analytic = -np.log10(np.divide(*cumulative_density([hi, lo], params))) / np.log10(hi / lo)
    assert abs(_cumulative_slope(d, lo, hi) - analytic) < 0.05
    # Ages follow the chronology: the share formed in the last 0.1 Gyr is N1(0.1) / N1(0.5).
    share = np.mean(pop.age_myr <= 100.0)
    expect = chronology_n1(0.1, params.constants.chronology) / chronology_n1(0.5, params.constants.chronology)
    assert abs(share - expect) < 4 * np.sqrt(expect * (1 - expect) / len(pop))
    assert np.all(np.diff(pop.age_myr) <= 0)


def test_equilibrium_ages_cover_visible_lifetime():
    params = TerrainParams(**SMALL)
    c = generate(params, seed=4).catalogue
    assert not c.erased.any()
    f = c.depth_fraction
    # Every size holds fresh and subdued craters.
    assert f.max() > 0.9 and np.percentile(f, 10) < 0.35 and f.min() >= params.min_visible_depth_fraction - 1e-9


# --- morphology ----------------------------------------------------------------------------------------------

def _stamp_alone(params, d, age=0.0):
    dem = np.zeros((params.size_px, params.size_px), np.float32)
    cat = stamp_craters(dem, Population([d], [0.7], [-0.3], [age]), params)
    return dem, cat


@pytest.mark.parametrize("d", [24.0, 80.0, 200.0])
def test_fresh_simple_crater_laws_on_the_dem(d):
    params = TerrainParams(size_px=320, relief_rms_m=0.0)
    dem, cat = _stamp_alone(params, d)
    d_km = d / 1e3
    depth_law, rim_law = 0.196 * d_km ** 1.010 * 1e3, 0.036 * d_km ** 1.014 * 1e3
    shape = crater_shapes(np.array([d]), params)
    assert shape.depth_m[0] == pytest.approx(depth_law, rel=1e-12)
    assert shape.rim_height_m[0] == pytest.approx(rim_law, rel=1e-12)
    assert cat.rim_height[0] == pytest.approx(rim_law, rel=1e-12)
    # Measured on the DEM, whose cells sample the sharp rim crest: allow the grid's share of the diameter.
    sp = params.spacing_m
    assert cat.depth[0] == pytest.approx(depth_law, rel=0.02 + sp / d)
    assert cat.diameter[0] == pytest.approx(d)
    x0, y0 = grid_origin(dem.shape, sp)
    xs, ys = x0 + np.arange(dem.shape[1]) * sp, y0 - np.arange(dem.shape[0]) * sp
    r = np.hypot(xs[None, :] - 0.7, ys[:, None] + 0.3)
    crest = dem[np.abs(r - d / 2) < sp].max()
    floor = bilinear(dem, sp, (x0, y0), 0.7, -0.3)
    assert crest - floor == pytest.approx(depth_law, rel=0.04)
    assert crest == pytest.approx(rim_law, rel=0.1)  # rim above the flat pre-impact ground
    # The stamp touches only its own window (3 R): the cost follows the area craters cover.
    assert not np.any(dem[r > 3 * d / 2 + sp])
    assert np.abs(dem[r > 2.5 * d / 2]).max() < 0.05 * rim_law  # tapered out towards 3 R


def test_complex_crater_has_flat_floor_and_central_peak():
    params = TerrainParams(size_px=256, spacing_m=400.0, relief_rms_m=0.0)
    d = 40_000.0
    s = crater_shapes(np.array([d]), params)[0]
    assert bool(s.complex_)
    d_km = d / 1e3
    assert s.depth_m == pytest.approx(1.044 * d_km ** 0.301 * 1e3)
    assert s.rim_height_m == pytest.approx(0.236 * d_km ** 0.399 * 1e3)
    f = float(s.floor_fraction)
    assert f == pytest.approx(min(0.187 * d_km ** 1.249, 0.9 * d_km) / d_km)
    rho = np.array([0.0, 0.6 * f, 0.9 * f, 1.0])
    p = fresh_profile(rho, s)
    floor = s.rim_height_m - s.depth_m
    assert p[0] == pytest.approx(floor + s.peak_height_m)
    assert p[1] == pytest.approx(floor) and p[2] == pytest.approx(floor)
    assert p[3] == pytest.approx(s.rim_height_m)
    dem, cat = _stamp_alone(params, d)
    assert cat.complex[0] and cat.surviving[0]
    centre = bilinear(dem, params.spacing_m, grid_origin(dem.shape, params.spacing_m), 0.7, -0.3)
    assert centre > cat.z[0] - cat.depth[0] + 0.5 * s.peak_height_m


def test_mars_laws_and_transition():
    moon, mars = TerrainParams(), TerrainParams(body="mars")
    d = np.array([1000.0, 9000.0])
    sm = crater_shapes(d, mars)
    assert sm.depth_m[0] == pytest.approx(0.14 * 1.0 ** 0.90 * 1e3)
    assert sm.depth_m[1] == pytest.approx(0.25 * 9.0 ** 0.49 * 1e3)
    assert sm.complex_.tolist() == [False, True]
    assert crater_shapes(d, moon).complex_.tolist() == [False, False]
    c = generate(dataclasses.replace(mars, **SMALL), seed=1).catalogue
    assert c.surviving.sum() > 20


def test_radial_diffusion_is_the_2d_gaussian_convolution():
    # A 2-D Gaussian of std s0 convolved with one of std sigma: std sqrt(s0^2 + sigma^2), peak s0^2 / (s0^2 + sigma^2).
    sigma, s0 = 1.0, 1.7
    r = np.arange(200) * sigma / 4
    got = radial_diffusion(np.exp(-r ** 2 / (2 * s0 ** 2)))
    s2 = s0 ** 2 + sigma ** 2
    np.testing.assert_allclose(got, s0 ** 2 / s2 * np.exp(-r ** 2 / (2 * s2)), atol=2e-3)
    np.testing.assert_allclose(radial_diffusion(np.ones(50))[:20], 1.0, atol=1e-12)


def test_degradation_softens_with_age():
    params = TerrainParams(size_px=256, relief_rms_m=0.0)
    fractions = [_stamp_alone(params, 60.0, age)[1].depth_fraction[0] for age in (0.0, 2.0, 8.0, 20.0)]
    assert fractions[0] == 1.0
    assert all(a > b for a, b in zip(fractions, fractions[1:]))
    # Fassett and Thomson (2014), kappa = 5.5 m^2/Myr for 3 Gyr: a 1 km crater keeps ~52 % of its depth, a 300 m
    # one ~7 %; this profile shape gives the same picture.
    s = crater_shapes(np.array([1000.0, 300.0]), params)
    kept = [p.depth_m for p in degraded_profiles(s, np.full(2, np.sqrt(2 * 5.5 * 3000.0)))] / s.depth_m
    assert 0.45 < kept[0] < 0.7 and 0.03 < kept[1] < 0.12


# --- relief --------------------------------------------------------------------------------------------------

def test_fractal_relief_roughness_and_hurst():
    relief, texture = fractal_relief(512, 2.0, 0.8, 0.5, 16.0, np.random.default_rng(0), texture_wavelength_m=16.0)
    z = relief + texture
    assert z.dtype == np.float32 and abs(float(z.mean())) < 1e-3
    assert rms_deviation(z, 8) == pytest.approx(0.5, rel=1e-4)
    h = np.log(rms_deviation(z, 32) / rms_deviation(z, 4)) / np.log(8)
    assert h == pytest.approx(0.8, abs=0.1)
    # The split is the same surface: without texture the relief alone is the whole fBm.
    whole, none = fractal_relief(512, 2.0, 0.8, 0.5, 16.0, np.random.default_rng(0))
    assert not np.any(none)
    np.testing.assert_allclose(z, whole, atol=1e-5)
    # The texture holds only the short wavelengths: its roughness saturates past the cut-off, the relief's grows.
    assert rms_deviation(texture, 64) < 1.1 * rms_deviation(texture, 8)
    assert rms_deviation(relief, 64) > 3 * rms_deviation(relief, 8)
    flat = fractal_relief(64, 2.0, 0.8, 0.0, 16.0, np.random.default_rng(0), 16.0)
    assert not np.any(flat[0]) and not np.any(flat[1])


# --- determinism ---------------------------------------------------------------------------------------------

def test_same_seed_same_bytes_other_seed_differs(tile):
    again = generate(TerrainParams(**SMALL), seed=11)
    assert again.dem.tobytes() == tile.dem.tobytes()
    assert again.catalogue.to_csv() == tile.catalogue.to_csv()
    other = generate(TerrainParams(**SMALL), seed=12)
    assert other.dem.tobytes() != tile.dem.tobytes()
    assert other.catalogue.to_csv() != tile.catalogue.to_csv()


# --- bad input -----------------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, name", [
    (dict(size_px=0), "size_px"), (dict(size_px=-5), "size_px"), (dict(size_px=8), "size_px"),
    (dict(size_px=256.0), "size_px"), (dict(size_px=True), "size_px"), (dict(size_px=10**7), "size_px"),
    (dict(spacing_m=0.0), "spacing_m"), (dict(spacing_m=-2.0), "spacing_m"),
    (dict(spacing_m=float("nan")), "spacing_m"),
    (dict(body="venus"), "body"), (dict(production="gaussian"), "production"), (dict(age_model="old"), "age_model"),
    (dict(min_diameter_m=0.0), "min_diameter_m"), (dict(min_diameter_m=-10.0), "min_diameter_m"),
    (dict(min_diameter_m=1.0), "min_diameter_m"), (dict(max_diameter_m=5000.0), "max_diameter_m"),
    (dict(min_diameter_m=100.0, max_diameter_m=50.0), "min_diameter_m"),
    (dict(min_diameter_m=100.0, max_diameter_m=100.0), "min_diameter_m"),
    (dict(production="neukum", min_diameter_m=5.0, spacing_m=1.0), "min_diameter_m"),
    (dict(production="neukum", body="mars", min_diameter_m=12.0), "min_diameter_m"),
    (dict(production="neukum", body="mars", size_px=1024, spacing_m=500.0, max_diameter_m=400e3), "max_diameter_m"),
    (dict(production="neukum", surface_age_gyr=5.0), "surface_age_gyr"),
    (dict(surface_age_gyr=0.0), "surface_age_gyr"), (dict(power_law_slope=0.0), "power_law_slope"),
    (dict(power_law_n1_km2=-1.0), "power_law_n1_km2"), (dict(hurst=0.0), "hurst"), (dict(hurst=1.5), "hurst"),
    (dict(relief_rms_m=-1.0), "relief_rms_m"), (dict(relief_baseline_m=0.0), "relief_baseline_m"),
    (dict(size_px=64, spacing_m=1e-9), "relief_baseline_m"),  # a baseline that no longer fits on the tile
    (dict(texture_wavelength_m=-1.0), "texture_wavelength_m"),
    (dict(diffusivity_m2_myr=-1.0), "diffusivity_m2_myr"),
    (dict(min_visible_depth_fraction=0.0), "min_visible_depth_fraction"),
    (dict(min_visible_depth_fraction=1.0), "min_visible_depth_fraction"),
    (dict(transition_diameter_m=0.0), "transition_diameter_m"), (dict(max_craters=0), "max_craters"),
    # The one the user gave is named, not a default; lists are no names (once a TypeError); heights overflow.
    (dict(max_diameter_m=4.0), "max_diameter_m"), (dict(body=["moon"]), "body"),
    (dict(production=["neukum"]), "production"), (dict(spacing_m=1e100), "spacing_m"),
    (dict(size_px=np.bool_(True)), "size_px"),
])
def test_bad_parameters_name_themselves(kwargs, name):
    with pytest.raises(ValueError, match=rf"^{name}: expected ") as err:
        TerrainParams(**kwargs)
    assert "\n" not in str(err.value)


def test_numpy_scalars_are_the_numbers_they_hold():
    params = TerrainParams(size_px=np.int64(256), spacing_m=np.float32(2.0), hurst=np.float64(0.8))
    assert params == TerrainParams(size_px=256, spacing_m=2.0, hurst=0.8)
    assert type(params.size_px) is int and type(params.spacing_m) is float


def test_neukum_defaults_start_where_the_function_does():
    assert TerrainParams(production="neukum").diameter_range_m[0] == 10.0
    assert TerrainParams(production="neukum", body="mars").diameter_range_m[0] == 15.0
    assert TerrainParams(production="neukum", spacing_m=5.0).diameter_range_m[0] == 20.0


def test_bad_generate_arguments():
    with pytest.raises(ValueError, match="^seed: expected"):
        generate(TerrainParams(**SMALL), seed=-1)
    with pytest.raises(ValueError, match="^seed: expected"):
        generate(TerrainParams(**SMALL), seed=1.5)
    with pytest.raises(ValueError, match="^params: expected"):
        generate({"size_px": 256}, seed=1)
    with pytest.raises(ValueError, match="^max_craters: expected"):
        generate(TerrainParams(**SMALL, max_craters=10), seed=1)
    with pytest.raises(ValueError, match="^power_law_slope: expected a slope whose crater density is finite"):
        generate(TerrainParams(size_px=64, power_law_slope=1e3), seed=1)  # its density overflows to NaN
    with pytest.raises(ValueError, match="^age_myr: expected"):
        Population([10.0, 10.0], [0.0, 0.0], [0.0, 0.0], [1.0, 2.0])


# --- second-round checks: stamping geometry, flags and laws against closed forms ------------------------------

def _cell_grid(n, sp):
    x0, y0 = grid_origin((n, n), sp)
    return np.meshgrid(x0 + np.arange(n) * sp, y0 - np.arange(n) * sp)


def test_crater_on_an_inclined_plane_is_its_fresh_profile_laid_on_that_plane():
    """A fresh crater on the plane z = p0 + gx x + gy y (no relief) replaces the plane with itself, so the DEM is the
    plane plus ``fresh_profile(r / R)`` at every cell, where the tile's east edge cuts its 3 R window too; its rim
    plane's normal is the plane's, (-gx, -gy, 1) normalised, and its z the plane's height at the rim centre plus the
    rim height (the crest lies on a plane parallel to the ground), less what the grid's sampling of the crest takes."""
    params = TerrainParams(size_px=128, relief_rms_m=0.0)
    X, Y = _cell_grid(128, params.spacing_m)
    gx, gy, p0 = 0.06, -0.04, 3.0
    plane = p0 + gx * X + gy * Y
    dem = plane.astype(np.float32)
    # The window (3 R = 60 m) reaches past the east edge (x = 127 m); the rim (R = 20 m) stays on the tile.
    d, cx, cy = 40.0, 90.3, -20.6
    cat = stamp_craters(dem, Population([d], [cx], [cy], [0.0]), params)
    s = crater_shapes(np.array([d]), params)[0]
    want = plane + fresh_profile(np.hypot(X - cx, Y - cy) / (d / 2), s)
    np.testing.assert_allclose(dem, want, rtol=0, atol=2e-3)
    assert cat.in_tile[0] and not cat.destroyed[0] and cat.surviving[0]
    n = np.array([-gx, -gy, 1.0]) / np.linalg.norm([-gx, -gy, 1.0])
    assert np.degrees(np.arccos(np.clip(cat.normals[0] @ n, -1, 1))) < 0.2
    # The DEM's 2 m cells sample the sharp crest (R = 10 cells) below its peak: z is within the rim height's top 40 %.
    ground, h = p0 + gx * cx + gy * cy, float(s.rim_height_m)
    assert ground + 0.6 * h < cat.z[0] <= ground + h


def test_destroyed_flag_looks_where_the_old_rim_is():
    """An old crater whose whole rim lies inside a later, larger crater is destroyed; the test looks at the old rim's
    own place (x east, y north), so the pair is placed off the diagonals where a swap of x and y would go unseen."""
    params = TerrainParams(**SMALL, relief_rms_m=0.0)
    dem = np.zeros((params.size_px,) * 2, np.float32)
    # Old D = 30 m at (95, -30): its rim spans 40-70 m from the young crater's centre (40, -30), inside the 75 m
    # (1.25 R) where the young crater replaces more than half of the old surface.
    cat = stamp_craters(dem, Population([30.0, 120.0], [95.0, 40.0], [-30.0, -30.0], [0.0, 0.0]), params)
    assert cat.destroyed.tolist() == [True, False] and cat.surviving.tolist() == [False, True]
    # The same old crater with the young one far away survives.
    dem = np.zeros((params.size_px,) * 2, np.float32)
    cat = stamp_craters(dem, Population([30.0, 120.0], [95.0, -150.0], [-30.0, 120.0], [0.0, 0.0]), params)
    assert cat.destroyed.tolist() == [False, False]


def test_fresh_exterior_is_rim_uplift_plus_mcgetchin_ejecta():
    """Outside the rim and up to 2 R the fresh profile is ``(h - e) rho^-4.2 + e rho^-3`` (uplift and ejecta, the
    module's references), with McGetchin et al.'s ejecta thickness at the rim ``e = 0.14 R^0.74`` m (R the rim
    radius in metres), capped at half the rim height."""
    params = TerrainParams()
    d = np.array([1000.0, 3000.0, 10000.0])
    s = crater_shapes(d, params)
    rim = 0.036 * (d / 1e3) ** 1.014 * 1e3
    np.testing.assert_allclose(s.ejecta_m, np.minimum(0.14 * (d / 2) ** 0.74, 0.5 * rim), rtol=1e-12)
    assert np.all(s.ejecta_m < 0.5 * rim)  # the law itself, not the cap, at these sizes
    rho = np.array([1.2, 1.5, 2.0])
    for k in range(len(d)):
        h, e = rim[k], s.ejecta_m[k]
        np.testing.assert_allclose(fresh_profile(rho, s[k]), (h - e) * rho ** -4.2 + e * rho ** -3.0, rtol=1e-12)


def test_texture_is_the_surface_high_passed_at_its_wavelength_in_metres():
    """The texture is the fBm surface filtered by ``1 - exp(-(k lambda)^2 / 2)`` with k in cycles per metre and
    lambda = texture_wavelength_m: the ratio of the two spectra is that filter, whatever the cell size."""
    n, sp, lam = 128, 2.5, 16.0
    relief, texture = fractal_relief(n, sp, 0.8, 0.5, 16.0, np.random.default_rng(2), texture_wavelength_m=lam)
    whole = np.fft.rfft2((relief + texture).astype(float))
    part = np.fft.rfft2(texture.astype(float))
    k2 = np.fft.fftfreq(n, d=sp)[:, None] ** 2 + np.fft.rfftfreq(n, d=sp)[None, :] ** 2
    want = 1 - np.exp(-k2 * lam ** 2 / 2)
    big = np.abs(whole) > 1e-3 * np.abs(whole).max()
    assert big.sum() > 1000
    np.testing.assert_allclose((part / whole)[big].real, want[big], atol=2e-3)
    np.testing.assert_allclose((part / whole)[big].imag, 0.0, atol=2e-3)


def test_craters_drawn_no_deeper_than_twice_the_relief_at_their_diameter_are_obscured():
    """A crater is a map crater only if its depth exceeds RELIEF_PROMINENCE (2) times the base relief's RMS
    deviation at its diameter, ``nu(D) = relief_rms_m (D / relief_baseline_m)^H``: here, on flat ground, only that
    rule changes between two relief settings on either side of it."""
    from craternav.terrain.generate import RELIEF_PROMINENCE

    d = 40.0
    depth = float(crater_shapes(np.array([d]), TerrainParams()).depth_m[0])
    flags = {}
    for factor in (0.8, 1.25):  # depth = factor x 2 nu(D): 0.8 hides it, 1.25 keeps it
        rms = depth / (RELIEF_PROMINENCE * factor * (d / 17.0) ** 0.8)
        params = TerrainParams(**SMALL, relief_rms_m=rms, relief_baseline_m=17.0, hurst=0.8)
        cat = stamp_craters(np.zeros((params.size_px,) * 2, np.float32), Population([d], [3.0], [-7.0], [0.0]), params)
        flags[factor] = (bool(cat.obscured[0]), bool(cat.surviving[0]))
    assert flags == {0.8: (True, False), 1.25: (False, True)}


def test_crater_centres_are_uniform_over_the_tile():
    """sample_population draws centres uniformly over the tile, which is centred on world (0, 0): x and y lie in
    [-W/2, W/2], reach to within 2 % of its edges and pass a Kolmogorov-Smirnov test against the uniform law."""
    params = TerrainParams(size_px=512, spacing_m=2.0, min_diameter_m=8.0, max_diameter_m=100.0)
    pop = sample_population(params, np.random.default_rng(1), lambda d: np.full(d.shape, 1.0))
    half, n = params.width_m / 2, len(pop)
    assert n > 500
    for c in (pop.x_m, pop.y_m):
        assert -half <= c.min() < -0.98 * half and 0.98 * half < c.max() <= half
        u = np.sort((c + half) / (2 * half))
        ks = max(np.max(np.arange(1, n + 1) / n - u), np.max(u - np.arange(n) / n))
        assert ks < 1.63 / np.sqrt(n)


def test_a_crater_beside_the_tile_lays_its_ejecta_on_it():
    """A crater centred about 1.5 radii beyond the tile's edge excavates no cell of it, but its ejecta reach the
    edge and thin away from it; nothing of the tile is replaced (it used to raise IndexError)."""
    params = TerrainParams(size_px=128, relief_rms_m=0)
    dem = np.zeros((128, 128), np.float32)
    cat = stamp_craters(dem, Population([20.0], [143.0], [0.0], [0.0]), params)
    assert not cat.in_tile[0] and np.isfinite(dem).all()
    assert dem.min() >= 0 and dem[64, -1] > 0.05 and dem[64, -1] > dem[64, -4] > 0 == dem[64, 0]
