"""The batched ellipse fits the detector's rim search rests on (nav.ellipse_fit)."""

import numpy as np

from craternav.nav.ellipse_fit import (canonical, conics_to_ellipses, fit_conics_direct, geometric_fit,
                                       radial_jacobian, radial_residuals, weighted_median)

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


def test_zero_weight_points_do_not_set_the_robust_scale():
    """The Cauchy scale is the weighted median of |r|: points of weight 0 (another rim's edge) neither pull the fit
    nor widen the scale, so an outlying arc of the rim's own points is still weighted down."""
    px, py = _points(TRUE[:1], n=64, noise=0.2, seed=3)
    py[0, :6] += 6.0
    qx, qy = _points(TRUE[:1] * [1, 1, 1.6, 1.6, 1], n=96)  # 8-15 px outside, more points than the rim has
    w = np.c_[np.ones_like(px), np.zeros_like(qx)]
    e, _, _, wr = geometric_fit(TRUE[:1] + [0.5, 0.5, 0.3, 0.3, 0.02], np.c_[px, qx], np.c_[py, qy], w)
    # Measured: the arc's weights 0.014-0.03, the fit within 0.06 px (an unweighted scale: weights ~1, 1.4 px off).
    assert np.all(wr[0, :6] < 0.1)
    np.testing.assert_allclose(e[:, :4], TRUE[:1, :4], atol=0.15)


def test_weighted_median_is_the_lower_weighted_median():
    """The first sorted value whose cumulative weight reaches half the total."""
    np.testing.assert_array_equal(weighted_median(np.array([[4.0, 1.0, 3.0, 2.0]]), np.ones((1, 4))), [2.0])
    x = np.array([[0.0, 10.0], [0.0, 10.0], [5.0, 1.0]])
    np.testing.assert_array_equal(weighted_median(x, np.array([[1.0, 3.0], [3.0, 1.0], [0.0, 1.0]])), [10.0, 0.0, 1.0])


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


def test_geometric_fit_covariance_is_calibrated_on_few_points():
    """The covariance is the residual variance per unit weight (the residuals' sum of squares over the points less
    the five fitted parameters) times the inverse normal matrix: on 10 points a rim, where leaving out the five
    would halve it, the mean squared error of 400 fits over their mean predicted variance is 1 (measured 1.0-1.2)."""
    rng = np.random.default_rng(0)
    n, m, noise = 400, 10, 0.3
    true = np.c_[rng.uniform(-50, 50, (n, 2)), rng.uniform(15, 30, n), np.zeros(n), rng.uniform(-1.5, 1.5, n)]
    true[:, 3] = true[:, 2] * rng.uniform(0.6, 0.9, n)
    phi = np.linspace(0, 2 * np.pi, m, endpoint=False)[None, :] + rng.uniform(0, 2 * np.pi, (n, 1))
    x, y = true[:, 2:3] * np.cos(phi), true[:, 3:4] * np.sin(phi)
    c, s = np.cos(true[:, 4:5]), np.sin(true[:, 4:5])
    px = true[:, 0:1] + c * x - s * y + noise * rng.standard_normal(x.shape)
    py = true[:, 1:2] + s * x + c * y + noise * rng.standard_normal(x.shape)
    e, cov, _, _ = geometric_fit(true + [0.3, -0.2, 0.2, -0.2, 0.02], px, py, np.ones_like(px))
    ratio = np.mean((e - true)[:, :4] ** 2, axis=0) / np.mean(np.diagonal(cov, axis1=1, axis2=2)[:, :4], axis=0)
    assert np.all((0.8 < ratio) & (ratio < 1.5)), ratio
