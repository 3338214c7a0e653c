"""The seed's Monte Carlo study (scenes.montecarlo) on a few trials."""

import csv
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from craternav.nav.ellipse_fit import ellipse_radius
from craternav.nav.types import wrap_angle
from craternav.scenes import montecarlo
from craternav.scenes.montecarlo import MAX_TRIAL_CONDITIONS, SOLVERS, load_study, run_study

SCENE = Path(__file__).resolve().parents[1] / "scenes" / "table1.toml"


def test_table1_scene_holds_the_papers_values():
    cfg = load_study(SCENE)
    assert (cfg.width_px, cfg.height_px, cfg.fov_deg) == (1024, 1024, 45.0)
    assert cfg.camera().K[0, 0] == pytest.approx(1236.1, abs=0.05)
    assert cfg.attitude_deg == (5.73, 5.73, 11.46) and cfg.position_m == (1500.0, 1500.0, 2000.0)
    assert (cfg.center_px, cfg.axis_px, cfg.tilt_deg, cfg.count, cfg.trials) == (5.0, 5.0, 1.25, 4, 1000)
    assert max(cfg.alt_altitude_m) == 8000.0 and cfg.tilt_arc_noise_px == 10.0
    R = cfg.attitude()
    assert np.allclose(R @ R.T, np.eye(3)) and R[2, 2] < -0.9  # looking down


def _rows(path):
    with open(path) as fh:
        return [{k: v for k, v in r.items() if k != "solve_ms"} for r in csv.DictReader(fh)]


def test_run_study_writes_its_outputs_deterministically(tmp_path):
    cfg = load_study(SCENE)
    a = run_study(SCENE, tmp_path / "a", trials=2, seed=7, progress=False, workers=1)
    b = run_study(SCENE, tmp_path / "b", trials=2, seed=7, progress=False, workers=2)
    for name in ("trials.csv", "summary.json", "size_position.png", "size_attitude.png", "altitude_position.png",
                 "altitude_attitude.png"):
        assert (tmp_path / "a" / name).stat().st_size > 0
    rows = _rows(tmp_path / "a" / "trials.csv")
    assert len(rows) == len(cfg.conditions()) * 2 * len(SOLVERS)
    assert rows == _rows(tmp_path / "b" / "trials.csv")  # independent of the number of workers
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["conditions"] == a["conditions"]
    assert [c["value"] for c in a["conditions"]] == [c["value"] for c in b["conditions"]]
    for cond in a["conditions"]:
        assert cond["crlb_pos_rms_m"] > 0 and set(cond["solvers"]) == set(SOLVERS)
    c = run_study(SCENE, tmp_path / "c", trials=2, seed=8, progress=False, workers=1)
    assert c["conditions"][0]["crlb_pos_rms_m"] != a["conditions"][0]["crlb_pos_rms_m"]


def test_mle_reaches_the_crlb_on_a_small_study():
    """30 trials of one size (100 m) and one altitude (2000 m) condition, Table 1's noise: the MLE's RMSE is the
    CRLB's (measured 0.94-1.09 at this seed), no MLE trial fails or is an outlier (> 5 CRLB RMS), and the seed's
    linear method is far off (measured 32-72 x)."""
    cfg = replace(load_study(SCENE), trials=30, seed=2015, workers=1, size_radius_m=(100.0,), alt_altitude_m=(2000.0,))
    rows, _ = montecarlo.simulate(cfg, progress=False)
    conditions = montecarlo.summarise(rows, cfg)
    assert [(c["sweep"], c["trials"]) for c in conditions] == [("size", 30), ("altitude", 30)]
    for cond in conditions:
        mle = cond["solvers"]["mle"]
        assert 0.7 < mle["pos_rmse_over_crlb"] < 1.5 and 0.7 < mle["att_rmse_over_crlb"] < 1.5
        assert mle["outliers"] == 0 and mle["failures"] == 0
        assert cond["solvers"]["linear"]["pos_rmse_over_crlb"] > 10


