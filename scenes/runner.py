"""Runs a scene's frames on local processes or a Dask cluster and writes what each one gives.

Frames are independent: each carries its own seed (`frames.frame_seed`), so the files of frame k are the same
however many workers there are, in whatever order they finish, and whether or not a run was interrupted.
A worker loads the scene's `World` once and keeps it for every frame it is given. The one exception is tracking
(``[nav] prior = "previous"``): each frame needs its predecessors' estimates, so the frames run in order, in this
process (`Tracker`).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import time
import traceback
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from .config import Scene, load_scene
from .frames import FrameSpec, frame_specs
from .io import write_json
from .pipeline import load_world, navigate_frame, prepare_terrain, render_frame, score_frame, write_frame, \
    write_results

__all__ = ["run_scene", "frame_task", "map_frames", "summarise", "Tracker"]


def frame_task(spec: FrameSpec, scene_path: str, terrain_dir: str, navigate: bool, with_mask: bool = False,
               threads: int | None = None, previous=None):
    """Work on one frame in whichever process runs it; never raises (a failure is returned as text).

    ``previous``: the last frame with an accepted pose and its estimate, for tracking (`Tracker`).
    """
    try:
        if threads:
            import drjit as dr

            dr.set_thread_count(threads)
        world = load_world(scene_path, terrain_dir)
        t0 = time.perf_counter()
        rendered = render_frame(world, spec, with_mask)
        nav = (navigate_frame(world, spec, rendered["image"], rendered["sun_direction_w"], previous)
               if navigate else None)
        return spec, rendered, nav, time.perf_counter() - t0, None
    except Exception as exc:  # one bad frame is recorded, and the run goes on
        return spec, None, None, 0.0, f"{exc.__class__.__name__}: {exc}\n{traceback.format_exc(limit=3)}"


class Tracker:
    """A frame task for tracking: hands each frame the last accepted estimate, ``(FrameSpec, PoseEstimate)``.

    The frames must come in order, one at a time (`map_frames` with one worker).
    """

    def __init__(self, task: Callable = frame_task):
        self.task = task
        self.previous = None

    def __call__(self, spec, *args):
        result = self.task(spec, *args, previous=self.previous)
        nav = result[2]
        if nav is not None and nav["identification"].pose is not None:
            self.previous = (spec, nav["identification"].pose)
        return result


def check_scheduler(scheduler: str | None, timeout_s: float = 5.0) -> None:
    """Raise a ValueError naming the Dask scheduler at ``scheduler`` (``tcp://host:port``) where nothing answers
    there: before the terrain is made, not after (Dask's client waits 30 s, then fails)."""
    if not scheduler:
        return
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(scheduler)
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=timeout_s).close()
    except (OSError, ValueError) as exc:
        raise ValueError(f"scheduler {scheduler}: cannot be reached ({getattr(exc, 'strerror', None) or exc})") \
            from None


def map_frames(task: Callable, specs: list[FrameSpec], args: tuple, *, workers: int = 1,
               scheduler: str | None = None) -> Iterator[tuple]:
    """Yield ``task(spec, *args)`` for every spec, as the results complete.

    In this process for one worker; on a `ProcessPoolExecutor` for several; on the Dask cluster at
    ``scheduler`` (``tcp://host:port``) when given. A worker process that dies loses only the frame it was
    working on, which comes back as a failure naming the crash; the other frames are unaffected.
    """
    if scheduler:
        from dask.distributed import Client, as_completed

        with Client(scheduler) as client:
            futures = {client.submit(task, spec, *args, pure=False): spec for spec in specs}
            for fut in as_completed(futures):
                try:
                    yield fut.result()
                except Exception as exc:
                    yield futures[fut], None, None, 0.0, f"worker lost: {exc.__class__.__name__}: {exc}"
        return
    if workers <= 1:
        for spec in specs:
            yield task(spec, *args)
        return
    threads = max(1, (os.cpu_count() or 1) // workers)
    # A crash breaks the whole pool: every frame still in it comes back as a suspect and is then run alone in
    # a fresh single-worker pool, so that only the frame that crashes its worker is lost.
    suspects = []
    for spec, result in _pool_map(task, specs, args + (threads,), workers):
        if result is None:
            suspects.append(spec)
        else:
            yield result
    for spec in suspects:
        for _, result in _pool_map(task, [spec], args + (threads,), 1):
            yield result if result is not None else (spec, None, None, 0.0, "worker crashed (process died)")


def _pool_map(task, specs, args, workers):
    """``(spec, result)`` pairs from a spawn-based process pool; ``result`` is None where the pool broke."""
    # spawn, not fork: forking a process whose Dr.Jit thread pool is running can deadlock the child.
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(task, spec, *args): spec for spec in specs}
        for fut in cf.as_completed(futures):
            try:
                yield futures[fut], fut.result()
            except cf.process.BrokenProcessPool:
                yield futures[fut], None


def _band(rows, lo=15.0, hi=60.0):
    return [r for r in rows if lo <= r["sun_elevation_deg"] <= hi]


def _median(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.median(vals)) if vals else None


def _mean(rows, key):
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(np.mean(vals)) if vals else None


def summarise(rows: list[dict], wall_s: float, scene: Scene) -> dict:
    """The study's summary: pose rate, errors and detection quality overall and at sun elevations 15-60 deg."""
    def block(sel):
        n = len(sel)
        posed = [r for r in sel if r.get("pose_ok")]
        return {
            "frames": n,
            "pose_rate": len(posed) / n if n else None,
            "wrong_poses": sum(bool(r.get("wrong_pose")) for r in sel),
            "median_position_error_m": _median(posed, "position_error_m"),
            "median_position_error_pct_alt": _median(posed, "position_error_pct_alt"),
            "median_attitude_error_deg": _median(posed, "attitude_error_deg"),
            "mean_recall": _mean(sel, "recall"),
            "mean_precision": _mean(sel, "precision"),
            "median_centre_rms_px": _median(sel, "centre_rms_px"),
        }
    failed = [r for r in rows if r.get("status", "").startswith("error")]
    return {
        "scene": scene.name, "seed": scene.seed, "frames": len(rows), "failed_frames": len(failed),
        "all": block(rows), "sun_elevation_15_60": block(_band(rows)),
        "time_per_frame_s": {k: _median(rows, k) for k in ("t_render_s", "t_detect_s", "t_identify_s",
                                                            "t_total_s")},
        "wall_s": wall_s, "frames_per_s": len(rows) / wall_s if wall_s > 0 else None,
        "targets": {"median_position_error_pct_alt": 0.5, "median_attitude_error_deg": 0.1, "pose_rate": 0.95,
                    "wrong_poses": 0},
    }


def _remove_old_outputs(out_dir: Path) -> None:
    """Remove the frame files (``frames/NNNNNN.*``, and temporary ones), results, summary and report of an earlier
    run into the same folder: this run writes every frame anew, and the files of one it does not make (an
    earlier run had more, or one that fails now, or a run's results beside a render) would stand beside its own
    and be read with them (by ``craternav coco`` and ``report``, for two)."""
    for path in (out_dir / "frames").glob("*"):
        if path.is_file() and (path.name.endswith(".tmp") or path.name[:6].isdigit() and path.name[6:7] == "."):
            path.unlink()
    for name in ("results.csv", "summary.json", "report.html"):
        (out_dir / name).unlink(missing_ok=True)


def run_scene(scene_path: str | Path, out_dir: str | Path, *, frames: int | None = None, navigate: bool = True,
              workers: int | None = None, scheduler: str | None = None, progress: bool = True,
              report: bool = True) -> dict:
    """Run a scene end to end (``navigate=True``, `craternav run`) or only render it (`craternav render`).

    Writes ``out_dir/terrain/``, ``out_dir/frames/``, ``results.csv`` (a row per frame: rendering only, its status
    or error, and its truth's counts) and, when navigating, ``summary.json`` and ``report.html``. Returns the
    summary.
    """
    from tqdm import tqdm

    scene = load_scene(scene_path)
    out_dir = Path(out_dir)
    specs = frame_specs(scene.model, frames)
    terrain_dir = out_dir / "terrain"
    workers = workers or scene.model.run.workers
    tracking = navigate and scene.model.nav.prior == "previous"
    if tracking and (workers > 1 or scheduler):
        raise ValueError(f'{scene.path}: [nav] prior = "previous" navigates the frames in order, in one process: '
                         f"expected 1 worker and no scheduler, got {workers} workers"
                         + (f" and the scheduler {scheduler}" if scheduler else ""))
    if (out_dir / "index.json").is_file():
        raise ValueError(f"{out_dir}: expected a run's folder or a new one, got a dataset's (index.json), whose "
                         f"frames and terrain a run would replace; give another folder")
    check_scheduler(scheduler)
    t0 = time.perf_counter()
    prepare_terrain(scene, terrain_dir)
    _remove_old_outputs(out_dir)
    rows, errors = [], []
    K = scene.model.camera.K()
    results = map_frames(Tracker() if tracking else frame_task, specs,
                         (str(scene.path), str(terrain_dir), navigate, False), workers=workers, scheduler=scheduler)
    for spec, rendered, nav, seconds, error in tqdm(results, total=len(specs), desc=scene.name, unit="frame",
                                                    disable=not progress):
        if error is not None:
            errors.append({"frame": spec.index, "error": error})
            rows.append({"frame": spec.index, "status": "error: " + error.splitlines()[0],
                         "altitude_m": float(spec.position[2]), "sun_azimuth_deg": spec.sun_azimuth_deg,
                         "sun_elevation_deg": spec.sun_elevation_deg, "pose_ok": False, "wrong_pose": False})
            continue
        write_frame(out_dir, K, spec, rendered, nav)
        row = score_frame(spec, rendered["truth_ids"], rendered["truth_ellipses"], nav,
                          scene.model.nav.min_truth_diameter_px, rendered["real_ellipses"], rendered["real_ids"])
        row.update({"t_render_s": rendered["t_render_s"], "t_total_s": seconds})
        row.setdefault("status", "rendered")
        rows.append(row)
    wall = time.perf_counter() - t0
    summary = summarise(rows, wall, scene)
    summary["errors"] = errors
    write_results(out_dir, rows)
    if navigate:
        write_json(out_dir / "summary.json", summary)
        if report:
            from .report import write_report

            summary["report"] = str(write_report(out_dir, sample_frames=scene.model.run.sample_frames))
    return summary
