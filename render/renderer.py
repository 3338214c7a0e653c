"""Rendering navigation-camera frames of a terrain mesh with Mitsuba 3.

The scene (mesh, BSDF, integrator) is built once per terrain. Each frame generates its own
pinhole rays from any K and pose, so fx != fy, skew and off-centre principal points are exact,
and hands them to the scene's integrator; camera, Sun and seed enter the kernels as opaque
Dr.Jit variables, so frames after the first reuse the compiled kernels.

Where a frame's time goes (1024 x 1024 at 16 spp, default terrain, LLVM on 2 cores): nearly all of it
in Embree. Tracing every sample's shadow ray, ~55 % goes to the primary rays and ~30 % to the shadow
rays; shading is a few per cent. Hence one kernel per frame that traces, shades and records the depth
and normal at the pixel centres (`Renderer._frame_pass`), a hit record with only what the Sun
integrator reads (`surface_hit`) instead of Mitsuba's full surface interaction (~8 % of the frame),
and, on a heightfield, shadow rays and Sun-disk samples only in the cells that the vertices' own rays
leave undecided (`render.shadows`: 1.42 s a frame instead of 1.94 s, ~6 % of it on the vertices' rays).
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
from .shadows import LIT, UNDECIDED, cell_states, heightfield_grid
from .variant import select_variant

#: Mean angular diameter of the Sun at 1 AU.
SUN_ANGULAR_DIAMETER_DEG = 0.53
SOLAR_CONSTANT_W_M2 = 1361.0
SUN_MODELS = ("disk", "directional")
INTEGRATOR_NAME = "craternav_sun"


@dataclass(frozen=True)
class RenderResult:
    """One rendered frame.

    Attributes
    ----------
    radiance : (H, W) float32
        Radiance of each pixel, W m^-2 sr^-1 (broadband, as the irradiance): the mean of its spp
        samples, one through the pixel centre and the others uniform over the pixel.
    depth : (H, W) float32
        z-depth (m) along the optical axis at the pixel centre; NaN where no surface.
    normals : (H, W, 3) float32
        Unit shading normal (world) at the pixel centre; NaN where no surface.
    """

    radiance: np.ndarray
    depth: np.ndarray
    normals: np.ndarray


def vertex_normals(vertices, faces) -> np.ndarray:
    """Unit vertex normals (V, 3) float32 of a triangle mesh: the mean of the adjacent faces' normals, each
    weighted by the face's angle at the vertex [1]_, as Mitsuba computes them, but summed in a fixed order.

    References
    ----------
    .. [1] G. Thuermer, C. A. Wuethrich, "Computing vertex normals from polygonal facets", Journal of
           Graphics Tools 3(1):43-46, 1998.
    """
    v = np.asarray(vertices, dtype=np.float32)
    f = np.asarray(faces, dtype=np.int64)
    p0, p1, p2 = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # The edges leaving each corner k towards k + 1; the angle at k lies between edge k and -edge k-1.
    edges = [p1 - p0, p2 - p1, p0 - p2]
    a, b = edges[0], -edges[2]
    # The cross product by components: np.cross takes several times longer on millions of faces.
    n = np.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                  a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], axis=1)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)  # a degenerate face adds nothing
    units = []
    for e in edges:
        norm = np.linalg.norm(e, axis=1, keepdims=True)
        units.append(np.divide(e, norm, out=np.zeros_like(e), where=norm > 0))
    out = np.zeros((len(v), 3))
    for k in range(3):
        cos = -np.einsum("ij,ij->i", units[k], units[k - 1])
        weighted = n * np.arccos(np.clip(cos, -1.0, 1.0))[:, None]
        for c in range(3):
            out[:, c] += np.bincount(f[:, k], weights=weighted[:, c], minlength=len(v))
    length = np.linalg.norm(out, axis=1, keepdims=True)
    return np.divide(out, length, out=np.tile([1.0, 0.0, 0.0], (len(v), 1)), where=length > 0).astype(np.float32)


def corner_normals(mesh):
    """The vertex normals at each face's three corners, as 9 flat arrays (x, y, z of corner 0, then 1, 2).

    With them `surface_hit` gathers a hit's normals by its face index alone: ~3 % of a frame less
    than looking up the face's vertex indices first (on JIT variants; 36 bytes per face).
    """
    params = mi.traverse(mesh)
    normals = np.asarray(params["vertex_normals"]).reshape(-1, 3)
    faces = np.asarray(params["faces"]).reshape(-1, 3)
    return tuple(mi.Float(np.ascontiguousarray(normals[faces[:, k], c])) for k in range(3) for c in range(3))


def spawn_offset(p):
    """Distance (m) that rays leaving surface points ``p`` start off the surface: Mitsuba's ``spawn_ray`` offset,
    relative to the points' magnitude so that float rounding cannot put the origin behind the surface."""
    return (1.0 + dr.max(dr.abs(p))) * mi.math.RayEpsilon


