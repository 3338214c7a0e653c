"""Pose solvers (nav.pose) and the Cramer-Rao bound (nav.crlb)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from craternav.nav.catalogue import Catalogue
from craternav.nav.conics import ellipse_to_conic, project_crater_ellipses
from craternav.nav.crlb import PARAMETER_ORDER, crlb_covariance, rms_bounds, rotation_angle
from craternav.nav.pose import (
    TABLE1_SIGMA,
    DegenerateGeometryError,
    PoseEstimate,
    estimate_pose,
    solve_linear,
    solve_pnp_centres,
)
from craternav.nav.types import wrap_angle

from table1 import K, P_TABLE1, R_TABLE1, attitude_R_cw


def scene(n=4, seed=0, flat=True, radius=(60.0, 120.0), R=R_TABLE1, p=P_TABLE1, spread=600.0):
    """Rims around the optical axis' ground point, all wholly visible; returns (Catalogue, ellipses)."""
    rng = np.random.default_rng(seed)
    ground = p - R[2] * (p[2] / R[2][2])
    t = -R @ p
    while True:
        c = np.c_[ground[:2] + rng.uniform(-spread, spread, (n, 2)), np.zeros(n) if flat else rng.uniform(-60, 60, n)]
        nrm = np.tile([0.0, 0.0, 1.0], (n, 1)) if flat else np.c_[rng.normal(0, 0.15, (n, 2)), np.ones(n)]
        r = rng.uniform(*radius, n)
        e, ok = project_crater_ellipses(c, nrm, r, K, R, t)
        if ok.all() and np.all(e[:, :2] > e[:, 2:3]) and np.all(e[:, :2] + e[:, 2:3] < 1023):
            return Catalogue(np.arange(n), c, nrm, r), e


def noisy(e, sigma, rng):
    m = e + rng.normal(size=e.shape) * np.where(np.isinf(sigma), 0.0, sigma)
    swap = m[:, 3] > m[:, 2]
    m[swap] = m[swap][:, [0, 1, 3, 2, 4]]
    m[swap, 4] += np.pi / 2
    m[:, 4] = wrap_angle(m[:, 4])
    return m


def errors(est, R=R_TABLE1, p=P_TABLE1):
    return np.linalg.norm(est.position - p), np.degrees(rotation_angle(est.R, R))


# ------------------------------------------------------------------------------------- noiseless exactness


@pytest.mark.parametrize("n", [3, 4, 10])
def test_solve_linear_is_exact_without_noise(n):
    cat, e = scene(n, seed=n)
    est = solve_linear(ellipse_to_conic(e), cat.plane_conics(), K)
    dp, da = errors(est)
    assert dp < 1e-6 * 2000 and da < 1e-6
    assert np.allclose(est.R @ est.R.T, np.eye(3)) and np.linalg.det(est.R) == pytest.approx(1.0)
    assert isinstance(est, PoseEstimate) and est.covariance is None


def _seed_linear_reference(A, C, K):
    """Gao et al.'s linear method written out plainly with np.linalg: the reference for solve_linear."""
    G = K.T @ A @ K
    X = np.concatenate([G, C])
    X = X / np.cbrt(np.linalg.det(X))[:, None, None]
    Xinv, n, I3 = np.linalg.inv(X), len(A), np.eye(3)
    L = np.concatenate([np.kron(Xinv[j] @ X[i], I3) - np.kron(I3, (Xinv[n + j] @ X[n + i]).T)
                        for i, j in zip(*np.triu_indices(n, k=1))])
    M = np.linalg.svd(L)[2][-1].reshape(3, 3)
    M = M / np.linalg.norm(M[:, 1])
    centroid = np.mean([np.linalg.solve(c[:2, :2], -c[:2, 2]) for c in C], axis=0)
    if M[2] @ np.r_[centroid, 1.0] < 0:
        M = -M
    U, _, Vt = np.linalg.svd(np.c_[M[:, :2], np.cross(M[:, 0], M[:, 1])])
    return U @ Vt, M[:, 2]


@pytest.mark.parametrize("n", [3, 4, 10])
def test_solve_linear_is_the_seed_method_on_noisy_input(n):
    rng = np.random.default_rng(20 + n)
    for seed in range(5):
        cat, e = scene(n, seed=200 + seed)
        A, C = ellipse_to_conic(noisy(e, TABLE1_SIGMA, rng)), cat.plane_conics()
        R, t = _seed_linear_reference(A, C, K)
        est = solve_linear(A, C, K)
        assert np.abs(est.R - R).max() < 1e-8 and np.abs(est.t - t).max() < 1e-8 * np.linalg.norm(t)
        # Only the symmetric part of a conic counts, and not its scale or sign.
        skew = np.triu(rng.normal(size=(n, 3, 3)), 1) * 1e-6
        again = solve_linear(-3.0 * (A + skew - skew.swapaxes(1, 2)), C, K)
        assert np.abs(again.R - est.R).max() < 1e-8


