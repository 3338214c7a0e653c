"""The whole loop on a tiny scene: files as CONTRACT.md fixes them, resumable datasets, Dask, failures, CLI."""

import csv
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from craternav.scenes.cli import main
from craternav.scenes.dataset import build_dataset
from craternav.scenes.pipeline import load_world
from craternav.scenes.runner import run_scene

TINY = """
name = "tiny"
seed = 3
[terrain]
size_px = 160
spacing_m = 2.0
[camera]
width = 128
height = 128
fov_deg = 45.0
[trajectory]
kind = "poses"
poses = [{ position_m = [0.0, 0.0, 300.0] }, { position_m = [10.0, 5.0, 280.0], attitude_deg = [2.0, 1.0, 5.0] }]
[sun]
elevation_deg = [30.0]
azimuth_deg = [90.0, 200.0]
[render]
spp = 2
[nav]
min_truth_diameter_px = 8.0
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "tiny.toml"
    path.write_text(TINY)
    return path


@pytest.fixture(scope="module")
def tiny_random(tmp_path_factory):
    """The tiny scene with random views and Suns: as many frames as a dataset asks for."""
    path = tmp_path_factory.mktemp("scene") / "tiny_random.toml"
    text = TINY.split("[trajectory]")[0] + """[trajectory]
kind = "random"
altitude_range_m = [260.0, 320.0]
xy_range_m = 10.0
attitude_sigma_deg = 2.0
[sun]
sampling = "random"
elevation_deg = [25.0, 50.0]
azimuth_deg = [0.0, 360.0]
[render]
spp = 2
"""
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def ran(tiny, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    summary = run_scene(tiny, out, progress=False)
    return out, summary


def test_run_writes_contract_outputs(ran):
    out, summary = ran
    for name in ("dem.tif", "craters.csv", "terrain.ply", "terrain.json"):
        assert (out / "terrain" / name).is_file()
    frames = sorted((out / "frames").glob("??????.json"))
    assert [p.stem for p in frames] == ["000000", "000001", "000002", "000003"]
    assert not list((out / "frames").glob("*.mask.png"))   # masks are for datasets only
    meta = json.loads(frames[1].read_text())
    for key in ("image", "depth", "K", "R_cw", "t_cw", "sun_direction_w", "sun_azimuth_deg", "sun_elevation_deg",
                "craters", "estimate"):
        assert key in meta
    image = cv2.imread(str(frames[1].parent / meta["image"]), cv2.IMREAD_UNCHANGED)
    assert image.dtype == np.uint16 and image.shape == (128, 128) and image.std() > 0
    depth = np.load(frames[1].parent / meta["depth"])
    assert depth.dtype == np.float32 and depth.shape == (128, 128)
    # The nadir frame's centre pixel looks straight down from 300 m onto terrain near z = 0.
    centre = json.loads(frames[0].read_text())
    d0 = np.load(frames[0].parent / centre["depth"])
    assert 250 < d0[64, 64] < 350
    R = np.array(meta["R_cw"])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    for crater in meta["craters"]:
        x, y, a, b, theta = crater["ellipse"]
        assert 0 <= x < 128 and 0 <= y < 128 and a >= b > 0 and -np.pi / 2 <= theta < np.pi / 2
    rows = (out / "results.csv").read_text().splitlines()
    assert len(rows) == 5 and rows[0].startswith("frame,status")
    saved = json.loads((out / "summary.json").read_text())
    assert saved["frames"] == 4 and saved["failed_frames"] == 0
    assert "sun_elevation_15_60" in saved and saved["time_per_frame_s"]["t_render_s"] > 0
    page = (out / "report.html").read_text()
    assert "data:image/png;base64," in page and "http://" not in page and "https://" not in page


SMALL = TINY.replace("size_px = 160", "size_px = 560").replace("width = 128", "width = 512").replace(
    "height = 128", "height = 512").replace("[0.0, 0.0, 300.0]", "[0.0, 0.0, 700.0]").replace(
    "[10.0, 5.0, 280.0]", "[15.0, 5.0, 680.0]").replace("[90.0, 200.0]", "[200.0]").replace(
    "min_truth_diameter_px = 8.0", 'min_truth_diameter_px = 12.0\nprior = "previous"')


@pytest.fixture(scope="module")
def posed(tmp_path_factory):
    """A scene small enough for the suite whose two frames get their poses: the first lost in space, the second
    tracked from it."""
    path = tmp_path_factory.mktemp("scene") / "small.toml"
    path.write_text(SMALL)
    out = tmp_path_factory.mktemp("posed")
    return out, run_scene(path, out, progress=False)


def test_a_posed_run_writes_its_estimates_and_truth_consistently(posed):
    """The frame JSON's truth and estimate are CONTRACT.md's (x_cam = R_cw x_world + t_cw, the Sun's azimuth
    clockwise from north), results.csv's errors are those of that estimate, and the image is lit from the Sun
    the JSON names."""
    from craternav.nav.crlb import rotation_angle
    from craternav.nav.detect import estimate_sun_azimuth_image_deg, image_sun_azimuth_deg

    out, summary = posed
    rows = list(csv.DictReader((out / "results.csv").open()))
    assert [(r["pose_ok"], r["wrong_pose"], r["mode"]) for r in rows] == [("True", "False", "lost_in_space"),
                                                                          ("True", "False", "prior")]
    assert summary["all"]["pose_rate"] == 1.0 and summary["all"]["wrong_poses"] == 0
    for row, path in zip(rows, sorted((out / "frames").glob("??????.json"))):
        meta = json.loads(path.read_text())
        R, t, position = (np.array(meta[k]) for k in ("R_cw", "t_cw", "position_w"))
        np.testing.assert_allclose(position, -R.T @ t, atol=1e-9)
        R_est, t_est = np.array(meta["estimate"]["R_cw"]), np.array(meta["estimate"]["t_cw"])
        error_m = np.linalg.norm(-R_est.T @ t_est - position)
        assert error_m == pytest.approx(float(row["position_error_m"]), rel=1e-6) and error_m < 0.01 * position[2]
        assert np.degrees(rotation_angle(R_est, R)) == pytest.approx(float(row["attitude_error_deg"]), abs=1e-6)
        az, el = np.radians(meta["sun_azimuth_deg"]), np.radians(meta["sun_elevation_deg"])
        np.testing.assert_allclose(meta["sun_direction_w"], [np.sin(az) * np.cos(el), np.cos(az) * np.cos(el),
                                                             np.sin(el)], atol=1e-9)
        image = cv2.imread(str(path.parent / meta["image"]), cv2.IMREAD_UNCHANGED)
        lit = image_sun_azimuth_deg(meta["sun_direction_w"], np.array(meta["K"]), R, t, position * [1, 1, 0])
        assert abs((estimate_sun_azimuth_image_deg(image) - lit + 180) % 360 - 180) < 15


def test_coco_labels_hold_every_rim_of_the_run(ran, tmp_path, capsys):
    from craternav.scenes.coco import write_coco

    out, _ = ran
    metas = {int(p.stem): json.loads(p.read_text()) for p in sorted((out / "frames").glob("??????.json"))}
    path, n_images, n_truth = write_coco(out, out=tmp_path / "truth.json")
    coco = json.loads(path.read_text())
    assert n_images == len(coco["images"]) == 4 and coco["categories"][0]["name"] == "crater"
    assert n_truth == len(coco["annotations"]) == sum(len(m["craters"]) for m in metas.values()) > 0
    for image in coco["images"]:
        assert (image["width"], image["height"]) == (128, 128) and (out / image["file_name"]).is_file()
    for ann in coco["annotations"]:
        truth = {c["id"]: c["ellipse"] for c in metas[ann["image_id"]]["craters"]}
        x, y, a, b, theta = ellipse = truth[ann["crater_id"]]
        np.testing.assert_allclose(ann["ellipse"], ellipse)
        # A whole rim: its box is the ellipse's, its area pi a b (to the 32-gon's 1 %), both in COCO's pixels,
        # whose (0, 0) is the top-left pixel's corner: half a pixel from CONTRACT.md's.
        half = np.hypot([a * np.cos(theta), a * np.sin(theta)], [b * np.sin(theta), b * np.cos(theta)])
        np.testing.assert_allclose(ann["bbox"], [x + 0.5 - half[0], y + 0.5 - half[1], 2 * half[0], 2 * half[1]],
                                   atol=1e-9)
        assert abs(ann["area"] - np.pi * a * b) < 0.01 * np.pi * a * b and ann["surviving"]
        poly = np.reshape(ann["segmentation"][0], (32, 2))
        np.testing.assert_allclose(poly.mean(axis=0), [x + 0.5, y + 0.5], atol=1e-9)
    _, _, n_drawn = write_coco(out, rims="drawn", out=tmp_path / "drawn.json")
    drawn = json.loads((tmp_path / "drawn.json").read_text())["annotations"]
    assert n_drawn == len(drawn) > n_truth and not all(a["surviving"] for a in drawn)
    for ann in drawn:  # rims cut by the border stay inside the image, 128 px to its far edges
        x0, y0, w, h = ann["bbox"]
        poly = np.reshape(ann["segmentation"][0], (-1, 2))
        assert x0 >= 0 and y0 >= 0 and x0 + w <= 128 and y0 + h <= 128 and 0 <= poly.min() <= poly.max() <= 128
        # The box is that of the rim's part in the image: of the ellipse's points in it, densely sampled (the
        # whole ellipse's box, cut to the image, is larger where the border cuts the rim).
        x, y, a, b, theta = ann["ellipse"]
        t = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
        pts = np.c_[x + a * np.cos(t) * np.cos(theta) - b * np.sin(t) * np.sin(theta),
                    y + a * np.cos(t) * np.sin(theta) + b * np.sin(t) * np.cos(theta)] + 0.5
        pts = pts[np.all((pts >= 0) & (pts <= 128), axis=1)]
        np.testing.assert_allclose([x0, y0, x0 + w, y0 + h], np.r_[pts.min(axis=0), pts.max(axis=0)],
                                   atol=1e-3 * a + 1e-3)
    assert any(a["bbox"][0] + a["bbox"][2] == 128 or a["bbox"][0] == 0 for a in drawn)
    _, _, n_big = write_coco(out, rims="drawn", min_diameter_px=20, out=tmp_path / "big.json")
    assert n_big == sum(2 * a["ellipse"][2] >= 20 for a in drawn) < n_drawn
    assert main(["coco", str(out), "--out", str(tmp_path / "cli.json")]) == 0
    assert capsys.readouterr().out.startswith(f"{n_truth} truth rims in 4 images -> ")
    assert main(["coco", str(tmp_path)]) == 2
    assert "expected frames/NNNNNN.json" in capsys.readouterr().err
    (tmp_path / "frames").mkdir()
    (tmp_path / "frames" / "000000.json").write_text("{}")
    assert main(["coco", str(tmp_path)]) == 2
    assert "000000.json: expected the key 'image'" in capsys.readouterr().err
    # A frame whose drawn rims are gone is named; --out onto a folder is refused before any work.
    (out / "frames" / "000001.drawn.csv").rename(tmp_path / "kept.csv")
    assert main(["coco", str(out), "--rims", "drawn", "--out", str(tmp_path / "d2.json")]) == 2
    assert "000001.json: expected its drawn rims in 000001.drawn.csv, which is missing" in capsys.readouterr().err
    (tmp_path / "kept.csv").rename(out / "frames" / "000001.drawn.csv")
    assert main(["coco", str(out), "--out", str(tmp_path)]) == 2
    assert "--out: expected a file name, got the folder" in capsys.readouterr().err


def test_truth_ellipses_match_catalogue_projection(ran):
    """The JSON's rims are the catalogue's circles projected through the frame's own K, R, t."""
    from craternav.nav.catalogue import read_catalogue_csv

    out, _ = ran
    cat = read_catalogue_csv(out / "terrain" / "craters.csv")
    meta = json.loads((out / "frames" / "000001.json").read_text())
    ell, _ = cat.project(np.array(meta["K"]), np.array(meta["R_cw"]), np.array(meta["t_cw"]))
    where = {int(i): k for k, i in enumerate(cat.ids)}
    for crater in meta["craters"]:
        np.testing.assert_allclose(crater["ellipse"], ell[where[crater["id"]]], rtol=1e-9, atol=1e-9)
    # Every rim drawn on the DEM in view (a CSV beside the JSON) holds the surviving ones, flagged, and obscured
    # ones the catalogue leaves out, from terrain/craters_all.csv (the same projection).
    with open(out / "frames" / meta["craters_drawn"]) as fh:
        drawn = {int(r["id"]): r for r in csv.DictReader(fh)}
    with open(out / "terrain" / "craters_all.csv") as fh:
        every = {int(r["id"]): r for r in csv.DictReader(fh)}
    assert {c["id"] for c in meta["craters"]} <= set(drawn)
    assert all(r["surviving"] == str(int(cid in where)) for cid, r in drawn.items())
    assert any(r["surviving"] == "0" for r in drawn.values())
    for cid, r in drawn.items():
        assert every[cid]["destroyed"] == "0" and every[cid]["erased"] == "0"
        assert every[cid]["surviving"] == r["surviving"]
        if cid in where:
            np.testing.assert_allclose([float(r[k]) for k in "x y a b theta".split()], ell[where[cid]], rtol=1e-9)


