"""Camera and Sun geometry in the contract's frames (numpy only).

World: x east, y north, z up. Camera: x right, y down, z forward (OpenCV);
``x_cam = R_cw @ x_world + t_cw``; the centre of the top-left pixel is (0, 0).
"""

from __future__ import annotations

import math

import numpy as np


def sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector in the world frame from the surface towards the Sun.

    Parameters
    ----------
    azimuth_deg : float
        Clockwise from north (+y) towards east (+x), degrees.
    elevation_deg : float
        Above the local horizon, degrees in [-90, 90].

    Returns
    -------
    numpy.ndarray
        (3,) float64 ``(sin az cos el, cos az cos el, sin el)``.
    """
    if not (isinstance(azimuth_deg, (int, float, np.floating, np.integer)) and math.isfinite(azimuth_deg)):
        raise ValueError(f"azimuth_deg: expected a finite number of degrees, got {azimuth_deg!r}")
    if not (isinstance(elevation_deg, (int, float, np.floating, np.integer))
            and math.isfinite(elevation_deg) and -90.0 <= elevation_deg <= 90.0):
        raise ValueError(f"elevation_deg: expected degrees in [-90, 90], got {elevation_deg!r}")
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def check_intrinsics(K) -> np.ndarray:
    """Validate a pinhole K (3x3, finite, fx, fy > 0, last row [0, 0, 1]); return it as float64."""
    K = np.asarray(K, dtype=float)
    if (K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0
            or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0):
        raise ValueError(f"K: expected a finite 3x3 upper-triangular pinhole matrix with fx, fy > 0 "
                         f"and last row [0, 0, 1], got {K.tolist()}")
    return K


def check_pose(R_cw, t_cw) -> tuple[np.ndarray, np.ndarray]:
    """Validate a pose (R_cw a rotation, t_cw finite (3,)); return both as float64."""
    R = np.asarray(R_cw, dtype=float)
    if (R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6)
            or np.linalg.det(R) <= 0):
        raise ValueError(f"R_cw: expected a 3x3 rotation matrix (orthonormal, det +1), got {R.tolist()}")
    t = np.asarray(t_cw, dtype=float).reshape(-1)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise ValueError(f"t_cw: expected 3 finite numbers, got {np.asarray(t_cw).tolist()}")
    return R, t


def camera_center(R_cw, t_cw) -> np.ndarray:
    """Camera position in the world, ``-R_cw.T @ t_cw``."""
    return -np.asarray(R_cw, dtype=float).T @ np.asarray(t_cw, dtype=float)


def backproject_depth(depth, K, R_cw, t_cw) -> np.ndarray:
    """World points (H, W, 3) of a z-depth image; NaN where the depth is NaN.

    Pixel (u, v) at z-depth z is ``x_cam = z K^-1 [u, v, 1]``, then ``x_w = R_cw^T (x_cam - t_cw)``.
    """
    depth = np.asarray(depth, dtype=float)
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(K).T
    x_cam = rays * depth[..., None]
    return (x_cam - np.asarray(t_cw, dtype=float)) @ np.asarray(R_cw, dtype=float)


def crater_id_mask(depth, K, R_cw, t_cw, ids, centers, normals, radii) -> np.ndarray:
    """Per-pixel id of the catalogue crater whose rim encloses the visible surface point.

    A surface point belongs to a crater when, relative to the rim centre c with rim-plane normal
    n and radius r, its distance from the axis through c along n is at most r and its height
    along n within +-r (bowls are shallower than their radius). Where craters overlap the
    smallest one wins: it is the later, overprinting one, or the finer label.

    Parameters
    ----------
    depth : (H, W) array
        z-depth along the optical axis, NaN where no surface.
    K, R_cw, t_cw
        The frame's intrinsics and pose.
    ids : (N,) int
    centers, normals : (N, 3) float
        Rim centres (m) and rim-plane normals (world).
    radii : (N,) float
        Rim radii (m), > 0.

    Returns
    -------
    numpy.ndarray
        (H, W) int32, -1 where no crater (or no surface).
    """
    K = check_intrinsics(K)
    R, t = check_pose(R_cw, t_cw)
    depth = np.asarray(depth, dtype=float)
    if depth.ndim != 2:
        raise ValueError(f"depth: expected an (H, W) array, got shape {depth.shape}")
    ids = np.asarray(ids).reshape(-1)
    centers = np.asarray(centers, dtype=float).reshape(-1, 3)
    normals = np.asarray(normals, dtype=float).reshape(-1, 3)
    radii = np.asarray(radii, dtype=float).reshape(-1)
    if not (len(ids) == len(centers) == len(normals) == len(radii)):
        raise ValueError(f"ids, centers, normals, radii: expected equal lengths, got "
                         f"{len(ids)}, {len(centers)}, {len(normals)}, {len(radii)}")
    if np.any(~np.isfinite(radii)) or np.any(radii <= 0):
        raise ValueError("radii: expected finite positive radii (m)")
    lengths = np.linalg.norm(normals, axis=1)
    if not (np.all(np.isfinite(centers)) and np.all(np.isfinite(lengths)) and np.all(lengths > 0)):
        raise ValueError("centers, normals: expected finite centres and non-zero finite normals")
    h, w = depth.shape
    mask = np.full((h, w), -1, dtype=np.int32)
    if len(ids) == 0 or not np.isfinite(depth).any():
        return mask
    normals = normals / lengths[:, None]
    points = backproject_depth(depth, K, R, t)
    boxes = _sphere_pixel_boxes(centers, radii * math.sqrt(2.0), K, R, t, w, h)
    # Largest first, so that smaller (overprinting) craters overwrite them.
    for k in np.argsort(-radii, kind="stable"):
        u0, u1, v0, v1 = boxes[k]
        if u0 >= u1 or v0 >= v1:
            continue
        rel = points[v0:v1, u0:u1] - centers[k]
        height = rel @ normals[k]
        axial2 = np.einsum("...i,...i->...", rel, rel) - height * height
        # NaN (no surface) compares False: those pixels stay -1.
        inside = (axial2 <= radii[k] ** 2) & (np.abs(height) <= radii[k])
        mask[v0:v1, u0:u1][inside] = ids[k]
    return mask


def _sphere_pixel_boxes(centers, radii, K, R, t, width, height) -> np.ndarray:
    """Pixel ranges [u0, u1) x [v0, v1) that hold the image of each sphere (N, 4) int.

    The image of a convex body in front of the camera lies in the convex hull of the images of
    any polytope around it, here the sphere's axis-aligned cube in the camera frame. A cube
    reaching behind the camera gets the whole image.
    """
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    cam = centers @ R.T + t
    corners = cam[:, None, :] + radii[:, None, None] * signs[None]
    in_front = np.all(corners[..., 2] > 1e-9, axis=1)
    proj = corners @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = proj[..., :2] / proj[..., 2:3]
    lo = np.where(in_front[:, None], np.floor(uv.min(axis=1)), 0)
    hi = np.where(in_front[:, None], np.ceil(uv.max(axis=1)) + 1, [width, height])
    lo = np.clip(lo, 0, [width, height]).astype(int)
    hi = np.clip(hi, 0, [width, height]).astype(int)
    return np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1)
