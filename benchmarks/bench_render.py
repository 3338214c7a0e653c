"""Seconds per 1024 x 1024 frame (16 spp) of the default terrain, and the ratio to a bare mi.render.

The renderer is given the terrain's grid (``heightfield_shape``), as `craternav run` gives it, so that
shadow rays are traced only where the vertices' rays leave a cell undecided; the same frames with every
shadow ray traced are timed beside it, with the count of pixels in which the two differ.

Targets on the 2-core machine (LLVM variant): <= 1.5 s per frame, ratio <= 1.15. Wall and CPU time
(all threads) are printed with the load average: the machine is shared, and CPU time is the steadier
figure; on an idle 2-core machine the wall time is about half the CPU time. Also printed: stock
Mitsuba's `direct` integrator on the same mesh and view, and the floor that the rays alone set.
Run: .venv/bin/python benchmarks/bench_render.py
"""

from __future__ import annotations

import math
import os
import time

import numpy as np

from craternav.render import Renderer, sun_direction


def default_terrain():
    """The default terrain's mesh and grid shape from craternav.terrain, or a cratered fractal stand-in."""
    try:
        from craternav.terrain import TerrainParams, generate
        tile = generate(TerrainParams(), seed=0)
        return tile.mesh_arrays(), tile.dem.shape, "craternav.terrain.generate(TerrainParams(), seed=0)"
    except Exception as exc:  # noqa: BLE001 - any failure of the other room: say so and measure on the stand-in
        return (stand_in_terrain(1024, 2.0), (1024, 1024),
                f"stand-in fractal heightfield 1024^2 (terrain failed: {exc!r})")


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


def timed(fn, repeats):
    """Median wall and CPU seconds (all threads of the process) of ``repeats`` calls after a first one.

    Wall time on a shared 2-core machine depends on the other processes; CPU time much less so.
    Every callable here ends in a host copy or ``dr.sync_thread``, so the kernels have run.
    """
    fn(0)  # the first call compiles (or loads the kernel cache)
    wall, cpu = [], []
    for k in range(1, repeats + 1):
        t0, c0 = time.perf_counter(), time.process_time()
        fn(k)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return float(np.median(wall)), float(np.median(cpu))


def ray_floors(renderer, K, R, t, sun, repeats=2):
    """(wall, cpu) of the frame's jittered primary rays alone, and of those plus one shadow ray each."""
    import drjit as dr
    import mitsuba as mi

    n, spp, width = renderer.width * renderer.height * renderer.spp, renderer.spp, renderer.width
    m = R.T @ np.linalg.inv(K)
    M = mi.Matrix3f(*[dr.opaque(mi.Float, float(m[r, c])) for r in range(3) for c in range(3)])
    origin = mi.Point3f(*[dr.opaque(mi.Float, float(x)) for x in -R.T @ t])
    to_sun = mi.Vector3f(*[dr.opaque(mi.Float, float(x)) for x in sun])
    sampler = mi.load_dict({"type": "independent"})

    def trace(k, shadow):
        sampler.seed(k, n)
        pixel = dr.arange(mi.UInt32, n) // spp
        u = mi.Float(pixel % width) - 0.5 + sampler.next_1d()
        v = mi.Float(pixel // width) - 0.5 + sampler.next_1d()
        ray = mi.Ray3f(origin, dr.normalize(M @ mi.Vector3f(u, v, 1.0)))
        hit = renderer.scene.ray_intersect_preliminary(ray, True)
        value = hit.t
        if shadow:
            p = ray(hit.t)
            blocked = renderer.scene.ray_test(mi.Ray3f(p + 0.1 * to_sun, to_sun), True, hit.is_valid())
            value = dr.select(blocked, 0.0, value)
        dr.block_sum(value, spp).numpy()

    return (timed(lambda k: trace(k, False), repeats), timed(lambda k: trace(k, True), repeats))


def stock_direct(vertices, faces, K, R, t, sun, size, spp, repeats=2):
    """(wall, cpu) of stock Mitsuba: `direct` integrator, `directional` emitter, `diffuse` BSDF, same mesh and view."""
    import drjit as dr
    import mitsuba as mi

    from craternav.render import mitsuba_camera_to_world, orient_faces_up

    props = mi.Properties()
    props["bsdf"] = mi.load_dict({"type": "diffuse"})
    mesh = mi.Mesh("terrain", len(vertices), len(faces), props, has_vertex_normals=True)
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    up = orient_faces_up(np.asarray(vertices, float), np.asarray(faces))
    params["faces"] = mi.UInt32(up.astype(np.uint32).ravel())
    params.update()
    scene = mi.load_dict({
        "type": "scene", "integrator": {"type": "direct"}, "terrain": mesh,
        "sun": {"type": "directional", "direction": (-np.asarray(sun)).tolist(), "irradiance": 1361.0},
        "sensor": {"type": "perspective", "fov_axis": "x", "fov": 2 * math.degrees(math.atan(size / 2 / K[0, 0])),
                   "to_world": mi.ScalarTransform4f(mitsuba_camera_to_world(R, t)),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "pixel_format": "luminance",
                            "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": spp}},
    })

    def frame(k):
        image = mi.render(scene, seed=k)  # returns before the kernels have run: evaluate and wait
        dr.eval(image)
        dr.sync_thread()

    return timed(frame, repeats)


