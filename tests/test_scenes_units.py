"""The pieces of the loop that need no rendering: truth of visible rims, scoring, map degradation, atomic files."""

import json
import os

import numpy as np
import pytest

from craternav.nav.catalogue import Catalogue
from craternav.scenes.config import MapSpec
from craternav.scenes.frames import attitude_to_R_cw, visible_craters
from craternav.scenes.io import atomic_write_bytes, write_json
from craternav.scenes.pipeline import degrade_catalogue, match_ellipses
from plane_view import plane_depth

K = np.array([[1236.1, 0, 511.5], [0, 1236.1, 511.5], [0, 0, 1]])


def test_visible_craters_inside_frame_and_unoccluded():
    R = attitude_to_R_cw(0, 0, 0)
    t = -R @ np.array([0, 0, 2000.0])
    depth = plane_depth(K, R, t, 1024, 1024)
    centers = np.array([[0, 0, 0], [800, 0, 0], [100, 100, 0], [-200, 50, 0.0]])
    normals = np.tile([0, 0, 1.0], (4, 1))
    radii = np.array([50.0, 50.0, 5.0, 60.0])
    ids, ell = visible_craters(np.array([1, 2, 3, 4]), centers, normals, radii, K, R, t, 1024, 1024, depth,
                               min_diameter_px=20)
    # crater 2 crosses the image edge (footprint half-width 828 m), 3 is under 20 px
    assert list(ids) == [1, 4]
    assert ell[0, 0] == pytest.approx(511.5) and ell[0, 2] == pytest.approx(50 * 1236.1 / 2000, rel=1e-6)
    # Raise a wall of terrain in front of crater 4's rim: it is then hidden.
    hidden = depth.copy()
    hidden[:, :400] = 100.0
    ids2, _ = visible_craters(np.array([1, 2, 3, 4]), centers, normals, radii, K, R, t, 1024, 1024, hidden,
                              min_diameter_px=20)
    assert list(ids2) == [1]
    # Rims cut by the border count when only part of them need be in the frame; one beyond it never does.
    far = np.vstack([centers, [[3000, 0, 0.0]]])
    args = (np.array([1, 2, 3, 4, 5]), far, np.tile([0, 0, 1.0], (5, 1)), np.append(radii, 50.0), K, R, t, 1024, 1024)
    assert list(visible_craters(*args, depth, min_diameter_px=20, whole_rim=False)[0]) == [1, 2, 4]
    assert list(visible_craters(*args, hidden, min_diameter_px=20, whole_rim=False)[0]) == [1, 2]


def _rim_pixels(center, radius, R, t, n=720):
    """Pixels of ``n`` points on a level rim circle (independent of the code under test)."""
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pts = np.asarray(center) + radius * np.column_stack([np.cos(phi), np.sin(phi), np.zeros(n)])
    uvw = (pts @ R.T + t) @ K.T
    return uvw[:, :2] / uvw[:, 2:]


def test_visible_craters_in_the_dark_are_not_visible():
    R = attitude_to_R_cw(0, 0, 0)
    t = -R @ np.array([0, 0, 2000.0])
    depth = plane_depth(K, R, t, 1024, 1024)
    centers = np.array([[0, 0, 0], [-200, 50, 0.0], [300, -300, 0.0]])
    args = (np.array([1, 2, 3]), centers, np.tile([0, 0, 1.0], (3, 1)), np.array([50.0, 60.0, 40.0]), K, R, t,
            1024, 1024, depth)
    ids, ell = visible_craters(*args)
    assert list(ids) == [1, 2, 3]
    # Crater 2's inside and its surroundings lie in a shadow; crater 3's inside is lit in a patch a third of its
    # width across, then not at all.
    radiance = np.ones((1024, 1024), np.float32)
    x2, y2, a2 = ell[1, :3]
    x3, y3, a3 = ell[2, :3]
    radiance[int(y2 - 2 * a2):int(y2 + 2 * a2), int(x2 - 2 * a2):int(x2 + 2 * a2)] = 0.0
    radiance[int(y3 - 1.5 * a3):int(y3 + 1.5 * a3), int(x3 - 1.5 * a3):int(x3 + 1.5 * a3)] = 0.0
    radiance[int(y3) - 8:int(y3) + 8, int(x3) - 8:int(x3) + 8] = 0.5
    assert list(visible_craters(*args, radiance=radiance)[0]) == [1, 3]
    assert list(visible_craters(*args, whole_rim=False, radiance=radiance)[0]) == [1, 3]
    radiance[int(y3) - 8:int(y3) + 8, int(x3) - 8:int(x3) + 8] = 0.0
    assert list(visible_craters(*args, radiance=radiance)[0]) == [1]


