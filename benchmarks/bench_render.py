"""Seconds per 1024 x 1024 frame (16 spp) of the default terrain, and the ratio to a bare mi.render.

Targets on the 2-core machine (LLVM variant): <= 1.5 s per frame, ratio <= 1.15.
Run: .venv/bin/python benchmarks/bench_render.py
"""

from __future__ import annotations

import math
import time

import numpy as np

from craternav.render import Renderer, sun_direction


def default_terrain():
    """The default terrain's mesh from craternav.terrain, or a cratered fractal stand-in."""
    try:
        from craternav.terrain import TerrainParams, generate
        tile = generate(TerrainParams(), seed=0)
        return tile.mesh_arrays(), "craternav.terrain.generate(TerrainParams(), seed=0)"
    except Exception as exc:  # noqa: BLE001 - any failure of the other room: say so and measure on the stand-in
        return stand_in_terrain(1024, 2.0), f"stand-in fractal heightfield 1024^2 (terrain failed: {exc!r})"


def stand_in_terrain(n: int, spacing_m: float):
    """A spectral-synthesis heightfield with parabolic bowls, as (vertices, faces)."""
    rng = np.random.default_rng(0)
    k = np.fft.fftfreq(n)[:, None] ** 2 + np.fft.fftfreq(n)[None, :] ** 2
    spectrum = np.where(k > 0, k, np.inf) ** (-(1 + 0.8) / 2) * np.exp(2j * np.pi * rng.random((n, n)))
    z = np.fft.ifft2(spectrum).real
    z *= 8.0 / z.std()
    x = (np.arange(n) - (n - 1) / 2) * spacing_m
    X, Y = np.meshgrid(x, -x)
    for _ in range(300):
        cx, cy = rng.uniform(x[0], x[-1], 2)
        r = 10 ** rng.uniform(1, 2.3)
        rho2 = ((X - cx) ** 2 + (Y - cy) ** 2) / r**2
        z += np.where(rho2 < 1, 0.2 * r * (rho2 - 1), 0.04 * r * np.exp(-(rho2 - 1) * 4) * (rho2 < 4))
    vertices = np.stack([X.ravel(), Y.ravel(), z.ravel()], 1)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return vertices, faces


def primary_rays_only(renderer, K, R, t, repeats=2):
    """Seconds to intersect the frame's primary rays with the mesh and average a result per pixel."""
    import drjit as dr
    import mitsuba as mi

    n, spp, width = renderer.width * renderer.height * renderer.spp, renderer.spp, renderer.width
    center = -R.T @ t
    m = R.T @ np.linalg.inv(K)
    M = mi.Matrix3f(*[dr.opaque(mi.Float, float(m[r, c])) for r in range(3) for c in range(3)])
    origin = mi.Point3f(*[dr.opaque(mi.Float, float(x)) for x in center])
    sampler = mi.load_dict({"type": "independent"})
    best = math.inf
    for k in range(repeats + 1):
        t0 = time.perf_counter()
        sampler.seed(k, n)
        pixel = dr.arange(mi.UInt32, n) // spp
        u = mi.Float(pixel % width) - 0.5 + sampler.next_1d()
        v = mi.Float(pixel // width) - 0.5 + sampler.next_1d()
        si = renderer.scene.ray_intersect(mi.Ray3f(origin, dr.normalize(M @ mi.Vector3f(u, v, 1.0))),
                                          mi.RayFlags.Minimal | mi.RayFlags.ShadingFrame, True)
        dr.block_sum(si.t, spp).numpy()
        if k > 0:  # the first call compiles
            best = min(best, time.perf_counter() - t0)
    return best


def main():
    (vertices, faces), source = default_terrain()
    size, spp, frames = 1024, 16, 3
    t0 = time.perf_counter()
    renderer = Renderer(vertices, faces, width=size, height=size, spp=spp, bsdf="lunar_lambert", sun_model="disk")
    t_build = time.perf_counter() - t0
    f = size / 2 / math.tan(math.radians(22.5))
    K = np.array([[f, 0, (size - 1) / 2], [0, f, (size - 1) / 2], [0, 0, 1.0]])
    ground = float(np.median(vertices[:, 2]))
    poses = []
    for k in range(frames + 1):
        # Nadir-looking camera at 2000 m, drifting and yawing a little per frame.
        yaw = math.radians(5.0 * k)
        R = np.array([[math.cos(yaw), math.sin(yaw), 0], [math.sin(yaw), -math.cos(yaw), 0], [0, 0, -1.0]])
        center = np.array([20.0 * k, -10.0 * k, ground + 2000.0])
        poses.append((R, -R @ center, sun_direction(100.0 + 10 * k, 25.0)))
    R, t, s = poses[0]
    t0 = time.perf_counter()
    renderer.render(K, R, t, s, seed=0)
    t_first = time.perf_counter() - t0
    times, bare = [], []
    for k, (R, t, s) in enumerate(poses[1:], start=1):
        t0 = time.perf_counter()
        renderer.render(K, R, t, s, seed=k)
        times.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        renderer.bare_render(K, R, t, s, seed=k)
        bare.append(time.perf_counter() - t0)
    per_frame, per_bare = float(np.median(times)), float(np.median(bare))
    floor = primary_rays_only(renderer, K, *poses[1][:2])
    print(f"terrain: {source}; {len(vertices)} vertices, {len(faces)} faces; variant {renderer.variant}")
    print(f"scene build: {t_build:.2f} s; first (compiling) frame: {t_first:.2f} s")
    print(f"render {size}x{size} @ {spp} spp: {per_frame:.2f} s/frame (target <= 1.5 s on LLVM)")
    print(f"bare mi.render of the same scene: {per_bare:.2f} s/frame")
    print(f"ratio render / bare mi.render: {per_frame / per_bare:.3f} (target <= 1.15)")
    print(f"floor: the {size * size * spp / 1e6:.1f} M jittered primary rays alone, no shading or shadow: "
          f"{floor:.2f} s")


if __name__ == "__main__":
    main()