def test_the_truth_leaves_out_rims_in_the_dark(tiny, ran):
    """Under a sun 2 deg high one of the tiny scene's rims lies wholly in a shadow: the frame truth leaves it out
    and keeps the others, every one of them lit somewhere inside."""
    import dataclasses

    from craternav.render import sun_direction
    from craternav.scenes.frames import _lit_inside, frame_specs, visible_craters
    from craternav.scenes.pipeline import render_frame

    out, _ = ran
    world = load_world(tiny, out / "terrain")
    spec = dataclasses.replace(frame_specs(world.scene.model, 1)[0], sun_elevation_deg=2.0)
    rendered = render_frame(world, spec)
    lit = world.renderer.render(world.K, spec.R_cw, spec.t_cw, sun_direction(spec.sun_azimuth_deg, 2.0),
                                irradiance_w_m2=world.scene.model.sun.irradiance_w_m2, seed=spec.seed)
    cat = world.truth
    ids, ell = visible_craters(cat.ids, cat.centers, cat.normals, cat.radii, world.K, spec.R_cw, spec.t_cw,
                               *world.size, lit.depth)
    dark = ~_lit_inside(ell, lit.radiance)
    assert dark.sum() == 1
    assert sorted(rendered["truth_ids"]) == sorted(ids[~dark])
    assert not np.isin(ids[dark], rendered["real_ids"]).any()


