"""Adapting the detector to other imagery and to other conventions of where a rim lies.

The detector learned from rendered frames, and reports rim crests, the convention of craternav's catalogues.
Real imagery shades, blurs and degrades craters otherwise, and craters labelled by eye are often drawn at their
inner walls. Three remedies, from the lightest:

- :func:`wall_rims` moves each rim to its crater's steepest shading edges, measured in the image, with no label;
- :func:`rim_scale_from_labels` measures the labels' rim size against the detections', for :func:`rescale_rims`;
- :func:`adapt_verifier` refits the verifier's probability to one labelled image of a kind of imagery.

``benchmarks/bench_real.py`` scores each on a hand-labelled Mars tile, and docs/detection_status.md records why the
rims come out larger than such labels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.spatial import cKDTree

from .detect import DetectorParams, checked_verifier, estimate_sun_azimuth_image_deg, gated_candidates
from .detections import Detections
from .ellipse_fit import ellipse_radius, peak_offsets
from .raster import in_image, prepared, sample
from .verifier import Verifier, recalibrated

__all__ = ["wall_rims", "rim_scale_from_labels", "rescale_rims", "adapt_verifier"]

#: wall_rims: the walls are searched for between these fractions of the rim's radius along the sun (on the
#: default frames' true rims they lie at a median 0.83 of the crest, 0.72-0.94 for the middle 80 %), in
#: profiles averaged over rays WALL_BAND either side of the sun's line and smoothed by WALL_SMOOTHING_PX.
WALL_SEARCH = (0.5, 1.2)
WALL_BAND = 0.25  # rad
WALL_SMOOTHING_PX = 1.0


def rim_scale_from_labels(detections: Detections, centres_xy, diameters, max_offset: float = 0.3) -> float:
    """Median ratio of labelled to detected rim diameter, over labels with a detection centred on them.

    The rim-size model is learned from the project's rendered frames; imagery of another kind, or labels
    drawn to another convention, can see rims systematically larger or smaller. This measures the factor
    from labelled craters, for :func:`rescale_rims` (on PyCDA's hand-labelled Mars tile: 0.79 and 0.80, each
    measured on one half of the tile and applied to the other by benchmarks/bench_real.py).

    Parameters
    ----------
    detections : Detections
    centres_xy : array_like, shape (M, 2)
        Labelled crater centres (px).
    diameters : array_like, shape (M,)
        Labelled diameters (px).
    max_offset : float
        A label counts when the nearest detection's centre is within ``max_offset`` x its diameter.

    Returns
    -------
    float
        The factor; NaN when no label has a detection centred on it.
    """
    c = np.asarray(centres_xy, dtype=float)
    d = np.asarray(diameters, dtype=float).reshape(-1)
    if c.shape != (len(d), 2) or not (np.all(np.isfinite(c)) and np.all(np.isfinite(d)) and np.all(d > 0)):
        raise ValueError(f"centres_xy, diameters: expected (M, 2) and (M,) finite values with diameters > 0, "
                         f"got shapes {c.shape} and {d.shape}")
    if len(detections) == 0 or len(d) == 0:
        return float("nan")
    e = detections.ellipses
    dist, j = cKDTree(e[:, :2]).query(c)
    near = dist <= max_offset * d
    if not near.any():
        return float("nan")
    return float(np.median(d[near] / (e[j[near], 2] + e[j[near], 3])))


def adapt_verifier(image, centres_xy, diameters, sun_azimuth_image_deg: float | None = None, *,
                   params: DetectorParams | None = None, verifier=None, l2: float = 10.0,
                   match_fraction: float = 0.4) -> Verifier:
    """The detector's verifier adapted to a kind of imagery from one image whose craters are labelled.

    The shipped verifier learned from rendered frames; real imagery shades, blurs and degrades craters
    otherwise, and labels may draw rims to another convention. Every rim candidate of the image that
    passes the hard gates is labelled a crater when its ``(x, y, D)``, after the labels' rim scale
    (:func:`rim_scale_from_labels`, over the candidates the model accepts), lies within
    ``match_fraction`` x ``D'`` of a label's ``(x', y', D')`` (PyCDA's matching rule), and
    ``nav.verifier.recalibrated`` refits the model's probability to those labels.

    Label every crater of the size range in the image: an unlabelled crater teaches the model that
    craters like it are not ones. Score the adapted model on other images, or another part of the
    image (benchmarks/bench_real.py adapts on one half of a tile and scores the other).

    Parameters
    ----------
    image : array_like, shape (H, W)
    centres_xy : array_like, shape (M, 2)
        Labelled crater centres (px).
    diameters : array_like, shape (M,)
        Labelled diameters (px).
    sun_azimuth_image_deg : float or None
        As in :func:`detect_craters` (None: estimated).
    params : DetectorParams, optional
        The parameters the model will detect with (the candidates come from them).
    verifier : Verifier or path, optional
        The model to adapt; the shipped one when None.
    l2 : float
        Ridge penalty of the features' linear correction (``nav.verifier.recalibrated``).
    match_fraction : float
        The matching rule's distance, as a fraction of the label's diameter.

    Returns
    -------
    Verifier
        For :func:`detect_craters`' ``verifier`` (save it with ``nav.verifier.save_verifier``). Its
        probability is calibrated on these labels: ``min_score`` 0.5 is the even-odds threshold.

    Raises
    ------
    ValueError
        Bad labels; an image without shading to estimate the sun from; no label with a candidate the model
        accepts centred on it, or no candidate that is (or is not) a labelled crater.
    """
    c = np.asarray(centres_xy, dtype=float)
    d = np.asarray(diameters, dtype=float).reshape(-1)
    if len(d) == 0 or c.shape != (len(d), 2) or not (np.all(np.isfinite(c)) and np.all(np.isfinite(d))
                                               and np.all(d > 0)):
        raise ValueError(f"centres_xy, diameters: expected (M, 2) and (M,) finite values with M >= 1 and "
                         f"diameters > 0, got shapes {c.shape} and {d.shape}")
    if not (math.isfinite(match_fraction) and match_fraction > 0):
        raise ValueError(f"match_fraction: expected a number > 0, got {match_fraction!r}")
    params = params or DetectorParams()
    model = checked_verifier(verifier)
    det, feats = gated_candidates(image, sun_azimuth_image_deg, params=params, verifier=model)
    h, w = np.shape(image)[:2]
    outside = int(np.sum((c[:, 0] < -0.5) | (c[:, 0] > w - 0.5) | (c[:, 1] < -0.5) | (c[:, 1] > h - 0.5)))
    if outside > len(c) / 2:  # a crater cut by the border may have its centre outside, not most of them
        raise ValueError(f"centres_xy: expected labels in this image's pixels ({w} x {h}), got {outside} of {len(c)} "
                         f"outside it")
    e = det.ellipses
    scale = rim_scale_from_labels(det.subset(det.score >= params.min_score), c, d)
    if not math.isfinite(scale):
        raise ValueError("centres_xy: no labelled crater has a detection centred on it (do the labels "
                         "use this image's pixel coordinates?)")
    if not 0.1 <= scale <= 10:  # no labelling convention puts rims ten times in or out: the labels are not these
        raise ValueError(f"diameters: expected labels whose rims are 0.1-10 x the detections', got {scale:.3g} x "
                         f"(are they in this image's pixels?)")
    found = np.column_stack([e[:, :2], scale * (e[:, 2] + e[:, 3])])
    labels = np.zeros(len(e))
    for lo in range(0, len(d), 256):  # a bounded (candidates x labels) block at a time
        dist = np.linalg.norm(found[None, :, :] - np.column_stack([c, d])[lo:lo + 256, None, :], axis=2)
        labels = np.maximum(labels, np.any(dist <= match_fraction * d[lo:lo + 256, None], axis=0))
    if labels.all() or not labels.any():
        raise ValueError(f"centres_xy, diameters: expected labels that match some candidates but not all, "
                         f"got {int(labels.sum())} of {len(labels)} matched")
    return recalibrated(model, feats, labels, l2=l2, rim_scale=scale)


def rescale_rims(detections: Detections, scale) -> Detections:
    """The detections with both semi-axes, and their uncertainties, multiplied by ``scale`` (centres kept): one
    factor for every rim, or an array of one per rim."""
    if isinstance(scale, (int, float, np.floating)):
        k = np.full(len(detections), float(scale))
    elif isinstance(scale, np.ndarray) and scale.shape == (len(detections),):
        k = scale.astype(float)
    else:
        raise ValueError(f"scale: expected a finite number > 0 or one per rim, got {scale!r}")
    if not np.all(np.isfinite(k) & (k > 0)):
        raise ValueError(f"scale: expected finite factors > 0, got {scale!r}")
    e, sig = detections.ellipses.copy(), detections.sigma.copy()
    e[:, 2:4] *= k[:, None]
    sig[:, 2:4] *= k[:, None]
    return Detections(e, sig, detections.score, detections.sun_azimuth_image_deg)


def wall_rims(image, detections: Detections) -> Detections:
    """The detections with each rim scaled to its crater's steepest shading edges along the sun.

    The detector reports rim crests, the convention of craternav's catalogues. Craters labelled by eye are often
    drawn at the inner walls instead, where the shading changes fastest: on PyCDA's Mars tile the steepest edges
    lie at 1.05 and 0.975 of the labels' radii, while the default frames' true rims keep theirs at a median 0.83
    of the crest, the more degraded the further in (docs/detection_status.md). Through each centre along the
    image's sun direction, the brightness (averaged over rays :data:`WALL_BAND` either side of it, smoothed by
    :data:`WALL_SMOOTHING_PX`) rises most steeply on the sun side, from the dark near wall out, and falls most
    steeply on the far side, off the lit wall. Both semi-axes and their uncertainties are scaled by the mean
    of the two distances over the rim's radius along that line, each searched within :data:`WALL_SEARCH` of
    it. A side whose profile leaves the image is not used; a rim with neither side inside is kept as it was.

    Parameters
    ----------
    image : array_like, shape (H, W)
        The image the detections came from.
    detections : Detections
        Measured under their sun azimuth (:func:`detect_craters` sets it, estimated or given); without one (the
        Edge Drawing baseline's), under the image's own (:func:`estimate_sun_azimuth_image_deg`).

    Returns
    -------
    Detections

    Raises
    ------
    ValueError
        An empty or constant image; no sun azimuth with the detections nor shading in the image to estimate it.
    """
    if len(detections) == 0:
        return detections
    img, _ = prepared(image)
    if img is None:
        raise ValueError("image: expected the image the detections came from, got an empty or constant one")
    sun_az = detections.sun_azimuth_image_deg
    if sun_az is None:
        sun_az = estimate_sun_azimuth_image_deg(image, min_diameter_px=DetectorParams.min_diameter_px)
        if sun_az is None:
            raise ValueError("detections: expected the sun azimuth they were detected under, got None, and the "
                             "image has no crater shading to estimate it from")
    e = detections.ellipses
    rho = np.linspace(*WALL_SEARCH, int(round((WALL_SEARCH[1] - WALL_SEARCH[0]) * 40)) + 1)
    side = np.array([1.0, -1.0])
    # Rays from the centre fanning WALL_BAND rad about the sun's line: a round edge lies at one rho on them all.
    phi = (math.radians(sun_az) + np.array([0.0, math.pi])[:, None]
           + np.linspace(-WALL_BAND, WALL_BAND, 7)[None, :])
    r = ellipse_radius(e, phi.reshape(1, -1)).reshape(len(e), *phi.shape)  # the rim's radius along each ray
    reach = rho[None, None, :, None] * r[:, :, None, :]
    x = e[:, 0, None, None, None] + reach * np.cos(phi)[None, :, None, :]
    y = e[:, 1, None, None, None] + reach * np.sin(phi)[None, :, None, :]
    profile = sample(cv2.GaussianBlur(img, (0, 0), WALL_SMOOTHING_PX), x, y).mean(axis=3)
    slope = np.gradient(profile, axis=2) * side[None, :, None]  # outward rise on the sun side, fall beyond
    wall, _ = peak_offsets(slope, rho)
    inside = in_image(x, y, img.shape).all(axis=(2, 3))
    k = np.where(inside.any(axis=1), np.sum(wall * inside, axis=1) / np.maximum(inside.sum(axis=1), 1), 1.0)
    return rescale_rims(detections, k)
