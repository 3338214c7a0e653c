"""Camera pose from crater rims: the seed's linear method, a PnP baseline and a maximum-likelihood fit.

Three solvers, each returning a :class:`PoseEstimate`:

- :func:`solve_linear`: Gao et al. (2015) after Wu and Hu (2002), for rims on the plane z = 0.
- :func:`solve_pnp_centres`: OpenCV's ``solvePnP`` on the ellipse centres (what a user reaches for today).
- :func:`estimate_pose`: the project's estimator: a maximum-likelihood fit of the pose to the measured
  ellipse parameters under the Gaussian noise model of :mod:`craternav.nav.crlb`, from several starts
  (the linear solution, PnP and nadir guesses, both planar-ambiguity branches, a grid over the camera
  tilt where the rim tilts make the likelihood rugged), keeping the lowest cost.
  It handles rims that are not coplanar (each has its own centre, normal and radius).

References
----------
.. [1] Gao, Shao, Leng, Xi, "An attitude and position determination algorithm of lander based on
       craters", J. Deep Space Exploration 2(3):241-245, 2015, eq. 8-14 (the linear method).
.. [2] Y. Wu, Z. Hu, "PnP problem revisited", and "camera calibration from the quasi-affine invariance
       of two parallel circles", 2002-2006 (the pairwise relation ``(G_j^-1 G_i) M = M (C_j^-1 C_i)``).
.. [3] K. Levenberg 1944, D. Marquardt 1963 (the damped Gauss-Newton iteration).
.. [4] T. Collins, A. Bartoli, "Infinitesimal plane-based pose estimation", IJCV 109:252-286, 2014
       (IPPE: both branches of a planar pose, used as starts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np
from scipy.linalg.lapack import dgeqrf, dgesdd

from .catalogue import Catalogue
from .conics import (
    conic_to_ellipse,
    ellipse_to_conic,
    is_real_ellipse,
    plane_conics,
    rim_ellipses,
    rim_plane_bases,
)
from .crlb import ellipse_jacobian, invert_fisher
from .types import Crater, DegenerateGeometryError, det3, intrinsic_matrix

__all__ = [
    "PoseEstimate",
    "solve_linear",
    "solve_pnp_centres",
    "estimate_pose",
    "TABLE1_SIGMA",
    "DegenerateGeometryError",
]

# Offsets (in tilt-free standard deviations) of the second round's screened grid along the two widest
# axes, and how many of its lowest-cost points are refined.
_GRID_WIDE = np.linspace(-7.0, 7.0, 11)
_GRID_UNIT = np.stack(np.meshgrid(_GRID_WIDE, _GRID_WIDE, indexing="ij"), axis=-1).reshape(-1, 2)  # (121, 2) nodes
_GRID_KEEP = 16
_GRID_NEEDED = 3.0  # tilt-free / full tilt standard deviation above which round 2 searches a grid
_PROFILE_ITER = 1  # chord-method steps that put each grid node on the tilt-free valley
_PROFILE_FREE = np.array([0, 1, 2, 5])  # position and heading: what the valley's profile fits at fixed tilts
_LINEAR_MAX = 12  # most rims the linear start is solved from (its pairs grow as N^2)

#: The seed's measurement noise (Table 1): 5 px on centre and semi-axes, 1.25 deg on the tilt.
TABLE1_SIGMA = np.array([5.0, 5.0, 5.0, 5.0, np.radians(1.25)])


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """A camera pose, ``x_cam = R @ x_world + t``.

    Attributes
    ----------
    R : ndarray, shape (3, 3)
        ``R_cw``, a proper rotation.
    t : ndarray, shape (3,)
        ``t_cw`` (m).
    covariance : ndarray, shape (6, 6) or None
        Covariance of ``(px, py, pz, wx, wy, wz)``: the camera position in the world (m), then a small
        rotation of the camera frame (rad), ``R_true = exp([w]_x) R`` (:data:`craternav.nav.crlb.PARAMETER_ORDER`).
        The inverse Fisher information at the estimate; None for the solvers that do not model noise.
    cost : float
        Chi-square of the whitened ellipse residuals at the estimate (NaN where not computed).
    dof : int
        Degrees of freedom of ``cost``: 5 N - 6.
    method : str
        The solver and, for :func:`estimate_pose`, the start that won.
    """

    R: np.ndarray
    t: np.ndarray
    covariance: np.ndarray | None = None
    cost: float = float("nan")
    dof: int = 0
    method: str = ""

    @property
    def position(self) -> np.ndarray:
        """Camera position in the world, ``-R^T t`` (m)."""
        return -self.R.T @ self.t

    @property
    def chi2(self) -> float:
        """Alias of :attr:`cost`."""
        return self.cost


# ---------------------------------------------------------------------------------------------- inputs


def _numbers(x, name: str) -> np.ndarray:
    """``x`` as a float array; a ValueError naming the argument where it is not a regular array of numbers."""
    try:
        return np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected an array of numbers, got {type(x).__name__} "
                         f"({str(exc).split('.')[0]})") from None


def _image_ellipses(image_conics) -> np.ndarray:
    """(N, 5) ellipse parameters from (N, 3, 3) image conics or (N, 5) ellipses."""
    A = _numbers(image_conics, "image_conics")
    if A.ndim == 2 and A.shape[1] == 5:
        if not np.all(np.isfinite(A)):
            raise ValueError("image_conics: expected finite values, got NaN or inf")
        if np.any(A[:, 3] <= 0) or np.any(A[:, 2] < A[:, 3]):
            raise ValueError("image_conics: expected ellipses with a >= b > 0")
        return A.copy()
    if A.ndim != 3 or A.shape[1:] != (3, 3):
        raise ValueError(f"image_conics: expected (N, 3, 3) conics or (N, 5) ellipses, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ValueError("image_conics: expected finite values, got NaN or inf")
    bad = np.flatnonzero(~np.atleast_1d(is_real_ellipse(A)))
    if bad.size:
        raise ValueError(f"image_conics[{bad[0]}]: expected a real ellipse, got a conic that is not one")
    return conic_to_ellipse(A)


def _check_count(n: int, m: int, name: str = "craters"):
    """One of ``name`` (``m``) per image conic (``n``), and at least 3."""
    if n != m:
        raise ValueError(f"{name}: expected one per image conic ({n}), got {m}")
    if n < 3:
        raise ValueError(f"image_conics: expected at least 3 craters, got {n}")


def _plane_circles(plane_conics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rims on z = 0 from (N, 3, 3) plane conics: centres (N, 3), normals (N, 3), radii (N,)."""
    C = _numbers(plane_conics, "craters")
    if not np.all(np.isfinite(C)):
        raise ValueError("craters: expected finite values, got NaN or inf")
    bad = np.flatnonzero(~np.atleast_1d(is_real_ellipse(C)))
    if bad.size:
        raise ValueError(f"craters[{bad[0]}]: expected a real ellipse (a crater rim), got a conic that is not one")
    e = conic_to_ellipse(C)
    if np.any(e[:, 2] - e[:, 3] > 1e-6 * e[:, 2]):
        i = int(np.argmax(e[:, 2] - e[:, 3]))
        raise ValueError(f"craters[{i}]: expected a circular rim (a = b), got a = {e[i, 2]:.6g}, b = {e[i, 3]:.6g}")
    n = len(e)
    return np.c_[e[:, :2], np.zeros(n)], np.tile([0.0, 0.0, 1.0], (n, 1)), 0.5 * (e[:, 2] + e[:, 3])


