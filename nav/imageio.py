"""Reading sensor images (files or arrays) into the detector's grayscale float form.

The detector takes any 2-D grayscale image: a rendered frame, a real orbiter frame, an 8- or 16-bit
file, or a float array. Everything that is not such an image is refused here with a one-line
``ValueError`` naming what is wrong, so that nothing downstream has to handle it. Non-finite pixels
(NaN, inf) are kept: they mark no-data, as in a map-projected tile's outside or a mosaic's gaps, and the
detector leaves them out.
"""

from __future__ import annotations

import contextlib
import os
import sys
import threading

import cv2
import numpy as np

__all__ = ["read_image", "check_image_file", "as_gray_float"]

_DECODER_LOCK = threading.Lock()
#: While a decode runs quiet: the real stderr's duplicate (None without one) and OpenCV's log level, to restore.
_quieted: list[tuple[int | None, int]] = []


@contextlib.contextmanager
def _codec_messages_silenced():
    """OpenCV's codecs complain of a damaged file themselves before they return nothing (libpng on the C
    stderr, libtiff through OpenCV's log): the ValueError that follows says it in one line instead. The
    redirection is process-wide, hence the lock, so that one thread's restore cannot leave another's stderr
    silenced."""
    with _DECODER_LOCK:
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        if sys.stderr is not None:
            sys.stderr.flush()  # what Python holds for stderr goes out before, not into the void
        try:
            saved = os.dup(2)
        except OSError:  # no stderr open (a daemon's): nothing to silence there
            saved = None
        if saved is not None:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 2)
            os.close(devnull)
        _quieted.append((saved, level))
        try:
            yield
        finally:
            _quieted.clear()
            if saved is not None:
                os.dup2(saved, 2)
                os.close(saved)
            cv2.utils.logging.setLogLevel(level)


def _after_fork_in_child() -> None:
    """A child forked while another thread decodes inherits the held lock and the silenced stderr, but not the
    thread that would release them."""
    global _DECODER_LOCK
    if _quieted:
        saved, level = _quieted.pop()
        if saved is not None:
            os.dup2(saved, 2)
        cv2.utils.logging.setLogLevel(level)
    _DECODER_LOCK = threading.Lock()


os.register_at_fork(after_in_child=_after_fork_in_child)


def as_gray_float(image, name: str = "image") -> np.ndarray:
    """Validate a 2-D grayscale array and return it as a new float32 array (the detector normalises that copy in
    place). Values keep their scale, except where float32 would lose them: wider values (float64, 32- and 64-bit
    integers) whose spread lies beyond its range (about 1e-30 to 1e30), or is under a millionth of their size
    (a large offset), are mapped to 0-1 first, in float64.

    Parameters
    ----------
    image : array_like, shape (H, W)
        Boolean, integer or floating-point values; non-finite floats are no-data pixels.
    name : str
        Parameter name used in error messages.

    Returns
    -------
    ndarray, shape (H, W), float32
        May have zero size (an empty image): callers treat that as "nothing to detect".

    Raises
    ------
    ValueError
        Not an array of numbers, or not 2-D.
    """
    if image is None:
        raise ValueError(f"{name}: expected a 2-D grayscale array, got None")
    arr = np.asarray(image)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"{name}: expected a numeric (bool, integer or float) array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D grayscale array, got shape {arr.shape}")
    if arr.dtype.itemsize > 4 or (arr.dtype.kind in "iu" and arr.dtype.itemsize == 4):
        wide = arr.astype(np.float64)
        finite = wide[np.isfinite(wide)]
        if finite.size:
            lo, hi = float(finite.min()), float(finite.max())
            size, span = max(abs(lo), abs(hi)), hi - lo
            if span > 0 and not (1e-30 < span and size < 1e30 and size < 1e6 * span):
                return ((wide - lo) / span).astype(np.float32)
    return arr.astype(np.float32)


def check_image_file(path) -> None:
    """Raise the ValueError :func:`read_image` would for a file that is missing, empty or of no image format it
    reads, from its header alone (cheap: a command checks all its images so before it works on the first).
    A damaged file past its header is found only when read."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"image: expected an existing image file, got {path!r}")
    if os.path.getsize(path) == 0:
        raise ValueError(f"image: expected an image file, got an empty file {path!r}")
    if path.lower().endswith(".npy"):
        try:
            np.load(path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as exc:
            # numpy's words for a file that is no .npy read as advice to unpickle it: say what it is not.
            why = "not a .npy array file" if "pickle" in str(exc) else str(exc)
            raise ValueError(f"image: expected a readable .npy array in {path!r} ({why})") from None
    elif not cv2.haveImageReader(path):  # the signature alone: nothing to silence
        raise ValueError(f"image: expected a decodable image file, could not decode {path!r}")


def read_image(path) -> np.ndarray:
    """Read an image file (PNG, TIFF, JPEG, ... or ``.npy``) as a 2-D float32 grayscale array.

    Colour images are converted to gray (ITU-R BT.601 weights, OpenCV's ``COLOR_BGR2GRAY``); an alpha
    channel is dropped. Integer values keep their scale (0-255 or 0-65535). TIFFs that OpenCV does not
    decode (float16 samples, gray with alpha, colour of other depths than 8, 16 and 32-bit float) are read by
    ``tifffile``.

    Raises
    ------
    ValueError
        The file is missing, empty, not a decodable image, or not grayscale/colour.
    """
    path = os.fspath(path)
    check_image_file(path)
    if path.lower().endswith(".npy"):
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:  # past a sound header
            raise ValueError(f"image: expected a readable .npy array in {path!r} ({exc})") from None
    else:
        data = np.fromfile(path, dtype=np.uint8)
        with _codec_messages_silenced():
            arr = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        bgr = True
        if arr is None and path.lower().endswith((".tif", ".tiff")):
            arr, bgr = _tiff_samples(path), False
        if arr is None:
            raise ValueError(f"image: expected a decodable image file, could not decode {path!r}")
        if arr.ndim == 3 and arr.shape[2] in (3, 4):
            if arr.dtype in (np.uint8, np.uint16, np.float32):
                arr = cv2.cvtColor(arr[:, :, :3], cv2.COLOR_BGR2GRAY if bgr else cv2.COLOR_RGB2GRAY)
            else:  # depths cvtColor refuses: the same weights in float64
                w = np.array([0.114, 0.587, 0.299] if bgr else [0.299, 0.587, 0.114])
                arr = arr[:, :, :3].astype(np.float64) @ w
        elif arr.ndim == 3 and arr.shape[2] in (1, 2):  # gray, or gray and alpha
            arr = arr[:, :, 0]
    return as_gray_float(arr, name=f"image {path!r}")


def _tiff_samples(path: str):
    """The first image of a TIFF as ``tifffile`` reads it, with its samples last; None where it cannot."""
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            page = tif.pages[0]
            arr = page.asarray()
            if arr.ndim == 3 and page.planarconfig == tifffile.PLANARCONFIG.SEPARATE:
                arr = np.moveaxis(arr, 0, -1)
    except Exception:  # tifffile's errors have no common base: any of them is a file it cannot read
        return None
    return arr
