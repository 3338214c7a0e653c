"""The z-depth image of a horizontal plane, written independently of the code under test (render and scenes tests)."""

import numpy as np


def plane_depth(K, R, t, width, height, z_plane=0.0):
    """z-depth (float32) of the plane z = ``z_plane`` seen by the camera ``x_cam = R x_world + t`` with intrinsics K,
    at every pixel centre of a ``width`` x ``height`` image; NaN where a pixel's ray does not reach the plane."""
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    rays_w = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T @ R  # world directions with camera z = 1
    s = (z_plane - (-R.T @ t)[2]) / rays_w[..., 2]
    return np.where(s > 0, s, np.nan).astype(np.float32)  # z-depth = s, the rays having unit camera z
