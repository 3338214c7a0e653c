"""Scene files: every shipped scene loads; every bad value gets one line naming file, key and expectation."""

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from craternav.scenes.config import SceneError, load_scene, parse_scene
from craternav.scenes.montecarlo import load_study
from craternav.nav.detect import image_sun_azimuth_deg
from craternav.scenes.frames import attitude_to_R_cw, frame_specs

SCENES = Path(__file__).resolve().parents[1] / "scenes"


LOOP_SCENES = [p for p in sorted(SCENES.glob("*.toml")) if tomllib.loads(p.read_text()).get("kind") != "montecarlo"]


def test_every_scene_is_a_loop_or_a_study():
    assert {p.name for p in LOOP_SCENES} >= {"default.toml", "descent.toml", "lighting_sweep.toml", "dataset.toml"}
    assert "table1.toml" not in {p.name for p in LOOP_SCENES}


@pytest.mark.parametrize("path", LOOP_SCENES, ids=lambda p: p.name)
def test_shipped_scenes_load(path):
    scene = load_scene(path)
    assert scene.name
    assert frame_specs(scene.model, 3)


def test_default_scene_is_table1_camera():
    K = load_scene(SCENES / "default.toml").model.camera.K()
    assert K[0, 0] == pytest.approx(512 / math.tan(math.radians(22.5)), abs=0.05)
    assert K[0, 2] == K[1, 2] == 511.5


@pytest.mark.parametrize("data, key", [
    ({"sun": {"elevation_deg": 120}}, "sun.elevation_deg"),
    ({"sun": {"elevation_deg": "high"}}, "sun.elevation_deg"),
    ({"camera": {"fov_deg": -3}}, "camera.fov_deg"),
    ({"camera": {"width": 2.5}}, "camera.width"),
    ({"trajectory": {"kind": "spiral"}}, "trajectory.kind"),
    ({"trajectory": {"altitude_range_m": [3000, 1000]}}, "trajectory.altitude_range_m"),
    ({"render": {"spp": 0}}, "render.spp"),
    ({"render": {"shadow_rays": "some"}}, "render.shadow_rays"),
    ({"nav": {"map": {"missing_frac": 1.5}}}, "nav.map.missing_frac"),
    ({"nav": {"detector": "magic"}}, "nav.detector"),
    ({"colour": 3}, "colour"),
    ({"terrain": {"no_such_key": 1}}, "terrain.no_such_key"),
    ({"seed": -1}, "seed"),
])
def test_bad_values_name_file_and_key(data, key):
    with pytest.raises(SceneError) as err:
        parse_scene(data, "my.toml")
    message = str(err.value)
    assert message.startswith("my.toml: ")
    assert key in message
    assert "\n" not in message


@pytest.mark.parametrize("key", ["sun.elevation_deg", "sun.azimuth_deg", "trajectory.poses"])
def test_an_empty_sweep_is_refused_not_run_as_no_frames(key):
    table, name = key.split(".")
    with pytest.raises(SceneError, match=rf"^my\.toml: \[{key}\] expected at least one value, got \[\]$"):
        parse_scene({table: {name: []}}, "my.toml")


def test_camera_takes_fov_or_fx_not_both():
    with pytest.raises(SceneError, match=r"^my\.toml: \[camera\.fx\] expected camera\.fov_deg or camera\.fx, not "):
        parse_scene({"camera": {"fov_deg": 45.0, "fx": 1000.0}}, "my.toml")
    assert parse_scene({"camera": {"fx": 1000.0}}).model.camera.K()[0, 0] == 1000.0
    assert parse_scene({"camera": {"fov_deg": 90.0, "fy": 700.0}}).model.camera.K()[0, 0] == pytest.approx(512)