def test_linear_method_pieces_match_numpy():
    from craternav.nav.pose import _conic_stack, _frame_rotation

    rng = np.random.default_rng(3)
    X, Kr = rng.normal(size=(6, 3, 3)), np.triu(rng.normal(size=(3, 3))) + 3.0 * np.eye(3)
    Z, cof, det = _conic_stack(X.reshape(6, 9), Kr)
    S = 0.5 * (X + X.swapaxes(1, 2))
    Y = np.concatenate([S, Kr.T @ S @ Kr])  # image, plane, normalised image conics and the filler
    assert np.allclose(Z.T.reshape(-1, 3, 3), Y) and np.allclose(det, np.linalg.det(Y))
    assert np.allclose(cof.T.reshape(-1, 3, 3).swapaxes(1, 2), np.linalg.inv(Y) * det[:, None, None])
    for _ in range(100):
        r1, r2 = np.eye(3)[:2] * rng.uniform(0.5, 2.0) + rng.normal(size=(2, 3)) * 0.3
        U, _, Vt = np.linalg.svd(np.c_[r1, r2, np.cross(r1, r2)])
        assert np.allclose(_frame_rotation(tuple(r1), tuple(r2)), U @ Vt, rtol=0.0, atol=1e-13)
    R = _frame_rotation((1.0, 0.0, 0.0), (2.0, 0.0, 0.0))  # parallel: no unique polar factor, still a rotation
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)


def test_solve_pnp_centres_is_exact_for_point_like_rims():
    # The ellipse centre is not the projected rim centre; for tiny rims the bias vanishes.
    for flat in (True, False):
        cat, e = scene(8, seed=3, flat=flat, radius=(0.05, 0.1))
        dp, da = errors(solve_pnp_centres(e, cat, K))
        assert dp < 1e-3 and da < 1e-4


@pytest.mark.parametrize("n, flat", [(3, True), (4, True), (4, False), (3, False), (50, False)])
def test_estimate_pose_is_exact_without_noise(n, flat):
    cat, e = scene(n, seed=10 + n, flat=flat)
    for craters in (cat, cat.craters()) + ((cat.plane_conics(),) if flat else ()):
        for meas in (e, ellipse_to_conic(e)):
            est = estimate_pose(meas, craters, K)
            dp, da = errors(est)
            assert dp < 1e-5 and da < 1e-5, est.method  # metres, degrees
            assert est.cost < 1e-8 and est.dof == 5 * n - 6


def look_at(position, target, up):
    """R_cw, t_cw of a camera at ``position`` whose optical axis points at ``target``."""
    z = (target - position) / np.linalg.norm(target - position)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ position


def test_estimate_pose_is_exact_in_oblique_views_of_few_tilted_rims():
    """Three or four tilted rims seen obliquely: PnP solvers have wrong basins a few km off, which
    ``cv2.solvePnP``'s one pose, as the only PnP start, fell into in 8 of the 57 views kept here."""
    rng = np.random.default_rng(21)
    for _ in range(60):
        n = int(rng.integers(3, 5))
        alt, tilt, az = 10 ** rng.uniform(2, 4), np.radians(rng.uniform(40, 65)), rng.uniform(0, 2 * np.pi)
        p = np.array([0.0, 0.0, alt])
        R, t = look_at(p, alt * np.tan(tilt) * np.array([np.cos(az), np.sin(az), 0.0]), rng.normal(size=3))
        phi = 2 * np.pi * (np.arange(n) + rng.uniform(-0.3, 0.3, n)) / n  # rims spread about the image
        uv = 511.5 + rng.uniform(200, 400, (n, 1)) * np.c_[np.cos(phi), np.sin(phi)]
        rays = R.T @ np.linalg.solve(K, np.c_[uv, np.ones(n)].T)
        c = p + (-alt / rays[2])[:, None] * rays.T
        c[:, 2] = rng.normal(0, 0.01 * alt, n) if n == 4 else 0.0
        nrm = np.c_[rng.normal(0, 0.25, (n, 2)), np.ones(n)]
        r = rng.uniform(0.01, 0.04, n) * np.linalg.norm(c - p, axis=1)
        e, ok = project_crater_ellipses(c, nrm, r, K, R, t)
        if not ok.all() or np.min(e[:, 3] / e[:, 2]) < 0.05:  # wholly in view, none nearly edge-on
            continue
        est = estimate_pose(e, Catalogue(np.arange(n), c, nrm, r), K)
        dp, da = errors(est, R, p)
        assert dp < 1e-6 * alt and da < 1e-5, (n, est.method, est.cost)


