"""The frames of a scene: each frame's camera pose, Sun and seed, and the truth that goes beside it (and its
JSON and drawn rims read back, `read_frame_json` and `read_drawn_rims`).

Attitude convention (stated once, and used by every study): the reference attitude is nadir-looking with the
image's up pointing north, i.e. camera x = east, camera y = south, camera z = down. ``attitude_deg = (roll,
pitch, yaw)`` turns the camera away from it about its own x, then (new) y, then (new) z axis, so that the
camera's axes in the nadir frame are the columns of ``Rx(roll) @ Ry(pitch) @ Rz(yaw)``::

    R_cw = (Rx(roll) @ Ry(pitch) @ Rz(yaw)).T @ R_NADIR
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path

import numpy as np

from craternav.nav.catalogue import id_column
from craternav.nav.csvfile import numbers, read_rows

from .io import read_json

__all__ = ["R_NADIR", "FrameSpec", "attitude_to_R_cw", "frame_specs", "frame_seed", "visible_craters", "frame_jsons",
           "read_frame_json", "read_drawn_rims"]

R_NADIR = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


def _sunflower(n: int) -> np.ndarray:
    """(2, n) points spread evenly over the unit disk (Vogel's sunflower: equal areas, golden-angle turns)."""
    k = np.arange(n) + 0.5
    r, phi = np.sqrt(k / n), k * math.pi * (3.0 - math.sqrt(5.0))
    return np.stack([r * np.cos(phi), r * np.sin(phi)])


# Where a rim's inside is looked at for light (`visible_craters`).
_INSIDE_DISK = _sunflower(64)


def _rx(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def _ry(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def _rz(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def attitude_to_R_cw(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """World-to-camera rotation for an attitude about the nadir view (see the module docstring)."""
    r, p, y = (math.radians(v) for v in (roll_deg, pitch_deg, yaw_deg))
    return (_rx(r) @ _ry(p) @ _rz(y)).T @ R_NADIR


def frame_seed(scene_seed: int, index: int) -> int:
    """A frame's own 32-bit seed: independent of how many frames run, so frame k is the same in every run."""
    return int(np.random.SeedSequence([scene_seed, index]).generate_state(1, dtype=np.uint32)[0])


@dataclasses.dataclass(frozen=True)
class FrameSpec:
    """What one frame is: its index, pose (``x_cam = R_cw @ x_world + t_cw``), Sun and seed."""

    index: int
    R_cw: np.ndarray
    t_cw: np.ndarray
    sun_azimuth_deg: float
    sun_elevation_deg: float
    seed: int

    @property
    def position(self) -> np.ndarray:
        return -self.R_cw.T @ self.t_cw


def _spec(index, position, attitude_deg, azimuth, elevation, seed) -> FrameSpec:
    R_cw = attitude_to_R_cw(*attitude_deg)
    t_cw = -R_cw @ np.asarray(position, dtype=float)
    return FrameSpec(index, R_cw, t_cw, float(azimuth), float(elevation), seed)


def _noisy(attitude_deg, sigma_deg, rng):
    return tuple(np.asarray(attitude_deg) + (rng.normal(0.0, sigma_deg, 3) if sigma_deg > 0 else 0.0))


def frame_specs(model, count: int | None = None) -> list[FrameSpec]:
    """Enumerate a scene's frames (`SceneModel`): trajectory poses times Sun directions, or random draws.

    Grid scenes give ``poses x elevations x azimuths`` frames in that nesting order; ``count`` truncates (or, for
    random trajectories and Sun sampling, sets) the number of frames. With random Sun sampling a listed or
    descent trajectory's poses are taken in turn, one Sun drawn for each frame.
    """
    traj, sun, seed = model.trajectory, model.sun, model.seed
    poses = None if traj.kind == "random" else _trajectory_poses(traj)
    if poses is None or sun.sampling == "random":
        n = count or model.run.frames or traj.steps
        return [_random_spec(model, i, poses) for i in range(n)]
    specs = []
    for index, ((position, attitude, sigma), elevation, azimuth) in enumerate(
            itertools.product(poses, sun.elevations(), sun.azimuths())):
        fseed = frame_seed(seed, index)
        specs.append(_spec(index, position, _noisy(attitude, sigma, np.random.default_rng([fseed, 1])), azimuth,
                           elevation, fseed))
    n = count or model.run.frames
    return specs[:n] if n else specs


def _trajectory_poses(traj) -> list[tuple]:
    """``(position, attitude, attitude noise sigma)`` of each pose of a ``"poses"`` or ``"descent"`` trajectory."""
    if traj.kind == "poses":
        return [(p.position_m, p.attitude_deg, 0.0) for p in traj.poses]
    xy0, xy1 = np.asarray(traj.start_xy_m), np.asarray(traj.end_xy_m)
    return [((*(xy0 + f * (xy1 - xy0)), traj.start_altitude_m + f * (traj.end_altitude_m - traj.start_altitude_m)),
             traj.attitude_deg, traj.attitude_sigma_deg) for f in np.linspace(0.0, 1.0, traj.steps)]


def _random_spec(model, index: int, poses: list[tuple] | None) -> FrameSpec:
    """Frame ``index`` with a random Sun: at a random pose (``poses`` None), or at ``poses``' next one in turn."""
    traj, sun = model.trajectory, model.sun
    fseed = frame_seed(model.seed, index)
    rng = np.random.default_rng(fseed)
    if poses is None:
        xy = rng.uniform(-traj.xy_range_m, traj.xy_range_m, 2)
        position = (xy[0], xy[1], rng.uniform(*traj.altitude_range_m))
        attitude = _noisy(traj.attitude_deg, traj.attitude_sigma_deg, rng)
    else:
        position, attitude, sigma = poses[index % len(poses)]
        attitude = _noisy(attitude, sigma, np.random.default_rng([fseed, 1]))
    az, el = sun.azimuths(), sun.elevations()
    return _spec(index, position, attitude, rng.uniform(min(az), max(az)), rng.uniform(min(el), max(el)), fseed)


def visible_craters(ids, centers, normals, radii, K, R_cw, t_cw, width, height, depth,
                    min_diameter_px: float = 0.0, occlusion_tol: float = 0.02, whole_rim: bool = True,
                    radiance=None):
    """Catalogue craters whose whole rim is in the frame, not hidden by terrain and not in the dark.

    Returns ``(ids, ellipses (N, 5))``. A rim counts as visible when its projected ellipse lies inside the image,
    its major axis is at least ``min_diameter_px`` long, and at least 3/4 of 16 points along the 3D rim agree with
    the rendered z-depth to ``occlusion_tol`` relative. With ``whole_rim=False`` a rim cut by the border counts
    too (the rims a detector may find, for scoring precision): its ellipse need only reach into the image, and
    3/4 of the rim points inside the image, at least 4 of the 16, must agree with the depth. Given the frame's
    ``radiance`` (H, W), 0 where no sample of a pixel sees the Sun, a rim whose inside lies wholly in the dark (in
    the shadow of a larger crater's wall, say) is not visible either: the frame shows nothing of it. Its inside
    is looked at in points spread over the ellipse, those on the image.
    """
    from craternav.nav.conics import project_crater_ellipses

    ids = np.asarray(ids)
    centers, normals, radii = (np.asarray(v, dtype=float) for v in (centers, normals, radii))
    if len(ids) == 0:
        return ids, np.zeros((0, 5))
    ell, ok = project_crater_ellipses(centers, normals, radii, K, R_cw, t_cw)
    x, y, a, b, th = ell.T
    half_w = np.sqrt((a * np.cos(th)) ** 2 + (b * np.sin(th)) ** 2)
    half_h = np.sqrt((a * np.sin(th)) ** 2 + (b * np.cos(th)) ** 2)
    # The ellipse's bounding box inside the image (whole rims) or reaching into it.
    s = 1.0 if whole_rim else -1.0
    inside = ok & (x - s * half_w >= 0) & (x + s * half_w <= width - 1) & (y - s * half_h >= 0) \
        & (y + s * half_h <= height - 1)
    inside &= 2 * a >= min_diameter_px
    idx = np.flatnonzero(inside)
    if len(idx) == 0:
        return ids[:0], np.zeros((0, 5))
    # 16 points on each 3D rim circle, in two in-plane axes orthogonal to the rim normal.
    n = normals[idx] / np.linalg.norm(normals[idx], axis=1, keepdims=True)
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    phi = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    pts = (centers[idx, None, :] + radii[idx, None, None]
           * (np.cos(phi)[None, :, None] * e1[:, None, :] + np.sin(phi)[None, :, None] * e2[:, None, :]))
    pc = pts @ R_cw.T + t_cw
    uvw = pc @ K.T
    u, v = np.rint(uvw[..., 0] / uvw[..., 2]).astype(int), np.rint(uvw[..., 1] / uvw[..., 2]).astype(int)
    on_image = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    seen = depth[np.clip(v, 0, height - 1), np.clip(u, 0, width - 1)]
    agree = np.where(np.isfinite(seen) & on_image, np.abs(seen - pc[..., 2]) <= occlusion_tol * pc[..., 2], False)
    # Every point of a whole rim is on the image: the test is then 3/4 of all 16.
    n_on = on_image.sum(axis=1)
    keep = (agree.sum(axis=1) >= 0.75 * n_on) & (n_on >= 4)
    if radiance is not None:
        keep &= _lit_inside(ell[idx], radiance)
    return ids[idx[keep]], ell[idx[keep]]


def _lit_inside(ellipses: np.ndarray, radiance: np.ndarray) -> np.ndarray:
    """Whether ``radiance`` is positive at any of the :data:`_INSIDE_DISK` points inside each ellipse (N, 5) that
    lie on the image."""
    from craternav.nav.conics import unit_circle_maps

    points = ellipses[:, :2, None] + unit_circle_maps(ellipses) @ _INSIDE_DISK
    u, v = np.rint(points[:, 0]).astype(int), np.rint(points[:, 1]).astype(int)
    height, width = radiance.shape
    on = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return np.any(on & (radiance[np.clip(v, 0, height - 1), np.clip(u, 0, width - 1)] > 0), axis=1)


# A frame JSON (pipeline.write_frame's) read back: ``coco`` and ``report`` read the same keys, checked once here,
# so that a corrupt file is named with its key instead of failing as a traceback further on.

def frame_jsons(run_dir: Path) -> list[Path]:
    """The frame JSONs ``run_dir/frames/NNNNNN.json`` in order (none where there is no ``frames``).

    Raises
    ------
    ValueError
        Where ``run_dir`` is not a folder.
    """
    if not run_dir.is_dir():
        got = "a file" if run_dir.exists() else "nothing: it does not exist"
        raise ValueError(f"{run_dir}: expected a folder (a run, render or dataset output), got {got}")
    return sorted((run_dir / "frames").glob("[0-9]" * 6 + ".json"))


_ELLIPSE = "5 finite numbers with a >= b > 0"


def _ellipse(value) -> list[float] | None:
    """CONTRACT.md's ellipse ``[x, y, a, b, theta]`` as floats, or None where ``value`` is not one."""
    if not (isinstance(value, list) and len(value) == 5
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        return None
    try:
        e = [float(v) for v in value]
    except OverflowError:  # an integer too large for a float
        return None
    return e if all(map(math.isfinite, e)) and e[2] >= e[3] > 0 else None


def read_frame_json(path: Path) -> dict:
    """A frame JSON, with the keys that ``coco`` and ``report`` read checked.

    ``image`` must name a file beside the JSON; ``craters`` is a list of ``{"id": int or str, "ellipse": [x, y,
    a, b, theta]}`` and ``detections`` (absent before navigation) a list of ellipses, each 5 finite numbers with
    a >= b > 0 (as `visible_craters` and the detector give them). The ellipses come back as lists of floats and
    ``detections`` as a list, empty where absent; the other keys as they are.

    Raises
    ------
    ValueError
        Naming the file, the key and what was expected.
    """
    meta = read_json(path)
    if not isinstance(meta, dict) or "image" not in meta:
        raise ValueError(f"{path}: expected the key 'image' (the frame's image file, relative to the JSON)")
    if not isinstance(meta["image"], str) or not (path.parent / meta["image"]).is_file():
        raise ValueError(f"{path}: image: expected the name of an existing file beside the JSON, "
                         f"got {_shown(meta['image'])}")
    craters = meta.get("craters")
    if not isinstance(craters, list):
        raise ValueError(f"{path}: craters: expected a list of {{\"id\", \"ellipse\"}} objects, got {_shown(craters)}")
    for i, c in enumerate(craters):
        if not (isinstance(c, dict) and isinstance(c.get("id"), (int, str)) and not isinstance(c["id"], bool)):
            raise ValueError(f"{path}: craters[{i}]: expected an object with an integer or text 'id' and an "
                             f"'ellipse', got {_shown(c)}")
        if (ellipse := _ellipse(c.get("ellipse"))) is None:
            raise ValueError(f"{path}: craters[{i}].ellipse: expected {_ELLIPSE}, got {_shown(c.get('ellipse'))}")
        c["ellipse"] = ellipse
    detections = meta.get("detections")
    detections = [] if detections is None else detections  # absent or null: no detector ran
    if not isinstance(detections, list):
        raise ValueError(f"{path}: detections: expected a list of ellipses, got {_shown(detections)}")
    meta["detections"] = [_ellipse(d) for d in detections]
    if None in meta["detections"]:
        i = meta["detections"].index(None)
        raise ValueError(f"{path}: detections[{i}]: expected {_ELLIPSE}, got {_shown(detections[i])}")
    return meta


def read_drawn_rims(path: Path) -> list[tuple[object, list[float], bool]]:
    """(crater id, ellipse, surviving) of each row of a frame's ``NNNNNN.drawn.csv`` (its JSON's ``craters_drawn``):
    every rim drawn on the DEM in view.

    Raises
    ------
    ValueError
        Naming the file, the row, the column and what was expected.
    """
    columns = ("x", "y", "a", "b", "theta")
    rows = read_rows(path, ("id", *columns, "surviving"))
    ellipses = numbers(path, rows, columns, finite=True, positive=("a", "b"))
    for line, r, e in zip(itertools.count(2), rows, ellipses):  # lines as the file counts them, header first
        for column, expected, ok in (("id", "an id", bool((r["id"] or "").strip())),
                                     ("b", "a number <= a", e[3] <= e[2]),
                                     ("surviving", "0 or 1", r["surviving"] in ("0", "1"))):
            if not ok:
                raise ValueError(f"{path}: row {line}, column {column}: expected {expected}, got {r[column]!r}")
    # The ids as the catalogue reads them: all integers, or its text ids.
    ids = id_column(rows, "id").tolist()
    return [(i, e.tolist(), r["surviving"] == "1") for i, r, e in zip(ids, rows, ellipses)]


def _shown(value, limit: int = 80) -> str:
    """``repr(value)``, cut short: an error message stays one readable line."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."
