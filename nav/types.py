"""Value types of the navigation room: image ellipses, crater rims and the camera.

Conventions are those of CONTRACT.md: an ellipse is ``(x, y, a, b, theta)`` with ``a >= b > 0`` and
``theta`` (major axis, from +u towards +v) in ``[-pi/2, pi/2)``; a crater rim is a circle in 3D with a
centre, a unit rim-plane normal and a radius (metres); ``K`` is the 3x3 pinhole intrinsic matrix (pixels).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Ellipse", "Crater", "Camera", "DegenerateGeometryError", "wrap_angle", "intrinsic_matrix", "det3"]


def wrap_angle(theta):
    """Wrap an ellipse tilt (period pi) into ``[-pi/2, pi/2)``; works on scalars and arrays."""
    w = np.mod(np.asarray(theta, dtype=float) + np.pi / 2, np.pi) - np.pi / 2
    # Just below -pi/2 the sum is a tiny negative, whose mod rounds up to pi: that is -pi/2.
    return np.where(w >= np.pi / 2, -np.pi / 2, w)[()]


def intrinsic_matrix(K) -> np.ndarray:
    """``K`` as a float 3x3 pinhole intrinsic matrix scaled to ``K[2, 2] = 1`` (a new array; a conic or a
    projection is the same up to scale).

    Raises
    ------
    ValueError
        Naming ``K``, where it is not a finite, non-singular 3x3 matrix of numbers.
    """
    try:
        M = np.asarray(K, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"K: expected a finite, non-singular 3x3 matrix of numbers, got {type(K).__name__}") from None
    if M.shape != (3, 3):
        raise ValueError(f"K: expected a finite, non-singular 3x3 matrix, got shape {M.shape}")
    # Scalar checks: the pose solvers call this per frame, where numpy's per-call overhead would dominate.
    if not all(map(math.isfinite, M.ravel().tolist())):
        raise ValueError("K: expected a finite, non-singular 3x3 matrix, got NaN or inf")
    # Scaled to its largest entry first: K is one up to scale, and the cube of a K[2, 2] of 1e103 overflows.
    M = M / (max(map(abs, M.ravel().tolist())) or 1.0)
    k22 = float(M[2, 2])
    if abs(k22) < 1e-12 or abs(det3(M) / k22**3) < 1e-9:
        raise ValueError("K: expected a finite, non-singular 3x3 matrix, got a singular one")
    return M / k22


def det3(M) -> float:
    """Determinant of one 3x3 matrix, in scalar arithmetic (np.linalg.det costs more in call overhead)."""
    (a, b, c), (d, e, f), (g, h, i) = np.asarray(M).tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def set_read_only_fields(value, **arrays) -> None:
    """From a frozen dataclass's ``__post_init__``: its fields set to read-only copies of ``arrays``, so that
    nothing changes them behind the checks made there."""
    for name, arr in arrays.items():
        arr = np.array(arr)
        arr.setflags(write=False)
        object.__setattr__(value, name, arr)


def _finite_vector(name: str, value, length: int) -> np.ndarray:
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (length,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected {length} finite numbers, got {value!r}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class Ellipse:
    """An ellipse ``(x, y, a, b, theta)`` in pixels (image) or metres (a plane).

    ``a >= b > 0`` are the semi-axes, ``theta`` the major-axis angle in ``[-pi/2, pi/2)``. Use
    :meth:`from_params` to build one from parameters in any order (it swaps axes and wraps the angle).
    """

    x: float
    y: float
    a: float
    b: float
    theta: float

    def __post_init__(self):
        for name in ("x", "y", "a", "b", "theta"):
            v = getattr(self, name)
            if not isinstance(v, (int, float, np.floating, np.integer)) or not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
            object.__setattr__(self, name, float(v))
        if not self.a >= self.b > 0:
            raise ValueError(f"a, b: expected a >= b > 0, got a={self.a}, b={self.b}")
        if not -math.pi / 2 <= self.theta < math.pi / 2:
            raise ValueError(f"theta: expected a value in [-pi/2, pi/2), got {self.theta}")

    @classmethod
    def from_params(cls, x, y, a, b, theta) -> "Ellipse":
        """Canonical ellipse from any semi-axes order and any angle (axes swapped, angle wrapped)."""
        a, b, theta = float(a), float(b), float(theta)
        if b > a:
            a, b, theta = b, a, theta + math.pi / 2
        return cls(float(x), float(y), a, b, float(wrap_angle(theta)))

    def as_array(self) -> np.ndarray:
        """``[x, y, a, b, theta]`` as a float array of shape (5,)."""
        return np.array([self.x, self.y, self.a, self.b, self.theta])

    def conic(self) -> np.ndarray:
        """The 3x3 conic matrix of this ellipse (see :func:`craternav.nav.conics.ellipse_to_conic`)."""
        from .conics import ellipse_to_conic

        return ellipse_to_conic(self.x, self.y, self.a, self.b, self.theta)


@dataclass(frozen=True, eq=False)
class Crater:
    """A crater rim: a circle in 3D, world metres.

    Parameters
    ----------
    id : int or str
        Catalogue identifier.
    center : array_like, shape (3,)
        Rim centre in the world frame (m).
    normal : array_like, shape (3,)
        Rim-plane normal; normalised to unit length on construction.
    radius : float
        Rim radius (m), > 0.
    """

    id: int | str
    center: np.ndarray
    normal: np.ndarray
    radius: float

    def __post_init__(self):
        object.__setattr__(self, "center", _finite_vector("center", self.center, 3))
        n = np.array(_finite_vector("normal", self.normal, 3))
        norm = float(np.linalg.norm(n))
        if norm < 1e-12:
            raise ValueError(f"normal: expected a non-zero vector, got {self.normal!r}")
        n = n / norm
        n.setflags(write=False)
        object.__setattr__(self, "normal", n)
        r = self.radius
        if not isinstance(r, (int, float, np.floating, np.integer)) or not math.isfinite(r) or r <= 0:
            raise ValueError(f"radius: expected a finite number > 0, got {r!r}")
        object.__setattr__(self, "radius", float(r))


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera: intrinsics ``K`` (3x3, pixels) and the image size in pixels."""

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        K = intrinsic_matrix(self.K)
        K.setflags(write=False)
        object.__setattr__(self, "K", K)
        for name in ("width", "height"):
            v = getattr(self, name)
            if int(v) != v or v <= 0:
                raise ValueError(f"{name}: expected a positive integer number of pixels, got {v!r}")
            object.__setattr__(self, name, int(v))

    @property
    def focal_px(self) -> float:
        """Mean focal length (pixels)."""
        return 0.5 * float(self.K[0, 0] + self.K[1, 1])

    @classmethod
    def from_fov(cls, width: int, height: int, fov_deg: float) -> "Camera":
        """A square-pixel camera with horizontal field of view ``fov_deg`` and the centred principal point."""
        if not 0 < fov_deg < 180:
            raise ValueError(f"fov_deg: expected a value in (0, 180), got {fov_deg!r}")
        f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
        K = np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])
        return cls(K, width, height)

    @classmethod
    def table1(cls) -> "Camera":
        """The seed's camera (Gao et al. 2015, Table 1): 1024 x 1024 px, 45 deg FOV, f = 1236.1 px."""
        return cls.from_fov(1024, 1024, 45.0)


class DegenerateGeometryError(ValueError):
    """The crater geometry does not determine a pose (concentric or collinear rims, an edge-on ellipse,
    an ill-conditioned Fisher information): reported instead of returning an unreliable pose."""