def test_measurement_noise_is_the_noise_the_mle_and_the_bound_are_told():
    """Each of (x, y, a, b, theta) gets Gaussian noise of the sigma that _sigma gives the MLE and the CRLB: Table 1's
    for the size sweep, and for the altitude sweep eq. 19's tilt d_theta = asin((l + dl) / b) - asin(l / b),
    dl ~ N(0, s), whose linearised sd is s / sqrt(b^2 - l^2) (l = 30 px, b = 40 px here; small s, so linear)."""
    cfg = replace(load_study(SCENE), tilt_arc_px=30.0, tilt_arc_noise_px=1.0)
    rng = np.random.default_rng(0)
    e = np.tile([500.0, 400.0, 80.0, 40.0, 0.3], (20000, 1))  # a - b = 8 axis sigmas: the axes never swap
    for sweep in ("size", "altitude"):
        d = montecarlo._measure(e, sweep, cfg, rng) - e
        d[:, 4] = wrap_angle(d[:, 4])
        told = montecarlo._sigma(e, sweep, cfg)
        np.testing.assert_allclose(told, told[:1].repeat(len(e), 0))
        # Centre and axes unbiased (eq. 19's asin is not quite: 3 standard errors here, at second order).
        assert np.all(np.abs(d[:, :4].mean(axis=0)) < 4 * told[0, :4] / np.sqrt(len(e)))
        np.testing.assert_allclose(d.std(axis=0), told[0], rtol=0.03)  # sampling: 0.5 %
    assert told[0, 4] == pytest.approx(1.0 / np.sqrt(40.0**2 - 30.0**2), rel=1e-12)


def test_swapped_axes_still_describe_the_noisy_ellipse():
    """A near-circle's noisy axes often come out in the wrong order; reported as (b, a, theta + pi/2), the
    ellipse is the same, so its radius along the true major axis is still a plus N(0, axis_px) noise (reporting
    (b, a, theta) would make it max(a', b'), biased by about +2.4 px here)."""
    cfg = load_study(SCENE)
    e = np.tile([500.0, 400.0, 40.0, 39.0, 0.3], (20000, 1))
    m = montecarlo._measure(e, "size", cfg, np.random.default_rng(1))
    assert 0.3 < np.mean(np.abs(wrap_angle(m[:, 4] - 0.3)) > np.pi / 4) < 0.6  # many swaps
    for phi, axis in ((0.3, 40.0), (0.3 + np.pi / 2, 39.0)):
        r = ellipse_radius(m, np.full((len(m), 1), phi))[:, 0] - axis
        assert abs(r.mean()) < 4 * cfg.axis_px / np.sqrt(len(m)) and r.std() == pytest.approx(cfg.axis_px, rel=0.03)


ATTITUDE = "attitude_deg = [5.73, 5.73, 11.46]"
# Table 1 has 14 conditions (6 sizes, 8 altitudes).
MOST_TRIALS = MAX_TRIAL_CONDITIONS // 14


def _bad_scene(tmp_path, old, new):
    text = SCENE.read_text()
    assert old in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new, 1))
    return bad


