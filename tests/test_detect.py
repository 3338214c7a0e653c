"""Crater detection on synthetic frames with exact rims, on a real lunar image, and on bad input."""

import math
import os
import re
import threading

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from craternav.nav.adapt import adapt_verifier, rescale_rims, rim_scale_from_labels, wall_rims
from craternav.nav.centres import mirror_symmetry_shift, point_symmetry_shift
from craternav.nav.detect import (
    DetectorParams,
    detect_craters,
    estimate_sun_azimuth_image_deg,
    image_sun_azimuth_deg,
)
from craternav.nav.detections import Detections, read_detections_csv, read_labels_csv, write_detections_csv
from craternav.nav.imageio import read_image
from craternav.nav.synthetic import nadir_pose, sun_direction, synthetic_frame


def score(det: np.ndarray, gt: np.ndarray, size: int, d_min: float = 20.0):
    """Recall and precision for rims of diameter >= d_min px, and the matched centre errors.

    A detection matches a true rim when its centre is within 0.25 a_true + 1 px and its semi-major axis
    within 25 %. Recall counts true rims wholly inside the image; precision counts detections with a
    diameter >= 0.8 d_min, where a detection of any true rim (also one cut by the border or smaller than
    d_min) is not a false one.
    """
    full = (gt[:, 0] - gt[:, 2] >= 0) & (gt[:, 0] + gt[:, 2] <= size - 1) & (gt[:, 1] - gt[:, 2] >= 0) \
        & (gt[:, 1] + gt[:, 2] <= size - 1)
    big_gt = (2 * gt[:, 2] >= d_min) & full
    big_det = 2 * det[:, 2] >= 0.8 * d_min
    if len(det) == 0:
        return 0.0, 1.0, np.zeros(0)
    d = np.hypot(det[:, None, 0] - gt[None, :, 0], det[:, None, 1] - gt[None, :, 1])
    ok = (d < 0.25 * gt[None, :, 2] + 1) & (np.abs(det[:, None, 2] / gt[None, :, 2] - 1) < 0.25)
    cost = np.where(ok, d, 1e6)
    r, c = linear_sum_assignment(cost)
    m = cost[r, c] < 1e6
    r, c = r[m], c[m]
    recall = np.isin(np.flatnonzero(big_gt), c).mean() if big_gt.any() else 1.0
    fp = big_det & ~np.isin(np.arange(len(det)), r)
    precision = 1.0 - fp.sum() / max(big_det.sum(), 1)
    sel = big_gt[c]
    return recall, precision, d[r[sel], c[sel]]


CASES = [  # (sun elevation, world sun azimuth, tilt, seed): elevations 15-60, azimuths all round
    (15, 20, 0, 1), (25, 110, 15, 2), (40, 200, 0, 3), (60, 290, 20, 4), (30, 340, 10, 5), (50, 160, 0, 6),
]


@pytest.fixture(scope="module")
def frames():
    return [synthetic_frame(384, n_craters=26, diameter_px=(14, 90), sun_elevation_deg=el, sun_azimuth_deg=az,
                            tilt_deg=tilt, noise=0.015, seed=seed) for el, az, tilt, seed in CASES]


@pytest.mark.parametrize("k", range(len(CASES)))
def test_detection_with_known_sun_meets_targets(frames, k):
    fr = frames[k]
    det = detect_craters(fr.image, fr.sun_azimuth_image_deg)
    recall, precision, err = score(det.ellipses, fr.ellipses, fr.image.shape[0])
    assert recall >= 0.9
    assert precision >= 0.95
    assert np.sqrt(np.mean(err**2)) <= 1.0
    assert det.sun_azimuth_image_deg == pytest.approx(fr.sun_azimuth_image_deg)


def test_sun_azimuth_is_estimated_and_detection_still_works(frames):
    for fr in frames:
        est = estimate_sun_azimuth_image_deg(fr.image)
        diff = (est - fr.sun_azimuth_image_deg + 180) % 360 - 180
        assert abs(diff) < 10, (est, fr.sun_azimuth_image_deg)
    fr = frames[1]
    det = detect_craters(fr.image)
    recall, precision, _ = score(det.ellipses, fr.ellipses, fr.image.shape[0])
    assert recall >= 0.9 and precision >= 0.95


def test_sun_sign_is_found_on_a_reduced_image():
    # Frames over 400 px are reduced before the sun estimate; a sign chosen by the verifier's scores went
    # wrong on this one (174 deg off), as the verifier never sees a wrong sun in training.
    fr = synthetic_frame(512, n_craters=22, diameter_px=(14, 110), sun_elevation_deg=30, sun_azimuth_deg=160,
                         tilt_deg=25, noise=0.015, seed=106)
    diff = (estimate_sun_azimuth_image_deg(fr.image) - fr.sun_azimuth_image_deg + 180) % 360 - 180
    assert abs(diff) < 10


def test_wrong_sun_side_finds_almost_nothing(frames):
    # Hills, not bowls, under the opposite sun: the lit/shadow pairing is what makes a crater.
    fr = frames[0]
    right = detect_craters(fr.image, fr.sun_azimuth_image_deg)
    wrong = detect_craters(fr.image, fr.sun_azimuth_image_deg + 180)
    assert len(wrong) < 0.4 * len(right)
    recall_wrong, _, _ = score(wrong.ellipses, fr.ellipses, fr.image.shape[0])
    assert recall_wrong < 0.2


def test_uncertainties_are_calibrated(frames):
    z = []
    for fr in frames[:4]:
        det = detect_craters(fr.image, fr.sun_azimuth_image_deg)
        gt = fr.ellipses
        d = np.hypot(det.ellipses[:, None, 0] - gt[None, :, 0], det.ellipses[:, None, 1] - gt[None, :, 1])
        j = np.argmin(d, axis=1)
        ok = d[np.arange(len(det)), j] < 0.25 * gt[j, 2]
        z.append((det.ellipses[ok, :2] - gt[j[ok], :2]) / det.sigma[ok, :2])
    zrms = np.sqrt(np.mean(np.concatenate(z) ** 2))
    assert 0.3 < zrms < 2.0


def test_image_dtypes_and_scales_give_the_same_detections(frames):
    fr = frames[2]
    f = detect_craters(fr.image, fr.sun_azimuth_image_deg)
    u16 = detect_craters((fr.image * 65535).astype(np.uint16), fr.sun_azimuth_image_deg)
    u8 = detect_craters((fr.image * 255).round().astype(np.uint8), fr.sun_azimuth_image_deg)
    assert abs(len(u16) - len(f)) <= 1 and abs(len(u8) - len(f)) <= 2
    for other in (u16, u8):
        recall, precision, _ = score(other.ellipses, fr.ellipses, fr.image.shape[0])
        assert recall >= 0.9 and precision >= 0.95


def test_wide_values_lose_no_contrast_to_float32(frames):
    """float64 and 64-bit integer images beyond float32's range, or with a large offset, keep their craters."""
    fr = frames[2]
    im = fr.image.astype(np.float64)
    for wide in (im * 1e39, im * 1e-46, im + 1e12, (im * 4000).astype(np.int64) + 2**40):
        recall, precision, _ = score(detect_craters(wide, fr.sun_azimuth_image_deg).ellipses, fr.ellipses, 384)
        assert recall >= 0.9 and precision >= 0.95


def test_a_clipped_top_or_hot_pixels_leave_the_craters_found(frames):
    """A saturated patch over 0.5 % of the image, or scattered hot pixels, once squeezed the scene into a sliver
    of the intensity scale, or took the candidate budget: no crater was found."""
    fr = frames[2]
    patch = fr.image.astype(np.float64)
    patch[:40, :40] = 16 * patch.max()  # 1.1 % of the image, clipped
    hot = fr.image.astype(np.float64)
    hot[np.random.default_rng(1).random(hot.shape) < 0.002] = 1e7
    for image in (patch, hot):
        recall, precision, _ = score(detect_craters(image, fr.sun_azimuth_image_deg).ellipses, fr.ellipses, 384)
        assert recall >= 0.9 and precision >= 0.95


def test_min_diameter_is_respected(frames):
    det = detect_craters(frames[0].image, frames[0].sun_azimuth_image_deg, min_diameter_px=30)
    assert len(det) > 0 and np.all(2 * det.ellipses[:, 2] >= 0.8 * 30)


def test_a_higher_min_score_keeps_exactly_the_detections_that_score_above_it(frames):
    """Duplicates are suppressed best score first, after the threshold, so a rim below it never suppresses one above
    it: under a given sun, the detections of ``min_score=0.7`` are those of a lower threshold that score >= 0.7.
    The benchmarks' precision-recall curves are drawn from one search at the lowest threshold by this."""
    fr = frames[0]
    low = detect_craters(fr.image, fr.sun_azimuth_image_deg, min_score=0.05)
    shipped = detect_craters(fr.image, fr.sun_azimuth_image_deg, min_score=0.7)
    assert len(low) > len(shipped) > 0
    kept = low.subset(low.score >= 0.7)
    for k in ("ellipses", "sigma", "score"):
        np.testing.assert_array_equal(getattr(kept, k), getattr(shipped, k))


def test_edge_drawing_baseline_runs_and_finds_closed_rims(frames):
    fr = frames[5]  # high sun: rims are closed edges, what Edge Drawing can see
    det = detect_craters(fr.image, method="edge_drawing")
    assert isinstance(det, Detections) and len(det) > 0
    recall, _, _ = score(det.ellipses, fr.ellipses, fr.image.shape[0])
    assert recall > 0.2
    assert np.all(det.ellipses[:, 2] >= det.ellipses[:, 3])


def test_image_sun_azimuth_of_a_nadir_camera():
    R, t = nadir_pose(1000.0)
    K = np.array([[500.0, 0, 255.5], [0, 500.0, 255.5], [0, 0, 1]])
    # Image +u is east and +v is south at zero yaw: a sun in the east is at 0 deg, in the north at -90.
    assert image_sun_azimuth_deg(sun_direction(90, 30), K, R, t) == pytest.approx(0.0, abs=1e-6)
    assert image_sun_azimuth_deg(sun_direction(0, 30), K, R, t) == pytest.approx(-90.0, abs=1e-6)


