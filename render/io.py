"""Writing frames whole or not at all."""

from __future__ import annotations

import os
import uuid
from pathlib import Path

import cv2
import numpy as np


def write_png16(path, image) -> Path:
    """Write a 2-D uint16 image as a 16-bit grayscale PNG, atomically.

    The PNG is encoded in memory, written to a temporary file in the same folder and renamed
    over ``path``, so a reader never sees a partial file.

    Raises
    ------
    ValueError
        If ``image`` is not a 2-D uint16 array.
    OSError
        Naming ``path`` (not the temporary file) where encoding or writing fails; no file is left behind.
    """
    image = np.asarray(image)
    if image.ndim != 2 or image.dtype != np.uint16 or image.size == 0:
        raise ValueError(f"image: expected a non-empty 2-D uint16 array, got shape {image.shape} dtype {image.dtype}")
    path = Path(path)
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    # A fresh name opened exclusively (not mkstemp, whose 0600 mode would survive the rename).
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp"
    try:
        with open(tmp, "xb") as fh:
            fh.write(encoded.tobytes())
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise OSError(f"{path}: cannot write the PNG ({exc.strerror or exc})") from exc
        raise
    return path