@pytest.mark.parametrize(
    "old, new, match",
    [
        ("trials = 1000", "trials = 0", r"\[study\.trials\] expected an integer >= 1, got 0"),
        ("count = 4", "count = 2", r"\[craters\.count\]"),
        ("tilt_deg = 1.25", "", r"\[noise\.tilt_deg\] expected a value"),
        (ATTITUDE, "attitude_deg = [1, 2]", r"\[pose\.attitude_deg\]"),
        ("[size_sweep]", "[sizes]", r"\[size_sweep\] table"),
        # Integers must be integers: not floats, not booleans.
        ("trials = 1000", "trials = 2.5", r"\[study\.trials\] expected an integer >= 1, got 2\.5"),
        ("workers = 2", "workers = 1.5", r"\[study\.workers\] expected an integer >= 1, got 1\.5"),
        ("seed = 2015", "seed = 1.5", r"\[study\.seed\] expected an integer >= 0"),
        ("seed = 2015", "seed = true", r"\[study\.seed\] expected an integer >= 0, got True"),
        ("count = 4", "count = 4.0", r"\[craters\.count\] expected an integer >= 3"),
        ("width_px = 1024", "width_px = 1024.5", r"\[camera\.width_px\] expected an integer >= 1, got 1024\.5"),
        ("height_px = 1024", "height_px = 0", r"\[camera\.height_px\] expected an integer >= 1"),
        # Bounded so that the rows held in memory fit.
        ("trials = 1000", "trials = 10000000000",
         rf"\[study\.trials\] expected an integer from 1 to {MOST_TRIALS} \(.*1,000,000 trials over the 14 "
         rf"conditions\), got 10000000000"),
        ("radius_m = [50.0,", f"radius_m = [{', '.join(['60.0'] * 1001)},",
         r"\[size_sweep\.radius_m\] expected a non-empty list of at most 1000 numbers"),
        # The camera is built on load, so its own errors name the file and key.
        ("fov_deg = 45.0", "fov_deg = 180", r"\[camera\.fov_deg\] expected a value in \(0, 180\), got 180"),
        ("fov_deg = 45.0", "fov_deg = 200", r"\[camera\.fov_deg\] expected a value in \(0, 180\)"),
        # The causes of craters that cannot be laid out are named.
        (ATTITUDE, "attitude_deg = [90, 0, 0]",
         r"\[pose\.attitude_deg\] expected a camera that sees the ground .*90\.0 deg from nadir"),
        (ATTITUDE, "attitude_deg = [0, 0, 30]",
         r"\[size_sweep\.radius_m\] expected a pose with a Cramer-Rao bound.*at nadir.*\[pose\.attitude_deg\]"),
        ("count = 4", "count = 60", r"\[size_sweep\.radius_m\] expected craters that can be laid out, got no layout "
                                    r"of 60 craters.*overlapping rims.*fewer \[craters\.count\]"),
        ("spread_fraction = 0.3", "spread_fraction = 100",
         r"\[size_sweep\.radius_m\] .*not wholly in the image.*smaller \[craters\.spread_fraction\]"),
        ("width_px = 1024", "width_px = 2",
         r"\[size_sweep\.radius_m\] .*not wholly in the image.*\[camera\.width_px\]"),
        ("radius_m = 100.0", "radius_m = 1000.0",
         r"\[altitude_sweep\.altitude_m\] expected craters that can be laid out.* of 1000 m at "),
    ],
)
def test_bad_scene_files_name_the_file_and_key(tmp_path, old, new, match):
    bad = _bad_scene(tmp_path, old, new)
    with pytest.raises(ValueError, match=match) as info:
        load_study(bad)
    assert str(info.value).startswith(f"{bad}: ") and "\n" not in str(info.value)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(trials=10_000_000_000), rf"^--trials: expected an integer from 1 to {MOST_TRIALS} \("),
        (dict(trials=2.5), r"^--trials: expected an integer >= 1, got 2\.5"),
        (dict(seed=-1), r"^--seed: expected an integer >= 0, got -1"),
        (dict(seed=True), r"^--seed: expected an integer >= 0, got True"),
    ],
)
def test_run_study_names_bad_overrides_as_options_and_makes_no_folder(tmp_path, overrides, match):
    with pytest.raises(ValueError, match=match):
        run_study(SCENE, tmp_path / "o", progress=False, **overrides)
    assert not (tmp_path / "o").exists()


def test_run_study_makes_no_folder_for_a_bad_scene(tmp_path):
    bad = _bad_scene(tmp_path, "fov_deg = 45.0", "fov_deg = 180")
    with pytest.raises(ValueError, match=r"\[camera\.fov_deg\]"):
        run_study(bad, tmp_path / "o" / "deep", progress=False)
    assert not (tmp_path / "o").exists()


def test_run_study_removes_only_the_empty_folders_it_made_when_a_trial_fails(tmp_path, monkeypatch):
    def fail(cfg, progress):  # a later trial's layout failing mid-run
        raise ValueError("alt_altitude_m: expected craters that can be laid out, got none")

    monkeypatch.setattr(montecarlo, "simulate", fail)
    (tmp_path / "kept").mkdir()
    with pytest.raises(ValueError, match=rf"^{SCENE}: \[altitude_sweep\.altitude_m\] expected craters"):
        run_study(SCENE, tmp_path / "kept" / "a" / "b", progress=False)
    assert (tmp_path / "kept").is_dir() and not (tmp_path / "kept" / "a").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "note.txt").write_text("mine")
    with pytest.raises(ValueError):
        run_study(SCENE, tmp_path / "full", progress=False)
    assert (tmp_path / "full" / "note.txt").read_text() == "mine"