def surface_hit(scene, ray, active=True, corners=None):
    """Where rays meet the scene's terrain mesh: validity, distance and unit shading normal.

    Embree's preliminary intersection plus the normal interpolated from the hit triangle's vertex
    normals (or its face normal on a flat-shaded mesh), i.e. the part of Mitsuba's
    ``compute_surface_interaction`` that the Sun integrator and the depth and normal images use;
    the rest (UVs, partials, instance transforms) would cost ~8 % of a frame for nothing.

    Parameters
    ----------
    scene : mitsuba.Scene
        A scene whose only shape is a triangle mesh.
    ray : mitsuba.Ray3f
        Rays with unit directions.
    active : bool or mitsuba.Bool
        Lanes to trace.
    corners : tuple of 9 mitsuba.Float, optional
        `corner_normals` of the mesh, where it has vertex normals: the same normals, gathered faster.

    Returns
    -------
    (valid, t, n) : Bool, Float, Vector3f
        Hit mask, distance along the ray and shading normal (meaningless where not valid).
    """
    shapes = scene.shapes()
    if len(shapes) != 1 or not isinstance(shapes[0], mi.Mesh):
        raise ValueError(f"scene: expected exactly one triangle mesh, got {[type(x).__name__ for x in shapes]}")
    mesh = shapes[0]
    pi = scene.ray_intersect_preliminary(ray, True, active)
    valid = pi.is_valid()
    if mesh.has_vertex_normals():
        if corners is None:
            face = mesh.face_indices(pi.prim_index, valid)
            n0, n1, n2 = (mesh.vertex_normal(face[k], valid) for k in range(3))
        else:
            g = [dr.gather(mi.Float, c, pi.prim_index, valid) for c in corners]
            n0, n1, n2 = (mi.Vector3f(*g[3 * k:3 * k + 3]) for k in range(3))
        # Mitsuba's barycentric convention: p = (1 - b1 - b2) p0 + b1 p1 + b2 p2.
        b1, b2 = pi.prim_uv.x, pi.prim_uv.y
        n = dr.normalize(n0 * (1.0 - b1 - b2) + n1 * b1 + n2 * b2)
    else:
        n = mesh.face_normal(pi.prim_index, valid)
    return valid, pi.t, n


