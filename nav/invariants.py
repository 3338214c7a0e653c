"""Projective invariants of coplanar crater rims, for lost-in-space crater identification.

Coplanar conics map through one homography ``H`` (``A' ~ H^-T A H^-1``), so functions of several conics
that do not change under ``H`` identify a crater pair or triad from any viewpoint. With every conic
scaled to ``det A = 1`` (which removes the arbitrary scale):

- pair invariants ``I_ij = Tr(A_i^-1 A_j)`` (and ``I_ji``),
- the triad invariant ``I_ijk = Tr{[(A_j + A_k)* - (A_j - A_k)*] A_i}``, ``*`` the adjugate.

A triad's descriptor is its seven invariants in a fixed cyclic order of the rims (clockwise in the image,
which is counter-clockwise in the world seen from above); each is mapped through ``arcsinh`` so that
relative errors become additive and one Euclidean k-d tree metric suits all components.

References
----------
.. [1] J. A. Christian, H. Derksen, R. Watkins, "Lunar crater identification in digital images",
       J. Astronaut. Sci. 68:1056-1144, 2021 (arXiv 2009.01228), sec. 5 (pair and triad invariants).
.. [2] R. Hartley, A. Zisserman, *Multiple View Geometry*, 2nd ed., 2004, sec. 2.2.3 (conics under a
       homography).
"""

from __future__ import annotations

import numpy as np

from .conics import normalize_conic

__all__ = [
    "adjugate",
    "pair_invariant",
    "triad_invariants",
    "triad_descriptors",
    "ordered_triads",
    "cyclic_rotations",
    "cyclic_descriptors",
    "DESCRIPTOR_SIZE",
]

DESCRIPTOR_SIZE = 7


def adjugate(M: np.ndarray) -> np.ndarray:
    """Adjugate (transposed cofactor matrix) of 3x3 matrices (..., 3, 3); defined for singular M too."""
    M = np.asarray(M, dtype=float)
    r0, r1, r2 = M[..., 0, :], M[..., 1, :], M[..., 2, :]
    # Columns of adj(M) are cross products of rows: adj(M) = [r1 x r2, r2 x r0, r0 x r1].
    return np.stack([np.cross(r1, r2), np.cross(r2, r0), np.cross(r0, r1)], axis=-1)


def pair_invariant(A_i: np.ndarray, A_j: np.ndarray) -> np.ndarray:
    """``I_ij = Tr(A_i^-1 A_j)`` of det-normalised conics (..., 3, 3) [1]_."""
    return _trace_of_product(np.linalg.inv(normalize_conic(A_i)), normalize_conic(A_j))


def _trace_of_product(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """``Tr(X Y)`` of stacks of 3x3 matrices (..., 3, 3), without forming the product."""
    return np.einsum("...ij,...ji->...", X, Y)


def _invariants(A: tuple, A_inv: tuple) -> np.ndarray:
    """The seven invariants (..., 7) from three det-normalised conics A = (A_i, A_j, A_k) and their inverses."""
    (Ai, Aj, Ak), (Bi, Bj, Bk) = A, A_inv
    I_ijk = _trace_of_product(adjugate(Aj + Ak) - adjugate(Aj - Ak), Ai)
    return np.stack([_trace_of_product(Bi, Aj), _trace_of_product(Bj, Ai), _trace_of_product(Bj, Ak),
                     _trace_of_product(Bk, Aj), _trace_of_product(Bk, Ai), _trace_of_product(Bi, Ak), I_ijk],
                    axis=-1)


def triad_invariants(A_i, A_j, A_k) -> np.ndarray:
    """The seven invariants of conic triads, shape (..., 7) [1]_.

    Order: ``I_ij, I_ji, I_jk, I_kj, I_ki, I_ik, I_ijk``, so that a cyclic shift of ``(i, j, k)`` is a
    cyclic shift of the pairs by two places (see :func:`cyclic_rotations`). ``I_ijk`` is proportional
    to the mixed discriminant of the three conics (the adjugate is quadratic, so the bracket is twice its
    polarisation), symmetric in them: it does not depend on the order.
    """
    A = tuple(normalize_conic(X) for X in (A_i, A_j, A_k))
    return _invariants(A, tuple(np.linalg.inv(X) for X in A))


def triad_descriptors(conics: np.ndarray, triads: np.ndarray) -> np.ndarray:
    """k-d tree descriptors ``arcsinh(invariants)`` (T, 7) of index triads (T, 3) into conics (N, 3, 3).

    Each conic is normalised and inverted once, however many triads it is in (a frame's triads and their
    rotations use each detection some 30 times).
    """
    triads = np.asarray(triads, dtype=int).reshape(-1, 3)
    if len(triads) == 0:
        return np.zeros((0, DESCRIPTOR_SIZE))
    C = normalize_conic(np.asarray(conics, dtype=float))
    C_inv = np.linalg.inv(C)
    return np.arcsinh(_invariants(tuple(C[triads[:, m]] for m in range(3)),
                                  tuple(C_inv[triads[:, m]] for m in range(3))))


def cyclic_rotations(triads: np.ndarray) -> np.ndarray:
    """The three cyclic orders ``(i, j, k), (j, k, i), (k, i, j)`` of triads (T, 3): shape (3, T, 3)."""
    t = np.asarray(triads, dtype=int).reshape(-1, 3)
    return np.stack([t, t[:, [1, 2, 0]], t[:, [2, 0, 1]]])


def cyclic_descriptors(descriptors: np.ndarray) -> np.ndarray:
    """The descriptors (3, T, 7) of ``cyclic_rotations(triads)`` from those (T, 7) of ``triads``: each cyclic
    shift of the rims shifts the six pair terms by two places and keeps the triad term (:func:`triad_invariants`)."""
    d = np.asarray(descriptors, dtype=float).reshape(-1, DESCRIPTOR_SIZE)
    return np.stack([d, d[:, [2, 3, 4, 5, 0, 1, 6]], d[:, [4, 5, 0, 1, 2, 3, 6]]])


def ordered_triads(points: np.ndarray, triads: np.ndarray, clockwise_sign: float,
                   min_area_ratio: float = 0.05) -> np.ndarray:
    """Triads (T, 3) put in one rotational order and stripped of near-collinear ones.

    Parameters
    ----------
    points : ndarray, shape (N, 2)
        Centres (image px or world x, y m).
    triads : ndarray, shape (T, 3)
    clockwise_sign : float
        +1 keeps ``cross(p_j - p_i, p_k - p_i) > 0``, -1 the opposite. Image (u right, v down) and world
        (x east, y north) seen from above have opposite handedness: use -1 in the image and +1 in the
        world for the same physical order.
    min_area_ratio : float
        Drop triads whose doubled area is below this fraction of the longest side squared.
    """
    t = np.asarray(triads, dtype=int).reshape(-1, 3)
    p = np.asarray(points, dtype=float)
    if len(t) == 0:
        return t
    d1 = p[t[:, 1]] - p[t[:, 0]]
    d2 = p[t[:, 2]] - p[t[:, 0]]
    cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    side2 = np.max(np.stack([np.sum(d1 * d1, 1), np.sum(d2 * d2, 1), np.sum((d2 - d1) ** 2, 1)]), axis=0)
    keep = np.abs(cross) >= min_area_ratio * side2
    flip = np.sign(cross) != np.sign(clockwise_sign)
    t = np.where(flip[:, None], t[:, [0, 2, 1]], t)
    return t[keep]