@pytest.mark.parametrize(
    "old, new, args, message",
    [
        ("fov_deg = 45.0", "fov_deg = 200", [], "bad.toml: [camera.fov_deg] expected a value in (0, 180), got 200"),
        ("trials = 1000", "trials = 1000", ["--trials", "10000000000"], f"--trials: expected an integer from 1 to "
                                                                         f"{MOST_TRIALS} ("),
    ],
)
def test_study_command_reports_one_line_and_leaves_nothing(tmp_path, capsys, old, new, args, message):
    from craternav.scenes.cli import main

    bad = _bad_scene(tmp_path, old, new)
    assert main(["study", "montecarlo", str(bad), "--out", str(tmp_path / "o"), "--quiet", *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_run_refuses_frames_for_a_study(tmp_path, capsys):
    from craternav.scenes.cli import main

    assert main(["run", str(SCENE), "--out", str(tmp_path / "o"), "--frames", "2"]) == 2
    assert "--frames: " in capsys.readouterr().err and not (tmp_path / "o").exists()


def test_run_of_a_study_scene_runs_the_study_as_study_montecarlo_does(tmp_path, capsys):
    from craternav.scenes.cli import main

    scene = _bad_scene(tmp_path, "trials = 1000", "trials = 2")
    for argv, out in ((["run"], tmp_path / "run"), (["study", "montecarlo"], tmp_path / "study")):
        assert main([*argv, str(scene), "--out", str(out), "--quiet"]) == 0
        conditions = len(json.loads((out / "summary.json").read_text())["conditions"])
        assert conditions == len(load_study(scene).conditions())
        assert capsys.readouterr().out.strip() == f"wrote {out}/summary.json ({conditions} conditions)"
    assert _rows(tmp_path / "run" / "trials.csv") == _rows(tmp_path / "study" / "trials.csv")
    assert len(_rows(tmp_path / "run" / "trials.csv")) == conditions * 2 * len(SOLVERS)


# --- mutation round C: the bounds of a study, its summary's figures and which figure plots what -----------------


def test_sweeps_and_trials_may_reach_their_documented_limits_but_not_pass_them(monkeypatch):
    cfg = load_study(SCENE)
    monkeypatch.setattr(montecarlo, "_geometry", lambda *a, **k: None)  # 1000 conditions' layouts: not the point
    radii = tuple(float(r) for r in np.linspace(40.0, 150.0, montecarlo.MAX_SWEEP_VALUES))
    replace(cfg, size_radius_m=radii, trials=1)
    with pytest.raises(ValueError, match="size_radius_m: expected a non-empty list of at most 1000"):
        replace(cfg, size_radius_m=radii + (151.0,), trials=1)
    most = MAX_TRIAL_CONDITIONS // len(cfg.conditions())
    assert replace(cfg, trials=most).trials == most
    with pytest.raises(ValueError, match=f"trials: expected an integer from 1 to {most}"):
        replace(cfg, trials=most + 1)


def _fake_rows(cfg):
    """Rows of one condition (index 0): 4 trials per solver, CRLB position RMS 2 m; the pnp solver fails once and
    is once off by more than 5 x the bound."""
    rows = []
    for t in range(4):
        for name in SOLVERS:
            ok = not (name == "pnp" and t == 0)
            err = {"linear": [1.0, 2.0, 3.0, 10.0], "pnp": [0.0, 1.0, 11.0, 2.0], "mle": [1.0, 1.0, 1.0, 1.0]}[name][t]
            rows.append({"condition": 0, "solver": name, "ok": ok, "pos_err_m": err if ok else float("nan"),
                         "att_err_deg": 0.1, "crlb_pos_m": 2.0, "crlb_att_deg": 0.1, "solve_ms": 1.0})
    return rows


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # the other conditions have no rows: means of none
def test_summary_counts_failures_as_outliers_and_takes_the_median_of_the_good_trials():
    cfg = load_study(SCENE)
    c = montecarlo.summarise(_fake_rows(cfg), cfg)[0]
    assert c["trials"] == 4 and c["crlb_pos_rms_m"] == 2.0
    lin, pnp, mle = (c["solvers"][n] for n in SOLVERS)
    assert (lin["failures"], lin["outliers"]) == (0, 0)  # 10 m is not more than 5 x 2 m
    assert (pnp["failures"], pnp["outliers"]) == (1, 2)  # the failure, and 11 m > 10 m
    assert (mle["failures"], mle["outliers"]) == (0, 0)
    assert lin["pos_median_m"] == 2.5 and pnp["pos_median_m"] == 2.0 and pnp["pos_max_m"] == 11.0
    assert lin["pos_rmse_m"] == pytest.approx(np.sqrt((1 + 4 + 9 + 100) / 4))


def test_each_figure_plots_the_error_and_the_bound_its_name_says(monkeypatch, tmp_path):
    calls = []
    monkeypatch.setattr(montecarlo, "_plot", lambda *args: calls.append(args))
    montecarlo.write_figures([], tmp_path)
    names = {Path(c[-1]).name: c for c in calls}
    assert set(names) == {"size_position.png", "size_attitude.png", "altitude_position.png", "altitude_attitude.png"}
    for name, (conditions, sweep, key, crlb_key, claim, ylabel, xlabel, title, path) in names.items():
        what = name.removesuffix(".png").split("_")
        assert sweep == what[0]
        if what[1] == "position":
            assert (key, crlb_key, claim) == ("pos_rmse_m", "crlb_pos_rms_m", 100.0) and "position" in ylabel
        else:
            assert (key, crlb_key, claim) == ("att_rmse_deg", "crlb_att_rms_deg", 1.0) and "attitude" in ylabel