@cache
def register_integrator(variant: str) -> type:
    """Define and register the Sun-lit direct-illumination integrator for the active variant."""
    if mi.variant() != variant:
        raise ValueError(f"variant: expected the active Mitsuba variant {mi.variant()!r}, got {variant!r}")

    class SunIntegrator(mi.SamplingIntegrator):
        """Direct illumination by the Sun, a uniform disk of half-angle a (a = 0: directional).

        The Sun is the only light and its cone is far narrower than any BSDF lobe: each camera
        sample evaluates the BSDF towards the disk's centre and samples its visibility with one
        shadow ray to a uniform point of the cone (`radiance`); no MIS is needed. Sun direction,
        cone and irradiance are opaque Dr.Jit variables set by `set_sun`. On a heightfield,
        `set_cells` limits the shadow rays to the cells that the vertices' own rays leave undecided.

        References
        ----------
        Pharr, Jakob, Humphreys, Physically Based Rendering, 4th ed., sec. 12.3 (sampling a
        distant light's cone) and 13.4 (direct lighting).
        """

        def __init__(self, props):
            mi.SamplingIntegrator.__init__(self, props)
            self.set_sun(np.array([0.0, 0.0, 1.0]), SOLAR_CONSTANT_W_M2, 0.0)
            self.cells = None
            self.corners = None  # the mesh's `corner_normals`, set by the Renderer

        def set_cells(self, states, grid):
            """Trace shadow rays only in the `UNDECIDED` cells of a heightfield (see `render.shadows`).

            ``states`` is the (H - 1, W - 1) array of `render.shadows.cell_states`, ``grid`` the
            ``(x0, dx, y0, dy)`` of `heightfield_grid`.
            """
            self.cells = mi.UInt32(np.ascontiguousarray(states, dtype=np.uint32).ravel())
            self.cell_grid = tuple(float(g) for g in grid) + tuple(int(n) for n in states.shape)

        def set_sun(self, direction_w, irradiance_w_m2: float, half_angle_rad: float):
            d = np.asarray(direction_w, dtype=float)
            self.sun_w = mi.Vector3f(*[dr.opaque(mi.Float, float(x)) for x in d])
            self.cos_cutoff = dr.opaque(mi.Float, math.cos(half_angle_rad))
            # The disk's irradiance: the BSDF is evaluated at its centre (`radiance`).
            self.scale = dr.opaque(mi.Float, float(irradiance_w_m2))

        def sample(self, scene, sampler, ray, medium=None, active=True):
            valid, t, n = surface_hit(scene, ray, active, self.corners)
            return self.radiance(scene, sampler, ray, t, n, valid), valid, []

        def radiance(self, scene, sampler, ray, t, n, active):
            """Sun-lit radiance leaving the hits (t, n) of ``ray`` towards its origin; 0 where not active.

            The disk is a fraction of a degree across, so the BSDF and cosine are evaluated at its
            centre, times its irradiance (the midpoint rule: first-order terms cancel over the symmetric
            disk, leaving a relative error of order a^2 / 8, ~3e-6 for the Sun) and only its visibility is
            sampled, by one shadow ray to a uniform point of the disk per lane. Where the vertices' rays
            decided a cell (`set_cells`), its lanes skip the disk sample and the ray: only the packets
            along shadows' edges draw them. The BSDF is the mesh's, called directly (one surface, so no
            virtual call).
            """
            frame = mi.Frame3f(n)
            si = dr.zeros(mi.SurfaceInteraction3f)
            si.sh_frame, si.wi = frame, frame.to_local(-ray.d)
            wo = frame.to_local(self.sun_w)
            lit = active & (mi.Frame3f.cos_theta(wo) > 0) & (mi.Frame3f.cos_theta(si.wi) > 0)
            value = scene.shapes()[0].bsdf().eval(mi.BSDFContext(), si, wo, lit)
            # Drawn for every lane in either mode, so that the sampler's sequence, and the frame, is the same.
            u = sampler.next_2d()
            # Along the shading normal, which is on the lit side of the triangle's plane wherever the
            # two normals are less than 90 deg apart.
            p = ray(t)
            origin = p + n * spawn_offset(p)

            def blocked(origin, u, traced=True):
                to_sun = mi.Frame3f(self.sun_w).to_world(mi.warp.square_to_uniform_cone(u, self.cos_cutoff))
                # coherent=True: the lanes of an 8-ray packet are samples of one pixel, nearly the
                # same shadow ray; Embree's coherent mode makes them ~30 % cheaper than incoherent.
                return scene.ray_test(mi.Ray3f(origin, to_sun), True, traced)

            if self.cells is None:
                visible = lit & ~blocked(origin, u, lit)
            else:
                x0, dx, y0, dy, rows, cols = self.cell_grid
                i = dr.clip(mi.Int32(dr.floor((p.y - y0) / dy)), 0, rows - 1)
                j = dr.clip(mi.Int32(dr.floor((p.x - x0) / dx)), 0, cols - 1)
                state = dr.gather(mi.UInt32, self.cells, mi.UInt32(i * cols + j), lit)
                trace = lit & (state == UNDECIDED)
                # A symbolic branch rather than a mask: packets with no lane to trace skip the disk sample
                # and Embree (~5 % of a frame).
                hidden = dr.if_stmt((origin, u), trace, blocked, lambda origin, u: mi.Bool(False), mode="symbolic")
                visible = lit & ((state == LIT) | (trace & ~hidden))
            return dr.select(visible, value * self.scale, 0.0)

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


