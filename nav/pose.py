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

from dataclasses import dataclass

import cv2
import numpy as np

from .catalogue import Catalogue
from .conics import (
    conic_to_ellipse,
    ellipse_to_conic,
    is_real_ellipse,
    normalize_conic,
    plane_conics,
    rim_ellipses,
    rim_plane_bases,
)
from .crlb import ellipse_jacobian, invert_fisher, perturbed_poses
from .types import Crater, DegenerateGeometryError, wrap_angle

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
_GRID_KEEP = 16
_GRID_NEEDED = 3.0  # tilt-free / full tilt standard deviation above which round 2 searches a grid
_PROFILE_ITER = 6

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


def _check_K(K) -> np.ndarray:
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K: expected a finite 3x3 matrix, got shape {K.shape}")
    if abs(K[2, 2]) < 1e-12 or abs(np.linalg.det(K / K[2, 2])) < 1e-9:
        raise ValueError("K: expected a non-singular intrinsic matrix, got a singular one")
    return K / K[2, 2]


def _image_ellipses(image_conics) -> np.ndarray:
    """(N, 5) ellipse parameters from (N, 3, 3) image conics or (N, 5) ellipses."""
    A = np.asarray(image_conics, dtype=float)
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


def _check_count(n: int, m: int):
    if n != m:
        raise ValueError(f"craters: expected one per image conic ({n}), got {m}")
    if n < 3:
        raise ValueError(f"image_conics: expected at least 3 craters, got {n}")


