"""Generate a cratered tile: fractal base relief, craters stamped in formation order, the true catalogue.

Each crater is stamped in its own window (radius 3 R + 4 sigma, processed in strips of rows), so the cost grows
with the area the craters cover, not with the DEM's area times their count; the DEM (float32) and a crater-owner
map (int32) are the only full-size arrays kept after the relief's FFT.

The catalogue is measured on the final surface: each rim's z and normal from a plane fitted along it, and a crater
survives (is on the navigation map) only if its whole rim is on the tile, later craters did not replace most of
it, degradation did not erase it, and the DEM's own azimuthal profile shows its crest and depth where the
catalogue puts them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .catalogue import RIM_SAMPLES, CraterCatalogue, bilinear, measure_rims, rim_planes, rim_visible
from .morphology import (REPLACE_RADIUS, crater_shapes, degraded_profiles, depth_fraction_curve, fresh_profile,
                         replacement_weight, window_radius)
from .params import TerrainParams
from .population import Population, sample_population
from .relief import fractal_relief

__all__ = ["Terrain", "generate", "grid_origin", "stamp_craters"]

# Diffusion lengths below a quarter cell, or a thousandth of the radius, leave no trace on the DEM: such craters
# are stamped fresh (this also bounds the radial tables at ~12000 samples).
_FRESH_SIGMA_CELLS = 0.25
_FRESH_SIGMA_RADII = 1e-3
# Surviving craters are at least this many times deeper than the base relief's RMS deviation at their diameter.
RELIEF_PROMINENCE = 2.0
_BLOCK = 4096
_STRIP_CELLS = 1 << 18


def prominent(depth_m, diameter_m, params: TerrainParams) -> np.ndarray:
    """Whether each bowl of ``depth_m`` is deeper than :data:`RELIEF_PROMINENCE` times the base relief's RMS height
    difference over its ``diameter_m`` (``relief_rms_m (D / relief_baseline_m) ** hurst``): the surviving craters'
    depth rule, which tells a bowl from the relief's own hollows."""
    relief = params.relief_rms_m * (np.asarray(diameter_m, float) / params.relief_baseline_m) ** params.hurst
    return np.asarray(depth_m, float) >= RELIEF_PROMINENCE * relief


def grid_origin(shape, spacing_m: float) -> tuple[float, float]:
    """``(x0, y0)`` of cell [0, 0]'s centre for a tile centred on world (0, 0), row 0 north."""
    h, w = shape
    return (-(w - 1) / 2 * spacing_m, (h - 1) / 2 * spacing_m)