@pytest.mark.parametrize("data, message", [
    ({"camera": {"fov": 45}}, "[camera.fov] unknown key; expected one of cx, cy, fov_deg, fx, fy, height, width"),
    ({"trajectory": {"poses": [{"position_m": [0, 0, 9], "yaw": 1}]}},
     "[trajectory.poses.0.yaw] unknown key; expected one of attitude_deg, position_m"),
    ({"sun": {"azimuth_deg": {"start": 0, "stop": 90, "num": 3, "n": 3}}},
     "[sun.azimuth_deg.n] unknown key; expected one of num, start, stop"),
    ({"sensor": {"gain": 2}}, "[sensor.gain] unknown key; expected one of "),
    ({"trajectory": {"poses": [{"attitude_deg": [0, 0, 0]}]}}, "[trajectory.poses.0.position_m] expected a value"),
    ({"sun": {"azimuth_deg": {"start": 0, "num": 3}}}, "[sun.azimuth_deg.stop] expected a value"),
    ({"trajectory": {"poses": [{"position_m": [0, 0]}]}},
     "[trajectory.poses.0.position_m] expected 3 numbers, got [0, 0]"),
    ({"trajectory": {"start_xy_m": [0, 0, 0]}}, "[trajectory.start_xy_m] expected 2 numbers, got [0, 0, 0]"),
    ({"sun": {"elevation_deg": [10, "x"]}}, "[sun.elevation_deg.1] expected a number, got 'x'"),
    ({"camera": 3}, "[camera] expected a table, got 3"),
    # Beyond 1e12, draws over a range and squares overflow (a traceback, where a file should be named).
    ({"trajectory": {"kind": "random", "altitude_range_m": [200.0, math.inf]}},
     "[trajectory.altitude_range_m.1] expected less than or equal to 1000000000000, got inf"),
    ({"trajectory": {"kind": "random", "xy_range_m": 1e308}},
     "[trajectory.xy_range_m] expected less than or equal to 1000000000000, got 1e+308"),
    ({"sun": {"sampling": "random", "azimuth_deg": [-1e308, 1e308]}},
     "[sun.azimuth_deg.0] expected greater than or equal to -1000000000000, got -1e+308"),
    ({"nav": {"prior_position_sigma_m": 1e200}},
     "[nav.prior_position_sigma_m] expected less than or equal to 1000000000000, got 1e+200"),
    ({"study": {"trials": 5}}, "[study] unknown key; expected one of camera, description, kind, name, nav, "),
])
def test_messages_say_what_is_expected_in_scene_terms(data, message):
    with pytest.raises(SceneError) as err:
        parse_scene(data, "my.toml")
    assert str(err.value).startswith("my.toml: " + message)


def _study_copy(tmp_path, old, new):
    text = (SCENES / "table1.toml").read_text()
    assert old in text
    path = tmp_path / "study.toml"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("old, new, message", [
    ("count = 4", "count = 4\ncolor = 1", "[craters.color] unknown key; expected one of count, spread_fraction"),
    ("[study]", "[extra]\nx = 1\n\n[study]", "[extra] unknown key; expected one of altitude_sweep, camera, craters, "
                                            "kind, noise, pose, size_sweep, study"),
    ("radius_m = [50.0, 75.0, 100.0, 150.0, 200.0, 250.0]", "radius_m = 50.0",
     "[size_sweep.radius_m] expected a non-empty list of at most 1000 numbers > 0, got 50.0"),
    # TOML's true is no number (Python's bool is an int): not 1 px, nor a crater of 1 m.
    ("tilt_arc_px = 0.0", "tilt_arc_px = true", "[altitude_sweep.tilt_arc_px] expected a number >= 0, got True"),
    ("radius_m = [50.0, 75.0, 100.0, 150.0, 200.0, 250.0]", "radius_m = [true, 75.0]",
     "[size_sweep.radius_m] expected a non-empty list of at most 1000 numbers > 0, got (True, 75.0)"),
])
def test_study_files_are_checked_like_scenes(tmp_path, old, new, message):
    path = _study_copy(tmp_path, old, new)
    with pytest.raises(ValueError) as err:
        load_study(path)
    assert str(err.value) == f"{path}: {message}"


def test_a_loop_scene_is_no_study_and_a_study_no_loop_scene():
    with pytest.raises(ValueError, match=r'default\.toml: not a Monte Carlo study \(expected kind = "montecarlo", '
                                         r"got none\) but a loop scene"):
        load_study(SCENES / "default.toml")
    with pytest.raises(SceneError, match=r"table1\.toml: not a loop scene but a Monte Carlo study"):
        load_scene(SCENES / "table1.toml")


def test_room_validation_is_prefixed_with_file_and_section():
    with pytest.raises(SceneError, match=r"^my\.toml: \[terrain\] "):
        parse_scene({"terrain": {"spacing_m": -2.0}}, "my.toml")


@pytest.mark.parametrize("render, match", [
    ({"bsdf": "phong"}, r"\[render\] bsdf: expected one of .*got 'phong'"),
    ({"bsdf": "hapke", "bsdf_params": {"foo": 1.0}}, r"\[render\] bsdf_params: expected keys among .*got 'foo'"),
    ({"bsdf": "hapke", "bsdf_params": {"w": 3.0}}, r"\[render\.bsdf_params\] w: expected a number in \(0, 1\], "
                                                   r"got 3.0"),
])
def test_photometric_law_is_checked_on_load_not_at_the_first_frame(render, match):
    with pytest.raises(SceneError, match=r"^my\.toml: " + match):
        parse_scene({"render": render}, "my.toml")


