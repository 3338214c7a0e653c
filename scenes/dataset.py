"""`craternav dataset`: images, depth, normals, crater masks and per-frame truth for training detectors.

Resumable: a frame is done when its JSON exists (it is written last, and every file atomically), so a run that
is killed at any moment and started again renders exactly the missing frames; as every frame has its own seed,
the result equals that of an uninterrupted run. A dataset's folder holds the scene's settings that make its
frames (``scene.json``): it is resumed only by the same settings.
"""

from __future__ import annotations

import json
from pathlib import Path

from craternav.terrain.io import TERRAIN_FILES

from .config import load_scene
from .frames import frame_specs
from .io import write_json
from .pipeline import frame_paths, prepare_terrain, write_frame
from .runner import check_scheduler, frame_task, map_frames

__all__ = ["build_dataset"]

#: The scene settings a dataset was made with, beside its index.
SETTINGS = "scene.json"


def _settings(scene) -> dict:
    """What a dataset's frames are made of: every table of the scene but those that only navigation or the
    running reads, as JSON values."""
    return scene.model.model_dump(mode="json", exclude={"description", "nav", "run"})


def _check_resumable(out_dir: Path, scene) -> None:
    """Refuse a folder that holds another scene's dataset (or one of other settings), a run, or frames of no
    dataset: their frames are not this dataset's, and resuming would mix them into its index."""
    if (out_dir / "results.csv").is_file():
        raise ValueError(f"{out_dir}: expected a dataset's folder or a new one, got a run's (results.csv); "
                         f"give another folder")
    index = out_dir / "index.json"
    if index.is_file():
        try:
            ok = {"scene", "seed", "frames"} <= json.loads(index.read_text()).keys()
        except (ValueError, AttributeError):
            ok = False
        if not ok:
            raise ValueError(f"{index}: expected a dataset's index (keys scene, seed, frames), which it is not; "
                             f"give another folder")
    settings = out_dir / SETTINGS
    if settings.is_file():
        try:
            held = json.loads(settings.read_text())
            name, seed = held["name"], held["seed"]
        except (ValueError, KeyError, TypeError):
            raise ValueError(f"{settings}: expected a dataset's scene settings (keys name, seed, ...), which it "
                             f"is not; give another folder") from None
        if held != _settings(scene):
            other = "" if (name, seed) != (scene.name, scene.seed) else " with other settings"
            raise ValueError(f"{out_dir}: holds the dataset of scene {name!r}, seed {seed}{other}, not of "
                             f"{scene.name!r}, seed {scene.seed} as {scene.path} sets it; give another folder")
    elif index.is_file() or any((out_dir / "frames").glob("??????.json")):
        raise ValueError(f"{out_dir}: holds frames without a dataset's {SETTINGS}, whose settings are not known; "
                         f"give another folder")


def build_dataset(scene_path: str | Path, out_dir: str | Path, frames: int, *, workers: int | None = None,
                  scheduler: str | None = None, progress: bool = True) -> Path:
    """Render ``frames`` frames of a scene into ``out_dir`` (skipping finished ones); returns ``index.json``."""
    from tqdm import tqdm

    if frames < 1:
        raise ValueError(f"--frames: expected a positive number of frames, got {frames}")
    scene = load_scene(scene_path)
    out_dir = Path(out_dir)
    _check_resumable(out_dir, scene)
    for stale in (out_dir / "frames").glob(".*.tmp"):
        stale.unlink(missing_ok=True)
    terrain_dir = out_dir / "terrain"
    check_scheduler(scheduler)
    if not all((terrain_dir / f).is_file() for f in TERRAIN_FILES):
        prepare_terrain(scene, terrain_dir)
    write_json(out_dir / SETTINGS, _settings(scene))  # before the first frame, which it vouches for
    specs = frame_specs(scene.model, frames)
    todo = [s for s in specs if not frame_paths(out_dir, s.index)["json"].is_file()]
    K = scene.model.camera.K()
    failures = []
    results = map_frames(frame_task, todo, (str(scene.path), str(terrain_dir), False, True),
                         workers=workers or scene.model.run.workers, scheduler=scheduler)
    for spec, rendered, _, _, error in tqdm(results, total=len(todo), desc=f"dataset {scene.name}", unit="frame",
                                            disable=not progress):
        if error is not None:
            failures.append({"frame": spec.index, "error": error.splitlines()[0]})
            continue
        write_frame(out_dir, K, spec, rendered)
    entries = []
    for spec in specs:
        paths = frame_paths(out_dir, spec.index)
        if paths["json"].is_file():
            entries.append({"frame": spec.index, **{k: str(p.relative_to(out_dir)) for k, p in paths.items()},
                            "altitude_m": float(spec.position[2]), "sun_azimuth_deg": spec.sun_azimuth_deg,
                            "sun_elevation_deg": spec.sun_elevation_deg})
    index = {"scene": scene.name, "seed": scene.seed, "frames_requested": frames, "frames": entries,
             "terrain": "terrain", "failed": failures}
    return write_json(out_dir / "index.json", index)
