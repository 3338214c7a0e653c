"""Synthetic crater images with exactly known rim ellipses, for testing detection without a renderer.

A heightfield on the plane (fractal base relief plus parabolic bowls with raised rims) is shaded with
Lambert's law and cast shadows under a chosen sun, and seen through a pinhole camera by intersecting each
pixel's ray with the heightfield. The true image ellipses are the projections of the 3D rim circles
(:func:`craternav.nav.conics.project_crater_ellipses`), so they include perspective and parallax.

References
----------
.. [1] R. J. Pike, "Size-dependence in the shape of fresh impact craters on the Moon", in *Impact and
       Explosion Cratering*, 1977, pp. 489-509 (depth/diameter ~ 0.2 for simple craters).
.. [2] D. A. Minton et al., cratermaker's SimpleMoon morphology (rim height 0.043 D, uplift outside the
       rim falling as r^-4.2), https://github.com/profminton/cratermaker.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .catalogue import Catalogue
from .conics import project_crater_ellipses
from .detect import image_sun_azimuth_deg
from .detections import Detections

__all__ = ["SyntheticFrame", "synthetic_frame", "sun_direction", "nadir_pose", "synthetic_catalogue",
           "synthetic_detections"]

DEPTH_PER_DIAMETER = 0.2  # Pike 1977, simple craters, floor below the rim crest
RIM_PER_DIAMETER = 0.043  # cratermaker SimpleMoon rim height
RIM_DECAY_EXPONENT = 4.2  # uplift outside the rim ~ r^-4.2


@dataclass(frozen=True, eq=False)
class SyntheticFrame:
    """A synthetic frame and its ground truth.

    Attributes
    ----------
    image : ndarray, shape (H, W), float32 in [0, 1]
    ellipses : ndarray, shape (N, 5)
        True projected rims ``(x, y, a, b, theta)`` (px) of the craters whose centre lies in the image
        (rims may be cut by the image border).
    centers, normals : ndarray, shape (N, 3)
        The same craters' rim circles in world metres.
    radii : ndarray, shape (N,)
    K, R_cw, t_cw : ndarray
        Camera intrinsics and pose (``x_cam = R_cw x_world + t_cw``).
    sun_direction_w : ndarray, shape (3,)
        Unit vector from the surface towards the Sun (world).
    sun_azimuth_image_deg : float
        Direction towards the Sun in the image, degrees from +u towards +v (DEVELOPING.md), at the image of
        the nadir point.
    """

    image: np.ndarray
    ellipses: np.ndarray
    centers: np.ndarray
    normals: np.ndarray
    radii: np.ndarray
    K: np.ndarray
    R_cw: np.ndarray
    t_cw: np.ndarray
    sun_direction_w: np.ndarray
    sun_azimuth_image_deg: float


def sun_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector towards the Sun; azimuth clockwise from north (+y) towards east (+x) (CONTRACT.md)."""
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])


