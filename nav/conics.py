"""Conic algebra: ellipse parameters <-> conic matrices, and the projection of crater rims into images.

A conic is a symmetric 3x3 matrix ``A`` with ``[u v 1] A [u v 1]^T = 0`` (CONTRACT.md), defined up to
scale. Every function here accepts a single 3x3 conic or a stack ``(..., 3, 3)`` and is vectorised.

References
----------
.. [1] R. Hartley, A. Zisserman, *Multiple View Geometry in Computer Vision*, 2nd ed., 2004,
       sec. 2.2.3 (conics) and 8.3 (a conic under a homography, ``C' = H^-T C H^-1``).
.. [2] J. A. Christian, H. Derksen, R. Watkins, "Lunar crater identification in digital images",
       J. Astronaut. Sci. 68:1056-1144, 2021, sec. 3 (crater rims as plane conics, the homography
       ``H = K [R u, R v, R c + t]`` of a rim plane).
"""

from __future__ import annotations

import numpy as np

from .types import intrinsic_matrix, wrap_angle

__all__ = [
    "ellipse_to_conic",
    "conic_to_ellipse",
    "normalize_conic",
    "is_real_ellipse",
    "shrunk_shapes",
    "unit_circle_maps",
    "plane_conics",
    "rims_seen_from_above",
    "rim_plane_bases",
    "project_circle",
    "project_craters",
    "project_crater_ellipses",
    "rim_homography_columns",
    "dual_entries",
    "dual_to_ellipses",
    "rim_ellipses",
    "camera_duals",
    "congruence_map",
    "duals_to_ellipses_jacobian",
]


