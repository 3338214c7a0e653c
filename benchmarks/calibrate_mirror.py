"""Calibrate the detector's centre blend (nav.centres.MIRROR_SIGMA_FACTOR, nav.detect.FIT_CROSS_SUN_SIGMA_FACTOR) on
rendered runs, never the frames that bench_detect.py reports.

For every fitted rim candidate (``candidate_ellipses`` without the blend, sun azimuth known) that matches a
frame-truth rim of D >= 20 px, the centre error across the sun is measured for the fitted centre and for the
mirror-symmetry estimate (``mirror_symmetry_shift``). The factors are the RMS of the mirror errors in units of
the cost minimum's width and of the fit's errors in units of its sigma, so that both sigmas of the blend are
calibrated; the centre errors across the sun of the fit, the mirror estimate and the inverse-variance blend
of the two are printed beside them. No verifier is involved: the factors are calibrated before the verifier
is retrained on blended centres.

Usage::

    craternav dataset SCENE.toml --out /tmp/train --frames 24
    python benchmarks/calibrate_mirror.py /tmp/train [/tmp/train2 ...]
"""

from __future__ import annotations

import math
import sys

import numpy as np

from craternav.nav import centres, detect
from craternav.nav.centres import mirror_symmetry_shift
from craternav.nav.detect import DetectorParams, candidate_ellipses
from craternav.nav.raster import normalised
from craternav.scenes.pipeline import match_gate
from train_detect import rendered_frames


def cross_sun_errors(runs):
    """Per matched candidate: (fit error, mirror error, fit sigma, mirror sigma / factor) across the sun (px)."""
    rows = []
    for run in runs:
        for _, img, az, truth, *_ in rendered_frames(run):
            e, sigma, _ = candidate_ellipses(img, az, DetectorParams(mirror_symmetry=False))
            # The detector's own denoising (nav.detect), as its blend sees the image.
            blurred = detect._gradients(normalised(img), DetectorParams().smoothing_px)[2]
            shift, sd = mirror_symmetry_shift(blurred, e, az)
            p = np.array([-math.sin(math.radians(az)), math.cos(math.radians(az))])
            gate = match_gate(e, truth) & (2 * truth[None, :, 2] >= 20)
            for j, i in zip(*np.nonzero(gate)):
                fit = (e[j, :2] - truth[i, :2]) @ p
                rows.append((fit, fit + shift[j] @ p, math.hypot(*(sigma[j, :2] * p)),
                             sd[j] / centres.MIRROR_SIGMA_FACTOR))
    return np.array(rows).reshape(-1, 4)


def main(argv=None):
    runs = sys.argv[1:] if argv is None else argv
    if not runs:
        raise SystemExit("usage: calibrate_mirror.py RUN_DIR [RUN_DIR ...]")
    fit, mirror, sd_fit, width = cross_sun_errors(runs).T
    ok = np.isfinite(width)
    factor = float(np.sqrt(np.mean((mirror[ok] / width[ok]) ** 2)))
    fit_factor = float(np.sqrt(np.mean((fit / sd_fit) ** 2)))
    sd_mirror, sd_fit = np.where(ok, factor * width, np.inf), fit_factor * sd_fit
    blend = fit + sd_fit**2 / (sd_fit**2 + sd_mirror**2) * (mirror - fit)
    rms = lambda x: float(np.sqrt(np.mean(x**2)))  # noqa: E731
    print(f"{len(fit)} candidates matched to rims: centre error across the sun, RMS: fit {rms(fit):.3f} px, mirror "
          f"{rms(mirror[ok]):.3f} px, blend {rms(blend):.3f} px")
    print(f"MIRROR_SIGMA_FACTOR = {factor:.3f} (now {centres.MIRROR_SIGMA_FACTOR}), "
          f"FIT_CROSS_SUN_SIGMA_FACTOR = {fit_factor:.3f} (now {detect.FIT_CROSS_SUN_SIGMA_FACTOR})")


if __name__ == "__main__":
    main()
