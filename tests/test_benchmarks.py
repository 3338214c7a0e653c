"""The benchmarks' own scoring: the rules by which `make bench` counts what it prints (it runs only there)."""

import importlib
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))


@pytest.mark.parametrize("name", sorted(p.stem for p in BENCHMARKS.glob("*.py")))
def test_every_benchmark_imports(name):
    """A benchmark reads names from the suite and from the rooms: a rename there must not break `make bench`."""
    assert callable(importlib.import_module(name).main)


def test_real_tile_matching_is_pycda_rule_one_to_one_nearest_first():
    from bench_real import counts, match, prf

    labels = np.array([[100.0, 100.0, 20.0], [300.0, 300.0, 40.0], [500.0, 500.0, 12.0]])
    found = np.array([[101.0, 100.0, 20.0],    # on label 0
                      [104.0, 100.0, 22.0],    # also near label 0, but farther: one to one, so unmatched
                      [300.0, 300.0 + 0.41 * 40, 40.0],  # 0.41 D' from label 1: beyond PyCDA's 0.4
                      [700.0, 700.0, 8.0]])    # on nothing, below a 10 px cut
    matched_found, matched_labels = match(found, labels)
    assert matched_found.tolist() == [True, False, False, False]
    assert matched_labels.tolist() == [True, False, False]
    # Recall over the labels of D >= the cut; false positives among the detections of D >= the cut.
    assert counts(found, labels, 10.0).tolist() == [1, 2, 2]
    assert counts(found, labels, 15.0).tolist() == [1, 1, 2]
    assert prf(1, 2, 2) == pytest.approx((1 / 3, 1 / 3, 1 / 3))
    assert prf(0, 0, 0) == (0.0, 0.0, 0.0)


def test_false_rims_are_told_apart_by_what_lies_under_them():
    from bench_detect import false_rim_causes

    drawn = np.array([[100.0, 100.0, 20.0, 20.0, 0.0], [300.0, 300.0, 20.0, 20.0, 0.0]])
    frame = SimpleNamespace(drawn=drawn, drawn_obscured=np.array([True, False]),
                            destroyed=np.array([[500.0, 500.0, 15.0, 15.0, 0.0]]))
    false = np.array([[102.0, 100.0, 30.0, 30.0, 0.0],   # concentric with the obscured rim, 1.5 x its size
                      [100.0, 110.0, 21.0, 21.0, 0.0],   # its size, half a radius off
                      [300.0, 312.0, 40.0, 40.0, 0.0],   # off the surviving rim and twice its size: neither
                      [301.0, 300.0, 10.0, 10.0, 0.0],   # concentric with it, half its size
                      [501.0, 500.0, 15.0, 15.0, 0.0],   # on the destroyed crater's rim
                      [800.0, 800.0, 15.0, 15.0, 0.0]])  # on nothing
    assert false_rim_causes(false, frame) == {
        "obscured rim, wrong size": 1, "obscured rim, off centre": 1, "surviving rim, wrong size": 1,
        "surviving rim, off centre": 0, "destroyed or erased rim": 1, "no rim": 2}


def test_rims_are_carried_to_the_ground_and_their_bowls_measured_on_the_dem(tmp_path):
    """ground_circles puts a rim's centre pixel where the depth map says and scales its axis by depth over focal
    length; dem_bowls finds the stamped crater's bowl under a circle on it and none on the flat ground beside it."""
    from bench_detect import dem_bowls, ground_circles

    from craternav.terrain import Population, TerrainParams, grid_origin, stamp_craters
    from craternav.terrain.generate import Terrain

    # A nadir camera 1000 m above (3, -7), its principal point on a pixel: x right is east, y down is south.
    f, c, height = 500.0, 64.0, 1000.0
    K, R = [[f, 0, c], [0, f, c], [0, 0, 1]], np.diag([1.0, -1.0, -1.0])
    t = -R @ np.array([3.0, -7.0, height])
    (tmp_path / "frames").mkdir()
    np.save(tmp_path / "frames" / "000000.depth.npy", np.full((128, 128), height, np.float32))
    meta = {"depth": "000000.depth.npy", "K": K, "R_cw": R.tolist(), "t_cw": t.tolist()}
    rims = np.array([[c + 0.3, c - 0.2, 1.0, 1.0, 0.0], [c + 10, c - 5, 2.0, 1.5, 0.3]])  # the centre pixel counts
    one, two = ground_circles(tmp_path, meta, [rims, rims[1:]])
    np.testing.assert_allclose(one, [[3.0, -7.0, 2.0], [23.0, 3.0, 4.0]])
    np.testing.assert_allclose(two, [[23.0, 3.0, 4.0]])

    params = TerrainParams(size_px=256)
    dem = np.zeros((256, 256), np.float32)
    cat = stamp_craters(dem, Population([40.0], [3.0], [-7.0], [0.0]), params)
    tile = Terrain(dem, params.spacing_m, grid_origin(dem.shape, params.spacing_m), cat, params, 0)
    bowls = dem_bowls(tile, {"on it": [[3.0, -7.0, 20.0]], "beside it": [[150.0, 100.0, 20.0]],
                             "off the tile": [[5000.0, 0.0, 20.0]]})
    assert set(bowls) == {"on it", "beside it"}
    assert bowls["on it"][0] == 1.0 and bowls["on it"][1] == pytest.approx(cat.depth[0] / 40.0, rel=0.05)
    assert bowls["beside it"] == (0.0, 0.0)