def _plane_circles(plane_conics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rims on z = 0 from (N, 3, 3) plane conics: centres (N, 3), normals (N, 3), radii (N,)."""
    C = np.asarray(plane_conics, dtype=float)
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
    items = list(craters) if not isinstance(craters, np.ndarray) else craters
    if len(items) and all(isinstance(c, Crater) for c in items):
        return (
            np.array([c.center for c in items]),
            np.array([c.normal for c in items]),
            np.array([c.radius for c in items]),
        )
    expected = "craters: expected a Catalogue, a sequence of Crater, or (N, 3, 3) plane conics on z = 0"
    try:
        arr = np.asarray(items, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(expected) from None
    if arr.ndim == 3 and arr.shape[1:] == (3, 3):
        return _plane_circles(arr)
    raise ValueError(expected)


def _check_spread(centers: np.ndarray, radii: np.ndarray):
    """Raise on nearly concentric or collinear rim centres (the pose is then barely determined)."""
    d = centers - centers.mean(axis=0)
    s = np.linalg.svd(d, compute_uv=False)
    if s[0] < 1e-3 * radii.mean():
        raise DegenerateGeometryError("craters: expected distinct rim centres, got (nearly) concentric rims")
    if s[1] < 1e-3 * s[0]:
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
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


# ---------------------------------------------------------------------------------------- linear method


def solve_linear(image_conics, plane_conics, K) -> PoseEstimate:
    """The seed's linear pose from N >= 3 crater rims on the plane z = 0 (Gao et al. 2015, eq. 8-14).

    With ``G_i = K^T A_i K`` (the image conic in normalised coordinates) and the plane conic ``C_i``, both
    scaled to determinant 1, ``M = [r1 r2 t]`` satisfies ``(G_j^-1 G_i) M = M (C_j^-1 C_i)`` for every pair,
    i.e. ``[(G_j^-1 G_i) (x) I - I (x) (C_j^-1 C_i)^T] m = 0`` with ``m`` the row-major vector of M. All
    pairs ``i < j`` are stacked and ``m`` is the right singular vector of the smallest singular value;
    it is scaled so that ``||r2|| = 1`` with the sign that puts the craters in front of the camera, and
    ``r3 = r1 x r2``, as in the paper. The paper does not say how to make R orthonormal under noise:
    here ``[r1 r2 r3]`` is replaced by its nearest rotation (SVD polar factor), t is kept as scaled.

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
    K = _check_K(K)
    A = np.asarray(image_conics, dtype=float)
    C = np.asarray(plane_conics, dtype=float)
    if A.ndim != 3 or A.shape[1:] != (3, 3):
        raise ValueError(f"image_conics: expected an (N, 3, 3) array of conics, got shape {A.shape}")
    if C.ndim != 3 or C.shape[1:] != (3, 3):
        raise ValueError(f"plane_conics: expected an (N, 3, 3) array of conics, got shape {C.shape}")
    _check_count(len(A), len(C))
    for name, X in (("image_conics", A), ("plane_conics", C)):
        if not np.all(np.isfinite(X)):
            raise ValueError(f"{name}: expected finite values, got NaN or inf")
    bad = np.flatnonzero(~is_real_ellipse(A))
    if bad.size:
        raise ValueError(f"image_conics[{bad[0]}]: expected a real ellipse, got a conic that is not one")
    try:
        plane_e = conic_to_ellipse(C)
    except ValueError:
        bad = np.flatnonzero(~is_real_ellipse(C))
        raise ValueError(f"plane_conics[{bad[0]}]: expected a real ellipse, got a conic that is not one") from None
    _check_spread(np.c_[plane_e[:, :2], np.zeros(len(C))], plane_e[:, 2])

    # Real ellipses are non-degenerate, so det != 0 and the cube root scales each to det = 1.
    G = np.swapaxes(K, 0, 1) @ A @ K
    G = G / np.cbrt(np.linalg.det(G))[:, None, None]
    Cn = C / np.cbrt(np.linalg.det(C))[:, None, None]
    i, j = np.triu_indices(len(A), k=1)
    P = np.linalg.solve(G[j], G[i])
    Q = np.linalg.solve(Cn[j], Cn[i])
    # Row-major vec: vec(P M) = (P (x) I) m and vec(M Q) = (I (x) Q^T) m.
    L = np.zeros((len(i), 3, 3, 3, 3))
    idx = np.arange(3)
    L[:, :, idx, :, idx] = P[None]  # P (x) I: L[n, a, k, c, k] = P[n, a, c]
    L[:, idx, :, idx, :] -= np.swapaxes(Q, 1, 2)[None]  # I (x) Q^T: L[n, k, b, k, d] = Q[n, d, b]
    _, s, Vt = np.linalg.svd(L.reshape(-1, 9), full_matrices=False)
    if s[-2] < 1e-9 * s[0]:
        raise DegenerateGeometryError("craters: expected a one-dimensional solution space, got a degenerate geometry")
    M = Vt[-1].reshape(3, 3)
    M = M / np.linalg.norm(M[:, 1])
    # Depth of the rims' centroid: m7 x + m8 y + m9 > 0 in front of the camera.
    xc, yc = plane_e[:, 0].mean(), plane_e[:, 1].mean()
    if M[2, 0] * xc + M[2, 1] * yc + M[2, 2] < 0:
        M = -M
    r1, r2, t = M[:, 0], M[:, 1], M[:, 2]
    R = _orthonormalise(np.column_stack([r1, r2, np.cross(r1, r2)]))
    return PoseEstimate(R=R, t=t.copy(), method="linear")


# ------------------------------------------------------------------------------------------------ PnP


def _pnp(object_points, image_points, K, generic: bool):
    """OpenCV poses (list of (R, t)) of points; IPPE's two branches where ``generic`` and coplanar."""
    obj = np.ascontiguousarray(object_points, dtype=np.float64)
    img = np.ascontiguousarray(image_points, dtype=np.float64)
    if generic:
        flags = cv2.SOLVEPNP_IPPE if len(obj) >= 4 else cv2.SOLVEPNP_SQPNP
        try:
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, None, flags=flags)
        except cv2.error:
            n, rvecs, tvecs = 0, [], []
        return [(cv2.Rodrigues(r)[0], t.reshape(3)) for r, t in zip(rvecs[:n], tvecs[:n])]
    # OpenCV's default (iterative) solver needs 4 coplanar or 6 general points; SQPnP takes any N >= 3.
    planar = np.linalg.svd(obj - obj.mean(axis=0), compute_uv=False)[2] < 1e-9 * max(1.0, np.abs(obj).max())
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
    K = _check_K(K)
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