def _sees_underside(m: np.ndarray, normals: np.ndarray, step: int = 8) -> bool:
    """Whether most of the surface in view, on a grid of every ``step``-th pixel, faces away from the camera: its
    (upward) normals along the pixel rays ``m @ (u, v, 1)``. The camera is then below the surface, beside the tile
    where the upward ray that finds it under the tile meets nothing."""
    v, u = np.mgrid[0:normals.shape[0]:step, 0:normals.shape[1]:step]
    rays = np.stack([u, v, np.ones_like(u)], axis=-1).astype(float) @ m.T
    facing = np.einsum("ijk,ijk->ij", rays, normals[::step, ::step])
    hit = np.isfinite(facing)
    return bool(hit.any() and np.mean(facing[hit] > 0) > 0.5)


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
        Samples per pixel (each with its own Sun-disk sample and shadow ray where a cell needs them).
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
    heightfield_shape : (int, int), optional
        ``(H, W)`` where the vertices are a row-major H x W heightfield grid (as `craternav.terrain` writes
        them): each frame then traces one shadow ray per vertex in view, and a sample's own shadow ray
        only in the cells whose vertices disagree (`render.shadows`), which takes a quarter off a frame.

    Attributes
    ----------
    scene : mitsuba.Scene
        The loaded scene: mesh ``terrain``, the Sun integrator and a perspective ``sensor`` of the
        same size and spp (used by `bare_render`).
    variant : str
        The Mitsuba variant in use.
    shadow_cells : bool
        Whether shadow rays are traced only in the cells that the vertices leave undecided (a
        `heightfield_shape` on a JIT variant) rather than for every sample.
    """

    def __init__(self, vertices_w, faces, *, width: int = 1024, height: int = 1024, spp: int = 16,
                 bsdf: str = "lunar_lambert", bsdf_params: dict | None = None,
                 sun_model: str = "disk", sun_angular_diameter_deg: float = SUN_ANGULAR_DIAMETER_DEG,
                 smooth_normals: bool = True, heightfield_shape: tuple[int, int] | None = None):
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
        self._vectorised = dr.is_jit_v(mi.Float)
        if not self._vectorised:
            warnings.warn(f"Mitsuba variant {self.variant!r} traces one sample at a time from Python (~150 us "
                          f"each: {width * height * spp * 1.5e-4 / 60:.1f} min per {width} x {height} frame at "
                          f"{spp} spp); install libllvm19 for the LLVM variant", stacklevel=2)
        register_bsdfs(self.variant)
        register_integrator(self.variant)
        self.width, self.height, self.spp = int(width), int(height), int(spp)
        self.bsdf_params = params
        self.sun_model = sun_model
        self.sun_half_angle_rad = (0.0 if sun_model == "directional"
                                   else math.radians(sun_angular_diameter_deg) / 2.0)
        self._grid = None if heightfield_shape is None else heightfield_grid(vertices, heightfield_shape)
        if not self._vectorised:
            self._grid = None  # one sample at a time from Python: the vertices' rays would not pay
        self.shadow_cells = self._grid is not None
        if self._grid is not None:
            self._grid_shape = tuple(int(n) for n in heightfield_shape)
            self._z_range = (float(vertices[:, 2].min()), float(vertices[:, 2].max()))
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
        if self._vectorised and smooth_normals:
            self._integrator.corners = corner_normals(self.scene.shapes()[0])
        self._sampler = mi.load_dict({"type": "independent", "sample_count": self.spp})
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float32), np.arange(self.height, dtype=np.float32))
        self._pixel_centres = (u.ravel(), v.ravel())
        # Compile the kernel that traces holes again now, not in whichever frame first has one.
        self._trace_pixels(np.eye(3), np.zeros(3), np.array([0.0, 1.0]), np.array([0.0, 0.0]))

    @staticmethod
    def _build_mesh(vertices, faces, bsdf, bsdf_values, smooth_normals):
        props = mi.Properties()
        props["bsdf"] = mi.load_dict({"type": bsdf, **bsdf_values})
        mesh = mi.Mesh("terrain", len(vertices), len(faces), props, has_vertex_normals=smooth_normals)
        params = mi.traverse(mesh)
        # The buffers' own types: mi.Float / mi.UInt32 on JIT variants, dynamic arrays on scalar ones.
        params["vertex_positions"] = type(params["vertex_positions"])(vertices.astype(np.float32).ravel())
        params["faces"] = type(params["faces"])(faces.astype(np.uint32).ravel())
        if smooth_normals:
            # Given with the positions, they are kept: Mitsuba's own are summed by parallel atomic adds, whose
            # order, and so the normals' last bits and the frames', changed from one build to the next.
            params["vertex_normals"] = type(params["vertex_normals"])(vertex_normals(vertices, faces).ravel())
        params.update()
        return mesh

    @staticmethod
    def _opaque(m, center):
        """``M = R^T K^-1`` (the world direction of pixel (u, v) is M [u, v, 1]) and the camera centre as
        opaque Dr.Jit values, so that a new pose does not recompile the kernels (plain on scalar variants)."""
        M = mi.Matrix3f(*[dr.opaque(mi.Float, float(m[r, c])) for r in range(3) for c in range(3)])
        return M, mi.Point3f(*[dr.opaque(mi.Float, float(x)) for x in center])

    def _trace_pixels(self, m, center, u, v):
        """z-depth and shading normal (NaN on a miss) of rays through pixel positions (u, v) (arrays)."""
        if not self._vectorised:
            return self._scalar_samples(m, center, u, v, spp=1)[1:]
        M, origin = self._opaque(m, center)
        d = M @ mi.Vector3f(mi.Float(u), mi.Float(v), 1.0)
        norm = dr.norm(d)
        valid, t, n = surface_hit(self.scene, mi.Ray3f(origin, d / norm), True, self._integrator.corners)
        # The ray direction has z = 1 in the camera frame before normalisation (K's last row is
        # [0, 0, 1], R preserves length), so z-depth = distance / |K^-1 [u, v, 1]|.
        depth = dr.select(valid, t / norm, dr.nan)
        normal = dr.select(valid, n, dr.nan)
        dr.eval(depth, normal)
        return depth.numpy(), np.stack([normal.x.numpy(), normal.y.numpy(), normal.z.numpy()], -1)

    def _scalar_samples(self, m, center, u, v, spp, seed=None):
        """Radiance (None without ``seed``), z-depth and normals at pixel positions (u, v), one sample at a time.

        The scalar variant's path, the same estimator as `_frame_pass` (sample 0 through the
        position, the others uniform over the pixel) and the same integrator code on scalar values.
        """
        n = len(u)
        radiance, depth, normals = np.zeros(n), np.full(n, np.nan), np.full((n, 3), np.nan)
        if seed is not None:
            self._sampler.seed(seed, 1)
        origin = self._opaque(m, center)[1]
        for i in range(n):
            total = 0.0
            for s in range(spp):
                jitter = np.array(self._sampler.next_2d()) - 0.5 if s else np.zeros(2)
                d = m @ np.array([u[i] + jitter[0], v[i] + jitter[1], 1.0])
                norm = float(np.linalg.norm(d))
                ray = mi.Ray3f(origin, mi.Vector3f(*(d / norm)))
                valid, t, normal = surface_hit(self.scene, ray)
                if not valid:
                    continue
                if s == 0:
                    depth[i], normals[i] = t / norm, np.array(normal)
                if seed is not None:
                    # Monochrome in effect: the BSDFs return equal channels on RGB variants.
                    total += np.ravel(self._integrator.radiance(self.scene, self._sampler, ray, t, normal, valid))[0]
            radiance[i] = total / spp
        return (radiance if seed is not None else None), depth, normals

    def _fill_holes(self, m, center, depth, normals):
        """Trace again the isolated misses inside the surface, in place.

        Embree's ray-triangle test is not watertight: a ray exactly through a shared edge (common
        for grid meshes seen from round-numbered poses) can miss. Isolated misses inside the
        surface are traced again 1e-3 px away (not along a diagonal, so off the edge) by the
        kernel of `_trace_pixels`, compiled in ``__init__``.
        """
        miss = np.isnan(depth)
        padded = np.pad(miss, 1, constant_values=False)
        holes = miss & ~padded[:-2, 1:-1] & ~padded[2:, 1:-1] & ~padded[1:-1, :-2] & ~padded[1:-1, 2:]
        if holes.any():
            vs, us = np.nonzero(holes)
            # At least two lanes: Dr.Jit treats a one-element array as a scalar, another kernel.
            pad = np.resize(np.arange(len(us)), max(len(us), 2))
            d2, n2 = self._trace_pixels(m, center, us[pad] + 1.3e-3, vs[pad] + 0.7e-3)
            depth[vs, us], normals[vs, us] = d2[:len(us)], n2[:len(us)]

    def _set_sun(self, sun, irradiance_w_m2, m, center):
        """The Sun of the next frame; on a heightfield also the cells that its vertices' rays decide."""
        self._integrator.set_sun(sun, irradiance_w_m2, self.sun_half_angle_rad)
        if self._grid is not None:
            self._integrator.set_cells(self._cell_states(sun, m, center), self._grid)

    def _view_block(self, m, center) -> tuple[int, int, int, int]:
        """Rows ``i0:i1`` and columns ``j0:j1`` of the heightfield's vertices that a frame can see, 3 to spare.

        The frame's samples lie in its pixels' frustum between the lowest and the highest vertex, whose
        ground plan is the hull of the corner rays' points at those two heights (and of the camera,
        where it is lower than the highest vertex). A view that reaches the horizon sees all of it.
        """
        h, w = self._grid_shape
        x0, dx, y0, dy = self._grid
        rays = np.array([[u, v, 1.0] for u in (-0.5, self.width - 0.5) for v in (-0.5, self.height - 0.5)]) @ m.T
        if np.any(rays[:, 2] >= 0):
            return 0, h, 0, w
        z_lo, z_hi = self._z_range
        t = np.stack([np.maximum((z_hi - center[2]) / rays[:, 2], 0.0), (z_lo - center[2]) / rays[:, 2]])
        ground = center[None, None, :2] + t[..., None] * rays[None, :, :2]
        cols, rows = (ground[..., 0] - x0) / dx, (ground[..., 1] - y0) / dy
        spare = 3
        return (int(max(np.floor(rows.min()) - spare, 0)), int(min(np.ceil(rows.max()) + spare + 1, h)),
                int(max(np.floor(cols.min()) - spare, 0)), int(min(np.ceil(cols.max()) + spare + 1, w)))

    def _cell_states(self, sun, m, center) -> np.ndarray:
        """`render.shadows.cell_states` of the cells in view, from two rays per vertex; the others undecided.

        The rays leave each vertex just above it (a heightfield's outside is up) towards the lowest and
        the highest point of the solar disk on its central azimuth (the same point for a directional Sun).
        """
        h, w = self._grid_shape
        states = np.full((h - 1, w - 1), UNDECIDED, np.uint8)
        i0, i1, j0, j1 = self._view_block(m, center)
        if i1 - i0 < 2 or j1 - j0 < 2:
            return states
        # In tiles of 2 x 4 vertices, so that each of Embree's 8-ray packets holds neighbours in both
        # directions (~15 % cheaper than rows); the block's last row and column repeat to fill the tiles.
        r, q = i1 - i0, j1 - j0
        rr, qq = -(-r // 2) * 2, -(-q // 4) * 4
        index = (np.minimum(np.arange(i0, i0 + rr), h - 1)[:, None] * w
                 + np.minimum(np.arange(j0, j0 + qq), w - 1)[None, :])
        index = index.reshape(rr // 2, 2, qq // 4, 4).transpose(0, 2, 1, 3).ravel()
        p = self.scene.shapes()[0].vertex_position(mi.UInt32(index.astype(np.uint32)))
        origin = mi.Point3f(p.x, p.y, p.z + spawn_offset(p))
        horizontal = np.hypot(sun[0], sun[1])
        azimuth = sun[:2] / horizontal if horizontal > 1e-12 else np.array([0.0, 1.0])
        elevation, half = math.asin(min(max(sun[2], -1.0), 1.0)), self.sun_half_angle_rad

        def towards(el):
            d = [azimuth[0] * math.cos(el), azimuth[1] * math.cos(el), math.sin(el)]
            return mi.Vector3f(*[dr.opaque(mi.Float, float(x)) for x in d])

        blocked_lo = self.scene.ray_test(mi.Ray3f(origin, towards(elevation - half)), True, True)
        blocked_hi = (blocked_lo if half == 0 else
                      self.scene.ray_test(mi.Ray3f(origin, towards(elevation + half)), True, blocked_lo))
        dr.eval(blocked_lo, blocked_hi)

        def untiled(flags):
            return flags.numpy().reshape(rr // 2, qq // 4, 2, 4).transpose(0, 2, 1, 3).reshape(rr, qq)[:r, :q]

        states[i0:i1 - 1, j0:j1 - 1] = cell_states(~untiled(blocked_lo), untiled(blocked_hi))
        return states

    def _surface_pass(self, m, center):
        """z-depth and normals at the pixel centres alone (a frame with the Sun below the horizon)."""
        depth, normals = self._trace_pixels(m, center, *self._pixel_centres)
        return depth.reshape(self.height, self.width), normals.reshape(self.height, self.width, 3)

    def _frame_pass(self, m, center, seed):
        """Radiance, z-depth and normals of a frame in one kernel.

        The ``spp`` samples of a pixel are consecutive lanes, so that each of Embree's 8-ray
        packets looks at one pixel: such a packet costs about as much as a single ray (the samples
        of a pixel in different packets, or one ray per pixel as a separate depth pass would
        trace, cost 2-3x more per ray). Sample 0 of each pixel goes through the pixel centre and
        gives the depth and normal; samples 1 to spp - 1 are uniform over the pixel. The pixel's
        radiance is thus the mean under the filter ``(spp - 1)/spp box + 1/spp delta`` at the
        centre; with spp = 1 the frame is point-sampled at the centres.

        Measured alternatives (CPU time per frame, default terrain): a separate depth pass, +6 %;
        the centre ray as an extra lane per pixel, +12 % (packets straddle pixels); tile or Morton
        order of the pixels, no change; 16-wide packets (Dr.Jit's LLVM vector width 16), +7 %.
        """
        shape = (self.height, self.width)
        if not self._vectorised:
            radiance, depth, normals = self._scalar_samples(m, center, *self._pixel_centres, self.spp, seed)
            return radiance.reshape(shape), depth.reshape(shape), normals.reshape(shape + (3,))
        M, origin = self._opaque(m, center)
        spp, n_pix = self.spp, self.width * self.height
        n = n_pix * spp
        self._sampler.seed(dr.opaque(mi.UInt32, seed), n)
        idx = dr.arange(mi.UInt32, n)
        pixel = idx // spp
        centre = idx == pixel * spp
        # Pixel (u, v) covers [u - 1/2, u + 1/2] x [v - 1/2, v + 1/2] (centre of pixel 0 at 0).
        jitter = dr.select(centre, 0.0, self._sampler.next_2d() - 0.5)
        d = M @ mi.Vector3f(mi.Float(pixel % self.width) + jitter.x, mi.Float(pixel // self.width) + jitter.y, 1.0)
        norm = dr.norm(d)
        ray = mi.Ray3f(origin, d / norm)
        valid, t, normal = surface_hit(self.scene, ray, True, self._integrator.corners)
        value = self._integrator.radiance(self.scene, self._sampler, ray, t, normal, valid)
        # z-depth = distance / |K^-1 [u, v, 1]| (see `_trace_pixels`).
        surface = [dr.select(valid, t / norm, dr.nan)] + [dr.select(valid, normal[k], dr.nan) for k in range(3)]
        out = [dr.zeros(mi.Float, n_pix) for _ in surface]
        for target, x in zip(out, surface):
            dr.scatter(target, x, pixel, centre)
        image = dr.block_sum(value, spp) * (1.0 / spp)
        dr.eval(image, *out)
        return (image.numpy().reshape(shape), out[0].numpy().reshape(shape),
                np.stack([x.numpy() for x in out[1:]], -1).reshape(shape + (3,)))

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
        m = R.T @ np.linalg.inv(K)
        center = camera_center(R, t)
        up = mi.Ray3f(self._opaque(m, center)[1], mi.Vector3f(0.0, 0.0, 1.0))
        if bool(np.ravel(self.scene.ray_test(up, True, True))[0]):
            raise ValueError(f"t_cw: the camera at world {np.round(center, 3).tolist()} m is under the "
                             "terrain surface")
        dark = sun[2] <= 0
        if dark:
            depth, normals = self._surface_pass(m, center)
            radiance = np.zeros((self.height, self.width), dtype=np.float32)
        else:
            self._set_sun(sun, float(irradiance_w_m2), m, center)
            radiance, depth, normals = self._frame_pass(m, center, int(seed))
        if not np.isfinite(depth).any():
            raise ValueError(f"R_cw, t_cw: no terrain in view from world {np.round(center, 3).tolist()} m "
                             f"looking along {np.round(R[2], 4).tolist()} (the camera sees only sky)")
        if _sees_underside(m, normals):
            raise ValueError(f"t_cw: the camera at world {np.round(center, 3).tolist()} m is under the terrain "
                             "surface (beside the tile, it sees the surface from below)")
        self._fill_holes(m, center, depth, normals)
        if dark:
            warnings.warn(f"sun_direction_w: the Sun is below the horizon (elevation "
                          f"{math.degrees(math.asin(sun[2])):.2f} deg); rendering a dark frame",
                          stacklevel=2)
        return RenderResult(radiance=radiance.astype(np.float32, copy=False),
                            depth=depth.astype(np.float32, copy=False),
                            normals=normals.astype(np.float32, copy=False))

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
        R, t = check_pose(R_cw, t_cw)
        self._set_sun(sun / np.linalg.norm(sun), float(irradiance_w_m2), R.T @ np.linalg.inv(K), camera_center(R, t))
        image = mi.render(self.scene, spp=self.spp, seed=seed)
        return np.asarray(image)[..., 0]


