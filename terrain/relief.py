"""Fractal base relief by spectral synthesis.

References
----------
Saupe, D. (1988). Algorithms for random fractals. In Peitgen & Saupe (eds.), *The Science of Fractal Images*,
    ch. 2, 71-136. (Spectral synthesis: a 2-D fBm surface of Hurst exponent H has power spectrum ~ k^-(2H+2).)
Rosenburg, M. A., et al. (2011). Global surface slopes and roughness of the Moon from LOLA. *JGR* 116, E02001.
    (RMS deviation nu(L) = nu0 (L/L0)^H, the roughness measure used to scale the relief.)
"""

from __future__ import annotations

import numpy as np
import scipy.fft

__all__ = ["fractal_relief", "rms_deviation"]


def rms_deviation(z: np.ndarray, lag_px: int) -> float:
    """RMS height difference between cells ``lag_px`` apart, along rows and columns together.

    Parameters
    ----------
    z : ndarray, shape (H, W)
    lag_px : int, >= 1

    Returns
    -------
    float
        ``sqrt(mean((z[i, j + lag] - z[i, j])^2 and (z[i + lag, j] - z[i, j])^2))``.

    References
    ----------
    Rosenburg et al. (2011), eq. 1 (RMS deviation).
    """
    # Differences along at most ~512 rows and ~512 columns keep memory at a fraction of the DEM for large tiles.
    rows, cols = max(1, z.shape[0] // 512), max(1, z.shape[1] // 512)
    dx = z[::rows, lag_px:] - z[::rows, :-lag_px]
    dy = z[lag_px:, ::cols] - z[:-lag_px, ::cols]
    ss = np.sum(dx.astype(np.float64) ** 2) + np.sum(dy.astype(np.float64) ** 2)
    return float(np.sqrt(ss / (dx.size + dy.size)))


def fractal_relief(size_px: int, spacing_m: float, hurst: float, rms_m: float, baseline_m: float,
                   rng: np.random.Generator, texture_wavelength_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A periodic fractional-Brownian surface, float32, zero mean, split into broad relief and fine texture.

    White Gaussian noise is shaped in the Fourier domain by ``|k|^-(H+1)`` (power ``|k|^-(2H+2)``) and scaled so
    that the RMS deviation of the whole surface at ``baseline_m`` (rounded to whole cells, at least one) equals
    ``rms_m``. The texture is the part at wavelengths below ``texture_wavelength_m`` (a Gaussian high-pass,
    ``1 - exp(-(k lambda)^2 / 2)``), the relief the rest: their sum is the fBm surface.

    Parameters
    ----------
    size_px : int
        Side of the square grid.
    spacing_m : float
        Cell size (m).
    hurst : float
        Hurst exponent H in (0, 1].
    rms_m : float
        RMS deviation (m) at ``baseline_m``; 0 gives a flat surface.
    baseline_m : float
        Baseline (m) of ``rms_m``.
    rng : numpy.random.Generator
    texture_wavelength_m : float
        Cut-off wavelength (m) of the texture; 0 puts everything in the relief.

    Returns
    -------
    relief, texture : ndarray, shape (size_px, size_px), float32

    References
    ----------
    Saupe (1988), sec. 2.4-2.5 (spectral synthesis, eq. 2.10 for the 2-D spectral exponent).
    """
    noise = rng.standard_normal((size_px, size_px), dtype=np.float32)
    texture = np.zeros((size_px, size_px), np.float32)
    if rms_m == 0:
        return np.zeros((size_px, size_px), np.float32), texture
    spec = scipy.fft.rfft2(noise)
    del noise
    ky = scipy.fft.fftfreq(size_px).astype(np.float32)[:, None]
    kx = scipy.fft.rfftfreq(size_px).astype(np.float32)[None, :]
    k2 = ky * ky + kx * kx
    k2[0, 0] = 1.0
    amp = np.power(k2, np.float32(-(hurst + 1) / 2))
    spec *= amp
    spec[0, 0] = 0.0
    del amp
    z = scipy.fft.irfft2(spec, s=(size_px, size_px))
    lag = max(1, int(round(baseline_m / spacing_m)))
    scale = np.float32(rms_m / rms_deviation(z, lag))
    z *= scale
    if texture_wavelength_m > 0:
        # k is in cycles per cell: k * lambda_cells is the number of cycles per cut-off wavelength.
        lam = np.float32(texture_wavelength_m / spacing_m)
        np.multiply(k2, -0.5 * lam * lam, out=k2)
        spec *= -np.expm1(k2) * scale
        texture = scipy.fft.irfft2(spec, s=(size_px, size_px)).astype(np.float32, copy=False)
        z -= texture
    return z.astype(np.float32, copy=False), texture
