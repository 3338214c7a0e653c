"""The seed's Monte Carlo study (scenes.montecarlo) on a few trials."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from craternav.scenes.montecarlo import SOLVERS, load_study, run_study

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


@pytest.mark.parametrize(
    "old, new, match",
    [
        ("trials = 1000", "trials = 0", r"\[study\.trials\] expected a number > 0"),
        ("count = 4", "count = 2", r"\[craters\.count\]"),
        ("tilt_deg = 1.25", "", r"\[noise\.tilt_deg\] expected a value"),
        ("attitude_deg = [5.73, 5.73, 11.46]", "attitude_deg = [1, 2]", r"\[pose\.attitude_deg\]"),
        ("[size_sweep]", "[sizes]", r"\[size_sweep\] table"),
    ],
)
def test_bad_scene_files_name_the_file_and_key(tmp_path, old, new, match):
    text = SCENE.read_text()
    assert old in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(old, new, 1))
    with pytest.raises(ValueError, match=match) as info:
        load_study(bad)
    assert str(bad) in str(info.value)


def test_run_refuses_frames_for_a_study(tmp_path, capsys):
    from craternav.scenes.cli import main

    assert main(["run", str(SCENE), "--out", str(tmp_path / "o"), "--frames", "2"]) == 2
    assert "--frames: " in capsys.readouterr().err and not (tmp_path / "o").exists()