def _crater_arrays(craters) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rims (centres, unit normals, radii) from a Catalogue, a sequence of Crater or of 3x3 plane conics."""
    if isinstance(craters, Catalogue):
        return np.array(craters.centers), np.array(craters.normals), np.array(craters.radii)
    expected = "craters: expected a Catalogue, a sequence of Crater, or (N, 3, 3) plane conics on z = 0"
    try:
        items = list(craters) if not isinstance(craters, np.ndarray) else craters
    except TypeError:
        raise ValueError(f"{expected}, got {type(craters).__name__}") from None
    if len(items) and all(isinstance(c, Crater) for c in items):
        return (
            np.array([c.center for c in items]),
            np.array([c.normal for c in items]),
            np.array([c.radius for c in items]),
        )
    try:
        arr = np.asarray(items, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(expected) from None
    if arr.ndim == 3 and arr.shape[1:] == (3, 3):
        return _plane_circles(arr)
    raise ValueError(expected)


def _check_spread(centers: np.ndarray, radii: np.ndarray):
    """Raise on nearly concentric or collinear rim centres (the pose is then barely determined)."""
    d = centers - centers.sum(axis=0) / len(centers)
    s0, s1 = np.linalg.svd(d, compute_uv=False)[:2].tolist()
    _check_spread_values(s0, s1, radii.sum() / len(radii))


def _check_spread_values(s0: float, s1: float, mean_radius: float):
    """:func:`_check_spread` from the two largest singular values ``s0 >= s1`` of the centred rim centres."""
    if s0 < 1e-3 * mean_radius:
        raise DegenerateGeometryError("craters: expected distinct rim centres, got (nearly) concentric rims")
    if s1 < 1e-3 * s0:
        raise DegenerateGeometryError("craters: expected rim centres that are not collinear, got (nearly) collinear ones")


def _check_edge_on(ellipses: np.ndarray, min_axis_ratio: float = 0.02):
    ratio = ellipses[:, 3] / ellipses[:, 2]
    if np.any(ratio < min_axis_ratio):
        i = int(np.argmin(ratio))
        raise DegenerateGeometryError(
            f"image_conics[{i}]: expected b/a >= {min_axis_ratio}, got {ratio[i]:.3g} (a rim seen nearly edge-on)"
        )


def _orthonormalise(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to M in the Frobenius norm (polar factor via SVD, det +1)."""
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if det3(R) < 0:
        R -= 2.0 * np.outer(U[:, 2], Vt[2])  # U diag(1, 1, -1) Vt
    return R


# ---------------------------------------------------------------------------------------- linear method
#
# At the few craters of a frame the linear method's cost is the number of NumPy calls, not the arithmetic:
# the conics travel as one component-major array (row k: entry k of every conic, contiguous), each step
# is one call on it whatever N, and the per-crater checks run on Python floats.

# Row-major indices of the four entries whose products make each cofactor of a 3x3 matrix:
# cof_ij = X[i+1, j+1] X[i+2, j+2] - X[i+1, j+2] X[i+2, j+1], indices mod 3.
_COFACTOR_INDEX = np.array(
    [[3 * ((i + u) % 3) + (j + v) % 3 for i in range(3) for j in range(3)] for u, v in ((1, 1), (2, 2), (1, 2), (2, 1))]
)
_TRIU9 = np.asfortranarray(np.triu(np.ones((9, 9))))  # Fortran order: R comes out as LAPACK takes it
_PAIRS: dict[int, tuple[np.ndarray, np.ndarray]] = {}


@lru_cache(maxsize=8)
def _stack_map(K_bytes: bytes) -> np.ndarray:
    """The (18, 9) map from a conic's row-major entries to those of its symmetric part (rows 2k) and of
    ``K^T X K`` for that part (rows 2k + 1), for the K whose bytes are given (cached: one camera recurs)."""
    K = np.frombuffer(K_bytes).reshape(3, 3)
    symmetric = 0.5 * (np.eye(9) + np.eye(9)[[0, 3, 6, 1, 4, 7, 2, 5, 8]])
    # Row-major vec(K^T X K) = (K (x) K)^T vec(X).
    normalised = (K[:, None, :, None] * K[None, :, None, :]).reshape(9, 9).T @ symmetric
    return np.stack([symmetric, normalised], axis=1).reshape(18, 9)


def _pair_rows() -> tuple[np.ndarray, np.ndarray]:
    """Where a pair's 81 entries of ``L = P (x) I - I (x) Q^T`` take their two terms from ``[vec P, vec Q, 0]``.

    Row-major vec: ``vec(P M) = (P (x) I) m`` and ``vec(M Q) = (I (x) Q^T) m``, so
    ``L[(a, b), (c, d)] = P[a, c] delta_bd - delta_ac Q[d, b]``: entry ``plus`` minus entry ``minus``, 18
    (the zero) where a delta vanishes. The entries are ordered ``(c, d, a, b)``: L's columns outermost, so
    that the stacked pairs come out as L in the column-major order LAPACK takes.
    """
    plus, minus = np.full((2, 3, 3, 3, 3), 18)
    for a, b, c in np.ndindex(3, 3, 3):
        plus[c, b, a, b] = 3 * a + c
        minus[a, c, a, b] = 9 + 3 * c + b
    return plus.ravel(), minus.ravel()


_PAIR_PLUS, _PAIR_MINUS = _pair_rows()


