"""Crater identification: lost in space, with a prior, under noise and false detections; never a wrong pose."""

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from craternav.nav.catalogue import Catalogue
from craternav.nav.conics import ellipse_to_conic, shrunk_shapes
from craternav.nav.crlb import rotation_angle
from craternav.nav.detections import Detections
from craternav.nav.identify import (
    CatalogueIndex,
    IdentifyParams,
    PosePrior,
    ellipse_chi2,
    gaussian_angle_distance,
    identify,
    tracking_prior,
)
from craternav.nav.invariants import triad_descriptors
from craternav.nav.pose import PoseEstimate
from craternav.nav.synthetic import nadir_pose, synthetic_catalogue, synthetic_detections

K = np.array([[1236.1, 0, 511.5], [0, 1236.1, 511.5], [0, 0, 1]])


@pytest.fixture(scope="module")
def index():
    return CatalogueIndex(synthetic_catalogue(3000, half_extent_m=16_000.0, seed=11))


def _views(n, seed, alt=(4000.0, 12000.0)):
    rng = np.random.default_rng(seed)
    for k in range(n):
        a = rng.uniform(*alt)
        R, _ = nadir_pose(a, rng.uniform(0, 25), rng.uniform(-180, 180))
        pos = np.r_[rng.uniform(-11_000, 11_000, 2), a]
        yield k, R, -R @ pos, pos


def _is_wrong(res, R, pos):
    err = np.linalg.norm(res.pose.position - pos)
    return err > 0.02 * pos[2] or np.degrees(rotation_angle(res.pose.R, R)) > 1.0


def test_lost_in_space_identifies_noisy_frames(index):
    eligible = correct = 0
    for k, R, t, pos in _views(20, seed=1):
        det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, seed=k)
        if len(det) < 6:
            continue
        eligible += 1
        res = identify(det, index, K, seed=k)
        if res.ok:
            assert not _is_wrong(res, R, pos)
            right = np.mean(truth[res.detection_index] == res.catalogue_index)
            correct += right >= 0.95 and len(res.detection_index) >= 0.8 * len(det)
    assert eligible >= 15
    assert correct >= 0.95 * eligible



def test_shrunk_shapes_bring_the_right_triads_descriptors_within_reach(index):
    """A detector measures each rim's axes far less well than its centre (~10 % each). With the axes of
    synthetic detections off by 15 %, a third of the right triads' descriptors lie within the k-d tree's
    distance of their catalogue triads; with the shapes drawn towards the frame's median, as identify
    forms its descriptors, more than half."""
    weight, reach = IdentifyParams().descriptor_shape_weight, IdentifyParams().max_descriptor_distance
    for k, R, t, pos in _views(3, seed=4):
        det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, seed=k)
        e = det.ellipses.copy()
        e[:, 2:4] *= np.exp(np.random.default_rng(k).normal(0, 0.15, (len(e), 2)))
        row = {int(c): i for i, c in enumerate(truth) if c >= 0}
        seen = np.array([all(int(c) in row for c in tri) for tri in index.triads])
        image_triads = np.array([[row[int(c)] for c in tri] for tri in index.triads[seen]])
        within = {}
        for w in (1.0, weight):
            d = triad_descriptors(ellipse_to_conic(shrunk_shapes(e, w)), image_triads) - index.descriptors[seen]
            within[w] = np.mean(np.linalg.norm(d, axis=1) <= reach)
        assert len(image_triads) > 500
        assert within[1.0] < 0.45 and within[weight] > 0.5 and within[weight] > within[1.0] + 0.15, within

def test_no_wrong_pose_with_thirty_percent_false_detections(index):
    accepted = 0
    for k, R, t, pos in _views(30, seed=2):
        det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, false_fraction=0.3, seed=100 + k)
        res = identify(det, index, K, seed=k)
        if res.ok:
            accepted += 1
            assert not _is_wrong(res, R, pos)
            # Every false detection that was matched sits on a real rim within its gate (indistinguishable).
            assert np.mean(truth[res.detection_index] == res.catalogue_index) >= 0.9
    assert accepted >= 0.8 * 30


def test_random_ellipses_never_give_a_pose(index):
    rng = np.random.default_rng(5)
    for k in range(15):
        n = int(rng.integers(6, 40))
        a = rng.uniform(10, 60, n)
        e = np.c_[rng.uniform(0, 1023, (n, 2)), a, a * rng.uniform(0.7, 1.0, n), rng.uniform(-1.5, 1.5, n)]
        det = Detections(e, np.full((n, 5), 0.5), np.ones(n))
        res = identify(det, index, K, seed=k)
        assert res.pose is None and res.status in ("no_hypothesis", "verification_failed")
        assert len(res.detection_index) == 0 and res.reason


def test_prior_mode_assigns_with_an_uncertain_prior(index):
    rng = np.random.default_rng(7)
    for k, R, t, pos in _views(6, seed=3):
        det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, false_fraction=0.2, seed=k)
        cov = np.diag([40.0**2] * 3 + [np.radians(0.3) ** 2] * 3)
        dp = rng.multivariate_normal(np.zeros(6), cov)
        w = dp[3:]
        th = np.linalg.norm(w)
        Wx = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / max(th, 1e-12)
        R0 = (np.eye(3) + np.sin(th) * Wx + (1 - np.cos(th)) * Wx @ Wx) @ R
        p0 = pos + dp[:3]
        prior = PoseEstimate(R=R0, t=-R0 @ p0, covariance=cov)
        res = identify(det, index, K, prior=prior, fallback_lost_in_space=False)
        assert res.ok and res.mode == "prior", res.reason
        assert not _is_wrong(res, R, pos)
        assert np.mean(truth[res.detection_index] == res.catalogue_index) >= 0.95


def test_prior_distance_is_the_mahalanobis_distance_of_the_pose_increment():
    from craternav.nav.crlb import perturbed_poses
    from craternav.nav.identify import prior_distance

    R, _ = nadir_pose(5000.0, 10.0, 30.0)
    p = np.array([100.0, -200.0, 5000.0])
    delta = np.r_[30.0, -10.0, 5.0, np.radians([0.2, -0.1, 0.3])]
    R1, p1 = perturbed_poses(R, p, delta)
    P, C = np.diag([40.0**2] * 3 + [np.radians(0.5) ** 2] * 3), np.diag([5.0**2] * 3 + [np.radians(0.05) ** 2] * 3)
    d2 = prior_distance(PoseEstimate(R=R1, t=-R1 @ p1, covariance=C), (R, -R @ p, P))
    assert np.isclose(d2, delta @ np.linalg.solve(P + C, delta), rtol=1e-6)
    as_prior = PosePrior(R_cw=R, t_cw=-R @ p, covariance=P)
    assert prior_distance(PoseEstimate(R=R1, t=-R1 @ p1, covariance=C), as_prior) == d2
    assert prior_distance(PoseEstimate(R=R, t=-R @ p, covariance=C), (R, -R @ p, P)) < 1e-18
    # A difference where the covariances leave no variance is infinitely far (the pseudo-inverse ignored it).
    position_only = np.diag([40.0**2] * 3 + [0.0] * 3)
    assert prior_distance(PoseEstimate(R=R1, t=-R1 @ p1), (R, -R @ p, position_only)) == np.inf
    assert prior_distance(PoseEstimate(R=R, t=-R @ p1), (R, -R @ p, position_only)) < np.inf


def test_a_pose_outside_its_prior_is_refused(index):
    """A prior moved sideways by 180 m and turned to look at the same ground predicts the rims nearly where they
    are, so the right pairs pass its gate, and the pose they give is the true one: six sigmas from that prior. A
    navigation filter must hear that its prior is wrong, not get a pose that it cannot have predicted."""
    _, R, t, pos = next(_views(1, seed=3))
    det, _ = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, seed=1)
    axis = R.T @ [0.0, 0.0, 1.0]
    ground = pos - axis * pos[2] / axis[2]
    p0 = pos + [180.0, 0.0, 0.0]
    turn = Rotation.align_vectors([(ground - p0) / np.linalg.norm(ground - p0)], [axis])[0].as_matrix()
    R0 = R @ turn.T
    sigmas = dict(position_sigma_m=30.0, attitude_sigma_rad=np.radians(0.3))
    res = identify(det, index, K, prior=PosePrior(R_cw=R0, t_cw=-R0 @ p0, **sigmas), fallback_lost_in_space=False)
    assert res.pose is None and "outside its prior" in res.reason, res.reason
    res = identify(det, index, K, prior=PosePrior(R_cw=R, t_cw=t, **sigmas), fallback_lost_in_space=False)
    assert res.ok and res.mode == "prior" and not _is_wrong(res, R, pos)


def test_a_wrong_prior_fails_cleanly_or_falls_back(index):
    _, R, t, pos = next(_views(1, seed=4))
    det, _ = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, seed=0)
    far = pos + [3000.0, -2500.0, 0.0]
    prior = (R, -R @ far, np.diag([20.0**2] * 3 + [np.radians(0.1) ** 2] * 3))
    res = identify(det, index, K, prior=prior, fallback_lost_in_space=False)
    assert res.pose is None and res.mode == "prior" and res.status != "ok"
    res = identify(det, index, K, prior=prior)
    assert res.ok and res.mode == "lost_in_space" and not _is_wrong(res, R, pos)