def test_estimate_pose_covariance_and_chi2():
    cat, e = scene(6, seed=4, flat=False)
    est = estimate_pose(noisy(e, np.full(5, 0.5), np.random.default_rng(0)), cat, K, sigma=[0.5, 0.5, 0.5, 0.5, np.inf])
    C = est.covariance
    assert C.shape == (6, 6) and np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert PARAMETER_ORDER[:3] == ("px_m", "py_m", "pz_m")
    assert 0 <= est.cost < 60 and est.chi2 == est.cost


# ------------------------------------------------------------------------------------ statistics and CRLB


R_OBLIQUE = attitude_R_cw([35.0, 10.0, 20.0])


@pytest.mark.parametrize(
    "R, p, seed, sigma",
    [
        # Near nadir, small noise, tilts unused: the smooth regime.
        (R_TABLE1, P_TABLE1, 7, np.array([0.3, 0.3, 0.3, 0.3, np.inf])),
        # Oblique view: clearly elliptical rims (a - b of 3-13 px), so the tilts are informative and smooth.
        (R_OBLIQUE, np.array([0.0, 0.0, 2000.0]), 11, np.array([0.3, 0.3, 0.3, 0.3, np.radians(0.5)])),
    ],
)
def test_mle_covariance_matches_the_crlb_on_easy_cases(R, p, seed, sigma):
    cat, e = scene(6 if seed == 7 else 5, seed=seed, flat=False, R=R, p=p, spread=600.0 if seed == 7 else 500.0)
    bound = crlb_covariance(cat.centers, cat.normals, cat.radii, K, R, -R @ p, sigma)
    rng = np.random.default_rng(1)
    err = []
    for _ in range(150):
        est = estimate_pose(noisy(e, sigma, rng), cat, K, sigma=sigma)
        w = Rotation.from_matrix(est.R @ R.T).as_rotvec()  # est = exp([w]_x) true, as p_est = p + dp
        err.append(np.r_[est.position - p, w])
        # The reported covariance is the inverse Fisher information at the estimate: in this smooth regime the
        # CRLB's at the truth, to about 2 % (a Fisher information off by a constant factor would not be).
        for block in (slice(0, 3), slice(3, 6)):
            assert 0.9 < np.trace(est.covariance[block, block]) / np.trace(bound[block, block]) < 1.1
    err = np.array(err)
    emp = err.T @ err / len(err)
    for block in (slice(0, 3), slice(3, 6)):
        ratio = np.trace(emp[block, block]) / np.trace(bound[block, block])
        assert 0.75 < ratio < 1.33
    maha = np.einsum("ni,ij,nj->n", err, np.linalg.inv(bound), err)
    assert 4.8 < maha.mean() < 7.4  # chi-square with 6 dof


def test_estimate_pose_default_sigma_is_the_documented_one():
    """Without ``sigma``: 1 px on centre and axes, ``sqrt(2) / (a - b)`` rad on the tilt (estimate_pose's docstring)."""
    cat, e = scene(5, seed=11, flat=False, R=R_OBLIQUE, p=np.array([0.0, 0.0, 2000.0]), spread=500.0)
    m = noisy(e, np.array([1.0, 1.0, 1.0, 1.0, np.radians(2.0)]), np.random.default_rng(4))
    documented = np.c_[np.ones((5, 4)), np.sqrt(2.0) / (m[:, 2] - m[:, 3])]
    default, given = estimate_pose(m, cat, K), estimate_pose(m, cat, K, sigma=documented)
    # The tilts are noisy, so their weight shows in the cost (a tilt sigma of 1 / (a - b) gives 4 % more).
    assert default.cost == pytest.approx(given.cost, rel=1e-9)
    np.testing.assert_allclose(default.covariance, given.covariance, rtol=1e-9, atol=0.0)


