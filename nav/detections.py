"""Detected craters as values and as files: :class:`Detections`, their CSV (``craternav detect --out``) and the
CSV of labelled craters that adapts the detector (``craternav adapt``).

Identification and pose take a :class:`Detections` from any detector, so this module needs numpy alone.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from .csvfile import numbers, read_rows, write_rows
from .ellipse_fit import canonical
from .types import set_read_only_fields

__all__ = ["Detections", "CSV_COLUMNS", "write_detections_csv", "read_detections_csv", "read_labels_csv"]

CSV_COLUMNS = ("x", "y", "a", "b", "theta", "sigma_x", "sigma_y", "sigma_a", "sigma_b", "sigma_theta", "score")


@dataclass(frozen=True, eq=False)
class Detections:
    """Detected crater rims in one image.

    Attributes
    ----------
    ellipses : ndarray, shape (N, 5)
        ``(x, y, a, b, theta)``: centre (px), semi-axes ``a >= b`` (px), major-axis angle (rad) from +u
        towards +v in ``[-pi/2, pi/2)``.
    sigma : ndarray, shape (N, 5)
        1-sigma uncertainties of the same parameters (px, px, px, px, rad).
    score : ndarray, shape (N,)
        Confidence in [0, 1]; higher is more crater-like.
    sun_azimuth_image_deg : float or None
        Image-plane direction towards the Sun (deg from +u towards +v), as given or as estimated;
        None where there was nothing to estimate it from (an empty or constant image).
    """

    ellipses: np.ndarray
    sigma: np.ndarray
    score: np.ndarray
    sun_azimuth_image_deg: float | None = None

    def __post_init__(self):
        e = np.asarray(self.ellipses, dtype=float).reshape(-1, 5)
        s = np.asarray(self.sigma, dtype=float).reshape(-1, 5)
        c = np.asarray(self.score, dtype=float).reshape(-1)
        if s.shape != e.shape or c.shape != (e.shape[0],):
            raise ValueError(f"sigma, score: expected shapes {e.shape} and ({e.shape[0]},), got {s.shape} and {c.shape}")
        if not (np.all(np.isfinite(e)) and np.all(np.isfinite(s)) and np.all(np.isfinite(c))):
            raise ValueError("ellipses, sigma, score: expected finite values, got NaN or inf")
        if np.any(e[:, 3] <= 0) or np.any(e[:, 2] < e[:, 3]):
            raise ValueError("ellipses: expected semi-axes a >= b > 0")
        if np.any(s < 0):
            raise ValueError("sigma: expected non-negative uncertainties")
        if self.sun_azimuth_image_deg is not None and not math.isfinite(self.sun_azimuth_image_deg):
            raise ValueError(f"sun_azimuth_image_deg: expected a finite angle or None, got {self.sun_azimuth_image_deg!r}")
        set_read_only_fields(self, ellipses=e, sigma=s, score=c)

    def __len__(self) -> int:
        return int(self.ellipses.shape[0])

    @classmethod
    def empty(cls, sun_azimuth_image_deg: float | None = None) -> "Detections":
        """No detections."""
        return cls(np.zeros((0, 5)), np.zeros((0, 5)), np.zeros(0), sun_azimuth_image_deg)

    def subset(self, index) -> "Detections":
        """The detections at ``index`` (integer positions or a boolean mask)."""
        index = np.asarray(index)
        return Detections(self.ellipses[index], self.sigma[index], self.score[index], self.sun_azimuth_image_deg)


def write_detections_csv(path, detections: Detections) -> None:
    """Write detections as CSV (columns x,y,a,b,theta, their sigma_*, score), atomically."""
    if not isinstance(detections, Detections):
        raise ValueError(f"detections: expected a Detections, got {type(detections).__name__}")
    rows = ([repr(float(v)) for v in (*e, *s, c)]
            for e, s, c in zip(detections.ellipses, detections.sigma, detections.score))
    write_rows(path, CSV_COLUMNS, rows, "detections")


def read_detections_csv(path) -> Detections:
    """Read a detections CSV; only x,y,a,b,theta are required (missing sigmas read as 1 px / 0.1 rad,
    a missing score as 1). The sun azimuth is not stored and reads as None.

    Raises
    ------
    ValueError
        Naming the file and the missing column or the bad value.
    """
    path = os.fspath(path)
    rows = read_rows(path, CSV_COLUMNS[:5])
    vals = numbers(path, rows, CSV_COLUMNS, defaults=dict(zip(CSV_COLUMNS[5:], (1.0, 1.0, 1.0, 1.0, 0.1, 1.0))))
    e, sig = canonical(vals[:, :5], vals[:, 5:10])
    try:
        return Detections(e, sig, vals[:, 10])
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def read_labels_csv(path) -> tuple[np.ndarray, np.ndarray]:
    """Read labelled craters (for ``nav.adapt.adapt_verifier``): a CSV with columns ``x``, ``y`` (centre, px) and
    ``diameter`` (px); other columns are ignored.

    Returns
    -------
    centres_xy : ndarray, shape (M, 2)
    diameters : ndarray, shape (M,)

    Raises
    ------
    ValueError
        Naming the file and the missing column, or the row and column of a value that is not a finite
        number (a diameter must be > 0).
    """
    path = os.fspath(path)
    columns = ("x", "y", "diameter")
    rows = read_rows(path, columns)
    vals = numbers(path, rows, columns, finite=True, positive=("diameter",))
    return vals[:, :2], vals[:, 2]
