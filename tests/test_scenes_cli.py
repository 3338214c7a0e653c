"""The command line's argument types and checks, and the runner's bookkeeping, against their documented rules."""

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from craternav.scenes import cli
from craternav.scenes.cli import main
from craternav.scenes.runner import _remove_old_outputs, run_scene


@pytest.mark.parametrize("text", ["inf", "-inf", "nan", "-Infinity", "ten"])
def test_finite_float_refuses_what_is_not_a_finite_number(text):
    with pytest.raises(argparse.ArgumentTypeError, match="finite"):
        cli._finite_float(text)


def test_finite_float_takes_finite_numbers_of_either_sign():
    assert cli._finite_float("-12.5") == -12.5 and cli._finite_float("1e300") == 1e300


def test_output_folder_refuses_an_existing_file_and_takes_a_folder(tmp_path):
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(argparse.ArgumentTypeError, match="expected a folder, got the file"):
        cli._output_folder(str(tmp_path / "a_file"))
    assert cli._output_folder(str(tmp_path)) == tmp_path
    assert cli._output_folder(str(tmp_path / "new" / "deeper")) == tmp_path / "new" / "deeper"


def test_an_output_is_refused_when_it_is_an_input_however_it_is_spelt(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "in.csv").write_text("x")
    for out in ("in.csv", "./in.csv", str(tmp_path / "sub" / ".." / "in.csv")):
        with pytest.raises(ValueError, match="one of this command's inputs"):
            cli._not_inputs([out], tmp_path / "in.csv", None)
    cli._not_inputs(["other.csv"], tmp_path / "in.csv", None)  # another name is fine


def test_outputs_one_image_into_a_name_ending_in_a_separator_is_a_folder(tmp_path):
    out = str(tmp_path / "new_folder") + "/"
    assert cli._outputs([Path("x/img.png")], out, ".json") == [tmp_path / "new_folder" / "img.json"]
    assert cli._outputs([Path("x/img.png")], str(tmp_path / "pose.json"), ".json") == [tmp_path / "pose.json"]


def test_outputs_of_images_with_the_same_stem_are_refused(tmp_path):
    with pytest.raises(ValueError, match="would overwrite that of"):
        cli._outputs([Path("a/img.png"), Path("b/img.tif")], str(tmp_path / "o"), ".json")
    assert cli._outputs([Path("a/one.png"), Path("b/two.png")], str(tmp_path / "o"), ".csv") == \
        [tmp_path / "o" / "one.csv", tmp_path / "o" / "two.csv"]


def _latlon_table(tmp_path, site=(10.0, 120.0)):
    """Three craters: at the site, 30 km north of it and 100 km north (km along the Moon's surface)."""
    r_km = 1737.4
    lat0, lon0 = site
    rows = ["id,lat,lon,diameter_km"]
    for cid, north_km in ((1, 0.0), (2, 30.0), (3, 100.0)):
        rows.append(f"{cid},{lat0 + math.degrees(north_km / r_km)},{lon0},2.0")
    path = tmp_path / "latlon.csv"
    path.write_text("\n".join(rows) + "\n")
    return path


