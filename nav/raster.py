"""What the detector's stages share: images prepared for the search, bilinear samples at float coordinates,
pyramids and the worker threads.

:mod:`craternav.nav.detect` finds and verifies rims with these; :mod:`craternav.nav.centres` measures their
centres from the interior's shading with the same samples, on the same threads.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache

import cv2
import numpy as np
from scipy.ndimage import distance_transform_edt

from .imageio import as_gray_float

#: Threads of the rim fits, the blob and sun-axis scales and the point-symmetry search (:func:`worker_pool`). On 2
#: cores the default scene's 1024^2 frames take a median 154 ms with 2 against 193 ms with 1; 4 took longer than 1
#: (the interpreter is shared between them).
WORKER_THREADS = 2


def normalised(image) -> np.ndarray | None:
    """Float32 image scaled so its 0.5-99.5 % range is [0, 1] (that of the pixels below a clipped top, where
    there is one) and limited to 2, its no-data pixels filled; None when empty, without valid pixels or
    constant (:func:`prepared`)."""
    return prepared(image)[0]


def prepared(image) -> tuple[np.ndarray | None, np.ndarray | None]:
    """:func:`normalised` and the mask of the no-data (non-finite) pixels, None where every pixel is valid.

    No-data pixels (a map-projected tile's outside, a mosaic's gaps) take the value of the nearest valid
    pixel: the fill meets the data without an edge, and it keeps the texture's local contrast, by which the
    blobs are ranked. A smooth fill (the valid pixels' local mean) lifts the blobs beside it: on rendered
    frames with bands of no-data, precision 0.907 against 0.918 with this fill.
    """
    img = as_gray_float(image)
    if img.size == 0 or min(img.shape) < 8:
        return None, None
    nodata = ~np.isfinite(img)
    if not nodata.any():
        nodata = None
    elif nodata.all():
        return None, None
    else:
        img = img[tuple(distance_transform_edt(nodata, return_distances=False, return_indices=True))]
    step = (slice(None, None, max(1, img.shape[0] // 256)), slice(None, None, max(1, img.shape[1] // 256)))
    probe = img[step] if nodata is None else img[step][~nodata[step]]
    if probe.size == 0:  # the valid pixels all lie between the samples
        probe = img[~nodata]
    lo, hi = np.percentile(probe, [0.5, 99.5])
    top = probe.max()
    if hi == top and hi > lo:
        # 0.5 % of the image or more at its very top is clipped (a saturated sensor, hot pixels): scaled by it,
        # the scene would be squeezed into a sliver of [0, 1] (a patch of 0.6 % at 16x the scene's level left
        # no crater on a rendered frame). The scale is the rest's.
        lo, hi = np.percentile(probe[probe < top], [0.5, 99.5])
    if not hi - lo > 1e-6 * max(1.0, abs(float(hi))):
        lo, hi = float(img.min()), float(img.max())
        if not hi - lo > 1e-6 * max(1.0, abs(hi)):
            return None, None
    # In place: img is this function's own copy (as_gray_float's, or the fill's).
    img -= np.float32(lo)
    img /= np.float32(hi - lo)
    # Pixels a whole range above the top (glints, hot pixels, a clipped top) limited there: at 1e7 on 0.1 % of
    # a rendered frame, their blobs had taken the candidate budget (9 craters found of 356). Rendered frames
    # reach 1.3.
    np.minimum(img, np.float32(2.0), out=img)
    return img, nodata


def sample(field: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field`` at float coordinates of any shape whose axes after the first hold fewer than
    32767 points together (remap's limit on a map's width), 0 off the field."""
    shape = x.shape
    xs = x.reshape(shape[0], -1).astype(np.float32, copy=False)
    ys = y.reshape(shape[0], -1).astype(np.float32, copy=False)
    out = np.empty(xs.shape, dtype=field.dtype)
    # The first axis becomes the maps' rows, in blocks below remap's limit of 32767, each written in place.
    for i in range(0, len(xs), 16384):
        cv2.remap(field, xs[i:i + 16384], ys[i:i + 16384], cv2.INTER_LINEAR, dst=out[i:i + 16384],
                  borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return out.reshape(shape)


def in_image(x, y, shape) -> np.ndarray:
    """Whether the points (x, y) (px, any shape) lie on an image of ``shape`` (rows, columns)."""
    h, w = shape
    return (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)


def pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    """``img`` and up to ``levels`` halvings of it by ``cv2.pyrDown``, stopping at a side under 16 px."""
    out = [img]
    for _ in range(levels):
        if min(out[-1].shape) < 16:
            break
        out.append(cv2.pyrDown(out[-1]))
    return out


@lru_cache(maxsize=1)
def worker_pool() -> ThreadPoolExecutor:
    """The :data:`WORKER_THREADS` threads that the detector's stages split their independent work over (numpy and
    OpenCV release the interpreter for their array work). Work run on them never submits more to them: with every
    thread waiting on a part queued behind it, none would finish."""
    return ThreadPoolExecutor(WORKER_THREADS, thread_name_prefix="craternav-detect")


# A forked child inherits the pool but not its threads: it would wait on them forever. It makes its own.
os.register_at_fork(after_in_child=worker_pool.cache_clear)
