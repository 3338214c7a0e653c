"""A navigation-camera sensor after the EMVA 1288 linear camera model.

Scene radiance -> focal-plane irradiance (camera equation) -> photons per pixel during the
exposure -> PSF blur -> electrons (quantum efficiency, PRNU, dark current, DSNU) with Poisson
shot noise -> full-well clipping -> Gaussian read noise -> system gain, dark offset, rounding
to digital numbers and clipping to the bit depth. Per pixel this gives EMVA 1288's

    mu_y = K (mu_e + mu_d) + offset,   sigma_y^2 = K^2 (sigma_r^2 + mu_e + mu_d) + 1/12,

with K the gain in DN per electron.

References
----------
.. [1] EMVA Standard 1288, Standard for Characterization of Image Sensors and Cameras,
   release 4.0 (2021), sec. 2 (linear camera model, eqs. 1-9).
.. [2] Holst, G. C., Electro-Optical Imaging System Performance, 5th ed. (2008): the camera
   equation E = pi tau L / (4 N^2) for an on-axis pixel.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from .checks import check_range

PLANCK_J_S = 6.62607015e-34
LIGHT_SPEED_M_S = 299792458.0


@dataclass(frozen=True)
class SensorParams:
    """Parameters of the camera's optics and detector.

    Defaults sketch the seed's camera (14.6 mm focal length over 1236.1 px: 11.8 um pixels)
    with a 12-bit, 20 ke- detector.

    Parameters
    ----------
    quantum_efficiency : float
        Electrons per photon at `wavelength_m`, in (0, 1].
    exposure_s : float or None
        Exposure time (s, > 0); None sets it per frame with `auto_exposure_s`.
    pixel_pitch_m : float
        Pixel side (m); the pixel area is its square.
    f_number : float
        Working f-number N of the optics.
    optics_transmittance : float
        Transmittance tau of the optics, in (0, 1].
    wavelength_m : float
        Effective wavelength turning broadband radiant energy into photons.
    full_well_e : float
        Saturation capacity (electrons).
    gain_dn_per_e : float
        Overall system gain K (DN per electron).
    read_noise_e : float
        Temporal dark noise sigma_r (electrons RMS).
    dark_current_e_s : float
        Mean dark current (electrons per second).
    dark_offset_dn : float
        Black level added before quantisation (DN), so that dark noise is not clipped at 0.
    bit_depth : int
        ADC bits, 1 to 16.
    psf_sigma_px : float
        Standard deviation of a Gaussian optical PSF (px); 0 for none.
    prnu : float
        Photo-response non-uniformity, relative standard deviation of the per-pixel gain.
    dsnu_e : float
        Dark-signal non-uniformity, standard deviation of a per-pixel dark offset (electrons).
    pattern_seed : int
        Seed of the fixed PRNU/DSNU pattern: one camera has one pattern across frames.
    auto_percentile : float
        Percentile of the noiseless signal that auto-exposure places ...
    auto_fraction : float
        ... at this fraction of the saturation signal, in (0, 1].
    auto_max_exposure_s : float
        Longest exposure auto-exposure may choose (also used for an all-dark scene).
    """

    quantum_efficiency: float = 0.6
    exposure_s: float | None = None
    pixel_pitch_m: float = 11.8e-6
    f_number: float = 4.0
    optics_transmittance: float = 0.9
    wavelength_m: float = 550e-9
    full_well_e: float = 20000.0
    gain_dn_per_e: float = 0.2
    read_noise_e: float = 5.0
    dark_current_e_s: float = 10.0
    dark_offset_dn: float = 16.0
    bit_depth: int = 12
    psf_sigma_px: float = 0.5
    prnu: float = 0.0
    dsnu_e: float = 0.0
    pattern_seed: int = 0
    auto_percentile: float = 99.5
    auto_fraction: float = 0.8
    auto_max_exposure_s: float = 1.0

    def __post_init__(self):
        check_range("quantum_efficiency", self.quantum_efficiency, 0, 1, lo_open=True)
        # An hour's exposure and a blur of 100 px are beyond any navigation camera: past them the photon counts
        # overflow Poisson's draw and the blur takes minutes.
        if self.exposure_s is not None:
            check_range("exposure_s", self.exposure_s, 0, 3600.0, lo_open=True)
        check_range("auto_max_exposure_s", self.auto_max_exposure_s, 0, 3600.0, lo_open=True)
        for name in ("pixel_pitch_m", "f_number", "wavelength_m", "full_well_e", "gain_dn_per_e"):
            check_range(name, getattr(self, name), 0, lo_open=True)
        check_range("optics_transmittance", self.optics_transmittance, 0, 1, lo_open=True)
        for name in ("read_noise_e", "dark_current_e_s", "dark_offset_dn", "prnu", "dsnu_e"):
            check_range(name, getattr(self, name), 0)
        check_range("psf_sigma_px", self.psf_sigma_px, 0, 100.0)
        if not (isinstance(self.bit_depth, int) and not isinstance(self.bit_depth, bool) and 1 <= self.bit_depth <= 16):
            raise ValueError(f"bit_depth: expected an integer in [1, 16], got {self.bit_depth!r}")
        if not (isinstance(self.pattern_seed, int) and not isinstance(self.pattern_seed, bool)
                and self.pattern_seed >= 0):
            raise ValueError(f"pattern_seed: expected an integer >= 0, got {self.pattern_seed!r}")
        if not self.dark_offset_dn < self.max_dn:  # else no signal fits above it, and auto-exposure goes negative
            raise ValueError(f"dark_offset_dn: expected less than 2^bit_depth - 1 = {self.max_dn} (bit_depth "
                             f"{self.bit_depth}), got {self.dark_offset_dn!r}")
        check_range("auto_percentile", self.auto_percentile, 0, 100, lo_open=True)
        check_range("auto_fraction", self.auto_fraction, 0, 1, lo_open=True)

    @property
    def max_dn(self) -> int:
        """Largest digital number, 2^bit_depth - 1."""
        return (1 << self.bit_depth) - 1

    @property
    def saturation_e(self) -> float:
        """Electrons at which the pixel saturates: the full well or the top of the ADC range."""
        return min(self.full_well_e, (self.max_dn - self.dark_offset_dn) / self.gain_dn_per_e)


def photon_rate(radiance, params: SensorParams) -> np.ndarray:
    """Photons per second reaching each pixel from scene radiance (W m^-2 sr^-1).

    Camera equation [2]_ ``E = pi tau L / (4 N^2)`` on the focal plane, times the pixel area,
    divided by the photon energy ``h c / lambda``.
    """
    radiance = np.asarray(radiance, dtype=np.float64)
    irradiance = np.pi * params.optics_transmittance * radiance / (4.0 * params.f_number**2)
    photon_energy = PLANCK_J_S * LIGHT_SPEED_M_S / params.wavelength_m
    return irradiance * params.pixel_pitch_m**2 / photon_energy


def _check_radiance(radiance) -> np.ndarray:
    radiance = np.asarray(radiance, dtype=np.float64)
    if radiance.ndim != 2 or radiance.size == 0 or not np.all(np.isfinite(radiance)) or radiance.min() < 0:
        raise ValueError(f"radiance: expected a finite non-negative (H, W) array, got shape {radiance.shape}"
                         + ("" if radiance.size == 0 else f", range [{radiance.min()}, {radiance.max()}]"))
    return radiance


def _blurred_rate(radiance: np.ndarray, params: SensorParams) -> np.ndarray:
    rate = photon_rate(radiance, params)
    if params.psf_sigma_px > 0:
        # The PSF spreads light before it is counted, so it acts on the photon flux.
        rate = cv2.GaussianBlur(rate, (0, 0), params.psf_sigma_px, borderType=cv2.BORDER_REFLECT)
    return rate


def _auto_exposure_from_rate(rate: np.ndarray, params: SensorParams) -> float:
    signal_rate = params.quantum_efficiency * float(np.percentile(rate, params.auto_percentile))
    total_rate = signal_rate + params.dark_current_e_s
    if signal_rate <= 0:
        return params.auto_max_exposure_s
    return min(params.auto_fraction * params.saturation_e / total_rate, params.auto_max_exposure_s)


def auto_exposure_s(radiance, params: SensorParams) -> float:
    """Exposure that puts the `auto_percentile` of the noiseless signal at `auto_fraction` of saturation.

    The signal counts photo-electrons after the PSF plus dark current; the result is capped at
    `auto_max_exposure_s` (also the answer for a scene with no light at that percentile).
    """
    return _auto_exposure_from_rate(_blurred_rate(_check_radiance(radiance), params), params)


def fixed_pattern(shape: tuple[int, int], params: SensorParams) -> tuple[np.ndarray, np.ndarray]:
    """The camera's PRNU gain map (mean 1) and DSNU offset map (electrons), from `pattern_seed`.

    Both read-only: a camera's pattern is drawn once and kept for its frames (~40 ms at 1024 x 1024).
    """
    return _pattern(tuple(int(n) for n in shape), params.prnu, params.dsnu_e, params.pattern_seed)


@lru_cache(maxsize=4)
def _pattern(shape, prnu, dsnu_e, pattern_seed):
    rng = np.random.default_rng([pattern_seed, 1288])
    gain = np.maximum(1.0 + prnu * rng.standard_normal(shape), 0.0) if prnu > 0 else np.ones(shape)
    offset = dsnu_e * rng.standard_normal(shape) if dsnu_e > 0 else np.zeros(shape)
    gain.flags.writeable = offset.flags.writeable = False
    return gain, offset


def expose(radiance, params: SensorParams, seed: int = 0) -> np.ndarray:
    """Digital image of a radiance image through the sensor, EMVA 1288 [1]_.

    Parameters
    ----------
    radiance : (H, W) array
        Scene radiance per pixel (W m^-2 sr^-1), finite and >= 0.
    params : SensorParams
    seed : int
        Seed of the temporal noise (shot and read noise); the fixed pattern uses `pattern_seed`.

    Returns
    -------
    numpy.ndarray
        (H, W) uint16 digital numbers in [0, 2^bit_depth - 1].
    """
    radiance = _check_radiance(radiance)
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    rate = _blurred_rate(radiance, params)
    exposure = params.exposure_s if params.exposure_s is not None else _auto_exposure_from_rate(rate, params)
    gain_map, dsnu_map = fixed_pattern(radiance.shape, params)
    mean_e = (params.quantum_efficiency * rate * gain_map + params.dark_current_e_s) * exposure
    mean_e = np.maximum(mean_e + dsnu_map, 0.0)
    rng = np.random.default_rng([seed, 1])
    electrons = np.minimum(rng.poisson(mean_e).astype(np.float64), params.full_well_e)
    electrons += params.read_noise_e * rng.standard_normal(radiance.shape)
    dn = np.rint(params.gain_dn_per_e * electrons + params.dark_offset_dn)
    return np.clip(dn, 0, params.max_dn).astype(np.uint16)