def test_visible_craters_of_an_oblique_view_are_those_whose_whole_rim_is_in_the_image():
    """Seen at 40 deg off nadir the rims are ellipses of axis ratio ~0.77: the image's bounds must be tested against
    each axis's own extent, as the rim's own points show it."""
    R = attitude_to_R_cw(40.0, 0.0, 15.0)
    t = -R @ np.array([0.0, 0.0, 2000.0])
    depth = plane_depth(K, R, t, 1024, 1024)
    axis_w, camera_w = R.T @ [0, 0, 1.0], np.array([0.0, 0.0, 2000.0])
    look = camera_w - axis_w * camera_w[2] / axis_w[2]        # where the optical axis meets the ground
    rng = np.random.default_rng(3)
    centers = np.column_stack([look[:2] + rng.uniform(-1400, 1400, (400, 2)), np.zeros(400)])
    radii = rng.uniform(20, 120, 400)
    ids, _ = visible_craters(np.arange(400), centers, np.tile([0, 0, 1.0], (400, 1)), radii, K, R, t, 1024, 1024,
                             depth)
    uv = np.array([_rim_pixels(c, r, R, t) for c, r in zip(centers, radii)])
    margin = np.minimum(uv.min(1), 1023 - uv.max(1)).min(1)   # the rim's nearest approach to the border (px)
    clear = np.abs(margin) > 0.5                               # leave out the sampling's own half pixel
    assert 40 < np.sum(clear & (margin > 0)) < 360              # both kinds are tested
    np.testing.assert_array_equal(np.isin(np.arange(400), ids)[clear], (margin > 0)[clear])


def test_a_rim_barely_reaching_into_the_image_is_no_rim_cut_by_the_border():
    """With ``whole_rim=False`` a rim cut by the border counts when at least 4 of its 16 points are on the image:
    a sliver of 0.05 of its radius holds at most 2 of them, 0.6 of its radius at least 5."""
    R = attitude_to_R_cw(0, 0, 0)
    t = -R @ np.array([0, 0, 2000.0])
    m_per_px = 2000 / K[0, 0]
    r = 60 * m_per_px                                           # 60 px
    x_edge = -511.5 * m_per_px                                  # world x of the left border (u = 0)
    centers = np.array([[x_edge - r + 0.05 * r, 0, 0], [x_edge - r + 0.6 * r, 0, 0]])
    ids, _ = visible_craters(np.array([1, 2]), centers, np.tile([0, 0, 1.0], (2, 1)), np.full(2, r), K, R, t,
                             1024, 1024, plane_depth(K, R, t, 1024, 1024), whole_rim=False)
    assert list(ids) == [2]


def test_match_ellipses_one_to_one_with_gates():
    truth = np.array([[100, 100, 20, 18, 0], [300, 300, 40, 40, 0], [500, 500, 10, 10, 0.0]])
    found = np.array([[101, 99, 21, 18, 0], [100, 100, 60, 60, 0], [330, 300, 40, 40, 0], [500.5, 500, 9, 9, 0.0]])
    it, jf = match_ellipses(truth, found)
    assert dict(zip(it.tolist(), jf.tolist())) == {0: 0, 2: 3}
    # Too small a rim is no match either: a ratio beyond 1.4 either way.
    assert len(match_ellipses(truth[:1], np.array([[100, 100, 8, 8, 0.0]]))[0]) == 0
    assert len(match_ellipses(truth[:1], np.array([[100, 100, 14.5, 14, 0.0]]))[0]) == 1


def test_attitude_matches_the_independent_euler_convention():
    """The turns compose about the camera's own axes in the order x, y, z (intrinsic XYZ): tests/table1.py writes
    the same convention with scipy's Rotation, and with all three angles non-zero the order shows."""
    import table1

    for angles in ([5.73, 5.73, 11.46], [35.0, 10.0, 20.0], [-3.0, 4.0, 80.0]):
        np.testing.assert_allclose(attitude_to_R_cw(*angles), table1.attitude_R_cw(angles), atol=1e-12)


def test_attitude_turns_the_camera_about_its_own_axes():
    """A roll turns the view about the camera's x axis: the optical axis leaves nadir towards world +/-y."""
    R = attitude_to_R_cw(10.0, 0, 0)
    axis_w = R.T @ [0, 0, 1.0]
    assert np.degrees(np.arccos(-axis_w[2])) == pytest.approx(10.0)
    assert abs(axis_w[0]) < 1e-12
    yaw = attitude_to_R_cw(0, 0, 30.0)
    np.testing.assert_allclose(yaw.T @ [0, 0, 1.0], [0, 0, -1.0], atol=1e-12)   # yaw keeps nadir


def _catalogue(n=200, seed=0):
    rng = np.random.default_rng(seed)
    return Catalogue(np.arange(n), np.column_stack([rng.uniform(-900, 900, (n, 2)), np.zeros(n)]),
                     np.tile([0, 0, 1.0], (n, 1)), rng.uniform(5, 60, n))


def test_true_map_is_unchanged():
    cat = _catalogue()
    out = degrade_catalogue(cat, MapSpec(), seed=1)
    np.testing.assert_array_equal(out.centers, cat.centers)
    np.testing.assert_array_equal(out.ids, cat.ids)


def test_degraded_map_statistics_and_determinism():
    cat = _catalogue(4000)
    spec = MapSpec(position_sigma_m=3.0, diameter_sigma_frac=0.05, missing_frac=0.2, spurious_frac=0.1)
    out = degrade_catalogue(cat, spec, seed=5)
    again = degrade_catalogue(cat, spec, seed=5)
    np.testing.assert_array_equal(out.centers, again.centers)
    real = np.isin(out.ids, cat.ids)
    assert 0.77 < real.sum() / len(cat) < 0.83
    assert (~real).sum() == round(0.1 * real.sum())
    idx = np.searchsorted(cat.ids, out.ids[real])
    dxy = out.centers[real, :2] - cat.centers[idx, :2]
    assert np.std(dxy) == pytest.approx(3.0, rel=0.05)
    assert np.std(out.radii[real] / cat.radii[idx] - 1) == pytest.approx(0.05, rel=0.1)