def test_rms_bounds_are_the_roots_of_the_block_traces():
    """``(sqrt(tr C_pp), sqrt(tr C_ww))``: position (m) from the first block, attitude (rad) from the second."""
    pos, att = rms_bounds(np.diag([1.0, 1.0, 1.0, 4.0, 4.0, 4.0]))
    assert pos == pytest.approx(np.sqrt(3.0), rel=1e-15) and att == pytest.approx(np.sqrt(12.0), rel=1e-15)
    C = np.diag([4.0, 9.0, 36.0, 1e-6, 4e-6, 4e-6])
    C[0, 3] = C[3, 0] = 1e-4  # off the diagonal blocks: part of neither RMS
    assert rms_bounds(C) == pytest.approx((7.0, 3e-3), rel=1e-12)


def test_estimate_pose_beats_the_linear_method_on_table1_noise():
    rng = np.random.default_rng(5)
    lin, mle, bound = [], [], []
    for trial in range(12):
        cat, e = scene(4, seed=100 + trial, radius=(100.0, 100.0))
        m = noisy(e, TABLE1_SIGMA, rng)
        lin.append(errors(solve_linear(ellipse_to_conic(m), cat.plane_conics(), K))[0])
        mle.append(errors(estimate_pose(m, cat.plane_conics(), K, sigma=TABLE1_SIGMA))[0])
        bound.append(rms_bounds(crlb_covariance(cat.centers, cat.normals, cat.radii, K, R_TABLE1,
                                                -R_TABLE1 @ P_TABLE1, TABLE1_SIGMA))[0])
    rms = lambda x: np.sqrt(np.mean(np.square(x)))  # noqa: E731
    assert rms(mle) * 5 < rms(lin)
    assert rms(mle) < 2.0 * rms(bound)


def test_residual_jacobian_matches_finite_differences_for_swapped_readings():
    # A near-circle measured with its axes' order swapped (major axis along the true minor) is compared
    # through its second reading (b, a, theta + pi/2); the whitened residual's Jacobian must still be
    # its derivative (a regression: the a and b rows were once exchanged for such craters).
    from craternav.nav.conics import rim_ellipses
    from craternav.nav.crlb import perturbed_poses
    from craternav.nav.pose import _Model

    cat, e = scene(4, seed=11, flat=False, R=R_OBLIQUE, p=np.array([0.0, 0.0, 2000.0]), spread=500.0)
    m = e.copy()
    i = int(np.argmin(e[:, 2] - e[:, 3]))
    m[i, 4] = wrap_angle(e[i, 4] + np.pi / 2 + 0.05)  # off the wrap of the tilt residual
    w = np.c_[np.ones((4, 4)), np.full(4, 30.0)]
    model = _Model(K, m, cat.centers, cat.normals / np.linalg.norm(cat.normals, axis=1, keepdims=True), cat.radii, w)
    E, _ = rim_ellipses(K, R_OBLIQUE[None], (-R_OBLIQUE @ [0.0, 0.0, 2000.0])[None], model.c, model.u, model.v, model.r)
    assert model._picked(E)[1][0].tolist() == [k == i for k in range(4)]  # crater i takes its second reading
    _, _, J = model.linearise(R_OBLIQUE[None], np.array([[0.0, 0.0, 2000.0]]))
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-3 if k < 3 else 1e-7
        (Rp, pp), (Rm, pm) = perturbed_poses(R_OBLIQUE, [0.0, 0.0, 2000.0], d), perturbed_poses(R_OBLIQUE, [0.0, 0.0, 2000.0], -d)
        fd = (model.residuals(Rp[None], pp[None])[0] - model.residuals(Rm[None], pm[None])[0])[0] / (2 * d[k])
        assert np.allclose(J[0, :, k], fd, rtol=1e-4, atol=1e-5 * np.abs(fd).max())


def test_estimate_pose_is_deterministic():
    cat, e = scene(4, seed=2)
    m = noisy(e, TABLE1_SIGMA, np.random.default_rng(3))
    a = estimate_pose(m, cat, K, sigma=TABLE1_SIGMA)
    b = estimate_pose(m, cat, K, sigma=TABLE1_SIGMA)
    assert np.array_equal(a.R, b.R) and np.array_equal(a.t, b.t) and a.cost == b.cost


def test_initial_pose_is_used_as_a_start():
    cat, e = scene(5, seed=8, flat=False)
    est = estimate_pose(e, cat, K, initial=(R_TABLE1, -R_TABLE1 @ P_TABLE1))
    assert errors(est)[0] < 1e-5


