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

from .conics import _COL, _ROW, SYM_BASIS, camera_duals, congruence_map, duals_to_ellipses_jacobian, rim_plane_bases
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
    """Rotation matrices ``exp([w]_x)`` of rotation vectors ``w`` (..., 3) -> (..., 3, 3) (Rodrigues).

    ``exp([w]_x) = I + s [w]_x + c [w]_x^2`` with ``s = sin|w| / |w|``, ``c = (1 - cos|w|) / |w|^2`` and
    ``[w]_x^2 = w w^T - |w|^2 I``; ``s`` and ``c`` are taken from their Taylor series below 1e-4 rad,
    where the quotients lose precision.
    """
    w = np.asarray(w, dtype=float)
    th2 = np.einsum("...i,...i->...", w, w)
    th = np.sqrt(th2)
    small = th < 1e-4
    safe = np.where(small, 1.0, th)
    s = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    c = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    sw = s[..., None] * w
    out = (c[..., None] * w)[..., :, None] * w[..., None, :]
    out[..., [0, 1, 2], [0, 1, 2]] += (1.0 - c * th2)[..., None]
    out[..., 0, 1] -= sw[..., 2]
    out[..., 1, 0] += sw[..., 2]
    out[..., 0, 2] += sw[..., 1]
    out[..., 2, 0] -= sw[..., 1]
    out[..., 1, 2] -= sw[..., 0]
    out[..., 2, 1] += sw[..., 0]
    return out


def rotation_angle(R_a, R_b) -> np.ndarray:
    """Angle (rad) of the rotation ``R_a R_b^T`` between attitudes; vectorised over leading axes."""
    c = 0.5 * (np.trace(np.asarray(R_a) @ np.swapaxes(np.asarray(R_b), -1, -2), axis1=-2, axis2=-1) - 1.0)
    return np.arccos(np.clip(c, -1.0, 1.0))


def perturbed_poses(R, p, delta) -> tuple[np.ndarray, np.ndarray]:
    """Apply parameter increments ``delta`` (..., 6) in :data:`PARAMETER_ORDER` to poses ``(R, p)``."""
    delta = np.asarray(delta, dtype=float)
    return so3_exp(delta[..., 3:]) @ R, p + delta[..., :3]


def _commutators() -> np.ndarray:
    """(3, 6, 6): the six entries of ``[e_k]_x D - D [e_k]_x`` as a linear map of D's six entries."""
    gen = np.zeros((3, 3, 3))
    for k in range(3):
        gen[k][[(k + 2) % 3, (k + 1) % 3], [(k + 1) % 3, (k + 2) % 3]] = [1.0, -1.0]
    B = SYM_BASIS
    C = gen[:, None] @ B[None] - B[None] @ gen[:, None]  # (3, 6 basis, 3, 3)
    return np.swapaxes(C[..., _ROW, _COL], 1, 2)


_COMM6_FLAT = np.transpose(_commutators(), (2, 0, 1)).reshape(6, 18)  # D6 @ this = the three commutators' entries


def ellipse_jacobian(K, R, p, centers, u, v, radii):
    """Predicted ellipses and their analytic Jacobian w.r.t. the pose, batched over poses.

    In the camera frame a rim's dual conic is ``Dc = r^2 (x1 x1^T + x2 x2^T) - x3 x3^T`` with
    ``x1, x2, x3 = R u, R v, R (c - p)``, and the image's is ``D = K Dc K^T``. Under
    ``R -> exp([w]_x) R`` every ``x`` turns by ``[w]_x``, so ``dDc/dw_k = [e_k]_x Dc - Dc [e_k]_x``;
    a move ``dp`` shifts ``x3`` by ``-R dp``, so ``dDc/dp_k = R e_k x3^T + x3 (R e_k)^T``. Both, and
    ``D`` itself, are linear maps of six entries, applied as matrix products over all rims and poses at
    once; the chain rule continues through the dual conic's ellipse parameters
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
    R = np.asarray(R, dtype=float)
    p = np.asarray(p, dtype=float)
    Rt = np.swapaxes(R, -1, -2)  # rows: the columns R e_k
    x1, x2 = u @ Rt, v @ Rt  # (..., N, 3)
    x3 = (centers - p[..., None, :]) @ Rt
    Z = np.empty(x3.shape[:-1] + (7, 6))
    Z[..., 0, :] = camera_duals(x1, x2, x3, radii)
    Rk = Rt[..., None, :, :]  # (..., 1, 3, 3)
    Z[..., 1:4, :] = Rk[..., _ROW] * x3[..., None, _COL] + x3[..., None, _ROW] * Rk[..., _COL]
    Z[..., 4:7, :] = (Z[..., 0, :] @ _COMM6_FLAT).reshape(x3.shape[:-1] + (3, 6))
    D = Z @ congruence_map(K).T  # (..., N, 7, 6)
    E, ok, dE = duals_to_ellipses_jacobian(D)
    return E, dE, ok & (x3 @ K[2] > 0)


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