def test_degraded_map_leaves_out_small_craters_and_spreads_spurious_ones_over_the_extent():
    cat = _catalogue(2000)
    small = degrade_catalogue(cat, MapSpec(min_diameter_m=50.0), seed=2)
    np.testing.assert_array_equal(small.ids, cat.ids[2 * cat.radii >= 50.0])
    fake = degrade_catalogue(cat, MapSpec(spurious_frac=0.5), seed=2, extent_m=1000.0)
    new = ~np.isin(fake.ids, cat.ids)
    assert new.sum() == 1000
    xy = fake.centers[new, :2]
    assert np.abs(xy).max() <= 500.0 and np.abs(xy).max() > 490.0   # uniform over the whole extent, not beyond
    np.testing.assert_array_equal(fake.normals[new], np.tile([0, 0, 1.0], (1000, 1)))
    assert set(fake.radii[new]) <= set(cat.radii)                  # drawn from the catalogue's own sizes


def test_atomic_write_leaves_nothing_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "a.json"
    write_json(target, {"x": np.float32(1.5), "bad": float("nan"), "arr": np.arange(3)})
    assert json.loads(target.read_text()) == {"x": 1.5, "bad": None, "arr": [0, 1, 2]}

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match=r"b\.bin: cannot write .*disk full"):
        atomic_write_bytes(tmp_path / "b.bin", b"123")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_written_files_get_the_umask_mode(tmp_path):
    """Reports and datasets are shared: a file is as readable as any other the user writes (not 0600)."""
    old = os.umask(0o022)
    try:
        written = [atomic_write_bytes(tmp_path / "a.bin", b"1"), write_json(tmp_path / "b.json", {"x": 1})]
    finally:
        os.umask(old)
    assert [p.stat().st_mode & 0o777 for p in written] == [0o644, 0o644]


def test_score_counts_real_but_uncatalogued_craters_as_true_detections():
    from types import SimpleNamespace

    from craternav.scenes.frames import FrameSpec
    from craternav.scenes.pipeline import score_frame

    R = attitude_to_R_cw(0, 0, 0)
    spec = FrameSpec(0, R, -R @ np.array([0, 0, 2000.0]), 45.0, 30.0, 1)
    truth = np.array([[100, 100, 20, 18, 0.0]])
    real = np.array([[100, 100, 20, 18, 0.0], [400, 400, 15, 15, 0.0]])     # the second is 'obscured'
    det = np.array([[100.5, 100, 20, 18, 0.0], [400, 400.5, 15, 14, 0.0], [700, 700, 30, 30, 0.0]])
    nav = {"detections": SimpleNamespace(ellipses=det),
           "identification": SimpleNamespace(matches={0: 7}, pose=None, reason="test", mode="lost_in_space"),
           "t_detect_s": 0.0, "t_identify_s": 0.0}
    row = score_frame(spec, np.array([7]), truth, nav, 20.0, real)
    assert row["recall"] == 1.0 and row["precision"] == pytest.approx(2 / 3)
    assert row["n_correct_ids"] == 1 and row["pose_ok"] is False and row["status"] == "test"
    # An identification is right on its crater's own rim, also one the frame truth leaves out (here the second,
    # as one cut by the border would be), and wrong elsewhere.
    nav["identification"].matches = {0: 7, 1: 8, 2: 8}
    assert score_frame(spec, np.array([7]), truth, nav, 20.0, real, np.array([7, 8]))["n_correct_ids"] == 2
    assert score_frame(spec, np.array([7]), truth, nav, 20.0, real)["n_correct_ids"] == 1
    nav["identification"].matches = {0: 7}
    assert score_frame(spec, np.array([7]), truth, nav, 20.0)["precision"] == pytest.approx(1 / 3)
    # The matched rim's centre is 0.5 px off; identification used the 40 px detection.
    assert row["centre_rms_px"] == pytest.approx(0.5) and row["median_crater_px"] == pytest.approx(40.0)
    assert row["wrong_pose"] is False and "position_error_m" not in row
    # A true rim of 24 px (a = 12) that no detection finds counts against the recall; one of 18 px does not.
    more = np.vstack([truth, [[600, 200, 12, 11, 0.0]], [[800, 200, 9, 9, 0.0]]])
    row = score_frame(spec, np.array([7, 8, 9]), more, nav, 20.0, real)
    assert row["n_truth"] == 2 and row["recall"] == 0.5


@pytest.mark.parametrize("offset_m, turn_deg, wrong", [(100.0, 0.0, True), (20.0, 0.5, False), (0.0, 1.5, True)])
def test_score_measures_a_pose_against_the_truth(offset_m, turn_deg, wrong):
    """Errors in metres, per cent of altitude and degrees; wrong beyond 3 % of altitude or 1 deg."""
    from types import SimpleNamespace

    from craternav.nav.crlb import so3_exp
    from craternav.nav.pose import PoseEstimate
    from craternav.scenes.frames import FrameSpec
    from craternav.scenes.pipeline import score_frame

    R = attitude_to_R_cw(3.0, -2.0, 40.0)
    position = np.array([150.0, -60.0, 2000.0])
    spec = FrameSpec(0, R, -R @ position, 45.0, 30.0, 1)
    R_est = so3_exp(np.radians([0.0, turn_deg, 0.0])) @ R
    pose = PoseEstimate(R=R_est, t=-R_est @ (position + [0.0, offset_m, 0.0]))
    nav = {"detections": SimpleNamespace(ellipses=np.zeros((0, 5))),
           "identification": SimpleNamespace(matches={}, pose=pose, reason=None, mode="prior"), "t_detect_s": 0.0,
           "t_identify_s": 0.0}
    row = score_frame(spec, np.zeros(0, int), np.zeros((0, 5)), nav, 20.0)
    assert row["pose_ok"] is True and row["status"] == "ok" and row["mode"] == "prior"
    assert row["position_error_m"] == pytest.approx(offset_m, abs=1e-6)
    assert row["position_error_pct_alt"] == pytest.approx(100 * offset_m / 2000, abs=1e-6)
    assert row["attitude_error_deg"] == pytest.approx(turn_deg, abs=1e-6)
    assert row["wrong_pose"] is wrong


