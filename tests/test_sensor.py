"""The EMVA 1288 sensor model: its mean and variance follow its parameters."""

import math
import os

import cv2
import numpy as np
import pytest

from craternav.render import SensorParams, auto_exposure_s, expose, fixed_pattern, photon_rate, write_png16


def _params(**kw):
    base = dict(exposure_s=1e-3, psf_sigma_px=0.0, read_noise_e=4.0, dark_current_e_s=2000.0,
                gain_dn_per_e=0.25, dark_offset_dn=50.0, full_well_e=30000.0, bit_depth=14)
    base.update(kw)
    return SensorParams(**base)


def _radiance_for_electrons(electrons, p):
    """Radiance whose photo-electrons during the exposure are ``electrons``."""
    per_unit = photon_rate(np.ones((1, 1)), p)[0, 0] * p.quantum_efficiency * p.exposure_s
    return electrons / per_unit


def test_photon_rate_camera_equation():
    p = SensorParams(pixel_pitch_m=10e-6, f_number=2.0, optics_transmittance=1.0, wavelength_m=500e-9)
    # E = pi L / (4 N^2) = pi / 16 W/m^2 for L = 1; times 1e-10 m^2 over h c / lambda.
    want = math.pi / 16 * 1e-10 / (6.62607015e-34 * 299792458.0 / 500e-9)
    assert photon_rate(np.ones((2, 2)), p)[0, 0] == pytest.approx(want, rel=1e-12)


@pytest.mark.parametrize("signal_e", [0.0, 200.0, 5000.0, 20000.0])
def test_mean_and_variance_follow_emva(signal_e):
    p = _params()
    radiance = np.full((256, 256), _radiance_for_electrons(signal_e, p))
    y = expose(radiance, p, seed=1).astype(float)
    mu_e = signal_e + p.dark_current_e_s * p.exposure_s
    mean_want = p.gain_dn_per_e * mu_e + p.dark_offset_dn
    var_want = p.gain_dn_per_e**2 * (p.read_noise_e**2 + mu_e) + 1 / 12
    n = y.size
    assert abs(y.mean() - mean_want) < 5 * math.sqrt(var_want / n) + 1e-3
    assert abs(y.var() / var_want - 1) < 5 * math.sqrt(2 / n)


def test_photon_transfer_slope_is_gain():
    # EMVA 1288 photon transfer: sigma_y^2 - sigma_dark^2 = K (mu_y - mu_dark).
    p = _params(gain_dn_per_e=0.4, read_noise_e=6.0)
    dark = expose(np.zeros((256, 256)), p, seed=2).astype(float)
    lit = expose(np.full((256, 256), _radiance_for_electrons(8000.0, p)), p, seed=3).astype(float)
    slope = (lit.var() - dark.var()) / (lit.mean() - dark.mean())
    assert slope == pytest.approx(0.4, rel=0.03)


def test_full_well_and_adc_clip():
    p = _params()
    sat = expose(np.full((64, 64), _radiance_for_electrons(1e6, p)), p, seed=0).astype(float)
    assert sat.mean() == pytest.approx(p.gain_dn_per_e * p.full_well_e + p.dark_offset_dn, abs=0.2)
    hot = _params(gain_dn_per_e=2.0, bit_depth=12)
    y = expose(np.full((64, 64), _radiance_for_electrons(1e5, hot)), hot, seed=0)
    assert y.dtype == np.uint16 and np.all(y == 4095)


def test_seeded_and_reproducible():
    p = _params()
    r = np.random.default_rng(0).uniform(0, _radiance_for_electrons(10000.0, p), (64, 64))
    np.testing.assert_array_equal(expose(r, p, seed=7), expose(r, p, seed=7))
    assert np.any(expose(r, p, seed=7) != expose(r, p, seed=8))


def test_psf_blurs_and_conserves_light():
    p = _params(psf_sigma_px=1.5, read_noise_e=0.0, dark_current_e_s=0.0, dark_offset_dn=0.0, gain_dn_per_e=1.0)
    radiance = np.zeros((41, 41))
    radiance[20, 20] = _radiance_for_electrons(1e5, p)  # peak ~7000 e- after the blur: no clipping
    total = sum(expose(radiance, p, seed=s).astype(float) for s in range(4)) / 4
    assert total.sum() == pytest.approx(1e5, rel=0.01)
    v, u = np.mgrid[:41, :41] - 20
    w = total / total.sum()
    assert np.sum(w * u**2) == pytest.approx(1.5**2, rel=0.05)