def _pairs(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Columns ``j`` and ``i`` of :func:`_conic_stack`'s stack for all pairs ``i < j`` of n rims, each pair's
    normalised image conics then its plane conics (cached: the same few counts recur)."""
    if n not in _PAIRS:
        i, j = np.triu_indices(n, k=1)
        _PAIRS[n] = np.c_[j + 2 * n, j + n].ravel(), np.c_[i + 2 * n, i + n].ravel()
    return _PAIRS[n]


def _conic_stack(X: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The linear method's conics, component-major, with their cofactors and determinants.

    Parameters
    ----------
    X : ndarray, shape (2N, 9)
        Image conics A then plane conics C, row-major.
    K : ndarray, shape (3, 3)

    Returns
    -------
    Z : ndarray, shape (9, 4N)
        Columns: A and C made symmetric, then ``G = K^T A K``, then the same map of C (unused; it keeps
        the map one product).
    cof : ndarray, shape (9, 4N)
        Their cofactor matrices (the transposed adjugates), in closed form: np.linalg.det and inv cost
        mostly call overhead here.
    det : ndarray, shape (4N,)
    """
    Z = (_stack_map(K.tobytes()) @ X.T).reshape(9, -1)
    T = Z.take(_COFACTOR_INDEX, axis=0)
    cof = T[0] * T[1] - T[2] * T[3]
    return Z, cof, np.add.reduce(Z[:3] * cof[:3], axis=0)


def _frame_rotation(r1: tuple, r2: tuple) -> np.ndarray:
    """The rotation nearest to ``B = [r1 r2 r1 x r2]`` in the Frobenius norm (B's polar factor), in closed form.

    ``r3 = r1 x r2`` is orthogonal to r1 and r2, so ``B^T B`` is block diagonal: the Gram matrix S of r1
    and r2, and ``|r3|^2 = det S``. The polar factor ``B (B^T B)^-1/2`` is then ``[r1 r2] S^-1/2`` beside
    ``r3 / |r3|``; for a 2x2 S, ``sqrt(S) = (S + d I) / tau`` with ``d = sqrt(det S)`` and
    ``tau = sqrt(tr S + 2 d)``, so ``S^-1/2 = adj(S + d I) / (d tau)``. ``det B = d^2 > 0``: the factor
    is a proper rotation. Parallel r1 and r2 (``d = 0``) leave it to :func:`_orthonormalise`.
    """
    a1, a2, a3 = r1
    b1, b2, b3 = r2
    c1, c2, c3 = a2 * b3 - a3 * b2, a3 * b1 - a1 * b3, a1 * b2 - a2 * b1
    d = math.sqrt(c1 * c1 + c2 * c2 + c3 * c3)
    if d == 0.0:
        return _orthonormalise(np.array([[a1, b1, c1], [a2, b2, c2], [a3, b3, c3]]))
    s11, s12, s22 = a1 * a1 + a2 * a2 + a3 * a3, a1 * b1 + a2 * b2 + a3 * b3, b1 * b1 + b2 * b2 + b3 * b3
    k = 1.0 / (d * math.sqrt(s11 + s22 + 2.0 * d))
    u, v, w = (s22 + d) * k, -s12 * k, (s11 + d) * k
    return np.array([
        u * a1 + v * b1, v * a1 + w * b1, c1 / d,
        u * a2 + v * b2, v * a2 + w * b2, c2 / d,
        u * a3 + v * b3, v * a3 + w * b3, c3 / d,
    ]).reshape(3, 3)


def _linear_solution(Z: np.ndarray, cof: np.ndarray, det: np.ndarray, centroid: tuple[float, float]) -> PoseEstimate:
    """The linear method from :func:`_conic_stack`'s output and the rims' centroid on the plane (x, y)."""
    n = len(det) // 4
    # Each conic X scaled to det 1, X / g with g = cbrt(det X) (real ellipses have det != 0), has the
    # inverse adj(X) g / det X, adj(X) = cof(X)^T.
    g = np.cbrt(det)
    jj, ii = _pairs(n)
    terms = np.zeros((len(jj) // 2, 19))
    np.matmul((cof * (g / det)).T.take(jj, axis=0).reshape(-1, 2, 3, 3).swapaxes(2, 3),
              (Z / g).T.take(ii, axis=0).reshape(-1, 2, 3, 3), out=terms[:, :18].reshape(-1, 2, 3, 3))
    # All pairs' rows of L, stacked (see _pair_rows); gathered, not a product with a 0/1 matrix, which
    # threaded BLAS would slow at large N.
    by_entry = terms.T
    L = np.subtract(by_entry.take(_PAIR_PLUS, axis=0), by_entry.take(_PAIR_MINUS, axis=0)).reshape(9, -1).T
    # L's right singular vectors are those of R in L = QR: the QR step spares the left ones (one per row of
    # L, 9 per pair) that an SVD of L forms.
    qr = dgeqrf(L, overwrite_a=1)[0]
    _, sv, Vt, info = dgesdd(qr[:9] * _TRIU9, overwrite_a=1)
    if info > 0:
        raise np.linalg.LinAlgError("SVD did not converge")
    if sv[-2] < 1e-9 * sv[0]:
        raise DegenerateGeometryError("craters: expected a one-dimensional solution space, got a degenerate geometry")
    m1, m2, m3, m4, m5, m6, m7, m8, m9 = Vt[-1].tolist()
    scale = math.sqrt(m2 * m2 + m5 * m5 + m8 * m8)  # ||r2||
    # Depth of the rims' centroid: m7 x + m8 y + m9 > 0 in front of the camera.
    if m7 * centroid[0] + m8 * centroid[1] + m9 < 0:
        scale = -scale
    R = _frame_rotation((m1 / scale, m4 / scale, m7 / scale), (m2 / scale, m5 / scale, m8 / scale))
    return PoseEstimate(R=R, t=np.array([m3 / scale, m6 / scale, m9 / scale]), method="linear")


def _linear_pose(A: np.ndarray, C: np.ndarray, K: np.ndarray, plane_xy: np.ndarray) -> PoseEstimate:
    """The linear method on validated input: image conics A, plane conics C (N, 3, 3), their rim centres (N, 2)."""
    return _linear_solution(*_conic_stack(np.concatenate([A, C]).reshape(-1, 9), K),
                            (plane_xy.sum(axis=0) / len(plane_xy)).tolist())


def solve_linear(image_conics, plane_conics, K) -> PoseEstimate:
    """The seed's linear pose from N >= 3 crater rims on the plane z = 0 (Gao et al. 2015, eq. 8-14).

    With ``G_i = K^T A_i K`` (the image conic in normalised coordinates) and the plane conic ``C_i``, both
    scaled to determinant 1, ``M = [r1 r2 t]`` satisfies ``(G_j^-1 G_i) M = M (C_j^-1 C_i)`` for every pair,
    i.e. ``[(G_j^-1 G_i) (x) I - I (x) (C_j^-1 C_i)^T] m = 0`` with ``m`` the row-major vector of M. All
    pairs ``i < j`` are stacked and ``m`` is the right singular vector of the smallest singular value;
    it is scaled so that ``||r2|| = 1`` with the sign that puts the craters in front of the camera, and
    ``r3 = r1 x r2``, as in the paper. The paper does not say how to make R orthonormal under noise:
    here ``[r1 r2 r3]`` is replaced by its nearest rotation (its polar factor), t is kept as scaled.

    As in the paper, the plane's frame is the caller's, and it matters: under noise the least-squares solution
    changes with the frame's origin, and far from it the plane conics lose the rims' sizes beside their
    offset (on exact data from 1000 m, 1e-4 m of error 100 km from the origin, 6e-3 m at 300 km, and a
    degenerate system at 1000 km, as UTM coordinates would put a site). Give rims near the origin.

    Parameters
    ----------
    image_conics : array_like, shape (N, 3, 3)
        Image conics (pixels).
    plane_conics : array_like, shape (N, 3, 3)
        The rims' conics on z = 0 (world x, y metres), in the same order.
    K : array_like, shape (3, 3)

    Returns
    -------
    PoseEstimate
        ``covariance`` None, ``cost`` NaN.

    Raises
    ------
    ValueError
        Bad input (CONTRACT.md); :class:`DegenerateGeometryError` when the null space is not one-dimensional.
    """
    K = intrinsic_matrix(K)
    A = _numbers(image_conics, "image_conics")
    C = _numbers(plane_conics, "plane_conics")
    if A.ndim != 3 or A.shape[1:] != (3, 3):
        raise ValueError(f"image_conics: expected an (N, 3, 3) array of conics, got shape {A.shape}")
    if C.ndim != 3 or C.shape[1:] != (3, 3):
        raise ValueError(f"plane_conics: expected an (N, 3, 3) array of conics, got shape {C.shape}")
    n = len(A)
    _check_count(n, len(C), "plane_conics")
    X = np.concatenate([A, C]).reshape(-1, 9)
    if not np.isfinite(X).all():
        name = "image_conics" if not np.isfinite(A).all() else "plane_conics"
        raise ValueError(f"{name}: expected finite values, got NaN or inf")
    # Each to its largest entry: a conic is one up to scale, and one of 1e-110 or 1e110 would underflow or
    # overflow in its determinant below.
    X = X / np.maximum(np.abs(X).max(axis=1, keepdims=True), 1e-300)
    Z, cof, det = stack = _conic_stack(X, K)
    (p, s), (c20, c21, c22), d = Z[:5:4, : 2 * n].tolist(), cof[6:, : 2 * n].tolist(), det[: 2 * n].tolist()
    xs, ys, size = [], [], 0.0
    for k in range(2 * n):
        # conics.is_real_ellipse: the 2x2 block M definite (det M > 1e-12 tr(M)^2) and tr(M) det < 0, since
        # det = det M f(c) with the form's value f(c) at the centre of opposite sign to tr M.
        tr = p[k] + s[k]
        if not (c22[k] > 1e-12 * tr * tr and tr * d[k] < 0):
            name = "image_conics" if k < n else "plane_conics"
            raise ValueError(f"{name}[{k % n}]: expected a real ellipse, got a conic that is not one")
        if k >= n:
            # A plane conic's centre -M^-1 m = (cof_20, cof_21) / cof_22 and size sqrt(-f(c) / (tr M / 2))
            # (the radius of a circle), f(c) = det / det M.
            xs.append(c20[k] / c22[k])
            ys.append(c21[k] / c22[k])
            size += math.sqrt(-2.0 * d[k] / (c22[k] * tr))
    # The centres' two singular values: the square roots of their 2x2 scatter matrix's eigenvalues.
    xc, yc = sum(xs) / n, sum(ys) / n
    sxx = sxy = syy = 0.0
    for x, y in zip(xs, ys):
        sxx, sxy, syy = sxx + (x - xc) * (x - xc), sxy + (x - xc) * (y - yc), syy + (y - yc) * (y - yc)
    half, rad = 0.5 * (sxx + syy), math.hypot(0.5 * (sxx - syy), sxy)
    _check_spread_values(math.sqrt(half + rad), math.sqrt(max(half - rad, 0.0)), size / n)
    return _linear_solution(*stack, (xc, yc))


# ------------------------------------------------------------------------------------------------ PnP


def _wide_triangle(points) -> np.ndarray:
    """Indices of three of the 2D ``points`` spanning a wide triangle (greedy: the point farthest from their
    mean, the one farthest from it, then the one farthest from the line through both)."""
    i = int(np.argmax(np.linalg.norm(points - points.mean(axis=0), axis=1)))
    j = int(np.argmax(np.linalg.norm(points - points[i], axis=1)))
    d = points[j] - points[i]
    k = int(np.argmax(np.abs(d[0] * (points[:, 1] - points[i, 1]) - d[1] * (points[:, 0] - points[i, 0]))))
    return np.array([i, j, k])


def _pnp(object_points, image_points, K, generic: bool):
    """OpenCV poses (list of (R, t)) of points.

    ``generic``: the poses of several solvers, as ``estimate_pose``'s starts: AP3P's (up to four) from the
    widest triangle of the points, SQPnP's, and where N >= 4 EPnP's and, for coplanar points, IPPE's two. Each
    solver has wrong basins of its own: with ``cv2.solvePnP``'s one pose and IPPE's on level rims for its PnP
    starts, ``estimate_pose`` ended a few km off in 35 of 1477 exact random views (3-6 rims, half of them tilted;
    34 of the 35 with 3 rims), with these in none. Otherwise the one pose of OpenCV's default solver, the
    ``solve_pnp_centres`` baseline.
    """
    obj = np.ascontiguousarray(object_points, dtype=np.float64)
    img = np.ascontiguousarray(image_points, dtype=np.float64)
    planar = np.linalg.svd(obj - obj.mean(axis=0), compute_uv=False)[2] < 1e-9 * max(1.0, np.abs(obj).max())
    if generic:
        tri = _wide_triangle(img)
        solvers = [lambda: cv2.solveP3P(obj[tri], img[tri], K, None, flags=cv2.SOLVEPNP_AP3P)]
        flags = [cv2.SOLVEPNP_SQPNP] + ([cv2.SOLVEPNP_EPNP] if len(obj) >= 4 else [])
        flags += [cv2.SOLVEPNP_IPPE] if planar and len(obj) >= 4 else []
        solvers += [lambda f=f: cv2.solvePnPGeneric(obj, img, K, None, flags=f)[:3] for f in flags]
        poses = []
        for solve in solvers:
            try:
                n, rvecs, tvecs = solve()
            except cv2.error:
                continue
            poses += [(cv2.Rodrigues(r)[0], t.reshape(3)) for r, t in zip(rvecs[:n], tvecs[:n])]
        return poses
    # OpenCV's default (iterative) solver needs 4 coplanar or 6 general points; SQPnP takes any N >= 3.
    flags = cv2.SOLVEPNP_ITERATIVE if len(obj) >= (4 if planar else 6) else cv2.SOLVEPNP_SQPNP
    try:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, None, flags=flags)
    except cv2.error:
        return []
    return [(cv2.Rodrigues(rvec)[0], tvec.reshape(3))] if ok else []


def solve_pnp_centres(image_conics, craters, K) -> PoseEstimate:
    """Baseline: ``cv2.solvePnP`` on the ellipse centres against the rim centres.

    OpenCV's default iterative solver where it applies (N >= 4 coplanar or N >= 6 rims), SQPnP otherwise. The projected rim centre is not the
    ellipse centre (a perspective bias of up to a few pixels), which this baseline ignores.

    Parameters
    ----------
    image_conics : array_like, shape (N, 3, 3) or (N, 5)
        Image conics, or ellipses ``(x, y, a, b, theta)``.
    craters : Catalogue, sequence of Crater, or (N, 3, 3) plane conics on z = 0
    K : array_like, shape (3, 3)
    """
    K = intrinsic_matrix(K)
    e = _image_ellipses(image_conics)
    c, _, r = _crater_arrays(craters)
    _check_count(len(e), len(c))
    _check_spread(c, r)
    sols = _pnp(c, e[:, :2], K, generic=False)
    if not sols:
        raise DegenerateGeometryError("craters: cv2.solvePnP found no pose")
    R, t = sols[0]
    return PoseEstimate(R=_orthonormalise(R), t=t, method="pnp")


# ------------------------------------------------------------------------------ maximum likelihood fit


def _default_sigma(ellipses: np.ndarray, pixel_sigma: float = 1.0) -> np.ndarray:
    """Noise of a fitted ellipse when none is given: ``pixel_sigma`` on centre and semi-axes, and on the
    tilt ``sqrt(2) pixel_sigma / (a - b)``, since the tilt of a near-circle is barely measured."""
    sig = np.full((len(ellipses), 5), float(pixel_sigma))
    with np.errstate(divide="ignore"):
        sig[:, 4] = np.sqrt(2.0) * pixel_sigma / np.maximum(ellipses[:, 2] - ellipses[:, 3], 0.0)
    return sig


_SWAP = [0, 1, 3, 2, 4]  # the other reading of (x, y, a, b, theta): a and b exchanged


class _Model:
    """Whitened residuals of measured ellipses against rims, with the a/b labelling ambiguity resolved.

    A measured ``(a, b, theta)`` with ``a >= b`` could have come from a true ellipse whose noisy axes
    swapped order; that reading is ``(b, a, theta + pi/2)``. Each crater takes whichever reading is
    closer (the larger term of the two-component likelihood), so a near-circle's tilt is compared
    modulo pi/2.
    """

    def __init__(self, K, ellipses, centers, normals, radii, weights):
        self.K, self.c, self.r = K, centers, radii
        self.u, self.v = rim_plane_bases(normals)
        swapped = ellipses[:, _SWAP].copy()
        swapped[:, 4] += np.pi / 2
        self.readings = np.stack([ellipses, swapped])  # (2, N, 5)
        self._weigh(weights)

    def _weigh(self, weights):
        self.w = weights  # (N, 5) inverse standard deviations (0 = ignored)
        self.w2 = np.stack([weights, weights[:, _SWAP]])

    def tilt_free(self) -> "_Model":
        """The same model with every tilt residual ignored."""
        out = object.__new__(_Model)
        out.K, out.c, out.r, out.u, out.v, out.readings = self.K, self.c, self.r, self.u, self.v, self.readings
        w = self.w.copy()
        w[:, 4] = 0.0
        out._weigh(w)
        return out

    def _picked(self, E):
        """Whitened residuals (..., N, 5) of the closer reading of each crater, and whether it is the swapped one."""
        d = self.readings.reshape((2,) + (1,) * (E.ndim - 2) + self.readings.shape[1:]) - E
        d[..., 4] = np.mod(d[..., 4] + np.pi / 2, np.pi) - np.pi / 2  # wrap_angle, inlined (hot path)
        d *= self.w2.reshape((2,) + (1,) * (E.ndim - 2) + self.w2.shape[1:])
        ss = np.einsum("...k,...k->...", d, d)
        swap = ss[1] < ss[0]
        return np.where(swap[..., None], d[1], d[0]), swap

    def residuals(self, R, p):
        """Whitened residuals (..., 5N) of poses (..., 3, 3), (..., 3), and whether every rim is in front."""
        t = -np.einsum("...ij,...j->...i", R, p)
        E, ok = rim_ellipses(self.K, R, t, self.c, self.u, self.v, self.r)
        res, _ = self._picked(E)
        return res.reshape(res.shape[:-2] + (-1,)), ok.all(axis=-1)

    def cost(self, R, p):
        res, ok = self.residuals(R, p)
        return np.where(ok, np.einsum("...k,...k->...", res, res), np.inf)

    def linearise(self, R, p):
        """Cost (...,), whitened residuals (..., 5N) and their Jacobian (..., 5N, 6)."""
        E, J, ok = ellipse_jacobian(self.K, R, p, self.c, self.u, self.v, self.r)
        r, swap = self._picked(E)
        # Residual = reading - prediction, whitened by the reading's weights: its Jacobian is -w dE for
        # either reading (reading 1 compares the measured b with the predicted a, so dE is not permuted).
        Jr = J * -np.where(swap[..., None], self.w2[1], self.w2[0])[..., None]
        lead = r.shape[:-2]
        r = r.reshape(lead + (-1,))
        cost = np.where(ok.all(axis=-1), np.einsum("...k,...k->...", r, r), np.inf)
        return cost, r, Jr.reshape(lead + (-1, 6))


def _levenberg_marquardt(
    model: _Model, R, p, max_iter: int = 40, tol: float = 1e-4, prune: float = 25.0, free=None, max_damping: float = 10.0,
    state=None,
):
    """Batched Levenberg-Marquardt [3]_ over S starts: (R (S,3,3), p (S,3)) -> poses, costs, residuals, Jacobians.

    A start stops once the Gauss-Newton decrease it predicts falls below ``tol`` (chi-square units), an
    accepted step gains less than ``10 tol``, a step predicted to gain less than ``100 tol`` (or than
    ``1e-5`` of the cost) fails (a kink of the two-reading likelihood, where the quadratic
    model does not hold), or the damping exceeds ``max_damping``.
    From the second iteration, starts whose cost exceeds the best by more than ``prune``, or that lie within
    one standard deviation of a better start, are dropped. ``free`` (6 booleans) restricts the fit to
    some parameters; ``prune = inf`` keeps every start. ``state`` is ``model.linearise(R, p)`` where
    the caller has it already.
    """
    free = None if free is None else np.asarray(free, dtype=float)
    R, p = np.array(R, dtype=float), np.array(p, dtype=float)
    lam = np.full(len(R), 1e-3)
    cost, r, J = model.linearise(R, p) if state is None else (np.array(x) for x in state)
    active = np.isfinite(cost)
    diag = np.arange(6)
    for it in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        Ja, ra = (J[idx], r[idx]) if idx.size < len(R) else (J, r)
        if free is not None:
            Ja = Ja * free
        JtJ = np.swapaxes(Ja, 1, 2) @ Ja
        g = (ra[:, None, :] @ Ja)[:, 0]
        A = JtJ.copy()
        lam_a = lam[idx, None]
        A[:, diag, diag] = JtJ[:, diag, diag] * (1.0 + lam_a) + 1e-12 * lam_a + (0.0 if free is None else 1.0 - free)
        step = -np.linalg.solve(A, g[..., None])[..., 0]
        # Predicted decrease of the damped step: -2 g.step - step.JtJ.step.
        predicted = -np.einsum("si,si->s", step, 2 * g + (JtJ @ step[..., None])[..., 0])
        Rn, pn = _retract(R[idx], p[idx], step)
        c2, r2, J2 = model.linearise(Rn, pn)
        c0 = cost[idx]
        better = c2 < c0
        small = (better & ((predicted < tol) | (c0 - c2 < 10 * tol))) \
            | (~better & (predicted < np.maximum(100 * tol, 1e-5 * c0)))
        acc = idx[better]
        R[acc], p[acc], cost[acc], r[acc], J[acc] = Rn[better], pn[better], c2[better], r2[better], J2[better]
        lam[idx] = np.where(better, lam[idx] * 0.2, lam[idx] * 10.0)
        # Stop where the model predicts, or the step achieved, no useful decrease; a kink of the
        # two-reading likelihood can keep Gauss-Newton dithering there at no gain.
        active[idx[small]] = False
        active &= lam < max_damping
        if it >= 1 and np.isfinite(prune) and len(R) > 1:
            active &= cost <= cost.min() + prune
            active &= ~_duplicates(R, p, cost, J)
    return R, p, cost, r, J


def _retract(R, p, delta):
    """Poses moved by parameter steps ``delta`` (S, 6): position added, attitude turned by the Cayley
    rotation ``(I - [h]_x)^-1 (I + [h]_x)``, ``h = w / 2``.

    It agrees with ``exp([w]_x)`` (:func:`craternav.nav.crlb.perturbed_poses`) to second order, so the
    Jacobians and covariances, taken w.r.t. exp, hold unchanged, and costs a third of the operations:
    ``I + k ([h]_x + h h^T - |h|^2 I)`` with ``k = 2 / (1 + |h|^2)``.
    """
    h = 0.5 * delta[:, 3:]
    n2 = np.einsum("si,si->s", h, h)
    k = 2.0 / (1.0 + n2)
    kh = k[:, None] * h
    C = kh[:, :, None] * h[:, None, :]
    C[:, [0, 1, 2], [0, 1, 2]] += (1.0 - k * n2)[:, None]
    C[:, 0, 1] -= kh[:, 2]
    C[:, 1, 0] += kh[:, 2]
    C[:, 0, 2] += kh[:, 1]
    C[:, 2, 0] -= kh[:, 1]
    C[:, 1, 2] -= kh[:, 0]
    C[:, 2, 1] += kh[:, 0]
    return C @ R, p + delta[:, :3]


def _duplicates(R, p, cost, J) -> np.ndarray:
    """Starts within one standard deviation (the best start's Fisher metric) of a start of lower cost."""
    best = int(np.argmin(cost))
    F = J[best].T @ J[best]
    # Offsets from the best: position, and the small-angle rotation vector (skew part) of R R_best^T.
    d = np.empty((len(R), 6))
    d[:, :3] = p - p[best]
    Rr = R @ R[best].T
    d[:, 3], d[:, 4], d[:, 5] = Rr[:, 2, 1] - Rr[:, 1, 2], Rr[:, 0, 2] - Rr[:, 2, 0], Rr[:, 1, 0] - Rr[:, 0, 1]
    d[:, 3:] *= 0.5
    # |d_a - d_b|_F^2 = q_a + q_b - 2 d_a^T F d_b.
    G = d @ F @ d.T
    q = np.diagonal(G)
    m2 = q[:, None] + q[None, :] - 2.0 * G
    return ((m2 < 1.0) & (cost[None, :] < cost[:, None])).any(axis=1)


def _grid_needed(J_full, p, centers):
    """``(J_free, sd_free)``, the tilt-free Jacobian and standard deviations, where :func:`estimate_pose` needs
    its grid of camera tilts at a pose (position ``p``) of full-likelihood Jacobian ``J_full`` (5N, 6); else None.

    Needed where the measured tilts sharpen the camera's tilt more than :data:`_GRID_NEEDED`-fold (near-circles
    with a precise tilt): the full cost is then rugged on the scale of the tilt-free uncertainty.
    """
    J_free = J_full.reshape(-1, 5, 6).copy()
    J_free[:, 4] = 0.0
    J_free = J_free.reshape(-1, 6)
    rng = float(np.linalg.norm(p - centers.mean(axis=0)))
    sd_free, sd_full = _scaled_fisher_sd(np.stack([J_free.T @ J_free, J_full.T @ J_full]), rng)[:, 3:5]
    return (J_free, sd_free) if np.max(sd_free / sd_full) > _GRID_NEEDED else None


def _scaled_fisher_sd(F, scale) -> np.ndarray:
    """Standard deviations of the six parameters from Fisher informations (..., 6, 6), position scaled by ``scale``."""
    s = np.array([scale] * 3 + [1.0] * 3)
    cov = np.linalg.pinv(F * s[:, None] * s[None, :])
    return np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 1e-24)) / s


