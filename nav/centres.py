"""Crater centres measured from the interior's shading, which the rim fit of :mod:`craternav.nav.detect` refines.

A rim's fitted centre is weakest across the sun, where the shading shows no edge, and on overprinted, degraded
rims, whose arcs lie off their bowl. Three measures of the centre from the bowl itself serve the detector:

- :func:`mirror_symmetry_shift`: across the sun, onto the axis about which the interior's shading is mirror
  symmetric (a bowl lit from one side is symmetric about the line through its centre along the sun);
- :func:`point_symmetry_shift`: onto the point about which the shading is point-antisymmetric (to first order a
  bowl's shading is odd about its centre), along the sun as well; :func:`point_symmetry_blend` weighs it in;
- :func:`centre_shifts`: the offset a learned model (``nav.verifier.CentreModel``, trained on rendered frames by
  ``benchmarks/train_centres.py``) predicts from the rim's image patch in its own frame (:func:`centre_inputs`);
  :func:`learned_centres` applies it.

Each works in the rim's own frame, the affine map taking its ellipse to the unit circle, so that one search serves
every ellipse.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import cv2
import numpy as np

from .conics import unit_circle_maps
from .detections import Detections
from .raster import WORKER_THREADS, normalised, pyramid, sample, worker_pool
from .verifier import CentreModel

__all__ = [
    "mirror_symmetry_shift",
    "point_symmetry_shift",
    "point_symmetry_blend",
    "centre_inputs",
    "centre_shifts",
    "learned_centres",
    "CentreInputs",
]

#: Mirror-symmetry search (fractions of the rim's radius): the disk compared, the largest shift and the step.
#: The blend's error across the sun on rendered runs used for neither calibration nor scoring is flat for
#: reaches of 0.9-1.1 (1.37-1.33 px) and worse outside (0.7: 1.59 px, 1.3: 1.53 px).
MIRROR_REACH = 0.9
MIRROR_MAX_SHIFT = 0.45
MIRROR_STEP = 0.04
#: RMS ratio, on rendered candidates across the sun, of the mirror centre's error to the width of its cost minimum,
#: that calibrates the rim fit's blend with it (with ``nav.detect.FIT_CROSS_SUN_SIGMA_FACTOR``, the fit's own;
#: benchmarks/calibrate_mirror.py; the verifier's centre variance later calibrates the final sigmas).
MIRROR_SIGMA_FACTOR = 0.36
#: Point-symmetry centres (:func:`point_symmetry_shift`): the disk compared (fraction of the rim's radius), the
#: samples across it, the search stages' steps (fractions of the radius, two shifts a side each), the brightness,
#: as a fraction of the disk's median, below which a pixel is taken as cast shadow, and the semi-major axis (px) from
#: which a rim is sampled on a coarser pyramid level (so that it spans 1-2 x this there).
SYMMETRY_REACH = 0.9
SYMMETRY_GRID = 13
SYMMETRY_STEPS = (0.08, 0.03, 0.01)
SYMMETRY_SHADOW = 0.4
SYMMETRY_LEVEL_PX = 10.0
#: The point-symmetry centre's error variance, ``POINT_SYMMETRY_VARIANCE x a^2 x even`` (a the semi-major axis, even
#: the shading's even-to-odd ratio of :func:`point_symmetry_shift`), against which each detection's centre variance
#: weighs it; none where the shadow fraction reaches the second of POINT_SYMMETRY_SHADOW, all of that from the first.
#: Fitted on the training runs 5151 and 6262 (the same matched rims of 20 px and more before and after:
#: centre RMS 1.03 -> 0.92 and 1.28 -> 1.09 px; factors 0.01 / 0.03 / 0.05 / 0.07: 0.03 best); on the held-out runs
#: 7373 and 8484 1.32 -> 1.21 and 1.55 -> 1.29 px, on the synthetic frames' fresh, steep bowls (even parts of 0.1-0.2)
#: 0.66 -> 0.63 px. A fixed weight does worse on the same five (0.5, gated by the even part: 0.94, 1.15, 1.23, 1.35,
#: 0.66 px), and so does a variance from the cost's curvature. With more shadow the estimate adds to the error.
POINT_SYMMETRY_VARIANCE = 0.03
POINT_SYMMETRY_SHADOW = (0.15, 0.25)
#: The learned centres' patch (:func:`centre_inputs`): samples across it, its reach in rim radii, and the least
#: spacing (px) of its samples on the pyramid level it is read from.
CENTRE_GRID = 16
CENTRE_REACH = 1.2
CENTRE_SPACING_PX = 1.5
#: The scalar inputs of :func:`centre_inputs`, and their signs in the rim's mirror image about the sun axis.
CENTRE_SCALARS = ("log_a", "ellipticity", "ellipticity_cos", "ellipticity_sin", "score_logit", "log_sigma")
CENTRE_SCALARS_MIRRORED = np.array([1.0, 1.0, 1.0, -1.0, 1.0, 1.0])
#: Bound on a learned centre offset, in the rim frame's units: the largest of the training targets.
CENTRE_MAX_OFFSET = 0.3


def mirror_symmetry_shift(image, ellipses, sun_azimuth_image_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Image shift (px) of each rim's centre, across the sun, onto its interior's axis of mirror symmetry.

    A circular bowl under a distant Sun is shaded symmetrically about the plane through its axis and
    the Sun; in the rim's own frame (the affine map taking its ellipse to the unit circle) that plane
    is the line through the centre along the mapped sun direction ``s'``. For trial shifts ``c p'``
    (``p'`` perpendicular to ``s'``, ``|c| <= MIRROR_MAX_SHIFT`` in steps of ``MIRROR_STEP``) the
    brightness at ``c p' + x s' + y p'`` is compared with its mirror image ``c p' + x s' - y p'`` over
    the disk of radius ``MIRROR_REACH``; the mean absolute difference is least on the axis (parabolic
    refinement between steps). Along the sun the rim arcs fix the centre; across it they are weakest.

    Parameters
    ----------
    image : ndarray, shape (H, W), float32
        The (denoised) image.
    ellipses : ndarray, shape (N, 5)
        Rims ``(x, y, a, b, theta)`` (px, rad).
    sun_azimuth_image_deg : float
        Image-plane direction towards the Sun, deg from +u towards +v.

    Returns
    -------
    shift : ndarray, shape (N, 2)
        ``(du, dv)`` that moves each centre onto its axis.
    sigma : ndarray, shape (N,)
        Standard error of the shift (px): ``MIRROR_SIGMA_FACTOR`` x the distance over which the cost
        at its minimum doubles; infinite where the minimum lies at the edge of the search.

    References
    ----------
    .. [1] Y. Liu, H. Hel-Or, C. Kaplan, L. Van Gool, "Computational symmetry in computer vision and
           computer graphics", Found. Trends Comput. Graph. Vis. 5(1-2), 2010, sec. 3 (reflection
           symmetry as the minimum of a mirrored intensity difference).
    """
    e = np.asarray(ellipses, dtype=float).reshape(-1, 5)
    if len(e) == 0:
        return np.zeros((0, 2)), np.zeros(0)
    az = math.radians(sun_azimuth_image_deg)
    L = unit_circle_maps(e)
    s_z = np.linalg.solve(L, np.broadcast_to([math.cos(az), math.sin(az)], (len(e), 2))[..., None])[..., 0]
    s_z /= np.linalg.norm(s_z, axis=1, keepdims=True)
    L_s = np.einsum("nij,nj->ni", L, s_z)
    L_p = np.einsum("nij,nj->ni", L, np.column_stack([-s_z[:, 1], s_z[:, 0]]))
    n_shift, n_half = int(round(MIRROR_MAX_SHIFT / MIRROR_STEP)), int(round(MIRROR_REACH / MIRROR_STEP))
    # Mirror pairs every third step, on rows three steps apart, suffice: the shading is smooth on that scale.
    along = np.linspace(-MIRROR_REACH, MIRROR_REACH, 2 * n_half + 1)[::3].astype(np.float32)
    across = (np.arange(-(n_shift + n_half), n_shift + n_half + 1) * MIRROR_STEP).astype(np.float32)
    origin, L_s, L_p32 = e[:, :2].astype(np.float32), L_s.astype(np.float32), L_p.astype(np.float32)
    grid = [origin[:, None, None, c] + along[None, :, None] * L_s[:, None, None, c]
            + across[None, None, :] * L_p32[:, None, None, c] for c in (0, 1)]
    img = sample(np.asarray(image, dtype=np.float32), *grid)
    j = np.arange(1, n_half + 1, 3)
    disk = (np.hypot(along[:, None], j[None, :] * MIRROR_STEP) <= MIRROR_REACH).astype(np.float32)
    m = np.arange(-n_shift, n_shift + 1)[:, None] + (n_shift + n_half)
    diff = img[:, :, m + j]
    diff -= img[:, :, m - j]
    cost = np.einsum("nasj,aj->ns", np.abs(diff, out=diff), disk)
    k = np.argmin(cost, axis=1)
    kc = np.clip(k, 1, cost.shape[1] - 2)
    rows = np.arange(len(e))
    left, centre, right = cost[rows, kc - 1], cost[rows, kc], cost[rows, kc + 1]
    curvature = left - 2 * centre + right
    interior = (k == kc) & (curvature > 0)
    frac = np.where(interior, 0.5 * (left - right) / np.where(interior, curvature, 1.0), 0.0)
    # Standard error from the cost's width at its minimum, scaled to the errors measured on rendered frames.
    steps = np.sqrt(np.where(interior, 2.0 * cost[rows, k] / np.where(interior, curvature, 1.0), np.inf))
    sd = MIRROR_SIGMA_FACTOR * MIRROR_STEP * steps * np.linalg.norm(L_p, axis=1)
    return ((k - n_shift + frac) * MIRROR_STEP)[:, None] * L_p, sd