def test_fixed_pattern_noise_is_fixed_across_frames():
    p = _params(prnu=0.02, dsnu_e=5.0, pattern_seed=3)
    gain, offset = fixed_pattern((128, 128), p)
    assert gain.std() == pytest.approx(0.02, rel=0.05)
    again = fixed_pattern((128, 128), SensorParams(**p.__dict__))
    assert again[0] is gain and not gain.flags.writeable  # drawn once per camera, and safe to share
    other = fixed_pattern((128, 128), SensorParams(**{**p.__dict__, "pattern_seed": 4}))[0]
    assert np.corrcoef(other.ravel(), gain.ravel())[0, 1] < 0.1
    assert offset.std() == pytest.approx(5.0, rel=0.05)
    radiance = np.full((128, 128), _radiance_for_electrons(20000.0, p))
    frames = np.stack([expose(radiance, p, seed=s).astype(float) for s in range(6)])
    # Averaging frames removes temporal noise and keeps the pattern: it correlates with the PRNU map.
    assert np.corrcoef(frames.mean(0).ravel(), gain.ravel())[0, 1] > 0.8


def test_auto_exposure_places_percentile():
    p = _params(exposure_s=None, auto_percentile=99.0, auto_fraction=0.7)
    radiance = np.random.default_rng(1).gamma(2.0, 10.0, (128, 128))
    t = auto_exposure_s(radiance, p)
    signal = (p.quantum_efficiency * np.percentile(photon_rate(radiance, p), 99.0) + p.dark_current_e_s) * t
    assert signal == pytest.approx(0.7 * p.saturation_e, rel=1e-9)
    fixed = SensorParams(**{**p.__dict__, "exposure_s": t})
    np.testing.assert_array_equal(expose(radiance, p, seed=4), expose(radiance, fixed, seed=4))
    assert auto_exposure_s(np.zeros((8, 8)), p) == p.auto_max_exposure_s


def test_bad_values():
    for bad in (0.0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="exposure_s"):
            SensorParams(exposure_s=bad)
    with pytest.raises(ValueError, match="bit_depth"):
        SensorParams(bit_depth=17)
    # No signal fits above an offset at the ADC's top: auto-exposure came out negative.
    for kw in (dict(dark_offset_dn=5000.0), dict(bit_depth=4)):
        with pytest.raises(ValueError, match=r"^dark_offset_dn: expected less than 2\^bit_depth - 1 = "):
            SensorParams(**kw)
    with pytest.raises(ValueError, match="pattern_seed"):
        SensorParams(pattern_seed=True)
    # Beyond these, Poisson's draw overflowed and the blur took minutes.
    with pytest.raises(ValueError, match=r"^exposure_s: expected a number in \(0, 3600\]"):
        SensorParams(exposure_s=1e30)
    with pytest.raises(ValueError, match=r"^psf_sigma_px: expected a number in \[0, 100\]"):
        SensorParams(psf_sigma_px=1e6)
    assert SensorParams(quantum_efficiency=np.float32(0.5)).quantum_efficiency == 0.5  # a numpy number is one
    with pytest.raises(ValueError, match="quantum_efficiency"):
        SensorParams(quantum_efficiency=1.2)
    with pytest.raises(ValueError, match="radiance"):
        expose(np.full((4, 4), -1.0), SensorParams())
    with pytest.raises(ValueError, match="radiance"):
        expose(np.full((4, 4), np.nan), SensorParams())


def test_write_png16_roundtrip_and_atomic(tmp_path):
    img = (np.arange(64 * 48, dtype=np.uint32).reshape(48, 64) * 19 % 65536).astype(np.uint16)
    path = write_png16(tmp_path / "frame.png", img)
    back = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert back.dtype == np.uint16 and np.array_equal(back, img)
    assert os.listdir(tmp_path) == ["frame.png"]
    with pytest.raises(ValueError, match="image"):
        write_png16(tmp_path / "bad.png", img.astype(np.float32))
    with pytest.raises(OSError, match=r"missing/x\.png: cannot write the PNG \(No such file or directory\)$"):
        write_png16(tmp_path / "missing" / "x.png", img)
    assert os.listdir(tmp_path) == ["frame.png"]