def test_real_lunar_image_runs_and_finds_plausible_craters():
    data = pytest.importorskip("skimage.data")
    img = data.moon()
    det = detect_craters(img)
    # No labels: the big fresh crater (upper left, ~50 px across) must be found, lit from the left.
    assert len(det) >= 5
    assert abs((det.sun_azimuth_image_deg - 180 + 180) % 360 - 180) < 30
    big = np.hypot(det.ellipses[:, 0] - 120, det.ellipses[:, 1] - 88) < 8
    assert np.any(big & (det.ellipses[:, 2] > 20))
    assert np.all(np.isfinite(det.sigma)) and np.all(det.score > 0)


# ------------------------------------------------------------------------------- bad input, files


@pytest.mark.parametrize("image", [np.zeros((0, 0)), np.zeros((0, 10)), np.full((64, 64), 7.0),
                                   np.zeros((64, 64), np.uint8), np.ones((5, 5)), np.full((64, 64), np.nan),
                                   np.where(np.eye(64) > 0, 3.0, np.inf)])
def test_empty_constant_tiny_or_no_data_images_give_no_detections(image):
    det = detect_craters(image)
    assert len(det) == 0 and det.ellipses.shape == (0, 5)


def test_no_data_pixels_are_left_out_and_the_craters_beside_them_kept(tmp_path):
    # A map-projected tile's outside (a diagonal band of NaN), a gap of inf: the craters clear of them are found
    # as in the whole image, and nothing is reported in or at them.
    fr = synthetic_frame(512, n_craters=30, diameter_px=(16, 90), sun_elevation_deg=30, sun_azimuth_deg=70, seed=3)
    yy, xx = np.mgrid[:512, :512]
    band, gap = np.abs(xx + 0.3 * yy - 330) < 45, (xx - 120) ** 2 + (yy - 400) ** 2 < 50 ** 2
    img = fr.image.copy()
    img[band], img[gap] = np.nan, np.inf
    full = detect_craters(fr.image, fr.sun_azimuth_image_deg)
    part = detect_craters(img, fr.sun_azimuth_image_deg)
    from scipy.ndimage import distance_transform_edt

    clearance = distance_transform_edt(~(band | gap))
    at = lambda e: clearance[np.rint(e[:, 1]).astype(int).clip(0, 511), np.rint(e[:, 0]).astype(int).clip(0, 511)]
    assert len(part) > 0 and np.all(at(part.ellipses) > part.ellipses[:, 2])
    clear_truth = fr.ellipses[at(fr.ellipses) > fr.ellipses[:, 2] + 1]
    r_full, p_full, _ = score(full.ellipses[at(full.ellipses) > full.ellipses[:, 2] + 1], clear_truth, 512)
    r_part, p_part, _ = score(part.ellipses, clear_truth, 512)
    assert r_part >= r_full - 0.05 and r_part >= 0.9 and p_part >= 0.95
    # The same from a file: a float .npy keeps its NaN for the detector.
    np.save(tmp_path / "tile.npy", img)
    assert np.isnan(read_image(tmp_path / "tile.npy")).sum() == (band & ~gap).sum()


def test_the_callers_image_is_left_as_it_was():
    # The detector normalises in place, on its own float32 copy: never on the caller's float32 array.
    fr = synthetic_frame(256, n_craters=8, diameter_px=(16, 60), sun_elevation_deg=30, sun_azimuth_deg=70, seed=3)
    for img in (fr.image.astype(np.float32), np.where(np.arange(256) < 40, np.nan, fr.image).astype(np.float32)):
        kept = img.copy()
        assert len(detect_craters(img, fr.sun_azimuth_image_deg)) > 0 and len(detect_craters(img)) > 0
        np.testing.assert_array_equal(img, kept)


@pytest.mark.parametrize("k", [5, 8, 10, 11])
def test_the_sun_is_estimated_beside_a_large_no_data_region(k):
    # Half the frame no-data: the nearest-pixel fill's streaks made rims under either sun, and these four
    # estimates came out 120-175 deg off before only the candidates clear of the fill took part.
    fr = synthetic_frame(512, n_craters=30, diameter_px=(16, 90), sun_elevation_deg=20 + 4 * k, sun_azimuth_deg=30 * k,
                         noise=0.015, roughness=0.06, seed=200 + k)
    img = fr.image.copy()
    img[:, 256:] = np.nan
    diff = (estimate_sun_azimuth_image_deg(img) - fr.sun_azimuth_image_deg + 180) % 360 - 180
    assert abs(diff) < 10


def test_a_crater_cut_by_no_data_is_not_reported():
    # Its rim fit and features would read the fill as flat ground: on rendered frames with no-data bands, 25 %
    # of such detections were false. Two of these four rims, cut 0.6 radii from their centre, are still found
    # without the filter.
    fr = synthetic_frame(512, n_craters=30, diameter_px=(16, 90), sun_elevation_deg=30, sun_azimuth_deg=70, seed=3)
    full = detect_craters(fr.image, fr.sun_azimuth_image_deg)
    for x, y, a in fr.ellipses[np.argsort(-fr.ellipses[:, 2])[:4], :3]:
        img = fr.image.copy()
        if x > 256:
            img[:, int(x + 0.6 * a):] = np.nan
        else:  # the larger part of the image is kept
            img[:, :int(x - 0.6 * a) + 1] = np.nan
        at_it = lambda det: np.hypot(det.ellipses[:, 0] - x, det.ellipses[:, 1] - y) < 0.25 * a
        part = detect_craters(img, fr.sun_azimuth_image_deg)
        assert at_it(full).sum() == 1 and not at_it(part).any() and len(part) >= 5


@pytest.mark.parametrize("image", [np.zeros((8, 8, 3)), np.array(["a", "b"]), np.zeros((8, 8), complex),
                                   None, [[object()]]])
def test_wrong_arrays_raise_a_clear_error(image):
    with pytest.raises(ValueError, match="image"):
        detect_craters(image)


def test_rims_larger_than_the_image_are_not_searched_for():
    """A smallest diameter beyond what the image can hold finds nothing, at once (its scale space would take
    minutes and gigabytes), and says so; adaptation, which needs candidates, refuses it."""
    img = np.random.default_rng(0).random((64, 64))
    with pytest.warns(RuntimeWarning, match="min_diameter_px 1e\\+09 is larger than any rim searched in a 64 x 64"):
        det = detect_craters(img, 30.0, min_diameter_px=1e9)
    assert len(det) == 0
    with pytest.raises(ValueError, match="larger than any rim"):
        adapt_verifier(img, [[32, 32]], [20], 30.0, params=DetectorParams(min_diameter_px=1e9))


def test_bad_parameters_raise():
    img = np.zeros((32, 32))
    with pytest.raises(ValueError, match="method"):
        detect_craters(img, method="hough")
    with pytest.raises(ValueError, match="sun_azimuth_image_deg"):
        detect_craters(img, sun_azimuth_image_deg=float("nan"))
    with pytest.raises(ValueError, match="min_diameter_px"):
        DetectorParams(min_diameter_px=1)
    with pytest.raises(ValueError, match="mirror_symmetry"):
        DetectorParams(mirror_symmetry="yes")
    with pytest.raises(TypeError):
        detect_craters(img, no_such_parameter=3)
    with pytest.raises(ValueError, match="max_candidates"):
        DetectorParams(max_candidates=600.5)
    # A whole number given as a float (a TOML or JSON value) is the integer.
    whole = DetectorParams(max_candidates=600.0, n_rays=64.0)
    assert whole == DetectorParams() and type(whole.max_candidates) is int and type(whole.n_rays) is int


@pytest.mark.parametrize("field, value", [
    ("max_diameter_px", 10.0), ("min_score", 1.5), ("min_axis_ratio", 0.0), ("response_threshold", 0.0),
    ("smoothing_px", 6.0), ("n_rays", 8), ("n_rays", 32.5), ("max_candidates", 0), ("rank_window", 2.0),
    ("rank_window", float("inf"))])
def test_each_bad_parameter_is_named(field, value):
    """Every out-of-range detector parameter is refused with its own name and the value it got."""
    with pytest.raises(ValueError, match=rf"^{field}: expected .*, got {re.escape(repr(value))}$"):
        DetectorParams(**{field: value})


def test_unreadable_files_raise_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="existing"):
        read_image(tmp_path / "missing.png")
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        read_image(empty)
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"this is not an image")
    with pytest.raises(ValueError, match="decod"):
        read_image(junk)
    bad_npy = tmp_path / "a.npy"
    np.save(bad_npy, np.zeros((4, 4, 4)))
    with pytest.raises(ValueError, match="2-D"):
        read_image(bad_npy)
    text_npy = tmp_path / "t.npy"
    text_npy.write_text("not an array")
    with pytest.raises(ValueError, match=r"t\.npy' \(not a \.npy array file\)"):
        read_image(text_npy)
    # The same errors from the header alone, as commands check their images before working on any.
    from craternav.nav.imageio import check_image_file

    for path, word in ((tmp_path / "missing.png", "existing"), (empty, "empty"), (junk, "decod"),
                       (text_npy, "not a .npy array file")):
        with pytest.raises(ValueError, match=word):
            check_image_file(path)
    check_image_file(bad_npy)  # a sound header: its shape is read_image's to refuse


