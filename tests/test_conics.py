"""Conic algebra, rim projection, value types and the catalogue reader (nav.types, nav.conics, nav.catalogue)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from craternav.nav.catalogue import Catalogue, read_catalogue_csv
from craternav.nav.conics import (
    shrunk_shapes,
    conic_to_ellipse,
    ellipse_to_conic,
    is_real_ellipse,
    normalize_conic,
    plane_conics,
    project_circle,
    project_crater_ellipses,
    project_craters,
    congruence_map,
    rim_ellipses,
    rim_plane_bases,
    unit_circle_maps,
)
from craternav.nav.crlb import ellipse_jacobian, perturbed_poses, so3_exp
from craternav.nav.types import Camera, Crater, Ellipse, intrinsic_matrix, wrap_angle

from table1 import K, P_TABLE1, R_TABLE1


ellipses = st.tuples(
    st.floats(-2000, 2000),
    st.floats(-2000, 2000),
    st.floats(1.0, 500.0),
    st.floats(0.05, 0.99),  # b / a, away from a circle so that theta is defined
    st.floats(-math.pi / 2, math.pi / 2, exclude_max=True),
)


def _params(t):
    x, y, a, ratio, theta = t
    return np.array([x, y, a, a * ratio, theta])


def _rtol(e):
    """Float64 precision of a conic's ellipse: the form's value at the centre cancels terms ~ (|c| / b)^2."""
    return 1e-7 + 1e-13 * (1 + np.hypot(e[0], e[1]) / e[3]) ** 2


def _rim_points(center, normal, radius, n=16):
    u, v = rim_plane_bases(np.reshape(normal, (1, 3)))
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)[:, None]
    return center + radius * (np.cos(phi) * u[0] + np.sin(phi) * v[0])


def _project_points(X, R, t):
    x = (K @ (R @ X.T + t[:, None])).T
    return x / x[:, 2:3]


@given(ellipses)
@settings(max_examples=200, deadline=None)
def test_ellipse_conic_round_trip(t):
    e = _params(t)
    back = conic_to_ellipse(ellipse_to_conic(*e))
    assert np.allclose(back[:4], e[:4], rtol=_rtol(e), atol=1e-9 * max(1.0, abs(e[0]), abs(e[1])))
    assert abs(wrap_angle(back[4] - e[4])) < 1e-6
    assert back[2] >= back[3] and -math.pi / 2 <= back[4] < math.pi / 2


@given(ellipses, st.floats(-1e3, 1e3).filter(lambda s: abs(s) > 1e-3))
@settings(max_examples=100, deadline=None)
def test_conic_to_ellipse_is_scale_and_sign_invariant(t, scale):
    e = _params(t)
    A = ellipse_to_conic(*e)
    assert np.allclose(conic_to_ellipse(scale * A)[:4], conic_to_ellipse(A)[:4], rtol=_rtol(e), atol=1e-9 * max(1.0, abs(e[0]), abs(e[1])))
    assert is_real_ellipse(scale * A)


@given(ellipses)
@settings(max_examples=100, deadline=None)
def test_points_of_the_ellipse_lie_on_its_conic(t):
    x, y, a, b, th = _params(t)
    phi = np.linspace(0, 2 * np.pi, 12)
    u = x + a * np.cos(phi) * np.cos(th) - b * np.sin(phi) * np.sin(th)
    v = y + a * np.cos(phi) * np.sin(th) + b * np.sin(phi) * np.cos(th)
    P = np.stack([u, v, np.ones_like(u)])
    A = ellipse_to_conic(x, y, a, b, th)
    q = np.einsum("in,ij,jn->n", P, A, P)
    assert np.allclose(q, 0.0, atol=1e-7 * (1 + (abs(x) + abs(y)) / b) ** 2)
    assert np.einsum("i,ij,j->", [x, y, 1.0], A, [x, y, 1.0]) == pytest.approx(-1.0)


@given(ellipses)
@settings(max_examples=100, deadline=None)
def test_normalize_conic_has_unit_determinant(t):
    A = ellipse_to_conic(*_params(t))
    N = normalize_conic(A)
    e = _params(t)
    # det(A) carries the same cancellation as the form at the centre (a 1 x 0.06 px ellipse 1650 px out: 1.4e-6).
    assert np.linalg.det(N) == pytest.approx(1.0, rel=_rtol(e))
    assert np.allclose(conic_to_ellipse(N)[:4], e[:4], rtol=_rtol(e), atol=1e-9 * max(1.0, abs(e[0]), abs(e[1])))


def test_wrap_angle_keeps_its_half_open_range_at_the_boundary():
    below = np.nextafter(-np.pi / 2, -np.inf)  # its sum with pi/2 is a tiny negative, whose mod rounds to pi
    assert wrap_angle(below) == -np.pi / 2
    w = wrap_angle(np.array([below, np.pi / 2, -np.pi / 2, 0.3, 2.0]))
    np.testing.assert_allclose(w, [-np.pi / 2, -np.pi / 2, -np.pi / 2, 0.3, 2.0 - np.pi])
    assert Ellipse.from_params(0.0, 0.0, 2.0, 1.0, float(wrap_angle(below))).theta == -np.pi / 2


def test_vectorised_conversions_match_scalar_ones():
    rng = np.random.default_rng(0)
    E = np.c_[rng.uniform(0, 1000, (20, 2)), rng.uniform(20, 40, 20), rng.uniform(5, 19, 20), rng.uniform(-1.5, 1.5, 20)]
    A = ellipse_to_conic(E)
    assert A.shape == (20, 3, 3)
    for i in range(20):
        assert np.allclose(A[i], ellipse_to_conic(*E[i]))
    assert np.allclose(conic_to_ellipse(A), E)
    assert is_real_ellipse(A).all()


def test_is_real_ellipse_rejects_other_conics():
    assert is_real_ellipse(np.diag([1.0, 2.0, -1.0]))
    assert not is_real_ellipse(np.diag([1.0, -1.0, -1.0]))  # hyperbola
    assert not is_real_ellipse(np.diag([1.0, 1.0, 1.0]))  # imaginary ellipse
    assert not is_real_ellipse(np.diag([1.0, 1.0, 0.0]))  # a point
    assert not is_real_ellipse(np.array([[0.0, 0, 0], [0, 1, 0], [0, 0, -1]]))  # two lines
    assert not is_real_ellipse(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="conic"):
        conic_to_ellipse(np.diag([1.0, -1.0, -1.0]))
    with pytest.raises(ValueError, match="conic"):
        normalize_conic(np.diag([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="conic"):
        is_real_ellipse(np.eye(2))


def test_ellipse_to_conic_rejects_bad_parameters():
    with pytest.raises(ValueError, match="ellipse"):
        ellipse_to_conic(0, 0, -1, 1, 0)
    with pytest.raises(ValueError, match="ellipse"):
        ellipse_to_conic(np.nan, 0, 2, 1, 0)
    with pytest.raises(ValueError, match="ellipse"):
        ellipse_to_conic(np.zeros((3, 4)))


def test_projected_rim_points_lie_on_the_image_conic():
    rng = np.random.default_rng(1)
    t = -R_TABLE1 @ P_TABLE1
    for _ in range(10):
        c = np.r_[rng.uniform(1000, 2000, 2), rng.uniform(-100, 100)]
        n = np.r_[rng.normal(0, 0.3, 2), 1.0]
        r = rng.uniform(20, 200)
        A = project_circle(c, n, r, K, R_TABLE1, t)
        x = _project_points(_rim_points(c, n / np.linalg.norm(n), r), R_TABLE1, t)
        E = conic_to_ellipse(A)
        q = np.einsum("ni,ij,nj->n", x, ellipse_to_conic(E), x)
        assert np.allclose(q, 0.0, atol=1e-9)


def test_project_craters_is_vectorised_and_matches_the_dual_conic_route():
    rng = np.random.default_rng(2)
    t = -R_TABLE1 @ P_TABLE1
    c = np.c_[rng.uniform(1000, 2000, (7, 2)), rng.uniform(-50, 50, 7)]
    n = np.c_[rng.normal(0, 0.2, (7, 2)), np.ones(7)]
    r = rng.uniform(20, 150, 7)
    A = project_craters(c, n, r, K, R_TABLE1, t)
    for i in range(7):
        assert np.allclose(conic_to_ellipse(A[i]), conic_to_ellipse(project_circle(c[i], n[i], r[i], K, R_TABLE1, t)))
    E, ok = project_crater_ellipses(c, n, r, K, R_TABLE1, t)
    u, v = rim_plane_bases(n)
    E2, ok2 = rim_ellipses(K, R_TABLE1, t, c, u, v, r)
    assert ok.all() and ok2.all()
    assert np.allclose(E, E2, atol=1e-9)
    # A flat rim's plane conic is the circle in world (x, y).
    assert np.allclose(conic_to_ellipse(plane_conics(c[:1], r[:1])[0])[:3], [c[0, 0], c[0, 1], r[0]])


def test_small_rims_project_to_full_precision():
    """A rim of a pixel or less, level and seen straight down, is a circle of f r / z; seen obliquely, the dual
    conic route gives its ellipse. The dual's cofactors cancel for such rims (1.5e-5 of a 1 px rim's size, up to
    0.7 at 60 deg): the conic is formed from H's."""
    f = K[0, 0]
    R = np.diag([1.0, -1.0, -1.0])
    t = -R @ np.array([0.0, 0.0, 1000.0])
    c = np.array([[300.0, -300.0, 0.0], [-200.0, 100.0, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (2, 1))
    E, ok = project_crater_ellipses(c, n, np.array([1.0, 0.3]), K, R, t)
    assert ok.all()
    np.testing.assert_allclose(E[:, 2:4], f * np.array([[1.0, 1.0], [0.3, 0.3]]) / 1000.0, rtol=1e-9)
    rng = np.random.default_rng(0)
    z = np.array([np.sin(np.radians(60)), 0.0, -np.cos(np.radians(60))])  # the optical axis, 60 deg off nadir
    x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    t = -R @ np.array([0.0, 0.0, 1000.0])
    c = np.c_[rng.uniform(-300, 300, (500, 2)) + [1732.0, 0.0], np.zeros(500)]
    n = np.c_[rng.normal(0, 0.2, (500, 2)), np.ones(500)]
    r = rng.uniform(0.2, 3.0, 500)
    E, ok = project_crater_ellipses(c, n, r, K, R, t)
    u, v = rim_plane_bases(n)
    E2, ok2 = rim_ellipses(K, R, t, c, u, v, r)
    assert ok.all() and ok2.all()
    seen = E2[:, 3] / E2[:, 2] > 0.05  # not nearly edge-on, where neither route keeps the narrow axis
    assert seen.sum() > 450
    np.testing.assert_allclose(E[seen, :4], E2[seen, :4], rtol=1e-6)


def test_validity_mask_flags_rims_behind_or_through_the_camera():
    R, t = np.eye(3), np.zeros(3)  # camera at the origin looking along +z
    c = np.array([[0.0, 0.0, 100.0], [0.0, 0.0, -100.0], [0.0, 0.0, 1.0]])
    n = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    r = np.array([10.0, 10.0, 5.0])  # in front; behind; straddling the camera's principal plane
    E, ok = project_crater_ellipses(c, n, r, K, R, t)
    assert ok.tolist() == [True, False, False]
    assert np.all(np.isnan(E[1])) and np.allclose(E[0, :2], K[:2, 2])


def test_analytic_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    c = np.c_[rng.uniform(1000, 2000, (6, 2)), rng.uniform(-50, 50, 6)]
    n = np.c_[rng.normal(0, 0.2, (6, 2)), np.ones(6)]
    r = rng.uniform(30, 200, 6)
    u, v = rim_plane_bases(n)
    E, J, ok = ellipse_jacobian(K, R_TABLE1, P_TABLE1, c, u, v, r)
    assert ok.all()
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-3 if k < 3 else 1e-7
        Rp, pp = perturbed_poses(R_TABLE1, P_TABLE1, d)
        Rm, pm = perturbed_poses(R_TABLE1, P_TABLE1, -d)
        Ep, _ = rim_ellipses(K, Rp, -Rp @ pp, c, u, v, r)
        Em, _ = rim_ellipses(K, Rm, -Rm @ pm, c, u, v, r)
        diff = Ep - Em
        diff[:, 4] = wrap_angle(diff[:, 4])
        assert np.allclose(J[..., k], diff / (2 * d[k]), rtol=1e-4, atol=1e-4 * np.abs(J[..., k]).max())


def test_so3_exp_matches_scipy_at_every_scale():
    rng = np.random.default_rng(4)
    w = rng.normal(size=(200, 3)) * np.logspace(-12, 0.5, 200)[:, None]  # through the Taylor branch
    assert np.allclose(so3_exp(w), Rotation.from_rotvec(w).as_matrix(), rtol=0, atol=1e-15)
    assert np.array_equal(so3_exp(np.zeros(3)), np.eye(3))
    assert so3_exp(w.reshape(10, 20, 3)).shape == (10, 20, 3, 3)


def test_congruence_map_is_K_D_K_transpose():
    rng = np.random.default_rng(6)
    D = rng.normal(size=(3, 3))
    D = D + D.T
    six = lambda M: M[[0, 0, 1, 0, 1, 2], [0, 1, 1, 2, 2, 2]]  # noqa: E731
    Kg = K + np.array([[0.0, 2.5, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # with skew
    assert np.allclose(congruence_map(Kg) @ six(D), six(Kg @ D @ Kg.T))


def test_value_types_validate_and_canonicalise():
    e = Ellipse.from_params(10, 20, 3, 5, 0.2)
    assert (e.a, e.b) == (5, 3) and e.theta == pytest.approx(0.2 + math.pi / 2 - math.pi)
    assert np.allclose(e.as_array(), [10, 20, 5, 3, e.theta])
    assert np.allclose(e.conic(), ellipse_to_conic(*e.as_array()))
    with pytest.raises(ValueError, match="a, b"):
        Ellipse(0, 0, 1, 2, 0)
    with pytest.raises(ValueError, match="theta"):
        Ellipse(0, 0, 2, 1, 2.0)
    with pytest.raises(ValueError, match="x"):
        Ellipse(float("nan"), 0, 2, 1, 0)
    cam = Camera.table1()
    assert cam.K[0, 0] == pytest.approx(1236.1, abs=0.05) and np.allclose(cam.K[:2, 2], 511.5)
    assert (cam.width, cam.height) == (1024, 1024)
    with pytest.raises(ValueError, match="K"):
        Camera(np.zeros((3, 3)), 10, 10)
    cr = Crater(1, [0, 0, 0], [0, 0, 2], 5)
    assert np.allclose(cr.normal, [0, 0, 1])
    with pytest.raises(ValueError, match="radius"):
        Crater(1, [0, 0, 0], [0, 0, 1], 0)
    with pytest.raises(ValueError, match="normal"):
        Crater(1, [0, 0, 0], [0, 0, 0], 1)


def test_intrinsic_matrix_is_scaled_and_bad_ones_are_named():
    # One check serves the camera, the pose solvers, identification and the projections.
    M = intrinsic_matrix((2.5 * K).tolist())
    np.testing.assert_allclose(M, K / K[2, 2])
    assert M[2, 2] == 1.0
    with pytest.raises(ValueError, match=r"^K: expected a finite, non-singular 3x3 matrix, got shape \(2, 2\)$"):
        intrinsic_matrix(np.eye(2))
    with pytest.raises(ValueError, match="^K: .*got NaN or inf$"):
        intrinsic_matrix(np.where(np.eye(3) > 0, np.nan, 0.0))
    singular = K.copy()
    singular[1] = singular[0]
    with pytest.raises(ValueError, match="^K: .*got a singular one$"):
        intrinsic_matrix(singular)
    with pytest.raises(ValueError, match="^K: .*got a singular one$"):
        intrinsic_matrix(np.diag([1.0, 1.0, 0.0]))
    with pytest.raises(ValueError, match="^K: expected a finite, non-singular 3x3 matrix of numbers, got dict$"):
        intrinsic_matrix({"f": 1})



def test_shrunk_shapes_draw_shapes_to_their_median_and_keep_centres_and_sizes():
    rng = np.random.default_rng(3)
    n = 40
    e = np.column_stack([rng.uniform(0, 500, (n, 2)), rng.uniform(10, 30, n), np.zeros(n), rng.uniform(-1.5, 1.5, n)])
    e[:, 3] = e[:, 2] * rng.uniform(0.6, 0.99, n)
    same = shrunk_shapes(e, 1.0)
    np.testing.assert_allclose(same[:, :4], e[:, :4], rtol=1e-12)
    np.testing.assert_allclose(np.cos(2 * (same[:, 4] - e[:, 4])), 1.0, atol=1e-12)
    for w in (0.0, 0.3):
        out = shrunk_shapes(e, w)
        np.testing.assert_array_equal(out[:, :2], e[:, :2])
        np.testing.assert_allclose(out[:, 2] * out[:, 3], e[:, 2] * e[:, 3], rtol=1e-12)
        assert np.all(out[:, 2] >= out[:, 3]) and np.all((out[:, 4] >= -np.pi / 2) & (out[:, 4] < np.pi / 2))
    # Weight 0: every ellipse takes one shape (the median), and that shape is one of a near-circular set's.
    flat = shrunk_shapes(e, 0.0)
    ratio = flat[:, 2] / flat[:, 3]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-12)
    assert 1.0 < ratio[0] < 1 / 0.6
    # A set that already shares one shape keeps it, whatever the weight.
    one = e.copy()
    one[:, 3], one[:, 4] = 0.8 * one[:, 2], 0.4
    np.testing.assert_allclose(shrunk_shapes(one, 0.3), one, rtol=1e-12, atol=1e-12)
    assert shrunk_shapes(np.zeros((0, 5)), 0.3).shape == (0, 5)


def test_shrunk_shapes_use_the_median_not_the_mean():
    """Axis ratios 1.1, 1.2 and 3 at one tilt: the median log-ratio is log 1.2 (the mean would give (1.1 1.2 3)^(1/3),
    about 1.58), so one badly measured shape does not set everyone's."""
    e = np.array([[0.0, 0.0, 11.0, 10.0, 0.2], [50.0, 0.0, 12.0, 10.0, 0.2], [0.0, 80.0, 30.0, 10.0, 0.2]])
    out = shrunk_shapes(e, 0.0)
    np.testing.assert_allclose(out[:, 2] / out[:, 3], 1.2, rtol=1e-12)
    np.testing.assert_allclose(out[:, 4], 0.2, atol=1e-12)
    np.testing.assert_allclose(out[:, 2] * out[:, 3], e[:, 2] * e[:, 3], rtol=1e-12)
    # Halfway: each log-ratio halves its distance to the median's.
    half = shrunk_shapes(e, 0.5)
    expected = 0.5 * (np.log([1.1, 1.2, 3.0]) + np.log(1.2))
    np.testing.assert_allclose(np.log(half[:, 2] / half[:, 3]), expected, rtol=1e-12)


def test_read_catalogue_csv(tmp_path):
    path = tmp_path / "craters.csv"
    path.write_text("id,x,y,z,diameter,nx,ny,nz,depth\n7,1,2,3,40,0,0,2,8\n9,-5,6,0,10,0.1,0,1,2\n")
    cat = read_catalogue_csv(path)
    assert cat.ids.tolist() == [7, 9] and len(cat) == 2
    assert np.allclose(cat.radii, [20, 5]) and np.allclose(cat.centers[0], [1, 2, 3])
    assert np.allclose(np.linalg.norm(cat.normals, axis=1), 1.0)
    craters = cat.craters()
    assert craters[1].id == 9 and craters[1].radius == 5
    assert np.allclose(Catalogue.from_craters(craters).centers, cat.centers)
    assert cat.subset([1]).ids.tolist() == [9]
    path.write_text("id,x,y,z,diameter,nx,ny,nz\nA1,1,2,3,40,0,0,1\n")
    assert read_catalogue_csv(path).ids.tolist() == ["A1"]


@pytest.mark.parametrize(
    "text, match",
    [
        ("id,x,y,diameter,nx,ny,nz\n1,0,0,1,0,0,1\n", "missing z"),
        ("id,x,y,z,diameter,nx,ny,nz\n1,0,0,0,abc,0,0,1\n", "row 2, column diameter"),
        ("id,x,y,z,diameter,nx,ny,nz\n1,0,0,0,-4,0,0,1\n", r"row 2, column diameter: expected a finite number > 0, got .-4."),
        ("id,x,y,z,diameter,nx,ny,nz\n1,0,0,0,4,0,0,0\n", "normals"),
        ("id,x,y,z,diameter,nx,ny,nz\n1,0,0,nan,4,0,0,1\n", r"row 2, column z: expected a finite number"),
        ("id,x,y,z,diameter,nx,ny,nz\n1,0,0,0,4,0,0,1\n1,5,0,0,4,0,0,1\n", "duplicates"),
    ],
)
def test_read_catalogue_csv_errors_name_the_file(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as info:
        read_catalogue_csv(path)
    assert str(path) in str(info.value)


def test_rims_behind_the_camera_are_not_valid():
    """rim_ellipses' ok: the whole rim in front of the camera. A rim straight behind it projects to a real ellipse
    of the same conic as the one in front (a conic has no sign), and must still be refused."""
    R, t = np.eye(3), np.zeros(3)  # camera at the origin looking along +z
    c = np.array([[0.0, 0.0, 100.0], [0.0, 0.0, -100.0]])
    n = np.tile([0.0, 0.0, 1.0], (2, 1))
    u, v = rim_plane_bases(n)
    E, ok = rim_ellipses(K, R, t, c, u, v, np.array([10.0, 10.0]))
    assert ok.tolist() == [True, False]
    np.testing.assert_allclose(E[1], E[0], atol=1e-9)  # the same image ellipse: only the depth tells them apart
    _, J, ok_j = ellipse_jacobian(K, R, np.zeros(3), c, u, v, np.array([10.0, 10.0]))
    assert ok_j.tolist() == [True, False]


def test_unit_circle_maps_put_the_unit_circle_on_each_ellipse():
    e = np.array([[10.0, -4.0, 7.0, 3.0, 0.6], [0.0, 2.0, 5.0, 5.0, -1.2], [3.0, 3.0, 9.0, 1.5, -1.5]])
    phi = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    pts = e[:, :2, None] + unit_circle_maps(e) @ np.stack([np.cos(phi), np.sin(phi)])
    for A, p in zip(ellipse_to_conic(*e.T), pts):
        h = np.vstack([p, np.ones(len(phi))])
        np.testing.assert_allclose(np.einsum("in,ij,jn->n", h, A, h), 0, atol=1e-9)
    # The first axis is the semi-major one, along theta.
    np.testing.assert_allclose(unit_circle_maps(e)[0] @ [1, 0], 7.0 * np.array([np.cos(0.6), np.sin(0.6)]))