@dataclass(frozen=True, eq=False)
class Terrain:
    """A DEM and its true crater catalogue.

    Attributes
    ----------
    dem : ndarray, shape (H, W), float32
        Heights (m); ``dem[i, j]`` is at ``x = x0 + j * spacing_m``, ``y = y0 - i * spacing_m``.
    spacing_m : float
    origin_m : (float, float)
        ``(x0, y0)``, the centre of cell [0, 0].
    catalogue : CraterCatalogue
        Every drawn crater, in formation order; ``catalogue.survivors()`` is the navigation map.
    params : TerrainParams
    seed : int
    """

    dem: np.ndarray
    spacing_m: float
    origin_m: tuple[float, float]
    catalogue: CraterCatalogue
    params: TerrainParams
    seed: int

    @property
    def surviving(self) -> CraterCatalogue:
        """The craters whose rims are on the final surface: the map navigation matches against."""
        return self.catalogue.survivors()

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the cell centres (m)."""
        x0, y0 = self.origin_m
        h, w = self.dem.shape
        return x0, x0 + (w - 1) * self.spacing_m, y0 - (h - 1) * self.spacing_m, y0

    def height_at(self, x, y) -> np.ndarray:
        """Bilinear height (m) at world ``(x, y)``; NaN off the tile."""
        return bilinear(self.dem, self.spacing_m, self.origin_m, x, y)

    def mesh_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The DEM as a triangle mesh in world metres.

        Returns
        -------
        vertices : ndarray (H * W, 3) float32
            One vertex per cell centre, row-major.
        faces : ndarray (2 (H-1)(W-1), 3) int32
            Two triangles per quad, counter-clockwise seen from above (normals towards +z).
        """
        h, w = self.dem.shape
        x0, y0 = self.origin_m
        xs = (x0 + np.arange(w) * self.spacing_m).astype(np.float32)
        ys = (y0 - np.arange(h) * self.spacing_m).astype(np.float32)
        v = np.empty((h, w, 3), np.float32)
        v[..., 0] = xs[None, :]
        v[..., 1] = ys[:, None]
        v[..., 2] = self.dem
        idx = np.arange(h * w, dtype=np.int32).reshape(h, w)
        nw, ne, sw, se = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        faces = np.stack([np.stack([nw, sw, se], -1), np.stack([nw, se, ne], -1)], axis=2).reshape(-1, 3)
        return v.reshape(-1, 3), faces

    def to_trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` (unprocessed: vertex order matches the DEM)."""
        import trimesh

        vertices, faces = self.mesh_arrays()
        return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def _visible_lifetime(params: TerrainParams):
    """``lifetime(D) -> Myr`` until diffusion leaves ``min_visible_depth_fraction`` of a crater's depth."""
    kappa = params.diffusivity_m2_myr
    ratios = np.geomspace(0.01, 5.0, 48)
    # Monotone envelope: past total erasure the crest of a flat remnant is ill-defined.
    frac = np.minimum.accumulate(depth_fraction_curve(params.diameter_range_m[0], params, ratios))
    s_vis = float(np.interp(params.min_visible_depth_fraction, frac[::-1], ratios[::-1]))

    def lifetime(d_m):
        if kappa == 0:
            return np.full(np.shape(d_m), np.inf)
        return (s_vis * np.asarray(d_m) / 2) ** 2 / (2 * kappa)

    return lifetime


def _plane_fit(old, dxv, dyv, radius) -> tuple[float, float, float]:
    """Weighted least-squares plane ``a + b dx + c dy`` of the surface a crater excavates.

    A crater forms on this plane, so it inherits the local slope of the ground it lands on.

    The weights are the fresh replacement weight, so only the box within ``REPLACE_RADIUS * radius`` counts;
    the normal equations are accumulated over strips of rows, separably in the row and column offsets.
    """
    reach = REPLACE_RADIUS * radius
    cols = np.flatnonzero(np.abs(dxv) < reach)
    rows = np.flatnonzero(np.abs(dyv) < reach)
    if not (cols.size and rows.size):
        # A crater centred off the tile whose ejecta reach it, but not its bowl: it replaces no cell here, so the
        # plane is weighted by zero wherever it would be used.
        return float(old.mean()), 0.0, 0.0
    dx = dxv[cols[0]:cols[-1] + 1]
    ata, atb = np.zeros((3, 3)), np.zeros(3)
    strip = max(1, _STRIP_CELLS // dx.shape[0])
    for r0 in range(rows[0], rows[-1] + 1, strip):
        r1 = min(rows[-1] + 1, r0 + strip)
        dy = dyv[r0:r1]
        wf = replacement_weight(np.sqrt(dx[None, :] ** 2 + dy[:, None] ** 2) / radius)
        wh = wf * old[r0:r1, cols[0]:cols[-1] + 1]
        w_col, w_row, wxy = wf.sum(axis=0), wf.sum(axis=1), dy @ wf @ dx
        sx, sy = w_col @ dx, w_row @ dy
        ata += np.array([[w_col.sum(), sx, sy], [sx, w_col @ (dx * dx), wxy], [sy, wxy, w_row @ (dy * dy)]])
        atb += np.array([wh.sum(), wh.sum(axis=0) @ dx, wh.sum(axis=1) @ dy])
    try:
        return tuple(np.linalg.solve(ata, atb))
    except np.linalg.LinAlgError:  # a window clipped to a line of cells: keep the minimum-norm plane
        return tuple(np.linalg.lstsq(ata, atb, rcond=None)[0])


def _lerp(table: np.ndarray, k: np.ndarray, f: np.ndarray) -> np.ndarray:
    """``table`` linearly interpolated at fractional indices ``k + f`` (``k + 1`` must be a valid index)."""
    lo = table[k]
    return lo + f * (table[k + 1] - lo)


def _stamp(dem, owner, origin, spacing, cx, cy, shape, profile, sigma, cid) -> None:
    """Stamp one crater into ``dem`` in place over its window; mark the cells it mostly replaces in ``owner``.

    The window is processed in strips of rows so that a crater as large as the tile needs only strip-sized
    temporaries.
    """
    h, w = dem.shape
    x0, y0 = origin
    radius = float(shape.radius_m)
    rw = window_radius(radius, sigma) / spacing
    col, row = (cx - x0) / spacing, (y0 - cy) / spacing
    c_lo, c_hi = max(0, math.ceil(col - rw)), min(w - 1, math.floor(col + rw))
    r_lo, r_hi = max(0, math.ceil(row - rw)), min(h - 1, math.floor(row + rw))
    if c_lo > c_hi or r_lo > r_hi:
        return
    dxv = x0 + np.arange(c_lo, c_hi + 1) * spacing - cx
    dyv = y0 - np.arange(r_lo, r_hi + 1) * spacing - cy
    a, b, c = _plane_fit(dem[r_lo:r_hi + 1, c_lo:c_hi + 1], dxv, dyv, radius)
    # float32 arithmetic: the DEM is float32, and window offsets need only millimetres.
    dx = dxv.astype(np.float32)[None, :]
    dx2 = dx * dx
    plane_x = np.float32(b) * dx
    if profile is not None:
        tables = [np.zeros(profile.height.shape[0] + 2, np.float32) for _ in range(2)]
        tables[0][:-2], tables[1][:-2] = profile.height, profile.weight
        inv_dr, top = np.float32(1.0 / profile.dr), np.float32(profile.height.shape[0])
    strip = max(1, _STRIP_CELLS // dxv.shape[0])
    for s0 in range(0, dyv.shape[0], strip):
        dy = dyv[s0:s0 + strip, None].astype(np.float32)
        r = np.sqrt(dx2 + dy * dy)
        if profile is None:
            height, weight = fresh_profile(r / radius, shape), replacement_weight(r / radius)
        else:
            # Linear interpolation on the uniform tables by index arithmetic (they are zero beyond their end).
            u = np.minimum(r * inv_dr, top)
            k = u.astype(np.intp)
            f = u - k
            height, weight = (_lerp(t, k, f) for t in tables)
        win = np.s_[r_lo + s0:r_lo + s0 + dy.shape[0], c_lo:c_hi + 1]
        old = dem[win]
        dem[win] = old + weight * ((np.float32(a) + np.float32(c) * dy + plane_x) - old) + height
        owner[win][weight >= 0.5] = cid


def _destroyed(owner, origin, spacing, x, y, radius) -> np.ndarray:
    """Whether more than half of each rim's samples on the tile lie in cells a later crater replaced."""
    n = len(x)
    t = np.arange(RIM_SAMPLES) * (2 * np.pi / RIM_SAMPLES)
    h, w = owner.shape
    out = np.zeros(n, bool)
    for a in range(0, n, _BLOCK):
        sl = slice(a, min(n, a + _BLOCK))
        col = np.rint((x[sl, None] + radius[sl, None] * np.cos(t) - origin[0]) / spacing).astype(np.intp)
        row = np.rint((origin[1] - y[sl, None] - radius[sl, None] * np.sin(t)) / spacing).astype(np.intp)
        ok = (col >= 0) & (col < w) & (row >= 0) & (row < h)
        later = owner[np.clip(row, 0, h - 1), np.clip(col, 0, w - 1)] > np.arange(a, sl.stop)[:, None]
        out[sl] = np.sum(later & ok, axis=1) > 0.5 * np.maximum(ok.sum(axis=1), 1)
    return out


def stamp_craters(dem: np.ndarray, pop: Population, params: TerrainParams, texture: np.ndarray | None = None) \
        -> CraterCatalogue:
    """Stamp a population into ``dem`` (float32, modified in place) in formation order; return its catalogue.

    Each crater's fresh shape comes from the body's laws; it is diffused for its age (sigma = sqrt(2 kappa age))
    and laid on the best-fit plane of the surface it lands on, replacing what lies inside its rim. The catalogue
    is then measured on the final surface: rim-plane z and normal, destroyed and surviving flags.

    Parameters
    ----------
    dem : ndarray (size_px, size_px) float32
        The pre-crater surface on the grid of `grid_origin`.
    pop : Population
        Craters in formation order (oldest first).
    params : TerrainParams
    texture : ndarray like ``dem``, optional
        Fine relief added after the craters are stamped and before the catalogue is measured.

    Returns
    -------
    CraterCatalogue

    References
    ----------
    Fassett and Thomson (2014), eq. 1 (diffusion).
    """
    sp = params.spacing_m
    origin = grid_origin(dem.shape, sp)
    n = len(pop)
    shapes = crater_shapes(pop.diameter_m, params)
    sigma = np.sqrt(2 * params.diffusivity_m2_myr * pop.age_myr)
    crest = shapes.radius_m.copy()
    rim = shapes.rim_height_m.copy()
    depth = shapes.depth_m.copy()
    erased = np.zeros(n, bool)
    aged = sigma >= np.maximum(_FRESH_SIGMA_CELLS * sp, _FRESH_SIGMA_RADII * shapes.radius_m)
    owner = np.full(dem.shape, -1, np.int32)
    # Profiles are tabulated a block of craters at a time so that their tables never pile up.
    for start in range(0, n, _BLOCK):
        block = np.arange(start, min(n, start + _BLOCK))
        todo = block[aged[block]]
        profiles = dict(zip(todo.tolist(), degraded_profiles(shapes[todo], sigma[todo])))
        for i in block.tolist():
            s = shapes[i]
            profile = profiles.get(i)
            if profile is not None:
                crest[i], rim[i], depth[i] = profile.crest_radius_m, profile.rim_height_m, profile.depth_m
                if profile.depth_m < params.min_visible_depth_fraction * float(s.depth_m):
                    erased[i] = True
                    continue
            _stamp(dem, owner, origin, sp, float(pop.x_m[i]), float(pop.y_m[i]), s, profile,
                   float(sigma[i]) if profile is not None else 0.0, i)

    if texture is not None:
        dem += texture
    z, normal, in_tile = rim_planes(dem, sp, origin, pop.x_m, pop.y_m, crest)
    destroyed = _destroyed(owner, origin, sp, pop.x_m, pop.y_m, crest)
    del owner
    # Only rims the final DEM actually shows can be ground truth: check each against the surface.
    own_depth = depth.copy()
    check = np.flatnonzero(in_tile & ~destroyed & ~erased)
    crest_dem, depth_dem, drop_dem = measure_rims(dem, sp, origin, pop.x_m[check], pop.y_m[check], crest[check],
                                                  z[check], normal[check])
    obscured = np.zeros(n, bool)
    obscured[check] = ~rim_visible(crest[check], depth[check], crest_dem, depth_dem, drop_dem, sp)
    # A crater no deeper than the base relief's roughness at its own scale has no definite rim.
    obscured[check] |= ~prominent(depth[check], 2 * crest[check], params)
    # The catalogue's depth is the final surface's: later craters' ejecta and the relief fill older bowls.
    depth[check] = depth_dem
    ids = np.arange(n)
    return CraterCatalogue(
        id=ids, x=pop.x_m, y=pop.y_m, z=z, diameter=2 * crest, nx=normal[:, 0], ny=normal[:, 1],
        nz=normal[:, 2], depth=depth, rim_height=rim, order=ids, age_myr=pop.age_myr, diffusion_length_m=sigma,
        depth_fraction=own_depth / shapes.depth_m, diameter_fresh=pop.diameter_m, complex=shapes.complex_,
        destroyed=destroyed, erased=erased, in_tile=in_tile, obscured=obscured,
        surviving=in_tile & ~destroyed & ~erased & ~obscured)


def generate(params: TerrainParams, seed: int) -> Terrain:
    """Generate a cratered terrain tile.

    Fractal base relief (`fractal_relief`), a crater population from the production function, oldest first
    (`sample_population`), stamped in formation order on the broad relief, then the fine texture laid over all
    (`stamp_craters`). The relief and the craters draw from independent streams of ``seed``.

    Parameters
    ----------
    params : TerrainParams
    seed : int
        Non-negative; the same seed and parameters give a byte-identical DEM and catalogue.

    Returns
    -------
    Terrain

    References
    ----------
    Saupe (1988) (relief); Neukum et al. (2001) (production, chronology); Pike (1977); Fassett and Thomson
    (2014) (degradation).
    """
    if not isinstance(params, TerrainParams):
        raise ValueError(f"params: expected a TerrainParams, got {type(params).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    seed = int(seed)
    relief_seq, crater_seq = np.random.SeedSequence(seed).spawn(2)
    sp = params.spacing_m
    dem, texture = fractal_relief(params.size_px, sp, params.hurst, params.relief_rms_m, params.relief_baseline_m,
                                  np.random.default_rng(relief_seq), params.texture_wavelength_m)
    pop = sample_population(params, np.random.default_rng(crater_seq), _visible_lifetime(params))
    cat = stamp_craters(dem, pop, params, texture=texture)
    return Terrain(dem=dem, spacing_m=float(sp), origin_m=grid_origin(dem.shape, sp), catalogue=cat, params=params,
                   seed=seed)
