"""The measurement model of crater-based pose, its Jacobian and the Cramer-Rao lower bound (CRLB).

The measurement of crater i is its image ellipse ``(x, y, a, b, theta)`` with independent Gaussian
noise of standard deviations ``sigma[i] = (s_x, s_y, s_a, s_b, s_theta)``: the noise model of the seed's
simulation (Gao et al. 2015, Table 1). The pose has six parameters, in this order everywhere
(:data:`PARAMETER_ORDER`): the camera position in the world ``p = -R_cw^T t_cw`` (m), then a small
rotation ``w`` (rad) of the camera frame, ``R_cw = exp([w]_x) R_cw0``.

References
----------
.. [1] S. M. Kay, *Fundamentals of Statistical Signal Processing: Estimation Theory*, 1993, ch. 3
       (the CRLB of a Gaussian model, ``I = J^T Sigma^-1 J``).
.. [2] Gao, Shao, Leng, Xi, "An attitude and position determination algorithm of lander based on
       craters", J. Deep Space Exploration 2(3):241-245, 2015, Table 1 (the noise model).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .conics import dual_entries, dual_to_ellipses, rim_homography_columns, rim_plane_bases
from .types import DegenerateGeometryError

__all__ = [
    "PARAMETER_ORDER",
    "so3_exp",
    "rotation_angle",
    "perturbed_poses",
    "ellipse_jacobian",
    "fisher_information",
    "invert_fisher",
    "crlb_covariance",
    "rms_bounds",
]

PARAMETER_ORDER = ("px_m", "py_m", "pz_m", "wx_rad", "wy_rad", "wz_rad")


def so3_exp(w) -> np.ndarray:
    """Rotation matrices ``exp([w]_x)`` of rotation vectors ``w`` (..., 3) -> (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    return Rotation.from_rotvec(w.reshape(-1, 3)).as_matrix().reshape(w.shape[:-1] + (3, 3))


def rotation_angle(R_a, R_b) -> np.ndarray:
    """Angle (rad) of the rotation ``R_a R_b^T`` between attitudes; vectorised over leading axes."""
    c = 0.5 * (np.trace(np.asarray(R_a) @ np.swapaxes(np.asarray(R_b), -1, -2), axis1=-2, axis2=-1) - 1.0)
    return np.arccos(np.clip(c, -1.0, 1.0))


def perturbed_poses(R, p, delta) -> tuple[np.ndarray, np.ndarray]:
    """Apply parameter increments ``delta`` (..., 6) in :data:`PARAMETER_ORDER` to poses ``(R, p)``."""
    delta = np.asarray(delta, dtype=float)
    return so3_exp(delta[..., 3:]) @ R, p + delta[..., :3]


def _skew(x) -> np.ndarray:
    X = np.zeros(x.shape + (3,))
    X[..., 0, 1], X[..., 0, 2], X[..., 1, 2] = -x[..., 2], x[..., 1], -x[..., 0]
    X[..., 1, 0], X[..., 2, 0], X[..., 2, 1] = x[..., 2], -x[..., 1], x[..., 0]
    return X


def ellipse_jacobian(K, R, p, centers, u, v, radii):
    """Predicted ellipses and their analytic Jacobian w.r.t. the pose, batched over poses.

    With ``H = K [R u, R v, R (c - p)]`` and ``R -> exp([w]_x) R``, ``dH/dw`` of a column ``K R x`` is
    ``-K [R x]_x`` and ``d h3 / dp = -K R``; the chain rule runs through the dual conic
    (:func:`craternav.nav.conics.dual_to_ellipses`).

    Parameters
    ----------
    K : ndarray, shape (3, 3)
    R : ndarray, shape (..., 3, 3)
        Attitudes ``R_cw``.
    p : ndarray, shape (..., 3)
        Camera positions in the world (m).
    centers, u, v : ndarray, shape (N, 3)
        Rim centres and in-plane unit axes.
    radii : ndarray, shape (N,)

    Returns
    -------
    E : ndarray, shape (..., N, 5)
        Predicted ellipses ``(x, y, a, b, theta)``.
    J : ndarray, shape (..., N, 5, 6)
        ``dE / d(p, w)`` in :data:`PARAMETER_ORDER`.
    ok : ndarray of bool, shape (..., N)
        The rim lies in front of the camera.
    """
    t = -np.einsum("...ij,...j->...i", R, p)
    H = rim_homography_columns(K, R, t, centers, u, v)
    # Columns R u, R v, R (c - p); each K R x moves by -K [R x]_x dw, and K R (c - p) by -K R dp.
    B = np.empty(p.shape[:-1] + centers.shape + (3,))
    B[..., 0], B[..., 1], B[..., 2] = u, v, centers - p[..., None, :]
    X = R[..., None, :, :] @ B
    KX = K @ _skew(np.swapaxes(X, -1, -2))  # (..., N, 3 columns, 3, 3)
    dH = np.zeros(H.shape + (6,))
    dH[..., 3:] = -np.swapaxes(KX, -3, -2)
    dH[..., :, 2, :3] = -(K @ R)[..., None, :, :]
    D6, dD6 = dual_entries(H, radii, dH)
    E, ok, dE = dual_to_ellipses(D6, dD6)
    return E, dE, ok & (H[..., 2, 2] > 0)


def fisher_information(J, sigma) -> np.ndarray:
    """Fisher information ``sum_i J_i^T diag(sigma_i^-2) J_i`` [1]_ of (..., N, 5, 6) Jacobians, (..., 6, 6)."""
    Jw = J / np.asarray(sigma, dtype=float)[..., None]
    return np.einsum("...nki,...nkj->...ij", Jw, Jw)


def invert_fisher(F, position_scale) -> np.ndarray:
    """Covariance ``F^-1`` of a 6x6 Fisher information, refusing an unobservable pose.

    Position is scaled by ``position_scale`` (the range, m) before the condition number is taken, so
    that metres and radians compare like with like.

    Raises
    ------
    DegenerateGeometryError
        If the scaled condition number exceeds 1e12.
    """
    s = np.array([position_scale] * 3 + [1.0] * 3)
    Fs = F * s[:, None] * s[None, :]
    cond = np.linalg.cond(Fs)
    if not np.isfinite(cond) or cond > 1e12:
        raise DegenerateGeometryError(
            f"geometry: expected a well-conditioned Fisher information, got condition number {cond:.3g}"
        )
    return np.linalg.inv(Fs) * s[:, None] * s[None, :]


def crlb_covariance(centers, normals, radii, K, R_cw, t_cw, sigma) -> np.ndarray:
    """The CRLB: the inverse Fisher information of the pose, a 6x6 covariance in :data:`PARAMETER_ORDER`.

    Parameters
    ----------
    centers, normals : array_like, shape (N, 3)
    radii : array_like, shape (N,)
        Rims (world metres).
    K : array_like, shape (3, 3)
    R_cw, t_cw : array_like
        The true pose.
    sigma : array_like, broadcastable to (N, 5)
        Noise standard deviations of ``(x, y, a, b, theta)`` (px, px, px, px, rad).

    Raises
    ------
    DegenerateGeometryError
        If the Fisher information is singular or ill-conditioned (the pose is not observable).
    """
    c = np.asarray(centers, dtype=float)
    u, v = rim_plane_bases(normals)
    R = np.asarray(R_cw, dtype=float)
    p = -R.T @ np.asarray(t_cw, dtype=float)
    _, J, ok = ellipse_jacobian(np.asarray(K, dtype=float), R, p, c, u, v, np.asarray(radii, dtype=float))
    if not np.all(ok):
        raise ValueError("centers: expected every rim in front of the camera")
    sig = np.broadcast_to(np.asarray(sigma, dtype=float), (len(c), 5))
    if not np.all(sig > 0):
        raise ValueError("sigma: expected positive standard deviations")
    return invert_fisher(fisher_information(J, sig), float(np.linalg.norm(p - c.mean(axis=0))))


def rms_bounds(covariance) -> tuple[float, float]:
    """``(position RMS m, attitude RMS rad)``: square roots of the traces of the two 3x3 blocks."""
    C = np.asarray(covariance, dtype=float)
    return float(np.sqrt(np.trace(C[:3, :3]))), float(np.sqrt(np.trace(C[3:, 3:])))
