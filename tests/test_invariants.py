"""Projective invariants of coplanar crater rims: unchanged by homographies and by the camera."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from craternav.nav.conics import ellipse_to_conic, plane_conics, project_crater_ellipses, rims_seen_from_above
from craternav.nav.invariants import (
    adjugate,
    cyclic_descriptors,
    cyclic_rotations,
    ordered_triads,
    pair_invariant,
    triad_descriptors,
    triad_invariants,
)
from craternav.nav.synthetic import nadir_pose


def _random_homography(rng):
    H = np.eye(3) + rng.normal(0, 0.3, (3, 3))
    H[2, :2] = rng.normal(0, 1e-3, 2)  # a real projective part, kept small enough not to cut the conics
    return H


def _map_conic(A, H):
    Hinv = np.linalg.inv(H)
    return Hinv.T @ A @ Hinv


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_triad_invariants_are_unchanged_by_random_homographies(seed):
    rng = np.random.default_rng(seed)
    A = plane_conics(np.c_[rng.uniform(-300, 300, (3, 2))], rng.uniform(10, 60, 3))
    H = _random_homography(rng)
    # Any overall scale and sign of a conic is irrelevant, too.
    B = np.array([s * _map_conic(a, H) for a, s in zip(A, rng.uniform(-5, 5, 3))])
    np.testing.assert_allclose(triad_invariants(*B), triad_invariants(*A), rtol=1e-7, atol=1e-9)
    np.testing.assert_allclose(pair_invariant(B[0], B[1]), pair_invariant(A[0], A[1]), rtol=1e-8)


def test_invariants_of_projected_rims_match_the_plane_under_tilted_views():
    rng = np.random.default_rng(3)
    K = np.array([[1236.1, 0, 511.5], [0, 1236.1, 511.5], [0, 0, 1]])
    c = np.c_[rng.uniform(-500, 500, (5, 2)), np.zeros(5)]
    r = rng.uniform(30, 90, 5)
    triads = np.array([[0, 1, 2], [1, 3, 4], [0, 2, 4]])
    world = ordered_triads(c[:, :2], triads, +1.0)
    d_world = triad_descriptors(plane_conics(c, r), world)
    for tilt, yaw in [(0, 0), (25, 40), (40, -130)]:
        R, t = nadir_pose(3000.0, tilt, yaw)
        e, ok = project_crater_ellipses(c, np.tile([0, 0, 1.0], (5, 1)), r, K, R, t)
        assert ok.all()
        img = ordered_triads(e[:, :2], triads, -1.0)
        # Counter-clockwise in the world seen from above is clockwise in the image: same order.
        np.testing.assert_array_equal(img, world)
        np.testing.assert_allclose(triad_descriptors(ellipse_to_conic(e), img), d_world, atol=1e-8)


def test_tilted_rims_seen_from_above_have_the_invariants_of_a_camera_looking_down():
    # A camera far above (nearly orthographic, so heights give no parallax) sees tilted rims as ellipses:
    # their triads' invariants are those of the rims seen from above, not of their (x, y) circles.
    rng = np.random.default_rng(6)
    K = np.array([[123610.0, 0, 511.5], [0, 123610.0, 511.5], [0, 0, 1]])
    c = np.c_[rng.uniform(-400, 400, (5, 2)), rng.uniform(-60, 60, 5)]
    r = rng.uniform(30, 90, 5)
    tilt = np.radians(rng.uniform(5, 20, 5))
    azimuth = rng.uniform(0, 2 * np.pi, 5)
    normals = np.c_[np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)]
    triads = ordered_triads(c[:, :2], np.array([[0, 1, 2], [1, 3, 4], [0, 2, 4]]), +1.0)
    e, ok = project_crater_ellipses(c, normals, r, K, *nadir_pose(200_000.0))
    assert ok.all()
    seen = triad_descriptors(ellipse_to_conic(e), triads)
    np.testing.assert_allclose(triad_descriptors(rims_seen_from_above(c, normals, r), triads), seen, atol=2e-3)
    assert np.max(np.abs(triad_descriptors(plane_conics(c, r), triads) - seen)) > 0.02
    # A level rim is plane_conics's circle; an edge-on one is refused.
    np.testing.assert_allclose(rims_seen_from_above(c, np.tile([0.0, 0, 1], (5, 1)), r), plane_conics(c, r),
                               rtol=1e-12, atol=1e-15)
    with pytest.raises(ValueError, match="normals"):
        rims_seen_from_above(c, np.tile([1.0, 0, 0], (5, 1)), r)


def test_cyclic_rotation_shifts_the_pairs_and_keeps_the_triad_term():
    rng = np.random.default_rng(0)
    A = plane_conics(rng.uniform(-200, 200, (3, 2)), rng.uniform(10, 40, 3))
    rot = cyclic_rotations(np.array([[0, 1, 2]]))
    d = [triad_descriptors(A, r)[0] for r in rot]
    np.testing.assert_allclose(d[1][:6], np.roll(d[0][:6], -2), rtol=1e-10)
    # I_ijk is the mixed discriminant of the three conics: symmetric in them.
    assert d[1][6] == pytest.approx(d[0][6], rel=1e-10) == d[2][6]
    assert not np.allclose(d[1][:6], d[0][:6])


def test_descriptors_of_shared_conics_are_the_invariants_of_each_triad():
    rng = np.random.default_rng(4)
    A = plane_conics(rng.uniform(-200, 200, (6, 2)), rng.uniform(10, 40, 6))
    triads = np.array([[0, 1, 2], [2, 0, 5], [3, 4, 1], [5, 4, 3]])
    N = A / np.cbrt(np.linalg.det(A))[:, None, None]
    i, j, k = triads.T
    direct = np.trace(np.linalg.solve(N[i], N[j]), axis1=1, axis2=2)  # Tr(A_i^-1 A_j), the definition
    d = triad_descriptors(A, triads)
    np.testing.assert_allclose(np.sinh(d[:, 0]), direct, rtol=1e-10)
    np.testing.assert_allclose(d, np.arcsinh(triad_invariants(A[i], A[j], A[k])), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pair_invariant(A[i], A[j]), direct, rtol=1e-10)


def test_cyclic_descriptors_are_those_of_the_rotated_triads():
    rng = np.random.default_rng(5)
    A = plane_conics(rng.uniform(-200, 200, (6, 2)), rng.uniform(10, 40, 6))
    triads = np.array([[0, 1, 2], [2, 0, 5], [3, 4, 1]])
    np.testing.assert_allclose(cyclic_descriptors(triad_descriptors(A, triads)),
                               triad_descriptors(A, cyclic_rotations(triads).reshape(-1, 3)).reshape(3, -1, 7),
                               rtol=1e-10, atol=1e-12)


def test_ordering_drops_collinear_triads_and_flips_to_one_handedness():
    p = np.array([[0.0, 0], [10, 0], [20, 0.1], [0, 10]])
    out = ordered_triads(p, np.array([[0, 1, 2], [0, 3, 1], [0, 1, 3]]), +1.0)
    np.testing.assert_array_equal(out, [[0, 1, 3], [0, 1, 3]])


def test_adjugate_matches_det_times_inverse_and_handles_singular():
    rng = np.random.default_rng(1)
    M = rng.normal(size=(10, 3, 3))
    np.testing.assert_allclose(adjugate(M), np.linalg.det(M)[:, None, None] * np.linalg.inv(M), atol=1e-10)
    S = np.outer([1.0, 2, 3], [4.0, 5, 6])
    assert np.all(np.isfinite(adjugate(S)))


def test_degenerate_conic_is_refused():
    with pytest.raises(ValueError, match="conic"):
        pair_invariant(np.zeros((3, 3)), np.eye(3))


def test_collinearity_test_is_scale_free():
    """ordered_triads drops triads whose doubled area is below min_area_ratio x the longest side squared: a ratio of
    two areas, so the same triangle is kept or dropped alike in pixels, in metres or in kilometres."""
    p = np.array([[0.0, 0.0], [1.0, 0.0], [0.5, 0.04], [0.5, 0.06]])  # area ratios 0.04 (dropped), 0.06 (kept)
    triads = np.array([[0, 1, 2], [0, 1, 3]])
    for scale in (1e-3, 1.0, 1e4):
        np.testing.assert_array_equal(ordered_triads(p * scale, triads, +1.0), [[0, 1, 3]])