def test_summary_counts_wrong_poses_and_averages_each_figure_of_its_own():
    from types import SimpleNamespace

    from craternav.scenes.runner import summarise

    rows = [{"frame": k, "status": s, "sun_elevation_deg": el, "pose_ok": ok, "wrong_pose": w, "recall": rc,
             "precision": pr, "position_error_m": pe} for k, (s, el, ok, w, rc, pr, pe) in enumerate([
                 ("ok", 30.0, True, False, 0.9, 0.5, 2.0), ("ok", 30.0, True, True, 0.7, 0.7, 400.0),
                 ("no pose", 5.0, False, False, 0.1, 0.9, None),
                 ("error: boom", 30.0, False, False, None, None, None)])]
    summary = summarise(rows, 2.0, SimpleNamespace(name="s", seed=1))
    assert summary["failed_frames"] == 1 and summary["frames_per_s"] == 2.0
    every, band = summary["all"], summary["sun_elevation_15_60"]
    assert (every["frames"], every["pose_rate"], every["wrong_poses"]) == (4, 0.5, 1)
    assert every["mean_recall"] == pytest.approx(1.7 / 3) and every["mean_precision"] == pytest.approx(2.1 / 3)
    assert every["median_position_error_m"] == pytest.approx(201.0)
    assert (band["frames"], band["pose_rate"], band["wrong_poses"]) == (3, pytest.approx(2 / 3), 1)
    assert band["mean_precision"] == pytest.approx(0.6)
    # The band holds its ends: the default scene's 15 and 60 deg frames are in it.
    ends = summarise([dict(rows[0], sun_elevation_deg=el) for el in (14.9, 15.0, 60.0, 60.1)], 1.0,
                     SimpleNamespace(name="s", seed=1))
    assert ends["sun_elevation_15_60"]["frames"] == 2


def test_pose_prior_is_drawn_around_the_truth_with_its_sigmas():
    from craternav.nav.crlb import rotation_angle
    from craternav.scenes.config import NavSpec
    from craternav.scenes.frames import FrameSpec
    from craternav.scenes.pipeline import _pose_prior

    R = attitude_to_R_cw(2.0, -1.0, 30.0)
    spec = FrameSpec(0, R, -R @ np.array([100.0, -50.0, 2000.0]), 45.0, 30.0, 1)
    nav = NavSpec(prior="truth", prior_position_sigma_m=20.0, prior_attitude_sigma_deg=0.5)
    priors = [_pose_prior(spec, nav, seed) for seed in range(400)]
    offsets = np.array([-p.R_cw.T @ p.t_cw - spec.position for p in priors])
    angles = np.degrees([rotation_angle(p.R_cw, R) for p in priors])
    assert np.std(offsets) == pytest.approx(20.0, rel=0.1) and np.abs(offsets.mean(0)).max() < 3.0
    assert np.sqrt(np.mean(angles ** 2)) == pytest.approx(0.5 * np.sqrt(3), rel=0.1)
    assert np.allclose(np.diag(priors[0].covariance), [20.0**2] * 3 + [np.radians(0.5) ** 2] * 3)


def test_previous_prior_carries_the_last_estimate_by_the_true_motion():
    from craternav.nav.crlb import rotation_angle, so3_exp
    from craternav.nav.pose import PoseEstimate
    from craternav.scenes.config import NavSpec
    from craternav.scenes.frames import FrameSpec
    from craternav.scenes.pipeline import _pose_prior

    R0, R1 = attitude_to_R_cw(2.0, -1.0, 30.0), attitude_to_R_cw(-3.0, 4.0, 80.0)
    p0, p1 = np.array([100.0, -50.0, 2000.0]), np.array([60.0, 10.0, 1500.0])
    last, spec = FrameSpec(0, R0, -R0 @ p0, 45.0, 30.0, 1), FrameSpec(1, R1, -R1 @ p1, 45.0, 30.0, 2)
    # The last estimate is 7 m east of the truth and turned 0.3 deg about the camera's own x axis.
    err_w = np.radians([0.3, 0.0, 0.0])
    R_est, p_est = so3_exp(err_w).T @ R0, p0 + [7.0, 0.0, 0.0]
    cov = np.diag([4.0, 4.0, 9.0, 1e-6, 2e-6, 3e-6])
    estimate = PoseEstimate(R=R_est, t=-R_est @ p_est, covariance=cov)
    tight = NavSpec(prior="previous", prior_position_sigma_m=1e-6, prior_attitude_sigma_deg=1e-6)
    prior = _pose_prior(spec, tight, 5, (last, estimate))
    # Carried by the true motion, the prior keeps the estimate's errors: 7 m east, and the same camera-frame
    # turn, which the motion rotates with the camera.
    assert np.allclose(-prior.R_cw.T @ prior.t_cw, p1 + [7.0, 0.0, 0.0], atol=1e-3)
    dR = R1 @ R0.T
    assert rotation_angle(so3_exp(dR @ err_w) @ prior.R_cw, R1) < 1e-6
    assert np.allclose(prior.covariance[:3, :3], cov[:3, :3], atol=1e-9)
    assert np.allclose(prior.covariance[3:, 3:], dR @ cov[3:, 3:] @ dR.T, atol=1e-9)
    assert _pose_prior(spec, tight, 5, None) is None
    # Dead reckoning's own error, drawn from the configured sigmas, lies on top and widens the covariance.
    loose = NavSpec(prior="previous", prior_position_sigma_m=20.0, prior_attitude_sigma_deg=0.5)
    offsets = np.array([-q.R_cw.T @ q.t_cw - p1 - [7.0, 0, 0]
                        for q in (_pose_prior(spec, loose, s, (last, estimate)) for s in range(300))])
    assert np.std(offsets) == pytest.approx(20.0, rel=0.15)
    assert np.allclose(np.diag(_pose_prior(spec, loose, 5, (last, estimate)).covariance)[:3], 400.0 + np.diag(cov)[:3])