def _profile_grid(coarse: _Model, model: _Model, R0, p0, J0, sd_tilt, keep: int):
    """Poses along the tilt-free cost's valley over a grid of the camera's two tilts; the ``keep`` of lowest full cost.

    The valley (the tilt/translation ambiguity) is followed by the chord method: position and heading
    at each node start from the linear prediction ``-F_oo^-1 F_ot dt`` of the tilt-free Fisher
    information ``F`` at the centre and take :data:`_PROFILE_ITER` Gauss-Newton steps with the
    centre's tilt-free Jacobian ``J0``, so the whole grid costs a few projections and no Jacobian.
    """
    dt = _GRID_UNIT * sd_tilt
    F = J0.T @ J0
    Jo = J0[:, _PROFILE_FREE]
    # One solve for both: the valley's linear prediction, and the chord step (J_o^T J_o)^-1 J_o^T.
    X = np.linalg.solve(F[_PROFILE_FREE[:, None], _PROFILE_FREE], np.hstack([F[_PROFILE_FREE, 3:5] @ dt.T, Jo.T]))
    delta = np.zeros((len(dt), 6))
    delta[:, 3:5] = dt
    delta[:, _PROFILE_FREE] = -X[:, : len(dt)].T
    chord = X[:, len(dt):]  # (4, 5N): the least-squares step of the centre's linearisation
    for it in range(_PROFILE_ITER + 1):
        Rg, pg = _retract(R0, p0, delta)
        E, ok = rim_ellipses(coarse.K, Rg, -np.einsum("sij,sj->si", Rg, pg), coarse.c, coarse.u, coarse.v, coarse.r)
        if it == _PROFILE_ITER:
            break
        # Residual = measurement - prediction, and J0 is the residual's Jacobian: step = -J0^+ res.
        res, _ = coarse._picked(E)
        delta[:, _PROFILE_FREE] -= res.reshape(len(dt), -1) @ chord.T
    res, _ = model._picked(E)
    cost = np.where(ok.all(axis=-1), np.einsum("snk,snk->s", res, res), np.inf)
    best = np.argsort(cost)[:keep]
    return Rg[best], pg[best]


