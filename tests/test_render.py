"""Rendering: geometry against independent ray casts and projections, radiometry against the laws."""

import math
import os
import subprocess
import sys
import warnings

import drjit as dr
import numpy as np
import pytest
import trimesh

from craternav.render import (Renderer, backproject_depth, crater_id_mask, mitsuba_camera_to_world, select_variant,
                               sun_direction)
from plane_view import plane_depth

# -- Test scenes ------------------------------------------------------------------------------------------------


def grid_mesh(xs, ys, z):
    """Heightfield mesh over the node grid xs (east) x ys (north), heights z[iy, ix]; faces up."""
    nx, ny = len(xs), len(ys)
    X, Y = np.meshgrid(xs, ys)
    vertices = np.stack([X.ravel(), Y.ravel(), np.asarray(z, dtype=float).ravel()], 1)
    iy, ix = np.meshgrid(np.arange(ny - 1), np.arange(nx - 1), indexing="ij")
    a = (iy * nx + ix).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + nx], 1), np.stack([a + 1, a + nx + 1, a + nx], 1)])
    return vertices, faces


def bowl_heights(X, Y, center, radius, depth):
    """A spherical-cap bowl of rim radius ``radius`` and ``depth`` cut into the plane z = 0."""
    rho = (radius**2 + depth**2) / (2 * depth)
    r2 = (X - center[0]) ** 2 + (Y - center[1]) ** 2
    return np.where(r2 < radius**2, (rho - depth) - np.sqrt(np.maximum(rho**2 - r2, 0.0)), 0.0)


def look_at(center, target, up=(0.0, 0.0, 1.0)):
    """OpenCV pose (R_cw, t_cw) of a camera at ``center`` looking at ``target``."""
    center = np.asarray(center, dtype=float)
    z = np.asarray(target, dtype=float) - center
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ center


def homogeneous_pixels(width, height):
    """(H, W, 3) array of [u, v, 1] at every pixel centre."""
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    return np.stack([u, v, np.ones_like(u)], -1)


def pixel_rays(K, R, t, width, height):
    """World origin and unit directions through every pixel centre, and |K^-1 [u, v, 1]|."""
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    cam = np.stack([u, v, np.ones_like(u)], -1).reshape(-1, 3) @ np.linalg.inv(K).T
    norm = np.linalg.norm(cam, axis=1)
    return -R.T @ t, (cam @ R) / norm[:, None], norm


@pytest.fixture(scope="module")
def bumpy():
    xs = np.linspace(-200.0, 200.0, 41)
    X, Y = np.meshgrid(xs, xs)
    z = 15 * np.sin(X / 40) * np.cos(Y / 55) + bowl_heights(X, Y, (30, -20), 50.0, 20.0)
    return grid_mesh(xs, xs, z)


# -- Variant -------------------------------------------------------------------------------------------------


def test_variant_is_vectorised_and_stable():
    v = select_variant()
    assert v.startswith(("llvm_", "cuda_"))
    assert select_variant() == v


def test_old_llvm_falls_back_without_crashing():
    old = "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1"
    if not os.path.exists(old):
        pytest.skip("no libLLVM 15 on this machine to probe with")
    code = ("import mitsuba as mi; from craternav.render import select_variant; v = select_variant(); "
            "print(v); s = mi.load_dict(mi.cornell_box()); mi.render(s, spp=1); print('rendered')")
    env = dict(os.environ, DRJIT_LIBLLVM_PATH=old)
    env.pop("CRATERNAV_MI_VARIANT", None)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["scalar_rgb", "rendered"]
    assert "libLLVM 15" in out.stderr



SCALAR_RENDER = """
import sys, warnings
import mitsuba as mi, numpy as np
from craternav.render import Renderer
d = np.load(sys.argv[1])
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    renderer = Renderer(d["v"], d["f"], width=16, height=12, spp=8, bsdf="lunar_lambert")
out = renderer.render(d["K"], d["R"], d["t"], d["sun"], seed=1)
np.savez(sys.argv[2], radiance=out.radiance, depth=out.depth, normals=out.normals, variant=mi.variant(),
         warnings=[str(w.message) for w in caught])
"""