def test_refine_only_starts_from_the_initial_pose_alone():
    cat, e = scene(5, seed=8, flat=False)
    est = estimate_pose(e, cat, K, initial=(R_TABLE1, -R_TABLE1 @ P_TABLE1), refine_only=True)
    assert errors(est)[0] < 1e-5 and est.method == "mle:initial"
    # From a rough pose (20 m, 0.3 deg off), on noisy data: the same minimum as the full search.
    m = noisy(e, np.full(5, 0.5), np.random.default_rng(2))
    sigma = [0.5, 0.5, 0.5, 0.5, np.inf]
    R0 = Rotation.from_rotvec(np.radians([0.3, -0.2, 0.1])).as_matrix() @ R_TABLE1
    rough = estimate_pose(m, cat, K, sigma=sigma, initial=(R0, -R0 @ (P_TABLE1 + [20.0, -10.0, 15.0])), refine_only=True)
    full = estimate_pose(m, cat, K, sigma=sigma)
    assert np.linalg.norm(rough.position - full.position) < 1e-3 and rough.cost == pytest.approx(full.cost, abs=1e-6)
    with pytest.raises(ValueError, match="initial"):
        estimate_pose(e, cat, K, refine_only=True)


def test_refine_only_runs_the_tilt_free_round_only_where_the_tilts_need_the_grid(monkeypatch):
    import craternav.nav.pose as pose_module

    real = pose_module._levenberg_marquardt
    rounds = []  # max_iter of each Levenberg-Marquardt round: 2 is the tilt-free round 1
    monkeypatch.setattr(pose_module, "_levenberg_marquardt", lambda *a, **k: rounds.append(k["max_iter"]) or real(*a, **k))
    cat, e = scene(6, seed=3)
    R0 = Rotation.from_rotvec(np.radians([0.3, -0.2, 0.1])).as_matrix() @ R_TABLE1
    rough = (R0, -R0 @ (P_TABLE1 + [20.0, -10.0, 15.0]))
    # Tilts ignored: a smooth cost, refined from the rough pose directly. Tilts of 0.002 rad sharpen the camera's
    # tilt far beyond the rest: the grid is needed, centred by round 1. Both reach the full search's minimum.
    for tilt_sigma, tilt_free_rounds in ((np.inf, 0), (0.002, 1)):
        sigma = [0.3, 0.3, 0.3, 0.3, tilt_sigma]
        m = noisy(e, np.array(sigma), np.random.default_rng(3))
        rounds.clear()
        refined = estimate_pose(m, cat, K, sigma=sigma, initial=rough, refine_only=True)
        assert rounds.count(2) == tilt_free_rounds
        full = estimate_pose(m, cat, K, sigma=sigma)
        assert np.linalg.norm(refined.position - full.position) < 1e-3
        assert refined.cost == pytest.approx(full.cost, abs=1e-6)


# ---------------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("solver", ["linear", "pnp", "mle"])
def test_bad_inputs_raise_value_errors(solver):
    cat, e = scene(4, seed=1)
    A, C = ellipse_to_conic(e), cat.plane_conics()
    call = {"linear": solve_linear, "pnp": solve_pnp_centres, "mle": estimate_pose}[solver]
    with pytest.raises(ValueError, match="at least 3"):
        call(A[:2], C[:2], K)
    with pytest.raises(ValueError, match="craters|plane_conics"):
        call(A, C[:3], K)
    bad = A.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        call(bad, C, K)
    hyper = A.copy()
    hyper[2] = np.diag([1.0, -1.0, -1.0])
    with pytest.raises(ValueError, match=r"\[2\].*real ellipse"):
        call(hyper, C, K)
    with pytest.raises(ValueError, match="K"):
        call(A, C, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="K"):
        call(A, C, np.eye(2))
    # Not numbers, or not one regular array: the argument is named, not numpy's conversion.
    with pytest.raises(ValueError, match="^image_conics: expected an array of numbers"):
        call([A[0], A[1][:2], A[2], A[3]], C, K)
    with pytest.raises(ValueError, match="^K: expected a finite, non-singular 3x3 matrix of numbers, got str"):
        call(A, C, "K")
    with pytest.raises(ValueError, match="^(craters|plane_conics): expected"):
        call(A, [["a"] * 3] * 4, K)


