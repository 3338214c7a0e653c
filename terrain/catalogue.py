"""The true crater catalogue: column arrays, rim-plane fits on the final DEM, CSV reading and writing."""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass, fields

import numpy as np

__all__ = ["CraterCatalogue", "COLUMNS", "bilinear", "rim_planes", "measure_rims", "rim_visible", "RIM_SAMPLES"]

RIM_SAMPLES = 64
# A catalogued rim must be found on the DEM within this distance (the larger of the two) and depth tolerance.
RIM_TOLERANCE_CELLS = 1.0
RIM_TOLERANCE_RADII = 0.1
DEPTH_TOLERANCE = 0.25
# ... and stand above its surroundings: the profile at 1.5 radii at least this fraction of the depth below it.
RIM_DROP_MIN = 0.05
_PROFILE_RHO = np.linspace(0.0, 1.5, 31)
_PROFILE_AZIMUTHS = 32
_CHUNK = 1024

_INT_COLUMNS = ("id", "order")
_BOOL_COLUMNS = ("complex", "destroyed", "erased", "in_tile", "obscured", "surviving")


def bilinear(dem: np.ndarray, spacing_m: float, origin_m, x, y) -> np.ndarray:
    """Bilinear heights at world ``(x, y)``; NaN outside the cell centres' hull (DEVELOPING.md's grid)."""
    x0, y0 = origin_m
    col = (np.asarray(x, float) - x0) / spacing_m
    row = (y0 - np.asarray(y, float)) / spacing_m
    h, w = dem.shape
    ok = (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
    c = np.where(ok, col, 0.0)
    r = np.where(ok, row, 0.0)
    c0 = np.minimum(c.astype(np.intp), w - 2)
    r0 = np.minimum(r.astype(np.intp), h - 2)
    fc, fr = c - c0, r - r0
    z = ((dem[r0, c0] * (1 - fc) + dem[r0, c0 + 1] * fc) * (1 - fr)
         + (dem[r0 + 1, c0] * (1 - fc) + dem[r0 + 1, c0 + 1] * fc) * fr)
    return np.where(ok, z, np.nan)


def rim_planes(dem: np.ndarray, spacing_m: float, origin_m, x, y, radius, n: int = RIM_SAMPLES):
    """Least-squares plane through the surface along each rim circle.

    Parameters
    ----------
    dem, spacing_m, origin_m : the final surface.
    x, y, radius : array_like, shape (N,)
        Rim circles (m).
    n : int
        Samples per circle.

    Returns
    -------
    z : ndarray (N,)
        The plane's height at the rim centre.
    normal : ndarray (N, 3)
        Unit upward normal of the plane.
    in_tile : ndarray (N,) bool
        Whether every sample lies on the DEM; where fewer than 3 do, z and normal are NaN.
    """
    x, y, radius = (np.asarray(v, float) for v in (x, y, radius))
    t = np.arange(n) * (2 * np.pi / n)
    m = x.shape[0]
    zc, normal, in_tile = np.full(m, np.nan), np.full((m, 3), np.nan), np.zeros(m, bool)
    for a in range(0, m, _CHUNK):
        sl = slice(a, min(m, a + _CHUNK))
        dx = radius[sl, None] * np.cos(t)[None, :]
        dy = radius[sl, None] * np.sin(t)[None, :]
        z = bilinear(dem, spacing_m, origin_m, x[sl, None] + dx, y[sl, None] + dy)
        ok = np.isfinite(z)
        wgt = ok.astype(float)
        # Normal equations of z = a + b dx + c dy, per crater, over the samples on the DEM.
        a_cols = np.stack([np.ones_like(dx), dx, dy], axis=-1) * wgt[..., None]
        ata = np.einsum("nki,nkj->nij", a_cols, a_cols)
        atb = np.einsum("nki,nk->ni", a_cols, np.where(ok, z, 0.0))
        enough = ok.sum(axis=1) >= 3
        # A rim of no size (a crater that diffusion flattened to its centre): the DEM's height there, level.
        point = enough & (radius[sl] <= 0)
        ata[~enough | point] = np.eye(3)
        coef = np.linalg.solve(ata, atb[..., None])[..., 0]
        coef[point] = np.c_[np.nanmean(np.where(ok[point], z[point], np.nan), axis=1), np.zeros((point.sum(), 2))]
        nrm = np.stack([-coef[:, 1], -coef[:, 2], np.ones(coef.shape[0])], axis=1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
        zc[sl] = np.where(enough, coef[:, 0], np.nan)
        normal[sl] = np.where(enough[:, None], nrm, np.nan)
        in_tile[sl] = ok.all(axis=1)
    return zc, normal, in_tile


def measure_rims(dem, spacing_m, origin_m, x, y, radius, z, normal):
    """Find each crater's rim and depth on the DEM from its azimuthally averaged profile about the rim plane.

    The profile is the mean over 32 azimuths of the height above the plane ``(z, normal)``, at
    ``rho = r / radius`` from 0 to 1.5 in steps of 0.05; the crest is its maximum over ``rho >= 0.5`` (refined
    by a parabola) and the depth the crest minus the lowest point inside it.

    Returns
    -------
    crest_m, depth_m, drop_m : ndarray (N,)
        Crest radius, depth, and how far the profile falls from the crest to 1.5 radii; NaN where the profile
        has no samples on the DEM.
    """
    x, y, radius, z = (np.asarray(v, float) for v in (x, y, radius, z))
    normal = np.asarray(normal, float)
    t = np.arange(_PROFILE_AZIMUTHS) * (2 * np.pi / _PROFILE_AZIMUTHS)
    ct, st = np.cos(t), np.sin(t)
    n = x.shape[0]
    crest, depth, drop = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    lo = int(np.searchsorted(_PROFILE_RHO, 0.5))
    step = _PROFILE_RHO[1] - _PROFILE_RHO[0]
    for a in range(0, n, _CHUNK):
        sl = slice(a, min(n, a + _CHUNK))
        rr = radius[sl, None, None] * _PROFILE_RHO[None, :, None]
        dx, dy = rr * ct, rr * st
        nx, ny, nz = (normal[sl, k, None, None] for k in range(3))
        above = bilinear(dem, spacing_m, origin_m, x[sl, None, None] + dx, y[sl, None, None] + dy) \
            - (z[sl, None, None] - (nx * dx + ny * dy) / nz)
        ok = np.isfinite(above)
        cnt = ok.sum(axis=2)
        prof = np.where(cnt > 0, np.where(ok, above, 0.0).sum(axis=2) / np.maximum(cnt, 1), np.nan)
        good = np.all(cnt > 0, axis=1)
        i = lo + np.argmax(np.where(good[:, None], prof[:, lo:], 0.0), axis=1)
        rows = np.arange(prof.shape[0])
        ic = np.clip(i, 1, prof.shape[1] - 2)
        gl, gc, gr = prof[rows, ic - 1], prof[rows, ic], prof[rows, ic + 1]
        den = gl - 2 * gc + gr
        refine = (i == ic) & (den < 0)
        shift = np.where(refine, 0.5 * (gl - gr) / np.where(refine, den, 1.0), 0.0)
        inside = np.arange(prof.shape[1])[None, :] <= i[:, None]
        d = prof[rows, i] - np.where(inside, prof, np.inf).min(axis=1)
        crest[sl] = np.where(good, (_PROFILE_RHO[i] + shift * step) * radius[sl], np.nan)
        depth[sl] = np.where(good, d, np.nan)
        drop[sl] = np.where(good, prof[rows, i] - prof[:, -1], np.nan)
    return crest, depth, drop


def rim_visible(crest_cat, depth_cat, crest_dem, depth_dem, drop_dem, spacing_m) -> np.ndarray:
    """Whether the DEM's rim and depth agree with the catalogue's within the RIM/DEPTH tolerances and the rim
    stands above its surroundings (RIM_DROP_MIN)."""
    tol = np.maximum(RIM_TOLERANCE_CELLS * spacing_m, RIM_TOLERANCE_RADII * crest_cat)
    with np.errstate(invalid="ignore"):
        return ((np.abs(crest_dem - crest_cat) <= tol) & (np.abs(depth_dem - depth_cat) <= DEPTH_TOLERANCE * depth_cat)
                & (drop_dem >= RIM_DROP_MIN * depth_cat))


@dataclass(frozen=True, eq=False)
class CraterCatalogue:
    """One row per drawn crater, in formation order (oldest first); every attribute an array of shape (N,).

    Attributes
    ----------
    id : int, row identifier (equal to the formation order).
    x, y, z : rim centre (m, world frame); z is the rim plane's height at the centre on the final surface.
    diameter : rim-crest diameter (m) of the stamped (degraded) profile.
    nx, ny, nz : unit normal of the plane fitted to the final surface along the rim.
    depth : rim crest to lowest floor point (m), measured on the final surface (`measure_rims`) for craters
        that reach it (in_tile, not destroyed or erased); of the crater's own stamped profile otherwise.
    rim_height : rim crest above the pre-impact surface (m).
    order : formation order (0 = first formed).
    age_myr : time since formation (Myr).
    diffusion_length_m : degradation, sqrt(2 kappa age) (m).
    depth_fraction : depth its own diffused profile keeps relative to the fresh depth (1 = fresh).
    diameter_fresh : diameter drawn from the production function (m).
    complex : above the simple-to-complex transition.
    destroyed : more than half of the rim lies inside later craters.
    erased : degraded below ``min_visible_depth_fraction``; never stamped.
    in_tile : the whole rim lies on the DEM.
    obscured : the final DEM's rim or depth (`measure_rims`) disagrees with the catalogue's beyond the tolerances
        (relief or neighbouring craters drown it).
    surviving : in_tile and neither destroyed, erased nor obscured: the map navigation matches against.
    """

    id: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    diameter: np.ndarray
    nx: np.ndarray
    ny: np.ndarray
    nz: np.ndarray
    depth: np.ndarray
    rim_height: np.ndarray
    order: np.ndarray
    age_myr: np.ndarray
    diffusion_length_m: np.ndarray
    depth_fraction: np.ndarray
    diameter_fresh: np.ndarray
    complex: np.ndarray
    destroyed: np.ndarray
    erased: np.ndarray
    in_tile: np.ndarray
    obscured: np.ndarray
    surviving: np.ndarray

    def __post_init__(self):
        n = None
        for f in fields(self):
            dtype = np.int64 if f.name in _INT_COLUMNS else bool if f.name in _BOOL_COLUMNS else np.float64
            arr = np.array(getattr(self, f.name), dtype=dtype).reshape(-1)
            if n is None:
                n = arr.shape[0]
            if arr.shape[0] != n:
                raise ValueError(f"{f.name}: expected {n} rows, got {arr.shape[0]}")
            arr.setflags(write=False)
            object.__setattr__(self, f.name, arr)

    def __len__(self) -> int:
        return int(self.id.shape[0])

    @property
    def radius(self) -> np.ndarray:
        """Rim radius (m)."""
        return self.diameter / 2

    @property
    def centers(self) -> np.ndarray:
        """Rim centres, shape (N, 3)."""
        return np.column_stack([self.x, self.y, self.z])

    @property
    def normals(self) -> np.ndarray:
        """Rim-plane normals, shape (N, 3)."""
        return np.column_stack([self.nx, self.ny, self.nz])

    def subset(self, mask) -> "CraterCatalogue":
        """The rows selected by a boolean mask or index array."""
        return CraterCatalogue(**{f.name: getattr(self, f.name)[mask] for f in fields(self)})

    def survivors(self) -> "CraterCatalogue":
        """The surviving craters only: the navigation map."""
        return self.subset(self.surviving)

    def to_csv(self) -> str:
        """CSV text with a header of COLUMNS; floats to 10 significant digits, flags as 0/1."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(COLUMNS)
        cols = []
        for name in COLUMNS:
            v = getattr(self, name)
            if name in _INT_COLUMNS or name in _BOOL_COLUMNS:
                cols.append([str(int(e)) for e in v])
            else:
                cols.append([f"{e:.10g}" for e in v])
        w.writerows(zip(*cols))
        return buf.getvalue()

    @classmethod
    def from_csv(cls, text: str) -> "CraterCatalogue":
        """Parse :meth:`to_csv`'s text."""
        rows = list(csv.reader(io.StringIO(text)))
        if not rows or tuple(rows[0]) != COLUMNS:
            raise ValueError(f"craters.csv: expected the header {','.join(COLUMNS)}, got {rows[:1]}")
        body = rows[1:]
        out = {}
        for i, name in enumerate(COLUMNS):
            vals = [r[i] for r in body]
            if name in _INT_COLUMNS:
                out[name] = np.array([int(v) for v in vals], np.int64)
            elif name in _BOOL_COLUMNS:
                out[name] = np.array([v == "1" for v in vals], bool)
            else:
                out[name] = np.array([float(v) for v in vals], np.float64)
        return cls(**out)


COLUMNS = tuple(f.name for f in fields(CraterCatalogue))
