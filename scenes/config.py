"""Scene files: one TOML file declares a whole study, validated on load.

A scene has the sections ``[terrain]``, ``[camera]``, ``[trajectory]``, ``[sun]``, ``[render]``, ``[sensor]``,
``[nav]`` (with ``[nav.map]``) and ``[run]``. ``[terrain]``, ``[sensor]`` and ``[render]``'s law are handed to
the parameter dataclasses of their rooms (`craternav.terrain.TerrainParams`, `craternav.render.SensorParams`,
`craternav.render.make_bsdf_params`), which validate their own values; everything else is checked here. Every
error is one line naming the file, the key and what was expected::

    scenes/bad.toml: [sun.elevation_deg] expected a number in [-90, 90], got 'high'
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Discriminator, Field, Tag, ValidationError, field_validator

__all__ = ["SceneError", "Scene", "load_scene", "parse_scene", "build_params", "check_keys", "read_scene_toml",
           "scene_kind"]


class SceneError(ValueError):
    """A scene file that cannot be used; the message names the file, the key and the expected value."""


class _Spec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)


#: The largest magnitude of a scene's number: none of its lengths, angles or rates comes near it, and beyond it
#: draws over a range (1e308 wide) and squares (a sigma of 1e200) overflow.
LARGEST = 1e12
Finite = Annotated[float, Field(ge=-LARGEST, le=LARGEST)]
Positive = Annotated[float, Field(gt=0, le=LARGEST)]
NonNegative = Annotated[float, Field(ge=0, le=LARGEST)]


def _numbers(n: int, item: Any = Finite) -> Any:
    """A list of exactly ``n`` numbers. Its length is checked first, as one error for the whole list: pydantic's
    tuple reports a short list as a missing item (``Field required`` at ``position_m.2``)."""

    def check_length(value):
        if isinstance(value, (list, tuple)) and len(value) != n:
            raise ValueError(f"expected {n} numbers, got {list(value)}")
        return value

    return Annotated[tuple[(item,) * n], BeforeValidator(check_length)]


Vec2, Vec3, PositiveVec2 = _numbers(2), _numbers(3), _numbers(2, Positive)


class RangeSpec(_Spec):
    """``{start, stop, num}``: ``num`` evenly spaced values from ``start`` to ``stop`` inclusive."""

    start: Finite
    stop: Finite
    num: Annotated[int, Field(ge=1, le=100_000)]

    def values(self) -> list[float]:
        return [float(v) for v in np.linspace(self.start, self.stop, self.num)]


def _sweep_form(value: Any) -> str:
    return "<range>" if isinstance(value, (dict, RangeSpec)) else "<list>" if isinstance(value, list) else "<number>"


# A swept value: one number, a non-empty list, or a range. The form is picked from the input's type, so that a bad
# value is reported against the form it was written in (a list's bad item, a range's missing key) rather than
# against the first form pydantic tried; an empty list is refused, as it would sweep no frames at all. The forms'
# tags, which pydantic puts in an error's location, are no scene keys: the messages leave them out.
_SWEEP_TAGS = ("<number>", "<list>", "<range>")
Sweep = Annotated[Annotated[Finite, Tag("<number>")] | Annotated[list[Finite], Field(min_length=1), Tag("<list>")]
                  | Annotated[RangeSpec, Tag("<range>")], Discriminator(_sweep_form)]


def _sweep_values(value: Sweep) -> list[float]:
    if isinstance(value, RangeSpec):
        return value.values()
    if isinstance(value, list):
        return [float(v) for v in value]
    return [float(value)]


class CameraSpec(_Spec):
    """A pinhole camera; by default the seed's Table 1 camera (1024 px square, 45 deg field of view).

    The horizontal focal length is given either as ``fov_deg`` (45 deg when neither is given) or as ``fx``.
    """

    width: Annotated[int, Field(ge=8, le=16384)] = 1024
    height: Annotated[int, Field(ge=8, le=16384)] = 1024
    fov_deg: Annotated[float, Field(gt=0, lt=180)] | None = None
    fx: Positive | None = None
    fy: Positive | None = None
    cx: Finite | None = None
    cy: Finite | None = None

    @field_validator("fx")
    @classmethod
    def _fov_or_fx(cls, fx, info):
        # Both give the horizontal focal length: with both, one of them would be silently ignored.
        if info.data.get("fov_deg") is not None:
            raise ValueError(f"expected camera.fov_deg or camera.fx, not both, got fov_deg = {info.data['fov_deg']} "
                             f"and fx = {fx}")
        return fx

    def K(self) -> np.ndarray:
        """Intrinsics: ``fx`` from the horizontal field of view unless given; principal point at the centre."""
        fov_deg = 45.0 if self.fov_deg is None else self.fov_deg
        fx = self.fx if self.fx is not None else (self.width / 2) / math.tan(math.radians(fov_deg) / 2)
        fy = self.fy if self.fy is not None else fx
        cx = self.cx if self.cx is not None else (self.width - 1) / 2
        cy = self.cy if self.cy is not None else (self.height - 1) / 2
        return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


class PoseSpec(_Spec):
    """A camera position (world metres) and attitude (roll, pitch, yaw in degrees about the nadir view)."""

    position_m: Vec3
    attitude_deg: Vec3 = (0.0, 0.0, 0.0)


class TrajectorySpec(_Spec):
    """Where the camera goes.

    ``kind = "poses"`` lists them; ``"descent"`` goes straight from ``start_xy_m`` at ``start_altitude_m`` to
    ``end_xy_m`` at ``end_altitude_m`` in ``steps`` frames with attitude noise ``attitude_sigma_deg``;
    ``"random"`` draws each frame's position within ``xy_range_m`` of the origin, altitude in
    ``altitude_range_m`` and attitude noise ``attitude_sigma_deg``, from the scene seed and the frame index.
    """

    kind: Literal["poses", "descent", "random"] = "poses"
    poses: Annotated[list[PoseSpec], Field(min_length=1)] = [PoseSpec(position_m=(0.0, 0.0, 2000.0))]
    start_altitude_m: Positive = 8000.0
    end_altitude_m: Positive = 500.0
    start_xy_m: Vec2 = (0.0, 0.0)
    end_xy_m: Vec2 = (0.0, 0.0)
    steps: Annotated[int, Field(ge=1, le=100_000)] = 16
    altitude_range_m: PositiveVec2 = (1500.0, 2500.0)
    xy_range_m: NonNegative = 200.0
    attitude_deg: Vec3 = (0.0, 0.0, 0.0)
    attitude_sigma_deg: Annotated[float, Field(ge=0, le=45)] = 0.0

    @field_validator("altitude_range_m")
    @classmethod
    def _low_high(cls, value):
        if value[0] > value[1]:
            raise ValueError(f"expected [low, high] with low <= high, got {list(value)}")
        return value


class SunSpec(_Spec):
    """The Sun: one direction, or lists / ``{start, stop, num}`` ranges whose product is swept.

    With ``sampling = "random"`` each frame draws its azimuth and elevation uniformly between the smallest and
    largest listed values instead (datasets).
    """

    azimuth_deg: Sweep = 90.0
    elevation_deg: Sweep = 30.0
    irradiance_w_m2: Positive = 1361.0
    model: Literal["disk", "directional"] = "disk"
    sampling: Literal["grid", "random"] = "grid"

    @field_validator("elevation_deg")
    @classmethod
    def _elevations(cls, value):
        for v in _sweep_values(value):
            if not -90.0 <= v <= 90.0:
                raise ValueError(f"expected elevations in [-90, 90] deg, got {v}")
        return value

    def azimuths(self) -> list[float]:
        return _sweep_values(self.azimuth_deg)

    def elevations(self) -> list[float]:
        return _sweep_values(self.elevation_deg)


class RenderSpec(_Spec):
    """How frames are rendered. ``shadow_rays = "cells"`` traces a sample's shadow ray only where the terrain's
    vertices disagree about the Sun (`craternav.render.shadows`, a quarter of a frame's time saved); ``"every"``
    traces one for every sample, the reference the cells are measured against."""

    spp: Annotated[int, Field(ge=1, le=65536)] = 16
    bsdf: str = "lunar_lambert"
    bsdf_params: dict[str, Any] = {}
    shadow_rays: Literal["cells", "every"] = "cells"


class MapSpec(_Spec):
    """The catalogue navigation matches against: the true one, or one degraded as an orbital catalogue is."""

    position_sigma_m: NonNegative = 0.0
    diameter_sigma_frac: Annotated[float, Field(ge=0, le=1)] = 0.0
    missing_frac: Annotated[float, Field(ge=0, lt=1)] = 0.0
    spurious_frac: Annotated[float, Field(ge=0, le=10)] = 0.0
    min_diameter_m: NonNegative = 0.0


class NavSpec(_Spec):
    """Navigation settings.

    ``sun_azimuth = "known"`` hands the detector the image-plane sun direction from the frame's attitude (a lander
    knows it from its attitude prior and ephemeris); ``"estimate"`` makes it find it in the image.
    ``prior = "truth"`` identifies with a pose prior drawn around the true pose with the given sigmas;
    ``"previous"`` tracks: each frame's prior is the last accepted estimate, carried to the frame by the true motion
    (dead reckoning) with an error of the given sigmas, and the frames are navigated in order in one process
    (lost in space until the first pose); ``"none"`` is lost in space. Identification uses the detections whose
    crater probability (`score`) is at least ``identify_min_score``: the doubtful ones add more false triads than
    matches (with the shipped verifier, lost in space on the descent scene: 12, 14 and 14 of 16 poses at 0.95, 0.98
    and 0.99; the default scene's 16 of 16 at each of them).
    """

    detector: Literal["illumination", "edge_drawing"] = "illumination"
    identify_min_score: Annotated[float, Field(ge=0, le=1)] = 0.98
    sun_azimuth: Literal["known", "estimate"] = "known"
    prior: Literal["none", "truth", "previous"] = "none"
    prior_position_sigma_m: Positive = 50.0
    prior_attitude_sigma_deg: Annotated[float, Field(gt=0, le=30)] = 1.0
    min_truth_diameter_px: NonNegative = 20.0
    map: MapSpec = MapSpec()


class RunSpec(_Spec):
    frames: Annotated[int, Field(ge=1)] | None = None
    workers: Annotated[int, Field(ge=1, le=1024)] = 1
    sample_frames: Annotated[int, Field(ge=0, le=100)] = 4


class SceneModel(_Spec):
    kind: Literal["loop"] = "loop"
    name: str = "scene"
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    description: str = ""
    terrain: dict[str, Any] = {}
    camera: CameraSpec = CameraSpec()
    trajectory: TrajectorySpec = TrajectorySpec()
    sun: SunSpec = SunSpec()
    render: RenderSpec = RenderSpec()
    sensor: dict[str, Any] = {}
    nav: NavSpec = NavSpec()
    run: RunSpec = RunSpec()


@dataclasses.dataclass(frozen=True)
class Scene:
    """A validated scene: its file, the checked model and the parameter objects of each room."""

    path: Path
    model: SceneModel
    terrain: Any
    sensor: Any

    @property
    def name(self) -> str:
        return self.model.name

    @property
    def seed(self) -> int:
        return self.model.seed


def _unknown_key(source: str, where: str, valid: Iterable[str]) -> SceneError:
    """Every table's unknown-key error: a misspelt key must not be silently ignored, so name the ones it takes."""
    return SceneError(f"{source}: [{where}] unknown key; expected one of {', '.join(sorted(valid))}")


def check_keys(keys: Iterable[str], valid: Iterable[str], source: str, section: str = "") -> None:
    """`SceneError` for the first of ``keys`` (a table's) not among ``valid``, listing those."""
    valid = set(valid)
    for key in keys:
        if key not in valid:
            raise _unknown_key(source, f"{section}.{key}" if section else key, valid)


def _spec_in(annotation: Any) -> type[BaseModel] | None:
    """The spec class in a field's annotation (``PoseSpec`` in ``list[PoseSpec]``), or None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    return next(filter(None, map(_spec_in, typing.get_args(annotation))), None)


def _table_keys(loc: list[str | int]) -> set[str]:
    """The keys of the scene table at ``loc``, e.g. ``["trajectory", "poses", 0]``: a `PoseSpec`'s."""
    spec = SceneModel
    for part in loc:
        if isinstance(part, str):  # not a list index, which names an item of the list
            spec = _spec_in(spec.model_fields[part].annotation)
    return set(spec.model_fields)


# What pydantic's wording of these errors means in a scene file.
_EXPECTED = {
    "missing": "expected a value",
    "too_short": "expected at least one value",
    "float_type": "expected a number",
    "float_parsing": "expected a number",
    "int_type": "expected an integer",
    "int_parsing": "expected an integer",
    "int_from_float": "expected an integer",
    "model_type": "expected a table",
    "dict_type": "expected a table",
}


def _validation_error(source: str, err: ValidationError) -> SceneError:
    first = err.errors()[0]
    loc = [p for p in first["loc"] if p not in _SWEEP_TAGS]
    where = ".".join(map(str, loc))
    if first["type"] == "extra_forbidden":
        return _unknown_key(source, where, _table_keys(loc[:-1]))
    msg = first["msg"].removeprefix("Value error, ")
    msg = _EXPECTED.get(first["type"], msg.replace("Input should be", "expected", 1))
    value = first.get("input")
    # A missing key's input is the table around it; a bad value is shown unless the message shows it already.
    shown = "" if isinstance(value, dict) or "got" in msg else f", got {value!r}"
    return SceneError(f"{source}: [{where}] {msg}{shown}")


# The [trajectory] keys each kind reads (`craternav.scenes.frames.frame_specs`); any other would be ignored.
_TRAJECTORY_KEYS = {
    "poses": {"kind", "poses"},
    "descent": {"kind", "start_altitude_m", "end_altitude_m", "start_xy_m", "end_xy_m", "steps", "attitude_deg",
                "attitude_sigma_deg"},
    "random": {"kind", "steps", "altitude_range_m", "xy_range_m", "attitude_deg", "attitude_sigma_deg"},
}


def _check_trajectory_keys(model: SceneModel, source: str) -> None:
    """`SceneError` for a [trajectory] key that the trajectory's kind does not read, naming those it does."""
    traj = model.trajectory
    used = _TRAJECTORY_KEYS[traj.kind] | ({"steps"} if model.sun.sampling == "random" else set())
    unused = sorted(traj.model_fields_set - used)
    if unused:
        raise SceneError(f'{source}: [trajectory.{unused[0]}] not used by kind = "{traj.kind}"; it reads '
                         f"{', '.join(sorted(used))}")


def build_params(cls: type, table: dict[str, Any], source: str, section: str) -> Any:
    """Build a room's frozen parameter dataclass from a scene table, naming file and key on any error."""
    check_keys(table, (f.name for f in dataclasses.fields(cls) if f.init), source, section)
    try:
        return cls(**table)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{source}: [{section}] {exc}") from None


def parse_scene(data: dict[str, Any], source: str = "<scene>", path: Path | None = None) -> Scene:
    """Validate a scene mapping (the parsed TOML) and build each room's parameters."""
    from craternav.render import SensorParams, make_bsdf_params
    from craternav.terrain import TerrainParams

    if not isinstance(data, dict):
        raise SceneError(f"{source}: expected a table at the top level, got {type(data).__name__}")
    if data.get("kind") == "montecarlo":
        raise SceneError(f'{source}: not a loop scene but a Monte Carlo study (kind = "montecarlo"); '
                         "run it with craternav run or craternav study montecarlo")
    try:
        model = SceneModel.model_validate(data)
    except ValidationError as exc:
        raise _validation_error(source, exc) from None
    _check_trajectory_keys(model, source)
    terrain = build_params(TerrainParams, model.terrain, source, "terrain")
    sensor = build_params(SensorParams, model.sensor, source, "sensor")
    try:
        make_bsdf_params(model.render.bsdf, model.render.bsdf_params)
    except (TypeError, ValueError) as exc:
        table = "render.bsdf_params" if str(exc).partition(":")[0] in model.render.bsdf_params else "render"
        raise SceneError(f"{source}: [{table}] {exc}") from None
    return Scene(path=path or Path(source), model=model, terrain=terrain, sensor=sensor)


def read_scene_toml(path: str | Path) -> dict[str, Any]:
    """The parsed TOML of a scene file; `SceneError` naming the file when it is missing or not TOML."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneError(f"{path}: no such scene file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"{path}: cannot read scene file ({exc.__class__.__name__}: {exc})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{path}: not valid TOML ({exc})") from None


def scene_kind(path: str | Path) -> str:
    """``"loop"`` for a navigation-in-the-loop scene, or the study a file declares (``kind = "montecarlo"``)."""
    return str(read_scene_toml(path).get("kind", "loop"))


def load_scene(path: str | Path) -> Scene:
    """Read and validate a scene file; raises `SceneError` with one line naming the file, key and expectation."""
    return parse_scene(read_scene_toml(path), str(path), Path(path))