def test_read_image_damaged_files_say_so_in_one_line_and_leave_stderr_quiet(tmp_path, capfd):
    """libpng and libtiff print their own complaints on the C stderr before OpenCV returns nothing: a damaged
    file must end in the ValueError alone, so that a command's error stays one line."""
    import cv2

    noise = (np.random.default_rng(0).random((64, 64)) * 255).astype(np.uint8)
    for ext in ("png", "tiff"):
        whole = tmp_path / f"whole.{ext}"
        cv2.imwrite(str(whole), noise)
        for size in (30, whole.stat().st_size // 2):  # inside the header, and past it
            cut = tmp_path / f"cut.{ext}"
            cut.write_bytes(whole.read_bytes()[:size])
            with pytest.raises(ValueError, match="could not decode"):
                read_image(cut)
            assert capfd.readouterr().err == ""
        assert np.array_equal(read_image(whole), noise)
    os.write(2, b"still heard\n")  # the process's stderr is back
    assert capfd.readouterr().err == "still heard\n"


def test_read_image_reads_and_refuses_in_a_process_without_a_stderr(tmp_path):
    """A daemon's fd 2 may be closed (and Python's sys.stderr None): there is nothing to silence, and reading goes
    on."""
    import subprocess
    import sys

    import cv2

    cv2.imwrite(str(tmp_path / "whole.png"), np.full((8, 8), 9, np.uint8))
    (tmp_path / "cut.png").write_bytes((tmp_path / "whole.png").read_bytes()[:40])
    script = ("import sys\nfrom craternav.nav.imageio import read_image\n"
              "print(sys.stderr, read_image('whole.png').sum())\n"
              "try:\n    read_image('cut.png')\nexcept ValueError as exc:\n    print(exc)\n")
    run = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, stdout=subprocess.PIPE,
                         text=True, preexec_fn=lambda: os.close(2), timeout=60)
    assert run.returncode == 0
    assert run.stdout.splitlines() == ["None 576.0",
                                       "image: expected a decodable image file, could not decode 'cut.png'"]


def test_a_process_forked_while_an_image_decodes_gets_its_stderr_and_the_decoder_back(capfd):
    """The decode silences the process's stderr under a lock: a child forked meanwhile inherits both, without the
    thread that would give them back."""
    from craternav.nav import imageio

    with imageio._codec_messages_silenced():
        pid = os.fork()
        if pid == 0:  # the child: the decoder free, and its stderr heard
            free = imageio._DECODER_LOCK.acquire(timeout=2)
            os.write(2, b"child heard\n")
            os._exit(0 if free else 1)
        _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert capfd.readouterr().err == "child heard\n"


def test_read_image_converts_colour_files(tmp_path):
    import cv2

    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[..., 1] = 200
    cv2.imwrite(str(tmp_path / "c.png"), rgb)
    gray = read_image(tmp_path / "c.png")
    assert gray.shape == (20, 30) and gray.dtype == np.float32 and np.all(gray > 100)


def test_detections_csv_round_trip(tmp_path, frames):
    det = detect_craters(frames[0].image, frames[0].sun_azimuth_image_deg)
    path = tmp_path / "det.csv"
    old = os.umask(0o022)
    try:
        write_detections_csv(path, det)
    finally:
        os.umask(old)
    assert path.stat().st_mode & 0o777 == 0o644  # the umask's mode, not a temporary file's 0600
    back = read_detections_csv(path)
    np.testing.assert_allclose(back.ellipses, det.ellipses)
    np.testing.assert_allclose(back.sigma, det.sigma)
    np.testing.assert_allclose(back.score, det.score)
    assert [p.name for p in tmp_path.iterdir()] == ["det.csv"]  # no temporary file left


def test_detections_csv_write_errors_name_the_path(tmp_path):
    det = Detections.empty(None)
    with pytest.raises(ValueError, match="no_folder' does not exist"):
        write_detections_csv(tmp_path / "no_folder" / "d.csv", det)
    with pytest.raises(ValueError, match="got the folder"):
        write_detections_csv(tmp_path, det)


def test_detections_csv_failed_write_names_the_file_and_leaves_nothing(tmp_path, monkeypatch):
    def refuse(src, dst):
        raise PermissionError(13, "Permission denied", dst)

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError, match=r"d\.csv: cannot write the detections \(Permission denied\)"):
        write_detections_csv(tmp_path / "d.csv", Detections.empty(None))
    assert list(tmp_path.iterdir()) == []


def test_detections_csv_errors(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("x,y,a,b\n1,2,3,4\n")
    with pytest.raises(ValueError, match="theta"):
        read_detections_csv(p)
    p.write_text("x,y,a,b,theta\n1,2,three,4,0\n")
    with pytest.raises(ValueError, match="row 2, column a"):
        read_detections_csv(p)
    p.write_text("x,y,a,b,theta\n1,2,3,4,0.5\n")
    d = read_detections_csv(p)
    assert len(d) == 1 and d.ellipses[0, 2] == 4 and d.ellipses[0, 3] == 3
    assert d.ellipses[0, 4] == pytest.approx(0.5 + math.pi / 2 - math.pi)


def test_detections_validate_their_arrays():
    with pytest.raises(ValueError, match="sigma"):
        Detections(np.zeros((2, 5)) + [1, 1, 2, 1, 0], np.zeros((3, 5)), np.zeros(2))
    with pytest.raises(ValueError, match="a >= b"):
        Detections(np.array([[1.0, 1, 1, 2, 0]]), np.zeros((1, 5)), np.zeros(1))
    with pytest.raises(ValueError, match="finite"):
        Detections(np.array([[1.0, np.nan, 2, 1, 0]]), np.zeros((1, 5)), np.zeros(1))
    with pytest.raises(ValueError, match="non-negative"):
        Detections(np.array([[1.0, 1, 2, 1, 0]]), -np.ones((1, 5)), np.zeros(1))
    with pytest.raises(ValueError, match="sun_azimuth_image_deg"):
        Detections(np.array([[1.0, 1, 2, 1, 0]]), np.zeros((1, 5)), np.zeros(1), float("inf"))


def test_detections_csv_with_an_impossible_rim_names_the_file(tmp_path):
    p = tmp_path / "zero.csv"
    p.write_text("x,y,a,b,theta\n1,2,3,0,0\n")
    with pytest.raises(ValueError, match=r"zero\.csv: ellipses: expected semi-axes a >= b > 0"):
        read_detections_csv(p)


# ------------------------------------------------------------------------------- learned verifier


def test_shipped_verifier_matches_the_detector_features():
    from craternav.nav.detect import FEATURE_NAMES
    from craternav.nav.verifier import default_verifier

    model = default_verifier()
    assert model.feature_names == FEATURE_NAMES
    assert 0 < model.size_sd < 0.5


def test_verifier_predict_gives_each_output_from_one_design(frames):
    from craternav.nav.detect import candidate_ellipses
    from craternav.nav.verifier import default_verifier

    model = default_verifier()
    fr = frames[3]
    f = candidate_ellipses(fr.image, fr.sun_azimuth_image_deg)[2]
    pred = model.predict(f)
    # The detector reads these in place of the four methods: the same numbers to the bit, or its detections change.
    for name in ("probability", "log_size_correction", "sun_shift", "centre_variance"):
        out = getattr(pred, name)
        assert out.shape == (len(f),)
        np.testing.assert_array_equal(out, getattr(model, name)(f))
    assert np.ptp(pred.probability) > 0.5 and np.all(pred.centre_variance > 0)


def test_candidates_features_and_verifier_agree_with_detect(frames):
    from craternav.nav.detect import FEATURE_NAMES, MAX_SUN_SHIFT, candidate_ellipses, corrected_rims, crater_probability

    fr = frames[3]
    e, sig, f = candidate_ellipses(fr.image, fr.sun_azimuth_image_deg)
    assert f.shape == (len(e), len(FEATURE_NAMES)) and np.all(np.isfinite(f))
    p = crater_probability(f)
    assert np.all((p >= 0) & (p <= 1))
    az = math.radians(fr.sun_azimuth_image_deg)
    e2, sig2 = corrected_rims(e, sig, f, fr.sun_azimuth_image_deg)
    # The learned shift moves centres along the sun only, by at most MAX_SUN_SHIFT semi-major axes.
    move = e2[:, :2] - e[:, :2]
    np.testing.assert_allclose(move @ [-math.sin(az), math.cos(az)], 0, atol=1e-9)
    assert np.all(np.abs(move @ [math.cos(az), math.sin(az)]) <= MAX_SUN_SHIFT * e[:, 2] + 1e-9)
    assert np.any(np.hypot(*move.T) > 0.05)
    np.testing.assert_array_equal(e2[:, 4], e[:, 4])
    assert np.all(sig2[:, :2] >= sig[:, :2] - 1e-12)  # the learned error only adds to the fit's
    # Every detection is a verified, corrected candidate (before the point-symmetry blend and the learned centres,
    # which move centres only).
    det = detect_craters(fr.image, fr.sun_azimuth_image_deg, point_symmetry=False, learned_centres=False)
    blended = detect_craters(fr.image, fr.sun_azimuth_image_deg)
    np.testing.assert_array_equal(blended.ellipses[:, 2:], det.ellipses[:, 2:])
    np.testing.assert_array_equal(blended.sigma, det.sigma)
    assert np.any(blended.ellipses[:, :2] != det.ellipses[:, :2])
    d = np.hypot(det.ellipses[:, None, 0] - e2[None, :, 0], det.ellipses[:, None, 1] - e2[None, :, 1])
    j = np.argmin(d, axis=1)
    assert np.allclose(d[np.arange(len(det)), j], 0) and np.all(p[j] >= DetectorParams().min_score)
    # The mirror blend moves the fitted centres across the sun only (in each rim's own circle frame: in the
    # image too for the nearly circular rims of a nadir view), and leaves the rest of each rim.
    fr = frames[0]
    e, sig, _ = candidate_ellipses(fr.image, fr.sun_azimuth_image_deg)
    fitted, sig_fit, _ = candidate_ellipses(fr.image, fr.sun_azimuth_image_deg, DetectorParams(mirror_symmetry=False))
    np.testing.assert_array_equal(e[:, 2:], fitted[:, 2:])
    # What the blend measured shrinks the centre's sigmas, and only theirs.
    np.testing.assert_array_equal(sig[:, 2:], sig_fit[:, 2:])
    assert np.all(sig[:, :2] <= sig_fit[:, :2] + 1e-12) and np.any(sig[:, :2] < 0.9 * sig_fit[:, :2])
    move = e[:, :2] - fitted[:, :2]
    az = math.radians(fr.sun_azimuth_image_deg)
    round_ = e[:, 3] > 0.95 * e[:, 2]
    along = np.abs(move[round_] @ [math.cos(az), math.sin(az)])
    assert round_.sum() >= 10 and np.all(along <= 0.1 * np.hypot(*move[round_].T) + 1e-9)
    assert np.any(np.hypot(*move.T) > 0.1)


def _circle_to_rim(ellipse):
    """The affine part L of the map from the unit circle onto a rim: x = centre + L z."""
    _, _, a, b, th = ellipse
    return np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]]) @ np.diag([a, b])