def test_a_degraded_map_spreads_its_spurious_craters_over_the_whole_tile(ran, tmp_path):
    """[nav.map] spurious craters are placed uniformly over the tile (160 px of 2 m, centred on the origin), as an
    orbital survey's false entries would lie anywhere on it."""
    out, _ = ran
    scene = tmp_path / "spurious.toml"
    scene.write_text(TINY.replace("[nav]\n", "[nav.map]\nspurious_frac = 2.0\n[nav]\n"))
    world = load_world(scene, out / "terrain")
    fake = ~np.isin(world.nav_map.ids, world.truth.ids)
    assert fake.sum() == 2 * len(world.truth.ids) > 20
    xy = world.nav_map.centers[fake, :2]
    assert np.abs(xy).max() <= 160.0 and np.all(np.abs(xy).max(axis=0) > 140.0)


def _frame_bytes(out: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted((out / "frames").iterdir()) if not p.name.startswith(".")}


# Enough frames that the kill, polled for just after the first one is written, lands mid-run.
KILLED_FRAMES = 8


def _dataset_process(scene, out):
    return subprocess.Popen([sys.executable, "-m", "craternav.scenes.cli", "dataset", str(scene), "--out", str(out),
                             "--frames", str(KILLED_FRAMES), "--quiet"], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)


def _finished(proc) -> tuple[int, str]:
    """Wait for a dataset process; its exit status and its stderr (the pipe read and closed)."""
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err.decode()


def test_dataset_killed_and_rerun_equals_an_uninterrupted_run(tiny_random, tmp_path):
    whole, part = tmp_path / "whole", tmp_path / "part"
    assert _finished(_dataset_process(tiny_random, whole))[0] == 0
    run = _dataset_process(tiny_random, part)
    deadline = time.monotonic() + 120
    while not (part / "frames" / "000000.json").exists() and time.monotonic() < deadline:
        time.sleep(0.01)
    run.kill()                                      # mid-run, wherever it is
    _finished(run)
    assert len(list((part / "frames").glob("??????.json"))) < KILLED_FRAMES
    (part / "frames" / ".000002.png.x.tmp").write_bytes(b"partial")   # as a kill mid-write leaves it
    code, err = _finished(_dataset_process(tiny_random, part))
    assert code == 0, err
    assert _frame_bytes(part) == _frame_bytes(whole)
    assert json.loads((part / "index.json").read_text()) == json.loads((whole / "index.json").read_text())
    index = json.loads((whole / "index.json").read_text())
    assert [f["frame"] for f in index["frames"]] == list(range(KILLED_FRAMES))
    assert (whole / index["frames"][0]["mask"]).is_file()


def test_dataset_redoes_a_frame_whose_json_is_missing(tiny, tmp_path, capsys):
    assert main(["dataset", str(tiny), "--out", str(tmp_path), "--frames", "2", "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == f"2 of 2 frames -> {tmp_path / 'index.json'}"
    # Neither another scene's dataset nor a run goes into its folder, and it goes into no run's.
    other = tmp_path.parent / f"{tmp_path.name}_other.toml"
    other.write_text(TINY.replace('name = "tiny"', 'name = "other"'))
    for argv, words in ((["dataset", str(other), "--frames", "2"], "holds the dataset of scene 'tiny', seed 3"),
                        (["run", str(tiny)], "got a dataset's (index.json)")):
        assert main([*argv, "--out", str(tmp_path), "--quiet"]) == 2
        assert words in capsys.readouterr().err
    (tmp_path.parent / f"{tmp_path.name}_run").mkdir()
    (tmp_path.parent / f"{tmp_path.name}_run" / "results.csv").write_text("frame\n")
    assert main(["dataset", str(tiny), "--out", str(tmp_path.parent / f"{tmp_path.name}_run"), "--frames", "1"]) == 2
    assert "got a run's (results.csv)" in capsys.readouterr().err
    # Nor does the same scene with other settings, whose frames would differ (here in size), nor into frames
    # whose settings are not known.
    changed = tmp_path.parent / f"{tmp_path.name}_changed.toml"
    changed.write_text(TINY.replace("height = 128", "height = 96"))
    assert main(["dataset", str(changed), "--out", str(tmp_path), "--frames", "3", "--quiet"]) == 2
    assert "holds the dataset of scene 'tiny', seed 3 with other settings" in capsys.readouterr().err
    loose = tmp_path.parent / f"{tmp_path.name}_loose"
    (loose / "frames").mkdir(parents=True)
    (loose / "frames" / "000000.json").write_text("{}")
    assert main(["dataset", str(tiny), "--out", str(loose), "--frames", "1", "--quiet"]) == 2
    assert "holds frames without a dataset's scene.json" in capsys.readouterr().err
    assert sorted(p.name for p in loose.rglob("*")) == ["000000.json", "frames"]
    (tmp_path / "frames" / "000001.json").unlink()
    (tmp_path / "frames" / "000001.png").write_bytes(b"half")
    done = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "frames").glob("000000.*")}
    build_dataset(tiny, tmp_path, 2, progress=False)
    assert (tmp_path / "frames" / "000001.json").is_file()
    assert cv2.imread(str(tmp_path / "frames" / "000001.png"), cv2.IMREAD_UNCHANGED).shape == (128, 128)
    # Only the missing frame was rendered: the finished one's files were left as they were.
    assert {p.name: p.stat().st_mtime_ns for p in (tmp_path / "frames").glob("000000.*")} == done
    # The index names each frame's own files and Sun, as its JSON does.
    for entry in json.loads((tmp_path / "index.json").read_text())["frames"]:
        meta = json.loads((tmp_path / entry["json"]).read_text())
        assert (entry["image"], entry["depth"]) == (f"frames/{meta['image']}", f"frames/{meta['depth']}")
        assert (entry["sun_azimuth_deg"], entry["sun_elevation_deg"]) == (meta["sun_azimuth_deg"],
                                                                          meta["sun_elevation_deg"])
        assert entry["altitude_m"] == pytest.approx(meta["position_w"][2])


