"""Scene files: every shipped scene loads; every bad value gets one line naming file, key and expectation."""

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from craternav.scenes.config import SceneError, load_scene, parse_scene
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
    ({"trajectory": {"altitude_range_m": [3000, 1000]}}, "trajectory"),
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


def test_room_validation_is_prefixed_with_file_and_section():
    with pytest.raises(SceneError, match=r"^my\.toml: \[terrain\] "):
        parse_scene({"terrain": {"spacing_m": -2.0}}, "my.toml")


@pytest.mark.parametrize("render, match", [
    ({"bsdf": "phong"}, r"\[render\] bsdf: expected one of .*got 'phong'"),
    ({"bsdf": "hapke", "bsdf_params": {"foo": 1.0}}, r"\[render\] bsdf_params: expected keys among .*got 'foo'"),
    ({"bsdf": "hapke", "bsdf_params": {"w": 3.0}}, r"\[render\] w: expected a number in \(0, 1\], got 3.0"),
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