def test_tracker_hands_each_frame_the_last_accepted_estimate():
    from types import SimpleNamespace

    from craternav.scenes.runner import Tracker

    seen = []

    def task(spec, *args, previous=None):
        seen.append(previous)
        pose = None if spec in (1, 3) else f"pose{spec}"
        return spec, {}, {"identification": SimpleNamespace(pose=pose)}, 0.0, None

    tracker = Tracker(task)
    for spec in range(5):
        tracker(spec, "scene", "terrain", True, False)
    # Frames 1 and 3 have no pose: the frames after them get the last pose before.
    assert seen == [None, (0, "pose0"), (0, "pose0"), (2, "pose2"), (2, "pose2")]


def test_pose_rate_by_counts_the_frames_with_a_pose_per_value(tmp_path):
    from craternav.scenes.pipeline import write_results
    from craternav.scenes.report import pose_rate_by, write_report

    rows = [{"sun_elevation_deg": el, "sun_azimuth_deg": az, "pose_ok": ok, "n_correct_ids": n}
            for el, az, ok, n in [(5.0, 0.0, False, 0), (5.0, 90.0, True, 7), (45.0, 0.0, True, 30),
                                  (45.0, 90.0, True, 28), (float("nan"), 0.0, True, 3)]]
    values, rate, count = pose_rate_by(rows, "sun_elevation_deg")
    np.testing.assert_array_equal(values, [5.0, 45.0])
    np.testing.assert_array_equal(rate, [0.5, 1.0])
    np.testing.assert_array_equal(count, [2, 2])
    values, rate, count = pose_rate_by(rows, "sun_azimuth_deg")
    np.testing.assert_allclose(rate, [2 / 3, 1.0])
    assert len(pose_rate_by([], "altitude_m")[0]) == 0
    # Errors, detection and pose rate are plotted against what a run varies, and the elevation x azimuth grid where
    # both vary: a sun sweep gets the errors against elevation and azimuth, attitude and detection against
    # elevation, the two rates and the grid (7), a run that varies nothing none of them; both get the errors
    # against crater size and the stage times.
    pages = {}
    for name, suns in (("sweep", [(0, 5), (90, 5), (0, 45), (90, 45)]), ("fixed", [(0, 30)] * 4)):
        out = tmp_path / name
        out.mkdir()
        (out / "summary.json").write_text(json.dumps({"scene": name, "frames": 4}))
        cells = [{"frame": k, "status": "ok", "altitude_m": 2000, "sun_azimuth_deg": az, "sun_elevation_deg": el,
                  "n_correct_ids": 10 + k, "pose_ok": k != 0} for k, (az, el) in enumerate(suns)]
        write_results(out, cells)
        pages[name] = write_report(out).read_text()
    assert pages["sweep"].count("data:image/png;base64,") == pages["fixed"].count("data:image/png;base64,") + 7


def _run_dir(tmp_path, name, elevations, posed):
    """A run's results.csv and summary.json (from the runner's own summarise) for frames at these sun elevations."""
    from types import SimpleNamespace

    from craternav.scenes.pipeline import write_results
    from craternav.scenes.runner import summarise

    out = tmp_path / name
    out.mkdir()
    rows = [{"frame": k, "status": "ok" if ok else "no pose", "altitude_m": 2000.0, "sun_azimuth_deg": 0.0,
             "sun_elevation_deg": el, "pose_ok": ok, "wrong_pose": False} for k, (el, ok) in
            enumerate(zip(elevations, posed))]
    write_results(out, rows)
    write_json(out / "summary.json", summarise(rows, 1.0, SimpleNamespace(name=name, seed=1)))
    return out