def test_scalar_variant_renders_what_llvm_renders(tmp_path, bumpy):
    """Without a usable libLLVM the renderer falls back to the scalar variant, says so, and renders the same frame."""
    K = np.array([[14.0, 0, 7.5], [0, 14.0, 5.5], [0, 0, 1]])
    R, t = look_at([40.0, -250.0, 300.0], [0.0, 0.0, 0.0])
    sun = sun_direction(120, 25)
    np.savez(tmp_path / "scene.npz", v=bumpy[0], f=bumpy[1], K=K, R=R, t=t, sun=sun)
    env = dict(os.environ, CRATERNAV_MI_VARIANT="scalar_rgb")
    out = subprocess.run([sys.executable, "-c", SCALAR_RENDER, str(tmp_path / "scene.npz"), str(tmp_path / "out.npz")],
                         env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    scalar = np.load(tmp_path / "out.npz")
    assert str(scalar["variant"]) == "scalar_rgb"
    assert len(scalar["warnings"]) == 1 and "one sample at a time" in str(scalar["warnings"][0])
    llvm = Renderer(*bumpy, width=16, height=12, spp=8, bsdf="lunar_lambert").render(K, R, t, sun, seed=1)
    np.testing.assert_allclose(scalar["depth"], llvm.depth, rtol=1e-5)
    np.testing.assert_allclose(scalar["normals"], llvm.normals, atol=1e-4)
    # Different random streams: the same estimator, so the same image up to its sampling noise.
    lit = llvm.radiance > 0.05 * llvm.radiance.max()
    assert lit.mean() > 0.5
    assert abs(scalar["radiance"][lit].mean() / llvm.radiance[lit].mean() - 1) < 0.02


# -- Geometry ------------------------------------------------------------------------------------------------


def test_sun_direction_convention():
    np.testing.assert_allclose(sun_direction(0, 0), [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(sun_direction(90, 0), [1, 0, 0], atol=1e-15)
    np.testing.assert_allclose(sun_direction(123, 90), [0, 0, 1], atol=1e-15)
    d = sun_direction(200, 30)
    assert np.linalg.norm(d) == pytest.approx(1)
    assert d[2] == pytest.approx(0.5) and d[0] < 0 and d[1] < 0
    with pytest.raises(ValueError, match="elevation_deg"):
        sun_direction(0, 91)


def test_depth_matches_trimesh_ray_cast(bumpy):
    vertices, faces = bumpy
    # fx != fy, off-centre principal point, skew: a general pinhole.
    K = np.array([[47.0, 1.5, 15.2], [0.0, 35.0, 10.7], [0.0, 0.0, 1.0]])
    width, height = 32, 24  # trimesh's ray cast is slow: few rays
    R, t = look_at([-150.0, -260.0, 220.0], [10.0, 20.0, 0.0])
    renderer = Renderer(vertices, faces, width=width, height=height, spp=1, bsdf="lambert")
    result = renderer.render(K, R, t, sun_direction(135, 40))
    origin, dirs, norm = pixel_rays(K, R, t, width, height)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    locations, index_ray, _ = mesh.ray.intersects_location(np.tile(origin, (len(dirs), 1)), dirs,
                                                           multiple_hits=False)
    want = np.full(width * height, np.nan)
    want[index_ray] = np.linalg.norm(locations - origin, axis=1) / norm[index_ray]
    got = result.depth.ravel().astype(float)
    both = np.isfinite(want) & np.isfinite(got)
    assert np.mean(np.isfinite(want) == np.isfinite(got)) > 0.995  # misses differ at most at mesh borders
    assert both.sum() > 0.5 * width * height
    np.testing.assert_allclose(got[both], want[both], rtol=2e-5)
    assert result.depth.dtype == np.float32 and result.depth.shape == (height, width)


def test_surface_points_project_to_their_pixel(bumpy):
    # Back-project each pixel's depth and project it again with K, R, t: the contract's pixel convention
    # (centre of the top-left pixel at (0, 0)) holds exactly.
    vertices, faces = bumpy
    K = np.array([[80.0, 0.0, 20.5], [0.0, 90.0, 14.25], [0.0, 0.0, 1.0]])
    R, t = look_at([120.0, 200.0, 180.0], [0.0, 0.0, 0.0])
    result = Renderer(vertices, faces, width=40, height=30, spp=1).render(K, R, t, sun_direction(0, 30))
    origin, dirs, norm = pixel_rays(K, R, t, 40, 30)
    points = origin + dirs * (result.depth.ravel()[:, None] * norm[:, None])
    proj = (points @ R.T + t) @ K.T
    uv = proj[:, :2] / proj[:, 2:]
    u, v = np.meshgrid(np.arange(40.0), np.arange(30.0))
    ok = np.isfinite(result.depth.ravel())
    np.testing.assert_allclose(uv[ok], np.stack([u.ravel(), v.ravel()], 1)[ok], atol=2e-3)
    # The points lie on the mesh: within float precision of trimesh's closest surface point.
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    _, distance, _ = trimesh.proximity.closest_point(mesh, points[ok])
    assert distance.max() < 0.02


def _circle_conic(K, R, t, center, radius):
    """Image conic of the circle (center, radius) in the plane z = center_z: A = H^-T Q H^-1."""
    H = K @ np.column_stack([R[:, 0], R[:, 1], R @ np.asarray(center, float) + t])
    Hinv = np.linalg.inv(H)
    return Hinv.T @ np.diag([1.0, 1.0, -radius**2]) @ Hinv


def test_bowl_rim_lies_on_projected_ellipse():
    xs = np.arange(-150.0, 150.01, 1.0)
    X, Y = np.meshgrid(xs, xs)
    center, radius = np.array([20.0, -10.0, 0.0]), 60.0
    vertices, faces = grid_mesh(xs, xs, bowl_heights(X, Y, center, radius, 24.0))
    K = np.array([[150.0, 0.0, 63.5], [0.0, 150.0, 63.5], [0.0, 0.0, 1.0]])
    R, t = look_at([-60.0, -120.0, 280.0], [15.0, -5.0, 0.0])
    result = Renderer(vertices, faces, width=128, height=128, spp=1).render(K, R, t, sun_direction(60, 50))
    A = _circle_conic(K, R, t, center, radius)
    # Rendered rim: the boundary between pixels that see into the bowl (below the rim plane) and the rest.
    h = homogeneous_pixels(128, 128)
    z = (((h @ np.linalg.inv(K).T) * result.depth[..., None] - t) @ R)[..., 2]
    inside = z < -0.3
    edge = inside & ~(np.roll(inside, 1, 0) & np.roll(inside, -1, 0) & np.roll(inside, 1, 1) & np.roll(inside, -1, 1))
    vs, us = np.nonzero(edge)
    theta = np.linspace(0, 2 * np.pi, 4000)
    rim = center + radius * np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], 1)
    proj = (rim @ R.T + t) @ K.T
    rim_px = proj[:, :2] / proj[:, 2:]
    dist = np.min(np.hypot(us[:, None] - rim_px[None, :, 0], vs[:, None] - rim_px[None, :, 1]), axis=1)
    assert len(us) > 100
    assert dist.max() < 1.5 and np.median(dist) < 0.8
    # The crater-id mask is the inside of the projected ellipse, up to the pixels the rim passes through.
    mask = crater_id_mask(result.depth, K, R, t, [7], [center], [[0.0, 0.0, 1.0]], [radius])
    in_ellipse = np.einsum("...i,ij,...j->...", h, A, h) < 0
    off = (mask == 7) != in_ellipse
    assert set(np.unique(mask)) == {-1, 7}
    assert off.sum() < 0.02 * in_ellipse.sum()
    vs, us = np.nonzero(off)
    near = np.min(np.hypot(us[:, None] - rim_px[None, :, 0], vs[:, None] - rim_px[None, :, 1]), axis=1)
    assert near.max() < 1.0


def test_crater_id_mask_smallest_crater_wins_and_misses_are_minus_one():
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])
    R, t = look_at([0.0, 0.0, 100.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    depth = np.full((64, 64), 100.0, dtype=np.float32)
    depth[:, :4] = np.nan
    mask = crater_id_mask(depth, K, R, t, [1, 2], [[0, 0, 0], [20, 0, 0]], [[0, 0, 1], [0, 0, 1]], [60.0, 10.0])
    assert mask.dtype == np.int32
    assert np.all(mask[:, :4] == -1)
    # The small crater at x = 20 m (east, to the right: u = 31.5 + 10 px) overprints the large one.
    assert mask[31, 41] == 2 and mask[31, 20] == 1 and mask[31, 58] == 1 and mask[31, 63] == -1
    assert (mask == 2).sum() == pytest.approx(np.pi * 5**2, rel=0.15)


# -- Radiometry -------------------------------------------------------------------------------------------------


def _plane():
    return grid_mesh(np.array([-2000.0, 2000.0]), np.array([-2000.0, 2000.0]), np.zeros((2, 2)))


def _lunar_lambert(mu0, mu, cos_g, albedo=0.12):
    a = np.degrees(np.arccos(np.clip(cos_g, -1, 1)))
    L = 1 - 0.019 * a + 2.42e-4 * a**2 - 1.46e-6 * a**3
    return albedo * (2 * L * mu0 / (mu0 + mu) + (1 - L) * mu0) / np.pi


def _hapke_smooth(mu0, mu, cos_g, w, b, c, B0, h):
    """Hapke's smooth-surface reflectance (theta-bar = 0), Hapke 2002 H function."""
    gam = math.sqrt(1 - w)
    r0 = (1 - gam) / (1 + gam)
    H = lambda x: 1 / (1 - w * x * (r0 + (1 - 2 * r0 * x) / 2 * np.log((1 + x) / x)))  # noqa: E731
    g = np.arccos(np.clip(cos_g, -1, 1))
    P = ((1 + c) / 2 * (1 - b * b) / (1 - 2 * b * cos_g + b * b) ** 1.5
         + (1 - c) / 2 * (1 - b * b) / (1 + 2 * b * cos_g + b * b) ** 1.5)
    return w / (4 * np.pi) * mu0 / (mu0 + mu) * ((1 + B0 / (1 + np.tan(g / 2) / h)) * P + H(mu0) * H(mu) - 1)


HAPKE = dict(w=0.4, b=0.3, c=0.6, theta_bar_deg=0.0, B0=1.2, h=0.08)
LAWS = {
    "lambert": ({"albedo": 0.2}, lambda mu0, mu, cg: np.full_like(mu, 0.2 * mu0 / np.pi)),
    "lunar_lambert": ({}, lambda mu0, mu, cg: _lunar_lambert(mu0, mu, cg)),
    "hapke": (HAPKE, lambda mu0, mu, cg: _hapke_smooth(mu0, mu, cg, **{k: v for k, v in HAPKE.items()
                                                                       if k != "theta_bar_deg"})),
}


@pytest.mark.parametrize("sun_model", ["directional", "disk"])
@pytest.mark.parametrize("law", sorted(LAWS))
def test_flat_plane_radiance_matches_law(law, sun_model):
    params, reflectance = LAWS[law]
    renderer = Renderer(*_plane(), width=32, height=24, spp=16, bsdf=law, bsdf_params=params, sun_model=sun_model)
    # Long focal length: the view direction varies by 0.36 deg across a pixel, little MC noise from it.
    K = np.array([[160.0, 0, 15.5], [0, 160.0, 11.5], [0, 0, 1]])
    R, t = look_at([-300.0, -400.0, 350.0], [0.0, 0.0, 0.0])
    for az, el in [(150.0, 30.0), (250.0, 65.0)]:  # phase angles 56 and 36 deg
        sun = sun_direction(az, el)
        result = renderer.render(K, R, t, sun, irradiance_w_m2=1000.0, seed=3)
        origin, dirs, norm = pixel_rays(K, R, t, 32, 24)
        to_viewer = -dirs
        want = 1000.0 * reflectance(sun[2], to_viewer[:, 2], to_viewer @ sun).reshape(24, 32)
        # Pixel-footprint sampling noise: ~0.1 % RMS per pixel, unbiased over the image.
        np.testing.assert_allclose(result.radiance, want, rtol=5e-3)
        assert abs(np.mean(result.radiance / want) - 1) < 5e-4
        np.testing.assert_allclose(result.normals.reshape(-1, 3), np.tile([0, 0, 1.0], (24 * 32, 1)), atol=1e-6)


def test_radiance_scales_with_irradiance_and_albedo():
    K = np.array([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]])
    R, t = look_at([0.0, -100.0, 300.0], [0.0, 0.0, 0.0])
    sun = sun_direction(30, 40)
    dark = Renderer(*_plane(), width=32, height=32, spp=4, bsdf="lambert", bsdf_params={"albedo": 0.1})
    bright = Renderer(*_plane(), width=32, height=32, spp=4, bsdf="lambert", bsdf_params={"albedo": 0.3})
    a = dark.render(K, R, t, sun, irradiance_w_m2=500.0, seed=1).radiance
    np.testing.assert_allclose(bright.render(K, R, t, sun, irradiance_w_m2=1000.0, seed=1).radiance, 6 * a, rtol=1e-5)


def test_radiance_agrees_with_mitsuba_perspective_sensor(bumpy):
    # An independent camera: Mitsuba's own perspective sensor through mi.render, same scene and Sun.
    vertices, faces = bumpy
    renderer = Renderer(vertices, faces, width=48, height=48, spp=64, bsdf="lunar_lambert", sun_model="directional")
    K = np.array([[60.0, 0, 23.5], [0, 60.0, 23.5], [0, 0, 1]])
    R, t = look_at([-180.0, 90.0, 200.0], [0.0, 0.0, 0.0])
    sun = sun_direction(110, 35)
    ours = renderer.render(K, R, t, sun, seed=5).radiance
    theirs = renderer.bare_render(K, R, t, sun, seed=6)
    assert theirs.shape == ours.shape
    scale = np.mean(ours)
    assert np.mean(np.abs(ours - theirs)) < 0.05 * scale
    assert np.mean(np.abs(ours - theirs[:, ::-1])) > 3 * np.mean(np.abs(ours - theirs))
    assert np.mean(np.abs(ours - theirs[::-1])) > 3 * np.mean(np.abs(ours - theirs))


def test_mitsuba_camera_to_world_looks_along_optical_axis():
    R, t = look_at([1.0, 2.0, 3.0], [4.0, 6.0, 3.0])
    m = mitsuba_camera_to_world(R, t)
    np.testing.assert_allclose(m[:3, 3], [1, 2, 3])
    np.testing.assert_allclose(m[:3, 2], [0.6, 0.8, 0.0], atol=1e-12)


def _cliff_profile(sun_model):
    """Radiance across the shadow that a 100 m cliff edge at x = 0 casts, Sun from the west at 30 deg."""
    xs = np.array([-60.0, 0.0, 0.5, 400.0])
    ys = np.array([-200.0, 200.0])
    z = np.array([[100.0, 100.0, 0.0, 0.0]] * 2)
    # Flat faces: interpolated normals would bend the shading of the long ground faces next to the cliff.
    renderer = Renderer(*grid_mesh(xs, ys, z), width=64, height=16, spp=64, bsdf="lambert", sun_model=sun_model,
                        smooth_normals=False)
    tip = 100.0 / math.tan(math.radians(30.0))
    # Nadir camera above the shadow tip, 0.2 m per pixel along x.
    K = np.array([[300.0, 0, 31.5], [0, 300.0, 7.5], [0, 0, 1]])
    R, t = look_at([tip, 0.0, 60.0], [tip, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    result = renderer.render(K, R, t, sun_direction(270.0, 30.0), seed=11)
    x = tip + (np.arange(64) - 31.5) * 60.0 / 300.0
    return x, result.radiance.mean(axis=0) / result.radiance.max(), tip


def _crossing(x, profile, level):
    k = np.flatnonzero(profile >= level)[0]
    return x[k - 1] + (level - profile[k - 1]) / (profile[k] - profile[k - 1]) * (x[k] - x[k - 1])


def test_sun_disk_casts_penumbra_and_directional_sun_a_hard_shadow():
    # A uniform disk of 0.53 deg behind a straight edge 200 m away, seen on ground lit at 30 deg elevation:
    # the 10-90 % width of the penumbra is 0.69 of the disk's ground width 200 m * 0.00925 / sin 30 = 3.70 m.
    x, disk, tip = _cliff_profile("disk")
    width = _crossing(x, disk, 0.9) - _crossing(x, disk, 0.1)
    assert width == pytest.approx(0.69 * 200 * math.radians(0.53) / 0.5, rel=0.1)
    assert _crossing(x, disk, 0.5) == pytest.approx(tip, abs=0.1)
    x, hard, _ = _cliff_profile("directional")
    assert _crossing(x, hard, 0.9) - _crossing(x, hard, 0.1) < 0.4  # two pixels
    # A quarter of a pixel (0.05 m): the radiance pass keeps the contract's pixel convention too.
    assert _crossing(x, hard, 0.5) == pytest.approx(tip, abs=0.05)


# -- Shadow rays only where a heightfield's vertices disagree -------------------------------------------------------


def test_cell_states_need_the_whole_block_around_a_cell():
    from craternav.render.shadows import DARK, LIT, UNDECIDED, cell_states

    lit = np.ones((9, 8), bool)
    lit[4, 5] = False
    states = cell_states(lit, ~lit)
    undecided = np.zeros((8, 7), bool)
    undecided[2:6, 3:7] = True  # the cells whose 4 x 4 vertex blocks hold vertex (4, 5)
    np.testing.assert_array_equal(states == UNDECIDED, undecided)
    assert np.all(states[~undecided] == LIT)
    assert np.all(cell_states(~lit & False, np.ones_like(lit)) == DARK)
    with pytest.raises(ValueError, match="lit_lo, blocked_hi"):
        cell_states(lit, lit[:, :-1])


def test_heightfield_grid_reads_the_steps_and_refuses_other_meshes(bumpy):
    from craternav.render.shadows import heightfield_grid
    from craternav.terrain import TerrainParams, generate

    tile = generate(TerrainParams(size_px=32, spacing_m=3.0, min_diameter_m=12.0), seed=1)
    vertices, _ = tile.mesh_arrays()
    x0, y0 = tile.origin_m
    assert heightfield_grid(vertices, tile.dem.shape) == pytest.approx((x0, 3.0, y0, -3.0))
    assert heightfield_grid(bumpy[0], (41, 41)) == pytest.approx((-200.0, 10.0, -200.0, 10.0))
    with pytest.raises(ValueError, match="heightfield_shape"):
        heightfield_grid(vertices, (16, 64))  # the right count, not the grid
    with pytest.raises(ValueError, match="heightfield_shape"):
        heightfield_grid(vertices[np.random.default_rng(0).permutation(len(vertices))], tile.dem.shape)
    with pytest.raises(ValueError, match="heightfield_shape"):
        heightfield_grid(vertices, (31, 32))
    with pytest.raises(ValueError, match="heightfield_shape"):
        Renderer(*bumpy, width=8, height=8, spp=1, heightfield_shape=(41, 40))


@pytest.mark.parametrize("sun_model", ["disk", "directional"])
def test_cells_decided_by_vertices_render_the_frame_that_every_shadow_ray_gives(sun_model):
    from craternav.render.shadows import DARK, LIT, UNDECIDED

    xs = np.linspace(-300.0, 300.0, 121)
    X, Y = np.meshgrid(xs, xs)
    z = (6 * np.sin(X / 23) * np.cos(Y / 31) + bowl_heights(X, Y, (40, -30), 90.0, 30.0)
         + bowl_heights(X, Y, (-120, 100), 50.0, 15.0))
    mesh = grid_mesh(xs, xs, z)
    K = np.array([[90.0, 0, 39.5], [0, 90.0, 29.5], [0, 0, 1]])
    R, t = look_at([-60.0, -250.0, 420.0], [0.0, 0.0, 0.0])
    every = Renderer(*mesh, width=80, height=60, spp=8, sun_model=sun_model)
    cells = Renderer(*mesh, width=80, height=60, spp=8, sun_model=sun_model, heightfield_shape=z.shape)
    for azimuth, elevation in [(100.0, 12.0), (250.0, 30.0)]:
        sun = sun_direction(azimuth, elevation)
        reference = every.render(K, R, t, sun, seed=4).radiance
        assert np.mean(reference == 0) > 0.02  # shadows to decide
        # Equal but for the rounding of two kernels and the few samples in shadows too thin to reach a
        # vertex (render.shadows): 2-3 of these 4800 pixels, on 5 m cells under a grazing Sun.
        frame = cells.render(K, R, t, sun, seed=4)
        differ = np.abs(frame.radiance - reference) > 1e-5 * reference.max()
        assert differ.mean() < 1e-3
        m, center = R.T @ np.linalg.inv(K), -R.T @ t
        i0, i1, j0, j1 = cells._view_block(m, center)
        # Every surface point of the frame lies in a cell of the vertex block that was traced.
        depth = frame.depth
        x, y = backproject_depth(depth, K, R, t)[..., :2].reshape(-1, 2)[np.isfinite(depth).ravel()].T
        rows, cols = np.floor((y - xs[0]) / (xs[1] - xs[0])), np.floor((x - xs[0]) / (xs[1] - xs[0]))
        assert rows.min() >= i0 and rows.max() < i1 - 1 and cols.min() >= j0 and cols.max() < j1 - 1
        assert (i1 - i0) * (j1 - j0) < 0.9 * z.size  # and the block is not the whole grid
        counts = np.bincount(cells._cell_states(sun, m, center)[i0:i1 - 1, j0:j1 - 1].ravel(), minlength=3)
        assert counts[LIT] > 2 * counts[UNDECIDED] and counts[DARK] > 0  # most cells decided


# -- Speed: the scene is built once ---------------------------------------------------------------------------------


@pytest.mark.parametrize("heightfield_shape", [None, (41, 41)])
def test_frames_reuse_compiled_kernels(bumpy, heightfield_shape):
    vertices, faces = bumpy
    renderer = Renderer(vertices, faces, width=32, height=32, spp=2, heightfield_shape=heightfield_shape)
    K1 = np.array([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]])
    K2 = np.array([[45.0, 1.0, 14.0], [0, 38.0, 16.0], [0, 0, 1]])
    R1, t1 = look_at([-150.0, -200.0, 250.0], [0.0, 0.0, 0.0])
    R2, t2 = look_at([100.0, -50.0, 300.0], [10.0, 5.0, 0.0])
    first = renderer.render(K1, R1, t1, sun_direction(100, 30), seed=0)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history_clear()
        second = renderer.render(K2, R2, t2, sun_direction(200, 60), irradiance_w_m2=900.0, seed=9)
        with pytest.warns(UserWarning, match="below the horizon"):
            dark = renderer.render(K1, R2, t2, sun_direction(200, -10), seed=2)  # the depth-only kernel
        history = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    compiled = [k for k in history if "cache_hit" in k and not k["cache_hit"]]
    assert [k for k in history if "cache_hit" in k], "no kernels ran"
    assert compiled == []
    assert not np.allclose(first.radiance, second.radiance)
    lit = renderer.render(K1, R2, t2, sun_direction(0, 45))
    np.testing.assert_allclose(dark.depth, lit.depth, rtol=1e-6)  # the depth-only and the frame kernel agree
    assert np.all(dark.radiance == 0)


def test_surface_hit_matches_mitsuba_surface_interaction(bumpy):
    # The renderer's reduced hit record against Mitsuba's own compute_surface_interaction.
    import mitsuba as mi

    from craternav.render.renderer import corner_normals, surface_hit

    vertices, faces = bumpy
    rng = np.random.default_rng(4)
    targets = np.column_stack([rng.uniform(-190, 190, (2000, 2)), np.zeros(2000)])
    origin = np.array([-120.0, 60.0, 250.0])
    dirs = (targets - origin) / np.linalg.norm(targets - origin, axis=1)[:, None]
    for smooth in (True, False):
        scene = Renderer(vertices, faces, width=8, height=8, spp=1, smooth_normals=smooth).scene
        ray = mi.Ray3f(mi.Point3f(*[float(x) for x in origin]), mi.Vector3f(*[mi.Float(dirs[:, k]) for k in range(3)]))
        valid, t, n = surface_hit(scene, ray)
        si = scene.ray_intersect(ray, mi.RayFlags.Minimal | mi.RayFlags.ShadingFrame, True)
        ok = np.asarray(si.is_valid())
        assert ok.mean() > 0.99
        np.testing.assert_array_equal(np.asarray(valid), ok)
        np.testing.assert_allclose(np.asarray(t)[ok], np.asarray(si.t)[ok], rtol=1e-6)
        np.testing.assert_allclose(np.stack([np.asarray(c) for c in n], 1)[ok],
                                   np.stack([np.asarray(c) for c in si.sh_frame.n], 1)[ok], atol=2e-6)
        if smooth:  # the same normals gathered by face index
            n_corners = surface_hit(scene, ray, True, corner_normals(scene.shapes()[0]))[2]
            np.testing.assert_allclose(np.stack([np.asarray(c) for c in n_corners], 1)[ok],
                                       np.stack([np.asarray(c) for c in n], 1)[ok], atol=1e-6)


def test_depth_and_normals_do_not_depend_on_the_seed(bumpy):
    # Depth and normals come from the pixel-centre sample of the radiance kernel, not a jittered one.
    vertices, faces = bumpy
    renderer = Renderer(vertices, faces, width=24, height=20, spp=4)
    K = np.array([[30.0, 0, 11.5], [0, 30.0, 9.5], [0, 0, 1]])
    R, t = look_at([-150.0, -200.0, 250.0], [0.0, 0.0, 0.0])
    a, b = (renderer.render(K, R, t, sun_direction(100, 20), seed=s) for s in (1, 2))
    assert np.isfinite(a.depth).mean() > 0.5
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.normals, b.normals)
    assert np.any(a.radiance != b.radiance)


# -- Bad values --------------------------------------------------------------------------------------------------


def test_bad_scene_values(bumpy):
    vertices, faces = bumpy
    renderer = Renderer(vertices, faces, width=16, height=16, spp=1)
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    sun = sun_direction(0, 45)
    R, t = look_at([0.0, 0.0, -60.0], [0.0, 0.0, -100.0], up=(0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="t_cw: .*under the terrain"):
        renderer.render(K, R, t, sun)
    # Beside the tile and below it, looking up at its underside: no upward ray finds the surface above.
    R, t = look_at([-400.0, 0.0, -80.0], [0.0, 0.0, 0.0], up=(0.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="t_cw: .*under the terrain surface \\(beside the tile"):
        renderer.render(K, R, t, sun)
    R, t = look_at([0.0, 0.0, 100.0], [50.0, 0.0, 300.0])
    with pytest.raises(ValueError, match="no terrain in view"):
        renderer.render(K, R, t, sun)
    R, t = look_at([0.0, 0.0, 300.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="R_cw"):
        renderer.render(K, 2 * R, t, sun)
    with pytest.raises(ValueError, match="K: "):
        renderer.render(np.eye(3) * -1, R, t, sun)
    with pytest.raises(ValueError, match="sun_direction_w"):
        renderer.render(K, R, t, [0, 0, 0])
    with pytest.raises(ValueError, match="irradiance_w_m2"):
        renderer.render(K, R, t, sun, irradiance_w_m2=-5.0)
    with pytest.raises(ValueError, match="bsdf: .*'oren_nayar'"):
        Renderer(vertices, faces, bsdf="oren_nayar")
    with pytest.raises(ValueError, match="sun_model"):
        Renderer(vertices, faces, sun_model="area")
    with pytest.raises(ValueError, match="faces"):
        Renderer(vertices, faces + len(vertices))
    with pytest.raises(ValueError, match="vertices_w"):
        Renderer(vertices[:, :2], faces)


def test_sun_below_horizon_gives_dark_frame_and_warning(bumpy):
    vertices, faces = bumpy
    renderer = Renderer(vertices, faces, width=16, height=16, spp=1)
    K = np.array([[20.0, 0, 7.5], [0, 20.0, 7.5], [0, 0, 1]])
    R, t = look_at([0.0, 0.0, 300.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    with pytest.warns(UserWarning, match="below the horizon"):
        result = renderer.render(K, R, t, sun_direction(90, -5))
    assert np.all(result.radiance == 0) and np.isfinite(result.depth).all()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert renderer.render(K, R, t, sun_direction(90, 5)).radiance.max() > 0


def test_faces_wound_clockwise_still_face_up():
    vertices, faces = _plane()
    renderer = Renderer(vertices, faces[:, ::-1], width=8, height=8, spp=1, bsdf="lambert")
    K = np.array([[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]])
    R, t = look_at([0.0, 0.0, 100.0], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    result = renderer.render(K, R, t, sun_direction(0, 90), irradiance_w_m2=math.pi)
    np.testing.assert_allclose(result.radiance, 0.12, rtol=1e-5)
    np.testing.assert_allclose(result.normals[..., 2], 1.0, atol=1e-6)


def test_the_mesh_holds_the_fixed_order_vertex_normals(bumpy):
    # Mitsuba's own vertex normals are summed by parallel atomic adds: their last bits, and the frames', changed
    # from one build to the next (192,000 of a 2048^2 tile's 4.2 M vertices). The mesh holds ours instead, which
    # are the same angle-weighted normals.
    import mitsuba as mi

    from craternav.render.renderer import vertex_normals

    vertices, faces = bumpy
    ours = vertex_normals(vertices, faces)
    held = np.asarray(mi.traverse(Renderer(vertices, faces, width=8, height=8, spp=1).scene)["terrain.vertex_normals"])
    np.testing.assert_array_equal(held.reshape(-1, 3), ours)
    mesh = mi.Mesh("own", len(vertices), len(faces), mi.Properties(), has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = type(params["vertex_positions"])(vertices.astype(np.float32).ravel())
    params["faces"] = type(params["faces"])(faces.astype(np.uint32).ravel())
    params.update()
    np.testing.assert_allclose(np.asarray(params["vertex_normals"]).reshape(-1, 3), ours, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(ours, axis=1), 1.0, atol=1e-6)


def test_seeded_frames_are_reproducible(bumpy):
    vertices, faces = bumpy
    renderer = Renderer(vertices, faces, width=24, height=24, spp=2, sun_model="disk")
    K = np.array([[30.0, 0, 11.5], [0, 30.0, 11.5], [0, 0, 1]])
    R, t = look_at([-150.0, -200.0, 250.0], [0.0, 0.0, 0.0])
    a, b, c = (renderer.render(K, R, t, sun_direction(100, 20), seed=s).radiance for s in (4, 4, 5))
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)


def test_sun_integrator_agrees_with_stock_direct_integrator_and_directional_emitter(bumpy):
    # Mitsuba's own `direct` integrator lit by its own `directional` emitter, on the same mesh, BSDF and camera:
    # cast shadows, lit sides and radiometric scale must agree with the project's integrator (hard Sun).
    import mitsuba as mi

    vertices, faces = bumpy
    renderer = Renderer(vertices, faces, width=48, height=48, spp=64, bsdf="hapke", sun_model="directional")
    K = np.array([[60.0, 0, 23.5], [0, 60.0, 23.5], [0, 0, 1]])
    R, t = look_at([-180.0, 90.0, 200.0], [0.0, 0.0, 0.0])
    sun = sun_direction(110, 20)  # low Sun: long shadows across the bumps and into the bowl
    ours = renderer.bare_render(K, R, t, sun, irradiance_w_m2=1000.0, seed=2)
    stock = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"}, "terrain": renderer.scene.shapes()[0],
        "sun": {"type": "directional", "direction": (-sun).tolist(), "irradiance": 1000.0},
        "sensor": {"type": "perspective", "fov_axis": "x", "fov": 2 * math.degrees(math.atan(24 / 60.0)),
                   "to_world": mi.ScalarTransform4f(mitsuba_camera_to_world(R, t)),
                   "film": {"type": "hdrfilm", "width": 48, "height": 48, "pixel_format": "luminance",
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 64}},
    })
    theirs = np.asarray(mi.render(stock, seed=3))[..., 0]
    shadowed = theirs < 0.05 * theirs.max()
    assert 0.02 < shadowed.mean() < 0.6  # the scene does have cast shadows
    assert np.mean(np.abs(ours - theirs)) < 0.02 * np.mean(theirs)
    assert abs(np.mean(ours) / np.mean(theirs) - 1) < 0.005


# -- Second-round checks: the crater mask's height limit, hole filling, vertex rays under a wide Sun ----------------


def test_crater_id_mask_takes_points_within_a_radius_of_the_rim_plane_only():
    """crater_id_mask's definition: a surface point belongs to a crater when it lies within r of the axis through the
    rim centre along the normal, and within +-r of the rim plane along it. Seen from nadir and at a grazing 22 deg,
    planes 0.95 r above and below the rim are inside over the disc of radius r, planes 1.5 r away nowhere."""
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 31.5], [0, 0, 1]])
    center, r = np.array([5.0, -3.0, 0.0]), 40.0
    for eye in ([5.0, -3.0, 200.0], [5.0, -203.0, 80.0]):
        R, t = look_at(eye, center, up=(0.0, 1.0, 0.0) if eye[2] == 200.0 else (0.0, 0.0, 1.0))
        for dz, near in [(0.95 * r, True), (-0.95 * r, True), (1.5 * r, False), (-1.5 * r, False)]:
            depth = plane_depth(K, R, t, 64, 64, z_plane=dz)
            mask = crater_id_mask(depth, K, R, t, [3], [center], [[0.0, 0.0, 1.0]], [r])
            points = backproject_depth(depth, K, R, t)
            axial = np.hypot(points[..., 0] - center[0], points[..., 1] - center[1])
            if near:
                clear = np.isfinite(axial) & (np.abs(axial - r) > 1e-6 * r)
                assert (axial <= r).sum() > 50
                np.testing.assert_array_equal((mask == 3)[clear], (axial <= r)[clear])
            else:
                assert np.all(mask == -1), (eye, dz)


def test_fill_holes_traces_isolated_misses_again_at_their_own_pixels(bumpy):
    """`_fill_holes` re-traces isolated misses 1e-3 px away: on a frame that sees terrain everywhere, misses punched
    at (v, u) in a non-square image come back as that pixel's depth and normal, and no other pixel changes."""
    vertices, faces = bumpy
    renderer = Renderer(vertices, faces, width=20, height=12, spp=1)
    K = np.array([[30.0, 0, 9.5], [0, 30.0, 5.5], [0, 0, 1]])
    R, t = look_at([-20.0, -60.0, 250.0], [0.0, 0.0, 0.0])
    full = renderer.render(K, R, t, sun_direction(100, 40))
    assert np.isfinite(full.depth).all()
    depth, normals = full.depth.astype(float), full.normals.astype(float)
    holes = ([3, 7, 9, 0], [10, 2, 15, 19])  # (v, u): row 3, column 10 etc.
    depth[holes], normals[holes] = np.nan, np.nan
    renderer._fill_holes(R.T @ np.linalg.inv(K), -R.T @ t, depth, normals)
    np.testing.assert_allclose(depth, full.depth, rtol=1e-4)
    np.testing.assert_allclose(normals, full.normals, atol=1e-2)


def test_vertex_rays_decide_cells_right_under_a_wide_sun_disk():
    """Under a 16 deg solar disk the penumbrae are many cells wide: a cell is LIT only where its vertices see the
    disk's lowest point, so the frame still equals the one with every shadow ray traced. On a non-square grid
    (columns east, rows north) seen off-centre, every surface point of the frame lies in the traced vertex block."""
    xs, ys = np.linspace(-500.0, 500.0, 101), np.linspace(-300.0, 300.0, 61)
    X, Y = np.meshgrid(xs, ys)
    z = (40 * np.exp(-((X - 100) ** 2 + (Y - 60) ** 2) / (2 * 30.0 ** 2)) + bowl_heights(X, Y, (200, 0), 60.0, 20.0)
         + 3 * np.sin(X / 37) * np.cos(Y / 23))
    mesh = grid_mesh(xs, ys, z)
    K = np.array([[50.0, 0, 23.5], [0, 50.0, 15.5], [0, 0, 1]])
    R, t = look_at([60.0, -180.0, 260.0], [150.0, 30.0, 0.0])
    every = Renderer(*mesh, width=48, height=32, spp=16, sun_angular_diameter_deg=16.0)
    cells = Renderer(*mesh, width=48, height=32, spp=16, sun_angular_diameter_deg=16.0, heightfield_shape=z.shape)
    m, center = R.T @ np.linalg.inv(K), -R.T @ t
    i0, i1, j0, j1 = cells._view_block(m, center)
    for azimuth, elevation in [(250.0, 25.0), (60.0, 18.0)]:
        sun = sun_direction(azimuth, elevation)
        reference = every.render(K, R, t, sun, seed=4).radiance
        frame = cells.render(K, R, t, sun, seed=4)
        assert np.mean(reference == 0) > 0.01
        assert np.mean(np.abs(frame.radiance - reference) > 1e-5 * reference.max()) < 2e-3
    depth = frame.depth
    assert np.isfinite(depth).all()
    x, y = backproject_depth(depth, K, R, t)[..., :2].reshape(-1, 2).T
    rows, cols = np.floor((y - ys[0]) / (ys[1] - ys[0])), np.floor((x - xs[0]) / (xs[1] - xs[0]))
    assert rows.min() >= i0 and rows.max() < i1 - 1 and cols.min() >= j0 and cols.max() < j1 - 1
    assert (i1 - i0) * (j1 - j0) < 0.6 * z.size