class _Model:
    """Whitened residuals of measured ellipses against rims, with the a/b labelling ambiguity resolved.

    A measured ``(a, b, theta)`` with ``a >= b`` could have come from a true ellipse whose noisy axes
    swapped order; that reading is ``(b, a, theta + pi/2)``. Each crater takes whichever reading is
    closer (the larger term of the two-component likelihood), so a near-circle's tilt is compared
    modulo pi/2.
    """

    def __init__(self, K, ellipses, centers, normals, radii, weights):
        self.K = K
        self.meas = ellipses
        self.c = centers
        self.u, self.v = rim_plane_bases(normals)
        self.r = radii
        self.w = weights  # (N, 5) inverse standard deviations (0 = ignored)
        swapped = ellipses[:, [0, 1, 3, 2, 4]].copy()
        swapped[:, 4] += np.pi / 2
        self.readings = np.stack([ellipses, swapped])  # (2, N, 5)
        self.w2 = np.stack([weights, weights[:, [0, 1, 3, 2, 4]]])

    def _residuals(self, E):
        """Per reading, whitened residuals (2, ..., N, 5); predicted ``E`` is (..., N, 5)."""
        d = self.readings.reshape((2,) + (1,) * (E.ndim - 2) + self.meas.shape) - E[None]
        d[..., 4] = wrap_angle(d[..., 4])
        return d * self.w2.reshape((2,) + (1,) * (E.ndim - 2) + self.meas.shape)

    def cost(self, R, p):
        t = -np.einsum("...ij,...j->...i", R, p)
        E, ok = rim_ellipses(self.K, R, t, self.c, self.u, self.v, self.r)
        rr = np.sum(self._residuals(E) ** 2, axis=-1).min(axis=0)
        return np.where(ok.all(axis=-1), rr.sum(axis=-1), np.inf)

    def linearise(self, R, p):
        """Cost (...,), gradient-ready whitened residuals (..., 5N) and Jacobian (..., 5N, 6)."""
        E, J, ok = ellipse_jacobian(self.K, R, p, self.c, self.u, self.v, self.r)
        res = self._residuals(E)
        pick = np.argmin(np.sum(res**2, axis=-1), axis=0)  # (..., N): the closer reading
        r = np.where(pick[..., None] == 0, res[0], res[1])
        w = np.where(pick[..., None] == 0, self.w, self.w[:, [0, 1, 3, 2, 4]])
        # Residual = reading - prediction: its Jacobian is -w dE, with a and b exchanged for reading 1.
        Jsw = np.where(pick[..., None, None] == 0, J, J[..., [0, 1, 3, 2, 4], :])
        Jr = -w[..., None] * Jsw
        cost = np.where(ok.all(axis=-1), np.sum(r**2, axis=(-2, -1)), np.inf)
        lead = r.shape[:-2]
        return cost, r.reshape(lead + (-1,)), Jr.reshape(lead + (-1, 6))


def _levenberg_marquardt(
    model: _Model, R, p, max_iter: int = 40, tol: float = 1e-4, prune: float = 25.0, free=None, max_damping: float = 10.0
):
    """Batched Levenberg-Marquardt [3]_ over S starts: (R (S,3,3), p (S,3)) -> refined poses, costs.

    A start stops once the Gauss-Newton decrease it predicts falls below ``tol`` (chi-square units), an
    accepted step gains less than ``10 tol``, a step predicted to gain less than ``100 tol`` fails (a kink
    of the two-reading likelihood, where the quadratic model does not hold), or the damping exceeds
    ``max_damping``.
    After a few iterations, starts whose cost exceeds the best by more than ``prune``, or that lie within
    one standard deviation of a better start, are dropped. ``free`` (6 booleans) restricts the fit to
    some parameters; ``prune = inf`` keeps every start.
    """
    free = np.ones(6, dtype=bool) if free is None else np.asarray(free, dtype=bool)
    R, p = np.array(R, dtype=float), np.array(p, dtype=float)
    lam = np.full(len(R), 1e-3)
    cost, r, J = model.linearise(R, p)
    active = np.isfinite(cost)
    eye = np.eye(6)
    frozen = np.diag((~free).astype(float))
    for it in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        Ja, ra = J[idx] * free, r[idx]
        JtJ = np.einsum("ski,skj->sij", Ja, Ja)
        g = np.einsum("ski,sk->si", Ja, ra)
        A = JtJ + lam[idx, None, None] * (np.einsum("sii->si", JtJ)[:, :, None] * eye + 1e-12 * eye) + frozen
        step = -np.linalg.solve(A, g[..., None])[..., 0]
        # Predicted decrease of the damped step: -2 g.step - step.JtJ.step.
        predicted = -2 * np.einsum("si,si->s", g, step) - np.einsum("si,sij,sj->s", step, JtJ, step)
        Rn, pn = perturbed_poses(R[idx], p[idx], step)
        c2, r2, J2 = model.linearise(Rn, pn)
        better = c2 < cost[idx]
        small = (better & ((predicted < tol) | (cost[idx] - c2 < 10 * tol))) | (~better & (predicted < 100 * tol))
        acc = idx[better]
        R[acc], p[acc], cost[acc], r[acc], J[acc] = Rn[better], pn[better], c2[better], r2[better], J2[better]
        lam[idx] = np.where(better, lam[idx] * 0.2, lam[idx] * 10.0)
        # Stop where the model predicts, or the step achieved, no useful decrease; a kink of the
        # two-reading likelihood can keep Gauss-Newton dithering there at no gain.
        active[idx[small]] = False
        active &= lam < max_damping
        if it >= 3 and np.isfinite(prune):
            active &= cost <= cost.min() + prune
            active &= ~_duplicates(R, p, cost, J)
    return R, p, cost