@pytest.mark.parametrize("name, text, match", [
    ("summary.json", '{\n"frames": 1,}', r"summary\.json: not valid JSON \(.*line 2 column 13"),
    ("summary.json", "[1, 2]", r"summary\.json: expected a JSON object, got list"),
    ("summary.json", '{"sun_elevation_15_60": 0.5}', r"summary\.json: sun_elevation_15_60: expected an object"),
    ("summary.json", '{"wall_s": "long"}', r"summary\.json: wall_s: expected a number or null"),
    ("results.csv", "a,b\n1,2\n", r"results\.csv: missing column\(s\) frame, status, pose_ok, .*t_identify_s;"),
    ("results.csv", b"\xff\xfe\n", r"results\.csv: not UTF-8 text"),
    ("results.csv", (2, "recall", "high"), r"results\.csv: line 3, column recall: expected a number, got 'high'"),
    ("results.csv", (1, "pose_ok", "yes"), r"results\.csv: line 2, column pose_ok: expected True or False, got 'yes'"),
    ("results.csv", (1, "frame", ""),
     r"results\.csv: line 2, column frame: expected a frame number \(an integer >= 0\), got ''"),
    ("results.csv", (1, "frame", "inf"), r"results\.csv: line 2, column frame: expected a frame number .*got 'inf'"),
    ("results.csv", (2, "frame", "nan"), r"results\.csv: line 3, column frame: expected a frame number .*got 'nan'"),
    ("results.csv", (1, "frame", "-1"), r"results\.csv: line 2, column frame: expected a frame number"),
    ("results.csv", (1, "frame", "1.5"), r"results\.csv: line 2, column frame: expected a frame number"),
    ("frames/000000.json", "{", r"000000\.json: not valid JSON"),
    ("frames/000000.json", "{}", r"000000\.json: expected the key 'image'"),
])
def test_report_rejects_a_bad_input_naming_the_file_and_writes_nothing(tmp_path, name, text, match):
    out = _run_dir(tmp_path, "run", [30.0, 30.0], [True, True])
    if isinstance(text, tuple):  # (line index, column, value): one cell spoiled in a results.csv otherwise whole
        row, column, value = text
        lines = [line.split(",") for line in (out / name).read_text().splitlines()]
        lines[row][lines[0].index(column)] = value
        text = "".join(",".join(cells) + "\n" for cells in lines)
    (out / name).parent.mkdir(exist_ok=True)
    (out / name).write_bytes(text if isinstance(text, bytes) else text.encode())
    from craternav.scenes.report import write_report

    with pytest.raises(ValueError, match=match) as info:
        write_report(out)
    assert str(out / name) in str(info.value) and "\n" not in str(info.value)
    # No report.html, and no temporary beside it.
    assert not [p.name for p in out.iterdir() if p.suffix not in (".csv", ".json") and p.name != "frames"]


def test_report_says_none_and_n_a_rather_than_empty_tables_and_zeros(tmp_path):
    from craternav.scenes.report import write_report

    # Every frame below 15 deg and with a pose: the band has no frames (its pose rate is null, not 0) and
    # there are no frames without a pose.
    low = _run_dir(tmp_path, "low", [5.0, 10.0], [True, True])
    assert json.loads((low / "summary.json").read_text())["sun_elevation_15_60"]["pose_rate"] is None
    page = write_report(low).read_text()
    band = [row.split("</td><td>")[2] for row in page.split("<tr><td>")[1:10]]
    assert band == ["0"] + ["n/a"] * 8
    assert "none: every frame has a pose" in page and "<th>status</th>" not in page
    assert "median seconds per frame: n/a." in page  # no stage timed
    # In the band, and one frame without a pose: figures, and the table of that frame.
    mid = _run_dir(tmp_path, "mid", [30.0, 30.0], [True, False])
    page = write_report(mid).read_text()
    band = [row.split("</td><td>")[2] for row in page.split("<tr><td>")[1:10]]
    assert band[:3] == ["2", "0.5", "0"] and "n/a" not in band
    assert "none: every frame" not in page and "<tr><td>1</td><td>no pose</td></tr>" in page
    # A long list is cut, and says so.
    page = write_report(_run_dir(tmp_path, "many", [30.0] * 51, [False] * 51)).read_text()
    assert "the first 50 of 51" in page and page.count("<td>no pose</td>") == 50


def _frame_run(tmp_path, frame=None, drawn=None):
    """A run folder (results.csv, summary.json) with one whole frame: its PNG, JSON and drawn rims; ``frame``
    updates the JSON's keys (or, as text, replaces the JSON) and ``drawn`` replaces the drawn rims' CSV text."""
    import cv2

    out = _run_dir(tmp_path, "run", [30.0], [True])
    (out / "frames").mkdir()
    cv2.imwrite(str(out / "frames" / "000000.png"), np.full((64, 80), 1000, np.uint16))
    ellipse = [40.0, 30.0, 12.0, 8.0, 0.3]
    meta = frame if isinstance(frame, str) else {
        "image": "000000.png", "craters": [{"id": 7, "ellipse": ellipse}], "detections": [ellipse],
        "craters_drawn": "000000.drawn.csv", **(frame or {})}
    (out / "frames" / "000000.json").write_text(meta if isinstance(meta, str) else json.dumps(meta))
    (out / "frames" / "000000.drawn.csv").write_text(drawn or "id,x,y,a,b,theta,surviving\n7,40,30,12,8,0.3,1\n"
                                                              "8,70,10,20,6,-0.5,0\n")
    return out


_NOT_ELLIPSE = r"expected 5 finite numbers with a >= b > 0, got "