def _nadir_starts(ellipses, centers, radii, K):
    """Poses looking straight down, from a 2D Procrustes fit of the image centres to the rim (x, y).

    A nadir camera with heading psi has ``R_cw = [[c, s, 0], [s, -c, 0], [0, 0, -1]]`` and sees the ground
    through the reflection ``Q = [[c, s], [s, -c]]`` scaled by 1 / altitude. The fit gives Q, the altitude
    from the centres' spread, and a second altitude from the apparent sizes (``f r / a``): two starts.
    """
    xn = (np.c_[ellipses[:, :2], np.ones(len(ellipses))] @ np.linalg.inv(K).T)[:, :2]
    w = centers[:, :2]
    mw, mx = w.mean(axis=0), xn.mean(axis=0)
    a, b = w - mw, xn - mx
    U, sv, Vt = np.linalg.svd(b.T @ a)
    d = -np.linalg.det(U @ Vt)  # det(Q) = -1: the view from above is mirrored
    Q = U @ np.diag([1.0, d]) @ Vt
    inv_alt = (sv[0] + d * sv[1]) / max(np.sum(a * a), 1e-300)
    f = 0.5 * (K[0, 0] + K[1, 1])
    R = np.zeros((3, 3))
    R[:2, :2] = Q
    R[2, 2] = -1.0
    out = []
    for alt in (1.0 / inv_alt if inv_alt > 0 else np.nan, float(np.median(f * radii / ellipses[:, 2]))):
        pos_xy = mw - Q.T @ mx * alt
        out.append((R, np.array([pos_xy[0], pos_xy[1], centers[:, 2].mean() + alt])))
    return out