def _shaded_bowl(size, ellipse, sun_local_deg):
    """Image of a bowl lit along ``sun_local_deg`` in its rim's circle frame, and that sun's image azimuth."""
    x, y = ellipse[:2]
    L = _circle_to_rim(ellipse)
    s = np.array([math.cos(math.radians(sun_local_deg)), math.sin(math.radians(sun_local_deg))])
    v, u = np.mgrid[:size, :size].astype(float)
    z = np.einsum("ij,jmn->imn", np.linalg.inv(L), np.stack([u - x, v - y]))
    rho2 = z[0] ** 2 + z[1] ** 2
    along = s[0] * z[0] + s[1] * z[1]
    # Darker towards the Sun inside the rim, a bright far wall, and a plain surface outside.
    img = 0.5 + np.where(rho2 < 1, -0.35 * along * (1.2 - rho2) + 0.15 * rho2, 0.15 * np.exp(-(rho2 - 1) * 6))
    s_img = L @ s
    return img.astype(np.float32), math.degrees(math.atan2(s_img[1], s_img[0]))


@pytest.mark.parametrize("ellipse, sun_local", [((100.0, 96.0, 30.0, 30.0, 0.0), 35.0),
                                                 ((101.0, 99.0, 34.0, 20.0, 0.6), 120.0)])
def test_mirror_symmetry_shift_finds_the_axis_across_the_sun(ellipse, sun_local):
    img, az = _shaded_bowl(200, ellipse, sun_local)
    s = np.array([math.cos(math.radians(az)), math.sin(math.radians(az))])
    truth = np.array(ellipse)
    # Off the axis across the sun (in the rim's own frame): the shift brings the centre back.
    L = _circle_to_rim(ellipse)
    sz = np.linalg.solve(L, s)
    across = L @ np.array([-sz[1], sz[0]]) / np.linalg.norm(sz)
    for offset in (-6.0, 4.0):
        moved = truth.copy()
        moved[:2] += offset / ellipse[2] * across
        shift, sd = mirror_symmetry_shift(img, moved[None], az)
        np.testing.assert_allclose(moved[:2] + shift[0], truth[:2], atol=0.3)
        assert 0 < sd[0] < 2.0
    # Off along the sun: the same axis, no shift.
    along = truth.copy()
    along[:2] += 5.0 * s
    shift, _ = mirror_symmetry_shift(img, along[None], az)
    assert np.hypot(*shift[0]) < 0.3
    assert mirror_symmetry_shift(img, np.zeros((0, 5)), az)[0].shape == (0, 2)


def _lambert_bowl(size, centre, radius, depth, sun_azimuth_deg, sun_elevation_deg, shadow_side=False):
    """A bowl ``h = -depth (1 - r^2 / R^2)^2`` on flat ground under Lambert's law, without cast shadows (and with the
    half of its interior towards the Sun black, as a deep bowl's shadow, where ``shadow_side``). Its slope rises from
    the floor and falls to 0 at the rim, as a crater's does (a paraboloid's grows linearly: point_symmetry_shift's
    docstring)."""
    v, u = np.mgrid[:size, :size].astype(float)
    du, dv = u - centre[0], v - centre[1]
    q = (du**2 + dv**2) / radius**2
    inside = q < 1
    k = np.where(inside, 4 * depth / radius**2 * (1 - q), 0.0)  # dh/du = k du, dh/dv = k dv
    hx, hy = k * du, k * dv
    az, el = math.radians(sun_azimuth_deg), math.radians(sun_elevation_deg)
    s = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
    img = np.maximum((-hx * s[0] - hy * s[1] + s[2]) / np.sqrt(1 + hx**2 + hy**2), 0.0)
    if shadow_side:
        img[inside & (du * s[0] + dv * s[1] > 0)] = 0.0
    return img.astype(np.float32)


@pytest.mark.parametrize("sun_az", [0.0, 130.0, -70.0])
def test_point_symmetry_shift_finds_a_bowls_centre_along_and_across_the_sun(sun_az):
    """Linear shading is odd about a bowl's centre: from a centre 4-6 px off in any direction, the shift brings it
    back, its even part is small, and no pixel is shadow."""
    truth = np.array([100.0, 96.0, 30.0, 30.0, 0.0])
    img = _lambert_bowl(200, truth[:2], 30.0, 3.0, sun_az, 45.0)
    moved = np.repeat(truth[None], 3, axis=0)
    moved[:, :2] += [[5.0, -4.0], [-6.0, 0.0], [0.0, 4.5]]
    shift, shadow, even = point_symmetry_shift(img, moved)
    np.testing.assert_allclose(moved[:, :2] + shift, np.repeat(truth[None, :2], 3, axis=0), atol=0.3)
    assert np.all(shadow == 0) and np.all(even < 0.03)
    assert [a.shape for a in point_symmetry_shift(img, np.zeros((0, 5)))] == [(0, 2), (0,), (0,)]


def test_point_symmetry_shift_of_many_rims_searched_in_parts_is_each_rims_own():
    """Enough rims of one size are searched in parts on the fit threads: each rim's shift, shadow and even part are
    those it gets alone, wherever it fell in the parts."""
    rng = np.random.default_rng(3)
    truth = np.array([100.0, 96.0, 30.0, 30.0, 0.0])
    img = _lambert_bowl(200, truth[:2], 30.0, 3.0, 30.0, 45.0, shadow_side=False)
    rims = np.repeat(truth[None], 70, axis=0)
    rims[:, :2] += rng.uniform(-6, 6, (70, 2))
    rims[:, 2:4] *= rng.uniform(0.9, 1.1, (70, 1))  # one pyramid level: a = 27-33 px
    together = point_symmetry_shift(img, rims)
    alone = [point_symmetry_shift(img, r[None]) for r in rims]
    for k, got in enumerate(together):
        np.testing.assert_array_equal(got, np.concatenate([a[k] for a in alone]))