def _mapped(L: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``L @ z`` for 2 x 2 maps ``L`` (..., 2, 2) and points ``z`` (..., 2), broadcast: written out, since einsum's
    loops over axes of length 2 cost more than the products."""
    return np.stack([L[..., 0, 0] * z[..., 0] + L[..., 0, 1] * z[..., 1],
                     L[..., 1, 0] * z[..., 0] + L[..., 1, 1] * z[..., 1]], -1)


def point_symmetry_shift(image, ellipses, max_shadow: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Image shift (px) of each rim's centre onto the centre about which its interior's shading is point-antisymmetric,
    with the fraction of the interior in cast shadow and how far the shading departs from that model.

    To first order in the slopes, a surface lit from a distant Sun shades as ``I = I0 + k (grad h . s)`` [1]_. Inside
    a rotationally symmetric bowl ``grad h`` is odd about the centre ``c``, so every pair of points mirrored through
    it sums to the same ``I(c + p) + I(c - p) = 2 I0``, whatever the Sun's azimuth. The variance of those sums over the
    disk (``SYMMETRY_REACH`` of the rim, in the rim's own frame, ``SYMMETRY_GRID`` samples across) is therefore least
    at the centre; it is searched over shifts in stages (``SYMMETRY_STEPS``, a 5 x 5 grid each) and refined
    parabolically.
    The sums move with the centre only where the slope is not linear in the radius (a paraboloid's pairs sum to a
    constant about any point); a crater's slope rises from its floor and falls to 0 at its rim. This measures the
    centre along the sun as well as across it, and from the bowl's shading rather than from its rim.

    Cast shadows are not linear shading: the pairs with a pixel darker than ``SYMMETRY_SHADOW`` x the disk's median
    are left out, and the fraction of such pixels is returned to weigh the estimate by. So is the variance of the
    pairs' sums at the centre over that of their differences, the shading's even part over its odd part: a median
    0.03 for the degraded bowls of rendered frames, 0.1-0.2 for the fresh, steep bowls of synthetic ones, whose
    shading is far from linear. Each rim is sampled on the pyramid level where its semi-major axis is 1-2 x
    ``SYMMETRY_LEVEL_PX``, smoothed by 1 px there.

    Parameters
    ----------
    image : ndarray, shape (H, W), float32
        The image.
    ellipses : ndarray, shape (N, 5)
        Rims ``(x, y, a, b, theta)`` (px, rad).
    max_shadow : float
        Rims with more of their disk in shadow are not searched (shift 0, even part inf): the detector does not use
        them, and the search is most of the cost.

    Returns
    -------
    shift : ndarray, shape (N, 2)
        ``(du, dv)`` that moves each centre onto its point-symmetry centre (0 where too little of the disk is lit).
    shadow : ndarray, shape (N,)
        Fraction of each disk's pixels in shadow.
    even : ndarray, shape (N,)
        The even part's variance over the odd part's at the centre found (inf where too little of the disk is lit).

    References
    ----------
    .. [1] A. P. Pentland, "Linear shape from shading", IJCV 4(2):153-162, 1990 (shading linear in the slopes).
    """
    e = np.asarray(ellipses, dtype=float).reshape(-1, 5)
    shift, shadow, even = np.zeros((len(e), 2)), np.zeros(len(e)), np.zeros(len(e))
    if len(e) == 0:
        return shift, shadow, even
    L = unit_circle_maps(e)
    levels = np.clip(np.floor(np.log2(np.maximum(e[:, 2], 1.0) / SYMMETRY_LEVEL_PX)), 0, None).astype(int)
    pyr = [cv2.GaussianBlur(np.asarray(image, dtype=np.float32), (0, 0), 1.0)]
    while len(pyr) <= levels.max() and min(pyr[-1].shape) >= 16:
        pyr.append(cv2.GaussianBlur(cv2.pyrDown(pyr[-1]), (0, 0), 1.0))
    levels = np.minimum(levels, len(pyr) - 1)
    # Each rim's search is its own: a level's rims are searched in parts at once, as the rim fits are.
    parts = []
    for level in np.unique(levels):
        rows = np.flatnonzero(levels == level)
        parts += [(level, part) for part in np.array_split(rows, max(1, min(WORKER_THREADS, len(rows) // 32)))]

    def search(job):
        level, rows = job
        shift[rows], shadow[rows], even[rows] = _point_symmetry_search(pyr[level], L[rows] / 2.0**level,
                                                                       e[rows, :2] / 2.0**level, max_shadow)
        shift[rows] *= 2.0**level

    list(worker_pool().map(search, parts))
    return shift, shadow, even


def _symmetry_half_disk() -> np.ndarray:
    """(M, 2) points of :func:`point_symmetry_shift`'s disk in the rim's frame, one of each mirrored pair: the half
    disk v > 0, and u > 0 on its diameter."""
    u = np.linspace(-SYMMETRY_REACH, SYMMETRY_REACH, SYMMETRY_GRID)
    U, V = np.meshgrid(u, u)
    half = (U**2 + V**2 <= SYMMETRY_REACH**2) & ((V > 0) | ((V == 0) & (U > 0)))
    return np.stack([U[half], V[half]], -1)


_SYMMETRY_HALF_DISK = _symmetry_half_disk()
# Each stage's 5 x 5 trial shifts, in steps (25, 2): u fastest.
_SYMMETRY_TRIALS = np.stack(np.meshgrid(np.arange(-2, 3), np.arange(-2, 3)), -1).reshape(-1, 2).astype(float)


def _point_symmetry_search(img, Lf, c, max_shadow):
    """:func:`point_symmetry_shift` for rims of unit-circle maps ``Lf`` (n, 2, 2) and centres ``c`` (n, 2) on the
    pyramid level ``img``, in its pixels: the shifts (n, 2), the shadowed fractions (n,) and the even parts (n,)."""
    shift, even = np.zeros((len(c), 2)), np.full(len(c), np.inf)
    Z, grid = _SYMMETRY_HALF_DISK, _SYMMETRY_TRIALS
    P = _mapped(Lf[:, None], Z[None])  # (n, M, 2) offsets of the half disk's points (px at this level)
    disk = sample(img, c[:, None, 0] + np.concatenate([P[..., 0], -P[..., 0]], 1),
                   c[:, None, 1] + np.concatenate([P[..., 1], -P[..., 1]], 1))
    dark = SYMMETRY_SHADOW * np.median(disk, axis=1)
    shadow = np.mean(disk < dark[:, None], axis=1)
    rows = np.flatnonzero(shadow <= max_shadow)
    if len(rows) == 0:
        return shift, shadow, even
    Lf, c, P, dark = Lf[rows], c[rows], P[rows], dark[rows]
    found = np.zeros((len(rows), 2))
    P32 = P.astype(np.float32)
    for step in SYMMETRY_STEPS:
        trial = found[:, None, :] + step * grid[None]  # (n, 25, 2) in the rim's frame
        centre = (c[:, None, :] + _mapped(Lf[:, None], trial)).astype(np.float32)
        plus = sample(img, centre[:, :, None, 0] + P32[:, None, :, 0], centre[:, :, None, 1] + P32[:, None, :, 1])
        minus = sample(img, centre[:, :, None, 0] - P32[:, None, :, 0], centre[:, :, None, 1] - P32[:, None, :, 1])
        lit = ((plus > dark[:, None, None]) & (minus > dark[:, None, None])).astype(np.float32)
        n_lit = np.maximum(lit.sum(axis=2), 1.0)
        pair = plus + minus
        pair *= lit
        mean = pair.sum(axis=2) / n_lit
        cost = np.einsum("nkm,nkm->nk", pair, pair) / n_lit - mean * mean
        cost = np.where(n_lit > 0.25 * len(Z), cost, np.inf)
        best = np.argmin(cost, axis=1)
        found = trial[np.arange(len(rows)), best]
    # Parabolic refinement on the last stage's grid, along each axis through the least cost.
    C = cost.reshape(len(rows), 5, 5)  # [v, u]
    iv, iu = np.divmod(best, 5)
    n = np.arange(len(rows))
    for axis, i in enumerate((iu, iv)):
        i1 = np.clip(i, 1, 3)
        left, mid, right = (C[n, iv, i1 + d] if axis == 0 else C[n, i1 + d, iu] for d in (-1, 0, 1))
        finite = np.isfinite(left) & np.isfinite(mid) & np.isfinite(right)
        left, mid, right = (np.where(finite, v, 0.0) for v in (left, mid, right))
        curvature = left - 2 * mid + right
        ok = (i == i1) & finite & (curvature > 0)
        vertex = 0.5 * (left - right) / np.where(ok, curvature, 1.0)
        found[:, axis] += SYMMETRY_STEPS[-1] * np.where(ok, vertex, 0.0)
    # How far the shading departs from the model: the even part's variance (the least cost) over the odd part's.
    odd = (plus - minus)[n, best] * lit[n, best]
    odd_mean = odd.sum(axis=1) / n_lit[n, best]
    odd_var = (odd * odd).sum(axis=1) / n_lit[n, best] - odd_mean * odd_mean
    lit_enough = np.isfinite(cost[n, best])
    even[rows] = np.where(lit_enough, cost[n, best] / np.maximum(odd_var, 1e-12), np.inf)
    shift[rows] = np.where(lit_enough[:, None], _mapped(Lf, found), 0.0)
    return shift, shadow, even


def _ramp_down(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """1 up to ``lo``, 0 from ``hi``, linear between."""
    return np.clip((hi - x) / (hi - lo), 0.0, 1.0)


def point_symmetry_blend(img, det: Detections) -> Detections:
    """The detections with each centre blended with its point-symmetry centre (:func:`point_symmetry_shift`) by
    inverse variance (:data:`POINT_SYMMETRY_VARIANCE`), less where the disk holds cast shadow
    (:data:`POINT_SYMMETRY_SHADOW`). The sigmas stay as they were: the verifier's centre variance, learned before the
    blend, covers the smaller errors after it (the variance model weighs, it is not calibrated)."""
    if len(det) == 0:
        return det
    shift, shadow, even = point_symmetry_shift(img, det.ellipses, max_shadow=POINT_SYMMETRY_SHADOW[1])
    var_fit = 0.5 * (det.sigma[:, 0] ** 2 + det.sigma[:, 1] ** 2)
    var_symmetry = POINT_SYMMETRY_VARIANCE * det.ellipses[:, 2] ** 2 * even
    weight = _ramp_down(shadow, *POINT_SYMMETRY_SHADOW) * var_fit / np.maximum(var_fit + var_symmetry, 1e-12)
    e = det.ellipses.copy()
    e[:, :2] += weight[:, None] * shift
    return Detections(e, det.sigma, det.score, det.sun_azimuth_image_deg)


class CentreInputs(NamedTuple):
    """What the learned centre model (``nav.verifier.CentreModel``) reads of each rim (:func:`centre_inputs`)."""

    patches: np.ndarray  # (N, g, g): rows along the sun axis of the rim's frame, columns across; each mean 0, SD 1
    scalars: np.ndarray  # (N, len(CENTRE_SCALARS))
    frames: np.ndarray  # (N, 2, 2): the rim frame's axes (columns, image px); an offset t moves a centre by frames @ t


def centre_inputs(image, detections: Detections, grid: int = CENTRE_GRID, reach: float = CENTRE_REACH) -> CentreInputs:
    """The inputs of the learned centre model for each detection: its rim's image patch in the rim's own frame, and
    a few scalars.

    The frame maps the unit circle onto the rim (as :func:`point_symmetry_shift`'s), turned so that its first axis
    points along the image's sun direction: a bowl's shading, and the rim fit's errors, are ordered by the sun. The
    patch samples ``grid`` x ``grid`` points over ``[-reach, reach]^2`` of that frame, bilinearly, on the pyramid
    level where they lie at least :data:`CENTRE_SPACING_PX` apart, and is standardised. The scalars
    (:data:`CENTRE_SCALARS`) are the log semi-major axis, the ellipticity ``1 - b/a`` and its orientation to the sun
    (times the cosine and sine of ``2 (theta - sun)``), the score's logit and the log of the centre sigma over ``a``.

    Parameters
    ----------
    image : array_like, shape (H, W)
        The image the detections were found in.
    detections : Detections
        With their ``sun_azimuth_image_deg``.
    grid, reach : int, float
        The patch's samples across and extent (rim radii).

    Returns
    -------
    CentreInputs
    """
    img = normalised(image)
    if img is None:
        raise ValueError("image: expected the image the detections were found in, got an empty or constant one")
    if len(detections) and detections.sun_azimuth_image_deg is None:
        raise ValueError("detections: expected their sun_azimuth_image_deg, got None")
    return _centre_inputs(img, detections, grid, reach)


def _centre_inputs(img, det: Detections, grid: int, reach: float) -> CentreInputs:
    e = det.ellipses
    n = len(e)
    if n == 0:
        return CentreInputs(np.zeros((0, grid, grid)), np.zeros((0, len(CENTRE_SCALARS))), np.zeros((0, 2, 2)))
    az = math.radians(det.sun_azimuth_image_deg)
    L = unit_circle_maps(e)
    # The sun axis in the rim's unit-circle frame, and the axis across it.
    along = np.linalg.solve(L, np.broadcast_to([math.cos(az), math.sin(az)], (n, 2))[..., None])[..., 0]
    along /= np.linalg.norm(along, axis=1, keepdims=True)
    frames = L @ np.stack([along, np.stack([-along[:, 1], along[:, 0]], 1)], -1)
    g = np.linspace(-reach, reach, grid)
    U, V = np.meshgrid(g, g, indexing="ij")
    offsets = frames @ np.stack([U.ravel(), V.ravel()])  # (N, 2, g^2) px
    spacing = 2 * reach / (grid - 1) * e[:, 2]
    levels = np.floor(np.log2(np.maximum(spacing / CENTRE_SPACING_PX, 1.0))).astype(int)
    pyr = pyramid(img, int(levels.max()))
    levels = np.minimum(levels, len(pyr) - 1)
    patches = np.empty((n, grid * grid), np.float32)
    for level in np.unique(levels):
        rows = levels == level
        f = 2.0**-level
        patches[rows] = sample(pyr[level], (e[rows, 0, None] + offsets[rows, 0]) * f,
                                (e[rows, 1, None] + offsets[rows, 1]) * f)
    patches -= patches.mean(axis=1, keepdims=True)
    patches /= patches.std(axis=1, keepdims=True) + 1e-6
    ellipticity = 1.0 - e[:, 3] / e[:, 2]
    turn = 2.0 * (e[:, 4] - az)
    score = np.clip(det.score, 1e-6, 1 - 1e-6)
    scalars = np.column_stack([np.log(e[:, 2]), ellipticity, ellipticity * np.cos(turn), ellipticity * np.sin(turn),
                               np.log(score / (1 - score)),
                               np.log(np.maximum(np.hypot(det.sigma[:, 0], det.sigma[:, 1]), 1e-6) / e[:, 2])])
    return CentreInputs(patches.reshape(n, grid, grid), scalars, frames)


def centre_shifts(model: CentreModel, inputs: CentreInputs) -> np.ndarray:
    """Image shifts (N, 2) px of the centres of rims read as ``inputs``: ``model``'s offsets in each rim's frame,
    bounded to :data:`CENTRE_MAX_OFFSET` (what the detector applies, and its training scores)."""
    t = model.offsets(inputs.patches, inputs.scalars)
    t *= np.minimum(1.0, CENTRE_MAX_OFFSET / np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-12))[:, None]
    return np.einsum("nij,nj->ni", inputs.frames, t)


def learned_centres(img, det: Detections, model: CentreModel) -> Detections:
    """The detections with each centre moved by :func:`centre_shifts`, where the rim is no larger than the model's
    training rims; ``img`` is the image as the detector prepared it (``nav.raster.normalised``)."""
    use = np.flatnonzero(det.ellipses[:, 2] <= model.max_axis_px)
    if len(use) == 0:
        return det
    e = det.ellipses.copy()
    e[use, :2] += centre_shifts(model, _centre_inputs(img, det.subset(use), model.grid, model.reach))
    return Detections(e, det.sigma, det.score, det.sun_azimuth_image_deg)