def test_unreadable_files(tmp_path):
    with pytest.raises(SceneError, match="no such scene file"):
        load_scene(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[sun\nelevation = ")
    with pytest.raises(SceneError, match="bad.toml: not valid TOML"):
        load_scene(bad)


_toml_scalar = st.one_of(st.integers(-10**6, 10**6), st.floats(allow_nan=True), st.text(max_size=8), st.booleans(),
                         st.lists(st.floats(-1e4, 1e4), max_size=4))
_sections = st.sampled_from(["terrain", "camera", "trajectory", "sun", "render", "sensor", "nav", "run", "seed",
                             "name", "elevation_deg"])
_keys = st.sampled_from(["elevation_deg", "azimuth_deg", "fov_deg", "width", "kind", "poses", "spp", "bsdf",
                         "size_px", "spacing_m", "map", "steps", "model", "frames", "x"])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(_sections, st.one_of(_toml_scalar, st.dictionaries(_keys, _toml_scalar, max_size=3)),
                       max_size=4))
def test_fuzzed_scenes_never_crash(data):
    """Any mapping either loads into frames or fails with a one-line SceneError; nothing else escapes."""
    try:
        scene = parse_scene(data, "fuzz.toml")
    except SceneError as exc:
        assert str(exc).startswith("fuzz.toml: ") and "\n" not in str(exc)
        # pydantic's own wording says what went wrong in its terms, not what a scene file should hold
        assert not any(raw in str(exc) for raw in ("Input should", "Field required", "Extra inputs", "should have"))
        return
    frame_specs(scene.model, 2)


def test_frames_grid_order_and_seed_independence():
    data = tomllib.loads((SCENES / "default.toml").read_text())
    model = parse_scene(data).model
    specs = frame_specs(model)
    assert len(specs) == 2 * 4 * 2
    assert [s.sun_elevation_deg for s in specs[:4]] == [15.0, 15.0, 30.0, 30.0]
    assert frame_specs(model, 5)[4].seed == specs[4].seed
    assert len({s.seed for s in specs}) == len(specs)
    np.testing.assert_allclose(specs[0].position, [0, 0, 2000])


def test_random_frames_are_deterministic_and_within_ranges():
    model = load_scene(SCENES / "dataset.toml").model
    a, b = frame_specs(model, 20), frame_specs(model, 30)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.R_cw, y.R_cw)
        assert x.sun_elevation_deg == y.sun_elevation_deg
    alt = np.array([s.position[2] for s in a])
    assert alt.min() >= 1500 and alt.max() <= 2500
    assert 10 <= min(s.sun_elevation_deg for s in a) and max(s.sun_elevation_deg for s in a) <= 70
    # Uniform over the ranges the scene gives (xy within 150 m, azimuths 0-360 deg), each axis turned by N(0, 2 deg):
    # the optical axis then leaves nadir by an RMS of 2 sqrt(2) deg.
    many = frame_specs(model, 400)
    xy = np.array([s.position[:2] for s in many])
    assert np.abs(xy).max() <= 150.0 and np.abs(xy).max() > 140.0
    az = np.array([s.sun_azimuth_deg for s in many])
    assert az.min() >= 0.0 and az.max() <= 360.0 and np.std(az) == pytest.approx(360 / np.sqrt(12), rel=0.1)
    tilt = np.degrees([np.arccos(-(s.R_cw.T @ [0, 0, 1.0])[2]) for s in many])
    assert np.sqrt(np.mean(tilt ** 2)) == pytest.approx(2 * np.sqrt(2), rel=0.1)


@pytest.mark.parametrize("trajectory, sun, message", [
    ({"kind": "poses", "steps": 5}, {}, '[trajectory.steps] not used by kind = "poses"; it reads kind, poses'),
    ({"kind": "descent", "poses": [{"position_m": [0, 0, 900]}]}, {},
     '[trajectory.poses] not used by kind = "descent"'),
    ({"kind": "random", "end_altitude_m": 400.0}, {}, '[trajectory.end_altitude_m] not used by kind = "random"'),
])
def test_a_trajectory_key_its_kind_ignores_is_refused(trajectory, sun, message):
    with pytest.raises(SceneError) as err:
        parse_scene({"trajectory": trajectory, "sun": sun}, "my.toml")
    assert str(err.value).startswith("my.toml: " + message)