@pytest.mark.parametrize("frame, match", [
    ({"craters": 5}, r"craters: expected a list of \{\"id\", \"ellipse\"\} objects, got 5"),
    ({"craters": None}, r"craters: expected a list"),
    ({"craters": [[1, 2]]}, r"craters\[0\]: expected an object with an integer or text 'id'"),
    ({"craters": [{"ellipse": [1, 1, 1, 1, 0]}]}, r"craters\[0\]: expected an object with an integer or text 'id'"),
    ({"craters": [{"id": True, "ellipse": [1, 1, 1, 1, 0]}]}, r"craters\[0\]: expected an object"),
    ({"craters": [{"id": 1}]}, r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE + "None"),
    ({"craters": [{"id": 1, "ellipse": [1, 1, 1, 1, 0]}, {"id": 2, "ellipse": [1, 2]}]},
     r"craters\[1\]\.ellipse: " + _NOT_ELLIPSE + r"\[1, 2\]"),
    ({"craters": [{"id": 1, "ellipse": "1 2 3 4 5"}]}, r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE),
    ({"craters": [{"id": 1, "ellipse": [1, 2, "3", 2, 0]}]}, r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE),
    ({"craters": [{"id": 1, "ellipse": [1, None, 3, 2, 0]}]}, r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE),
    ({"craters": [{"id": 1, "ellipse": [1, 2, -5, -6, 0]}]}, r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE),
    ({"craters": [{"id": 1, "ellipse": [1, 2, 3, 0, 0]}]}, r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE),
    ({"craters": [{"id": 1, "ellipse": [1, 2, 3, 4, 0]}]}, r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE),  # a < b
    ({"craters": [{"id": 1, "ellipse": [1, 2, 3, 2, float("nan")]}]}, r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE),
    ({"detections": [[1, 2]]}, r"detections\[0\]: " + _NOT_ELLIPSE + r"\[1, 2\]"),
    ({"detections": 5}, r"detections: expected a list of ellipses, got 5"),
    ({"detections": 0}, r"detections: expected a list of ellipses, got 0"),
    ({"image": 5}, r"image: expected the name of an existing file beside the JSON, got 5"),
    ({"image": "nothere.png"}, r"image: expected the name of an existing file .*got 'nothere.png'"),
    ({"image": ""}, r"image: expected the name of an existing file"),  # the folder itself
    ("[1, 2]", r"expected the key 'image'"),
    ('{"image": "000000.png", "craters": [{"id": 1, "ellipse": [1, 2, 1' + "0" * 400 + ', 2, 0]}]}',
     r"craters\[0\]\.ellipse: " + _NOT_ELLIPSE),  # an integer no float holds
])
def test_coco_and_report_name_the_frame_and_key_of_a_corrupt_frame_json(tmp_path, frame, match):
    from craternav.scenes.coco import write_coco
    from craternav.scenes.report import write_report

    out = _frame_run(tmp_path, frame)
    for write in (write_coco, write_report):
        with pytest.raises(ValueError, match=match) as info:
            write(out)
        assert str(out / "frames" / "000000.json") in str(info.value) and "\n" not in str(info.value)
        assert info.value.__cause__ is None or isinstance(info.value.__cause__, ValueError)
    assert not (out / "coco.json").exists() and not (out / "report.html").exists()


def test_coco_and_report_name_a_frame_json_that_is_not_utf8_or_a_file(tmp_path):
    from craternav.scenes.coco import write_coco
    from craternav.scenes.report import write_report

    out = _frame_run(tmp_path)
    frame = out / "frames" / "000000.json"
    frame.write_bytes(b'{"image": "\xff.png"}')
    for write in (write_coco, write_report):
        with pytest.raises(ValueError, match=r"000000\.json: expected JSON text, got bytes that are not UTF-8 "
                                             r"\(invalid start byte at byte 11\)"):
            write(out)
    frame.unlink()
    frame.mkdir()
    for write in (write_coco, write_report):
        with pytest.raises(ValueError, match=r"000000\.json: cannot read it \(Is a directory\)"):
            write(out)
    # A file, or nothing, in place of the folder: said so, not "summary.json: missing" nor "found none".
    for write in (write_coco, write_report):
        for where, got in ((out / "results.csv", "a file"), (tmp_path / "none", "nothing: it does not exist")):
            with pytest.raises(ValueError, match=rf"{where.name}: expected a folder \(a run.*\), got {got}$"):
                write(where)


def test_coco_and_report_take_a_whole_frame_with_text_ids_and_far_rims(tmp_path):
    from craternav.scenes.coco import write_coco
    from craternav.scenes.report import write_report

    # A rim far outside the image is a finite ellipse: the report draws the others and leaves it out.
    far = [1e300, 30.0, 12.0, 8.0, 0.3]
    out = _frame_run(tmp_path, {"craters": [{"id": "A-1", "ellipse": [40, 30, 12, 8, 0.3]}, {"id": 3, "ellipse": far}],
                                "detections": None},
                     drawn="id,x,y,a,b,theta,surviving\nA-1,40,30,12,8,0.3,1\nB-2,70,10,20,6,-0.5,0\n")
    page = write_report(out).read_text()
    assert "<figcaption>frame 000000</figcaption>" in page
    path, n_images, n_rims = write_coco(out)
    coco = json.loads(path.read_text())
    # The far rim has no part in the image to label (it once got an empty box and polygon on the border).
    assert (n_images, n_rims) == (1, 1) and coco["images"][0]["file_name"] == "frames/000000.png"
    assert [a["crater_id"] for a in coco["annotations"]] == ["A-1"]
    assert (coco["images"][0]["width"], coco["images"][0]["height"]) == (80, 64)
    drawn = json.loads(write_coco(out, rims="drawn")[0].read_text())["annotations"]
    assert [(a["crater_id"], a["surviving"]) for a in drawn] == [("A-1", True), ("B-2", False)]
    # Integer ids (as the catalogue writes them) stay integers.
    (tmp_path / "int").mkdir()
    out = _frame_run(tmp_path / "int")
    drawn = json.loads(write_coco(out, rims="drawn")[0].read_text())["annotations"]
    assert [(a["crater_id"], a["ellipse"]) for a in drawn] == [(7, [40, 30, 12, 8, 0.3]), (8, [70, 10, 20, 6, -0.5])]