def test_prior_mode_grows_matches_that_agree_on_a_pose_off_along_the_trade(index):
    """Matches in one corner can agree on a pose off along the trade of position against attitude that they
    barely tell apart: here the corner's 12 rims are drawn as seen from 2.5 % of the altitude sideways, turned
    to look at the same ground. Verified alone, they give that pose; prior mode grows the matches from it
    across the frame, and the pose they then give is the true one, to well within that offset. (The limits on
    the pose's sigmas are widened, so that the corner alone passes them.)"""
    import craternav.nav.identify as identify_module

    params = IdentifyParams(max_position_sigma_frac=0.05, max_attitude_sigma_deg=2.0)
    for k, R, t, pos in _views(3, seed=5):
        det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.3, seed=k)
        corner = np.argsort(np.hypot(*det.ellipses[:, :2].T))[:12]
        ground = index.catalogue.centers[truth[corner]].mean(axis=0)
        p_off = pos + [0.025 * pos[2], 0.0, 0.0]
        turn = Rotation.align_vectors([ground - pos], [ground - p_off])[0].as_matrix()
        R_off = R @ turn
        e = det.ellipses.copy()
        e[corner], _ = index.catalogue.subset(truth[corner]).project(K, R_off, -R_off @ p_off)
        e[corner, :2] += np.random.default_rng(k).normal(0.0, 0.3, (12, 2))
        det = Detections(e, det.sigma, det.score)
        sig = identify_module._effective_sigma(det, params.sigma_floor_px)
        prior = PosePrior(R_cw=R, t_cw=t, position_sigma_m=0.05 * pos[2], attitude_sigma_rad=np.radians(2.0))
        res = identify_module._verified_prior(det, sig, index, K, corner, truth[corner], (R, t), params, None, prior)
        assert res.ok, res.reason
        assert len(res.detection_index) >= 0.95 * len(det)
        assert np.linalg.norm(res.pose.position - pos) < 0.5 * np.linalg.norm(p_off - pos)


def test_a_loose_prior_that_scales_and_rolls_the_image_still_finds_the_pose(index):
    """A prior off by 8 % of the altitude and 1.5 deg scales the predicted rims by up to a tenth and rolls them
    about the image: they no longer share one image offset. The matches that share one similarity (and its scale,
    in their rims' sizes) are posed from their centres and grown. Lost-in-space fallback off, 30 % false
    detections: 22 of these 24 frames get their pose, where one common offset and RANSAC's pose alone gave 11."""
    right = wrong = 0
    for k, R, t, pos in _views(24, seed=9, alt=(1500.0, 6000.0)):
        det, _ = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, false_fraction=0.3, seed=k)
        rng = np.random.default_rng(k)
        sp, sa = 0.08 * pos[2], np.radians(1.5)
        R_p = Rotation.from_rotvec(rng.normal(0.0, sa, 3)).as_matrix() @ R
        p_p = pos + rng.normal(0.0, sp, 3)
        res = identify(det, index, K, prior=PosePrior(R_cw=R_p, t_cw=-R_p @ p_p, position_sigma_m=sp,
                                                       attitude_sigma_rad=sa), fallback_lost_in_space=False)
        right += res.ok and not _is_wrong(res, R, pos)
        wrong += res.ok and _is_wrong(res, R, pos)
    assert wrong == 0
    assert right >= 20


def test_common_motion_keeps_the_pairs_one_image_motion_carries():
    """Right pairs moved by one image motion (0.5 px noise), their rims scaled by its scale, are kept, and only
    they: not the same rims gated with other detections, nor stray pairs, nor impostors where a right pair's
    detection would be but of a size half again as large. The motion may be a shift, a similarity, or an affine
    map that a similarity fits only near the image's centre (a tilted camera's; 30 px apart at the corners)."""
    import craternav.nav.identify as identify_module

    rng = np.random.default_rng(4)
    n = 40
    src = rng.uniform(0, 1024, n) + 1j * rng.uniform(0, 1024, n)
    motions = (lambda w: w + 60 + 15j, lambda w: 1.1 * np.exp(0.1j) * (w - 512 - 512j) + 542 + 487j,
               lambda w: 1.05 * (w - 512 - 512j) + 0.04 * np.conj(w - 512 - 512j) + 512 + 512j)
    for move, scale in zip(motions, (1.0, 1.1, 1.05)):
        dst = move(src) + rng.normal(0, 0.5, n) + 1j * rng.normal(0, 0.5, n)
        other = (np.arange(n) + 1 + rng.integers(0, n - 1, n)) % n  # never the pair's own detection
        stray = rng.integers(0, n, (2, 60))
        stray[1] = np.where(stray[0] == stray[1], (stray[1] + 1) % n, stray[1])
        di = np.r_[np.arange(n), other, stray[0], np.arange(n) + n]
        cj = np.r_[np.arange(n), np.arange(n), stray[1], np.arange(n)]
        pair_dst = np.r_[dst, dst[other], dst[stray[0]] + rng.uniform(-80, 80, 60) + 1j * rng.uniform(-80, 80, 60),
                         dst]
        log_size = np.log(scale) + np.r_[rng.normal(0, 0.03, n), rng.uniform(-0.3, 0.3, n + 60),
                                         np.full(n, np.log(1.5))]
        kept = identify_module._common_motion(src[cj], pair_dst, log_size, di, cj, np.full(len(di), 8.0))
        right = np.arange(len(di)) < n
        assert np.array_equal(kept[:n], np.ones(n, bool))
        assert not np.any(kept[-n:])  # the impostors
        off = np.abs(pair_dst - move(src[cj])) > 8.0
        assert not np.any(kept & off) and np.sum(kept & ~right) <= 2  # a stray may land near a right place


def test_robust_centre_pose_holds_against_wrong_matches_in_a_nadir_view():
    """A near-nadir view of a flat site from 3000 m: its 16 right matches and 4 wrong ones (detections matched
    again, to craters out of view). RANSAC keeps the right ones and poses the camera from them as least squares
    does from the right ones alone; the least-squares pose of all 20 is dragged off. (With SQPnP's minimal
    samples, OpenCV 5.1's RANSAC found no consensus here at all.)"""
    import craternav.nav.identify as identify_module

    cat = synthetic_catalogue(3000, half_extent_m=12_000.0, seed=1)
    rng = np.random.default_rng(7)
    R, _ = nadir_pose(3000.0, rng.uniform(0, 10), rng.uniform(-180, 180))
    pos = np.r_[rng.uniform(-5000, 5000, 2), 3000.0]
    det, truth = synthetic_detections(cat, K, R, -R @ pos, sigma_px=0.5, false_fraction=0.3, seed=7)
    right = np.flatnonzero(truth >= 0)
    assert len(right) == 16
    d_idx = np.r_[right, right[:4]]
    c_idx = np.r_[truth[right], np.setdiff1d(np.arange(len(cat)), truth)[[10, 500, 1000, 2000]]]
    R_r, t_r = identify_module._robust_centre_pose(det, cat, K, d_idx, c_idx, 4.0)
    clean = identify_module._centre_pose(det, cat, K, right, truth[right], 4.0)
    assert np.allclose(-R_r.T @ t_r, -clean[0].T @ clean[1], atol=1e-6)
    assert np.linalg.norm(-R_r.T @ t_r - pos) < 0.005 * pos[2]
    dragged = identify_module.solve_pnp_centres(det.ellipses[d_idx], cat.subset(c_idx), K)
    assert np.linalg.norm(dragged.position - pos) > 5 * np.linalg.norm(-R_r.T @ t_r - pos)


def test_a_failed_lost_in_space_search_is_repeated_with_wider_triads(index):
    """Which detections form triads decides whether a right triad is among them. With one neighbour each, a
    detection forms no triad at all: the frame gets its pose only from the second search, of 8 neighbours."""
    _, R, t, pos = next(_views(1, seed=6))
    det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, seed=3)
    alone = identify(det, index, K, triad_neighbours=1, retry_triad_neighbours=0)
    assert alone.status == "no_hypothesis" and alone.reason == "no non-collinear detection triads"
    res = identify(det, index, K, triad_neighbours=1)
    assert res.ok and not _is_wrong(res, R, pos), res.reason
    assert np.mean(truth[res.detection_index] == res.catalogue_index) >= 0.95
    e = np.random.default_rng(2).uniform([0, 0, 15, 10, -1.5], [1023, 1023, 50, 15, 1.5], (30, 5))
    res = identify(Detections(e, np.full((30, 5), 0.5), np.ones(30)), index, K)
    assert res.pose is None and "; with triads of 8 neighbours: " in res.reason, res.reason


def test_the_second_search_grows_only_hypotheses_the_first_did_not(index, monkeypatch):
    """The wider triads include the first search's: a frame that fails both (no hypothesis explains every
    detection, 20 of them false) has 2 x max_hypotheses distinct triad hypotheses grown, none twice."""
    import craternav.nav.identify as identify_module

    _, R, t, pos = next(_views(1, seed=6))
    det, _ = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, seed=3)
    fake = np.random.default_rng(0).uniform([0, 0, 8, 6, -1.5], [1023, 1023, 40, 8, 1.5], (20, 5))
    det = Detections(np.vstack([det.ellipses, fake]), np.vstack([det.sigma, np.full((20, 5), 0.5)]),
                     np.ones(len(det) + 20))
    grown, solve = [], identify_module.solve_pnp_centres

    def spy(ellipses, craters, K_):
        if len(ellipses) == 3:  # a triad hypothesis, not a refit of a grown set
            grown.append((tuple(ellipses[:, 0]), tuple(craters.ids)))
        return solve(ellipses, craters, K_)

    monkeypatch.setattr(identify_module, "solve_pnp_centres", spy)
    res = identify(det, index, K, min_matches=len(det), max_hypotheses=20)
    assert res.pose is None and "; with triads of 8 neighbours: " in res.reason, res.reason
    assert len(grown) == 40 and len(set(grown)) == 40