def test_random_sun_takes_a_listed_or_descent_trajectory_in_turn():
    """With random Sun sampling the frames keep the trajectory's poses (and ``steps`` sets their count)."""
    poses = parse_scene({"trajectory": {"kind": "poses", "steps": 4, "poses": [{"position_m": [0, 0, 900]},
                                                                                 {"position_m": [5, 0, 700]}]},
                         "sun": {"sampling": "random", "elevation_deg": [20, 40]}}).model
    np.testing.assert_allclose([s.position[2] for s in frame_specs(poses)], [900, 700, 900, 700])
    descent = parse_scene({"trajectory": {"kind": "descent", "start_altitude_m": 3000.0, "end_altitude_m": 1000.0,
                                          "steps": 3},
                           "sun": {"sampling": "random", "elevation_deg": [20, 40]}}).model
    specs = frame_specs(descent)
    np.testing.assert_allclose([s.position[2] for s in specs], [3000, 2000, 1000])
    assert all(20 <= s.sun_elevation_deg <= 40 for s in specs) and len({s.sun_elevation_deg for s in specs}) == 3


def test_nadir_attitude_and_image_sun_direction():
    R = attitude_to_R_cw(0, 0, 0)
    np.testing.assert_allclose(R @ [0, 0, -1.0], [0, 0, 1])   # looking down
    np.testing.assert_allclose(R @ [1.0, 0, 0], [1, 0, 0])     # east is image right
    np.testing.assert_allclose(np.linalg.det(R), 1.0)
    K = np.array([[1000.0, 0, 500], [0, 1000, 500], [0, 0, 1]])
    t = -R @ np.array([0, 0, 2000.0])
    # A sun in the east lights from image right (0 deg); in the north, from image top (-90 deg).
    assert image_sun_azimuth_deg(np.array([1.0, 0, 1]) / 2**0.5, K, R, t, np.zeros(3)) == pytest.approx(0, abs=1e-6)
    assert image_sun_azimuth_deg(np.array([0, 1.0, 1]) / 2**0.5, K, R, t, np.zeros(3)) == pytest.approx(-90, abs=1e-6)


# --- mutation round C: sweeps, the camera's intrinsics and the inclusive bounds of the rules -----------------------


def test_a_range_sweep_gives_num_values_from_start_to_stop_inclusive():
    sun = parse_scene({"sun": {"elevation_deg": {"start": 10, "stop": 50, "num": 5},
                               "azimuth_deg": {"start": 0, "stop": 90, "num": 1}}}).model.sun
    assert sun.elevations() == [10.0, 20.0, 30.0, 40.0, 50.0]
    assert sun.azimuths() == [0.0]  # one value: the start


def test_a_range_sweep_of_no_values_is_refused():
    with pytest.raises(SceneError, match=r"\[sun\.azimuth_deg\.num\]"):
        parse_scene({"sun": {"azimuth_deg": {"start": 0, "stop": 90, "num": 0}}})


def test_sun_elevations_of_exactly_plus_and_minus_90_are_in_range():
    assert parse_scene({"sun": {"elevation_deg": [90, -90]}}).model.sun.elevations() == [90.0, -90.0]
    with pytest.raises(SceneError, match=r"\[sun\.elevation_deg\] expected elevations in \[-90, 90\]"):
        parse_scene({"sun": {"elevation_deg": [90.001]}})


def test_an_altitude_range_may_be_a_single_altitude():
    traj = parse_scene({"trajectory": {"kind": "random", "altitude_range_m": [2000, 2000]}}).model.trajectory
    assert traj.altitude_range_m == (2000.0, 2000.0)
    with pytest.raises(SceneError, match="low <= high"):
        parse_scene({"trajectory": {"kind": "random", "altitude_range_m": [2001, 2000]}})


def test_intrinsics_of_a_non_square_camera():
    # fx from the horizontal field of view over the width, fy = fx (square pixels), centre at ((w-1)/2, (h-1)/2).
    K = parse_scene({"camera": {"width": 640, "height": 480, "fov_deg": 60}}).model.camera.K()
    fx = 320 / math.tan(math.radians(30))
    np.testing.assert_allclose(K, [[fx, 0, 319.5], [0, fx, 239.5], [0, 0, 1]], rtol=1e-12)
    K = parse_scene({"camera": {"width": 640, "height": 480, "fx": 500, "fy": 510, "cx": 300, "cy": 200}}
                    ).model.camera.K()
    np.testing.assert_array_equal(K, [[500, 0, 300], [0, 510, 200], [0, 0, 1]])