def test_conics_and_K_of_any_scale_give_the_same_pose():
    """Each is one up to scale: conics of 1e-110 or 1e110 once underflowed into "not a real ellipse", a K of
    1e103 into an OverflowError."""
    cat, e = scene(4, seed=1)
    A, C = ellipse_to_conic(e), cat.plane_conics()
    ref = solve_linear(A, C, K)
    for scale in (1e-110, 1e110):
        est = solve_linear(A * scale, C / scale, K)
        np.testing.assert_allclose(est.R, ref.R, atol=1e-10)
        np.testing.assert_allclose(est.t, ref.t, rtol=1e-10)
    for est in (solve_linear(A, C, K * 1e103), estimate_pose(A, C, K * 1e103)):
        assert errors(est)[0] < 1e-5


def test_solve_linear_reports_the_first_bad_input():
    cat, e = scene(4, seed=1)
    A, C = ellipse_to_conic(e), cat.plane_conics()
    a, c = A.copy(), C.copy()
    a[3, 0, 1], c[0, 2, 2] = np.nan, np.inf
    with pytest.raises(ValueError, match="^image_conics: expected finite"):
        solve_linear(a, c, K)
    with pytest.raises(ValueError, match="^plane_conics: expected finite"):
        solve_linear(A, c, K)
    a[3], c[0] = np.diag([1.0, -1.0, -1.0]), np.eye(3)  # a hyperbola, an imaginary ellipse
    c[2] = np.diag([1.0, 1e-14, -1.0])  # too thin
    with pytest.raises(ValueError, match=r"^image_conics\[3\]: expected a real ellipse"):
        solve_linear(a, c, K)
    with pytest.raises(ValueError, match=r"^plane_conics\[0\]: expected a real ellipse"):
        solve_linear(A, c, K)
    c[0] = C[0]
    with pytest.raises(ValueError, match=r"^plane_conics\[2\]: expected a real ellipse"):
        solve_linear(A, c, K)


def test_estimate_pose_rejects_bad_sigma_and_craters():
    cat, e = scene(4, seed=1)
    with pytest.raises(ValueError, match="sigma"):
        estimate_pose(e, cat, K, sigma=np.ones(3))
    with pytest.raises(ValueError, match="sigma"):
        estimate_pose(e, cat, K, sigma=-np.ones(5))
    with pytest.raises(ValueError, match="craters"):
        estimate_pose(e, "not craters", K)
    with pytest.raises(ValueError, match="^craters: expected .*, got NoneType"):
        estimate_pose(e, None, K)
    ellipse_rim = ellipse_to_conic(np.c_[cat.centers[:, :2], cat.radii * 1.5, cat.radii, np.zeros(4)])
    with pytest.raises(ValueError, match="circular"):
        estimate_pose(e, ellipse_rim, K)


@pytest.mark.parametrize("solver", [solve_linear, solve_pnp_centres, estimate_pose])
def test_degenerate_geometry_is_reported(solver):
    # Collinear rim centres.
    c = np.c_[np.linspace(1200, 1800, 4), np.linspace(1200, 1800, 4), np.zeros(4)]
    cat = Catalogue(np.arange(4), c, np.tile([0.0, 0.0, 1.0], (4, 1)), np.full(4, 50.0))
    e, _ = cat.project(K, R_TABLE1, -R_TABLE1 @ P_TABLE1)
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        solver(ellipse_to_conic(e), cat.plane_conics(), K)
    # Concentric rims.
    c = np.tile([1300.0, 1300.0, 0.0], (3, 1))
    cat = Catalogue(np.arange(3), c, np.tile([0.0, 0.0, 1.0], (3, 1)), np.array([50.0, 80.0, 120.0]))
    e, _ = cat.project(K, R_TABLE1, -R_TABLE1 @ P_TABLE1)
    with pytest.raises(DegenerateGeometryError, match="concentric"):
        solver(ellipse_to_conic(e), cat.plane_conics(), K)
    assert issubclass(DegenerateGeometryError, ValueError)


def test_edge_on_ellipse_is_reported():
    cat, e = scene(4, seed=1)
    e = e.copy()
    e[0, 3] = e[0, 2] * 0.005
    with pytest.raises(DegenerateGeometryError, match="edge-on"):
        estimate_pose(e, cat, K)


def test_crlb_rejects_unobservable_geometry():
    c = np.tile([1300.0, 1300.0, 0.0], (3, 1)) + np.array([[0.0, 0, 0], [1e-9, 0, 0], [0, 1e-9, 0]])
    with pytest.raises(DegenerateGeometryError, match="Fisher"):
        crlb_covariance(c, np.tile([0.0, 0, 1], (3, 1)), np.full(3, 50.0), K, R_TABLE1, -R_TABLE1 @ P_TABLE1,
                        [1.0, 1.0, 1.0, 1.0, np.inf])