def test_render_writes_the_runs_frames_without_navigating(ran, tiny, tmp_path, capsys):
    out = tmp_path / "render"
    assert main(["render", str(tiny), "--out", str(out), "--frames", "2", "--quiet"]) == 0
    assert capsys.readouterr().out.strip() == f"wrote 2 frames to {out / 'frames'}"
    assert sorted(p.name for p in (out / "frames").iterdir()) == [
        f"00000{i}.{ext}" for i in (0, 1) for ext in ("depth.npy", "drawn.csv", "json", "png")]
    assert not (out / "summary.json").exists() and not (out / "report.html").exists()
    assert [r["status"] for r in csv.DictReader((out / "results.csv").open())] == ["rendered", "rendered"]
    # The same frames as the whole loop renders, to the bit, and no estimate in their JSON.
    for name in ("000000", "000001"):
        mine = cv2.imread(str(out / "frames" / f"{name}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(mine, cv2.imread(str(ran[0] / "frames" / f"{name}.png"), cv2.IMREAD_UNCHANGED))
        assert "estimate" not in json.loads((out / "frames" / f"{name}.json").read_text())


def test_dataset_refuses_a_damaged_index_and_no_frames_before_any_work(tiny, tmp_path, capsys):
    (tmp_path / "index.json").write_text('{"scene": "tiny"')
    assert main(["dataset", str(tiny), "--out", str(tmp_path), "--frames", "1", "--quiet"]) == 2
    assert f"{tmp_path / 'index.json'}: expected a dataset's index" in capsys.readouterr().err
    assert main(["dataset", str(tiny), "--out", str(tmp_path / "new"), "--frames", "0", "--quiet"]) == 2
    assert "argument --frames: expected a positive integer, got '0'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--frames: expected a positive number of frames, got 0"):
        build_dataset(tiny, tmp_path / "new", 0, progress=False)
    # Nothing was written: no terrain, no frames, and the damaged index as it was.
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["index.json"]
    assert (tmp_path / "index.json").read_text() == '{"scene": "tiny"'


def test_failed_frame_is_recorded_and_the_run_goes_on(tmp_path, capsys):
    scene = tmp_path / "sky.toml"
    scene.write_text(TINY.replace('{ position_m = [10.0, 5.0, 280.0], attitude_deg = [2.0, 1.0, 5.0] }',
                                  '{ position_m = [10.0, 5.0, 280.0], attitude_deg = [180.0, 0.0, 0.0] }')
                     + "[run]\nsample_frames = 1\n")
    # Every frame is run and written, and the exit status says that some failed.
    assert main(["run", str(scene), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["frames"] == 4 and summary["failed_frames"] == 2
    assert (tmp_path / "out" / "report.html").read_text().count("<figcaption>frame ") == 1  # of the 2 written
    assert "2 failed (their errors: " in capsys.readouterr().out  # not just "no pose"
    assert sorted(p.stem for p in (tmp_path / "out" / "frames").glob("??????.json")) == ["000000", "000001"]
    assert "error" in (tmp_path / "out" / "results.csv").read_text()
    # Rendered into the same folder: the frames' errors are in its results, and the run's summary and report,
    # of other frames, are gone.
    assert main(["render", str(scene), "--out", str(tmp_path / "out"), "--quiet"]) == 1
    assert f"wrote 2 frames to {tmp_path / 'out' / 'frames'} (2 failed; their errors: " in capsys.readouterr().out
    assert [r["status"][:6] for r in csv.DictReader((tmp_path / "out" / "results.csv").open())] == [
        "render", "render", "error:", "error:"]
    assert not (tmp_path / "out" / "summary.json").exists() and not (tmp_path / "out" / "report.html").exists()
    # Run again into the same folder with one frame: the earlier run's other frames do not stay beside it.
    assert main(["run", str(scene), "--out", str(tmp_path / "out"), "--quiet", "--frames", "1"]) == 0
    assert sorted(p.name for p in (tmp_path / "out" / "frames").iterdir() if p.name.startswith("000001")) == []
    assert (tmp_path / "out" / "frames" / "000000.json").is_file()


def test_tracking_runs_in_order_and_refuses_parallel_workers(tmp_path, capsys):
    scene = tmp_path / "track.toml"
    scene.write_text(TINY.replace("[nav]\n", '[nav]\nprior = "previous"\n'))
    assert main(["run", str(scene), "--out", str(tmp_path / "par"), "--workers", "2", "--quiet"]) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'prior = "previous"' in err and "2 workers" in err
    assert not (tmp_path / "par").exists()
    summary = run_scene(scene, tmp_path / "seq", progress=False, report=False)
    assert summary["frames"] == 4 and summary["failed_frames"] == 0


def test_dask_local_cluster_gives_the_same_frames(tiny, ran, tmp_path):
    distributed = pytest.importorskip("dask.distributed")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        run_scene(tiny, tmp_path, frames=2, scheduler=cl.scheduler_address, progress=False, report=False)
    out, _ = ran
    for k in ("000000.png", "000001.depth.npy"):
        assert (tmp_path / "frames" / k).read_bytes() == (out / "frames" / k).read_bytes()


def test_cli_version(capsys):
    import importlib.metadata as md

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"craternav {md.version('craternav')}"


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sun]\nelevation_deg = 200\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("craternav: error: ") and "sun.elevation_deg" in err and "\n" not in err
    assert main(["detect", str(tmp_path / "nothing.png"), "--out", str(tmp_path / "d.csv")]) == 2
    assert "nothing.png" in capsys.readouterr().err
    assert main(["report", str(tmp_path)]) == 2
    assert not (tmp_path / "o").exists()
    capsys.readouterr()
    # Argument errors too: one line (argparse's usage block left out), naming the option and --help.
    # Input files that are not there and outputs that cannot be written are found so, before any work.
    (tmp_path / "afile").write_text("x")
    afile, out = str(tmp_path / "afile"), str(tmp_path / "o")
    for argv, words in ((["terrain", str(bad), "--out", "x", "--spacing", "-1"], ("--spacing", "positive")),
                        (["detect", afile], ("--out",)), (["bogus"], ("bogus",)), ([], ("COMMAND",)),
                        (["detect", "x.png", "--out", out], ("IMAGE", "existing file", "x.png")),
                        (["terrain", str(bad), "--out", afile], ("--out", "expected a folder", "afile")),
                        (["run", str(bad), "--out", f"{afile}/run"], ("--out", "afile' is a file")),
                        (["adapt", afile, afile, "--out", str(tmp_path)], ("--out", "expected a file name")),
                        (["catalogue", afile, "--site", "0", "0", "--body", "moon", "--within-km", "5",
                          "--out", f"{out}/"], ("--out", "the folder")),
                        (["navigate", afile, "--catalogue", "nope.csv", "--fov-deg", "45", "--out", out],
                         ("--catalogue", "nope.csv")),
                        (["terrain", str(bad), "--out", ""], ("--out", "expected a folder, got ''")),
                        (["terrain", str(bad), "--out", "/proc/craternav"], ("--out", "cannot write in '/proc'")),
                        (["detect", afile, "--out", out, "--rim-scale", "1e300"], ("--rim-scale", "[0.1, 10]"))):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "--help" in err and all(w in err for w in words), err
    # An output that is one of the inputs is refused, and the input kept.
    for argv in (["detect", afile, "--out", afile], ["adapt", afile, str(bad), "--out", str(bad)]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "is one of this command's inputs" in err, err
    assert (tmp_path / "afile").read_text() == "x" and bad.read_text().startswith("[sun]")
    # A terrain option's value is named by the option, not by the scene it overrides.
    (tmp_path / "ok.toml").write_text("")
    assert main(["terrain", str(tmp_path / "ok.toml"), "--out", out, "--size", "8"]) == 2
    assert capsys.readouterr().err.strip() == "craternav: error: --size: expected an integer in [16, 16384], got 8"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "bad.toml", "ok.toml"]  # nothing made
    # A scheduler where nothing answers is found so before the terrain is made.
    (tmp_path / "tiny.toml").write_text(TINY)
    assert main(["run", str(tmp_path / "tiny.toml"), "--out", out, "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "scheduler tcp://127.0.0.1:1: cannot be reached" in capsys.readouterr().err
    assert not Path(out).exists()


def test_cli_out_of_memory_is_one_line(tmp_path, capsys, monkeypatch):
    from craternav.scenes import cli

    def exhausted(args):
        raise MemoryError

    monkeypatch.setattr(cli, "_cmd_report", exhausted)
    assert main(["report", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("craternav: error: out of memory") and "\n" not in err


def test_cli_terrain_and_detect(tiny, tmp_path, capsys):
    assert main(["terrain", str(tiny), "--out", str(tmp_path / "t"), "--size", "96", "--seed", "4"]) == 0
    assert (tmp_path / "t" / "dem.tif").is_file()
    assert main(["terrain", str(tiny), "--out", str(tmp_path / "u"), "--spacing", "0"]) == 2
    capsys.readouterr()
    img = (np.random.default_rng(0).random((64, 64)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "noise.png"), img)
    assert main(["detect", str(tmp_path / "noise.png"), "--out", str(tmp_path / "d.csv")]) == 0
    assert (tmp_path / "d.csv").read_text().splitlines()[0].startswith("x,y,a,b,theta")


def test_cli_detect_notes_a_large_image_budget_in_one_line(tmp_path, capsys):
    img = (np.random.default_rng(0).random((1500, 1500)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "big.png"), img)
    args = ["detect", str(tmp_path / "big.png"), "--out", str(tmp_path / "d.csv"), "--min-diameter", "40"]
    assert main(args) == 0
    notes = [line for line in capsys.readouterr().err.splitlines() if line]
    assert len(notes) == 1 and notes[0].startswith("craternav: note: detect_craters: max_candidates 600")
    assert main([*args, "--max-candidates", "1288"]) == 0
    assert capsys.readouterr().err == ""
    # An image with nothing to find: no craters, and a note that says why.
    np.save(tmp_path / "void.npy", np.full((64, 64), np.nan))
    assert main(["detect", str(tmp_path / "void.npy"), "--out", str(tmp_path / "v.csv")]) == 0
    assert capsys.readouterr().err.strip() == f"craternav: note: {tmp_path / 'void.npy'}: the image is constant or " \
                                              "all no-data, so it shows no craters"


def _write_catalogue(path, frame, scramble_m=0.0):
    """The frame's craters as a craters.csv (ids from 100), each moved at random by up to ``scramble_m``."""
    moves = np.random.default_rng(0).uniform(-scramble_m, scramble_m, (len(frame.radii), 2))
    with open(path, "w") as fh:
        fh.write("id,x,y,z,diameter,nx,ny,nz\n")
        for i, (c, n, r, m) in enumerate(zip(frame.centers, frame.normals, frame.radii, moves)):
            fh.write(f"{100 + i},{c[0] + m[0]},{c[1] + m[1]},{c[2]},{2 * r},{n[0]},{n[1]},{n[2]}\n")


def _overlay_colours_at_rims(png, ellipses) -> list:
    """Per rim (x, y, a, b, theta), the overlay colour (a name of ``OVERLAY_COLOURS``) drawn within a pixel of its
    major axis's end in the PNG, or None where none is."""
    from craternav.scenes.report import OVERLAY_COLOURS

    drawn = cv2.imread(str(png), cv2.IMREAD_COLOR).astype(int)
    names = list(OVERLAY_COLOURS)
    palette = np.array([OVERLAY_COLOURS[n] for n in names])
    out = []
    for x, y, a, _, theta in ellipses:
        u, v = int(round(x + a * np.cos(theta))), int(round(y + a * np.sin(theta)))
        patch = drawn[max(v - 1, 0):v + 2, max(u - 1, 0):u + 2].reshape(-1, 3)
        dist = np.abs(patch[:, None, :] - palette[None]).sum(axis=2)
        out.append(names[int(np.argmin(dist.min(axis=0)))] if dist.min() < 60 else None)
    return out


def test_cli_navigate_poses_an_image_against_a_catalogue(tmp_path, capsys):
    from craternav.nav.crlb import rotation_angle
    from craternav.nav.synthetic import synthetic_frame

    fr = synthetic_frame(512, n_craters=40, diameter_px=(16, 100), sun_elevation_deg=30, sun_azimuth_deg=100,
                         tilt_deg=8, altitude_m=1500, seed=4)
    cv2.imwrite(str(tmp_path / "f.png"), (fr.image * 65535).astype(np.uint16))
    _write_catalogue(tmp_path / "craters.csv", fr)
    (tmp_path / "camera.json").write_text(json.dumps({"K": fr.K.tolist()}))
    base = ["navigate", str(tmp_path / "f.png"), "--catalogue", str(tmp_path / "craters.csv")]
    assert main([*base, "--camera", str(tmp_path / "camera.json"), "--out", str(tmp_path / "pose.json")]) == 0
    pose = json.loads((tmp_path / "pose.json").read_text())
    true_position = -fr.R_cw.T @ fr.t_cw
    assert pose["mode"] == "lost_in_space" and len(pose["craters"]) >= 20
    assert np.linalg.norm(np.array(pose["position"]) - true_position) < 0.005 * 1500
    assert np.degrees(rotation_angle(np.array(pose["R_cw"]), fr.R_cw)) < 0.1
    # The detections it matched are the catalogue's craters where they lie in the image.
    ids = {c["id"]: np.array(c["ellipse"]) for c in pose["craters"]}
    for cid, e in ids.items():
        assert np.hypot(*(e[:2] - fr.ellipses[cid - 100, :2])) < 0.25 * fr.ellipses[cid - 100, 2]
    # A wide image (its middle 400 rows: the principal point stays at its centre) with --fov-deg: the field of
    # view is the width's, the principal point the image's centre.
    cv2.imwrite(str(tmp_path / "wide.png"), (fr.image[56:456] * 65535).astype(np.uint16))
    assert main(["navigate", str(tmp_path / "wide.png"), *base[2:], "--fov-deg", "45",
                 "--out", str(tmp_path / "wide.json")]) == 0
    wide = json.loads((tmp_path / "wide.json").read_text())
    np.testing.assert_allclose(wide["K"], [[fr.K[0, 0], 0, 255.5], [0, fr.K[0, 0], 199.5], [0, 0, 1]])
    assert np.linalg.norm(np.array(wide["position"]) - true_position) < 0.005 * 1500
    # Its output is a prior for the next: with it, the same frame is identified in prior mode.
    assert main([*base, "--fov-deg", "45", "--prior", str(tmp_path / "pose.json"),
                 "--out", str(tmp_path / "again.json")]) == 0
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["mode"] == "prior" and len(again["craters"]) >= 20
    # So is a prior with no covariance, as a frame JSON gives (its sigmas from the options).
    (tmp_path / "frame.json").write_text(json.dumps({"R_cw": fr.R_cw.tolist(), "t_cw": fr.t_cw.tolist()}))
    assert main([*base, "--fov-deg", "45", "--prior", str(tmp_path / "frame.json"), "--prior-position-sigma", "20",
                 "--out", str(tmp_path / "framed.json")]) == 0
    assert json.loads((tmp_path / "framed.json").read_text())["mode"] == "prior"
    # A catalogue that does not hold this view gives no pose (exit status 1), never a wrong one.
    _write_catalogue(tmp_path / "elsewhere.csv", fr, scramble_m=300.0)
    capsys.readouterr()
    assert main(["navigate", str(tmp_path / "f.png"), "--catalogue", str(tmp_path / "elsewhere.csv"),
                 "--fov-deg", "45", "--out", str(tmp_path / "none.json")]) == 1
    assert capsys.readouterr().out.startswith("no pose: ")
    assert json.loads((tmp_path / "none.json").read_text())["R_cw"] is None
    # Bad camera or prior files: one line naming the file and key, and nothing written.
    (tmp_path / "nok.json").write_text(json.dumps({"k": 1}))
    (tmp_path / "two.csv").write_text("id,x,y,z,diameter,nx,ny,nz\n1,0,0,0,50,0,0,1\n2,100,0,0,60,0,0,1\n")
    (tmp_path / "flat.json").write_text(json.dumps({"K": [[1, 0, 0], [0, 1, 0], [0, 0, 0]]}))
    (tmp_path / "mirror.json").write_text(json.dumps({"K": (fr.K * [[-1], [1], [1]]).tolist()}))
    (tmp_path / "skew.json").write_text(json.dumps({"R_cw": (2 * fr.R_cw).tolist(), "t_cw": fr.t_cw.tolist()}))
    for extra, words in ((["--camera", str(tmp_path / "nok.json")], ("nok.json", "'K'")),
                         (["--camera", str(tmp_path / "flat.json")], ("flat.json", "pinhole")),
                         (["--camera", str(tmp_path / "mirror.json")], ("mirror.json", "fx, fy > 0")),
                         (["--fov-deg", "45", "--prior", str(tmp_path / "none.json")], ("none.json", "holds no pose")),
                         (["--fov-deg", "45", "--prior", str(tmp_path / "skew.json")], ("skew.json", "rotation")),
                         (["--fov-deg", "45", "--catalogue", str(tmp_path / "two.csv")], ("two.csv", "3 craters"))):
        assert main([*base, *extra, "--out", str(tmp_path / "bad.json")]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and all(w in err for w in words)
    assert not (tmp_path / "bad.json").exists()
    # --overlay: beside the JSON, the catalogue's rims where the pose puts them (green) under the identified
    # detections (blue); a frame without a pose shows its detections alone, none identified (red).
    def colour_at_rims(png, ellipses):
        return set(_overlay_colours_at_rims(png, ellipses)) - {None}

    assert main([*base, "--camera", str(tmp_path / "camera.json"), "--out", str(tmp_path / "o.json"), "--overlay"]) == 0
    matched = np.array([c["ellipse"] for c in json.loads((tmp_path / "o.json").read_text())["craters"]])
    assert colour_at_rims(tmp_path / "o.png", matched) == {"detection on a drawn rim"}
    assert main(["navigate", str(tmp_path / "f.png"), "--catalogue", str(tmp_path / "elsewhere.csv"), "--fov-deg", "45",
                 "--out", str(tmp_path / "n.json"), "--overlay"]) == 1
    assert colour_at_rims(tmp_path / "n.png", matched) == {"detection on none"}
    # The catalogue's rims are drawn at the pose: one that the image does not show (added to the catalogue, 60 m
    # across, in the image where the frame's craters leave most room) shows green.
    from craternav.nav.conics import project_crater_ellipses

    grid = np.stack(np.meshgrid(np.linspace(-300, 300, 13), np.linspace(-300, 300, 13)), -1).reshape(-1, 2)
    spots = np.c_[fr.centers[:, :2].mean(axis=0) + grid, np.zeros(len(grid))]
    rims, ok = project_crater_ellipses(spots, np.tile([0.0, 0.0, 1.0], (len(spots), 1)), np.full(len(spots), 30.0),
                                       fr.K, fr.R_cw, fr.t_cw)
    room = np.min(np.hypot(*(rims[:, None, :2] - fr.ellipses[None, :, :2]).T).T - fr.ellipses[None, :, 2], axis=1)
    room[~ok | np.any((rims[:, :2] < 2 * rims[:, 2:3]) | (rims[:, :2] > 511 - 2 * rims[:, 2:3]), axis=1)] = -np.inf
    spot, unseen = spots[np.argmax(room)], rims[np.argmax(room)][None]
    assert room.max() > 2 * unseen[0, 2]
    with open(tmp_path / "craters.csv", "a") as fh:
        fh.write(f"999,{spot[0]},{spot[1]},0,60,0,0,1\n")
    assert main([*base, "--camera", str(tmp_path / "camera.json"), "--out", str(tmp_path / "u.json"), "--overlay"]) == 0
    assert colour_at_rims(tmp_path / "u.png", unseen) == {"frame truth"}
    assert main([*base, "--fov-deg", "45", "--out", str(tmp_path / "f.json"), "--overlay"]) == 2
    assert "--overlay: " in capsys.readouterr().err and not (tmp_path / "f.json").exists()


def test_cli_navigate_tracks_a_sequence_of_images(tmp_path, capsys):
    """Several images go in order against one index. With --track each takes the last pose found as its prior,
    past an image that got none; without, each is lost in space. One image without a pose makes the status 1."""
    from craternav.nav.synthetic import synthetic_frame

    fr = synthetic_frame(512, n_craters=40, diameter_px=(16, 100), sun_elevation_deg=30, sun_azimuth_deg=100,
                         tilt_deg=8, altitude_m=1500, seed=4)
    frame = (fr.image * 65535).astype(np.uint16)
    for name, img in (("a", frame), ("b", frame), ("blank", np.full_like(frame, 30000))):
        cv2.imwrite(str(tmp_path / f"{name}.png"), img)
    _write_catalogue(tmp_path / "craters.csv", fr)
    base = ["navigate", *(str(tmp_path / f"{n}.png") for n in ("a", "blank", "b")), "--catalogue",
            str(tmp_path / "craters.csv"), "--fov-deg", "45"]
    true_position = -fr.R_cw.T @ fr.t_cw
    for track, modes in ((True, ("lost_in_space", None, "prior")), (False, ("lost_in_space", None, "lost_in_space"))):
        out = tmp_path / f"track_{track}"
        assert main([*base, "--out", str(out), *(["--track"] if track else [])]) == 1
        assert capsys.readouterr().out.splitlines()[-1] == f"2 of 3 images posed -> {out}/"
        for name, mode in zip(("a", "blank", "b"), modes):
            pose = json.loads((out / f"{name}.json").read_text())
            assert pose["mode"] == (mode or pose["mode"])
            if mode is None:
                assert pose["R_cw"] is None
            else:
                assert np.linalg.norm(np.array(pose["position"]) - true_position) < 0.005 * 1500
    assert main([*base, "--out", str(tmp_path / "one.json")]) == 2
    assert "--out: expected a folder for 3 images" in capsys.readouterr().err
    # An image damaged past its header (its header passes the up-front check) is named and passed over: the
    # others are posed, the track going on past it, and the status is 1.
    (tmp_path / "cut.png").write_bytes((tmp_path / "a.png").read_bytes()[:2000])
    out = tmp_path / "cut"
    cut = [*base[:1], str(tmp_path / "a.png"), str(tmp_path / "cut.png"), str(tmp_path / "b.png"), *base[4:]]
    assert main([*cut, "--out", str(out), "--track"]) == 1
    std = capsys.readouterr()
    assert "craternav: error: image: expected a decodable image file, could not decode" in std.err
    assert std.out.splitlines()[-1] == f"2 of 3 images posed (1 could not be read) -> {out}/"
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "b.json"]
    assert json.loads((out / "b.json").read_text())["mode"] == "prior"
    # Run again into the same folder once the image was whole: its pose from then does not stay beside this run's.
    (out / "cut.json").write_text((out / "a.json").read_text())
    assert main([*cut, "--out", str(out), "--track"]) == 1
    capsys.readouterr()
    assert sorted(p.name for p in out.iterdir()) == ["a.json", "b.json"]


def test_cli_sun_azimuth_is_the_contracts_turned_into_the_image():
    """--sun-azimuth is CONTRACT.md's azimuth (clockwise from north towards east): on a north-up image the
    detector's direction from +u towards +v is 90 deg less; through a prior's attitude it is where the camera
    sees the Sun's horizontal direction, which a yawed camera turns."""
    from argparse import Namespace

    from craternav.nav.synthetic import synthetic_frame
    from craternav.scenes.cli import _image_sun

    for azimuth, image in ((90.0, 0.0), (0.0, -90.0), (180.0, 90.0), (225.0, 135.0), (300.0, -150.0)):
        assert _image_sun(Namespace(sun_azimuth=azimuth)) == pytest.approx(image)
    assert _image_sun(Namespace(sun_azimuth=None)) is None
    for yaw in (0.0, 30.0, 120.0):
        fr = synthetic_frame(256, n_craters=4, sun_elevation_deg=30, sun_azimuth_deg=70, tilt_deg=8, yaw_deg=yaw,
                             seed=2)
        got = _image_sun(Namespace(sun_azimuth=70.0), fr.K, fr.R_cw, fr.t_cw)
        assert abs((got - fr.sun_azimuth_image_deg + 180) % 360 - 180) < 3.0
    # Yawed 120 deg, the north-up reading would be far off: the attitude is what puts the Sun right.
    assert abs((_image_sun(Namespace(sun_azimuth=70.0)) - fr.sun_azimuth_image_deg + 180) % 360 - 180) > 90


def test_cli_detect_rim_scale(tmp_path):
    from craternav.nav.adapt import rescale_rims, wall_rims
    from craternav.nav.detections import Detections, read_detections_csv
    from craternav.nav.imageio import read_image
    from craternav.nav.synthetic import synthetic_frame

    fr = synthetic_frame(256, n_craters=8, diameter_px=(20, 60), sun_elevation_deg=30, sun_azimuth_deg=40, seed=1)
    cv2.imwrite(str(tmp_path / "f.png"), (fr.image * 65535).astype(np.uint16))
    args = ["detect", str(tmp_path / "f.png"), "--sun-azimuth", "40"]
    assert main([*args, "--out", str(tmp_path / "new" / "a.csv")]) == 0  # the folder is created
    (tmp_path / "new" / "a.csv").rename(tmp_path / "a.csv")
    assert main([*args, "--out", str(tmp_path / "b.csv"), "--rim-scale", "0.8"]) == 0
    a, b = read_detections_csv(tmp_path / "a.csv"), read_detections_csv(tmp_path / "b.csv")
    assert len(a) >= 4
    np.testing.assert_allclose(b.ellipses[:, 2:4], 0.8 * a.ellipses[:, 2:4])
    np.testing.assert_allclose(b.ellipses[:, :2], a.ellipses[:, :2])
    assert main([*args, "--out", str(tmp_path / "c.csv"), "--rim-scale", "-1"]) == 2
    # At the walls: nav.adapt.wall_rims of the crest detections, then the scale.
    assert main([*args, "--out", str(tmp_path / "w.csv"), "--rims", "wall", "--rim-scale", "0.8"]) == 0
    w = read_detections_csv(tmp_path / "w.csv")
    crests = Detections(a.ellipses, a.sigma, a.score, -50.0)  # --sun-azimuth 40 on a north-up image
    expected = rescale_rims(wall_rims(read_image(tmp_path / "f.png"), crests), 0.8)
    assert np.median(expected.ellipses[:, 2] / b.ellipses[:, 2]) < 1.0  # the walls lie inside the crests
    np.testing.assert_allclose(w.ellipses, expected.ellipses, rtol=1e-4, atol=1e-3)
    assert main([*args, "--out", str(tmp_path / "x.csv"), "--rims", "floor"]) == 2


def test_cli_detect_several_images_into_a_folder(tmp_path, capsys):
    from craternav.nav.detect import detect_craters
    from craternav.nav.detections import read_detections_csv
    from craternav.nav.synthetic import synthetic_frame

    frames = [synthetic_frame(256, n_craters=8, diameter_px=(20, 60), sun_elevation_deg=30, sun_azimuth_deg=40,
                              seed=s) for s in (1, 2)]
    for k, fr in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"f{k}.png"), (fr.image * 65535).astype(np.uint16))
    images = [str(tmp_path / "f0.png"), str(tmp_path / "f1.png")]
    sun = ["--sun-azimuth", "40"]
    assert main(["detect", *images, *sun, "--out", str(tmp_path / "out")]) == 0
    for k in range(2):
        got = read_detections_csv(tmp_path / "out" / f"f{k}.csv")
        alone = detect_craters(cv2.imread(images[k], cv2.IMREAD_UNCHANGED), 40.0 - 90.0)
        assert len(got) >= 4
        np.testing.assert_allclose(got.ellipses, alone.ellipses)
    # One image into a folder: a name ending in a separator, or an existing folder.
    assert main(["detect", images[0], *sun, "--out", f"{tmp_path / 'one'}/"]) == 0
    assert main(["detect", images[1], *sun, "--out", str(tmp_path / "one")]) == 0
    assert sorted(p.name for p in (tmp_path / "one").iterdir()) == ["f0.csv", "f1.csv"]
    capsys.readouterr()
    # A file name for several images, two images of one name, a bad image: one line naming it, status 2.
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "f0.png").write_bytes((tmp_path / "f0.png").read_bytes())
    (tmp_path / "junk.png").write_text("not an image")
    for extra, out, word in (([], "d.csv", "folder"), ([str(tmp_path / "b" / "f0.png")], "o2", "f0.png"),
                             ([str(tmp_path / "junk.png")], "o3", "junk.png")):
        assert main(["detect", *images, *extra, *sun, "--out", str(tmp_path / out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert err.startswith("craternav: error: ") and word in err
    # The bad image is found before any image is worked on: nothing of the good ones is written either.
    assert not (tmp_path / "d.csv").exists() and not (tmp_path / "o2").exists() and not (tmp_path / "o3").exists()
    # Damaged past its header, one of several is named and passed over; the others' CSVs are written, status 1.
    (tmp_path / "cut.png").write_bytes((tmp_path / "f1.png").read_bytes()[:1000])
    assert main(["detect", images[0], str(tmp_path / "cut.png"), images[1], *sun, "--out", str(tmp_path / "o4")]) == 1
    std = capsys.readouterr()
    assert "craternav: error: image: expected a decodable image file, could not decode" in std.err
    assert std.out.splitlines()[-1] == f"2 of 3 images (1 could not be read) -> {tmp_path / 'o4'}/"
    assert sorted(p.name for p in (tmp_path / "o4").iterdir()) == ["f0.csv", "f1.csv"]
    assert main(["detect", str(tmp_path / "cut.png"), *sun, "--out", str(tmp_path / "o5.csv")]) == 2


def test_cli_detect_overlay_draws_each_detection_on_its_image_beside_its_csv(tmp_path, capsys):
    """--overlay writes IMAGE's pixels as 8-bit grey with every detection's rim drawn in the report's detection
    colour, as a PNG beside each CSV; it refuses a PNG --out (the overlay would take its name) and an overlay that
    would overwrite an input image, before any work."""
    from craternav.nav.detections import read_detections_csv
    from craternav.nav.synthetic import synthetic_frame

    fr = synthetic_frame(256, n_craters=8, diameter_px=(20, 60), sun_elevation_deg=30, sun_azimuth_deg=40, seed=1)
    cv2.imwrite(str(tmp_path / "f.png"), (fr.image * 65535).astype(np.uint16))
    cv2.imwrite(str(tmp_path / "g.png"), (fr.image[::-1] * 65535).astype(np.uint16))
    sun = ["--sun-azimuth", "40"]
    assert main(["detect", str(tmp_path / "f.png"), *sun, "--out", str(tmp_path / "d.csv"), "--overlay"]) == 0
    assert capsys.readouterr().out.strip().endswith(f"(drawn: {tmp_path / 'd.png'})")
    det = read_detections_csv(tmp_path / "d.csv")
    drawn = cv2.imread(str(tmp_path / "d.png"), cv2.IMREAD_COLOR).astype(int)
    assert drawn.shape == (256, 256, 3) and len(det) >= 4
    assert _overlay_colours_at_rims(tmp_path / "d.png", det.ellipses) == ["detection on a drawn rim"] * len(det)
    # Away from the rims the pixels stay grey.
    grey = np.ones((256, 256), bool)
    yy, xx = np.mgrid[:256, :256]
    for x, y, a, b, theta in det.ellipses:
        grey &= np.hypot(xx - x, yy - y) > a + 4
    assert np.all(np.ptp(drawn[grey], axis=1) <= 1)
    # Several images: each overlay beside its CSV.
    images = [str(tmp_path / "f.png"), str(tmp_path / "g.png")]
    assert main(["detect", *images, *sun, "--out", str(tmp_path / "out"), "--overlay"]) == 0
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["f.csv", "f.png", "g.csv", "g.png"]
    capsys.readouterr()
    for out, word in ((tmp_path / "e.png", "--overlay: expected --out to name no PNG"),
                      (tmp_path / "f.csv", "--overlay: " + str(tmp_path / "f.png") + " is one of this command's inputs")):
        assert main(["detect", str(tmp_path / "f.png"), *sun, "--out", str(out), "--overlay"]) == 2
        assert word in capsys.readouterr().err
    assert not (tmp_path / "e.png").exists() and not (tmp_path / "f.csv").exists()
    assert cv2.imread(str(tmp_path / "f.png"), cv2.IMREAD_UNCHANGED).dtype == np.uint16  # the input stands


def test_cli_adapt_then_detect_with_the_adapted_verifier(tmp_path, capsys):
    from craternav.nav.adapt import adapt_verifier
    from craternav.nav.detect import DetectorParams, detect_craters
    from craternav.nav.detections import read_detections_csv
    from craternav.nav.synthetic import synthetic_frame

    fr = synthetic_frame(256, n_craters=8, diameter_px=(20, 60), sun_elevation_deg=30, sun_azimuth_deg=40, seed=1)
    image = (fr.image * 65535).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "f.png"), image)
    az = 40.0 - 90.0  # the image direction of --sun-azimuth 40 on a north-up image
    labels = np.column_stack([fr.ellipses[:, :2], 1.6 * fr.ellipses[:, 2]])
    np.savetxt(tmp_path / "labels.csv", labels, delimiter=",", header="x,y,diameter", comments="")
    sun = ["--sun-azimuth", "40", "--min-diameter", "14"]
    assert main(["adapt", str(tmp_path / "f.png"), str(tmp_path / "labels.csv"), "--out", str(tmp_path / "m" / "m.npz"),
                 *sun]) == 0
    assert "--min-score 0.5 --min-diameter 14" in capsys.readouterr().out
    args = ["detect", str(tmp_path / "f.png"), *sun, "--out", str(tmp_path / "a.csv")]
    assert main([*args, "--verifier", str(tmp_path / "m" / "m.npz"), "--min-score", "0.5"]) == 0
    model = adapt_verifier(image, labels[:, :2], labels[:, 2], az, params=DetectorParams(min_diameter_px=14))
    want = detect_craters(image, az, verifier=model, min_score=0.5, min_diameter_px=14)
    got = read_detections_csv(tmp_path / "a.csv")
    assert len(got) == len(want) >= 4
    np.testing.assert_allclose(got.ellipses, want.ellipses)
    capsys.readouterr()
    assert main([*args, "--verifier", str(tmp_path / "none.npz")]) == 2
    assert "--verifier: expected an existing file, got" in capsys.readouterr().err
    (tmp_path / "text.npz").write_text("not a model")
    assert main([*args, "--verifier", str(tmp_path / "text.npz")]) == 2
    err = capsys.readouterr().err
    assert "text.npz: expected a verifier model" in err and err.strip().endswith("not an .npz archive")
    assert main([*args, "--min-score", "2"]) == 2
    assert "--min-score: expected a value in [0, 1]" in capsys.readouterr().err
    (tmp_path / "bad.csv").write_text("x,y\n1,2\n")
    assert main(["adapt", str(tmp_path / "f.png"), str(tmp_path / "bad.csv"), "--out", str(tmp_path / "n.npz")]) == 2
    err = capsys.readouterr().err
    assert "bad.csv" in err and "diameter" in err and not (tmp_path / "n.npz").exists()
    (tmp_path / "none.csv").write_text("x,y,diameter\n")
    assert main(["adapt", str(tmp_path / "f.png"), str(tmp_path / "none.csv"), "--out", str(tmp_path / "n.npz")]) == 2
    assert "none.csv: expected at least one labelled crater" in capsys.readouterr().err
    (tmp_path / "elsewhere.csv").write_text("x,y,diameter\n5000,5000,30\n")
    assert main(["adapt", str(tmp_path / "f.png"), str(tmp_path / "elsewhere.csv"), *sun,
                 "--out", str(tmp_path / "n.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("f.png with " + str(tmp_path / "elsewhere.csv") + ": centres_xy: expected labels in this "
                        "image's pixels (256 x 256), got 1 of 1 outside it")
    assert len(err.splitlines()) == 1 and not (tmp_path / "n.npz").exists()


def test_local_processes_give_the_same_frames(tiny, ran, tmp_path):
    summary = run_scene(tiny, tmp_path, workers=2, progress=False, report=False)
    assert summary["failed_frames"] == 0
    out, _ = ran
    assert _frame_bytes(tmp_path) == _frame_bytes(out)


def crashing_task(spec, *args):
    """A frame task whose worker process dies on frame 1 (module level, so spawned workers can import it)."""
    import os

    if spec == 1:
        os._exit(3)
    return spec, "done", None, 0.0, None


def test_a_crashed_worker_loses_only_its_own_frame():
    from craternav.scenes.runner import map_frames

    results = sorted(map_frames(crashing_task, [0, 1, 2, 3], (), workers=2), key=lambda r: r[0])
    assert [r[0] for r in results] == [0, 1, 2, 3]
    assert [r[1] for r in results] == ["done", None, "done", "done"]
    assert "crashed" in results[1][4]


def test_every_shadow_ray_traced_gives_the_frames_of_the_cells(tiny, ran, tmp_path):
    # `shadow_rays = "every"` is the reference that the default's cells are measured against (render.shadows).
    path = tmp_path / "every.toml"
    path.write_text(TINY.replace("[render]\nspp = 2", "[render]\nspp = 2\nshadow_rays = \"every\""))
    summary = run_scene(path, tmp_path / "out", progress=False, report=False)
    assert summary["failed_frames"] == 0
    out, _ = ran
    assert not load_world(path, tmp_path / "out" / "terrain").renderer.shadow_cells
    assert load_world(tiny, out / "terrain").renderer.shadow_cells
    pngs = sorted((out / "frames").glob("*.png"))
    assert pngs
    for png in pngs:
        cells = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(int)
        every = cv2.imread(str(tmp_path / "out" / "frames" / png.name), cv2.IMREAD_UNCHANGED).astype(int)
        assert cells.std() > 0
        # Equal but for rounding: no thin-shadow sample differs in these frames (one that did would also redraw
        # the shot noise of every pixel after it, as the Poisson draws take a varying count of random numbers).
        assert np.mean(np.abs(cells - every) > 1) < 1e-3