def _as_ellipse_array(x, y, a, b, theta) -> np.ndarray:
    if y is None and a is None and b is None and theta is None:
        arr = np.asarray(x, dtype=float)
    else:
        arr = np.stack(np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in (x, y, a, b, theta))), axis=-1)
    if arr.ndim == 0 or arr.shape[-1] != 5:
        raise ValueError(f"ellipse: expected (..., 5) parameters (x, y, a, b, theta), got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("ellipse: expected finite parameters, got NaN or inf")
    if (arr[..., 2:4] <= 0).any():
        raise ValueError("ellipse: expected semi-axes a > 0 and b > 0")
    return arr


def ellipse_to_conic(x, y=None, a=None, b=None, theta=None) -> np.ndarray:
    """Conic matrix of ellipse(s) ``(x, y, a, b, theta)``.

    Parameters
    ----------
    x, y, a, b, theta : float or array_like
        Ellipse parameters; or pass a single ``(..., 5)`` array as ``x``.

    Returns
    -------
    ndarray, shape (..., 3, 3)
        ``[[M, -M c], [-c^T M, c^T M c - 1]]`` with ``M = R(theta) diag(a^-2, b^-2) R(theta)^T`` and
        ``c = (x, y)``: the quadratic form equals -1 at the centre and 0 on the ellipse.
    """
    e = _as_ellipse_array(x, y, a, b, theta)
    c, s = np.cos(e[..., 4]), np.sin(e[..., 4])
    ia, ib = 1.0 / (e[..., 2] * e[..., 2]), 1.0 / (e[..., 3] * e[..., 3])
    out = np.empty(e.shape[:-1] + (3, 3))
    M = out[..., :2, :2]
    M[..., 0, 0] = c * c * ia + s * s * ib
    M[..., 0, 1] = M[..., 1, 0] = c * s * (ia - ib)
    M[..., 1, 1] = s * s * ia + c * c * ib
    m = -(M @ e[..., :2, None])[..., 0]  # -M c
    out[..., :2, 2] = out[..., 2, :2] = m
    out[..., 2, 2] = -np.einsum("...i,...i->...", m, e[..., :2]) - 1.0  # c^T M c - 1
    return out


def unit_circle_maps(ellipses) -> np.ndarray:
    """(N, 2, 2) linear parts ``L`` of the maps from the unit circle onto the ellipses (N, 5): a point ``z`` of the
    unit disk goes to ``(x, y) + L z``, ``L = R(theta) diag(a, b)``."""
    e = np.asarray(ellipses, dtype=float).reshape(-1, 5)
    ct, st = np.cos(e[:, 4]), np.sin(e[:, 4])
    return np.stack([np.stack([ct * e[:, 2], -st * e[:, 3]], -1), np.stack([st * e[:, 2], ct * e[:, 3]], -1)], -2)


def shrunk_shapes(ellipses, weight: float) -> np.ndarray:
    """Ellipses (N, 5) with their shapes drawn towards the set's median shape; centres and ``sqrt(a b)`` kept.

    A shape is taken by its log-Euclidean coordinates ``c = log(a / b) (cos 2 theta, sin 2 theta)`` (the
    matrix log of the ellipse's unit-determinant shape matrix): each becomes ``m + weight (c - m)``, ``m``
    their median. ``weight`` 1 leaves the ellipses as they are, 0 gives them all the median shape.

    Shrinkage of this kind is the posterior mean of a shape measured with noise of variance ``s^2`` about a
    common one of spread ``tau^2``, with ``weight = tau^2 / (tau^2 + s^2)`` [1]_: the rims of one view share
    the shape their projection gives, and a detector measures each rim's shape far less well than its centre.

    References
    ----------
    .. [1] B. Efron, C. Morris, "Stein's estimation rule and its competitors: an empirical Bayes approach",
           JASA 68(341):117-130, 1973.
    """
    e = np.array(ellipses, dtype=float).reshape(-1, 5)
    if len(e) == 0:
        return e
    log_ratio = np.log(e[:, 2] / e[:, 3])
    c = np.column_stack([log_ratio * np.cos(2 * e[:, 4]), log_ratio * np.sin(2 * e[:, 4])])
    m = np.median(c, axis=0)
    c = m + float(weight) * (c - m)
    half = 0.5 * np.hypot(c[:, 0], c[:, 1])
    size = np.sqrt(e[:, 2] * e[:, 3])
    e[:, 2], e[:, 3] = size * np.exp(half), size * np.exp(-half)
    e[:, 4] = wrap_angle(0.5 * np.arctan2(c[:, 1], c[:, 0]))
    return e


def _as_conics(A, name: str = "conic") -> np.ndarray:
    A = np.asarray(A, dtype=float)
    if A.ndim < 2 or A.shape[-2:] != (3, 3):
        raise ValueError(f"{name}: expected a 3x3 matrix or a (..., 3, 3) stack, got shape {A.shape}")
    if not np.all(np.isfinite(A)):
        raise ValueError(f"{name}: expected finite entries, got NaN or inf")
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def _ellipse_parts(A: np.ndarray):
    """Sign-normalised 2x2 block, centre and the form's value at the centre, for real-ellipse tests."""
    scale = np.max(np.abs(A), axis=(-2, -1), keepdims=True)
    scale = np.where(scale > 0, scale, 1.0)
    A = A / scale
    tr = A[..., 0, 0] + A[..., 1, 1]
    A = A * np.where(tr < 0, -1.0, 1.0)[..., None, None]
    p, q, r = A[..., 0, 0], A[..., 0, 1], A[..., 1, 1]
    mx, my, k = A[..., 0, 2], A[..., 1, 2], A[..., 2, 2]
    detm = p * r - q * q
    safe = np.where(np.abs(detm) > 0, detm, 1.0)
    cx = (-r * mx + q * my) / safe
    cy = (q * mx - p * my) / safe
    fc = k + mx * cx + my * cy
    return p, q, r, detm, cx, cy, fc


def is_real_ellipse(A, tol: float = 1e-12):
    """Whether conic(s) ``A`` are real, non-degenerate ellipses.

    Parameters
    ----------
    A : array_like, shape (3, 3) or (..., 3, 3)
    tol : float
        Smallest accepted ``det(M) / tr(M)^2`` of the 2x2 block M (about ``(b/a)^2`` for thin ellipses).

    Returns
    -------
    bool or ndarray of bool
        True where the 2x2 block is definite and the form at the centre has the opposite sign
        (an imaginary ellipse, a hyperbola, a parabola or a degenerate conic give False).
        Non-finite entries give False.
    """
    A = np.asarray(A, dtype=float)
    if A.ndim < 2 or A.shape[-2:] != (3, 3):
        raise ValueError(f"conic: expected a 3x3 matrix or a (..., 3, 3) stack, got shape {A.shape}")
    finite = np.all(np.isfinite(A), axis=(-2, -1))
    A = np.where(finite[..., None, None], 0.5 * (A + np.swapaxes(A, -1, -2)), np.eye(3))
    p, q, r, detm, cx, cy, fc = _ellipse_parts(A)
    # detm / tr^2 is scale-free and ~ (b/a)^2 for thin ellipses: it separates ellipses from parabolas.
    ok = finite & (detm > tol * (p + r) ** 2) & (p > 0) & (fc < 0)
    return bool(ok) if ok.ndim == 0 else ok


def conic_to_ellipse(A) -> np.ndarray:
    """Ellipse parameters ``(x, y, a, b, theta)`` of real-ellipse conic(s).

    Parameters
    ----------
    A : array_like, shape (3, 3) or (..., 3, 3)
        Conic(s), any scale and sign.

    Returns
    -------
    ndarray, shape (5,) or (..., 5)
        Centre, semi-axes with ``a >= b`` and the major-axis angle in ``[-pi/2, pi/2)``.

    Raises
    ------
    ValueError
        If any conic is not a real ellipse.
    """
    A = _as_conics(A)
    p, q, r, detm, cx, cy, fc = _ellipse_parts(A)
    if not np.all((detm > 1e-300) & (p > 0) & (fc < 0)):
        raise ValueError("conic: expected a real ellipse, got a conic that is not one")
    # (u - c)^T (M / -f(c)) (u - c) = 1: the eigenvalues of M / -f(c) are a^-2 <= b^-2.
    half_tr = 0.5 * (p + r)
    rad = np.hypot(0.5 * (p - r), q)
    lam_small = (half_tr - rad) / -fc
    lam_large = (half_tr + rad) / -fc
    a = 1.0 / np.sqrt(lam_small)
    b = 1.0 / np.sqrt(lam_large)
    # 0.5 atan2(2q, p - r) is the direction of the larger eigenvalue, i.e. of the minor axis.
    theta = wrap_angle(0.5 * np.arctan2(2 * q, p - r) + np.pi / 2)
    return np.stack([cx, cy, a, b, theta], axis=-1)


def normalize_conic(A) -> np.ndarray:
    """Scale conic(s) to ``det(A) = 1``, the normalisation of Wu and Hu used by the seed's pose method.

    Raises
    ------
    ValueError
        If a conic is singular (degenerate) or not finite.
    """
    A = _as_conics(A)
    p, q, r, detm, cx, cy, fc = _ellipse_parts(A)
    # det(A) = det(M) f(c): test each factor against its own scale, since det(A) of a small ellipse far
    # from the origin is tiny without being degenerate.
    scale = np.max(np.abs(A), axis=(-2, -1))
    k = A[..., 2, 2] / np.where(scale > 0, scale, 1.0)  # the zero matrix fails the det(M) test below
    if np.any(np.abs(detm) <= 1e-14 * (p + r) ** 2) or np.any(np.abs(fc) <= 1e-12 * np.maximum(np.abs(k), np.abs(fc - k))):
        raise ValueError("conic: expected a non-degenerate conic (det != 0), got a singular one")
    d = np.linalg.det(A)
    return A / np.cbrt(d)[..., None, None]


def plane_conics(centers_xy, radii) -> np.ndarray:
    """Conics of circular rims on the plane z = 0 in world (x, y) metres, shape (N, 3, 3).

    Parameters
    ----------
    centers_xy : array_like, shape (N, 2) or (N, 3)
        Rim centres (a third column, if any, is ignored).
    radii : array_like, shape (N,)
    """
    c = np.asarray(centers_xy, dtype=float)
    rr = np.asarray(radii, dtype=float)
    if c.ndim != 2 or c.shape[1] not in (2, 3) or rr.shape != (c.shape[0],):
        raise ValueError(f"centers_xy, radii: expected shapes (N, 2|3) and (N,), got {c.shape} and {rr.shape}")
    if not (np.isfinite(c).all() and np.isfinite(rr).all()):
        raise ValueError("ellipse: expected finite parameters, got NaN or inf")
    if (rr <= 0).any():
        raise ValueError("ellipse: expected semi-axes a > 0 and b > 0")
    # ellipse_to_conic with a = b = r and theta = 0, written out: [[I, -c], [-c^T, |c|^2 - r^2]] / r^2.
    ir2 = 1.0 / (rr * rr)
    xy = c[:, :2]
    out = np.zeros((len(rr), 3, 3))
    out[:, 0, 0] = out[:, 1, 1] = ir2
    out[:, :2, 2] = out[:, 2, :2] = -xy * ir2[:, None]
    out[:, 2, 2] = np.einsum("ij,ij->i", xy, xy) * ir2 - 1.0
    return out


def rims_seen_from_above(centers, normals, radii) -> np.ndarray:
    """Conics in world (x, y) metres, shape (N, 3, 3), of rims seen from straight above.

    Each rim circle (centre, unit normal of its plane, radius) is projected vertically onto z = 0: an
    ellipse where the rim plane is tilted, ``(x - c)^T (M M^T)^-1 (x - c) = r^2`` with M the (x, y) rows
    of the rim plane's axes (:func:`rim_plane_bases`). A level rim gives :func:`plane_conics`'s circle.
    This is what a camera looking down sees of a tilted rim, up to the parallax of its height, which only
    a known camera position could add.

    Parameters
    ----------
    centers : array_like, shape (N, 3) or (N, 2)
        Rim centres (a third column, if any, is ignored).
    normals : array_like, shape (N, 3)
        Normals of the rim planes, pointing up (z > 0).
    radii : array_like, shape (N,)
    """
    A = plane_conics(centers, radii)
    n = np.asarray(normals, dtype=float)
    if n.shape != (len(A), 3) or not np.isfinite(n).all():
        raise ValueError(f"normals: expected a finite ({len(A)}, 3) array, got shape {n.shape}")
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    if (n[:, 2] <= 1e-6).any():
        raise ValueError("normals: expected rim planes facing up (normal z > 0), got an edge-on or upside-down one")
    u, v = rim_plane_bases(n)
    M = np.stack([u[:, :2], v[:, :2]], axis=-1)
    # plane_conics's circle, [[I, -c], [-c^T, |c|^2 - r^2]] / r^2, with the shape I made (M M^T)^-1.
    Q = np.linalg.inv(M @ np.swapaxes(M, 1, 2)) * A[:, :1, :1]
    c = np.asarray(centers, dtype=float)[:, :2]
    Qc = np.einsum("nij,nj->ni", Q, c)
    A[:, :2, :2] = Q
    A[:, :2, 2] = A[:, 2, :2] = -Qc
    A[:, 2, 2] = np.einsum("ni,ni->n", c, Qc) - 1.0
    return A


def rim_plane_bases(normals) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal in-plane axes ``(u, v)`` of rim planes with unit normals ``n`` (u x v = n).

    For n = +z this gives u = +x, v = +y, so a rim on z = 0 has plane coordinates equal to world (x, y).
    """
    n = np.asarray(normals, dtype=float)
    n = n / np.linalg.norm(n, axis=-1, keepdims=True)
    # Project +x (or +y where n is close to x) onto the plane: continuous around the common n ~ +z.
    ref = np.where((np.abs(n[..., 0]) < 0.9)[..., None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    u = ref - np.sum(ref * n, axis=-1, keepdims=True) * n
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = np.cross(n, u)
    return u, v


def _check_pose_inputs(K, R_cw, t_cw):
    K = intrinsic_matrix(K)
    R = np.asarray(R_cw, dtype=float)
    t = np.asarray(t_cw, dtype=float)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
        raise ValueError("R_cw: expected a 3x3 rotation matrix")
    if t.size != 3 or not np.all(np.isfinite(t)):
        raise ValueError(f"t_cw: expected 3 finite numbers, got {t.tolist()}")
    return K, R, t.reshape(3)


def _check_craters(centers, normals, radii):
    c = np.asarray(centers, dtype=float)
    n = np.asarray(normals, dtype=float)
    r = np.asarray(radii, dtype=float)
    if c.ndim != 2 or c.shape[1] != 3 or n.shape != c.shape or r.shape != (c.shape[0],):
        raise ValueError(f"centers, normals, radii: expected shapes (N, 3), (N, 3), (N,), got {c.shape}, {n.shape}, {r.shape}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(n)) and np.all(np.isfinite(r))):
        raise ValueError("centers, normals, radii: expected finite values, got NaN or inf")
    if np.any(r <= 0):
        raise ValueError("radii: expected values > 0")
    nn = np.linalg.norm(n, axis=1)
    if np.any(nn < 1e-12):
        raise ValueError("normals: expected non-zero vectors")
    return c, n / nn[:, None], r


def _project(c, n, r, K, R, t):
    # The conic is the adjugate of the dual D = H diag(r^2, r^2, -1) H^T: cof(H) diag(-r^2, -r^2, r^4) cof(H)^T,
    # proportional to H^-T diag(r^-2, r^-2, -1) H^-1 and still defined (degenerate) when H is singular, i.e. when
    # the rim plane passes through the camera centre. Formed from H's cofactors rather than from D's: D is
    # nearly of rank 1 for a small rim, and its cofactors cancel (a rim of 1 px came out 1.5e-5 too small).
    u, v = rim_plane_bases(n)
    H = rim_homography_columns(K, R, t, c, u, v)
    h0, h1, h2 = H[..., 0], H[..., 1], H[..., 2]
    C = np.stack([np.cross(h1, h2), np.cross(h2, h0), np.cross(h0, h1)], axis=-1)
    r2 = (r * r)[:, None]
    w = np.concatenate([-r2, -r2, r2 * r2], axis=-1)  # (N, 3)
    return (C * w[..., None, :]) @ np.swapaxes(C, -1, -2)


def project_craters(centers, normals, radii, K, R_cw, t_cw) -> np.ndarray:
    """Image conics of crater rims (3D circles), vectorised.

    Parameters
    ----------
    centers : array_like, shape (N, 3)
        Rim centres, world metres.
    normals : array_like, shape (N, 3)
        Rim-plane normals (normalised here).
    radii : array_like, shape (N,)
        Rim radii (m).
    K : array_like, shape (3, 3)
    R_cw, t_cw : array_like
        Pose, ``x_cam = R_cw @ x_world + t_cw``.

    Returns
    -------
    ndarray, shape (N, 3, 3)
        ``A_i ~ H_i^-T diag(r_i^-2, r_i^-2, -1) H_i^-1`` with ``H_i = K [R u_i, R v_i, R c_i + t]``
        [1]_, [2]_, computed from the cofactors of H (defined up to scale and sign; degenerate where the
        rim plane contains the camera centre). Whether each is a visible real ellipse is reported by
        :func:`project_crater_ellipses`.
    """
    K, R, t = _check_pose_inputs(K, R_cw, t_cw)
    c, n, r = _check_craters(centers, normals, radii)
    return _project(c, n, r, K, R, t)


def project_circle(center_w, normal_w, radius, K, R_cw, t_cw) -> np.ndarray:
    """Image conic (3x3) of one rim circle; see :func:`project_craters`."""
    return project_craters(
        np.reshape(center_w, (1, 3)), np.reshape(normal_w, (1, 3)), np.reshape(radius, (1,)), K, R_cw, t_cw
    )[0]


def project_crater_ellipses(centers, normals, radii, K, R_cw, t_cw) -> tuple[np.ndarray, np.ndarray]:
    """Projected rims as ellipse parameters, with a validity mask.

    Returns
    -------
    ellipses : ndarray, shape (N, 5)
        ``(x, y, a, b, theta)`` in pixels; NaN rows where not valid.
    valid : ndarray of bool, shape (N,)
        The whole rim lies in front of the camera (depth > 0 at every rim point) and its image is a
        real ellipse. Whether the ellipse falls inside the image is left to the caller.
    """
    K, R, t = _check_pose_inputs(K, R_cw, t_cw)
    c, n, r = _check_craters(centers, normals, radii)
    u, v = rim_plane_bases(n)
    zc = c @ R[2] + t[2]
    # Minimum depth over the rim: z_c - r * |(R u)_z, (R v)_z|.
    zmin = zc - r * np.hypot(u @ R[2], v @ R[2])
    A = _project(c, n, r, K, R, t)
    valid = (zmin > 0) & is_real_ellipse(A)
    out = np.full((len(r), 5), np.nan)
    if np.any(valid):
        out[valid] = conic_to_ellipse(A[valid])
    return out, np.atleast_1d(valid)


# The six distinct entries of a symmetric 3x3 dual conic, in the order 00, 01, 11, 02, 12, 22.
_ROW = np.array([0, 0, 1, 0, 1, 2])
_COL = np.array([0, 1, 1, 2, 2, 2])


def rim_homography_columns(K, R_cw, t_cw, centers, u, v) -> np.ndarray:
    """``H = K [R u, R v, R c + t]`` of each rim under a batch of poses, shape (..., N, 3, 3)."""
    B = np.stack([u, v, centers], axis=-1)  # (N, 3, 3), columns u, v, c
    H = (K @ R_cw)[..., None, :, :] @ B
    H[..., :, 2] += (t_cw @ K.T)[..., None, :]
    return H


def dual_entries(H, radii, dH=None):
    """The six entries of the rims' dual image conics ``D = H diag(r^2, r^2, -1) H^T`` [1]_ (sec. 8.3).

    Parameters
    ----------
    H : ndarray, shape (..., N, 3, 3)
    radii : ndarray, shape (N,)
    dH : ndarray, shape (..., N, 3, 3, P), optional
        Derivatives of H with respect to P parameters.

    Returns
    -------
    D6 : ndarray, shape (..., N, 6)
        Entries 00, 01, 11, 02, 12, 22.
    dD6 : ndarray, shape (..., N, 6, P)
        Only when ``dH`` is given.
    """
    w = np.empty((len(radii), 1, 3))
    w[:, 0, 0] = w[:, 0, 1] = radii**2
    w[:, 0, 2] = -1.0
    hi, hj = H[..., _ROW, :], H[..., _COL, :]
    D6 = np.sum(hi * hj * w, axis=-1)
    if dH is None:
        return D6
    dD6 = np.sum((dH[..., _ROW, :, :] * hj[..., None] + hi[..., None] * dH[..., _COL, :, :]) * w[..., None], axis=-2)
    return D6, dD6


def dual_to_ellipses(D6, dD6=None):
    """Ellipse parameters of dual conics given by their six entries, and optionally their derivatives.

    Scaled to ``D[2, 2] = -1`` a dual ellipse is ``[[S - c c^T, -c], [-c^T, -1]]`` with ``c`` the centre
    and ``S = Rot diag(a^2, b^2) Rot^T`` [1]_, so the semi-axes come from a closed-form 2x2
    eigen-decomposition and no matrix is inverted.

    Parameters
    ----------
    D6 : ndarray, shape (..., 6)
        Entries 00, 01, 11, 02, 12, 22 (see :func:`dual_entries`).
    dD6 : ndarray, shape (..., 6, P), optional

    Returns
    -------
    ellipses : ndarray, shape (..., 5)
    ok : ndarray of bool, shape (...)
        ``-D[2, 2] > 0``: for a rim, no rim point at zero depth.
    d_ellipses : ndarray, shape (..., 5, P)
        Only when ``dD6`` is given. The tilt's derivative is unbounded for a circle (a = b).
    """
    E, ok, Dn, hyp, X, Y, s_safe = _dual_values(D6)
    if dD6 is None:
        return E, ok
    return E, ok, _ellipse_derivatives(E, Dn, hyp, X, Y, np.swapaxes(dD6, -1, -2) / s_safe[..., None, None])


def _dual_values(D6):
    """Ellipses of dual conics (..., 6), with the intermediates their derivatives reuse."""
    s = -D6[..., 5]
    ok = s > 0
    s_safe = np.where(ok, s, 1.0)
    Dn = D6 / s_safe[..., None]
    E = np.empty(D6.shape[:-1] + (5,))
    c = E[..., :2]
    np.negative(Dn[..., 3:5], out=c)
    # The centred shape S = Rot diag(a^2, b^2) Rot^T, entries (P, Q, S).
    pqs = Dn[..., :3] + c[..., _PQS_I] * c[..., _PQS_J]
    X, Y = pqs[..., 0] - pqs[..., 2], 2 * pqs[..., 1]
    hyp = np.hypot(X, Y)
    half_tr = 0.5 * (pqs[..., 0] + pqs[..., 2])
    E[..., 2:4] = np.sqrt(np.maximum(half_tr[..., None] + hyp[..., None] * _HALF_PM, 1e-300))
    # S's larger eigenvalue a^2 has its eigenvector along the major axis; wrap_angle, inlined (hot path).
    E[..., 4] = np.mod(0.5 * np.arctan2(Y, X) + np.pi / 2, np.pi) - np.pi / 2
    return E, ok, Dn, hyp, X, Y, s_safe


def duals_to_ellipses_jacobian(D):
    """:func:`dual_to_ellipses` of a stack ``D`` (..., 1 + P, 6): row 0 the dual conics, rows 1.. their
    derivatives by P parameters. Returns ellipses (..., 5), ok (...), and dE (..., 5, P)."""
    E, ok, Dn, hyp, X, Y, s_safe = _dual_values(D[..., 0, :])
    return E, ok, _ellipse_derivatives(E, Dn, hyp, X, Y, D[..., 1:, :] / s_safe[..., None, None])


def _ellipse_derivatives(E, Dn, hyp, X, Y, dT):
    """``dE`` (..., 5, P) from the normalised dual ``Dn`` (..., 6) and ``dT = dD / s`` (..., P, 6), rows per parameter.

    ``d(D / s) = (dD + (D / s) dD22) / s`` since ``s = -D22``; then the centre, the centred shape
    ``(P, Q, S)``, and ``(a, b, theta)`` through the 3x3 Jacobian M of the closed-form eigen-decomposition.
    """
    dDn = dT + dT[..., 5:6] * Dn[..., None, :]
    c = E[..., None, :2]
    dc = -dDn[..., 3:5]  # (..., P, 2)
    dpqs = dDn[..., :3] + dc[..., _PQS_I] * c[..., _PQS_J] + c[..., _PQS_I] * dc[..., _PQS_J]
    ih = 1.0 / np.maximum(hyp, 1e-300)
    # d(hyp / 2) / d(P, Q, S) = (X, 2 Y, -X) / (2 hyp) and d theta / d(P, Q, S) = (-Y, 2 X, Y) / (2 hyp^2).
    hx, hy, ty, tx = 0.5 * X * ih, Y * ih, 0.5 * Y * ih * ih, X * ih * ih
    M = np.empty(hyp.shape + (3, 3))
    M[..., 0, 0], M[..., 0, 1], M[..., 0, 2] = 0.5 + hx, hy, 0.5 - hx
    M[..., 1, 0], M[..., 1, 1], M[..., 1, 2] = 0.5 - hx, -hy, 0.5 + hx
    M[..., 2, 0], M[..., 2, 1], M[..., 2, 2] = -ty, tx, ty
    M[..., :2, :] *= 0.5 / E[..., 2:4, None]  # d sqrt(u) = du / (2 sqrt(u))
    dE = np.empty(dT.shape[:-2] + (5, dT.shape[-2]))
    dE[..., :2, :] = np.swapaxes(dc, -1, -2)
    np.matmul(M, np.swapaxes(dpqs, -1, -2), out=dE[..., 2:, :])
    return dE


_HALF_PM = np.array([0.5, -0.5])
# Index pairs of the centre products (cx cx, cx cy, cy cy) that centre the dual conic's 2x2 block.
_PQS_I = np.array([0, 0, 1])
_PQS_J = np.array([0, 1, 1])


def rim_ellipses(K, R_cw, t_cw, centers, u, v, radii) -> tuple[np.ndarray, np.ndarray]:
    """Ellipse parameters of rims under a batch of poses, through their dual conics (no inverse).

    Parameters
    ----------
    K : ndarray, shape (3, 3)
    R_cw : ndarray, shape (..., 3, 3)
    t_cw : ndarray, shape (..., 3)
    centers, u, v : ndarray, shape (N, 3)
        Rim centres and in-plane unit axes (see :func:`rim_plane_bases`).
    radii : ndarray, shape (N,)

    Returns
    -------
    ellipses : ndarray, shape (..., N, 5)
    ok : ndarray of bool, shape (..., N)
        The whole rim lies in front of the camera: ``-D[2, 2] = z_c^2 - r^2 |((R u)_z, (R v)_z)|^2 > 0``
        exactly when no rim point has zero depth, and the centre's depth ``z_c`` is positive.
    """
    Rt = np.swapaxes(R_cw, -1, -2)
    x1, x2 = u @ Rt, v @ Rt  # R u, R v, R c + t: the camera-frame columns of each rim's homography
    x3 = centers @ Rt + np.asarray(t_cw)[..., None, :]
    E, ok = dual_to_ellipses(camera_duals(x1, x2, x3, radii) @ congruence_map(K).T)
    return E, ok & (x3 @ K[2] > 0)


def camera_duals(x1, x2, x3, radii) -> np.ndarray:
    """Six entries of the rims' camera-frame dual conics ``r^2 (x1 x1^T + x2 x2^T) - x3 x3^T``, (..., N, 6)."""
    r2 = (radii**2)[:, None]
    return r2 * (x1[..., _ROW] * x1[..., _COL] + x2[..., _ROW] * x2[..., _COL]) - x3[..., _ROW] * x3[..., _COL]


def _sym_basis() -> np.ndarray:
    """(6, 3, 3) symmetric matrices whose entry m (of the six) is 1: ``D = sum_m D6[m] B[m]``."""
    B = np.zeros((6, 3, 3))
    B[np.arange(6), _ROW, _COL] = 1.0
    B[np.arange(6), _COL, _ROW] = 1.0
    return B


SYM_BASIS = _sym_basis()


def congruence_map(K) -> np.ndarray:
    """The 6x6 matrix of ``D -> K D K^T`` on the six entries (00, 01, 11, 02, 12, 22) of a symmetric D.

    The last few are kept: a fit evaluates it for the same K many times.
    """
    K = np.asarray(K, dtype=float)
    key = K.tobytes()
    out = _CONGRUENCE.get(key)
    if out is None:
        if len(_CONGRUENCE) >= 16:
            _CONGRUENCE.pop(next(iter(_CONGRUENCE)))
        out = _CONGRUENCE[key] = np.einsum("ac,mcd,bd->abm", K, SYM_BASIS, K)[_ROW, _COL]
        out.setflags(write=False)
    return out


_CONGRUENCE: dict[bytes, np.ndarray] = {}