def test_catalogue_checks_the_site_latitude_not_its_longitude_and_keeps_craters_within_km(tmp_path, capsys):
    table, out = _latlon_table(tmp_path), tmp_path / "craters.csv"
    code = main(["catalogue", str(table), "--site", "10", "120", "--body", "moon", "--within-km", "50",
                 "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    ids = [line.split(",")[0] for line in out.read_text().splitlines()[1:]]
    assert sorted(ids) == ["1", "2"]  # 0 and 30 km within 50 km; 100 km not
    capsys.readouterr()
    assert main(["catalogue", str(table), "--site", "95", "120", "--body", "moon", "--within-km", "50",
                 "--out", str(out)]) == 2
    assert "--site: expected a latitude" in capsys.readouterr().err


def test_catalogue_refuses_an_id_given_twice_wherever_its_craters_lie(tmp_path, capsys):
    """Once the second copy lay beyond --within-km, and the error named an internal array."""
    table, out = tmp_path / "dup.csv", tmp_path / "craters.csv"
    table.write_text("id,lat,lon,diameter_km\n1,10,20,1\n1,40,20,1\n2,10.1,20,1\n3,10,20.1,1\n")
    assert main(["catalogue", str(table), "--site", "10", "20", "--body", "moon", "--within-km", "50",
                 "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == (f"craternav: error: {table}: id: expected unique identifiers, got 1 "
                                               f"2 times")
    assert not out.exists()


def test_catalogue_refuses_a_radius_beyond_sixty_degrees_of_arc(tmp_path, capsys):
    table, out = _latlon_table(tmp_path), tmp_path / "craters.csv"
    reach_km = 1737.4 * math.pi / 3  # 60 deg of arc on the Moon: 1819 km
    assert main(["catalogue", str(table), "--site", "10", "120", "--body", "moon", "--within-km",
                 f"{1.01 * reach_km}", "--out", str(out)]) == 2
    assert "--within-km: expected at most 1819 km" in capsys.readouterr().err
    assert not out.exists()


class _Built(Exception):
    pass


def _navigate_prior(tmp_path, monkeypatch, prior: dict, extra=()):
    """Run ``craternav navigate`` up to the pose prior it builds from ``prior`` (a JSON object); returns the
    PosePrior's keyword arguments, or the command's exit status and error line where it refused the file."""
    import craternav.nav.identify as identify

    img = tmp_path / "img.png"
    cv2.imwrite(str(img), np.full((64, 64), 100, np.uint8))
    cat = tmp_path / "craters.csv"
    cat.write_text("id,x,y,z,diameter,nx,ny,nz\n1,0,0,0,100,0,0,1\n2,500,0,0,100,0,0,1\n3,0,500,0,100,0,0,1\n")
    (tmp_path / "prior.json").write_text(json.dumps(prior))
    seen = {}

    def fake(**kwargs):
        seen.update(kwargs)
        raise _Built

    monkeypatch.setattr(identify, "PosePrior", fake)
    try:
        code = main(["navigate", str(img), "--catalogue", str(cat), "--fov-deg", "45", "--out",
                     str(tmp_path / "pose.json"), "--prior", str(tmp_path / "prior.json"), *extra])
    except _Built:
        return seen
    return code


_R = np.diag([1.0, -1.0, -1.0]).tolist()


def test_navigate_prior_without_covariance_takes_the_loop_sigmas_in_radians(tmp_path, monkeypatch):
    kw = _navigate_prior(tmp_path, monkeypatch, {"R_cw": _R, "t_cw": [0, 0, 2000], "covariance": None})
    assert isinstance(kw, dict), kw
    assert kw["position_sigma_m"] == 50.0 and kw["attitude_sigma_rad"] == pytest.approx(math.radians(1.0))
    np.testing.assert_array_equal(kw["t_cw"], [0, 0, 2000])
    kw = _navigate_prior(tmp_path, monkeypatch, {"R_cw": _R, "t_cw": [0, 0, 2000]},
                         ["--prior-position-sigma", "7", "--prior-attitude-sigma", "2"])
    assert kw["position_sigma_m"] == 7.0 and kw["attitude_sigma_rad"] == pytest.approx(math.radians(2.0))


def test_navigate_prior_that_holds_no_pose_is_named_as_such(tmp_path, monkeypatch, capsys):
    code = _navigate_prior(tmp_path, monkeypatch, {"R_cw": None, "t_cw": None, "reason": "too few craters"})
    assert code == 2
    assert "holds no pose (too few craters)" in capsys.readouterr().err


def test_navigate_prior_sigmas_take_the_scene_keys_limits(tmp_path, monkeypatch, capsys):
    """A sigma of 1e200 once overflowed in its square: a traceback after the catalogue index was built."""
    for option, value, limit in (("--prior-position-sigma", "1e200", "1000000000000"),
                                 ("--prior-attitude-sigma", "1000", "30")):
        code = _navigate_prior(tmp_path, monkeypatch, {"R_cw": _R, "t_cw": [0, 0, 2000]}, [option, value])
        assert code == 2
        assert capsys.readouterr().err.strip() == (f"craternav: error: {option}: expected less than or equal to "
                                                   f"{limit}, got {float(value):g}")


def _image(tmp_path) -> Path:
    img = tmp_path / "img.png"
    cv2.imwrite(str(img), np.full((64, 64), 100, np.uint8))
    return img


def test_an_output_of_another_kind_is_not_overwritten(tmp_path, capsys):
    """A catalogue, a frame's truth, a run's results: a command replaces only its own kind of output."""
    img, run = _image(tmp_path), tmp_path / "run"
    (run / "frames").mkdir(parents=True)
    catalogue = tmp_path / "craters.csv"
    catalogue.write_text("id,x,y,z,diameter,nx,ny,nz\n1,0,0,0,100,0,0,1\n")
    truth = run / "frames" / "000000.json"
    truth.write_text(json.dumps({"image": "000000.png", "depth": "000000.depth.npy", "craters": []}))
    (run / "results.csv").write_text("frame,status\n")
    np.save(tmp_path / "one.npy", np.zeros(3))  # one array, no archive: np.load's result has no context
    for argv, out, kind in (
            (["detect", str(img)], catalogue, "detections CSV"),
            (["navigate", str(img), "--catalogue", str(catalogue), "--fov-deg", "45"], truth,
             "pose JSON of craternav navigate"),
            (["coco", str(run)], run / "results.csv", "COCO JSON"),
            (["adapt", str(img), str(catalogue)], run / "results.csv", "verifier model"),
            (["adapt", str(img), str(catalogue)], tmp_path / "one.npy", "verifier model")):
        before = out.read_bytes()
        assert main([*argv, "--out", str(out)]) == 2
        assert capsys.readouterr().err.strip() == (f"craternav: error: --out: {out} exists and is no {kind}, which "
                                                   f"writing it would destroy; give another name")
        assert out.read_bytes() == before
    # Nor does an overlay take the place of a frame beside its CSV (a 16-bit gray PNG, not an 8-bit colour one).
    cv2.imwrite(str(tmp_path / "frame.png"), np.full((8, 8), 1000, np.uint16))
    before = (tmp_path / "frame.png").read_bytes()
    assert main(["detect", str(img), "--overlay", "--out", str(tmp_path / "frame.csv")]) == 2
    assert "--overlay: " in capsys.readouterr().err and (tmp_path / "frame.png").read_bytes() == before
    assert main(["detect", str(img), "--out", str(tmp_path / "d.csv")]) == 0
    assert main(["detect", str(img), "--out", str(tmp_path / "d.csv")]) == 0  # its own output, replaced


def test_a_camera_that_no_solver_takes_is_refused_before_any_work(tmp_path, capsys):
    img, camera = _image(tmp_path), tmp_path / "camera.json"
    camera.write_text(json.dumps({"K": [[1e308, 0, 31.5], [0, 1e308, 31.5], [0, 0, 1]]}))
    catalogue = tmp_path / "craters.csv"
    catalogue.write_text("id,x,y,z,diameter,nx,ny,nz\n1,0,0,0,100,0,0,1\n")  # too few to index: never reached
    assert main(["navigate", str(img), "--catalogue", str(catalogue), "--camera", str(camera), "--out",
                 str(tmp_path / "pose.json")]) == 2
    assert capsys.readouterr().err.strip() == (f"craternav: error: {camera}: key 'K': expected a finite, "
                                               f"non-singular 3x3 matrix, got a singular one")


def test_options_that_a_command_would_ignore_are_refused(tmp_path, capsys):
    img = _image(tmp_path)
    for argv, words in (
            (["detect", str(img), "--out", str(tmp_path / "d.csv"), "--method", "edge_drawing", "--min-score", "0.9"],
             "--min-score: the edge_drawing baseline has no verifier, score or candidate budget"),
            (["run", str(Path(__file__).parents[1] / "scenes" / "table1.toml"), "--out", str(tmp_path / "mc"),
              "--scheduler", "tcp://127.0.0.1:1"], "--scheduler: "),
            (["catalogue", str(_latlon_table(tmp_path)), "--site", "10", "120", "--body", "moon", "--within-km",
              "50", "--out", str(tmp_path / "c.csv"), "--columns", "id", "lat", "lat", "diameter_km"],
             "--columns: expected four different columns (id, latitude, longitude, diameter), got id lat lat")):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["img.png", "latlon.csv"]


def test_terrain_names_the_file_and_the_options_beside_a_derived_error(tmp_path, capsys):
    scene = tmp_path / "t.toml"
    scene.write_text('name = "t"\n[terrain]\nsize_px = 128\n')
    assert main(["terrain", str(scene), "--out", str(tmp_path / "a"), "--spacing", "1e-300"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"craternav: error: {scene}: [terrain] relief_baseline_m: ")
    assert err.endswith("(with --spacing 1e-300)")
    assert main(["terrain", str(scene), "--out", str(tmp_path / "a"), "--spacing", "1e308"]) == 2
    assert capsys.readouterr().err.startswith("craternav: error: --spacing: expected a number in (0, 1e+06]")
    scene.write_text('name = "t"\n[terrain]\nsize_px = 128\nmax_craters = 1\n')
    assert main(["terrain", str(scene), "--out", str(tmp_path / "b")]) == 2
    assert capsys.readouterr().err.startswith(f"craternav: error: {scene}: [terrain] max_craters: expected at least")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.toml"]


def test_remove_old_outputs_removes_only_frame_files_temporaries_and_results(tmp_path):
    frames = tmp_path / "frames"
    frames.mkdir()
    names = ["000000.png", "000001.json", "000012.mask.png", "x.tmp", "000003_notes.txt", "1234567.png",
             "notes.txt", "00001.png"]
    for n in names:
        (frames / n).write_text("x")
    (frames / "000004.d").mkdir()  # a folder is never removed
    for n in ("results.csv", "summary.json", "report.html", "notes.csv"):
        (tmp_path / n).write_text("x")
    _remove_old_outputs(tmp_path)
    assert sorted(p.name for p in frames.iterdir()) == sorted(["000003_notes.txt", "1234567.png", "notes.txt",
                                                               "00001.png", "000004.d"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames", "notes.csv"]


def test_tracking_scene_refuses_several_workers_before_any_work(tmp_path):
    scene = tmp_path / "track.toml"
    scene.write_text('name = "t"\n[nav]\nprior = "previous"\n')
    with pytest.raises(ValueError, match="expected 1 worker and no scheduler, got 2 workers"):
        run_scene(scene, tmp_path / "out", workers=2, progress=False)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("n_failed, cut", [(50, False), (51, True)])
def test_report_says_a_failure_list_is_cut_only_beyond_fifty(tmp_path, n_failed, cut):
    from craternav.scenes.report import _NEEDED, write_report

    (tmp_path / "summary.json").write_text(json.dumps({"scene": "s", "frames": n_failed}))
    lines = [",".join(_NEEDED)]
    for i in range(n_failed):
        row = {k: "" for k in _NEEDED}
        row.update(frame=str(i), status="no pose", pose_ok="False", altitude_m="2000", sun_azimuth_deg="90",
                   sun_elevation_deg="30")
        lines.append(",".join(row[k] for k in _NEEDED))
    (tmp_path / "results.csv").write_text("\n".join(lines) + "\n")
    page = write_report(tmp_path).read_text()
    assert (f"the first 50 of {n_failed}." in page) is cut
    assert page.count("<td>no pose</td>") == 50