def test_detections_below_min_score_still_count_as_detected_large_rims(index):
    """``min_score`` keeps doubtful detections out of matching. Where the doubtful ones are most of the large
    rims, the guard against a pose whose large rims go undetected must still see them: the right pose is
    refused from the confident detections alone and accepted with the doubtful ones given as well."""
    refused_alone = 0
    for k, R, t, pos in _views(6, seed=1):
        det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, seed=k)
        doubt = (det.ellipses[:, 2] >= np.median(det.ellipses[:, 2])) & (np.arange(len(det)) % 4 != 0)
        det = Detections(det.ellipses, det.sigma, np.where(doubt, 0.5, 1.0))
        alone = identify(det.subset(np.flatnonzero(~doubt)), index, K, seed=k)
        refused_alone += not alone.ok and "large rims predicted in view are detected" in alone.reason
        res = identify(det, index, K, seed=k, min_score=0.98)
        assert res.ok and not _is_wrong(res, R, pos), res.reason
        assert not doubt[res.detection_index].any()
        assert np.mean(truth[res.detection_index] == res.catalogue_index) >= 0.95
    assert refused_alone >= 3


def test_too_few_detections(index):
    det = Detections(np.array([[100.0, 100, 20, 18, 0], [300, 300, 25, 24, 0], [500, 200, 30, 29, 0]]),
                     np.full((3, 5), 0.5), np.ones(3))
    res = identify(det, index, K)
    assert res.status == "too_few_detections" and res.pose is None
    res = identify(Detections.empty(), index, K)
    assert res.status == "too_few_detections"
    # With a prior too (a frame of a sequence that shows no crater), and still a bad prior is named.
    _, R, t, _ = next(_views(1, seed=2))
    prior = PosePrior(R_cw=R, t_cw=t, position_sigma_m=50.0, attitude_sigma_rad=0.01)
    for d in (Detections.empty(), det.subset([0])):
        res = identify(d, index, K, prior=prior)
        assert res.status == "too_few_detections" and res.pose is None and res.mode == "prior", res.reason
    with pytest.raises(ValueError, match="^prior: "):
        identify(Detections.empty(), index, K, prior=(R, t))


def test_catalogue_without_triads_gives_no_hypothesis():
    line = Catalogue(np.arange(3), np.array([[0.0, 0, 0], [500, 0, 0], [1000, 0, 0]]), np.tile([0, 0, 1.0], (3, 1)),
                     np.array([10.0, 30.0, 100.0]))
    index = CatalogueIndex(line)
    assert len(index) == 0
    det = Detections(np.array([[100.0, 100, 20, 18, 0], [300, 120, 25, 20, 0.3], [200, 400, 30, 28, 1.0],
                               [600, 600, 22, 20, 0], [800, 300, 40, 35, 0.2], [500, 900, 26, 25, 0]]),
                     np.full((6, 5), 0.5), np.ones(6))
    res = identify(det, index, K)
    assert res.status == "no_hypothesis" and res.reason == "the catalogue has no non-collinear crater triads"


def test_catalogue_or_index_give_the_same_answer():
    cat = synthetic_catalogue(400, half_extent_m=5000.0, seed=3)
    R, _ = nadir_pose(6000.0, 10.0, 30.0)
    pos = np.array([200.0, -300.0, 6000.0])
    det, _ = synthetic_detections(cat, K, R, -R @ pos, sigma_px=0.5, min_diameter_px=12, seed=1)
    a = identify(det, cat, K)
    b = identify(det, CatalogueIndex(cat), K)
    assert a.status == b.status
    np.testing.assert_array_equal(a.detection_index, b.detection_index)
    np.testing.assert_array_equal(a.catalogue_ids, b.catalogue_ids)


def test_a_catalogue_in_projected_coordinates_gives_the_same_answer():
    """A map in UTM's millions of metres left the index's conics singular ("expected a non-degenerate conic")."""
    # The default scene's sizes: rims of 5-25 m seen from 600 m.
    cat = synthetic_catalogue(400, half_extent_m=500.0, r_min_m=5.0, r_max_m=150.0, seed=3)
    R, _ = nadir_pose(600.0, 10.0, 30.0)
    pos = np.array([20.0, -30.0, 600.0])
    det, _ = synthetic_detections(cat, K, R, -R @ pos, sigma_px=0.5, min_diameter_px=12, seed=1)
    offset = np.array([500_000.0, 5_000_000.0, 0.0])
    far = Catalogue(cat.ids, cat.centers + offset, cat.normals, cat.radii)
    a, b = identify(det, cat, K), identify(det, far, K)
    assert a.ok and b.ok
    np.testing.assert_array_equal(a.catalogue_ids, b.catalogue_ids)
    np.testing.assert_allclose(b.pose.position - offset, a.pose.position, atol=1e-3)


def test_query_threads_do_not_change_the_answer(index):
    k, R, t, pos = next(_views(1, seed=5))
    det, _ = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, false_fraction=0.3, seed=7)
    one, two = (identify(det, index, K, workers=w) for w in (1, 2))
    assert one.ok and not _is_wrong(one, R, pos)
    np.testing.assert_array_equal(one.detection_index, two.detection_index)
    np.testing.assert_array_equal(one.catalogue_index, two.catalogue_index)
    np.testing.assert_array_equal(one.pose.t, two.pose.t)


def test_min_score_leaves_doubtful_detections_out_and_numbers_all_of_them(index):
    k, R, t, pos = next(_views(1, seed=6, alt=(4000.0, 6000.0)))
    det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, false_fraction=0.3, seed=8)
    # The false detections are the doubtful ones, and a third of the true ones too.
    rng = np.random.default_rng(0)
    doubtful = (truth < 0) | (rng.random(len(truth)) < 0.33)
    det = Detections(det.ellipses, det.sigma, np.where(doubtful, 0.5, 0.99))
    res = identify(det, index, K, seed=1, min_score=0.98)
    assert res.ok and not _is_wrong(res, R, pos)
    assert not doubtful[res.detection_index].any()
    assert np.all(truth[res.detection_index] == res.catalogue_index)
    kept = np.flatnonzero(~doubtful)
    alone = identify(det.subset(kept), index, K, seed=1)
    np.testing.assert_array_equal(res.detection_index, kept[alone.detection_index])
    np.testing.assert_array_equal(res.pose.t, alone.pose.t)
    with pytest.raises(ValueError, match="min_score"):
        IdentifyParams(min_score=1.5)


def test_ratio_test_is_taken_within_each_cyclic_order():
    """The index holds every triad in its three orders: a frame triad's nearest entry of an order is tested
    against the second nearest of that order only, as if each order were queried on its own."""
    from craternav.nav.identify import _nearest_in_each_order

    p = IdentifyParams()
    inf = np.inf
    dist = np.array([[0.10, 0.12, 0.30, inf],     # order 0 of one triad, order 1 of it, order 0 of another
                     [0.20, 0.205, 0.40, 0.45],   # two triads in order 0, nearly as near: ambiguous;
                                                  # order 1 alone, against the k-th distance
                     [0.60, inf, inf, inf],       # beyond max_descriptor_distance
                     [0.10, 0.20, 0.30, 0.31]])   # orders 2, 0, 1, 1: two of order 1, too close
    order = np.array([[0, 1, 0, 3], [0, 0, 1, 2], [0, 3, 3, 3], [2, 0, 1, 1]])
    good = _nearest_in_each_order(dist, order, p)
    np.testing.assert_array_equal(good, [[True, True, False, False], [False, False, True, False],
                                         [False, False, False, False], [True, True, False, False]])


def test_gaussian_angle_distance_properties():
    e = np.array([[100.0, 100, 20, 15, 0.3], [130, 90, 25, 20, -0.4], [600, 600, 20, 15, 0.3]])
    D = gaussian_angle_distance(e, e)
    np.testing.assert_allclose(np.diag(D), 0.0, atol=1e-6)
    np.testing.assert_allclose(D, D.T, atol=1e-12)
    assert D[0, 2] == pytest.approx(np.pi / 2, abs=1e-6)
    shifted = e[:1] + [[2.0, 0, 0, 0, 0]]
    more = e[:1] + [[6.0, 0, 0, 0, 0]]
    assert 0 < gaussian_angle_distance(e[:1], shifted)[0, 0] < gaussian_angle_distance(e[:1], more)[0, 0]


def _gaussian_density(e, X, Y):
    c, s = np.cos(e[4]), np.sin(e[4])
    u, v = (X - e[0]) * c + (Y - e[1]) * s, (Y - e[1]) * c - (X - e[0]) * s
    return np.exp(-0.5 * ((u / e[2]) ** 2 + (v / e[3]) ** 2))


def test_gaussian_angle_distance_is_the_angle_between_the_densities():
    """d = arccos(<f1, f2> / (|f1| |f2|)) for the densities f_i of mean y_i and covariance Y_i^-1: here integrated
    on a grid. For equal circles of radius r offset by s the closed form is arccos(exp(-s^2 / (4 r^2)))
    (Y = I / r^2, Y (2 Y)^-1 Y = I / (2 r^2), the exponent -1/2 of that quadratic form)."""
    e = np.array([[100.0, 100.0, 20.0, 15.0, 0.3], [112.0, 93.0, 25.0, 12.0, -0.4]])
    X, Y = np.meshgrid(np.arange(-100, 300, 0.5), np.arange(-100, 300, 0.5))
    f1, f2 = _gaussian_density(e[0], X, Y), _gaussian_density(e[1], X, Y)
    cos = np.sum(f1 * f2) / np.sqrt(np.sum(f1 * f1) * np.sum(f2 * f2))
    assert gaussian_angle_distance(e[:1], e[1:])[0, 0] == pytest.approx(np.arccos(cos), abs=1e-9)
    circles = np.array([[0.0, 0.0, 10.0, 10.0, 0.0], [3.0, 4.0, 10.0, 10.0, 1.0]])
    assert gaussian_angle_distance(circles[:1], circles[1:])[0, 0] == pytest.approx(np.arccos(np.exp(-25 / 400)),
                                                                                   rel=1e-12)