def nadir_pose(altitude_m: float, tilt_deg: float = 0.0, yaw_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Pose of a camera at ``(0, 0, altitude_m)`` looking down, yawed about and tilted off the nadir.

    At zero yaw and tilt the image +u is east and +v is south. Returns ``(R_cw, t_cw)``.
    """
    nadir = np.diag([1.0, -1.0, -1.0])
    cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    ct, st = math.cos(math.radians(tilt_deg)), math.sin(math.radians(tilt_deg))
    yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, ct, -st], [0.0, st, ct]])
    R = tilt @ yaw @ nadir
    t = -R @ np.array([0.0, 0.0, float(altitude_m)])
    return R, t


def _fractal_relief(shape, spacing_m, rms_slope, rng, hurst=0.8):
    """Gaussian random field with a power-law spectrum (spectral synthesis), scaled to an RMS slope."""
    ny, nx = shape
    fy = np.fft.fftfreq(ny)[:, None]
    fx = np.fft.rfftfreq(nx)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    amp = f ** (-(hurst + 1.0))
    amp[0, 0] = 0.0
    noise = rng.standard_normal((ny, nx // 2 + 1)) + 1j * rng.standard_normal((ny, nx // 2 + 1))
    h = np.fft.irfft2(noise * amp, s=shape)
    gy, gx = np.gradient(h, spacing_m)
    slope = float(np.sqrt(np.mean(gx**2 + gy**2)))
    return h * (rms_slope / slope) if slope > 0 else h


def _crater_profile(rho):
    """Height / R of a fresh simple crater at radial distance rho = r / R (rim crest at rho = 1, height 0)."""
    depth = 2.0 * DEPTH_PER_DIAMETER
    rim = 2.0 * RIM_PER_DIAMETER
    inside = depth * (rho**2 - 1.0)
    outside = rim * (np.maximum(rho, 1.0) ** -RIM_DECAY_EXPONENT - 1.0)
    # Both branches are relative to the crest; the far field settles at -rim (the pre-impact surface).
    return np.where(rho < 1.0, inside, outside) + rim


def _place_craters(n, r_min, r_max, half_extent, rng):
    """Non-overlapping crater centres and radii (m), sizes from a cumulative N(>r) ~ r^-2 law."""
    centers, radii = [], []
    tries = 0
    while len(radii) < n and tries < 200 * n:
        tries += 1
        u = rng.random()
        r = r_min / math.sqrt(1.0 - u * (1.0 - (r_min / r_max) ** 2))
        c = rng.uniform(-half_extent, half_extent, 2)
        if all(np.hypot(*(c - c2)) > 1.15 * (r + r2) for c2, r2 in zip(centers, radii)):
            centers.append(c)
            radii.append(r)
    return np.array(centers).reshape(-1, 2), np.array(radii)


def _ground_footprint(K, R, t, width, height):
    """Bounding box (x0, x1, y0, y1) of the image's footprint on z = 0."""
    Kinv = np.linalg.inv(K)
    corners = np.array([[0, 0, 1], [width - 1, 0, 1], [0, height - 1, 1], [width - 1, height - 1, 1]], float)
    rays = (R.T @ (Kinv @ corners.T)).T
    c = -R.T @ t
    lam = -c[2] / rays[:, 2]
    if np.any(lam <= 0):
        raise ValueError("tilt_deg: expected a camera that sees the ground in every image corner")
    p = c + lam[:, None] * rays
    return p[:, 0].min(), p[:, 0].max(), p[:, 1].min(), p[:, 1].max()


def _cast_shadows(h, spacing_m, sun_w):
    """Boolean mask of grid cells in cast shadow: the terrain rises above the sun ray somewhere sunward."""
    horiz = math.hypot(sun_w[0], sun_w[1])
    lit = np.ones(h.shape, bool)
    if horiz < 1e-9:
        return ~lit
    tan_el = sun_w[2] / horiz
    # Grid columns go east (+x), rows go south (-y).
    dj, di = sun_w[0] / horiz, -sun_w[1] / horiz
    relief = float(h.max() - h.min())
    steps = int(math.ceil(relief / (spacing_m * tan_el))) + 1
    ny, nx = h.shape
    jj, ii = np.meshgrid(np.arange(nx, dtype=np.float32), np.arange(ny, dtype=np.float32))
    h32 = h.astype(np.float32)
    for k in range(1, steps + 1):
        hk = cv2.remap(h32, jj + np.float32(k * dj), ii + np.float32(k * di), cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_REPLICATE)
        lit &= hk - h32 <= k * spacing_m * tan_el
    return ~lit


def synthetic_frame(
    size_px: int = 512,
    n_craters: int = 40,
    diameter_px: tuple[float, float] = (14.0, 120.0),
    sun_azimuth_deg: float = 135.0,
    sun_elevation_deg: float = 30.0,
    tilt_deg: float = 0.0,
    yaw_deg: float = 0.0,
    altitude_m: float = 1000.0,
    roughness: float = 0.04,
    noise: float = 0.01,
    seed: int = 0,
) -> SyntheticFrame:
    """Render a synthetic cratered frame with the Table 1 field of view (45 deg) at any size.

    Parameters
    ----------
    size_px : int
        Image width = height (px).
    n_craters : int
        Craters placed (non-overlapping) over the footprint; fewer if they do not fit.
    diameter_px : (float, float)
        Rim diameter range, in pixels at the nadir distance.
    sun_azimuth_deg, sun_elevation_deg : float
        World sun (CONTRACT.md): azimuth clockwise from north towards east, elevation above the horizon.
    tilt_deg, yaw_deg : float
        Camera off-nadir tilt and yaw about the vertical (see :func:`nadir_pose`).
    altitude_m : float
        Camera height above the datum z = 0.
    roughness : float
        RMS slope of the fractal base relief (0 for a flat plain).
    noise : float
        Standard deviation of additive Gaussian image noise (image in [0, 1]).
    seed : int
    """
    if int(size_px) != size_px or size_px < 32:
        raise ValueError(f"size_px: expected an integer >= 32, got {size_px!r}")
    if not 0 < sun_elevation_deg <= 90:
        raise ValueError(f"sun_elevation_deg: expected a value in (0, 90], got {sun_elevation_deg!r}")
    if not 0 < diameter_px[0] <= diameter_px[1]:
        raise ValueError(f"diameter_px: expected 0 < min <= max, got {diameter_px!r}")
    rng = np.random.default_rng(seed)
    size = int(size_px)
    f = (size / 2) / math.tan(math.radians(22.5))
    K = np.array([[f, 0.0, (size - 1) / 2], [0.0, f, (size - 1) / 2], [0.0, 0.0, 1.0]])
    R, t = nadir_pose(altitude_m, tilt_deg, yaw_deg)
    gsd = altitude_m / f
    x0, x1, y0, y1 = _ground_footprint(K, R, t, size, size)
    spacing = gsd / 1.5
    margin = 0.6 * diameter_px[1] * gsd
    xs = np.arange(x0 - margin, x1 + margin, spacing)
    ys = np.arange(y1 + margin, y0 - margin, -spacing)  # row 0 is the north edge (DEVELOPING.md)
    X, Y = np.meshgrid(xs, ys)
    base = _fractal_relief(X.shape, spacing, roughness, rng) if roughness > 0 else np.zeros(X.shape)

    half = 0.5 * min(x1 - x0, y1 - y0)
    cxy, radii = _place_craters(n_craters, 0.5 * diameter_px[0] * gsd, 0.5 * diameter_px[1] * gsd,
                                half, rng)
    cxy = cxy + [0.5 * (x0 + x1), 0.5 * (y0 + y1)]
    h = base.copy()
    crest_z = np.empty(len(radii))
    for k, ((cx, cy), r) in enumerate(zip(cxy, radii)):
        # The uplift has fallen below 1 % of the rim height by 3 R.
        j0, j1 = np.searchsorted(xs, [cx - 3 * r, cx + 3 * r])
        i0, i1 = np.searchsorted(-ys, [-(cy + 3 * r), -(cy - 3 * r)])
        rho = np.hypot(X[i0:i1, j0:j1] - cx, Y[i0:i1, j0:j1] - cy) / r
        h[i0:i1, j0:j1] += r * _crater_profile(rho)
        ring = np.linspace(0, 2 * np.pi, 64, endpoint=False)
        jr = np.clip(np.round((cx + r * np.cos(ring) - xs[0]) / spacing).astype(int), 0, len(xs) - 1)
        ir = np.clip(np.round((ys[0] - (cy + r * np.sin(ring))) / spacing).astype(int), 0, len(ys) - 1)
        crest_z[k] = base[ir, jr].mean() + 2.0 * RIM_PER_DIAMETER * r

    sun = sun_direction(sun_azimuth_deg, sun_elevation_deg)
    gy, gx = np.gradient(h, spacing)
    gy = -gy  # rows run south: d/dy = -d/drow
    shade = (-gx * sun[0] - gy * sun[1] + sun[2]) / np.sqrt(1.0 + gx**2 + gy**2)
    shade = np.clip(shade, 0.0, None)
    shade[_cast_shadows(h, spacing, sun)] = 0.0

    # Intersect each pixel ray with the heightfield (fixed point on the ray parameter).
    uu, vv = np.meshgrid(np.arange(size, dtype=float), np.arange(size, dtype=float))
    rays = np.stack([uu, vv, np.ones_like(uu)], -1) @ np.linalg.inv(K).T @ R
    cam = -R.T @ t
    lam = -cam[2] / rays[..., 2]
    h32 = h.astype(np.float32)
    for _ in range(6):
        px = cam[0] + lam * rays[..., 0]
        py = cam[1] + lam * rays[..., 1]
        col = ((px - xs[0]) / spacing).astype(np.float32)
        row = ((ys[0] - py) / spacing).astype(np.float32)
        hz = cv2.remap(h32, col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        lam = (hz - cam[2]) / rays[..., 2]
    image = cv2.remap(shade.astype(np.float32), col, row, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    image = 0.05 + 0.9 * image / max(float(shade.max()), 1e-6)
    if noise > 0:
        image = image + rng.normal(0.0, noise, image.shape)
    image = np.clip(image, 0.0, 1.0).astype(np.float32)

    centers = np.column_stack([cxy, crest_z])
    normals = np.tile([0.0, 0.0, 1.0], (len(radii), 1))
    ell, valid = project_crater_ellipses(centers, normals, radii, K, R, t)
    inside = valid.copy()
    inside[valid] = (ell[valid, 0] >= 0) & (ell[valid, 0] <= size - 1) & (ell[valid, 1] >= 0) & (ell[valid, 1] <= size - 1)
    # The azimuth at the nadir point, as the scenes room computes it; across a tilted view under a high
    # sun it varies by tens of degrees (the Sun's vanishing point comes near the image).
    nadir_w = np.array([cam[0], cam[1], 0.0])
    return SyntheticFrame(
        image=image,
        ellipses=ell[inside],
        centers=centers[inside],
        normals=normals[inside],
        radii=radii[inside],
        K=K,
        R_cw=R,
        t_cw=t,
        sun_direction_w=sun,
        sun_azimuth_image_deg=image_sun_azimuth_deg(sun, K, R, t, nadir_w),
    )


def synthetic_catalogue(n: int = 10_000, half_extent_m: float = 30_000.0, r_min_m: float = 50.0,
                        r_max_m: float = 1_500.0, seed: int = 0) -> Catalogue:
    """A flat-site crater catalogue (rims on z = 0, normals +z), sizes from cumulative N(>r) ~ r^-2.

    Centres are uniform over the square ``[-half_extent_m, half_extent_m]^2``; craters may overlap, as on
    a real surface near equilibrium. Ids are ``0 .. n-1``.
    """
    if int(n) != n or n < 3:
        raise ValueError(f"n: expected an integer >= 3, got {n!r}")
    if not 0 < r_min_m < r_max_m:
        raise ValueError(f"r_min_m, r_max_m: expected 0 < r_min_m < r_max_m, got {r_min_m!r}, {r_max_m!r}")
    rng = np.random.default_rng(seed)
    u = rng.random(int(n))
    radii = r_min_m / np.sqrt(1.0 - u * (1.0 - (r_min_m / r_max_m) ** 2))
    xy = rng.uniform(-half_extent_m, half_extent_m, (int(n), 2))
    return Catalogue(np.arange(int(n)), np.c_[xy, np.zeros(int(n))], np.tile([0.0, 0.0, 1.0], (int(n), 1)), radii)


def synthetic_detections(catalogue: Catalogue, K, R_cw, t_cw, image_size=(1024, 1024), *,
                         sigma_px: float = 0.5, min_diameter_px: float = 20.0, false_fraction: float = 0.0,
                         seed: int = 0) -> tuple[Detections, np.ndarray]:
    """Detections of a catalogue's rims as a detector would report them, with their true labels.

    The rims projected inside the image with a major axis of at least ``min_diameter_px`` are kept; each
    gets Gaussian noise of ``sigma_px`` on centre and semi-axes and ``sqrt(2) sigma_px / (a - b)`` on the
    tilt (the tilt of a near-circle is barely measured). Then ``false_fraction`` of them are replaced by
    false detections: random ellipses of similar sizes at random places.

    Returns
    -------
    detections : Detections
        With ``sigma`` set to the noise used.
    truth : ndarray of int, shape (N,)
        Catalogue row of each detection, -1 for a false one.
    """
    if not 0 <= false_fraction < 1:
        raise ValueError(f"false_fraction: expected a value in [0, 1), got {false_fraction!r}")
    rng = np.random.default_rng(seed)
    w, h = image_size
    ell, valid = catalogue.project(K, R_cw, t_cw)
    keep = valid.copy()
    keep[valid] = (ell[valid, 0] >= 0) & (ell[valid, 0] <= w - 1) & (ell[valid, 1] >= 0) \
        & (ell[valid, 1] <= h - 1) & (2 * ell[valid, 2] >= min_diameter_px)
    idx = np.flatnonzero(keep)
    e = ell[idx].copy()
    sig = np.full((len(idx), 5), float(sigma_px))
    sig[:, 4] = np.minimum(np.sqrt(2.0) * sigma_px / np.maximum(e[:, 2] - e[:, 3], 1e-9), np.pi)
    e = e + rng.standard_normal(e.shape) * sig
    n_false = int(round(false_fraction * len(idx)))
    truth = idx.copy()
    if n_false:
        swap = rng.choice(len(idx), n_false, replace=False)
        a = rng.choice(e[:, 2], n_false) * rng.uniform(0.8, 1.25, n_false)
        b = a * rng.uniform(0.6, 1.0, n_false)
        e[swap] = np.c_[rng.uniform(0, w - 1, n_false), rng.uniform(0, h - 1, n_false), a, b,
                        rng.uniform(-np.pi / 2, np.pi / 2, n_false)]
        sig[swap, 4] = np.minimum(np.sqrt(2.0) * sigma_px / np.maximum(a - b, 1e-9), np.pi)
        truth[swap] = -1
    e[:, 2:4] = np.abs(e[:, 2:4])
    swapab = e[:, 3] > e[:, 2]
    e[swapab, 2], e[swapab, 3] = e[swapab, 3], e[swapab, 2].copy()
    e[swapab, 4] += np.pi / 2
    e[:, 4] = np.mod(e[:, 4] + np.pi / 2, np.pi) - np.pi / 2
    order = rng.permutation(len(e))
    return Detections(e[order], sig[order], np.ones(len(e))), truth[order]