def test_duplicate_suppression_is_the_greedy_rule():
    """_greedy_nms keeps, in order, each item that no kept earlier item conflicts with (centres closer than
    centre_frac of the larger size, sizes within size_ratio): the rule walked pair by pair, on random clusters."""
    from craternav.nav.detect import _greedy_nms

    rng = np.random.default_rng(5)
    for n in (1, 2, 40, 300):
        centres = rng.uniform(0, 200, (n, 2))
        centres[n // 2:] = centres[: n - n // 2] + rng.normal(0, 4, (n - n // 2, 2))  # near-duplicates
        sizes = rng.uniform(5, 30, n)
        kept = []
        for i in range(n):
            d = np.hypot(*(centres[kept] - centres[i]).T)
            big, small = np.maximum(sizes[kept], sizes[i]), np.minimum(sizes[kept], sizes[i])
            if not np.any((d < 0.5 * big) & (big / small < 2.0)):
                kept.append(i)
        np.testing.assert_array_equal(_greedy_nms(centres, sizes, 0.5, 2.0), kept)
    assert len(_greedy_nms(np.zeros((0, 2)), np.zeros(0), 0.5, 2.0)) == 0


def test_nan_median_is_numpys_without_its_warning():
    """Per row of the last axis, the median of the values that are not NaN (NaN where none are), in the input's
    dtype, as np.nanmedian, without warning about the rows of NaN alone."""
    import warnings

    from craternav.nav.detect import _nan_median

    rng = np.random.default_rng(2)
    x = rng.standard_normal((50, 4, 9)).astype(np.float32)
    x[rng.random(x.shape) < 0.3] = np.nan
    x[0, 0] = np.nan
    x[1, 1] = [0.5] + [np.nan] * 8  # one value left
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        expected = np.nanmedian(x, axis=-1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = _nan_median(x)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, expected)
    assert np.isnan(got[0, 0]) and got[1, 1] == x[1, 1, 0]


def test_point_symmetry_blend_weighs_by_the_fits_sigma_and_leaves_a_shadowed_bowl():
    """Inverse variance: a loose fit (sigma 1 px) moves nearly onto the bowl's centre, a tight one (0.02 px) barely;
    the rest of each rim stays. A bowl half in shadow keeps its fitted centre."""
    from craternav.nav.centres import point_symmetry_blend

    truth = np.array([100.0, 96.0, 30.0, 30.0, 0.0])
    moved = truth + [4.0, -3.0, 0.0, 0.0, 0.0]
    img = _lambert_bowl(200, truth[:2], 30.0, 3.0, 30.0, 45.0)
    off = np.hypot(*(moved[:2] - truth[:2]))
    for sigma, most in ((1.0, 0.15), (0.02, None)):
        det = Detections(moved[None], np.full((1, 5), sigma), np.ones(1), 30.0)
        out = point_symmetry_blend(img, det)
        left = np.hypot(*(out.ellipses[0, :2] - truth[:2]))
        if most is not None:
            assert left < most * off
        else:
            assert 0.7 * off < left < off
        np.testing.assert_array_equal(out.ellipses[0, 2:], moved[2:])
        np.testing.assert_array_equal(out.sigma, det.sigma)
    shadowed = _lambert_bowl(200, truth[:2], 30.0, 3.0, 30.0, 45.0, shadow_side=True)
    assert point_symmetry_shift(shadowed, moved[None])[1][0] > 0.25
    # Beyond max_shadow a rim is not searched.
    shift, shadow, even = point_symmetry_shift(shadowed, np.stack([moved, moved]), max_shadow=0.2)
    assert np.all(shift == 0) and np.all(np.isinf(even)) and np.all(shadow > 0.25)
    det = Detections(moved[None], np.ones((1, 5)), np.ones(1), 30.0)
    np.testing.assert_array_equal(point_symmetry_blend(shadowed, det).ellipses, det.ellipses)
    with pytest.raises(ValueError, match="point_symmetry"):
        DetectorParams(point_symmetry=1)


def test_centre_inputs_turn_with_the_image_and_its_sun():
    """The learned centres read each rim in its own frame along the sun: the image and its Sun turned by 90 deg give
    the same patches and scalars, and each frame's first axis points along the sun."""
    from scipy.ndimage import gaussian_filter

    from craternav.nav.centres import centre_inputs

    # Odd sides: the turned image's pyramid keeps the same pixels (pyrDown keeps the even ones).
    img = gaussian_filter(np.random.default_rng(5).random((121, 161)), 2.0)
    e = np.array([[60.0, 50.0, 20.0, 14.0, 0.4], [100.0, 70.0, 12.0, 11.0, -1.0], [40.0, 80.0, 6.0, 6.0, 0.0]])
    det = Detections(e, np.full((3, 5), 0.3), np.array([0.9, 0.8, 0.7]), 30.0)
    a = centre_inputs(img, det)
    assert a.patches.shape == (3, 16, 16) and a.scalars.shape == (3, 6) and a.frames.shape == (3, 2, 2)
    np.testing.assert_allclose(a.patches.mean(axis=(1, 2)), 0, atol=1e-5)
    np.testing.assert_allclose(a.patches.std(axis=(1, 2)), 1, atol=1e-3)
    sun = np.array([math.cos(math.radians(30)), math.sin(math.radians(30))])
    first = a.frames[:, :, 0]
    np.testing.assert_allclose(first[:, 0] * sun[1] - first[:, 1] * sun[0], 0, atol=1e-9)
    assert np.all(first @ sun > 0)
    # np.rot90: (x, y) -> (y, W - 1 - x), directions turn by -90 deg.
    turned = e.copy()
    turned[:, 0], turned[:, 1], turned[:, 4] = e[:, 1], img.shape[1] - 1 - e[:, 0], e[:, 4] - math.pi / 2
    b = centre_inputs(np.rot90(img), Detections(turned, det.sigma, det.score, 30.0 - 90.0))
    np.testing.assert_allclose(b.patches, a.patches, atol=1e-4)
    np.testing.assert_allclose(b.scalars, a.scalars, atol=1e-9)
    assert centre_inputs(img, Detections.empty(30.0)).patches.shape == (0, 16, 16)
    with pytest.raises(ValueError, match="sun_azimuth_image_deg"):
        centre_inputs(img, Detections(e, det.sigma, det.score))


def test_centre_model_fit_recovers_an_offset_and_round_trips(tmp_path):
    """The ridge recovers an offset that is linear in the patch and quadratic in a scalar, as its terms allow."""
    from craternav.nav.verifier import CentreModel, fit_centre_model, load_centre_model, save_centre_model

    rng = np.random.default_rng(8)
    patches, scalars = rng.normal(size=(3000, 4, 4)), rng.normal(2.0, 3.0, size=(3000, 2))
    mean = patches.reshape(3000, 16) @ rng.normal(size=(16, 2)) * 0.01 + 0.004 * (scalars[:, :1] - 2.0) ** 2
    targets = mean + [0.02, -0.01] + rng.normal(size=(3000, 2)) * 1e-3
    model = fit_centre_model(patches, scalars, targets, rng.uniform(1, 3, 3000), reach=1.2, max_axis_px=40.0,
                             l2=1e-3, components=3)
    assert model.grid == 4 and model.max_axis_px == 40.0 and model.basis.shape == (16, 3)
    np.testing.assert_allclose(model.offsets(patches, scalars), mean + [0.02, -0.01], atol=3e-3)
    path = tmp_path / "centres.npz"
    save_centre_model(path, model)
    back = load_centre_model(path)
    np.testing.assert_array_equal(back.offsets(patches, scalars), model.offsets(patches, scalars))
    assert (back.grid, back.reach, back.max_axis_px) == (4, 1.2, 40.0)
    path.write_text("not a model")
    with pytest.raises(ValueError, match=r"centres\.npz: expected a centre model \(\.npz with weights"):
        load_centre_model(path)
    with pytest.raises(ValueError, match="grid 4"):
        CentreModel(model.weights[:-1], model.intercept, model.scalar_mean, model.scalar_scale, model.basis,
                    model.basis_scale, 4, 1.2, 40.0)
    with pytest.raises(ValueError, match="more than 36 patches"):
        fit_centre_model(patches[:30], scalars[:30], targets[:30], np.ones(30), reach=1.2, max_axis_px=40.0,
                         components=3)


def test_learned_centres_move_centres_only_and_only_within_the_models_sizes(frames, monkeypatch):
    """The detector moves each centre, last, by the model's offset in the rim's frame (bounded to
    CENTRE_MAX_OFFSET), where the rim is no larger than the model's training rims; nothing else changes."""
    import craternav.nav.detect as detect
    from craternav.nav.centres import CENTRE_MAX_OFFSET, centre_inputs
    from craternav.nav.verifier import CentreModel, _centre_terms

    fr = frames[0]
    plain = detect_craters(fr.image, fr.sun_azimuth_image_deg, learned_centres=False)
    frame_axes = centre_inputs(fr.image, plain).frames
    cut = float(np.median(plain.ellipses[:, 2]))
    terms = _centre_terms(16 * 16, 1, 6)  # the patch, and the second-order terms of one component and 6 scalars
    for offset in ([0.1, -0.05], [0.6, 0.0]):
        model = CentreModel(np.zeros((terms, 2)), np.array(offset), np.zeros(6), np.ones(6), np.zeros((256, 1)),
                            np.ones(1), 16, 1.2, cut)
        monkeypatch.setattr(detect, "default_centre_model", lambda model=model: model)
        det = detect_craters(fr.image, fr.sun_azimuth_image_deg)
        np.testing.assert_array_equal(det.ellipses[:, 2:], plain.ellipses[:, 2:])
        np.testing.assert_array_equal(det.sigma, plain.sigma)
        np.testing.assert_array_equal(det.score, plain.score)
        t = np.array(offset) * min(1.0, CENTRE_MAX_OFFSET / np.hypot(*offset))
        small = plain.ellipses[:, 2] <= cut
        np.testing.assert_allclose(det.ellipses[small, :2] - plain.ellipses[small, :2], frame_axes[small] @ t,
                                   atol=1e-9)
        np.testing.assert_array_equal(det.ellipses[~small, :2], plain.ellipses[~small, :2])
    with pytest.raises(ValueError, match="learned_centres"):
        DetectorParams(learned_centres="no")


def test_quadratic_terms_are_one_the_features_and_their_products_in_triangle_order():
    from craternav.nav.verifier import quadratic_terms

    z = np.random.default_rng(4).standard_normal((7, 5))
    i, j = np.triu_indices(5)
    np.testing.assert_array_equal(quadratic_terms(z), np.column_stack([np.ones(7), z, z[:, i] * z[:, j]]))
    assert quadratic_terms(z[:0]).shape == (0, 21)


def test_verifier_fit_weights_rows_as_repeats():
    """A row of weight 2 counts as that row twice, in the logistic fit and the ridge regressions alike."""
    from craternav.nav.verifier import fit_log_variance, fit_logistic, fit_ridge, standardisation

    rng = np.random.default_rng(5)
    x = rng.normal(size=(400, 2))
    y = (x[:, 0] + 0.5 * rng.normal(size=400) > 0).astype(float)
    t = x[:, 1] + 0.1 * rng.normal(size=400)
    twice = np.r_[np.arange(400), np.arange(100)]
    weight = np.r_[np.full(100, 2.0), np.ones(300)]
    mean, scale = standardisation(x)
    np.testing.assert_allclose(fit_logistic(x, y, mean, scale, sample_weight=weight),
                               fit_logistic(x[twice], y[twice], mean, scale), atol=1e-8)
    for a, b in zip(fit_ridge(x, t, mean, scale, sample_weight=weight), fit_ridge(x[twice], t[twice], mean, scale)):
        np.testing.assert_allclose(a, b, atol=1e-10)
    np.testing.assert_allclose(fit_log_variance(x, t * t, mean, scale, sample_weight=weight),
                               fit_log_variance(x[twice], t[twice] ** 2, mean, scale), atol=1e-10)
    for bad in (np.ones(399), np.r_[0.0, np.ones(399)], np.r_[np.nan, np.ones(399)]):
        with pytest.raises(ValueError, match="sample_weight"):
            fit_logistic(x, y, mean, scale, sample_weight=bad)


def test_verifier_fit_separates_and_round_trips(tmp_path):
    from craternav.nav.verifier import (Verifier, fit_log_variance, fit_logistic, fit_ridge, load_verifier,
                                        save_verifier, standardisation)

    rng = np.random.default_rng(3)
    x = rng.normal(size=(600, 3))
    y = (x[:, 0] ** 2 + x[:, 1] > 1.0).astype(float)  # needs the quadratic terms
    mean, scale = standardisation(x)
    w = fit_logistic(x, y, mean, scale, l2=0.1)
    log_ratio = 0.3 * x[:, 2] + 0.05 * rng.normal(size=600)
    size_w, size_sd = fit_ridge(x, log_ratio, mean, scale, l2=0.1)
    shift = 0.05 * x[:, 1] * x[:, 2]
    shift_w, _ = fit_ridge(x, shift, mean, scale, l2=0.1)
    sd = np.exp(0.5 * x[:, 0])  # error spread grows with feature 0
    d2 = np.sum((sd[:, None] * rng.normal(size=(600, 2))) ** 2, axis=1)
    centre_w = fit_log_variance(x, d2, mean, scale, l2=0.1)
    model = Verifier(mean, scale, w, ("f0", "f1", "f2"), size_w, size_sd, centre_w, shift_w)
    assert np.mean((model.probability(x) >= 0.5) == (y == 1)) > 0.95
    assert size_sd == pytest.approx(0.05, rel=0.2)
    np.testing.assert_allclose(model.log_size_correction(x), log_ratio, atol=0.2)
    np.testing.assert_allclose(model.sun_shift(x), shift, atol=0.01)  # a quadratic term, fitted exactly
    v = model.centre_variance(np.array([[-1.5, 0, 0], [1.5, 0, 0]]))
    assert v[1] / v[0] == pytest.approx(math.exp(3.0), rel=0.5)
    path = tmp_path / "m.npz"
    save_verifier(path, model)
    back = load_verifier(path)
    np.testing.assert_allclose(back.probability(x), model.probability(x))
    np.testing.assert_allclose(back.sun_shift(x), model.sun_shift(x))
    assert back.feature_names == model.feature_names and back.size_sd == model.size_sd
    with pytest.raises(ValueError, match="labels"):
        fit_logistic(x, np.zeros(600), mean, scale)
    with pytest.raises(ValueError, match="verifier model"):
        load_verifier(tmp_path / "missing.npz")
    # Not an .npz at all: empty, a damaged zip, a text file, a model of the wrong shapes.
    (tmp_path / "empty.npz").write_bytes(b"")
    (tmp_path / "damaged.npz").write_bytes(b"PK\x03\x04junk")
    (tmp_path / "text.npz").write_text("x,y\n1,2\n")
    np.savez(tmp_path / "shapes.npz", **{k: np.zeros(2) for k in ("mean", "scale", "weights", "size_weights",
                                                                 "size_sd", "centre_weights", "shift_weights")},
             feature_names=np.array(["a", "b"]))
    for name in ("empty", "damaged", "text", "shapes"):
        with pytest.raises(ValueError, match=f"{name}.npz: expected a verifier model"):
            load_verifier(tmp_path / f"{name}.npz")
    # Right shapes, wrong values: NaN weights once scored every rim NaN (an error naming no file), an infinite
    # scale or a NaN mean found no crater without a word, and text weights raised numpy's traceback.
    saved = dict(np.load(path))
    for key, bad in (("weights", saved["weights"] * np.nan), ("scale", saved["scale"] * np.inf),
                     ("mean", saved["mean"] * np.nan), ("weights", saved["weights"].astype(str))):
        np.savez(tmp_path / "bad.npz", **{**saved, key: bad})
        with pytest.raises(ValueError, match=rf"bad.npz: expected a verifier model.*{key}: expected finite numbers"):
            load_verifier(tmp_path / "bad.npz")


def test_rim_size_calibration_recovers_a_labelling_scale(frames):
    """Labels drawn 20 % smaller than the rims: the factor measured from them is 0.8 x the one from the true
    rims, and rescaling the detections by it makes them agree with those labels."""
    fr = frames[0]
    det = detect_craters(fr.image, fr.sun_azimuth_image_deg)
    centres, diameters = fr.ellipses[:, :2], fr.ellipses[:, 2] + fr.ellipses[:, 3]
    unbiased = rim_scale_from_labels(det, centres, diameters)
    assert abs(unbiased - 1) < 0.03  # on the frames it was learned for, the size model is unbiased
    scale = rim_scale_from_labels(det, centres, 0.8 * diameters)
    assert scale == pytest.approx(0.8 * unbiased, rel=1e-9)
    scaled = rescale_rims(det, scale)
    np.testing.assert_allclose(scaled.ellipses[:, 2:4], det.ellipses[:, 2:4] * scale)
    np.testing.assert_allclose(scaled.sigma[:, 2:4], det.sigma[:, 2:4] * scale)
    np.testing.assert_array_equal(scaled.ellipses[:, [0, 1, 4]], det.ellipses[:, [0, 1, 4]])
    assert rim_scale_from_labels(scaled, centres, 0.8 * diameters) == pytest.approx(1.0, rel=1e-9)
    assert np.isnan(rim_scale_from_labels(Detections.empty(), centres, diameters))
    with pytest.raises(ValueError, match="scale"):
        rescale_rims(det, 0.0)
    # A factor per rim, as wall_rims measures them.
    per_rim = np.linspace(0.7, 1.3, len(det))
    np.testing.assert_array_equal(rescale_rims(det, per_rim).ellipses[:, 2:4], det.ellipses[:, 2:4] * per_rim[:, None])
    for bad in (per_rim[1:], -per_rim, "0.8"):
        with pytest.raises(ValueError, match="scale"):
            rescale_rims(det, bad)
    with pytest.raises(ValueError, match="diameters"):
        rim_scale_from_labels(det, centres, -diameters)


def test_rim_scale_from_labels_takes_a_plus_b_as_the_detected_diameter():
    """An oblique rim's detection is an ellipse: its diameter is a + b (the labels' convention in the frames'
    calibration above), so labels 1.5 x that give 1.5 whatever the elongation; labels too far off a centre
    (over max_offset x their diameter) do not count."""
    e = np.array([[100.0, 100.0, 12.0, 8.0, 0.3], [300.0, 100.0, 30.0, 10.0, -1.0], [100.0, 400.0, 9.0, 9.0, 0.0]])
    det = Detections(e, np.full((3, 5), 0.5), np.ones(3))
    centres = e[:, :2] + [[1.0, -1.0], [0.0, 2.0], [0.5, 0.0]]
    assert rim_scale_from_labels(det, centres, 1.5 * (e[:, 2] + e[:, 3])) == pytest.approx(1.5, rel=1e-12)
    # The median of the three ratios 1.0, 1.2 and 0.9; a fourth label 180 px from any detection is ignored.
    labels = np.r_[centres, [[200.0, 250.0]]]
    assert rim_scale_from_labels(det, labels, [20.0, 48.0, 16.2, 30.0]) == pytest.approx(1.0, rel=1e-12)


def _crescent_crater(size=256, centre=(128.0, 128.0), edge_px=30.0, noise=0.01, seed=0):
    """A crater under a sun along +u whose shading ends at ``edge_px`` from its centre: its near (sun-side) wall
    dark, its far wall lit, the ground between."""
    yy, xx = np.mgrid[0:size, 0:size].astype(float)
    dx, dy = xx - centre[0], yy - centre[1]
    img = np.full((size, size), 0.5)
    inside = np.hypot(dx, dy) < edge_px
    img[inside & (dx > 0)] = 0.2
    img[inside & (dx <= 0)] = 0.8
    return img + noise * np.random.default_rng(seed).standard_normal(img.shape)


def test_wall_rims_move_each_rim_to_its_steepest_shading_edges():
    """A crater whose shading ends at 30 px (between the pixels at 29 and 30 px), given at its crest (40 px) or
    fitted too large (46 px, or elongated along the sun), comes out at 29.5 px, its centre, tilt and score kept and
    its sigmas scaled alike; one cut by the border is measured on its inner side, one with neither side in the
    image stays as it was."""
    img = _crescent_crater()
    e = np.array([[128.0, 128.0, 40.0, 40.0, 0.0], [128.0, 128.0, 46.0, 46.0, 0.0],
                  [128.0, 128.0, 44.0, 36.0, 0.0]])
    det = Detections(e, np.full((3, 5), 0.4), np.array([0.9, 0.8, 0.7]), 0.0)
    out = wall_rims(img, det)
    radius_along_sun = out.ellipses[:, 2]  # theta 0: a lies along the sun
    np.testing.assert_allclose(radius_along_sun, 29.5, atol=0.5)
    k = out.ellipses[:, 2] / e[:, 2]
    np.testing.assert_allclose(out.ellipses[:, 3], e[:, 3] * k)
    np.testing.assert_allclose(out.sigma[:, 2:4], 0.4 * np.c_[k, k])
    np.testing.assert_array_equal(out.ellipses[:, [0, 1, 4]], e[:, [0, 1, 4]])
    np.testing.assert_array_equal(out.score, det.score)
    # The sun side (+u) runs off the image: the far side alone measures it.
    cut = _crescent_crater(size=160, centre=(130.0, 80.0))
    one = wall_rims(cut, Detections(np.array([[130.0, 80.0, 40.0, 40.0, 0.0]]), np.ones((1, 5)), np.ones(1), 0.0))
    assert one.ellipses[0, 2] == pytest.approx(29.5, abs=0.5)
    both = wall_rims(cut, Detections(np.array([[80.0, 80.0, 120.0, 120.0, 0.0]]), np.ones((1, 5)), np.ones(1), 0.0))
    assert both.ellipses[0, 2] == 120.0
    assert len(wall_rims(img, Detections.empty(0.0))) == 0
    with pytest.raises(ValueError, match="constant"):
        wall_rims(np.ones((64, 64)), det)
    # Without their sun azimuth (Edge Drawing's detections), under the one the image's shading gives.
    fr = synthetic_frame(384, n_craters=26, diameter_px=(14, 90), sun_elevation_deg=30, sun_azimuth_deg=70, seed=3)
    given = Detections(fr.ellipses, np.ones_like(fr.ellipses), np.ones(len(fr.ellipses)), fr.sun_azimuth_image_deg)
    unknown = Detections(fr.ellipses, np.ones_like(fr.ellipses), np.ones(len(fr.ellipses)))
    np.testing.assert_allclose(wall_rims(fr.image, unknown).ellipses, wall_rims(fr.image, given).ellipses, rtol=0.02)
    with pytest.raises(ValueError, match="sun azimuth"):
        wall_rims(np.random.default_rng(0).random((64, 64)), Detections(e, np.ones((3, 5)), np.ones(3)))


def test_wall_rims_keep_a_parabolic_bowl_at_its_crest():
    """A fresh parabolic bowl is steepest at its crest, where its shading steps: its walls are its rim."""
    fr = synthetic_frame(512, n_craters=30, diameter_px=(16, 90), sun_elevation_deg=30, sun_azimuth_deg=70, seed=3)
    e = fr.ellipses
    k = wall_rims(fr.image, Detections(e, np.ones_like(e), np.ones(len(e)), fr.sun_azimuth_image_deg)).ellipses[:, 2]
    assert 0.95 < np.median(k / e[:, 2]) < 1.02


def test_verifier_failed_write_names_the_file_and_keeps_the_old_model(tmp_path, monkeypatch):
    from craternav.nav.verifier import load_verifier, save_verifier

    model = load_verifier()
    path = tmp_path / "m.npz"
    save_verifier(path, model)
    before = path.read_bytes()

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied", dst)

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(OSError, match=r"m\.npz: cannot write the verifier model \(Permission denied\)"):
        save_verifier(path, model)
    assert [p.name for p in tmp_path.iterdir()] == ["m.npz"] and path.read_bytes() == before
    with pytest.raises(ValueError, match="got the folder"):
        save_verifier(tmp_path, model)


def test_recalibration_fits_the_logit_and_folds_into_the_quadratic_model(tmp_path):
    """Labels drawn from sigmoid(1 + 2 t + 1.5 z0) of a model's logit t: Platt scaling with the linear term
    recovers those coefficients, folded into the quadratic weights (and the model round-trips)."""
    from craternav.nav.verifier import Verifier, load_verifier, recalibrated, save_verifier

    rng = np.random.default_rng(5)
    x = rng.normal(size=(4000, 3))
    base = Verifier(np.zeros(3), np.ones(3), rng.normal(scale=0.5, size=10), ("f0", "f1", "f2"),
                    np.zeros(10), 0.1, np.zeros(10), np.zeros(10))
    t = base.logit(x)
    y = (rng.random(4000) < 1 / (1 + np.exp(-(1.0 + 2.0 * t + 1.5 * x[:, 0])))).astype(float)
    new = recalibrated(base, x, y, l2=1.0, rim_scale=0.8)
    # Terms 4.. of the design are the quadratic ones, which only the logit's factor c1 scales.
    c1 = new.weights[4] / base.weights[4]
    extra = new.weights - c1 * base.weights  # (c0, v, 0, ...)
    assert c1 == pytest.approx(2.0, abs=0.25)
    assert extra[0] == pytest.approx(1.0, abs=0.25) and extra[1] == pytest.approx(1.5, abs=0.25)
    np.testing.assert_allclose(extra[2:4], 0, atol=0.25)
    np.testing.assert_allclose(extra[4:], 0, atol=1e-9)
    assert new.rim_scale == pytest.approx(0.8) and new.feature_names == base.feature_names
    ll = [np.mean(y * np.log(m.probability(x)) + (1 - y) * np.log(1 - m.probability(x))) for m in (base, new)]
    assert ll[1] > ll[0] + 0.05
    save_verifier(tmp_path / "m.npz", new)
    back = load_verifier(tmp_path / "m.npz")
    assert back.rim_scale == pytest.approx(0.8)
    np.testing.assert_allclose(back.probability(x), new.probability(x))
    with pytest.raises(ValueError, match="labels"):
        recalibrated(base, x, np.ones(4000))
    with pytest.raises(ValueError, match="rim_scale"):
        recalibrated(base, x, y, rim_scale=0.0)


def test_gated_candidates_hold_every_detection_with_its_score_and_the_doubtful_ones_besides(frames):
    """What the verifier judges: every detection is a gated candidate, with the same rim, sigma and score; the
    candidates also hold those below min_score and the duplicates, each with its features."""
    from craternav.nav.detect import FEATURE_NAMES, gated_candidates

    fr = frames[0]
    det = detect_craters(fr.image, fr.sun_azimuth_image_deg)
    cand, feats = gated_candidates(fr.image, fr.sun_azimuth_image_deg)
    assert feats.shape == (len(cand), len(FEATURE_NAMES)) and cand.sun_azimuth_image_deg == det.sun_azimuth_image_deg
    assert np.any(cand.score < 0.7) and len(cand) > len(det) + 10
    # Each detection's rim is its candidate's as scored; the point-symmetry and learned centres moved only x, y.
    plain = detect_craters(fr.image, fr.sun_azimuth_image_deg, point_symmetry=False, learned_centres=False)
    rows = [np.flatnonzero(np.all(cand.ellipses == e, axis=1)) for e in plain.ellipses]
    assert all(len(r) == 1 for r in rows)
    rows = np.concatenate(rows)
    np.testing.assert_array_equal(cand.score[rows], plain.score)
    np.testing.assert_array_equal(cand.sigma[rows], plain.sigma)
    np.testing.assert_array_equal(plain.ellipses[:, 2:], det.ellipses[:, 2:])
    with pytest.raises(ValueError, match="constant"):
        gated_candidates(np.ones((64, 64)), 0.0)


def test_adapted_verifier_learns_the_labels_rim_scale_and_detects_with_it(frames, tmp_path):
    """Labels drawn 20 % smaller than the rims of one frame: the adapted verifier's rim scale is 0.8 of the
    shipped model's, and on another frame its rims come out 0.8 x as large, as many of them found, through
    the model itself or the file it was saved to."""
    from craternav.nav.verifier import save_verifier

    fr, other = frames[0], frames[1]
    centres, diameters = fr.ellipses[:, :2], fr.ellipses[:, 2] + fr.ellipses[:, 3]
    unbiased = rim_scale_from_labels(detect_craters(fr.image, fr.sun_azimuth_image_deg), centres, diameters)
    model = adapt_verifier(fr.image, centres, 0.8 * diameters, fr.sun_azimuth_image_deg)
    assert model.rim_scale == pytest.approx(0.8 * unbiased, rel=0.03)
    # The estimated sun of the same image gives the same model.
    assert adapt_verifier(fr.image, centres, 0.8 * diameters).rim_scale == pytest.approx(model.rim_scale, rel=0.02)
    shipped = detect_craters(other.image, other.sun_azimuth_image_deg)
    labels = other.ellipses.copy()
    labels[:, 2:4] *= 0.8
    recall_shipped = score(shipped.ellipses, other.ellipses, 384)[0]
    bias_shipped = rim_scale_from_labels(shipped, other.ellipses[:, :2], other.ellipses[:, 2] + other.ellipses[:, 3])
    save_verifier(tmp_path / "adapted.npz", model)
    for verifier in (model, tmp_path / "adapted.npz"):
        adapted = detect_craters(other.image, other.sun_azimuth_image_deg, verifier=verifier, min_score=0.5)
        recall, precision, _ = score(adapted.ellipses, labels, 384, d_min=16.0)  # the same craters, at 0.8 x
        assert recall >= recall_shipped - 0.1 and precision >= 0.85
        # Against the labels' convention the adapted rims are as unbiased as the shipped ones against the truth.
        bias = rim_scale_from_labels(adapted, labels[:, :2], labels[:, 2] + labels[:, 3])
        assert bias == pytest.approx(bias_shipped / unbiased, rel=0.03)


def test_adapt_verifier_rejects_bad_labels_and_images(frames):
    fr = frames[0]
    centres, diameters = fr.ellipses[:, :2], fr.ellipses[:, 2] + fr.ellipses[:, 3]
    az = fr.sun_azimuth_image_deg
    with pytest.raises(ValueError, match="centres_xy, diameters"):
        adapt_verifier(fr.image, centres, diameters[:-1], az)
    with pytest.raises(ValueError, match="centres_xy, diameters"):
        adapt_verifier(fr.image, np.zeros((0, 2)), np.zeros(0), az)
    # A label where the image has no crater: the grid point farthest from every rim.
    grid = np.stack(np.meshgrid(np.arange(20, 364, 4.0), np.arange(20, 364, 4.0)), axis=-1).reshape(-1, 2)
    blank = grid[np.argmax(np.min(np.linalg.norm(grid[:, None] - centres[None], axis=2) - diameters / 2, axis=1))]
    with pytest.raises(ValueError, match="no labelled crater"):
        adapt_verifier(fr.image, blank[None], [10.0], az)
    with pytest.raises(ValueError, match="constant"):
        adapt_verifier(np.ones((64, 64)), centres, diameters, az)
    with pytest.raises(ValueError, match="verifier"):
        adapt_verifier(fr.image, centres, diameters, az, verifier=42)
    with pytest.raises(ValueError, match="match_fraction"):
        adapt_verifier(fr.image, centres, diameters, az, match_fraction=0.0)
    with pytest.raises(ValueError, match="sun_azimuth_image_deg"):
        adapt_verifier(fr.image, centres, diameters, float("nan"))
    # Labels of another image or unit: centres transposed, most of them off the image, rims 40 x the detections'.
    with pytest.raises(ValueError, match="centres_xy, diameters: expected"):
        adapt_verifier(fr.image, centres.T, diameters, az)
    with pytest.raises(ValueError, match=r"centres_xy: expected labels in this image's pixels \(384 x 384\)"):
        adapt_verifier(fr.image, np.r_[centres, centres + 2000.0, centres - 2000.0], np.tile(diameters, 3), az)
    with pytest.raises(ValueError, match="diameters: expected labels whose rims are 0.1-10 x the detections'"):
        adapt_verifier(fr.image, centres, 40.0 * diameters, az)


def test_large_rims_are_found_on_the_reduced_image_in_full_image_pixels():
    """Rims of 110-260 px: the coarse pass (the image reduced 4-fold) finds them all, with centres in the full
    image's pixels to within 1 px RMS, better than a search of every size on the full image; a search from
    above coarse_above_px has only that pass, and an image too small for it gives no detections."""
    fr = synthetic_frame(768, n_craters=10, diameter_px=(110, 260), sun_elevation_deg=35, sun_azimuth_deg=70,
                         noise=0.015, seed=1)
    az = fr.sun_azimuth_image_deg
    recall, precision, err = score(detect_craters(fr.image, az).ellipses, fr.ellipses, 768)
    assert recall >= 0.9 and precision >= 0.9
    rms = math.sqrt(np.mean(err**2))
    assert rms < 1.0
    _, _, err_full = score(detect_craters(fr.image, az, coarse_above_px=None).ellipses, fr.ellipses, 768)
    assert math.sqrt(np.mean(err_full**2)) > rms
    only = detect_craters(fr.image, az, min_diameter_px=100)
    assert score(only.ellipses, fr.ellipses, 768)[0] >= 0.9 and np.all(2 * only.ellipses[:, 2] >= 80)
    assert len(detect_craters(fr.image[:300, :300], az, min_diameter_px=200)) == 0
    with pytest.raises(ValueError, match="coarse_above_px"):
        DetectorParams(coarse_above_px=32.0)


def test_labels_csv_reads_and_names_bad_values(tmp_path):
    good = tmp_path / "labels.csv"
    good.write_text("id,x,y,diameter\n7,10.5,20,12\n8,30,40.25,8\n")
    centres, diameters = read_labels_csv(good)
    np.testing.assert_array_equal(centres, [[10.5, 20], [30, 40.25]])
    np.testing.assert_array_equal(diameters, [12, 8])
    for text, match in (("x,y\n1,2\n", "missing diameter"), ("x,y,diameter\n1,2,0\n", "row 2, column diameter"),
                        ("x,y,diameter\n1,2,3\n1,nan,3\n", "row 3, column y"),
                        ("x,y,diameter\n1,abc,3\n", "row 2, column y: expected a number, got 'abc'")):
        (tmp_path / "bad.csv").write_text(text)
        with pytest.raises(ValueError, match=match):
            read_labels_csv(tmp_path / "bad.csv")


def test_candidates_fitted_in_parts_are_fitted_as_in_one(frames, monkeypatch):
    """The rim fits run in parts on threads (``WORKER_THREADS``); each candidate's fit is its own, so any split
    gives the same candidates, in the same order."""
    import craternav.nav.detect as detect

    fr = frames[1]
    fit_blobs, calls = detect._fit_blobs, []
    monkeypatch.setattr(detect, "_fit_blobs", lambda *args: calls.append(len(args[4])) or fit_blobs(*args))
    fits = {}
    for threads in (1, 2):
        monkeypatch.setattr(detect, "WORKER_THREADS", threads)
        calls.clear()
        fits[threads] = detect.candidate_ellipses(fr.image, fr.sun_azimuth_image_deg)
        assert len(calls) == threads and min(calls) > 0
    assert len(fits[1][0]) > 20
    for one, parts in zip(fits[1], fits[2]):
        np.testing.assert_array_equal(one, parts)


def _detections_in_child(frame):
    return len(detect_craters(frame.image, frame.sun_azimuth_image_deg))


def test_a_forked_process_detects_after_its_parent_did(frames):
    """A child forked after the parent's threaded rim fits inherits their pool but not its threads; it must
    make its own, not wait on them forever."""
    import multiprocessing

    fr = frames[1]
    n = len(detect_craters(fr.image, fr.sun_azimuth_image_deg))
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply_async(_detections_in_child, (fr,)).get(timeout=20) == n


def test_rims_cut_by_the_border_are_fitted_without_warnings_or_touching_the_filters(monkeypatch):
    """Rims cut by the border leave profile radii with no point inside the image. The fits run on threads,
    and the warning filters are global to all of them: the detector must not silence warnings by changing the
    filters (two threads doing that at once can leave them changed), and it has nothing to warn about."""
    import warnings

    fr = synthetic_frame(768, n_craters=10, diameter_px=(110, 260), sun_elevation_deg=35, sun_azimuth_deg=70,
                         noise=0.015, seed=1)
    cut = fr.image[100:-100, 150:]  # through several large rims
    used = []
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for name in ("catch_warnings", "simplefilter", "filterwarnings"):
            original = getattr(warnings, name)
            monkeypatch.setattr(warnings, name, lambda *a, _f=original, _n=name, **k: used.append(_n) or _f(*a, **k))
        found = len(detect_craters(cut, fr.sun_azimuth_image_deg))
        monkeypatch.undo()
    assert found > 0 and used == []


def test_a_large_image_with_a_frame_budget_is_warned_about():
    """The candidate budget is the whole image's: an image of more than two frames' area with the frame's
    600 loses the craters ranked beyond it, and says so; with a frame's density of candidates it does not."""
    import warnings

    img = np.random.default_rng(0).random((1500, 1500)).astype(np.float32)
    with pytest.warns(RuntimeWarning, match=r"max_candidates 600 for a 1500 x 1500 image.*about 1288"):
        detect_craters(img, 30.0, min_diameter_px=40.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        detect_craters(img, 30.0, min_diameter_px=40.0, max_candidates=1288)
        detect_craters(img[:1024, :1024], 30.0, min_diameter_px=40.0)


def test_detections_csv_round_trip_is_exact(tmp_path):
    """Every value comes back bit for bit (repr of a float reads as the same float)."""
    rng = np.random.default_rng(7)
    a = rng.uniform(5, 60, 20)
    e = np.c_[rng.uniform(0, 1023, (20, 2)), a, a * rng.uniform(0.5, 1.0, 20), rng.uniform(-np.pi / 2, np.pi / 2, 20)]
    det = Detections(e, rng.uniform(0.01, 3.0, (20, 5)), rng.uniform(0, 1, 20))
    write_detections_csv(tmp_path / "d.csv", det)
    back = read_detections_csv(tmp_path / "d.csv")
    np.testing.assert_array_equal(back.ellipses, det.ellipses)
    np.testing.assert_array_equal(back.sigma, det.sigma)
    np.testing.assert_array_equal(back.score, det.score)


def test_detections_csv_defaults_and_swapped_axes_keep_their_sigmas(tmp_path):
    """read_detections_csv: missing sigmas read as 1 px and 0.1 rad, a missing score as 1; a row with b > a is read
    with its axes (and their sigmas) exchanged and theta turned by pi/2."""
    p = tmp_path / "d.csv"
    p.write_text("x,y,a,b,theta\n1,2,5,3,0.5\n")
    d = read_detections_csv(p)
    np.testing.assert_array_equal(d.sigma, [[1.0, 1.0, 1.0, 1.0, 0.1]])
    np.testing.assert_array_equal(d.score, [1.0])
    p.write_text("x,y,a,b,theta,sigma_x,sigma_y,sigma_a,sigma_b,sigma_theta,score\n"
                 "1,2,3,5,0.5,0.1,0.2,0.3,0.6,0.05,0.9\n")
    d = read_detections_csv(p)
    np.testing.assert_allclose(d.ellipses, [[1.0, 2.0, 5.0, 3.0, 0.5 + math.pi / 2 - math.pi]], rtol=1e-15)
    np.testing.assert_array_equal(d.sigma, [[0.1, 0.2, 0.6, 0.3, 0.05]])
    np.testing.assert_array_equal(d.score, [0.9])


def test_read_image_reads_the_tiffs_opencv_does_not(tmp_path):
    """float16 samples, gray with alpha and colour of other depths are read by tifffile (colour as R, G, B); more
    than four samples are refused in one line."""
    import tifffile

    gray = np.arange(12 * 16, dtype=np.float32).reshape(12, 16)
    tifffile.imwrite(tmp_path / "f16.tif", gray.astype(np.float16))
    tifffile.imwrite(tmp_path / "ga.tif", np.dstack([gray, np.ones_like(gray)]), photometric="minisblack",
                     extrasamples=["unassalpha"])
    tifffile.imwrite(tmp_path / "rgb.tif", np.dstack([np.full((12, 16), v, np.int16) for v in (100, 0, 0)]),
                     photometric="rgb")
    tifffile.imwrite(tmp_path / "five.tif", np.dstack([gray] * 5), photometric="minisblack",
                     planarconfig="contig")
    np.testing.assert_array_equal(read_image(tmp_path / "f16.tif"), gray)  # these integers are exact in float16
    np.testing.assert_array_equal(read_image(tmp_path / "ga.tif"), gray)
    np.testing.assert_allclose(read_image(tmp_path / "rgb.tif"), 29.9, rtol=1e-6)  # 0.299 R
    with pytest.raises(ValueError, match=r"five.tif.*expected a 2-D grayscale array, got shape \(12, 16, 5\)"):
        read_image(tmp_path / "five.tif")


def test_detections_are_written_through_a_link_and_into_a_pipe(tmp_path, frames):
    det = detect_craters(frames[0].image, frames[0].sun_azimuth_image_deg)
    (tmp_path / "real").mkdir()
    os.symlink("real/target.csv", tmp_path / "link.csv")
    write_detections_csv(tmp_path / "link.csv", det)
    assert os.path.islink(tmp_path / "link.csv")
    np.testing.assert_allclose(read_detections_csv(tmp_path / "real" / "target.csv").ellipses, det.ellipses)
    os.mkfifo(tmp_path / "pipe.csv")
    got = []
    reader = threading.Thread(target=lambda: got.append((tmp_path / "pipe.csv").read_text()))
    reader.start()
    write_detections_csv(tmp_path / "pipe.csv", det)
    reader.join(timeout=30)
    assert (tmp_path / "pipe.csv").is_fifo() and got and got[0].count("\n") == len(det) + 1


def test_a_csv_column_given_twice_is_refused(tmp_path):
    """The reader kept the last one's values without a word."""
    (tmp_path / "labels.csv").write_text("x,y,diameter,x\n100,200,30,5\n")
    with pytest.raises(ValueError, match=r"labels.csv: expected each column once, got x more than once"):
        read_labels_csv(tmp_path / "labels.csv")


def test_read_image_converts_colour_with_the_bt601_weights_of_bgr_files(tmp_path):
    """OpenCV's image files hold colour as B, G, R: gray = 0.114 B + 0.587 G + 0.299 R (ITU-R BT.601)."""
    import cv2

    for bgr, gray in (((200, 0, 0), 0.114 * 200), ((0, 0, 200), 0.299 * 200), ((0, 200, 0), 0.587 * 200)):
        cv2.imwrite(str(tmp_path / "c.png"), np.full((8, 12, 3), bgr, np.uint8))
        np.testing.assert_allclose(read_image(tmp_path / "c.png"), gray, atol=0.6)


def test_pixel_helpers_read_shapes_as_rows_then_columns():
    """Images are (rows, columns) = (height, width): on a wide image, a point at u = 300 lies inside it, and the
    no-data clearance is read at its own column."""
    from craternav.nav.detect import _clear_of_nodata
    from craternav.nav.raster import in_image

    shape = (100, 400)
    inside = in_image(np.array([300.0, 10.0, 300.0]), np.array([50.0, 99.0, 100.0]), shape)
    assert inside.tolist() == [True, True, False]
    nodata = np.zeros(shape, bool)
    nodata[:, 290:295] = True
    e = np.array([[300.0, 50.0, 10.0, 10.0, 0.0], [99.0, 50.0, 10.0, 10.0, 0.0]])
    assert _clear_of_nodata(e, nodata).tolist() == [False, True]


def test_detections_on_a_reduced_image_are_enlarged_with_their_sigmas():
    """_enlarged: centres, semi-axes and their sigmas in the full image's pixels (f times the reduced image's);
    the tilt, its sigma and the scores as they are."""
    from craternav.nav.detect import _enlarged

    det = Detections(np.array([[10.0, 20.0, 6.0, 4.0, 0.3]]), np.array([[0.2, 0.3, 0.4, 0.5, 0.06]]), np.array([0.9]),
                     30.0)
    big = _enlarged(det, 4)
    np.testing.assert_allclose(big.ellipses, [[40.0, 80.0, 24.0, 16.0, 0.3]])
    np.testing.assert_allclose(big.sigma, [[0.8, 1.2, 1.6, 2.0, 0.06]])
    assert big.score.tolist() == [0.9] and big.sun_azimuth_image_deg == 30.0