# --- second-round checks: what acts on the dark signal, saturation, auto-exposure with a PSF ---------------------

@pytest.mark.parametrize("prnu, dsnu_e", [(0.3, 0.0), (0.0, 20.0)])
def test_dark_frame_variance_has_dsnu_in_electrons_and_no_prnu(prnu, dsnu_e):
    """With no light, EMVA 1288's spatio-temporal variance of one frame is K^2 (sigma_r^2 + mu_d + s_dsnu^2) + 1/12:
    DSNU is a per-pixel offset in electrons (whatever the exposure), and PRNU, a photo-response non-uniformity,
    does not act on the dark signal."""
    p = _params(prnu=prnu, dsnu_e=dsnu_e, dark_current_e_s=2e5)  # mu_d = 200 e- in the 1 ms exposure
    y = expose(np.zeros((256, 256)), p, seed=5).astype(float)
    mu_d = p.dark_current_e_s * p.exposure_s
    var_want = p.gain_dn_per_e**2 * (p.read_noise_e**2 + mu_d + dsnu_e**2) + 1 / 12
    assert y.mean() == pytest.approx(p.gain_dn_per_e * mu_d + p.dark_offset_dn, abs=0.15)
    assert y.var() == pytest.approx(var_want, rel=0.05)


def test_a_full_well_still_carries_the_read_noise():
    """The well clips the collected electrons; the read noise comes after it, so saturated pixels (below the ADC's
    top) have mean K full_well + offset and variance K^2 sigma_r^2 + 1/12."""
    p = _params(read_noise_e=8.0)
    y = expose(np.full((128, 128), _radiance_for_electrons(1e6, p)), p, seed=6).astype(float)
    assert y.max() < p.max_dn
    assert y.mean() == pytest.approx(p.gain_dn_per_e * p.full_well_e + p.dark_offset_dn, abs=0.1)
    assert y.var() == pytest.approx(p.gain_dn_per_e**2 * p.read_noise_e**2 + 1 / 12, rel=0.05)


def test_adc_limited_saturation_and_auto_exposure_level():
    """Where the ADC fills before the well, saturation is the signal at which K e + offset reaches 2^bits - 1; auto-
    exposure of a uniform scene then puts its mean at offset + auto_fraction (2^bits - 1 - offset) DN."""
    p = _params(exposure_s=None, gain_dn_per_e=2.0, bit_depth=12, dark_offset_dn=100.0, full_well_e=30000.0,
                read_noise_e=1.0, dark_current_e_s=0.0, auto_fraction=0.8)
    assert p.saturation_e == pytest.approx((4095 - 100) / 2.0)
    y = expose(np.full((64, 64), 3.0), p, seed=1).astype(float)
    want = 100 + 0.8 * (4095 - 100)
    # Shot noise of ~1600 e-: 80 DN per pixel, 1.3 DN on the mean of 4096 pixels.
    assert y.mean() == pytest.approx(want, abs=6.0)
    assert y.max() < p.max_dn


def test_auto_exposure_in_expose_is_auto_exposure_s_with_a_psf():
    """expose's automatic exposure is `auto_exposure_s` of the same radiance, whose percentile is taken after the
    PSF: with a blur and a few point-like bright pixels, the two must give the same image."""
    p = _params(exposure_s=None, psf_sigma_px=1.5, auto_percentile=99.5)
    rng = np.random.default_rng(3)
    radiance = rng.gamma(2.0, 5.0, (96, 96))
    radiance[rng.integers(0, 96, 60), rng.integers(0, 96, 60)] = 5000.0
    t = auto_exposure_s(radiance, p)
    fixed = SensorParams(**{**p.__dict__, "exposure_s": t})
    np.testing.assert_array_equal(expose(radiance, p, seed=4), expose(radiance, fixed, seed=4))