def test_precision_recall_curve_counts_each_threshold_and_the_figure_is_written(tmp_path):
    """frame_pr_curve: recall over the true rims of D >= 20 px, precision over the detections of D >= 20 px
    against every drawn rim, at each min_score; write_pr_figure writes a PNG."""
    from bench_detect import PR_MIN_SCORES, frame_pr_curve, write_pr_figure

    from craternav.nav.detections import Detections

    truth = np.array([[100.0, 100.0, 20.0, 20.0, 0.0], [300.0, 300.0, 15.0, 15.0, 0.0], [50.0, 50.0, 5.0, 5.0, 0.0]])
    drawn = np.vstack([truth, [[500.0, 500.0, 12.0, 12.0, 0.0]]])
    found = np.array([[101.0, 100.0, 20.0, 20.0, 0.0],   # on a true rim, score 0.99
                      [500.0, 501.0, 12.0, 12.0, 0.0],   # on a drawn rim the truth leaves out, 0.85
                      [700.0, 700.0, 12.0, 12.0, 0.0],   # on nothing, 0.6
                      [300.0, 300.0, 15.0, 15.0, 0.0],   # on a true rim, 0.4
                      [52.0, 50.0, 5.0, 5.0, 0.0]])      # below 20 px: neither counted nor counting, 0.9
    det = Detections(found, np.ones((5, 5)), np.array([0.99, 0.85, 0.6, 0.4, 0.9]), 0.0)
    curve = frame_pr_curve(det, truth, drawn)
    expected = {0.3: (1.0, 0.75), 0.5: (0.5, 2 / 3), 0.6: (0.5, 2 / 3), 0.7: (0.5, 1.0), 0.8: (0.5, 1.0),
                0.9: (0.5, 1.0), 0.95: (0.5, 1.0), 0.98: (0.5, 1.0)}
    np.testing.assert_allclose(curve, [expected[t] for t in PR_MIN_SCORES])
    path = write_pr_figure(tmp_path / "pr.png", "test", {"a": tuple(curve.T)}, target=(0.9, 0.95),
                           f1_levels=(0.7,), marks={"b": (0.6, 0.8)})
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_centre_training_is_mirror_symmetric_and_scores_the_scored_rims():
    """train_centres' model, fitted on the samples and their mirror images about the sun axis, predicts the mirror
    of its offset for a mirrored rim; its score counts the rims of 20 px and more, moved where the model applies."""
    from train_centres import Samples, fitted, rms_px, up_to

    from craternav.nav.centres import CENTRE_SCALARS_MIRRORED

    rng = np.random.default_rng(2)
    n = 1200  # the model's 958 terms need more samples than that (each also mirrored)
    patches, scalars = rng.normal(size=(n, 16, 16)), rng.normal(size=(n, 6))
    targets = np.column_stack([0.05 * patches[:, 3, 5], 0.05 * patches[:, 8, 2]])
    frames = np.tile(np.eye(2), (n, 1, 1)) * rng.uniform(5, 30, n)[:, None, None]
    axes = frames[:, 0, 0]
    s = Samples(patches, scalars, targets, frames, axes)
    model = fitted([s], 1.0)
    assert model.max_axis_px == axes.max()
    mirrored = model.offsets(patches[:, :, ::-1], scalars * CENTRE_SCALARS_MIRRORED)
    np.testing.assert_allclose(mirrored, model.offsets(patches, scalars) * [1, -1], atol=1e-7)
    scored = 2 * axes >= 20
    err = np.hypot(*np.einsum("nij,nj->ni", frames, targets).T)[scored]
    assert rms_px(s, None) == pytest.approx(np.sqrt(np.mean(err ** 2)))
    assert rms_px(s, model) < rms_px(s, None)
    # Above its largest rim the model leaves a detection as it is.
    smallest = up_to(model, [s], 0.0)
    assert smallest.max_axis_px == axes.min() and rms_px(s, smallest) == rms_px(s, None)


def test_verifier_training_weighs_only_the_candidates_on_obscured_rims_alone_less():
    """train_detect --obscured-weight: a crater candidate whose only rims are flagged obscured weighs that much less;
    one also on a clear rim, and every false one, keep their frame's weight."""
    from train_detect import verifier_weights

    frame = np.array([1.0, 1.0, 2.0, 2.0])
    on_drawn, on_clear = np.array([1.0, 1.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(verifier_weights(frame, on_drawn, on_clear, 0.1), [1.0, 0.1, 2.0, 0.2])
    np.testing.assert_array_equal(verifier_weights(frame, on_drawn, on_clear, 1.0), frame)


def test_verifier_training_sees_each_synthetic_frame_under_the_opposite_sun_without_rims():
    """The verifier's negatives of a wrong sun: every synthetic training frame again, after all of them, its sun
    turned half round and no rim drawn; the centre model's training (opposite_sun off) sees only the frames."""
    from train_detect import synthetic_training_frames

    plain = list(synthetic_training_frames(2))
    both = list(synthetic_training_frames(2, opposite_sun=True))
    assert len(plain) == 2 and len(both) == 4
    for (_, image, az, rims), (name, flipped, flipped_az, none) in zip(both[:2], both[2:]):
        assert name.endswith("opposite-sun")
        np.testing.assert_array_equal(flipped, image)
        assert flipped_az == pytest.approx(az + 180.0) and len(rims) > 0 and none.shape == (0, 5)
    for (_, a, az_a, rims_a), (_, b, az_b, rims_b) in zip(plain, both):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(rims_a, rims_b)
        assert az_a == az_b
