"""Batched ellipse fitting to rim points: the direct least-squares fit, the robust geometric fit by radial
distance, and the small helpers both use.

Every function takes N ellipses or point sets at once (arrays with a leading axis N) so that a frame's
hundreds of rim candidates are fitted in a few numpy calls. Ellipses are rows ``(x, y, a, b, theta)`` as in
CONTRACT.md; points ``px, py`` and weights ``w`` are (N, M) arrays, M points per ellipse.

References
----------
.. [1] A. Fitzgibbon, M. Pilu, R. Fisher, "Direct least square fitting of ellipses", IEEE TPAMI 21(5),
       1999; R. Halir, J. Flusser, "Numerically stable direct least squares fitting of ellipses", 1998.
.. [2] S. J. Ahn, W. Rauh, H.-J. Warnecke, "Least-squares orthogonal distances fitting of circle, sphere,
       ellipse, hyperbola, and parabola", Pattern Recognition 34(12):2283-2303, 2001 (geometric fitting;
       here by the radial rather than the orthogonal distance).
"""

from __future__ import annotations

import numpy as np

from .conics import conic_to_ellipse, is_real_ellipse
from .types import wrap_angle

__all__ = ["fit_conics_direct", "conics_to_ellipses", "ellipse_radius", "radius_along", "radial_residuals",
           "radial_jacobian", "geometric_fit", "weighted_median", "canonical", "peak_offsets"]


