"""Rendering navigation-camera frames of a terrain mesh with Mitsuba 3.

The scene (mesh, BSDF, integrator) is built once per terrain. Each frame generates its own
pinhole rays from any K and pose, so fx != fy, skew and off-centre principal points are exact,
and hands them to the scene's integrator; camera, Sun and seed enter the kernels as opaque
Dr.Jit variables, so frames after the first reuse the compiled kernels.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass
from functools import cache

import drjit as dr
import mitsuba as mi
import numpy as np

from .bsdfs import make_bsdf_params, register_bsdfs
from .geometry import camera_center, check_intrinsics, check_pose
from .variant import select_variant

#: Mean angular diameter of the Sun at 1 AU.
SUN_ANGULAR_DIAMETER_DEG = 0.53
SOLAR_CONSTANT_W_M2 = 1361.0
SUN_MODELS = ("disk", "directional")
INTEGRATOR_NAME = "craternav_sun"
# The BSDFs need the shading frame only; UV partials would cost time for nothing.
_RAY_FLAGS = mi.RayFlags.Minimal | mi.RayFlags.ShadingFrame


@dataclass(frozen=True)
class RenderResult:
    """One rendered frame.

    Attributes
    ----------
    radiance : (H, W) float32
        Mean radiance over each pixel, W m^-2 sr^-1 (broadband, as the irradiance).
    depth : (H, W) float32
        z-depth (m) along the optical axis at the pixel centre; NaN where no surface.
    normals : (H, W, 3) float32
        Unit shading normal (world) at the pixel centre; NaN where no surface.
    """

    radiance: np.ndarray
    depth: np.ndarray
    normals: np.ndarray


def sun_radiance_scale(irradiance_w_m2: float, half_angle_rad: float) -> float:
    """Factor ``L_sun * Omega`` that turns one uniform cone sample of the Sun into its estimate.

    A disk of uniform radiance L and angular radius a gives irradiance ``E = pi L sin^2 a`` on a
    plane facing it; a uniform sample over its solid angle ``Omega = 2 pi (1 - cos a)`` is
    weighted by ``L Omega = 2 E (1 - cos a) / sin^2 a = 2 E / (1 + cos a)``. a = 0 is the
    directional (delta) Sun, weighted by E.
    """
    return 2.0 * irradiance_w_m2 / (1.0 + math.cos(half_angle_rad))


@cache
def register_integrator(variant: str) -> type:
    """Define and register the Sun-lit direct-illumination integrator for the active variant."""
    if mi.variant() != variant:
        raise ValueError(f"variant: expected the active Mitsuba variant {mi.variant()!r}, got {variant!r}")

    class SunIntegrator(mi.SamplingIntegrator):
        """Direct illumination by the Sun, a uniform disk of half-angle a (a = 0: directional).

        One Sun sample per camera sample, drawn uniformly over the disk's cone, with a shadow
        ray: the Sun is the only light, and its cone is far narrower than any BSDF lobe, so
        light sampling alone is the efficient estimator (no MIS needed). Sun direction, cone
        and scale are opaque Dr.Jit variables set by `set_sun`.

        References
        ----------
        Pharr, Jakob, Humphreys, Physically Based Rendering, 4th ed., sec. 12.3 (sampling a
        distant light's cone) and 13.4 (direct lighting).
        """

        def __init__(self, props):
            mi.SamplingIntegrator.__init__(self, props)
            self.set_sun(np.array([0.0, 0.0, 1.0]), SOLAR_CONSTANT_W_M2, 0.0)

        def set_sun(self, direction_w, irradiance_w_m2: float, half_angle_rad: float):
            d = np.asarray(direction_w, dtype=float)
            self.sun_w = mi.Vector3f(*[dr.opaque(mi.Float, float(x)) for x in d])
            self.cos_cutoff = dr.opaque(mi.Float, math.cos(half_angle_rad))
            self.scale = dr.opaque(mi.Float, sun_radiance_scale(irradiance_w_m2, half_angle_rad))

        def sample(self, scene, sampler, ray, medium=None, active=True):
            si = scene.ray_intersect(ray, _RAY_FLAGS, True, active)
            valid = si.is_valid()
            sun_local = mi.warp.square_to_uniform_cone(sampler.next_2d(), self.cos_cutoff)
            to_sun = mi.Frame3f(self.sun_w).to_world(sun_local)
            wo = si.to_local(to_sun)
            lit = valid & (mi.Frame3f.cos_theta(wo) > 0) & (mi.Frame3f.cos_theta(si.wi) > 0)
            value = si.bsdf(ray).eval(mi.BSDFContext(), si, wo, lit)
            visible = lit & ~scene.ray_test(si.spawn_ray(to_sun), True, lit)
            return dr.select(visible, value * self.scale, 0.0), valid, []

        def aov_names(self):
            return []

        def to_string(self):
            return "SunIntegrator[]"

    mi.register_integrator(INTEGRATOR_NAME, lambda props: SunIntegrator(props))
    return SunIntegrator


def _check_mesh(vertices_w, faces) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(vertices_w, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 3 or not np.all(np.isfinite(v)):
        raise ValueError(f"vertices_w: expected a finite (V, 3) array with V >= 3, got shape {v.shape}")
    f = np.asarray(faces)
    if (f.ndim != 2 or f.shape[1] != 3 or len(f) == 0 or not np.issubdtype(f.dtype, np.integer)
            or f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces: expected an integer (F, 3) array of indices in [0, {len(v)}), "
                         f"got shape {f.shape} dtype {f.dtype}")
    return v, f


def orient_faces_up(vertices_w: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces rewound where needed so that every face normal has z >= 0.

    The BSDFs are one-sided and a terrain is a heightfield seen from above, so a face wound
    clockwise from above would render black; its winding is flipped.
    """
    a, b, c = (vertices_w[faces[:, k]] for k in range(3))
    down = np.cross(b - a, c - a)[:, 2] < 0
    out = faces.copy()
    out[down] = out[down][:, [0, 2, 1]]
    return out


def mitsuba_camera_to_world(R_cw, t_cw) -> np.ndarray:
    """4x4 ``to_world`` of a Mitsuba perspective sensor with the pose (R_cw, t_cw).

    Mitsuba's camera looks along +z with +x to the left and +y up of the image, the
    OpenCV camera has +x right and +y down: the two differ by diag(-1, -1, 1).
    """
    R, t = check_pose(R_cw, t_cw)
    m = np.eye(4)
    m[:3, :3] = R.T @ np.diag([-1.0, -1.0, 1.0])
    m[:3, 3] = camera_center(R, t)
    return m


class Renderer:
    """A terrain loaded into Mitsuba once, rendered from any camera under any Sun.

    Parameters
    ----------
    vertices_w : (V, 3) array
        Mesh vertices in world metres.
    faces : (F, 3) int array
        Triangles (indices into ``vertices_w``); rewound to face up where needed.
    width, height : int
        Image size in pixels.
    spp : int
        Samples per pixel (each with its own Sun sample and shadow ray).
    bsdf : {"lambert", "lunar_lambert", "hapke"}
        Photometric law of the surface.
    bsdf_params : dict, optional
        Parameters of the law (see `LambertParams`, `LunarLambertParams`, `HapkeParams`).
    sun_model : {"disk", "directional"}
        A uniform disk of `sun_angular_diameter_deg` (soft shadows) or a delta light.
    sun_angular_diameter_deg : float
        Angular diameter of the solar disk.
    smooth_normals : bool
        Interpolated vertex normals (True) or flat faces.

    Attributes
    ----------
    scene : mitsuba.Scene
        The loaded scene: mesh ``terrain``, the Sun integrator and a perspective ``sensor`` of the
        same size and spp (used by `bare_render`).
    variant : str
        The Mitsuba variant in use.
    """

    def __init__(self, vertices_w, faces, *, width: int = 1024, height: int = 1024, spp: int = 16,
                 bsdf: str = "lunar_lambert", bsdf_params: dict | None = None,
                 sun_model: str = "disk", sun_angular_diameter_deg: float = SUN_ANGULAR_DIAMETER_DEG,
                 smooth_normals: bool = True):
        for name, value in (("width", width), ("height", height), ("spp", spp)):
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name}: expected a positive integer, got {value!r}")
        if sun_model not in SUN_MODELS:
            raise ValueError(f"sun_model: expected one of {SUN_MODELS}, got {sun_model!r}")
        if not (isinstance(sun_angular_diameter_deg, (int, float)) and 0 < sun_angular_diameter_deg < 30):
            raise ValueError(f"sun_angular_diameter_deg: expected degrees in (0, 30), "
                             f"got {sun_angular_diameter_deg!r}")
        params = make_bsdf_params(bsdf, bsdf_params)
        vertices, faces = _check_mesh(vertices_w, faces)
        self.variant = select_variant()
        if not dr.is_jit_v(mi.Float):
            raise RuntimeError(f"Mitsuba variant {self.variant!r} is not vectorised; craternav.render "
                               "needs a CUDA or LLVM variant (install libllvm19)")
        register_bsdfs(self.variant)
        register_integrator(self.variant)
        self.width, self.height, self.spp = int(width), int(height), int(spp)
        self.bsdf_params = params
        self.sun_model = sun_model
        self.sun_half_angle_rad = (0.0 if sun_model == "directional"
                                   else math.radians(sun_angular_diameter_deg) / 2.0)
        faces = orient_faces_up(vertices, faces)
        self.scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": INTEGRATOR_NAME},
            "sensor": {
                # The seed's 45 deg camera; bare_render sets the field of view of each call.
                "type": "perspective", "fov_axis": "x", "fov": 45.0,
                "film": {"type": "hdrfilm", "width": self.width, "height": self.height,
                         "pixel_format": "luminance", "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": self.spp},
            },
            "terrain": self._build_mesh(vertices, faces, bsdf, dataclasses.asdict(params), smooth_normals),
        })
        self._integrator = self.scene.integrator()
        self._sampler = mi.load_dict({"type": "independent", "sample_count": self.spp})
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float32), np.arange(self.height, dtype=np.float32))
        self._pixel_centres = (mi.Float(u.ravel()), mi.Float(v.ravel()))

    @staticmethod
    def _build_mesh(vertices, faces, bsdf, bsdf_values, smooth_normals):
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": bsdf, **bsdf_values})
        mesh = mi.Mesh("terrain", len(vertices), len(faces), props, has_vertex_normals=smooth_normals)
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float(vertices.astype(np.float32).ravel())
        params["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
        params.update()
        return mesh

    def _pixel_to_world(self, K, R):
        """Opaque 3x3 ``M = R^T K^-1``: the world direction of pixel (u, v) is M [u, v, 1]."""
        m = R.T @ np.linalg.inv(K)
        return mi.Matrix3f(*[dr.opaque(mi.Float, float(m[r, c])) for r in range(3) for c in range(3)])

    def _opaque_point(self, p):
        return mi.Point3f(*[dr.opaque(mi.Float, float(x)) for x in p])

    def _trace_pixels(self, M, origin, u, v):
        """z-depth and shading normal (NaN on a miss) of rays through pixel positions (u, v)."""
        d = M @ mi.Vector3f(u, v, 1.0)
        norm = dr.norm(d)
        si = self.scene.ray_intersect(mi.Ray3f(origin, d / norm), _RAY_FLAGS, True)
        hit = si.is_valid()
        # The ray direction has z = 1 in the camera frame before normalisation (K's last row is
        # [0, 0, 1], R preserves length), so z-depth = distance / |K^-1 [u, v, 1]|.
        depth = dr.select(hit, si.t / norm, dr.nan)
        normal = dr.select(hit, si.sh_frame.n, dr.nan)
        dr.eval(depth, normal)
        return depth.numpy(), np.stack([normal.x.numpy(), normal.y.numpy(), normal.z.numpy()], -1)

    def _surface_pass(self, M, origin):
        """z-depth and normals at pixel centres, and whether the camera is under the surface."""
        depth, normals = self._trace_pixels(M, origin, *self._pixel_centres)
        shape = (self.height, self.width)
        depth, normals = depth.reshape(shape), normals.reshape(shape + (3,))
        # Embree's ray-triangle test is not watertight: a ray exactly through a shared edge (common
        # for grid meshes seen from round-numbered poses) can miss. Isolated misses inside the
        # surface are traced again 1e-3 px away (not along a diagonal, so off the edge), by the same
        # kernel: pixel positions are always an input array.
        miss = np.isnan(depth)
        padded = np.pad(miss, 1, constant_values=False)
        holes = miss & ~padded[:-2, 1:-1] & ~padded[2:, 1:-1] & ~padded[1:-1, :-2] & ~padded[1:-1, 2:]
        if holes.any():
            vs, us = np.nonzero(holes)
            # At least two lanes: Dr.Jit treats a one-element array as a scalar, another kernel.
            pad = np.resize(np.arange(len(us)), max(len(us), 2))
            d2, n2 = self._trace_pixels(M, origin, mi.Float(us[pad] + 1.3e-3), mi.Float(vs[pad] + 0.7e-3))
            depth[vs, us], normals[vs, us] = d2[:len(us)], n2[:len(us)]
        under = self.scene.ray_test(mi.Ray3f(origin, mi.Vector3f(0.0, 0.0, 1.0)), True, True)
        return depth, normals.astype(np.float32), bool(under.numpy()[0])

    def _radiance_pass(self, M, origin, seed):
        n = self.width * self.height * self.spp
        self._sampler.seed(dr.opaque(mi.UInt32, seed), n)
        idx = dr.arange(mi.UInt32, n)
        pixel = idx // self.spp
        # Pixel (u, v) covers [u - 1/2, u + 1/2] x [v - 1/2, v + 1/2] (centre of pixel 0 at 0).
        u = mi.Float(pixel % self.width) - 0.5 + self._sampler.next_1d()
        v = mi.Float(pixel // self.width) - 0.5 + self._sampler.next_1d()
        ray = mi.Ray3f(origin, dr.normalize(M @ mi.Vector3f(u, v, 1.0)))
        value, _, _ = self._integrator.sample(self.scene, self._sampler, ray, None, True)
        image = dr.block_sum(value[0], self.spp) * (1.0 / self.spp)
        return image.numpy().reshape(self.height, self.width)

    def render(self, K, R_cw, t_cw, sun_direction_w, irradiance_w_m2: float = SOLAR_CONSTANT_W_M2,
               seed: int = 0) -> RenderResult:
        """Render one frame.

        Parameters
        ----------
        K : (3, 3)
            Pinhole intrinsics (px); any fx, fy, skew, principal point.
        R_cw, t_cw : (3, 3), (3,)
            Pose, ``x_cam = R_cw @ x_world + t_cw`` (camera x right, y down, z forward).
        sun_direction_w : (3,)
            World vector from the surface towards the Sun (normalised here).
        irradiance_w_m2 : float
            Solar irradiance normal to the beam, W m^-2.
        seed : int
            Seed of the pixel and Sun samples, in [0, 2^32).

        Returns
        -------
        RenderResult

        Raises
        ------
        ValueError
            Bad K or pose, a camera under the surface, no surface in view, a bad Sun direction,
            irradiance or seed. A Sun below the horizon (z <= 0) gives a dark frame and a warning.
        """
        K = check_intrinsics(K)
        R, t = check_pose(R_cw, t_cw)
        sun = np.asarray(sun_direction_w, dtype=float).reshape(-1)
        if sun.shape != (3,) or not np.all(np.isfinite(sun)) or np.linalg.norm(sun) < 1e-12:
            raise ValueError(f"sun_direction_w: expected a finite non-zero 3-vector, "
                             f"got {np.asarray(sun_direction_w).tolist()}")
        sun = sun / np.linalg.norm(sun)
        if not (isinstance(irradiance_w_m2, (int, float, np.floating)) and math.isfinite(irradiance_w_m2)
                and irradiance_w_m2 >= 0):
            raise ValueError(f"irradiance_w_m2: expected a finite number >= 0, got {irradiance_w_m2!r}")
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or not 0 <= seed < 2**32:
            raise ValueError(f"seed: expected an integer in [0, 2^32), got {seed!r}")
        M = self._pixel_to_world(K, R)
        center = camera_center(R, t)
        origin = self._opaque_point(center)
        depth, normals, under = self._surface_pass(M, origin)
        if under:
            raise ValueError(f"t_cw: the camera at world {np.round(center, 3).tolist()} m is under the "
                             "terrain surface")
        if not np.isfinite(depth).any():
            raise ValueError(f"R_cw, t_cw: no terrain in view from world {np.round(center, 3).tolist()} m "
                             f"looking along {np.round(R[2], 4).tolist()} (the camera sees only sky)")
        if sun[2] <= 0:
            warnings.warn(f"sun_direction_w: the Sun is below the horizon (elevation "
                          f"{math.degrees(math.asin(sun[2])):.2f} deg); rendering a dark frame",
                          stacklevel=2)
            radiance = np.zeros((self.height, self.width), dtype=np.float32)
        else:
            self._integrator.set_sun(sun, float(irradiance_w_m2), self.sun_half_angle_rad)
            radiance = self._radiance_pass(M, origin, int(seed))
        return RenderResult(radiance=radiance.astype(np.float32), depth=depth.astype(np.float32),
                            normals=normals)

    def bare_render(self, K, R_cw, t_cw, sun_direction_w, irradiance_w_m2: float = SOLAR_CONSTANT_W_M2,
                    seed: int = 0) -> np.ndarray:
        """``mi.render`` of the loaded scene through its Mitsuba perspective sensor.

        The baseline that `render` is measured against, and an independent check of its camera.
        Mitsuba's sensor has square pixels, so K must have fx = fy, no skew and the principal
        point at the image centre ``((W - 1) / 2, (H - 1) / 2)``.

        Returns
        -------
        numpy.ndarray
            (H, W) float32 radiance.
        """
        K = check_intrinsics(K)
        centred = np.allclose(K[:2, 2], [(self.width - 1) / 2.0, (self.height - 1) / 2.0])
        if not (np.isclose(K[0, 0], K[1, 1]) and K[0, 1] == 0 and centred):
            raise ValueError(f"K: expected fx = fy, no skew and a centred principal point for Mitsuba's "
                             f"perspective sensor, got {K.tolist()}")
        sensor_params = mi.traverse(self.scene.sensors()[0])
        sensor_params["to_world"] = mi.ScalarTransform4f(mitsuba_camera_to_world(R_cw, t_cw))
        sensor_params["x_fov"] = 2.0 * math.degrees(math.atan(self.width / 2.0 / K[0, 0]))
        sensor_params.update()
        sun = np.asarray(sun_direction_w, dtype=float)
        self._integrator.set_sun(sun / np.linalg.norm(sun), float(irradiance_w_m2), self.sun_half_angle_rad)
        image = mi.render(self.scene, spp=self.spp, seed=seed)
        return np.asarray(image)[..., 0]


