"""Crater detection in grayscale images: an illumination-aware detector and the seed's Edge Drawing baseline.

Under oblique light a simple crater is a lit inner wall facing the Sun and a shadow on the sunward side,
rarely a closed edge. Along the direction towards the Sun the image of a bowl therefore goes from bright to
dark: the directional derivative ``-dI/ds`` is a positive blob of the crater's size, flanked by the
opposite sign at the rims. The default detector

1. estimates the image-plane sun azimuth from the image when it is not given (axis from the blob
   responses, sign from which side gives lit/shadow pairs, refined in the craters found; see
   :func:`estimate_sun_azimuth_image_deg`),
2. finds those blobs in a difference-of-Gaussian scale space of ``-dI/ds`` (lit/shadow pairs along the
   sun azimuth), giving a centre and a radius per candidate,
3. recovers the rim on rays from the candidate centre: at the rim crest the brightness jumps by an amount
   proportional to ``s . u`` (``u`` the outward ray direction), with the sign of the jump fixed by the sun;
   the lit arc on the anti-sun side and the shadow arc on the sun side both give rim points,
4. fits an ellipse to them (:mod:`craternav.nav.ellipse_fit`: direct least squares [3]_, then a robust
   geometric fit to sub-pixel rim points, each moved from the shading edge out to the crest by the edge's
   intrinsic width, which a rounded, degraded rim spreads), with a covariance from the fit (inflated for the
   correlation of neighbouring rim points); across the sun direction, where the shading shows no edge and the
   arcs say least, the centre is blended with the axis about which the interior shading is mirror-symmetric (a
   bowl lit from one side is symmetric about the line through its centre along the sun;
   :func:`.centres.mirror_symmetry_shift`),
5. verifies every fitted candidate with a learned model (:mod:`craternav.nav.verifier`, trained on
   rendered frames by ``benchmarks/train_detect.py``) on its :data:`FEATURE_NAMES` (rim cover on the lit
   and the shadowed side, edge contrast, fit residual and uncertainty, interior shading, the profile of
   the rim evidence from inside to outside the rim on either side): a crater probability (the
   ``score``), a correction of the rim size from the shading edge out to the crest (a degraded rim's
   crest lies far outside its steepest wall), a shift of the centre along the sun (the two arcs' edges
   lie inside their crests by different amounts) and the centre's error variance, which raises the
   fit's sigmas where the rim departs from the shading model; rejects candidates below ``min_score``
   or whose interior does not darken towards the Sun, and suppresses duplicates,
6. blends each detection's centre with the point about which its interior's shading is point-antisymmetric
   (:func:`.centres.point_symmetry_shift`: to first order a bowl's shading is odd about its centre), a measure
   of the centre from the bowl rather than its rim, by inverse variance, where little of the interior lies in
   cast shadow,
7. moves each centre by the offset that a learned model predicts from the rim's image patch, read in the rim's own
   frame along the sun (:func:`.centres.centre_inputs`; ``nav.verifier.CentreModel``, trained on rendered frames
   by ``benchmarks/train_centres.py``): overprinted, degraded rims leave each crater an offset of its own that
   the shading's symmetries do not see.

Steps 4, 6 and 7 measure centres from the interior's shading (:mod:`craternav.nav.centres`).

The candidate budget (``max_candidates``) bounds the time. Blobs are ranked by their response over the square
root of its local RMS (``rank_window``), so that faint craters on smooth ground are not crowded out by the
texture of rough ground. Diameters from ``min_diameter_px`` = 16 px leave room for the scored >= 20 px rims'
size errors. Rims larger than ``coarse_above_px`` (96 px) are searched by the same steps on the image reduced
four-fold, with a twentieth of the budget and blobs ranked by response alone: there they have the sizes the
verifier learned, and (on synthetic frames) their centres come out better than from a search on the full
image.

``method="edge_drawing"`` is the seed's baseline (Gao et al. 2015): denoise, multi-scale Edge Drawing and
its least-squares ellipse detector, merging (smoothing) of repeated detections.

References
----------
.. [1] Gao, Shao, Leng, Xi, "An attitude and position determination algorithm of lander based on
       craters", J. Deep Space Exploration 2(3):241-245, 2015 (the baseline pipeline).
.. [2] C. Topal, C. Akinlar, "Edge Drawing: a combined real-time edge and segment detector", J. Visual
       Communication and Image Representation 23(6):862-872, 2012.
.. [3] A. Fitzgibbon, M. Pilu, R. Fisher, "Direct least square fitting of ellipses", IEEE TPAMI 21(5),
       1999; R. Halir, J. Flusser, "Numerically stable direct least squares fitting of ellipses", 1998.
.. [4] T. Lindeberg, "Feature detection with automatic scale selection", IJCV 30(2):79-116, 1998
       (scale-normalised derivatives; the DoG approximation as in Lowe, IJCV 60(2), 2004).
.. [5] B. Maass, H. Krueger, S. Theil, "An edge-free, scale-, pose- and illumination-invariant approach
       to crater detection for spacecraft navigation", ISPA 2011 (pairing lit and shadowed regions
       along the sun direction).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, replace
from itertools import chain

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from .centres import learned_centres, mirror_symmetry_shift, point_symmetry_blend
from .detections import Detections
from .ellipse_fit import (canonical, conics_to_ellipses, ellipse_radius, fit_conics_direct, geometric_fit,
                          peak_offsets, radial_residuals)
from .raster import WORKER_THREADS, in_image, normalised, prepared, pyramid, sample, worker_pool
from .types import wrap_angle
from .verifier import Verifier, default_centre_model, default_verifier, load_verifier

__all__ = [
    "Detections",
    "DetectorParams",
    "detect_craters",
    "estimate_sun_azimuth_image_deg",
    "image_sun_azimuth_deg",
    "candidate_ellipses",
    "crater_probability",
    "corrected_rims",
    "gated_candidates",
    "checked_verifier",
    "frame_density_budget",
    "FEATURE_NAMES",
    "METHODS",
]

METHODS = ("illumination", "edge_drawing")

# Scale selection of the DoG of -dI/ds: measured on synthetic bowls, the response peaks at sigma ~ 0.4 a.
SIGMA_PER_SEMI_AXIS = 0.4
SCALES_PER_OCTAVE = 3
DOG_RATIO = 2.0 ** (2.0 / SCALES_PER_OCTAVE)
# Rim points closer than this along the rim are correlated (gradient filter support, px).
RIM_CORRELATION_PX = 4.0
# Remaining underestimate of the fit's errors measured on synthetic frames (shading model error).
SIGMA_MODEL_FACTOR = 1.5
# Half-maximum half-width of a step edge's gradient after the smoothing and Scharr filters, per px of
# smoothing sigma (measured on the synthetic frames' sharp crests).
RIM_FILTER_HALF_WIDTH = 1.4
# Fraction of the edge's intrinsic outer half-width by which the crest lies beyond the edge.
CREST_SHIFT_FRACTION = 0.5
# Blob candidates tried, and rays per candidate, under each sun sign when the azimuth is estimated.
SUN_CANDIDATES = 80
SUN_RAYS = 32
# The sun azimuth is estimated on the image halved until its smaller side is at most this (px).
SUN_ESTIMATE_MAX_PX = 400
#: RMS ratio, on rendered candidates across the sun, of the fitted centre's error to its sigma, that calibrates the
#: fit's blend with the mirror centre (with ``nav.centres.MIRROR_SIGMA_FACTOR``; benchmarks/calibrate_mirror.py).
FIT_CROSS_SUN_SIGMA_FACTOR = 2.67
# Hard gate before the verifier: the interior's shading must point to the Sun to within ~78 deg (cos > 0.2).
# (A gate on the rim cover of each side, 0.15, cost 0.024 of the recall on rendered frames for 0.002 of
# precision: the verifier weighs the two covers itself.)
GATE_ALIGNMENT = 0.2
# Two detections are one crater when their centres are closer than this fraction of the larger
# semi-major axis and their sizes differ by less than the ratio.
NMS_CENTRE_FRACTION = 0.5
NMS_SIZE_RATIO = 2.0
# Blurs run on the pyramid level where the local sigma is at least this (px): small kernels, fast.
LOCAL_SIGMA_MIN = 1.25
#: Reduction of the image on which the largest rims are searched (DetectorParams.coarse_above_px); a pyramid
#: level of cv2.pyrDown, so a power of two.
COARSE_FACTOR = 4
# Largest learned centre shift along the sun (fraction of the semi-major axis; the shifts measured on
# rendered rims have a spread of 0.07).
MAX_SUN_SHIFT = 0.2
#: Detections are kept where no no-data pixel lies within this many semi-major axes of their centre. On 8 rendered
#: frames with bands of no-data, 15 of the 61 detections it drops are false (25 %, against 8 % elsewhere): their
#: rim fits and features read the fill as flat ground. A reach of 1.5 or 1.9 keeps the precision of the rest
#: (0.919, 0.917 against 0.918; the full frames' detections in the same region: 0.920) and drops more craters.
NODATA_REACH = 1.0


@dataclass(frozen=True)
class DetectorParams:
    """Parameters of :func:`detect_craters`.

    Parameters
    ----------
    min_diameter_px : float
        Smallest rim diameter (major axis, px) searched for.
    max_diameter_px : float or None
        Largest; None means 0.9 x the smaller image side.
    min_score : float
        Detections with a lower score, the learned verifier's crater probability, are rejected (0-1). On its
        held-out training frames the shipped verifier keeps 0.91 of the true candidates at a precision
        of 0.948 with 0.7, 0.955 at 0.928 with 0.5 (which also passes false rims on flat relief).
    min_axis_ratio : float
        Smallest accepted b / a (a crater seen at up to ~70 deg off its rim normal).
    response_threshold : float
        Smallest scale-normalised blob response of a candidate, in units of the image's contrast range.
    smoothing_px : float
        Gaussian denoising before the gradients (px).
    n_rays : int
        Rays per candidate along which the rim is searched.
    max_candidates : int
        Best-ranked blob candidates kept for rim fitting, in the whole image (bounds the time on cluttered
        images: 600 keep a 1024 x 1024 rendered frame under 200 ms on two cores). It acts as a rank threshold
        too: on the real Mars tile of ``benchmarks/bench_real.py`` (1700 x 1700 px) F1 is 0.49 / 0.54 / 0.56 /
        0.53 / 0.47 / 0.42 with 300 / 450 / 600 / 900 / 1200 / 1654 (a frame's density) candidates, the
        shipped verifier accepting more of the extra ones falsely than rightly. A larger image keeps fewer per
        area: :func:`detect_craters` warns where that loses craters.
    rank_window : float or None
        Blob candidates are ranked by their response over the square root of the response's local RMS, in a
        square window this many of the blob's DoG sigmas across: a faint crater on smooth ground then ranks
        above texture of the same strength on rough ground. None: by response alone, as the search on the
        reduced image always does (its few candidates are the few large rims, whose surroundings are the
        whole reduced image).
    coarse_above_px : float or None
        Rims of a larger diameter (px) are searched on the image reduced :data:`COARSE_FACTOR`-fold, with a
        twentieth of the candidates, where their size is one the verifier learned (95 % of its training rims are
        of 16-70 px: a 330 px bowl on the full image scores 0.03-0.18, on the reduced one 0.8-0.97). None:
        every size on the full image.
    mirror_symmetry : bool
        Blend each centre across the sun with its mirror-symmetry estimate (``nav.centres.mirror_symmetry_shift``).
    point_symmetry : bool
        Blend each detection's centre with the centre about which its interior's shading is point-antisymmetric
        (``nav.centres.point_symmetry_shift``), where little of it lies in shadow.
    learned_centres : bool
        Move each centre, last, by the offset that the shipped centre model (``nav.verifier.CentreModel``)
        predicts from the rim's image (``nav.centres.centre_inputs``).
    """

    min_diameter_px: float = 16.0
    max_diameter_px: float | None = None
    min_score: float = 0.7
    min_axis_ratio: float = 0.35
    response_threshold: float = 0.015
    smoothing_px: float = 1.0
    n_rays: int = 64
    max_candidates: int = 600
    rank_window: float | None = 24.0
    coarse_above_px: float | None = 96.0
    mirror_symmetry: bool = True
    point_symmetry: bool = True
    learned_centres: bool = True

    def __post_init__(self):
        if not (math.isfinite(self.min_diameter_px) and self.min_diameter_px >= 4):
            raise ValueError(f"min_diameter_px: expected a number >= 4, got {self.min_diameter_px!r}")
        if self.max_diameter_px is not None and not self.max_diameter_px > self.min_diameter_px:
            raise ValueError(f"max_diameter_px: expected None or a number > min_diameter_px, got {self.max_diameter_px!r}")
        if not 0 <= self.min_score <= 1:
            raise ValueError(f"min_score: expected a value in [0, 1], got {self.min_score!r}")
        if not 0 < self.min_axis_ratio <= 1:
            raise ValueError(f"min_axis_ratio: expected a value in (0, 1], got {self.min_axis_ratio!r}")
        if not self.response_threshold > 0:
            raise ValueError(f"response_threshold: expected a number > 0, got {self.response_threshold!r}")
        if not 0.3 <= self.smoothing_px <= 5:
            raise ValueError(f"smoothing_px: expected a value in [0.3, 5], got {self.smoothing_px!r}")
        if int(self.n_rays) != self.n_rays or self.n_rays < 16:
            raise ValueError(f"n_rays: expected an integer >= 16, got {self.n_rays!r}")
        if int(self.max_candidates) != self.max_candidates or self.max_candidates < 1:
            raise ValueError(f"max_candidates: expected a positive integer, got {self.max_candidates!r}")
        if self.rank_window is not None and not (math.isfinite(self.rank_window) and self.rank_window >= 3):
            raise ValueError(f"rank_window: expected None or a number >= 3, got {self.rank_window!r}")
        # 600.0 is accepted, and then counts and slices as 600.
        object.__setattr__(self, "n_rays", int(self.n_rays))
        object.__setattr__(self, "max_candidates", int(self.max_candidates))
        if self.coarse_above_px is not None and not (math.isfinite(self.coarse_above_px)
                                                     and self.coarse_above_px >= 16 * COARSE_FACTOR):
            raise ValueError(f"coarse_above_px: expected None or a number >= {16 * COARSE_FACTOR}, "
                             f"got {self.coarse_above_px!r}")
        for name in ("mirror_symmetry", "point_symmetry", "learned_centres"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name}: expected True or False, got {getattr(self, name)!r}")


#: The image area (px) that the default candidate budget suits: one 1024 x 1024 frame.
BUDGET_FRAME_PX = 1024 * 1024


def frame_density_budget(shape) -> int:
    """The ``max_candidates`` that gives an image of ``shape`` (rows, columns) the default budget's density
    on a frame of :data:`BUDGET_FRAME_PX`."""
    return math.ceil(shape[0] * shape[1] / BUDGET_FRAME_PX * DetectorParams.max_candidates)


# --------------------------------------------------------------------------- no-data, gradients and scale space


def _clear_of_nodata(e: np.ndarray, nodata: np.ndarray | None) -> np.ndarray:
    """Which rims ``e`` (N, 5) have no no-data pixel within :data:`NODATA_REACH` semi-major axes of their centre:
    the rim fit and the features of the others read partly from the fill."""
    if nodata is None or len(e) == 0:
        return np.ones(len(e), bool)
    clearance = distance_transform_edt(~nodata)
    h, w = nodata.shape
    u = np.clip(np.rint(e[:, 0]), 0, w - 1).astype(int)
    v = np.clip(np.rint(e[:, 1]), 0, h - 1).astype(int)
    return clearance[v, u] > NODATA_REACH * e[:, 2] + 1.0


def _gradients(img: np.ndarray, smoothing_px: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The image's gradients (x, y) after denoising, and the denoised image."""
    g = cv2.GaussianBlur(img, (0, 0), smoothing_px)
    gx = cv2.Scharr(g, cv2.CV_32F, 1, 0, scale=1.0 / 32.0)
    gy = cv2.Scharr(g, cv2.CV_32F, 0, 1, scale=1.0 / 32.0)
    return gx, gy, g


def _scales(params: DetectorParams, shape) -> np.ndarray:
    """Full-resolution DoG scales (px), three per octave, covering the diameter range."""
    d_max = params.max_diameter_px or 0.9 * min(shape)
    s0 = SIGMA_PER_SEMI_AXIS * params.min_diameter_px / 2
    s1 = SIGMA_PER_SEMI_AXIS * d_max / 2
    n = max(1, int(math.floor(SCALES_PER_OCTAVE * math.log2(max(s1, s0) / s0))) + 1)
    return s0 * 2.0 ** (np.arange(n) / SCALES_PER_OCTAVE)


def _dog_level(pyr: list[np.ndarray], sigma: float) -> tuple[int, np.ndarray]:
    """The scale-normalised DoG map of full-resolution scale ``sigma`` (px) and the octave it lies on, where the
    local sigma is in [1.25, 2.5) px."""
    octave = int(min(len(pyr) - 1, max(0, math.floor(math.log2(sigma / LOCAL_SIGMA_MIN)))))
    local = sigma / 2**octave
    src = pyr[octave]
    dog = cv2.GaussianBlur(src, (0, 0), local) - cv2.GaussianBlur(src, (0, 0), DOG_RATIO * local)
    return octave, dog * np.float32(sigma)


def _local_maxima(resp: np.ndarray, threshold: float, border: int, radius: int = 1) -> tuple[np.ndarray, np.ndarray]:
    dil = cv2.dilate(resp, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    mask = (resp >= dil) & (resp > threshold)
    if border > 0:
        mask[:border], mask[-border:], mask[:, :border], mask[:, -border:] = False, False, False, False
    return np.nonzero(mask)


# --------------------------------------------------------------------------- sun azimuth


def estimate_sun_azimuth_image_deg(image, *, min_diameter_px: float = 12.0, max_diameter_px: float | None = None,
                                   smoothing_px: float = 1.0) -> float | None:
    """Estimate the image-plane sun azimuth (deg from +u towards +v, towards the Sun) from crater shading.

    1. Axis: the blob response of the detector is linear in the derivative direction; with ``Rx``, ``Ry``
       the DoG responses of ``-dI/du`` and ``-dI/dv``, shading structures respond along the sun axis. The
       axis is the direction of the ``|R|^2``-weighted mean doubled angle of ``(Rx, Ry)`` over the local
       maxima of ``|R|`` at all scales (a structure tensor of the blob responses).
    2. Sign: the two opposite azimuths are tried on a reduced image; the one under which the fitted rims
       show more lit/shadow pairs wins (the sum over candidates of the rim cover on the weaker side times
       the edge contrast times the alignment of the interior's shading with the sun). This is the
       bowl-not-hill assumption of cratered terrain.
    3. Refinement: in each crater found, the first angular harmonic of the brightness inside the rim
       points from the lit wall towards the shadow, i.e. towards the Sun; their score-weighted mean is
       the estimate.

    Returns
    -------
    float or None
        Azimuth in ``[-180, 180)`` deg; None for an empty or constant image or one without shading
        structure.
    """
    img, nodata = prepared(image)
    if img is None:
        return None
    params = DetectorParams(min_diameter_px=min_diameter_px, max_diameter_px=max_diameter_px,
                            smoothing_px=smoothing_px)
    return _estimate_sun(img, params, nodata=nodata)


def _sun_axis(gx, gy, params, shape) -> float | None:
    scales = _scales(params, shape)
    pyr_x = pyramid(-gx, int(math.log2(scales[-1] / LOCAL_SIGMA_MIN)) + 1)
    pyr_y = pyramid(-gy, len(pyr_x) - 1)

    def moment(sigma: float) -> complex:
        """The doubled-angle moment of one scale's strongest gradient blobs."""
        (octave, rx), (_, ry) = _dog_level(pyr_x, sigma), _dog_level(pyr_y, sigma)
        mag2 = rx * rx + ry * ry
        if not np.any(mag2 > 0):
            return 0j
        ii, jj = _local_maxima(mag2, float(np.percentile(mag2, 99.0)), 2)
        z = (rx[ii, jj] + 1j * ry[ii, jj]) ** 2
        return np.sum(z * (4.0**octave))

    # The scales at once, as in _candidates, summed in order.
    total = sum(worker_pool().map(moment, scales), 0j)
    if abs(total) == 0:
        return None
    return 0.5 * math.degrees(math.atan2(total.imag, total.real))


def _dark_side_direction(img, e: np.ndarray) -> np.ndarray:
    """Unit complex direction (u + i v) from the lit towards the shadowed side inside each rim (N,)."""
    h = _dark_side_harmonic(img, e)
    return h / np.maximum(np.abs(h), 1e-12)


def _dark_side_harmonic(img, e: np.ndarray) -> np.ndarray:
    """First angular harmonic of the brightness inside each rim, pointing from lit to dark (complex, N).

    The mean brightness on rays from the centre (0.2-0.85 of the rim) as a function of the ray angle;
    its first harmonic points to the brightest side, the shadow (and so the Sun) lies opposite. The
    magnitude is the amplitude of that lit/shadow modulation (image contrast units).
    """
    phi = np.linspace(0, 2 * np.pi, 32, endpoint=False)
    rel = np.linspace(0.2, 0.85, 8)
    rho = ellipse_radius(e, phi[None, :])
    X = e[:, 0, None, None] + rho[:, :, None] * rel * np.cos(phi)[None, :, None]
    Y = e[:, 1, None, None] + rho[:, :, None] * rel * np.sin(phi)[None, :, None]
    ring = sample(img, X, Y).mean(axis=2)
    return -np.mean((ring - ring.mean(axis=1, keepdims=True)) * np.exp(1j * phi), axis=1) * 2.0


def _shading_azimuth(img, det: "Detections") -> float | None:
    """Score-weighted direction from lit to shadowed side inside detected rims, deg (None if none)."""
    if len(det) == 0:
        return None
    total = np.sum(det.score * _dark_side_direction(img, det.ellipses))
    if abs(total) == 0:
        return None
    return math.degrees(math.atan2(total.imag, total.real))


def _estimate_sun(img, params, model=None, nodata=None) -> float | None:
    small = img
    while min(small.shape) > SUN_ESTIMATE_MAX_PX:
        small = cv2.pyrDown(small)
        nodata = None if nodata is None else cv2.pyrDown(nodata.astype(np.float32)) > 0
    f = img.shape[0] / small.shape[0]
    # The strongest blobs carry the sign and the refinement; fewer candidates keep this cheap. The mirror
    # blend is left out: the shading of a hill is as symmetric as a bowl's, so it would favour neither sign.
    sp = DetectorParams(**{**params.__dict__, "min_diameter_px": max(8.0, params.min_diameter_px / f),
                           "max_diameter_px": None if params.max_diameter_px is None
                           else max(params.max_diameter_px / f, 9.0),
                           "max_candidates": min(params.max_candidates, SUN_CANDIDATES),
                           "n_rays": min(params.n_rays, SUN_RAYS), "mirror_symmetry": False, "rank_window": None})
    gradients = _gradients(small, sp.smoothing_px)
    axis = _sun_axis(*gradients[:2], sp, small.shape)
    if axis is None:
        return None
    best = None
    for az in (axis, axis + 180.0):
        fitted = _fit_candidates(small, az, sp, gradients)
        # The fill's streaks (:func:`_prepared`) make rims of either sign: only the candidates clear of it count.
        fitted = tuple(a[_clear_of_nodata(fitted[0], nodata)] for a in fitted)
        # Not the verifier's scores: it never sees a wrong sun in training, and under one it passes hills.
        total = float(np.sum(fitted[2][:, FEATURE_NAMES.index("heuristic_score")]))
        if best is None or total > best[0]:
            best = (total, az, fitted)
    refined = _shading_azimuth(small, _verified(small, best[1], sp, *best[2], model))
    az = best[1] if refined is None else refined
    return float((az + 180.0) % 360.0 - 180.0)


def image_sun_azimuth_deg(sun_direction_w, K, R_cw, t_cw, point_w=(0.0, 0.0, 0.0)) -> float:
    """Image-plane sun azimuth (deg, from +u towards +v) at the image of a ground point.

    The direction in the image from ``point_w`` towards ``point_w + eps * sun_direction_w``.

    Parameters
    ----------
    sun_direction_w : array_like, shape (3,)
        Unit vector from the surface towards the Sun (world).
    K, R_cw, t_cw : array_like
        Intrinsics and pose (``x_cam = R_cw x_world + t_cw``).
    point_w : array_like, shape (3,)
        Ground point in view (the azimuth varies across a perspective image).
    """
    s = np.asarray(sun_direction_w, dtype=float).reshape(3)
    p = np.asarray(point_w, dtype=float).reshape(3)
    K, R, t = (np.asarray(v, dtype=float) for v in (K, R_cw, t_cw))
    q0 = K @ (R @ p + t.reshape(3))
    if not q0[2] > 0:
        raise ValueError("point_w: expected a point in front of the camera")
    eps = 1e-4 * float(np.linalg.norm(R @ p + t.reshape(3)))
    q1 = K @ (R @ (p + eps * s) + t.reshape(3))
    d = q1[:2] / q1[2] - q0[:2] / q0[2]
    if not np.hypot(*d) > 0:
        raise ValueError("sun_direction_w: expected a direction with a component across the image")
    return float(math.degrees(math.atan2(d[1], d[0])))


# --------------------------------------------------------------------------- illumination detector


def _crest_offset(q, radii, r_peak, q_peak, smoothing_px):
    """Outward distance from the shading edge (rim evidence peak) to the rim crest, per ray.

    On a sharp crest the brightness steps at the crest and the edge's width is the filter's. A rounded
    crest spreads the transition outwards: the slope changes sign over a width, and the shading edge
    (steepest brightness change, or the shadow's tangency point on the sunward wall) lies inside the crest.
    The crest is put at the edge plus the intrinsic half-width of the edge's outer flank: the half-maximum
    half-width outside the peak with the filter's own part (Gaussian ``smoothing_px`` with the Scharr
    kernel, RIM_FILTER_HALF_WIDTH x it) removed in quadrature.
    """
    step = radii[..., 1] - radii[..., 0]
    k_pk = np.clip(np.round((r_peak - radii[..., 0]) / step).astype(int), 0, q.shape[-1] - 1)
    j = np.arange(q.shape[-1])
    below = (j > k_pk[..., None]) & (q < 0.5 * q_peak[..., None])
    has = below.any(axis=-1)
    first = np.argmax(below, axis=-1)
    q1 = np.take_along_axis(q, np.maximum(first - 1, 0)[..., None], -1)[..., 0]
    q2 = np.take_along_axis(q, first[..., None], -1)[..., 0]
    frac = np.clip((q1 - 0.5 * q_peak) / np.maximum(q1 - q2, 1e-12), 0.0, 1.0)
    r_half = radii[..., 0] + (first - 1 + frac) * step
    h = np.where(has, np.maximum(r_half - r_peak, 0.0), 0.0)
    h_filter = RIM_FILTER_HALF_WIDTH * smoothing_px
    return CREST_SHIFT_FRACTION * np.sqrt(np.maximum(h * h - h_filter * h_filter, 0.0))


def _rim_profiles(gx, gy, cx, cy, phi, radii, sun):
    """Rim evidence q = (dI/dr) (s . u) sampled at radii (N, K, M) on rays phi (K,) from centres (N,)."""
    # Single precision throughout: these are the detector's largest arrays (candidates x rays x radii).
    ux, uy = np.cos(phi).astype(np.float32), np.sin(phi).astype(np.float32)
    radii = np.asarray(radii, dtype=np.float32)
    X = radii * ux[None, :, None]
    X += np.asarray(cx, dtype=np.float32)[:, None, None]
    Y = radii * uy[None, :, None]
    Y += np.asarray(cy, dtype=np.float32)[:, None, None]
    su = ux * np.float32(sun[0]) + uy * np.float32(sun[1])
    q = sample(gx, X, Y)
    q *= (ux * su)[None, :, None]
    q_y = sample(gy, X, Y)
    q_y *= (uy * su)[None, :, None]
    q += q_y
    return q


def _candidates(img, gx, gy, sun, params):
    """Blob candidates (cx, cy, a0, response) from the DoG scale space of -dI/ds, non-max suppressed, best
    ranked first (``params.rank_window``)."""
    D = -(gx * np.float32(sun[0]) + gy * np.float32(sun[1]))
    scales = _scales(params, img.shape)
    pyr = pyramid(D, int(math.log2(scales[-1] / LOCAL_SIGMA_MIN)) + 1)

    def blobs(sigma: float) -> np.ndarray:
        """(x, y, a0, response, rank) of the blobs at one scale."""
        octave, dog = _dog_level(pyr, sigma)
        f = 2.0**octave
        ii, jj = _local_maxima(dog, params.response_threshold, 1, max(1, int(round(0.6 * sigma / f))))
        response = rank = dog[ii, jj]
        if params.rank_window is not None and len(ii):
            k = max(3, int(round(params.rank_window * sigma / f)) | 1)
            mean_square = cv2.boxFilter(dog * dog, -1, (k, k))[ii, jj]
            rank = response / np.maximum(mean_square, 1e-24) ** 0.25
        return np.column_stack([jj * f, ii * f, np.full(len(ii), sigma / SIGMA_PER_SEMI_AXIS), response, rank])

    # The scales are searched at once, as the rim fits are, and joined in order.
    cand = np.concatenate(list(worker_pool().map(blobs, scales)))
    h, w = img.shape
    # A rim must fit mostly inside the image to be fitted.
    inside = (cand[:, 0] > -0.3 * cand[:, 2]) & (cand[:, 0] < w - 1 + 0.3 * cand[:, 2]) \
        & (cand[:, 1] > -0.3 * cand[:, 2]) & (cand[:, 1] < h - 1 + 0.3 * cand[:, 2])
    cand = cand[inside]
    # Of two overlapping blobs the stronger is the crater's scale; the budget then goes to the best ranked.
    cand = cand[np.argsort(-cand[:, 3])][: 4 * params.max_candidates]
    cand = cand[_greedy_nms(cand[:, :2], cand[:, 2], centre_frac=0.5, size_ratio=1.6)]
    return cand[np.argsort(-cand[:, 4], kind="stable")][: params.max_candidates, :4]


def _greedy_nms(centres, sizes, centre_frac, size_ratio) -> np.ndarray:
    """Indices kept by greedy suppression (inputs sorted best first): a later item is dropped when its
    centre lies within centre_frac x the larger size of a kept one and the sizes differ by < size_ratio."""
    n = len(sizes)
    if n == 0:
        return np.zeros(0, dtype=int)
    sizes = np.asarray(sizes, dtype=float)
    # A conflicting pair has d < centre_frac max(s) < centre_frac size_ratio min(s): each item's ball
    # of that radius holds all its conflicts.
    near = cKDTree(centres).query_ball_point(centres, centre_frac * size_ratio * sizes)
    ii = np.repeat(np.arange(n), np.fromiter(map(len, near), dtype=int, count=n))
    jj = np.fromiter(chain.from_iterable(near), dtype=int, count=len(ii))
    later = jj > ii
    ii, jj = ii[later], jj[later]
    d = np.hypot(*(centres[ii] - centres[jj]).T)
    big, small = np.maximum(sizes[ii], sizes[jj]), np.minimum(sizes[ii], sizes[jj])
    hit = (d < centre_frac * big) & (big / small < size_ratio)
    ii, jj = ii[hit], jj[hit]
    order = np.argsort(ii, kind="stable")
    # Conflicts in the order of their earlier item: when (i, j) comes up, whatever could drop i came before.
    alive = bytearray(b"\x01") * n
    for i, j in zip(ii[order].tolist(), jj[order].tolist()):
        if alive[i]:
            alive[j] = 0
    return np.flatnonzero(np.frombuffer(alive, dtype=np.uint8))


def _detect_illumination(img, sun_az, params, model=None, nodata=None) -> Detections:
    if sun_az is None:
        sun_az = _estimate_sun(img, params, model, nodata)
        if sun_az is None:
            return Detections.empty(None)
    parts = [_enlarged(_verified(im, sun_az, p, *_fit_candidates(im, sun_az, p), model), f)
             for f, im, p in _passes(img, params)]
    det = _joined(parts, float(sun_az))
    if len(parts) > 1:
        # A rim near the passes' boundary can be found by both.
        order = np.argsort(-det.score, kind="stable")
        det = det.subset(order[_greedy_nms(det.ellipses[order, :2], det.ellipses[order, 2],
                                           centre_frac=NMS_CENTRE_FRACTION, size_ratio=NMS_SIZE_RATIO)])
    if params.point_symmetry:
        det = point_symmetry_blend(img, det)
    return learned_centres(img, det, default_centre_model()) if params.learned_centres else det


def _joined(parts, sun_az: float | None = None) -> Detections:
    """The detections of several passes as one."""
    if not parts:
        return Detections.empty(sun_az)
    return Detections(*(np.concatenate([getattr(d, k) for d in parts]) for k in ("ellipses", "sigma", "score")),
                      sun_az)


def _passes(img, params):
    """The rim searches: (factor f, the image reduced f-fold, the parameters there) for the full image up to
    ``coarse_above_px`` and the image reduced :data:`COARSE_FACTOR`-fold above it (a twentieth of the
    candidates, ranked by response alone)."""
    d_max = params.max_diameter_px or 0.9 * min(img.shape)
    split = params.coarse_above_px
    if split is None or d_max <= split:
        return [(1, img, params)]
    out = [(1, img, replace(params, max_diameter_px=split))] if params.min_diameter_px < split else []
    small, f = img, COARSE_FACTOR
    for _ in range(int(math.log2(f))):
        small = cv2.pyrDown(small)
    coarse = replace(params, min_diameter_px=max(params.min_diameter_px, split) / f, max_diameter_px=d_max / f,
                     max_candidates=max(1, params.max_candidates // 20), rank_window=None)
    if min(small.shape) >= 2 * coarse.min_diameter_px:
        out.append((f, small, coarse))
    return out


def _enlarged(det: Detections, f: int) -> Detections:
    """Detections on an image reduced ``f``-fold by pyrDown, in the full image's pixels."""
    if f == 1:
        return det
    # pyrDown keeps the even pixels of the blurred image: x_full = f x, as the blob octaves' coordinates.
    e, sig = det.ellipses.copy(), det.sigma.copy()
    e[:, :4] *= f
    sig[:, :4] *= f
    return Detections(e, sig, det.score, det.sun_azimuth_image_deg)


def _gated(shape, params, e, sig, feats) -> np.ndarray:
    """Corrected candidates that pass the hard gates: a real rim inside the image and the size range, of
    an axis ratio from ``min_axis_ratio``, with an interior that darkens towards the Sun (a bowl; a hill
    under the same light is the opposite, and the verifier is not asked to learn that)."""
    d_min, d_max = params.min_diameter_px, params.max_diameter_px or 0.9 * min(shape)
    return (feats[:, 3] > GATE_ALIGNMENT) & (e[:, 3] >= params.min_axis_ratio * e[:, 2]) \
        & (2 * e[:, 2] >= 0.8 * d_min) & (2 * e[:, 2] <= 1.2 * d_max) & in_image(e[:, 0], e[:, 1], shape) \
        & np.all(np.isfinite(sig), axis=1)


def _scored(shape, sun_az, params, e, sig, feats, model: Verifier) -> tuple[Detections, np.ndarray]:
    """The fitted candidates that pass the hard gates (:func:`_gated`), corrected (:func:`_corrected`) and scored
    by ``model``, and their features."""
    pred = model.predict(feats)
    e, sig = _corrected(e, sig, pred, sun_az, model)
    gate = _gated(shape, params, e, sig, feats)
    return Detections(e[gate], sig[gate], pred.probability[gate], float(sun_az)), feats[gate]


def _verified(img, sun_az, params, e, sig, feats, model=None) -> Detections:
    """The detections among fitted candidates: verified (by ``model``, else the shipped verifier),
    corrected, gated and without duplicates."""
    if len(e) == 0:
        return Detections.empty(sun_az)
    det, _ = _scored(img.shape, sun_az, params, e, sig, feats, checked_verifier(model))
    det = det.subset(det.score >= params.min_score)
    det = det.subset(np.argsort(-det.score))
    # Near-concentric rims of similar size are one crater fitted twice (two scales); keep the better.
    return det.subset(_greedy_nms(det.ellipses[:, :2], det.ellipses[:, 2], centre_frac=NMS_CENTRE_FRACTION,
                                  size_ratio=NMS_SIZE_RATIO))


#: Radii, as fractions of the fitted rim's, of the rim-evidence profile among the verification features.
PROFILE_RADII = (0.45, 0.6, 0.75, 0.9, 1.05, 1.2, 1.35, 1.5, 1.7, 1.9)

FEATURE_NAMES = (
    "rim_cover_sun", "rim_cover_anti", "log_rim_contrast", "shading_alignment", "log_blob_response",
    "axis_ratio", "log_semi_major", "log_fit_to_blob_size", "centre_shift_per_a", "log_centre_sigma_per_a",
    "log_rim_residual_per_a", "log_shading_amplitude", "heuristic_score", "rim_cover",
    "crest_shift_per_a", "log_cross_sun_sigma_per_a",
) + tuple(f"rim_evidence_{side}_{round(100 * r):03d}" for side in ("sun", "anti") for r in PROFILE_RADII)


def _evidence_profile(gx, gy, e, phi, su, sun, gnoise) -> np.ndarray:
    """Rim evidence at :data:`PROFILE_RADII` x each rim's radius, in units of the edge noise and compressed
    by arcsinh: the median over the sun-side rays, then over the anti-sun-side rays, of the points inside
    the image (0 where there are none), (N, 2 x len(PROFILE_RADII)).

    Where each side's evidence peaks, relative to the fit, tells a rim fitted to another crater's edge (a
    smaller one inside, or a larger one's wall) and how far each arc's shading edge lies inside its crest,
    which moves the centre along the sun.
    """
    radii = ellipse_radius(e, phi[None, :])[:, :, None] * np.asarray(PROFILE_RADII)
    q = _rim_profiles(gx, gy, e[:, 0], e[:, 1], phi, radii, sun)
    x = e[:, 0, None, None] + radii * np.cos(phi)[None, :, None]
    y = e[:, 1, None, None] + radii * np.sin(phi)[None, :, None]
    q[~in_image(x, y, gx.shape)] = np.nan
    # A radius with no point inside the image has no evidence (0).
    sides = [_nan_median(q[:, side].transpose(0, 2, 1)) for side in (su > 0, su < 0)]
    return np.arcsinh(np.nan_to_num(np.concatenate(sides, axis=1) / gnoise))


def _nan_median(x: np.ndarray) -> np.ndarray:
    """The median along the last axis of the values that are not NaN, NaN where there are none; as ``np.nanmedian``
    but by one sort of the whole array, several times faster on many short rows, and without its warning (the
    warning filters are global to all threads)."""
    s = np.sort(x, axis=-1)  # NaN last
    n = np.count_nonzero(~np.isnan(s), axis=-1)
    lo = np.take_along_axis(s, np.maximum((n - 1) // 2, 0)[..., None], -1)[..., 0]
    hi = np.take_along_axis(s, (n // 2)[..., None], -1)[..., 0]
    return np.where(n > 0, (lo + hi) / x.dtype.type(2), np.nan).astype(x.dtype)


def _sun_unit(sun_az: float) -> np.ndarray:
    """The image direction towards the Sun, (cos, sin) of its azimuth (deg)."""
    return np.array([math.cos(math.radians(sun_az)), math.sin(math.radians(sun_az))])


def _rays(n_rays: int, sun: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray directions (rad) of the rim search and their cosines to the sun, leaving out the rays within
    ~15 deg of across the sun, where the shading says nothing about the rim."""
    phi = np.arange(int(n_rays)) * (2 * np.pi / int(n_rays))
    su = np.cos(phi) * sun[0] + np.sin(phi) * sun[1]
    usable = np.abs(su) >= 0.25
    return phi[usable], su[usable]


def _gradient_noise(gx: np.ndarray, gy: np.ndarray) -> float:
    """Edge noise level: rim evidence is compared with the typical gradient magnitude."""
    return max(float(np.median(np.hypot(gx[::4, ::4], gy[::4, ::4]))), 1e-6)


def _fit_candidates(img, sun_az, params, gradients=None):
    """Rim ellipses, their sigmas and verification features (:data:`FEATURE_NAMES`) of every blob
    candidate whose rim could be fitted: arrays (N, 5), (N, 5), (N, len(FEATURE_NAMES)).

    Each candidate's fit depends on it alone, so the candidates are fitted in :data:`WORKER_THREADS` parts at
    once (numpy and OpenCV release the interpreter for their array work) and the parts joined in order:
    the same result, sooner.
    """
    gradients = _gradients(img, params.smoothing_px) if gradients is None else gradients
    gx, gy, _ = gradients
    sun = _sun_unit(sun_az)
    cand = _candidates(img, gx, gy, sun, params)
    rays = _rays(params.n_rays, sun)
    gnoise = _gradient_noise(gx, gy)
    # A part of fewer than 64 candidates is not worth handing to a thread (the sun estimate's 80 stay whole).
    parts = np.array_split(np.arange(len(cand)), max(1, min(WORKER_THREADS, len(cand) // 64)))
    if len(parts) == 1:
        return _fit_blobs(img, gradients, sun_az, params, cand, rays, gnoise)
    fits = worker_pool().map(lambda rows: _fit_blobs(img, gradients, sun_az, params, cand[rows], rays, gnoise), parts)
    return tuple(np.concatenate(arrays) for arrays in zip(*fits))


def _fit_blobs(img, gradients, sun_az, params, cand, rays, gnoise):
    """:func:`_fit_candidates` for the blob candidates ``cand`` (N, 4) of :func:`_candidates`."""
    none = np.zeros((0, 5)), np.zeros((0, 5)), np.zeros((0, len(FEATURE_NAMES)))
    if len(cand) == 0:
        return none
    gx, gy, _ = gradients
    sun = _sun_unit(sun_az)
    phi, su = rays

    # Pass 1: coarse rim search about the blob's radius (its scale estimate is good to ~15 %), a
    # direct fit, reweighted by the fit's residuals so that a neighbour's rim does not pull it away.
    cx, cy, a0 = cand[:, 0], cand[:, 1], cand[:, 2]
    rel = np.linspace(0.55, 1.6, 28)
    radii = a0[:, None, None] * rel[None, None, :]
    prior = np.exp(-0.5 * (np.log(rel) / 0.3) ** 2)
    q = _rim_profiles(gx, gy, cx, cy, phi, radii, sun) * prior
    r_peak, q_peak = peak_offsets(q, np.broadcast_to(radii, q.shape))
    px = cx[:, None] + r_peak * np.cos(phi)
    py = cy[:, None] + r_peak * np.sin(phi)
    w = np.clip(q_peak / gnoise - 1.0, 0.0, None) * np.abs(su)
    good = np.sum(w > 0, axis=1) >= 8
    if not np.any(good):
        return none
    cx, cy, a0, px, py, w = cx[good], cy[good], a0[good], px[good], py[good], w[good]
    nx, ny = (px - cx[:, None]) / a0[:, None], (py - cy[:, None]) / a0[:, None]
    wi = w
    for _ in range(3):
        conics = fit_conics_direct(nx, ny, wi)
        e_n, ok = conics_to_ellipses(conics)
        if not np.any(ok):
            return none
        r = np.where(ok[:, None], radial_residuals(np.where(ok[:, None], e_n, [0, 0, 1, 1, 0]), nx, ny), 0.0)
        wi = w / (1.0 + (r / 0.08) ** 2)
    e = np.empty_like(e_n)
    e[:, 0] = cx + e_n[:, 0] * a0
    e[:, 1] = cy + e_n[:, 1] * a0
    e[:, 2:4] = e_n[:, 2:4] * a0[:, None]
    e[:, 4] = e_n[:, 4]
    ok &= np.all(np.isfinite(e), axis=1)
    ok &= (e[:, 3] > 0.3 * a0) & (e[:, 2] < 2.2 * a0) & (np.hypot(e[:, 0] - cx, e[:, 1] - cy) < 0.8 * a0)
    # Cheap rejection before the geometric fits: rim points near the direct fit on both sides.
    r_px = np.abs(r) * a0[:, None]
    near = (r_px < np.maximum(1.5, 0.1 * a0[:, None])) & (w > 0)
    ok &= (near[:, su > 0].mean(axis=1) >= 0.2) & (near[:, su < 0].mean(axis=1) >= 0.2)
    if not np.any(ok):
        return none
    e, px, py, w = e[ok], px[ok], py[ok], wi[ok]
    blobs = cand[good][ok]
    e, _, _, _ = geometric_fit(e, px, py, w, iterations=3)
    return _refine_rims(img, gradients, sun_az, params, e, blobs, rays, gnoise)


def _refine_rims(img, gradients, sun_az, params, e, blobs, rays, gnoise):
    """Pass 2 of the rim fit from starting ellipses ``e`` (N, 5) near the rim, with the blob candidates
    ``blobs`` (N, 4: cx, cy, a0, response) they came from, the search's ``rays`` (:func:`_rays`) and the
    edge noise ``gnoise`` (:func:`_gradient_noise`): the refined ellipses, their sigmas and verification
    features (:data:`FEATURE_NAMES`)."""
    gx, gy, smoothed = gradients
    sun = _sun_unit(sun_az)
    phi, su = rays
    cx, cy, a0, resp = blobs.T
    # Pass 2: sub-pixel rim points along rays from the fitted centre, within a band about the fit.
    # The band reaches further out than in: the crest lies at or beyond the shading edge.
    half = np.maximum(2.0, 0.15 * e[:, 3])
    offs = np.linspace(-1.0, 2.0, 31)
    rho = ellipse_radius(e, phi[None, :])
    radii = rho[:, :, None] + half[:, None, None] * offs[None, None, :]
    q = _rim_profiles(gx, gy, e[:, 0], e[:, 1], phi, radii, sun)
    r_peak, q_peak = peak_offsets(q, radii)
    r_rim = r_peak + _crest_offset(q, radii, r_peak, q_peak, params.smoothing_px)
    px = e[:, 0:1] + r_rim * np.cos(phi)
    py = e[:, 1:2] + r_rim * np.sin(phi)
    contrast = q_peak / gnoise
    w = np.clip(contrast - 1.0, 0.0, None) * np.abs(su)
    e, cov, res, wr = geometric_fit(e, px, py, w, iterations=4)
    # Across the sun the shading says least about the rim: a centre that can slide that way is weak.
    perp = np.array([-sun[1], sun[0]])
    cross_sd = np.sqrt(np.maximum(np.einsum("i,nij,j->n", perp, cov[:, :2, :2], perp), 0.0))
    # Neighbouring rim points share the gradient filter's support (~RIM_CORRELATION_PX along the rim):
    # count independent points, not rays, or the fit's covariance is too optimistic.
    spacing = 2 * np.pi * np.sqrt(0.5 * (e[:, 2] ** 2 + e[:, 3] ** 2)) / params.n_rays
    inflate = np.sqrt(np.maximum(1.0, RIM_CORRELATION_PX / spacing)) * SIGMA_MODEL_FACTOR
    sig = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None)) * inflate[:, None]
    e, sig = canonical(e, sig)
    if params.mirror_symmetry:
        shift, sd_mirror = mirror_symmetry_shift(smoothed, e, sun_az)
        # Inverse-variance blend across the sun: the fit's sigma there against the mirror estimate's.
        sd_fit2 = FIT_CROSS_SUN_SIGMA_FACTOR**2 * ((sig[:, 0] * sun[1]) ** 2 + (sig[:, 1] * sun[0]) ** 2)
        blend = sd_fit2 / (sd_fit2 + sd_mirror**2)
        e[:, :2] += blend[:, None] * shift

    # Crater evidence: rim found on both the lit (anti-sun) and the shadowed (sun) side.
    tol = np.maximum(1.0, 0.1 * e[:, 2:3])
    hit = (np.abs(res) < tol) & (contrast > 2.0)
    # A rim cut by the image border is not missing beyond it: cover counts the rays whose rim lies inside.
    inside = in_image(px, py, img.shape)
    cov_sun, cov_anti, cov_all = (np.sum(hit & inside & side, axis=1) / np.maximum(np.sum(inside & side, axis=1), 1)
                                  for side in (su > 0, su < 0, np.ones_like(su, bool)))
    n_hit = np.maximum(np.sum(hit, axis=1), 1)
    mean_contrast = np.sum(np.where(hit, contrast, 0.0), axis=1) / n_hit
    res_rms = np.sqrt(np.sum(np.where(hit, res * res, 0.0), axis=1) / n_hit)
    # Lit/shadow pairing inside the rim: the brightness must fall towards the Sun (a bowl, not a hill).
    harmonic = _dark_side_harmonic(img, e)
    amplitude = np.abs(harmonic)
    alignment = np.real(harmonic * np.exp(-1j * math.radians(sun_az))) / np.maximum(amplitude, 1e-12)
    heuristic = np.minimum(cov_sun, cov_anti) * mean_contrast / (mean_contrast + 1.5) * np.clip(alignment, 0.0, 1.0)
    a = np.maximum(e[:, 2], 1e-6)
    feats = np.column_stack([
        cov_sun, cov_anti, np.log1p(mean_contrast), alignment, np.log(np.maximum(resp, 1e-6)),
        e[:, 3] / a, np.log(a), np.log(a / a0), np.hypot(e[:, 0] - cx, e[:, 1] - cy) / a,
        np.log(np.maximum(np.hypot(sig[:, 0], sig[:, 1]), 1e-6) / a), np.log(np.maximum(res_rms, 1e-3) / a),
        np.log(np.maximum(amplitude, 1e-5)), heuristic, cov_all,
        np.sum(np.where(hit, r_rim - r_peak, 0.0), axis=1) / n_hit / a,
        np.log(np.maximum(cross_sd * inflate, 1e-6) / a), _evidence_profile(gx, gy, e, phi, su, sun, gnoise),
    ])
    feats = np.where(np.isfinite(feats), feats, 0.0)
    if params.mirror_symmetry:
        # The blend measured the centre across the sun, where the fit knew least: there its variance shrinks by
        # the blend's weight (the scalar Kalman update of diag(sig_x^2, sig_y^2) along perp), along the sun it
        # stays the fit's. After the features, which describe the fit.
        var = sig[:, :2] ** 2
        spread = var * perp
        shrink = blend[:, None] * spread**2 / np.maximum(spread @ perp, 1e-300)[:, None]
        sig[:, :2] = np.sqrt(np.maximum(var - shrink, 0.0))
    # A rim that slid off its blob onto other edges no longer encloses the lit/shadow pair that seeded it. Such
    # fits are rare and far out in the features' tails, where the verifier's quadratic terms extrapolate: one
    # trained on sixteen runs scored such a rim, across several small craters, 0.96. Of the 24,102 candidates of 16 px
    # and more of runs 5151 and 6262 and the 48 synthetic training frames, this drops 100, one of them a crater's.
    seeded = radial_residuals(e, cx[:, None], cy[:, None])[:, 0] < 0.0
    return e[seeded], sig[seeded], feats[seeded]


def checked_verifier(model=None) -> Verifier:
    """``model`` (a Verifier, or the path of one saved by ``nav.verifier.save_verifier``), else the
    shipped one, checked to be a model of :data:`FEATURE_NAMES`."""
    if model is None:
        model, name = default_verifier(), "nav/detect_verifier.npz"
    elif isinstance(model, Verifier):
        name = "verifier"
    elif isinstance(model, (str, os.PathLike)):
        model, name = load_verifier(model), os.fspath(model)
    else:
        raise ValueError(f"verifier: expected a Verifier, the path of one, or None, got {type(model).__name__}")
    if model.feature_names != FEATURE_NAMES:
        raise ValueError(f"{name}: expected a model of features {FEATURE_NAMES}, "
                         f"got {model.feature_names}: retrain it with benchmarks/train_detect.py")
    return model


def crater_probability(features: np.ndarray, model=None) -> np.ndarray:
    """Verifier probability that each fitted candidate (rows of :data:`FEATURE_NAMES` features) is a
    crater rim, from ``model`` or the shipped one (``nav.verifier``, trained by ``benchmarks/train_detect.py``)."""
    return checked_verifier(model).probability(features)


def corrected_rims(e: np.ndarray, sig: np.ndarray, features: np.ndarray, sun_azimuth_image_deg: float,
                   model=None) -> tuple[np.ndarray, np.ndarray]:
    """Move fitted shading edges out to the rim crest with the learned models (``nav.verifier``): the
    shipped ones, or ``model`` (a ``Verifier``, as while training one).

    Both semi-axes are scaled by the predicted ``a_rim / a_fitted`` (bounded to [0.8, 2.5]), and the
    centre is moved along the image's sun direction by the predicted shift (bounded to
    ``MAX_SUN_SHIFT`` x the fitted semi-major axis): the lit and the shadowed arc lie inside the crest
    by different amounts. The size regression's residual spread is added in quadrature to the axes'
    sigmas. Where the learned centre error variance exceeds the fit's, every sigma grows by the same
    factor. An adapted model's ``rim_scale`` (``nav.adapt.adapt_verifier``) multiplies the axes last.
    """
    model = checked_verifier(model)
    return _corrected(e, sig, model.predict(features), sun_azimuth_image_deg, model)


def _corrected(e, sig, pred, sun_azimuth_image_deg, model):
    """:func:`corrected_rims` from the model's predictions ``pred`` (``Verifier.predict``) for the candidates."""
    k = np.exp(np.clip(pred.log_size_correction, math.log(0.8), math.log(2.5))) * model.rim_scale
    shift = np.clip(pred.sun_shift, -MAX_SUN_SHIFT, MAX_SUN_SHIFT) * e[:, 2]
    az = math.radians(sun_azimuth_image_deg)
    e, sig = e.copy(), sig.copy()
    e[:, 0] += shift * math.cos(az)
    e[:, 1] += shift * math.sin(az)
    e[:, 2:4] *= k[:, None]
    # The learned centre variance is the total (fit and rim-model error); the fit's own covariance is
    # a lower bound. The axes and tilt grow in proportion.
    fit_var = np.maximum(0.5 * (sig[:, 0] ** 2 + sig[:, 1] ** 2), 1e-12)
    grow = np.sqrt(np.maximum(1.0, pred.centre_variance / fit_var))
    sig *= grow[:, None]
    sig[:, 2:4] = np.hypot(sig[:, 2:4] * k[:, None], e[:, 2:4] * model.size_sd)
    sig[:, 4] = np.minimum(sig[:, 4], np.pi)
    return e, sig


def candidate_ellipses(image, sun_azimuth_image_deg: float, params: DetectorParams | None = None):
    """Every fitted rim candidate before verification, with its verification features.

    For training and studying the verifier (``benchmarks/train_detect.py``); :func:`detect_craters`
    is this followed by :func:`crater_probability`, the gates and the suppression of duplicates. With
    ``coarse_above_px`` set, detect_craters searches rims above it on the image reduced
    :data:`COARSE_FACTOR`-fold; these are the candidates of a search of every size on ``image``.

    Returns
    -------
    ellipses, sigma : ndarray, shape (N, 5)
    features : ndarray, shape (N, len(FEATURE_NAMES))
    """
    img = normalised(image)
    params = params or DetectorParams()
    if img is None:
        return np.zeros((0, 5)), np.zeros((0, 5)), np.zeros((0, len(FEATURE_NAMES)))
    return _fit_candidates(img, float(sun_azimuth_image_deg), params)


def gated_candidates(image, sun_azimuth_image_deg: float | None = None, *, params: DetectorParams | None = None,
                     verifier=None) -> tuple[Detections, np.ndarray]:
    """Every rim candidate that passes the detector's hard gates, corrected and scored by the verifier, with its
    verification features: what :func:`detect_craters` keeps before ``min_score`` and the suppression of
    duplicates, from every pass, clear of no-data as its detections are.

    For adapting the verifier to other imagery (``nav.adapt.adapt_verifier`` labels these candidates and refits
    the verifier to them).

    Parameters
    ----------
    image : array_like, shape (H, W)
    sun_azimuth_image_deg : float or None
        As in :func:`detect_craters` (None: estimated).
    params : DetectorParams, optional
    verifier : Verifier or path, optional
        As in :func:`detect_craters`.

    Returns
    -------
    candidates : Detections
    features : ndarray, shape (N, len(FEATURE_NAMES))

    Raises
    ------
    ValueError
        An image without contrast, parameters under which no rim fits it, or no crater shading to estimate the sun
        azimuth from.
    """
    params = params or DetectorParams()
    model = checked_verifier(verifier)
    img, nodata = prepared(image)
    if img is None:
        raise ValueError("image: expected an image with contrast, got an empty, constant or all no-data one")
    too_large = _too_large(params, img.shape)
    if too_large:
        raise ValueError(f"params: {too_large}")
    sun_az = _checked_azimuth(sun_azimuth_image_deg)
    sun_az = _estimate_sun(img, params, model, nodata) if sun_az is None else sun_az
    if sun_az is None:
        raise ValueError("image: no crater shading to estimate the sun azimuth from; give sun_azimuth_image_deg")
    parts, feats = [], []
    for f, im, p in _passes(img, params):
        det, x = _scored(im.shape, sun_az, p, *_fit_candidates(im, sun_az, p), model)
        det = _enlarged(det, f)
        clear = _clear_of_nodata(det.ellipses, nodata)
        parts.append(det.subset(clear))
        feats.append(x[clear])
    features = np.concatenate(feats) if feats else np.zeros((0, len(FEATURE_NAMES)))
    return _joined(parts, float(sun_az)), features


# --------------------------------------------------------------------------- Edge Drawing baseline


def _detect_edge_drawing(img, sun_az, params) -> Detections:
    """The seed's baseline [1]_, [2]_: denoise, Edge Drawing ellipse detection at several scales, merging.

    ``EdgeDrawing.detectEllipses`` fits circles and ellipses by least squares to the edge segments; the
    image is filtered first (bilateral, edge-preserving) and the detector is run at full, half and
    quarter resolution. Repeated detections of one rim are merged (the best supported kept). The score
    is the fraction of the ellipse's perimeter lying on detected edges; sigmas are 1 px on centre and
    axes and ``sqrt(2) / (a - b)`` rad on the tilt (Edge Drawing reports no fit quality).
    """
    u8 = np.clip(img * 255.0, 0, 255).astype(np.uint8)
    u8 = cv2.bilateralFilter(u8, 5, 30, 5)
    d_max = params.max_diameter_px or 0.9 * min(img.shape)
    found = []
    phi = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    for scale in (1.0, 0.5, 0.25):
        if min(img.shape) * scale < 32:
            break
        small = u8 if scale == 1.0 else cv2.resize(u8, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        ed = cv2.ximgproc.createEdgeDrawing()
        ed.detectEdges(small)
        rows = ed.detectEllipses()
        if rows is None or len(rows) == 0:
            continue
        rows = np.asarray(rows, dtype=float).reshape(-1, 6)
        circle = rows[:, 2] > 0
        a = np.where(circle, rows[:, 2], np.maximum(rows[:, 3], rows[:, 4]))
        b = np.where(circle, rows[:, 2], np.minimum(rows[:, 3], rows[:, 4]))
        theta = np.radians(rows[:, 5]) + np.where(rows[:, 4] > rows[:, 3], np.pi / 2, 0.0)
        e = np.column_stack([rows[:, 0], rows[:, 1], a, b, wrap_angle(theta)])
        ok = (b > 0) & (e[:, 3] >= params.min_axis_ratio * e[:, 2])
        e = e[ok]
        if len(e) == 0:
            continue
        edges = cv2.dilate(ed.getEdgeImage(), np.ones((3, 3), np.uint8)).astype(np.float32)
        rho = ellipse_radius(e, phi[None, :])
        support = sample(edges, e[:, 0:1] + rho * np.cos(phi), e[:, 1:2] + rho * np.sin(phi)) > 127
        e = e / np.array([scale, scale, scale, scale, 1.0])
        found.append(np.column_stack([e, support.mean(axis=1)]))
    if not found:
        return Detections.empty(sun_az)
    arr = np.concatenate(found)
    arr = arr[(2 * arr[:, 2] >= params.min_diameter_px) & (2 * arr[:, 2] <= d_max)]
    arr = arr[np.argsort(-arr[:, 5])]
    keep = _greedy_nms(arr[:, :2], arr[:, 2], centre_frac=0.35, size_ratio=1.35)
    e = arr[keep, :5]
    sig = np.ones((len(e), 5))
    sig[:, 4] = np.minimum(np.sqrt(2.0) / np.maximum(e[:, 2] - e[:, 3], 1e-9), np.pi)
    return Detections(e, sig, np.clip(arr[keep, 5], 0.0, 1.0), sun_az)


# --------------------------------------------------------------------------- public entry point


def detect_craters(image, sun_azimuth_image_deg: float | None = None, *, method: str = "illumination",
                   params: DetectorParams | None = None, verifier=None, **overrides) -> Detections:
    """Detect crater rims in a grayscale image.

    Parameters
    ----------
    image : array_like, shape (H, W)
        Grayscale image (uint8, uint16, bool or float); any intensity scale. Non-finite pixels (NaN, inf)
        are no-data, such as a map-projected tile's outside or a mosaic's gaps: the search sees them filled
        from the nearest valid pixel, and no crater is reported within :data:`NODATA_REACH` semi-major axes
        of them.
    sun_azimuth_image_deg : float or None
        Image-plane direction towards the Sun, deg from +u towards +v (DEVELOPING.md). None: estimated
        from the image (:func:`estimate_sun_azimuth_image_deg`).
    method : {"illumination", "edge_drawing"}
        The illumination-aware detector (default) or the seed's Edge Drawing baseline.
    params : DetectorParams, optional
    verifier : Verifier or path, optional
        The illumination detector's learned stage: the shipped model (trained on rendered frames) when
        None; one adapted to other imagery by ``nav.adapt.adapt_verifier``, or the ``.npz`` it was saved to.
    **overrides
        Fields of :class:`DetectorParams` (e.g. ``min_diameter_px=20``), applied over ``params``.

    Returns
    -------
    Detections
        Empty (never an error) for an empty, tiny or constant image, or one without valid pixels.

    Raises
    ------
    ValueError
        The image is not a 2-D numeric array, or a parameter is invalid.

    Warns
    -----
    RuntimeWarning
        An image of more than two frames' area (:data:`BUDGET_FRAME_PX`) with fewer candidates than a frame's
        density: the budget is the image's, and the craters ranked beyond it are lost (a 4096 x 4096 mosaic of
        1280 craters gives about 600 detections with the default 600).
    """
    if method not in METHODS:
        raise ValueError(f"method: expected one of {', '.join(METHODS)}, got {method!r}")
    sun_azimuth_image_deg = _checked_azimuth(sun_azimuth_image_deg)
    if params is None:
        params = DetectorParams(**overrides)
    elif overrides:
        params = DetectorParams(**{**params.__dict__, **overrides})
    img, nodata = prepared(image)
    if img is None:
        return Detections.empty(sun_azimuth_image_deg)
    too_large = _too_large(params, img.shape)
    if too_large:
        warnings.warn(f"detect_craters: {too_large}: no craters", RuntimeWarning, stacklevel=2)
        return Detections.empty(sun_azimuth_image_deg)
    if method == "edge_drawing":
        det = _detect_edge_drawing(img, sun_azimuth_image_deg, params)
        return det.subset(_clear_of_nodata(det.ellipses, nodata))
    density = frame_density_budget(img.shape)
    if img.size > 2 * BUDGET_FRAME_PX and params.max_candidates < density:
        h, w = img.shape
        warnings.warn(f"detect_craters: max_candidates {params.max_candidates} for a {w} x {h} image: the budget "
                      f"is the whole image's, and {DetectorParams.max_candidates} suit a 1024 x 1024 frame; about "
                      f"{density} keep a frame's density (more time, and the verifier's doubtful candidates with "
                      f"it), or detect in tiles", RuntimeWarning, stacklevel=2)
    det = _detect_illumination(img, sun_azimuth_image_deg, params, checked_verifier(verifier), nodata)
    return det.subset(_clear_of_nodata(det.ellipses, nodata))


def _too_large(params: DetectorParams, shape) -> str | None:
    """Why no rim of ``params``' sizes fits an image of ``shape``, or None: the search would find nothing, and a
    scale space at such sizes costs only time and memory."""
    largest = 0.9 * min(shape)
    if params.max_diameter_px is None and params.min_diameter_px > largest:
        return (f"min_diameter_px {params.min_diameter_px:g} is larger than any rim searched in a {shape[1]} x "
                f"{shape[0]} image (at most {largest:g} px)")
    return None


def _checked_azimuth(sun_azimuth_image_deg) -> float | None:
    """The sun azimuth argument as a float (None stays None), or a ValueError naming it."""
    if sun_azimuth_image_deg is None:
        return None
    try:
        value = float(sun_azimuth_image_deg)
    except (TypeError, ValueError):
        value = math.nan
    if not math.isfinite(value):
        raise ValueError(f"sun_azimuth_image_deg: expected a finite angle in degrees or None, "
                         f"got {sun_azimuth_image_deg!r}")
    return value