def test_report_names_a_frame_whose_image_is_damaged_and_goes_on_without_it(tmp_path, capfd):
    """A frame PNG cut short: one note naming the frame and why (nothing from the PNG codec itself), and a page
    without that frame's picture."""
    from craternav.scenes.report import write_report

    out = _frame_run(tmp_path)
    png = out / "frames" / "000000.png"
    png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])
    with pytest.warns(UserWarning, match=r"000000\.json: its image is left out of the report's sample frames "
                                         r"\(image: expected a decodable image file, could not decode"):
        page = write_report(out).read_text()
    assert "<figcaption>frame 000000</figcaption>" not in page
    assert capfd.readouterr().err == ""


def test_report_sample_frames_colour_each_rim_and_detection_by_what_it_is(tmp_path):
    """The frame truth green; the other drawn rims (obscured, cut by the border) orange; a detection blue on a drawn
    rim and red on none. Without its drawn rims a frame's detections are matched to the frame truth."""
    import base64

    import cv2

    from craternav.scenes.report import OVERLAY_COLOURS, _frame_overlay

    truth, obscured, nothing = [20.0, 20.0, 10.0, 9.0, 0.0], [58.0, 20.0, 11.0, 10.0, 0.0], [40.0, 48.0, 10.0, 10.0, 0.0]
    drawn = "id,x,y,a,b,theta,surviving\n7,20,20,10,9,0,1\n8,58,20,11,10,0,0\n"

    def colours(out, where):
        png = base64.b64decode(_frame_overlay(out / "frames" / "000000.json"))
        rgb = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(int)
        names = list(OVERLAY_COLOURS)
        palette = np.array([OVERLAY_COLOURS[n] for n in names])
        # The colour nearest the brightest pixel about each rim's rightmost point (the line is 1-2 px wide).
        got = []
        for x, y, a, _, _ in where:
            patch = rgb[int(y) - 1:int(y) + 2, int(x + a) - 1:int(x + a) + 2].reshape(-1, 3)
            pixel = patch[np.argmax(patch.sum(axis=1))]
            got.append(names[int(np.argmin(np.abs(palette - pixel).sum(axis=1)))])
        return got

    for name in "abc":
        (tmp_path / name).mkdir()
    out = _frame_run(tmp_path / "a", {"craters": [{"id": 7, "ellipse": truth}], "detections": [obscured, nothing]},
                     drawn)
    assert colours(out, [truth, obscured, nothing]) == ["frame truth", "detection on a drawn rim", "detection on none"]
    out = _frame_run(tmp_path / "b", {"craters": [{"id": 7, "ellipse": truth}], "detections": [nothing]}, drawn)
    assert colours(out, [obscured]) == ["other drawn rim"]
    # An earlier render's frame has no drawn rims: the detection on the truth is on a rim, the other on none.
    out = _frame_run(tmp_path / "c", {"craters": [{"id": 7, "ellipse": truth}], "detections": [truth, obscured],
                                      "craters_drawn": None})
    assert colours(out, [truth, obscured]) == ["detection on a drawn rim", "detection on none"]


@pytest.mark.parametrize("cell, match", [
    ("x=", r"row 2, column x: expected a number, got ''"),
    ("a=wide", r"row 2, column a: expected a number, got 'wide'"),
    ("a=-5", r"row 2, column a: expected a finite number > 0, got '-5'"),
    ("b=0", r"row 2, column b: expected a finite number > 0, got '0'"),
    ("b=13", r"row 2, column b: expected a number <= a, got '13'"),
    ("theta=inf", r"row 2, column theta: expected a finite number, got 'inf'"),
    ("id=", r"row 2, column id: expected an id, got ''"),
    ("surviving=yes", r"row 2, column surviving: expected 0 or 1, got 'yes'"),
    ("surviving=01", r"row 2, column surviving: expected 0 or 1, got '01'"),
    (b"\xff", r"000000\.drawn\.csv: expected CSV text, got bytes that are not UTF-8"),
])
def test_coco_names_the_row_and_column_of_a_bad_drawn_rim(tmp_path, cell, match):
    from craternav.scenes.coco import write_coco

    if isinstance(cell, bytes):
        drawn = None
    else:
        column, value = cell.split("=")
        header = ["id", "x", "y", "a", "b", "theta", "surviving"]
        row = ["7", "40", "30", "12", "8", "0.3", "1"]
        row[header.index(column)] = value
        drawn = ",".join(header) + "\n" + ",".join(row) + "\n"
    out = _frame_run(tmp_path, drawn=drawn)
    if drawn is None:
        (out / "frames" / "000000.drawn.csv").write_bytes(b"id,x,y,a,b,theta,surviving\n" + cell + b"\n")
    assert write_coco(out)[2] == 1  # the frame truth reads no drawn rims
    with pytest.raises(ValueError, match=match) as info:
        write_coco(out, rims="drawn", out=tmp_path / "drawn.json")
    assert str(out / "frames" / "000000.drawn.csv") in str(info.value)
    assert not (tmp_path / "drawn.json").exists()