def main():
    import drjit as dr
    import mitsuba as mi

    (vertices, faces), shape, source = default_terrain()
    size, spp, frames = 1024, 16, 3
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    renderer = Renderer(vertices, faces, width=size, height=size, spp=spp, bsdf="lunar_lambert", sun_model="disk",
                        heightfield_shape=shape)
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
    ours = timed(lambda k: renderer.render(K, *poses[k], seed=k), frames)
    bare = timed(lambda k: renderer.bare_render(K, *poses[k], seed=k), frames)
    every = Renderer(vertices, faces, width=size, height=size, spp=spp, bsdf="lunar_lambert", sun_model="disk")
    every.render(K, *poses[0], seed=0)
    traced = timed(lambda k: every.render(K, *poses[k], seed=k), frames)
    sample = [r.render(K, *poses[1], seed=1).radiance for r in (renderer, every)]
    differ = int(np.sum(np.abs(sample[0] - sample[1]) > 1e-5 * sample[1].max()))
    primary, primary_shadow = ray_floors(renderer, K, *poses[1])
    stock = stock_direct(vertices, faces, K, *poses[1], size, spp)
    load_after = os.getloadavg()
    print(f"terrain: {source}; {len(vertices)} vertices, {len(faces)} faces")
    print(f"variant {renderer.variant}; Embree {'on' if mi.MI_ENABLE_EMBREE else 'off'}; "
          f"{dr.thread_count()} Dr.Jit threads on {os.cpu_count()} CPUs; "
          f"load average {load_before[0]:.1f} before, {load_after[0]:.1f} after")
    print(f"scene build: {t_build:.2f} s; first (compiling) frame: {t_first:.2f} s")
    print(f"render {size}x{size} @ {spp} spp: {ours[0]:.3f} s/frame wall (target <= 1.5 s on LLVM), "
          f"{ours[1]:.2f} s CPU")
    print(f"the same with every sample's shadow ray traced (no heightfield_shape): {traced[0]:.2f} s/frame wall, "
          f"{traced[1]:.2f} s CPU; pixels that differ by more than 1e-5 of the peak: {differ} of {size * size}")
    print(f"bare mi.render of the same scene: {bare[0]:.2f} s/frame wall, {bare[1]:.2f} s CPU")
    print(f"ratio render / bare mi.render: {ours[0] / bare[0]:.3f} wall, {ours[1] / bare[1]:.3f} CPU (target <= 1.15)")
    print(f"stock Mitsuba (direct integrator, directional emitter, diffuse BSDF, same mesh and view): "
          f"{stock[0]:.2f} s/frame wall, {stock[1]:.2f} s CPU")
    print(f"floor: the {size * size * spp / 1e6:.1f} M jittered primary rays alone: {primary[0]:.2f} s wall, "
          f"{primary[1]:.2f} s CPU; with one shadow ray each: {primary_shadow[0]:.2f} s wall, "
          f"{primary_shadow[1]:.2f} s CPU")


if __name__ == "__main__":
    main()