def fit_conics_direct(px: np.ndarray, py: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted direct least-squares ellipse fits, batched: conics (N, 3, 3) in the given coordinates.

    Halir and Flusser's stable form of Fitzgibbon's constrained fit [1]_ with per-point weights. Give the
    points centred and scaled to about unit size: the fit's small regulariser is negligible there.
    """
    D1 = np.stack([px * px, px * py, py * py], -1)
    D2 = np.stack([px, py, np.ones_like(px)], -1)
    D1w = np.swapaxes(D1 * w[..., None], 1, 2)
    S1 = D1w @ D1
    S2 = D1w @ D2
    S3 = np.swapaxes(D2 * w[..., None], 1, 2) @ D2 + 1e-9 * np.eye(3)
    T = -np.linalg.solve(S3, np.swapaxes(S2, 1, 2))
    M = S1 + S2 @ T
    # Premultiply by C1^-1 with C1 = [[0, 0, 2], [0, -1, 0], [2, 0, 0]].
    M = np.stack([M[:, 2] / 2, -M[:, 1], M[:, 0] / 2], 1)
    vals, vecs = np.linalg.eig(M)
    vecs = vecs.real
    cond = 4 * vecs[:, 0] * vecs[:, 2] - vecs[:, 1] ** 2
    pick = np.argmax(np.where(cond > 0, cond, -np.inf), axis=1)
    a1 = np.take_along_axis(vecs, pick[:, None, None].repeat(3, 1), axis=2)[:, :, 0]
    a2 = (T @ a1[:, :, None])[:, :, 0]
    A, B, C = a1[:, 0], a1[:, 1], a1[:, 2]
    Dq, E, F = a2[:, 0], a2[:, 1], a2[:, 2]
    return np.stack([np.stack([A, B / 2, Dq / 2], -1), np.stack([B / 2, C, E / 2], -1),
                     np.stack([Dq / 2, E / 2, F], -1)], 1)


def conics_to_ellipses(conics: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ellipses (N, 5) of conics (N, 3, 3), NaN rows where a conic is no real ellipse, and that mask."""
    ok = np.atleast_1d(is_real_ellipse(conics)) if len(conics) else np.zeros(0, bool)
    out = np.full((len(conics), 5), np.nan)
    if np.any(ok):
        out[ok] = conic_to_ellipse(conics[ok])
    return out, ok


def ellipse_radius(e: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """Distance from the centre to the ellipse along image directions ``phi`` (rad); e is (N, 5)."""
    return radius_along(e, np.cos(phi), np.sin(phi))


def radius_along(e: np.ndarray, ux: np.ndarray, uy: np.ndarray) -> np.ndarray:
    """:func:`ellipse_radius` along unit directions ``(ux, uy)``, without the angles' trigonometry."""
    ct, st = np.cos(e[:, 4:5]), np.sin(e[:, 4:5])
    a, b = e[:, 2:3], e[:, 3:4]
    return a * b / np.sqrt((b * (ux * ct + uy * st)) ** 2 + (a * (uy * ct - ux * st)) ** 2)


def radial_residuals(e: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Distances of the points from each ellipse along the ray from its centre (px; > 0 outside)."""
    dx, dy = px - e[:, 0:1], py - e[:, 1:2]
    d = np.maximum(np.hypot(dx, dy), 1e-12)
    return d - radius_along(e, dx / d, dy / d)


def radial_jacobian(e: np.ndarray, px, py) -> tuple[np.ndarray, np.ndarray]:
    """Radial residuals ``|p - c| - rho(psi)`` and their derivatives in (x, y, a, b, theta), batched."""
    dx, dy = px - e[:, 0:1], py - e[:, 1:2]
    d2 = np.maximum(dx * dx + dy * dy, 1e-12)
    d = np.sqrt(d2)
    # cos and sin of the point's angle from the major axis, psi, from the rotated offset.
    ct, st = np.cos(e[:, 4:5]), np.sin(e[:, 4:5])
    c, s = (dx * ct + dy * st) / d, (dy * ct - dx * st) / d
    a, b = e[:, 2:3], e[:, 3:4]
    S2 = (b * c) ** 2 + (a * s) ** 2
    S = np.sqrt(S2)
    S3 = S2 * S
    rho = a * b / S
    rho_psi = -a * b * (a * a - b * b) * s * c / S3
    J = np.stack([-dx / d - rho_psi * dy / d2, -dy / d + rho_psi * dx / d2,
                  -(b**3) * c * c / S3, -(a**3) * s * s / S3, rho_psi], -1)
    return d - rho, J


def geometric_fit(e: np.ndarray, px, py, w, iterations: int = 6):
    """Robust Gauss-Newton fit of (x, y, a, b, theta) to rim points by radial distance, batched.

    Returns the ellipses, their 5x5 covariances (residual variance times the inverse normal matrix),
    the final residuals and weights.
    """
    e = e.copy()
    for it in range(iterations + 1):
        r, J = radial_jacobian(e, px, py)
        # Cauchy weights on a scale from the median absolute residual (floor 0.3 px).
        scale = np.maximum(1.4826 * weighted_median(np.abs(r), w), 0.3)
        wr = w / (1.0 + (r / (2.5 * scale[:, None])) ** 2)
        JtW = np.swapaxes(J * wr[..., None], 1, 2)
        N = JtW @ J + 1e-9 * np.eye(5)
        if it == iterations:
            break
        g = (JtW @ r[..., None])[..., 0]
        delta = np.linalg.solve(N, -g[..., None])[..., 0]
        # Bound the step: the starting ellipse is already close.
        lim = 0.25 * e[:, 3:4]
        delta[:, :4] = np.clip(delta[:, :4], -lim, lim)
        delta[:, 4] = np.clip(delta[:, 4], -0.3, 0.3)
        e = e + delta
        e[:, 2:4] = np.maximum(e[:, 2:4], 0.5)
    # Weights are relative (edge strengths): the residual variance per unit weight sets their scale.
    n_eff = np.sum(wr > 0.05 * np.max(wr, axis=1, keepdims=True), axis=1)
    var_unit = np.sum(wr * r * r, axis=1) / np.maximum(n_eff - 5, 1)
    cov = np.linalg.inv(N) * var_unit[:, None, None]
    return e, cov, r, wr


def weighted_median(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted median of each row of ``x`` (N, M) with weights ``w`` (N, M)."""
    order = np.argsort(x, axis=1)
    xs = np.take_along_axis(x, order, 1)
    cw = np.cumsum(np.take_along_axis(w, order, 1), axis=1)
    half = 0.5 * cw[:, -1:]
    idx = np.minimum(np.sum(cw < half, axis=1), x.shape[1] - 1)
    return xs[np.arange(len(x)), idx]


def canonical(e: np.ndarray, sig: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Swap axes so that a >= b, wrap theta; the sigmas follow their parameters."""
    e, sig = e.copy(), sig.copy()
    swap = e[:, 3] > e[:, 2]
    e[swap, 2], e[swap, 3] = e[swap, 3], e[swap, 2].copy()
    sig[swap, 2], sig[swap, 3] = sig[swap, 3], sig[swap, 2].copy()
    e[swap, 4] += np.pi / 2
    e[:, 4] = wrap_angle(e[:, 4])
    return e, sig


def peak_offsets(q: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample argmax along the last axis (parabola through the peak and its neighbours)."""
    k = np.argmax(q, axis=-1)
    k = np.clip(k, 1, q.shape[-1] - 2)
    q0 = np.take_along_axis(q, (k - 1)[..., None], -1)[..., 0]
    q1 = np.take_along_axis(q, k[..., None], -1)[..., 0]
    q2 = np.take_along_axis(q, (k + 1)[..., None], -1)[..., 0]
    den = q0 - 2 * q1 + q2
    frac = np.where(den < 0, 0.5 * (q0 - q2) / np.where(den < 0, den, -1.0), 0.0)
    frac = np.clip(frac, -0.5, 0.5)
    step = positions[..., 1] - positions[..., 0]
    return positions[..., 0] + (k + frac) * step, q1