def estimate_pose(
    image_conics,
    craters,
    K,
    sigma=None,
    *,
    initial=None,
    refine_only: bool = False,
    max_iter: int = 60,
) -> PoseEstimate:
    """Maximum-likelihood camera pose from crater rims (the project's estimator).

    Minimises ``sum_i || W_i (e_i - f_i(R, p)) ||^2``, the chi-square of the measured ellipse parameters
    ``e_i = (x, y, a, b, theta)`` against the projected rims ``f_i`` (closed form, any rim plane), with
    ``W_i = diag(1 / sigma_i)``, the tilt residual wrapped and the a/b reading of each near-circle chosen
    per crater (see ``_Model``). The tilt term of a near-circle is rugged: a small pose change turns its
    predicted major axis a lot, so the likelihood has many narrow basins. The search therefore runs:

    1. Two Levenberg-Marquardt steps (batched) on the tilt-free cost, which is smooth, from several
       starts: the seed's linear solution (rims on one horizontal plane), both IPPE branches on the
       centres, OpenCV's PnP, two nadir guesses, and ``initial`` (only ``initial`` with ``refine_only``).
       They need only reach the right basin; round 3 converges.
    2. Where the tilts sharpen the camera's tilt more than threefold, the profile of the tilt-free cost on
       an 11 x 11 grid of the two camera tilts (+-7 tilt-free standard deviations; position and heading
       follow the valley at each node by the chord method, no Jacobian per node), screened by the full
       cost; the 16 best nodes join the round-1 solutions.
    3. Levenberg-Marquardt on the full likelihood from all of them (starts far above the best, or
       within one standard deviation of a better one, are dropped as they go); the lowest cost wins and
       is polished to a tight tolerance.

    Every Jacobian is analytic and evaluated for all craters and starts at once.

    Parameters
    ----------
    image_conics : array_like, shape (N, 3, 3) or (N, 5)
        Image conics (pixels) or ellipses ``(x, y, a, b, theta)``, N >= 3.
    craters : Catalogue, sequence of Crater, or array_like (N, 3, 3)
        The matched rims: 3D circles, or plane conics on z = 0 (circles, world metres).
    K : array_like, shape (3, 3)
    sigma : array_like, broadcastable to (N, 5), optional
        Standard deviations of ``(x, y, a, b, theta)`` (px, px, px, px, rad); ``inf`` ignores a
        component. Default: 1 px on centre and axes, ``sqrt(2) / (a - b)`` rad on the tilt.
    initial : tuple (R_cw, t_cw), optional
        An extra start (a prior pose).
    refine_only : bool
        Start from ``initial`` alone (no linear, PnP or nadir starts): the fast path for a pose known
        roughly already (identification's hypotheses). Steps 1 and 2 run only where the tilt grid is needed
        at ``initial``; elsewhere step 3 starts from it.
    max_iter : int
        Most iterations of the full-likelihood round.

    Returns
    -------
    PoseEstimate
        With the 6x6 ``covariance`` (inverse Fisher information at the estimate) and ``cost`` (chi-square,
        ``dof = 5 N - 6``) for gating.

    Raises
    ------
    ValueError
        Bad input (CONTRACT.md), or ``refine_only`` without ``initial``.
    DegenerateGeometryError
        Concentric or collinear rims, a rim seen edge-on, an ill-conditioned Fisher information, or no start
        that converges with every rim in front of the camera.
    """
    if refine_only and initial is None:
        raise ValueError("initial: expected a pose (R_cw, t_cw) with refine_only=True, got None")
    K = intrinsic_matrix(K)
    e = _image_ellipses(image_conics)
    c, n, r = _crater_arrays(craters)
    _check_count(len(e), len(c))
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    if not (np.isfinite(c).all() and np.isfinite(n).all() and np.isfinite(r).all() and (r > 0).all()):
        raise ValueError("craters: expected finite centres and normals and radii > 0")
    _check_edge_on(e)
    _check_spread(c, r)
    if sigma is None:
        sig = _default_sigma(e)
    else:
        try:
            sig = np.broadcast_to(np.asarray(sigma, dtype=float), e.shape)
        except ValueError:
            raise ValueError(f"sigma: expected an array broadcastable to ({len(e)}, 5), got shape {np.shape(sigma)}") from None
        if np.isnan(sig).any() or (sig <= 0).any():
            raise ValueError("sigma: expected positive standard deviations (inf to ignore a component)")
    with np.errstate(divide="ignore"):
        w = np.where(np.isinf(sig), 0.0, 1.0 / sig)
    model = _Model(K, e, c, n, r, w)

    starts, labels = [], []

    def add(R, pos, label):
        # The solvers' rotations are orthonormal already (Rodrigues, SVD polar factor, nadir); a given
        # initial pose is made so.
        if np.isfinite(R).all() and np.isfinite(pos).all():
            starts.append((_orthonormalise(R) if label == "initial" else R, np.asarray(pos, dtype=float)))
            labels.append(label)

    if not refine_only:
        coplanar = (np.abs(n[:, 2]) > 1 - 1e-9).all() and np.ptp(c[:, 2]) < 1e-9 * max(1.0, np.abs(c).max())
        if coplanar:
            z0 = c[0, 2]
            shifted = np.c_[c[:, :2], np.zeros(len(c))]
            # The linear start from at most _LINEAR_MAX rims: its pairs grow as N^2, and it is only a start.
            sel = slice(None)
            if len(c) > _LINEAR_MAX:
                sel = np.unique(np.linspace(0, len(c) - 1, _LINEAR_MAX).round().astype(int))
            try:
                lin = _linear_pose(ellipse_to_conic(e[sel]), plane_conics(shifted[sel], r[sel]), K, shifted[sel, :2])
                add(lin.R, lin.position + [0.0, 0.0, z0], "linear")
            except ValueError:
                pass
        for R, t in _pnp(c, e[:, :2], K, generic=True):
            add(R, -R.T @ t, "pnp")
        for R, pos in _nadir_starts(e, c, r, K):
            add(R, pos, "nadir")
    if initial is not None:
        R0, t0 = (np.asarray(x, dtype=float) for x in initial)
        add(R0, -R0.T @ t0.reshape(3), "initial")
    if not starts:
        raise DegenerateGeometryError("craters: no start pose could be formed")

    Rs = np.array([s[0] for s in starts])
    ps = np.array([s[1] for s in starts])
    state = model.linearise(Rs, ps) if refine_only else None
    if state is not None and np.isfinite(state[0][0]) and _grid_needed(state[2][0], ps[0], c) is None:
        # A pose known roughly already lies in the right basin where the tilts leave the cost smooth: round 3
        # starts from it. Identification's verifications refine poses so; rounds 1-2 took a tenth of its time.
        R2, p2, names = Rs, ps, list(labels)
    else:
        state = None
        # Round 1, tilts ignored: a smooth cost whose minimum is near the right basin of the full one.
        coarse = model.tilt_free()
        R1, p1, cost1, _, _ = _levenberg_marquardt(coarse, Rs, ps, max_iter=2, tol=1e-2)
        b1 = int(np.argmin(cost1))
        if not np.isfinite(cost1[b1]):
            raise DegenerateGeometryError("craters: no start converged with every rim in front of the camera")
        R2, p2, names = R1, p1, list(labels)
        # Round 2: the profile of the tilt-free cost over the camera's two tilts (the tilt/translation
        # ambiguity), screened by the full cost, where the tilts make the full cost rugged.
        _, _, J1 = model.linearise(R1[b1][None], p1[b1][None])
        grid = _grid_needed(J1[0], p1[b1], c)
        if grid is not None:
            Rg, pg = _profile_grid(coarse, model, R1[b1], p1[b1], *grid, _GRID_KEEP)
            R2, p2 = np.concatenate([Rg, R1]), np.concatenate([pg, p1])
            names = ["grid"] * len(Rg) + names
    # To a tolerance that separates basins; the polish below converges the winner.
    R2, p2, cost2, r2, J2 = _levenberg_marquardt(model, R2, p2, max_iter=max_iter, tol=1e-2, state=state)
    best = int(np.argmin(cost2))
    if not np.isfinite(cost2[best]):
        raise DegenerateGeometryError("craters: no start converged with every rim in front of the camera")
    # Polish the winner alone with a tight tolerance: exact on noiseless data, and a relative 1e-9 of the
    # cost on noisy data (a parameter precision of about 1e-4 standard deviations).
    k = slice(best, best + 1)
    tol = 1e-12 + 1e-9 * float(cost2[best])
    Rf, pf, cf, _, Jf = _levenberg_marquardt(model, R2[k], p2[k], max_iter=max_iter, tol=tol, max_damping=1e8,
                                             state=(cost2[k], r2[k], J2[k]))
    R_best, p_best, cost_best = Rf[0], pf[0], float(cf[0])
    cov = invert_fisher(Jf[0].T @ Jf[0], float(np.linalg.norm(p_best - c.mean(axis=0))))
    return PoseEstimate(
        R=R_best, t=-R_best @ p_best, covariance=cov, cost=cost_best, dof=5 * len(e) - 6, method=f"mle:{names[best]}"
    )
