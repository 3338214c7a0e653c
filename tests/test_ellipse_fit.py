"""The batched ellipse fits the detector's rim search rests on (nav.ellipse_fit)."""

import numpy as np

from craternav.nav.ellipse_fit import (canonical, conics_to_ellipses, fit_conics_direct, geometric_fit,
                                       radial_jacobian, radial_residuals)

TRUE = np.array([[40.0, -12.0, 25.0, 14.0, 0.6], [300.0, 210.0, 9.0, 8.5, -1.2], [0.0, 0.0, 60.0, 30.0, 1.5]])


def _points(e, n=48, noise=0.0, seed=0):
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)[None, :]
    x = e[:, 2:3] * np.cos(phi)
    y = e[:, 3:4] * np.sin(phi)
    c, s = np.cos(e[:, 4:5]), np.sin(e[:, 4:5])
    rng = np.random.default_rng(seed)
    return (e[:, 0:1] + c * x - s * y + noise * rng.standard_normal(x.shape),
            e[:, 1:2] + s * x + c * y + noise * rng.standard_normal(x.shape))


def test_direct_fit_is_exact_on_points_of_the_ellipse():
    px, py = _points(TRUE)
    # As the rim search gives them: about a guessed centre, in units of a guessed radius.
    c, s = TRUE[:, :2] + [2.0, -1.0], TRUE[:, 2:3]
    nx, ny = (px - c[:, :1]) / s, (py - c[:, 1:]) / s
    e, ok = conics_to_ellipses(fit_conics_direct(nx, ny, np.ones_like(px)))
    assert ok.all()
    assert np.abs(radial_residuals(e, nx, ny)).max() < 1e-9
    e[:, :2] = e[:, :2] * s + c
    e[:, 2:4] *= s
    np.testing.assert_allclose(e, TRUE, atol=1e-6)


def test_geometric_fit_recovers_noisy_rims_and_its_covariance_covers_the_error():
    px, py = _points(TRUE, noise=0.3, seed=1)
    # Start off the truth, as the rim search's first fit leaves it.
    start = TRUE + np.array([1.5, -1.0, 1.0, -0.8, 0.05])
    e, cov, r, w = geometric_fit(start, px, py, np.ones_like(px))
    err = e - TRUE
    sigma = np.sqrt(np.diagonal(cov, axis1=1, axis2=2))
    assert np.abs(err[:, :4]).max() < 0.3
    assert np.all(np.abs(err[:, :4]) < 4 * sigma[:, :4])
    assert np.abs(np.median(np.abs(r)) - 0.3 * 0.6745) < 0.1


def test_geometric_fit_ignores_an_outlying_arc():
    px, py = _points(TRUE[:1], n=64)
    py[0, :6] += 8.0  # a neighbour's edge on a tenth of the rays
    e = geometric_fit(TRUE[:1] + [1.0, 1.0, 0.5, 0.5, 0.0], px, py, np.ones_like(px))[0]
    np.testing.assert_allclose(e, TRUE[:1], atol=0.1)


def test_radial_jacobian_matches_finite_differences():
    px, py = _points(TRUE, noise=2.0, seed=2)
    r, J = radial_jacobian(TRUE, px, py)
    np.testing.assert_allclose(r, radial_residuals(TRUE, px, py), atol=1e-9)
    for k in range(5):
        d = np.zeros(5)
        d[k] = 1e-6
        num = (radial_residuals(TRUE + d, px, py) - radial_residuals(TRUE - d, px, py)) / 2e-6
        np.testing.assert_allclose(J[..., k], num, atol=1e-5)


def test_canonical_swaps_axes_with_their_sigmas():
    e, sig = canonical(np.array([[1.0, 2.0, 3.0, 5.0, 1.2]]), np.array([[0.1, 0.2, 0.3, 0.5, 0.01]]))
    np.testing.assert_allclose(e, [[1.0, 2.0, 5.0, 3.0, 1.2 + np.pi / 2 - np.pi]])
    np.testing.assert_allclose(sig, [[0.1, 0.2, 0.5, 0.3, 0.01]])
