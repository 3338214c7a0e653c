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

K = np.array([[1236.1, 0, 511.5], [0, 1236.1, 511.5], [0, 0, 1]])


def _flat_depth(R, t, width=1024, height=1024):
    """z-depth of the plane z = 0 seen by the camera (independent of the code under test)."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    rays_w = rays_c @ R          # R.T @ d for each ray
    centre_w = -R.T @ t
    s = -centre_w[2] / rays_w[..., 2]
    return np.where(s > 0, s, np.nan).astype(np.float32)   # z-depth = s since rays_c has unit z


def test_visible_craters_inside_frame_and_unoccluded():
    R = attitude_to_R_cw(0, 0, 0)
    t = -R @ np.array([0, 0, 2000.0])
    depth = _flat_depth(R, t)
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


def test_match_ellipses_one_to_one_with_gates():
    truth = np.array([[100, 100, 20, 18, 0], [300, 300, 40, 40, 0], [500, 500, 10, 10, 0.0]])
    found = np.array([[101, 99, 21, 18, 0], [100, 100, 60, 60, 0], [330, 300, 40, 40, 0], [500.5, 500, 9, 9, 0.0]])
    it, jf = match_ellipses(truth, found)
    assert dict(zip(it.tolist(), jf.tolist())) == {0: 0, 2: 3}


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


def test_atomic_write_leaves_nothing_on_failure(tmp_path, monkeypatch):
    target = tmp_path / "a.json"
    write_json(target, {"x": np.float32(1.5), "bad": float("nan"), "arr": np.arange(3)})
    assert json.loads(target.read_text()) == {"x": 1.5, "bad": None, "arr": [0, 1, 2]}

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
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
           "identification": SimpleNamespace(matches={0: 7}, pose=None, reason="test"),
           "t_detect_s": 0.0, "t_identify_s": 0.0}
    row = score_frame(spec, np.array([7]), truth, nav, 20.0, real)
    assert row["recall"] == 1.0 and row["precision"] == pytest.approx(2 / 3)
    assert row["n_correct_ids"] == 1 and row["pose_ok"] is False and row["status"] == "test"
    assert score_frame(spec, np.array([7]), truth, nav, 20.0)["precision"] == pytest.approx(1 / 3)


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
    assert priors[0].position_sigma_m == 20.0