def _duplicates(R, p, cost, J) -> np.ndarray:
    """Starts within one standard deviation (the best start's Fisher metric) of a start of lower cost."""
    best = int(np.argmin(cost))
    F = J[best].T @ J[best]
    d = np.concatenate([p - p[best], _rotvec(R @ R[best].T)], axis=1)  # (S, 6) w.r.t. the best
    diff = d[:, None, :] - d[None, :, :]
    m2 = np.einsum("abi,ij,abj->ab", diff, F, diff)
    return np.any((m2 < 1.0) & (cost[None, :] < cost[:, None]), axis=1)


def _rotvec(R) -> np.ndarray:
    """Rotation vectors of (S, 3, 3) rotations (small angles: the skew part suffices for a metric)."""
    return 0.5 * np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)


def _tilt_sd(model: _Model, R, p, centers) -> np.ndarray:
    """Standard deviations of the camera's two tilts (rad) under ``model``'s linearisation at a pose."""
    _, _, J = model.linearise(R[None], p[None])
    scale = np.array([float(np.linalg.norm(p - centers.mean(axis=0)))] * 3 + [1.0] * 3)
    Fs = (J[0].T @ J[0]) * scale[:, None] * scale[None, :]
    return np.sqrt(np.maximum(np.diag(np.linalg.pinv(Fs))[3:5], 1e-24))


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
    max_iter: int = 60,
) -> PoseEstimate:
    """Maximum-likelihood camera pose from crater rims (the project's estimator).

    Minimises ``sum_i || W_i (e_i - f_i(R, p)) ||^2``, the chi-square of the measured ellipse parameters
    ``e_i = (x, y, a, b, theta)`` against the projected rims ``f_i`` (closed form, any rim plane), with
    ``W_i = diag(1 / sigma_i)``, the tilt residual wrapped and the a/b reading of each near-circle chosen
    per crater (see ``_Model``). The tilt term of a near-circle is rugged: a small pose change turns its
    predicted major axis a lot, so the likelihood has many narrow basins. The search therefore runs:

    1. Levenberg-Marquardt (batched) on the tilt-free cost, which is smooth, from several starts: the
       seed's linear solution (rims on one horizontal plane), both IPPE branches on the centres, OpenCV's
       PnP, two nadir guesses, and ``initial``.
    2. Where the tilts sharpen the camera's tilt more than threefold, the profile of the tilt-free cost on
       an 11 x 11 grid of the two camera tilts (+-7 tilt-free standard deviations; position and heading
       fitted at each node), screened by the full cost; the 16 best nodes join the round-1 solutions.
    3. Levenberg-Marquardt on the full likelihood from all of them; the lowest cost wins and is polished.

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
        Bad input (CONTRACT.md).
    DegenerateGeometryError
        Concentric or collinear rims, a rim seen edge-on, an ill-conditioned Fisher information, or no start
        that converges with every rim in front of the camera.
    """
    K = _check_K(K)
    e = _image_ellipses(image_conics)
    c, n, r = _crater_arrays(craters)
    _check_count(len(e), len(c))
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(n)) and np.all(np.isfinite(r)) and np.all(r > 0)):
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
        if np.any(np.isnan(sig)) or np.any(sig <= 0):
            raise ValueError("sigma: expected positive standard deviations (inf to ignore a component)")
    with np.errstate(divide="ignore"):
        w = np.where(np.isinf(sig), 0.0, 1.0 / sig)
    model = _Model(K, e, c, n, r, w)

    starts, labels = [], []

    def add(R, pos, label):
        if np.all(np.isfinite(R)) and np.all(np.isfinite(pos)):
            starts.append((_orthonormalise(R), np.asarray(pos, dtype=float)))
            labels.append(label)

    coplanar = np.all(np.abs(n[:, 2]) > 1 - 1e-9) and np.ptp(c[:, 2]) < 1e-9 * max(1.0, np.abs(c).max())
    if coplanar:
        z0 = c[0, 2]
        shifted = np.c_[c[:, :2], np.zeros(len(c))]
        try:
            lin = solve_linear(ellipse_to_conic(e), plane_conics(shifted, r), K)
            add(lin.R, lin.position + [0.0, 0.0, z0], "linear")
        except ValueError:
            pass
        for R, t in _pnp(shifted, e[:, :2], K, generic=True):
            add(R, -R.T @ t + [0.0, 0.0, z0], "ippe")
    for R, t in _pnp(c, e[:, :2], K, generic=False):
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
    # Round 1, tilts ignored: a smooth cost whose minimum is near the right basin of the full one.
    w_free = w.copy()
    w_free[:, 4] = 0.0
    coarse = _Model(K, e, c, n, r, w_free)
    R1, p1, cost1 = _levenberg_marquardt(coarse, Rs, ps, max_iter=5, tol=1e-2)
    b1 = int(np.argmin(cost1))
    if not np.isfinite(cost1[b1]):
        raise DegenerateGeometryError("craters: no start converged with every rim in front of the camera")
    # Round 2: the profile of the tilt-free cost over the camera's two tilts (the tilt/translation
    # ambiguity): on a grid of tilts, fit position and heading only, so the grid follows the curved
    # valley; then screen the grid by the full cost and refine the best few. Needed only where the
    # measured tilts sharpen the tilt far beyond the rest (near-circles with a precise tilt): their
    # cost is then rugged on the scale of the tilt-free uncertainty.
    sd_free = _tilt_sd(coarse, R1[b1], p1[b1], c)
    sd_full = _tilt_sd(model, R1[b1], p1[b1], c)
    R2, p2, names = R1, p1, list(labels)
    if np.max(sd_free / sd_full) > _GRID_NEEDED:
        g1, g2 = np.meshgrid(_GRID_WIDE * sd_free[0], _GRID_WIDE * sd_free[1], indexing="ij")
        offsets = np.zeros((g1.size, 6))
        offsets[:, 3], offsets[:, 4] = g1.ravel(), g2.ravel()
        Rg, pg = perturbed_poses(np.repeat(R1[b1][None], len(offsets), 0), np.repeat(p1[b1][None], len(offsets), 0), offsets)
        Rg, pg, _ = _levenberg_marquardt(coarse, Rg, pg, max_iter=_PROFILE_ITER, tol=1e-2, prune=np.inf,
                                         free=[True, True, True, False, False, True])
        keep = np.argsort(model.cost(Rg, pg))[:_GRID_KEEP]
        R2, p2 = np.concatenate([Rg[keep], R1]), np.concatenate([pg[keep], p1])
        names = ["grid"] * len(keep) + names
    R2, p2, cost2 = _levenberg_marquardt(model, R2, p2, max_iter=max_iter)
    best = int(np.argmin(cost2))
    if not np.isfinite(cost2[best]):
        raise DegenerateGeometryError("craters: no start converged with every rim in front of the camera")
    # Polish the winner alone with a tight tolerance: exact on noiseless data.
    Rf, pf, cf = _levenberg_marquardt(model, R2[best][None], p2[best][None], max_iter=max_iter, tol=1e-12, max_damping=1e8)
    R_best, p_best, cost_best = Rf[0], pf[0], float(cf[0])
    _, _, Jf = model.linearise(R_best[None], p_best[None])
    cov = invert_fisher(Jf[0].T @ Jf[0], float(np.linalg.norm(p_best - c.mean(axis=0))))
    return PoseEstimate(
        R=R_best, t=-R_best @ p_best, covariance=cov, cost=cost_best, dof=5 * len(e) - 6, method=f"mle:{names[best]}"
    )