def test_prior_predicted_ellipse_covariance_is_the_first_order_propagation_of_the_pose_covariance():
    """S_i = J_i P J_i^T with J_i = dE_i / d(p, w) (the analytic Jacobian of nav.crlb; the prediction takes it
    by central differences)."""
    import craternav.nav.identify as identify_module
    from craternav.nav.conics import rim_plane_bases
    from craternav.nav.crlb import ellipse_jacobian

    rng = np.random.default_rng(0)
    R = Rotation.from_euler("xyz", [20.0, -10.0, 30.0], degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    pos = np.array([0.0, 0.0, 3000.0])
    ground = pos - R[2] * (pos[2] / R[2, 2])
    c = np.c_[ground[:2] + rng.uniform(-500, 500, (6, 2)), rng.uniform(-30, 30, 6)]
    normals = np.c_[rng.normal(0, 0.1, (6, 2)), np.ones(6)]
    cat = Catalogue(np.arange(6), c, normals / np.linalg.norm(normals, axis=1, keepdims=True), rng.uniform(40, 90, 6))
    B = rng.normal(size=(6, 6))
    scale = np.r_[[5.0] * 3, [1e-3] * 3]  # m, rad
    P = scale[:, None] * (B @ B.T / 6 + np.eye(6)) * scale[None, :]
    E, S, ok = identify_module._predict_with_cov(cat, np.arange(6), K, R, -R @ pos, P)
    u, v = rim_plane_bases(cat.normals)
    E_ref, J, ok_ref = ellipse_jacobian(K, R, pos, cat.centers, u, v, cat.radii)
    assert ok.all() and ok_ref.all()
    np.testing.assert_allclose(E, E_ref, rtol=0, atol=1e-9)
    S_ref = np.einsum("nik,kl,njl->nij", J, P, J)
    for k in range(6):  # measured: 1e-9 of each crater's largest entry
        np.testing.assert_allclose(S[k], S_ref[k], rtol=0, atol=1e-6 * np.abs(S_ref[k]).max())


def test_effective_sigma_floor_is_in_quadrature_and_the_tilt_floor_is_estimate_poses_rule():
    """sigma_floor_px f joins each axis sigma in quadrature, and the tilt's floor is what f px on the axes give by
    estimate_pose's default-sigma rule, sqrt(2) f / (a - b) rad; a near-circle's tilt sigma is capped at pi."""
    import craternav.nav.identify as identify_module

    e = np.array([[100.0, 100.0, 30.0, 20.0, 0.3], [300.0, 200.0, 20.0, 19.0, -1.0], [500.0, 500.0, 15.0, 15.0, 0.0]])
    s = np.array([[0.3, 0.4, 0.5, 0.6, 0.02], [0.2, 0.2, 0.3, 0.3, 0.5], [0.5, 0.5, 0.5, 0.5, 1.0]])
    sig = identify_module._effective_sigma(Detections(e, s, np.ones(3)), 0.5)
    np.testing.assert_allclose(sig[:, :4], np.sqrt(s[:, :4] ** 2 + 0.25), rtol=1e-12)
    tilt_floor = np.sqrt(2.0) * 0.5 / np.array([10.0, 1.0])
    np.testing.assert_allclose(sig[:2, 4], np.sqrt(s[:2, 4] ** 2 + tilt_floor**2), rtol=1e-12)
    assert sig[2, 4] == np.pi


def test_ellipse_chi2_reads_swapped_axes_of_near_circles():
    pred = np.array([[10.0, 10, 20.0, 19.9, 0.0]])
    meas = np.array([[10.0, 10, 20.0, 19.9, np.pi / 2 - 1e-3]])  # axes swapped by noise: same ellipse
    sig = np.array([[0.5, 0.5, 0.5, 0.5, 0.01]])
    assert ellipse_chi2(meas, pred, sig)[0] < 1.0
    assert ellipse_chi2(pred + [[1.0, 0, 0, 0, 0]], pred, sig)[0] == pytest.approx(4.0)


def test_bad_input_raises(index):
    det = Detections(np.array([[100.0, 100, 20, 18, 0]] * 6), np.full((6, 5), 0.5), np.ones(6))
    with pytest.raises(ValueError, match="detections"):
        identify(np.zeros((6, 5)), index, K)
    with pytest.raises(ValueError, match="K"):
        identify(det, index, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="^K: expected a finite"):
        identify(det, index, "K")
    with pytest.raises(ValueError, match="prior"):
        identify(det, index, K, prior=(np.eye(3), np.zeros(3), None))
    with pytest.raises(ValueError, match="prior"):
        identify(det, index, K, prior="nadir")
    with pytest.raises(ValueError, match="min_matches"):
        IdentifyParams(min_matches=2)
    for bad in (0, -2, 1.5):
        with pytest.raises(ValueError, match=r"^workers: expected -1 \(every CPU\) or a positive integer"):
            IdentifyParams(workers=bad)
    for bad in (-1, 2.5):
        with pytest.raises(ValueError, match=r"^retry_triad_neighbours: expected an integer >= 0"):
            IdentifyParams(retry_triad_neighbours=bad)
    whole = IdentifyParams(max_triad_detections=200.0)
    assert whole == IdentifyParams() and type(whole.max_triad_detections) is int
    assert identify(det, index, K, max_triad_detections=60.0).reason  # a float that is whole counts and slices
    with pytest.raises(ValueError, match=r"^descriptor_shape_weight: expected a value in \[0, 1\], got 1.5$"):
        identify(det, index, K, descriptor_shape_weight=1.5)
    with pytest.raises(ValueError, match="catalogue"):
        CatalogueIndex(Catalogue(np.arange(2), np.zeros((2, 3)), np.tile([0, 0, 1.0], (2, 1)), np.ones(2)))


@pytest.mark.parametrize("field, value", [
    ("max_hypotheses", 0), ("max_refine_craters", 2.5), ("alpha", 1.0), ("chance_alpha", 0.0),
    ("gate_px", -1.0), ("max_attitude_sigma_deg", float("nan")), ("nndr", 0.0), ("image_size", (1024,)),
    ("image_size", (0, 1024))])
def test_each_bad_identification_parameter_is_named(field, value):
    """Every out-of-range identification parameter is refused with its own name and the value it got."""
    with pytest.raises(ValueError, match=rf"^{field}: expected .*, got {re.escape(repr(value))}$"):
        IdentifyParams(**{field: value})


@pytest.mark.parametrize("kw, message", [
    ({"neighbours": 1}, "neighbours: expected an integer >= 2, got 1"),
    ({"min_size_ratio": 1.5}, r"min_size_ratio: expected a value in \(0, 1\], got 1.5")])
def test_bad_index_parameters_are_named(index, kw, message):
    with pytest.raises(ValueError, match=message):
        CatalogueIndex(index.catalogue, **kw)
    with pytest.raises(ValueError, match="catalogue: expected a Catalogue, got list"):
        CatalogueIndex([1, 2, 3])


def test_pose_prior_from_sigmas(index):

    _, R, t, pos = next(_views(1, seed=8))
    det, truth = synthetic_detections(index.catalogue, K, R, t, sigma_px=0.5, seed=3)
    prior = PosePrior(R_cw=R, t_cw=-R @ (pos + [15.0, -10.0, 5.0]), position_sigma_m=30.0,
                      attitude_sigma_rad=np.radians(0.2))
    assert prior.covariance.shape == (6, 6)
    res = identify(det, index, K, prior=prior, fallback_lost_in_space=False)
    assert res.ok and res.mode == "prior" and not _is_wrong(res, R, pos)
    with pytest.raises(ValueError, match="position_sigma_m"):
        PosePrior(R_cw=R, t_cw=t)
    # A reflection is no attitude (it failed in scipy after the work), an asymmetric matrix no covariance.
    with pytest.raises(ValueError, match=r"R_cw to be a rotation matrix \(orthonormal, determinant \+1\)"):
        PosePrior(R_cw=R @ np.diag([1.0, 1.0, -1.0]), t_cw=t, covariance=np.eye(6))
    kept = R.copy()
    prior = PosePrior(R_cw=kept, t_cw=t, covariance=np.eye(6))
    kept[0, 0] = 5.0  # the prior holds its own, read-only copy
    assert prior.R_cw[0, 0] == R[0, 0] and not prior.R_cw.flags.writeable
    lopsided = np.eye(6) * 100.0
    lopsided[0, 1], lopsided[1, 0] = 50.0, -50.0
    with pytest.raises(ValueError, match="expected a symmetric 6x6 covariance"):
        PosePrior(R_cw=R, t_cw=t, covariance=lopsided)


def test_tracking_prior_refuses_frames_out_of_order_and_a_bad_step():
    R = np.diag([1.0, -1.0, -1.0])
    a, b = (PoseEstimate(R=R, t=-R @ p, covariance=np.eye(6)) for p in ([0.0, 0, 2000], [10.0, 0, 1900]))
    prior = tracking_prior([(1, a), (2, b)], 3, np.eye(6))
    np.testing.assert_allclose(-prior.R_cw.T @ prior.t_cw, [20.0, 0, 1800])  # constant velocity
    np.testing.assert_allclose(prior.covariance, 2 * np.eye(6))
    # The same frame twice once divided by zero; frames backwards extrapolated backwards.
    for track in ([(1, a), (1, b)], [(2, a), (1, b)]):
        with pytest.raises(ValueError, match="track: expected increasing frame numbers"):
            tracking_prior(track, 3, np.eye(6))
    for step in (np.eye(3), 5.0):  # a scalar was added to all 36 entries
        with pytest.raises(ValueError, match="step_covariance: expected a finite 6x6 matrix"):
            tracking_prior([(1, a)], 3, step)


# ------------------------------------------------------------------ a rendered frame (regression)

DATA = Path(__file__).parent / "data" / "identify_default_frame2.npz"


@pytest.fixture(scope="module")
def frame2():
    """Frame 2 of ``craternav run scenes/default.toml`` (2000 m nadir, sun 30 deg elevation at azimuth 45 deg).

    Holds K, the true R_cw and t_cw, the frame seed, the map's 853 crater records (no DEM) and two sets of
    detections with score >= 0.95 (what the loop identifies with), each with the crater id every detection
    truly is (-1: none; the nearest true rim at the true pose):

    - ``a``: the frame's 197 detections as the loop saw them, on which identification used to settle on a
      pose 366 m and 10 deg off (refused only by the coverage guard);
    - ``b``: the same frame re-detected by a revised detector, 10 % of its 217 detections dropped at
      random (195 left): the right triads rank 163rd and 226th by votes, beyond max_hypotheses.

    Every crater of the tile is kept: the view covers two thirds of it, and dropping the others changes
    the index's neighbour triads and so the ranking of hypotheses, after which the old code happened to
    find the right pose on ``a``.
    """
    f = np.load(DATA)
    cat = Catalogue(f["cat_ids"], f["cat_centers"], f["cat_normals"], f["cat_radii"])
    cases = {p: (Detections(f[f"{p}ellipses"], f[f"{p}sigma"], f[f"{p}score"]), f[f"{p}truth_ids"]) for p in ("", "b_")}
    return CatalogueIndex(cat), f["K"], f["R_cw"], f["t_cw"], int(f["seed"]), {"a": cases[""], "b": cases["b_"]}


def _check_right_or_none(res, R, t):
    """Never the wrong pose: a pose, if any, within 1 % of the altitude and 0.5 deg (the twin: 366 m, 10 deg)."""
    if res.ok:
        pos = -R.T @ t
        pos_err = float(np.linalg.norm(res.pose.position - pos))
        att_err = float(np.degrees(rotation_angle(res.pose.R, R)))
        assert pos_err < 0.01 * pos[2] and att_err < 0.5, (pos_err, att_err, res.reason)


def _check_right(res, R, t, truth_ids):
    _check_right_or_none(res, R, t)
    assert res.ok and res.mode == "lost_in_space", res.reason
    assert len(res.detection_index) >= 100  # the whole frame is explained, not one part of it
    assert np.mean(truth_ids[res.detection_index] == res.catalogue_ids) >= 0.95


@pytest.mark.parametrize("min_big_rim_fraction", [0.3, 0.0])
@pytest.mark.parametrize("vote_first_hypotheses", [None, 60])
def test_rendered_frame_gets_the_right_pose_not_its_tilted_twin(frame2, min_big_rim_fraction, vote_first_hypotheses):
    """The right triad hypothesis was generated (20th by votes) but re-posed by least squares from a first
    local set that held two wrong matches: 10 deg and 370 m off, it grew to 20 matches in one part of the
    image and verification settled there (17 chi-square-consistent matches), refused only by the coverage
    guard (17 % of the 36 large rims it predicts are detected). Growth now re-poses robustly until the set
    stops growing, and hypotheses are ranked by their local support: either gives the right pose, which
    explains 121 detections. ``vote_first_hypotheses=60`` keeps the old, votes-only ranking (so the robust
    growth alone must find it); with the coverage guard off (0.0) the frame must still never get the
    wrong pose."""
    index, K, R, t, seed, cases = frame2
    det, truth_ids = cases["a"]
    ranking = {} if vote_first_hypotheses is None else {"vote_first_hypotheses": vote_first_hypotheses}
    res = identify(det, index, K, seed=seed, min_big_rim_fraction=min_big_rim_fraction, **ranking)
    _check_right(res, R, t, truth_ids)


def test_rendered_frame_right_for_any_tie_break(frame2):
    """Seeds only break ties between equally ranked hypotheses: none may turn the frame into a wrong pose."""
    index, K, R, t, _, cases = frame2
    det, truth_ids = cases["a"]
    for seed in range(3):
        _check_right(identify(det, index, K, seed=seed, min_big_rim_fraction=0.0), R, t, truth_ids)


def test_right_triads_ranked_low_by_votes_are_found_by_local_support(frame2):
    """Where many large detections are false, the invariants' votes rank the right triads beyond
    max_hypotheses (no pose at all); checking every hypothesis around its triad ranks them first."""
    index, K, R, t, seed, cases = frame2
    det, truth_ids = cases["b"]
    for guard in (0.3, 0.0):
        _check_right(identify(det, index, K, seed=seed, min_big_rim_fraction=guard), R, t, truth_ids)
        votes_only = identify(det, index, K, seed=seed, min_big_rim_fraction=guard, vote_first_hypotheses=60)
        _check_right_or_none(votes_only, R, t)


def _descent_frame(n):
    """A frame of ``craternav run scenes/descent.toml``: the index of the map's craters around the nadir point,
    the detections with score >= 0.98 (what the loop identifies with), K and the true R_cw, t_cw."""
    f = np.load(Path(__file__).parent / "data" / f"identify_descent_frame{n}.npz")
    index = CatalogueIndex(Catalogue(f["cat_ids"], f["cat_centers"], f["cat_normals"], f["cat_radii"]))
    return index, Detections(f["ellipses"], f["sigma"], f["score"]), f["K"], f["R_cw"], f["t_cw"]


def test_sum_test_failing_alone_solves_from_more_matches():
    """Frame 12 (2000 m, sun 30 deg elevation): 286 detections, the map's 1102 craters within 2400 m of the
    nadir point (of 3870). The pose solved from 12 of 119 matches passed every match's gate but not their sum
    (793 against 701): it predicts the other 107 less well than its linearised covariance says. Solved from
    60, the same matches give a sum of 457 and the right pose."""
    index, det, K, R, t = _descent_frame(12)
    res = identify(det, index, K, seed=0)
    assert res.ok and res.mode == "lost_in_space", res.reason
    assert len(res.detection_index) >= 100
    _check_right_or_none(res, R, t)
    assert np.linalg.norm(res.pose.position - (-R.T @ t)) < 0.002 * 2000.0


def test_loose_prior_matches_the_large_rims_first():
    """Frame 9 (3500 m): 258 detections, the map's 1481 craters within 2800 m of the nadir point. With the true
    pose as a prior of 35 m (1 % of the altitude) and 0.2 deg, 195 pairs pass the prior's gate, half of them
    small rims paired with the wrong detection; the pose solved from them settled on 7 consistent matches 512 m
    off, which the large-rim guard refused. The pairs of large rims alone give the pose at which every rim
    is matched again: the right pose, from 124 matches."""
    index, det, K, R, t = _descent_frame(9)
    prior = PosePrior(R_cw=R, t_cw=t, position_sigma_m=35.0, attitude_sigma_rad=np.radians(0.2))
    res = identify(det, index, K, prior=prior, fallback_lost_in_space=False)
    assert res.ok and res.mode == "prior", res.reason
    assert len(res.detection_index) >= 100
    _check_right_or_none(res, R, t)
    assert np.linalg.norm(res.pose.position - (-R.T @ t)) < 0.002 * 3500.0


def test_verified_pose_is_refined_from_all_its_matches(frame2):
    """The verification fits 12 matches; the verified pose is then refined from up to 60 of the 100+ it explains:
    on this frame 0.28 deg attitude error from the 12 alone, 0.05 deg after refining."""
    index, K, R, t, seed, cases = frame2
    pos = -R.T @ t
    for det, _ in cases.values():
        errors = {}
        for m in (60, 12):  # 12: no more matches than the verification fit used, i.e. no refinement
            res = identify(det, index, K, seed=seed, max_refine_craters=m)
            assert res.ok, res.reason
            errors[m] = (np.linalg.norm(res.pose.position - pos), np.degrees(rotation_angle(res.pose.R, R)))
        assert errors[60][0] < 0.0025 * pos[2] and errors[60][1] < 0.08
        assert errors[60][0] < 0.5 * errors[12][0] and errors[60][1] < 0.5 * errors[12][1]


def test_rendered_frame_with_a_prior_is_identified_in_prior_mode(frame2):
    """With a prior 30 m and 0.3 deg off (18 and 6.5 px in this 2000 m frame), most detection/rim pairs
    the prior gates are wrong: the frame holds many rims the map does not. Verifying them all, or the
    large rims' alone, used to fail (then lost in space found the pose); the pairs that agree on one image
    offset give it in prior mode."""
    from craternav.nav.crlb import perturbed_poses

    index, K, R, t, seed, cases = frame2
    det, truth_ids = cases["a"]
    delta = np.r_[np.array([21.0, -18.0, 10.0]), np.radians([0.2, -0.2, 0.1])]
    R0, p0 = perturbed_poses(R, -R.T @ t, delta)
    prior = PosePrior(R_cw=R0, t_cw=-R0 @ p0, position_sigma_m=30.0, attitude_sigma_rad=np.radians(0.3))
    res = identify(det, index, K, prior=prior, seed=seed, fallback_lost_in_space=False)
    _check_right_or_none(res, R, t)
    assert res.ok and res.mode == "prior", res.reason
    assert len(res.detection_index) >= 100
    assert np.mean(truth_ids[res.detection_index] == res.catalogue_ids) >= 0.95


def test_tracking_prior_extrapolates_at_constant_velocity():
    from craternav.nav.identify import tracking_prior

    R0, _ = nadir_pose(3000.0, 5.0, 10.0)
    turn = Rotation.from_rotvec([0.0, 0.01, 0.02])
    R1, R3 = turn.as_matrix() @ R0, (turn * turn * turn).as_matrix() @ R0
    p0, p1 = np.array([0.0, 0.0, 3000.0]), np.array([40.0, -10.0, 2800.0])
    C = np.diag([4.0] * 3 + [1e-6] * 3)
    step = np.diag([25.0] * 3 + [1e-4] * 3)
    track = [(0, PoseEstimate(R=R0, t=-R0 @ p0, covariance=C)), (1, PoseEstimate(R=R1, t=-R1 @ p1, covariance=C))]
    prior = tracking_prior(track, 3, step)
    np.testing.assert_allclose(-prior.R_cw.T @ prior.t_cw, [120.0, -30.0, 2400.0], atol=1e-9)
    np.testing.assert_allclose(prior.R_cw, R3, atol=1e-12)
    np.testing.assert_allclose(prior.covariance, C + 2 * step)
    alone = tracking_prior(track[:1], 1, step)  # one pose: that pose, a step wider
    np.testing.assert_allclose(alone.R_cw, R0, atol=1e-12)
    np.testing.assert_allclose(alone.t_cw, -R0 @ p0, atol=1e-9)
    np.testing.assert_allclose(alone.covariance, C + step)
    with pytest.raises(ValueError, match="^frame: expected a frame after the last one tracked"):
        tracking_prior(track, 1, step)
    with pytest.raises(ValueError, match="^track: expected at least one"):
        tracking_prior([], 0, step)


# ------------------------------------------------------- conventions and gates checked by value (mutation round 2)


def _small_frame():
    """A 400-crater site seen from 6000 m, tilted 10 deg: ~100 detections, all true (identified in ~0.1 s)."""
    cat = synthetic_catalogue(400, half_extent_m=5000.0, seed=3)
    R, _ = nadir_pose(6000.0, 10.0, 30.0)
    pos = np.array([200.0, -300.0, 6000.0])
    det, truth = synthetic_detections(cat, K, R, -R @ pos, sigma_px=0.5, min_diameter_px=12, seed=1)
    return CatalogueIndex(cat), det, truth, R, pos


def test_verification_gates_are_the_documented_chi_square_quantiles(monkeypatch):
    """IdentifyParams: ``alpha_each`` is the false-rejection rate of each match's chi-square test of dof 5, ``alpha``
    that of the summed residuals, dof 5 N - 6. With each rate set so that the measured worst (or summed) chi-square
    lies between the quantiles of dof 4.5 and 5 (5 N - 6.5 and 5 N - 6), the matches pass; between those of 5 and
    5.5 (5 N - 6 and 5 N - 5.5), they are refused. (The deleted residuals, tested below, are off: at a gate just
    above the worst chi-square, the worst match's deleted residual, larger, would fail it.)"""
    from dataclasses import replace

    from scipy.stats import chi2

    import craternav.nav.identify as identify_module

    monkeypatch.setattr(identify_module, "DELETED_RESIDUAL_CHECKS", 0)
    index, det, truth, R, pos = _small_frame()
    d_idx = np.flatnonzero(truth >= 0)[:10]
    c_idx = truth[d_idx]
    n = len(d_idx)
    # Every match in the one fit (no widening, no refinement), one solve, gates far out.
    base = IdentifyParams(max_pose_craters=n, max_verifications=1, alpha=1e-12, alpha_each=1e-12)
    sig = identify_module._effective_sigma(det, base.sigma_floor_px)

    def verify(**kw):
        return identify_module._verify(det, sig, index, K, d_idx, c_idx, replace(base, **kw), initial=(R, -R @ pos))

    pose, _, _, c2, _ = verify()
    assert pose is not None and len(c2) == n
    worst, total = float(c2.max()), float(c2.sum())
    assert verify(alpha_each=chi2.sf(worst, 4.5))[0] is not None
    refused = verify(alpha_each=chi2.sf(worst, 5.5))
    assert refused[0] is None and "chi-square test failed" in refused[-1]
    assert verify(alpha=chi2.sf(total, 5 * n - 6.5))[0] is not None
    refused = verify(alpha=chi2.sf(total, 5 * n - 5.5))
    assert refused[0] is None and "chi-square test failed" in refused[-1]


def test_prior_gate_is_the_four_dimensional_chi_square_of_centre_and_axes():
    """_prior_gated: a pair passes where ``d^T (S_pred + diag(sigma^2))^-1 d`` over centre and axes is within the
    chi-square quantile of dof 4 at ``prior_alpha``. Two detections off the predicted rim along x, at squared
    Mahalanobis distances between the quantiles of dof 3 and 4, and of 4 and 5: only the first passes."""
    from scipy.stats import chi2

    import craternav.nav.identify as identify_module

    params = IdentifyParams()
    E0 = np.array([[500.0, 400.0, 20.0, 15.0, 0.3]])
    S_pred = np.diag([4.0, 4.0, 1.0, 1.0])[None]
    sig = np.ones((2, 5))  # var_x = 4 + 1
    q = [np.mean(chi2.isf(params.prior_alpha, [3, 4])), np.mean(chi2.isf(params.prior_alpha, [4, 5]))]
    dx = np.sqrt(np.array(q) * 5.0) * [1.0, -1.0]
    det = Detections(np.c_[500.0 + dx, [400.0, 400.0], [20.0, 20.0], [15.0, 15.0], [0.3, 0.3]], sig, np.ones(2))
    di, rows, E, cj, reason = identify_module._prior_gated(det, sig, (np.array([7]), E0, S_pred, ""), params)
    assert reason == "" and di.tolist() == [0] and cj.tolist() == [0] and rows.tolist() == [7]


def test_prior_gate_whitens_the_swapped_axis_reading_with_the_swapped_sigmas():
    """A measured (a, b) = (24, 20) read as (20, 24) against a predicted (20, 19): its residual of 5 px lies on the
    axis measured to 0.5 px, so that reading is as far outside the gate as the direct one ((5 / 0.5)^2 = 100 and
    (4 / 0.5)^2 + (1 / 3)^2 against 23.5), as ellipse_chi2 whitens it; the sigma of the other axis (3 px) would
    let it through."""
    import craternav.nav.identify as identify_module

    E0 = np.array([[500.0, 400.0, 20.0, 19.0, 0.3]])
    S_pred = np.zeros((1, 4, 4))
    sig = np.array([[0.5, 0.5, 0.5, 3.0, 0.1]])
    det = Detections(np.array([[500.0, 400.0, 24.0, 20.0, 0.3]]), sig, np.ones(1))
    gated = identify_module._prior_gated(det, sig, (np.array([7]), E0, S_pred + 1e-9 * np.eye(4), ""),
                                         IdentifyParams())
    assert gated[0] is None and gated[-1] == "no detection falls within the prior's predicted rims"
    # Measured 1 px long on its well-measured axis, the pair passes.
    det = Detections(np.array([[500.0, 400.0, 21.0, 19.0, 0.3]]), sig, np.ones(1))
    assert identify_module._prior_gated(det, sig, (np.array([7]), E0, S_pred + 1e-9 * np.eye(4), ""),
                                        IdentifyParams())[0].tolist() == [0]


def test_a_pose_is_refused_outside_its_prior_at_the_six_dof_quantile():
    """_verified_prior refuses a pose whose prior_distance exceeds the chi-square quantile of dof 6 at
    ``prior_alpha`` (IdentifyParams.prior_alpha): the same verified pose against priors moved so that its distance
    lies between the quantiles of dof 5 and 6 (accepted), and of 6 and 7 (refused)."""
    from scipy.stats import chi2

    import craternav.nav.identify as identify_module
    from craternav.nav.identify import prior_distance

    index, det, truth, R, pos = _small_frame()
    params = IdentifyParams()
    sig = identify_module._effective_sigma(det, params.sigma_floor_px)
    d_idx = np.flatnonzero(truth >= 0)
    P = np.diag([20.0**2] * 3 + [np.radians(0.2) ** 2] * 3)

    def prior_at(R0, position):
        return PosePrior(R_cw=R0, t_cw=-R0 @ position, covariance=P)

    def run(prior):
        # The pose depends on the matches and the start (R, t) only; the prior is the check.
        return identify_module._verified_prior(det, sig, index, K, d_idx, truth[d_idx], (R, -R @ pos), params, None,
                                               prior)

    res = run(prior_at(R, pos))
    assert res.ok, res.reason
    # With the prior's attitude that of the pose, prior_distance is quadratic in the prior's position offset.
    along = np.array([30.0, -20.0, 10.0])
    d0 = prior_distance(res.pose, prior_at(res.pose.R, res.pose.position + along))
    for dof, ok in ((5.5, True), (6.5, False)):
        target = chi2.isf(params.prior_alpha, dof)
        prior = prior_at(res.pose.R, res.pose.position + along * np.sqrt(target / d0))
        assert prior_distance(res.pose, prior) == pytest.approx(target, rel=1e-9)
        res_k = run(prior)
        assert res_k.ok is ok, res_k.reason
        if ok:
            np.testing.assert_array_equal(res_k.pose.t, res.pose.t)
        else:
            assert "outside its prior" in res_k.reason


def test_prior_distance_turns_the_prior_on_the_left_as_the_covariance_does():
    """PoseEstimate.covariance's rotation is ``R_true = exp([w]_x) R``: prior_distance takes w from
    ``R_pose R_prior^T``. With an attitude covariance that differs by axis (roll well known, heading not), the
    distance is that of the left increment; the right one (``R_prior^T R_pose``) is a different vector."""
    from craternav.nav.crlb import perturbed_poses
    from craternav.nav.identify import prior_distance

    R, _ = nadir_pose(5000.0, 20.0, 50.0)
    p = np.array([100.0, -200.0, 5000.0])
    delta = np.r_[10.0, -5.0, 3.0, np.radians([0.3, -0.1, 0.2])]
    R1, p1 = perturbed_poses(R, p, delta)
    P = np.diag([30.0**2] * 3 + list(np.radians([0.05, 0.5, 2.0]) ** 2))
    d2 = prior_distance(PoseEstimate(R=R1, t=-R1 @ p1), (R, -R @ p, P))
    assert d2 == pytest.approx(delta @ np.linalg.solve(P, delta), rel=1e-9)
    right = np.r_[delta[:3], Rotation.from_matrix(R.T @ R1).as_rotvec()]
    assert abs(right @ np.linalg.solve(P, right) - d2) > 0.5 * d2  # the two conventions differ here


def test_tracking_prior_extrapolates_per_frame_across_a_gap():
    """Constant velocity per frame: poses tracked at frames 0 and 2 predict frame 3 half a step on (k = 1 / 2), in
    position and rotation; the covariance grows by one step for the one frame ahead."""
    from craternav.nav.identify import tracking_prior

    R0, _ = nadir_pose(3000.0, 5.0, 10.0)
    turn = Rotation.from_rotvec([0.0, 0.02, 0.04])  # over two frames
    R2 = turn.as_matrix() @ R0
    p0, p2 = np.array([0.0, 0.0, 3000.0]), np.array([80.0, -20.0, 2600.0])
    C, step = np.diag([4.0] * 3 + [1e-6] * 3), np.diag([25.0] * 3 + [1e-4] * 3)
    track = [(0, PoseEstimate(R=R0, t=-R0 @ p0, covariance=C)), (2, PoseEstimate(R=R2, t=-R2 @ p2, covariance=C))]
    prior = tracking_prior(track, 3, step)
    np.testing.assert_allclose(-prior.R_cw.T @ prior.t_cw, [120.0, -30.0, 2400.0], atol=1e-9)
    np.testing.assert_allclose(prior.R_cw, Rotation.from_rotvec([0.0, 0.03, 0.06]).as_matrix() @ R0, atol=1e-12)
    np.testing.assert_allclose(prior.covariance, C + step)


def test_pose_prior_from_sigmas_squares_them():
    """PosePrior(position_sigma_m, attitude_sigma_rad): the covariance holds their squares (variances)."""
    R, t = nadir_pose(3000.0)
    prior = PosePrior(R_cw=R, t_cw=t, position_sigma_m=30.0, attitude_sigma_rad=0.002)
    np.testing.assert_allclose(prior.covariance, np.diag([900.0] * 3 + [4e-6] * 3), rtol=1e-12)


def test_ellipse_chi2_whitens_the_swapped_reading_by_the_measured_axes_sigmas():
    """The measured (a, b, theta) read as (b, a, theta + pi/2): each measured value keeps its own sigma (as
    estimate_pose's model does). Measured (19, 18.5, pi/2 - 0.01) against predicted (20, 18, 0), sigmas a 0.5 and
    b 1: the swapped reading's residuals (18.5 - 20) / 1, (19 - 18) / 0.5 and 0.01 / 0.1 give 2.25 + 4 + 0.01."""
    pred = np.array([[10.0, 10.0, 20.0, 18.0, 0.0]])
    meas = np.array([[10.0, 10.0, 19.0, 18.5, np.pi / 2 - 0.01]])
    sig = np.array([[0.5, 0.5, 0.5, 1.0, 0.1]])
    assert ellipse_chi2(meas, pred, sig)[0] == pytest.approx(2.25 + 4.0 + 0.01, rel=1e-9)


def test_the_chance_test_is_the_probability_of_at_least_as_many_matches():
    """IdentifyParams.chance_alpha: a pose is refused where its n matches could arise by chance with probability above
    it, P(N >= n) for N Poisson at the chance level. With the chance level set where P(N >= n) > chance_alpha >
    P(N > n) the pose is refused; where P(N >= n) is half of chance_alpha it is accepted."""
    from scipy.optimize import brentq
    from scipy.stats import poisson

    import craternav.nav.identify as identify_module

    index, det, truth, R, pos = _small_frame()
    params = dict(retry_triad_neighbours=0)
    res = identify(det, index, K, **params)
    assert res.ok, res.reason
    n, alpha = len(res.detection_index), IdentifyParams().chance_alpha
    between = brentq(lambda lam: poisson.logsf(n - 1, lam) + poisson.logsf(n, lam) - 2 * np.log(alpha), 1.0, n)
    below = brentq(lambda lam: poisson.sf(n - 1, lam) - 0.5 * alpha, 1.0, n)
    assert poisson.sf(n - 1, between) > alpha > poisson.sf(n, between)
    for lam, ok in ((between, False), (below, True)):
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr(identify_module, "_chance_level", lambda *args, **kw: lam)
            again = identify(det, index, K, **params)
        assert again.ok is ok, again.reason
        if not ok:
            assert "are not significant" in again.reason


def test_identification_is_deterministic_under_a_seed(frame2):
    """The same detections, catalogue and seed give the same Identification: matches, pose and reason (on this frame
    the chance level, which the reason states, is 1.0 to 2.4 as the seed varies its shifts)."""
    index, K, R, t, seed, cases = frame2
    det, _ = cases["a"]
    a, b = (identify(det, index, K, seed=seed) for _ in range(2))
    assert a.ok and a.reason == b.reason and a.status == b.status
    np.testing.assert_array_equal(a.detection_index, b.detection_index)
    np.testing.assert_array_equal(a.catalogue_index, b.catalogue_index)
    np.testing.assert_array_equal(a.pose.R, b.pose.R)
    np.testing.assert_array_equal(a.pose.t, b.pose.t)
    np.testing.assert_array_equal(a.chi2_each, b.chi2_each)


def test_chance_level_is_a_function_of_the_seed():
    """The chance level (the null test's mean count of gated detections over shifted predictions) draws its shifts
    from the seed: in a dense field (400 predicted rims, 400 detections), the same seed gives the same level and
    another seed another."""
    from scipy.stats import chi2

    import craternav.nav.identify as identify_module

    rng = np.random.default_rng(3)

    def field(n):
        a = rng.uniform(10.0, 14.0, n)
        return np.c_[rng.uniform(0, 1023, (n, 2)), a, 0.9 * a, rng.uniform(-1.5, 1.5, n)]

    E, e = field(400), field(400)
    sig = np.tile([2.0, 2.0, 2.0, 2.0, np.pi], (400, 1))
    det = Detections(e, sig, np.ones(400))
    gate = chi2.isf(1e-4, 5)
    lam = [identify_module._chance_level(det, sig, E, gate, s) for s in (0, 0, 1)]
    assert lam[0] > 5.0 and lam[0] == lam[1] != lam[2]


def test_larger_neighbours_are_the_nearest_of_at_least_the_size_ratio():
    """CatalogueIndex's neighbours: per crater, its k nearest other craters of radius >= min_size_ratio x its own,
    in order of distance (-1 where fewer exist), against a brute-force search over radii spanning six octaves."""
    from craternav.nav.identify import _larger_neighbours

    rng = np.random.default_rng(12)
    n, k, ratio = 300, 6, 0.7
    xy = rng.uniform(-5000, 5000, (n, 2))
    r = 50.0 * 2.0 ** rng.uniform(0, 6, n)
    got = _larger_neighbours(xy, r, k, ratio)
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    for i in range(n):
        ok = (r >= ratio * r[i]) & (np.arange(n) != i)
        want = np.flatnonzero(ok)[np.argsort(d[i, ok], kind="stable")][:k]
        np.testing.assert_array_equal(got[i], np.r_[want, [-1] * (k - len(want))])


def test_refined_pose_is_kept_only_where_every_match_passes_both_gates():
    """_refine_verified: the pose refined from more matches replaces the verified one only where every match still
    passes its own gate and their sum passes the sum's."""
    import craternav.nav.identify as identify_module

    index, det, truth, R, pos = _small_frame()
    params = IdentifyParams()
    sig = identify_module._effective_sigma(det, params.sigma_floor_px)
    d_idx = np.flatnonzero(truth >= 0)
    c_idx = truth[d_idx]
    pose = identify_module._verify(det, sig, index, K, d_idx, c_idx, IdentifyParams(max_refine_craters=12),
                                   initial=(R, -R @ pos))[0]
    assert pose is not None
    c2 = np.zeros(len(d_idx))

    def refined(gate_each, gate_total):
        return identify_module._refine_verified(det, sig, index.catalogue, K, d_idx, c_idx, pose, c2, params,
                                                gate_each, gate_total)[0]

    assert refined(np.inf, np.inf) is not pose
    assert refined(0.0, np.inf) is pose and refined(np.inf, 0.0) is pose


def test_growth_gives_a_detection_to_the_nearest_predicted_rim():
    """_grow: a detection within the gate of two predicted rims (a crater listed twice, 8 m apart) is matched to the
    nearer one."""
    import craternav.nav.identify as identify_module

    R, t = nadir_pose(3000.0)
    xy = np.array([[0.0, 0.0], [8.0, 0.0], [-400.0, 300.0], [350.0, 250.0], [100.0, -400.0]])
    cat = Catalogue(np.arange(5), np.c_[xy, np.zeros(5)], np.tile([0.0, 0.0, 1.0], (5, 1)), np.full(5, 50.0))
    index = CatalogueIndex(cat)
    e, ok = cat.project(K, R, t)
    assert ok.all()
    keep = [0, 2, 3, 4]  # crater 1 (8 m from crater 0) has no detection of its own
    det = Detections(e[keep], np.full((4, 5), 0.5), np.ones(4))
    d_idx, c_idx = identify_module._grow(det, index, K, R, t, (1024.0, 1024.0), IdentifyParams(),
                                         identify_module.cKDTree(det.ellipses[:, :2]))
    assert dict(zip(d_idx.tolist(), c_idx.tolist())) == {0: 0, 1: 2, 2: 3, 3: 4}


def test_a_wide_image_is_width_by_height_in_growth_and_prediction():
    """image_size is (width, height): on a 1024 x 512 camera, growth from the true pose explains every detection
    (also those right of u = 511), and the rims predicted in the image are those whose centres project inside
    [0, 1023] x [0, 511] (and at least half the smallest detection), as the catalogue's own projection puts them."""
    import craternav.nav.identify as identify_module

    Kw = np.array([[1236.1, 0, 511.5], [0, 1236.1, 255.5], [0, 0, 1]])
    cat = synthetic_catalogue(400, half_extent_m=5000.0, seed=3)
    index = CatalogueIndex(cat)
    R, _ = nadir_pose(6000.0, 10.0, 30.0)
    pos = np.array([200.0, -300.0, 6000.0])
    t = -R @ pos
    det, truth = synthetic_detections(cat, Kw, R, t, image_size=(1024, 512), sigma_px=0.3, min_diameter_px=12, seed=1)
    assert np.sum(det.ellipses[:, 0] > 600) >= 10 and det.ellipses[:, 1].max() < 512
    params = IdentifyParams()
    size = identify_module._image_size(Kw, params)
    assert size == (1024.0, 512.0)
    tree = identify_module.cKDTree(det.ellipses[:, :2])
    d_idx, c_idx = identify_module._grow(det, index, Kw, R, t, size, params, tree)
    assert sorted(zip(d_idx.tolist(), c_idx.tolist())) == sorted(enumerate(truth.tolist()))
    rows, E = identify_module._predicted_in_image(det, index, Kw, R, t, params)
    e, ok = cat.project(Kw, R, t)
    inside = ok & (e[:, 0] >= 0) & (e[:, 0] <= 1023) & (e[:, 1] >= 0) & (e[:, 1] <= 511) \
        & (e[:, 2] >= 0.5 * det.ellipses[:, 2].min())
    np.testing.assert_array_equal(np.sort(rows), np.flatnonzero(inside))
    res = identify(det, index, Kw)
    assert res.ok and not _is_wrong(res, R, pos) and np.all(truth[res.detection_index] == res.catalogue_index)


def test_weak_pose_guards_compare_each_sigma_in_its_own_unit():
    """A consistent pose is refused where its position sigma (largest axis, m) exceeds max_position_sigma_frac x the
    range, or its attitude sigma exceeds max_attitude_sigma_deg (degrees): with each limit set at 1.5 times and at
    1 / 1.5 of the pose's own sigma, the pose is accepted and refused."""
    from dataclasses import replace

    import craternav.nav.identify as identify_module

    index, det, truth, R, pos = _small_frame()
    d_idx = np.flatnonzero(truth >= 0)[:8]
    c_idx = truth[d_idx]
    base = IdentifyParams(max_pose_craters=len(d_idx), max_verifications=1, max_position_sigma_frac=1.0,
                          max_attitude_sigma_deg=90.0)
    sig = identify_module._effective_sigma(det, base.sigma_floor_px)

    def verify(**kw):
        return identify_module._verify(det, sig, index, K, d_idx, c_idx, replace(base, **kw), initial=(R, -R @ pos))

    pose = verify()[0]
    assert pose is not None
    P = pose.covariance
    rng = np.linalg.norm(pose.position - index.catalogue.centers[c_idx].mean(axis=0))
    frac = np.sqrt(np.linalg.eigvalsh(P[:3, :3]).max()) / rng
    att_deg = np.degrees(np.sqrt(np.linalg.eigvalsh(P[3:, 3:]).max()))
    assert verify(max_position_sigma_frac=1.5 * frac)[0] is not None
    assert verify(max_attitude_sigma_deg=1.5 * att_deg)[0] is not None
    for kw in (dict(max_position_sigma_frac=frac / 1.5), dict(max_attitude_sigma_deg=att_deg / 1.5)):
        refused = verify(**kw)
        assert refused[0] is None and "pose too uncertain" in refused[-1], kw


def test_bounded_descriptor_search_gives_the_matches_of_an_unbounded_one(index, monkeypatch):
    """The k-d tree query stops at max_descriptor_distance / nndr, which cannot change the distance or the ratio test
    (_lost_search): on a noisy frame with 30 % false detections, the triad matches that pass both tests are those of
    the same four-neighbour query without a bound."""
    from craternav.nav.identify import _nearest_in_each_order

    tree, calls = index.tree, []

    class Spy:
        def query(self, x, **kw):
            out = tree.query(x, **kw)
            calls.append((x, out))
            return out

    monkeypatch.setattr(index, "tree", Spy())
    _, R, t, pos = next(_views(1, seed=1))
    det, _ = synthetic_detections(index.catalogue, K, R, t, sigma_px=1.5, false_fraction=0.3, seed=0)
    assert identify(det, index, K, seed=0, workers=1).ok
    params, n = IdentifyParams(), len(index)

    def passing(dist, j):
        good = _nearest_in_each_order(dist, j // n, params)
        return set(zip(np.nonzero(good)[0].tolist(), j[good].tolist()))

    assert calls
    for x, (dist, j) in calls:
        found = passing(dist, j)
        assert len(found) > 100 and found == passing(*tree.query(x, k=4, workers=1))


def _right_matches(n):
    """The first ``n`` right matches of :func:`_small_frame`, with its catalogue, detections, true pose, the
    default parameters and their per-match chi-square gate: (cat, det, R, pos, params, gate, d_idx, c_idx)."""
    from scipy.stats import chi2

    index, det, truth, R, pos = _small_frame()
    params = IdentifyParams()
    d_idx = np.flatnonzero(truth >= 0)[:n]
    return index.catalogue, det, R, pos, params, chi2.ppf(1.0 - params.alpha_each, 5), d_idx, truth[d_idx]


def test_a_match_that_fits_only_the_pose_it_pulled_is_found_by_its_deleted_residual():
    """Of six right matches, one detection moved by 5.4 px (11 sigmas): the pose fitted to all six bends towards it,
    so that it passes its gate, but its deleted residual (its chi-square against the pose solved without it) fails
    the gate; no right match's does."""
    import craternav.nav.identify as identify_module
    from craternav.nav.pose import estimate_pose

    cat, det, R, pos, params, gate, d_idx, c_idx = _right_matches(6)
    for moved in (None, 2):
        e = det.ellipses.copy()
        if moved is not None:
            e[d_idx[moved], :2] += [5.0, -2.0]
        d = Detections(e, det.sigma, det.score)
        sig = identify_module._effective_sigma(d, params.sigma_floor_px)
        pose = estimate_pose(e[d_idx], cat.subset(c_idx), K, sig[d_idx], initial=(R, -R @ pos), refine_only=True)
        c2 = identify_module._match_chi2(d, sig, cat, K, d_idx, c_idx, pose.R, pose.t, pose.covariance)
        assert np.all(c2 <= gate)
        pulled = identify_module._pulled_matches(d, sig, cat, K, d_idx, c_idx, pose, c2, params, gate, np.zeros(6, bool))
        assert pulled.tolist() == [k == moved for k in range(6)]


def test_matches_outside_the_fit_keep_the_deleted_residual_they_have(monkeypatch):
    """A match that took no part in the verification's fit (12 well-spread matches of 40) has its deleted residual
    already: solved again without it, from the same 12, the test fails it exactly where its chi-square fails the gate
    (a detection moved by 1.5 px passes, one moved by 30 px fails). So the verification, which has dropped the failing
    ones, leaves the passing ones unsolved: the same answers, with the worst chi-square outside the fit."""
    import craternav.nav.identify as identify_module
    from craternav.nav.pose import estimate_pose

    cat, det, R, pos, params, gate, d_idx, c_idx = _right_matches(40)
    sub = identify_module._spread_subset(det.ellipses[d_idx], params.max_pose_craters)
    unfitted = ~np.isin(np.arange(40), sub)
    moved = np.flatnonzero(unfitted)[3]
    real = identify_module.estimate_pose
    for shift in (1.5, 30.0):
        e = det.ellipses.copy()
        e[d_idx[moved], 0] += shift
        d = Detections(e, det.sigma, det.score)
        sig = identify_module._effective_sigma(d, params.sigma_floor_px)
        pose = estimate_pose(e[d_idx[sub]], cat.subset(c_idx[sub]), K, sig[d_idx[sub]], initial=(R, -R @ pos),
                             refine_only=True)
        c2 = identify_module._match_chi2(d, sig, cat, K, d_idx, c_idx, pose.R, pose.t, pose.covariance)
        assert int(np.argmax(c2)) == moved and (c2[moved] > gate) == (shift > 10)

        def pulled(checks, skip, solves):
            monkeypatch.setattr(identify_module, "DELETED_RESIDUAL_CHECKS", checks)
            monkeypatch.setattr(identify_module, "estimate_pose", lambda *a, **k: solves.append(1) or real(*a, **k))
            return identify_module._pulled_matches(d, sig, cat, K, d_idx, c_idx, pose, c2, params, gate, skip)

        every = pulled(40, np.zeros(40, bool), [])
        assert every[unfitted].tolist() == (c2[unfitted] > gate).tolist()
        if shift < 10:
            solves = []
            assert pulled(3, unfitted, solves).tolist() == pulled(3, np.zeros(40, bool), []).tolist()
            assert len(solves) == np.sum(~unfitted[np.argsort(-c2)[:3]]) < 3
