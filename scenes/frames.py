"""The frames of a scene: each frame's camera pose, Sun and seed, and the truth that goes beside it.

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

import numpy as np

__all__ = ["R_NADIR", "FrameSpec", "attitude_to_R_cw", "frame_specs", "frame_seed", "visible_craters"]

R_NADIR = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])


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
    random trajectories and Sun sampling, sets) the number of frames.
    """
    traj, sun, seed = model.trajectory, model.sun, model.seed
    if traj.kind == "random" or sun.sampling == "random":
        n = count or model.run.frames or traj.steps
        return [_random_spec(model, i) for i in range(n)]
    if traj.kind == "poses":
        poses = [(p.position_m, p.attitude_deg, 0.0) for p in traj.poses]
    else:
        fractions = np.linspace(0.0, 1.0, traj.steps)
        xy0, xy1 = np.asarray(traj.start_xy_m), np.asarray(traj.end_xy_m)
        poses = [((*(xy0 + f * (xy1 - xy0)),
                   traj.start_altitude_m + f * (traj.end_altitude_m - traj.start_altitude_m)),
                  traj.attitude_deg, traj.attitude_sigma_deg) for f in fractions]
    specs = []
    for index, ((position, attitude, sigma), elevation, azimuth) in enumerate(
            itertools.product(poses, sun.elevations(), sun.azimuths())):
        fseed = frame_seed(seed, index)
        attitude = _noisy(attitude, sigma, np.random.default_rng([fseed, 1]))
        specs.append(_spec(index, position, attitude, azimuth, elevation, fseed))
    n = count or model.run.frames
    return specs[:n] if n else specs


def _random_spec(model, index: int) -> FrameSpec:
    traj, sun = model.trajectory, model.sun
    fseed = frame_seed(model.seed, index)
    rng = np.random.default_rng(fseed)
    if traj.kind == "random":
        xy = rng.uniform(-traj.xy_range_m, traj.xy_range_m, 2)
        position = (xy[0], xy[1], rng.uniform(*traj.altitude_range_m))
        attitude = _noisy(traj.attitude_deg, traj.attitude_sigma_deg, rng)
    else:
        pose = traj.poses[index % len(traj.poses)]
        position, attitude = pose.position_m, pose.attitude_deg
    az, el = sun.azimuths(), sun.elevations()
    return _spec(index, position, attitude, rng.uniform(min(az), max(az)), rng.uniform(min(el), max(el)), fseed)


def visible_craters(ids, centers, normals, radii, K, R_cw, t_cw, width, height, depth,
                    min_diameter_px: float = 0.0, occlusion_tol: float = 0.02, whole_rim: bool = True):
    """Catalogue craters whose whole rim is in the frame and not hidden by terrain.

    Returns ``(ids, ellipses (N, 5))``. A rim counts as visible when its projected ellipse lies inside the image,
    its major axis is at least ``min_diameter_px`` long, and at least 3/4 of 16 points along the 3D rim agree with
    the rendered z-depth to ``occlusion_tol`` relative. With ``whole_rim=False`` a rim cut by the border counts
    too (the rims a detector may find, for scoring precision): its ellipse need only reach into the image, and
    3/4 of the rim points inside the image, at least 4 of the 16, must agree with the depth.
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
    return ids[idx[keep]], ell[idx[keep]]
