"""The crater catalogue: rim circles in world metres, read from and written to CONTRACT.md's ``craters.csv``,
or converted from a planetary catalogue's latitudes, longitudes and diameters."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from .conics import plane_conics, project_crater_ellipses
from .csvfile import numbers, read_rows, write_rows
from .types import Crater, set_read_only_fields

__all__ = ["Catalogue", "read_catalogue_csv", "write_catalogue_csv", "read_latlon_csv", "catalogue_from_latlon",
           "id_column", "BODY_RADII_M", "REQUIRED_COLUMNS"]

REQUIRED_COLUMNS = ("id", "x", "y", "z", "diameter", "nx", "ny", "nz")

#: IAU mean radii (m) of the bodies :func:`catalogue_from_latlon` knows by name [1]_.
BODY_RADII_M = {"moon": 1_737_400.0, "mars": 3_389_500.0}

#: Largest angle (deg) from the site at which :func:`catalogue_from_latlon` keeps a crater: further out its rim
#: is seen from above the site at more than this tilt, and beyond 90 deg not at all.
MAX_SITE_ANGLE_DEG = 60.0


@dataclass(frozen=True, eq=False)
class Catalogue:
    """Crater rims as parallel arrays.

    Parameters
    ----------
    ids : array_like, shape (N,)
        Identifiers (integers, or strings when the file's ids are not all integers).
    centers : array_like, shape (N, 3)
        Rim centres (m, world frame).
    normals : array_like, shape (N, 3)
        Rim-plane normals; normalised to unit length on construction.
    radii : array_like, shape (N,)
        Rim radii (m), > 0.
    """

    ids: np.ndarray
    centers: np.ndarray
    normals: np.ndarray
    radii: np.ndarray

    def __post_init__(self):
        ids = np.asarray(self.ids)
        c = np.asarray(self.centers, dtype=float)
        n = np.asarray(self.normals, dtype=float)
        r = np.asarray(self.radii, dtype=float)
        if ids.ndim != 1:
            raise ValueError(f"ids: expected a 1-D array, got shape {ids.shape}")
        N = ids.shape[0]
        if c.shape != (N, 3) or n.shape != (N, 3) or r.shape != (N,):
            raise ValueError(
                f"centers, normals, radii: expected shapes ({N}, 3), ({N}, 3), ({N},), got {c.shape}, {n.shape}, {r.shape}"
            )
        if not (np.all(np.isfinite(c)) and np.all(np.isfinite(n)) and np.all(np.isfinite(r))):
            raise ValueError("centers, normals, radii: expected finite values, got NaN or inf")
        if np.any(r <= 0):
            raise ValueError(f"radii: expected values > 0, got minimum {r.min()}")
        nn = np.linalg.norm(n, axis=1)
        if np.any(nn < 1e-12):
            raise ValueError("normals: expected non-zero vectors")
        if len(np.unique(ids)) != N:
            raise ValueError("ids: expected unique identifiers, got duplicates")
        n = n / nn[:, None]
        set_read_only_fields(self, ids=ids, centers=c, normals=n, radii=r)

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    @classmethod
    def from_craters(cls, craters) -> "Catalogue":
        """A catalogue from a sequence of :class:`Crater`."""
        craters = list(craters)
        return cls(
            ids=np.array([c.id for c in craters]),
            centers=np.array([c.center for c in craters], dtype=float).reshape(-1, 3),
            normals=np.array([c.normal for c in craters], dtype=float).reshape(-1, 3),
            radii=np.array([c.radius for c in craters], dtype=float),
        )

    def subset(self, index) -> "Catalogue":
        """The craters at ``index`` (integer positions or a boolean mask), in that order."""
        index = np.asarray(index)
        return Catalogue(self.ids[index], self.centers[index], self.normals[index], self.radii[index])

    def craters(self) -> list[Crater]:
        """The rims as :class:`Crater` records, the form :func:`craternav.nav.pose.estimate_pose` takes."""
        return [
            Crater(i.item() if hasattr(i, "item") else i, c, n, float(r))
            for i, c, n, r in zip(self.ids, self.centers, self.normals, self.radii)
        ]

    def plane_conics(self) -> np.ndarray:
        """Rim conics on z = 0 in world (x, y) metres, (N, 3, 3); only meaningful for a flat site."""
        return plane_conics(self.centers, self.radii)

    def project(self, K, R_cw, t_cw) -> tuple[np.ndarray, np.ndarray]:
        """Projected rim ellipses ``(N, 5)`` and validity mask, see :func:`~craternav.nav.conics.project_crater_ellipses`."""
        return project_crater_ellipses(self.centers, self.normals, self.radii, K, R_cw, t_cw)


def read_catalogue_csv(path) -> Catalogue:
    """Read a ``craters.csv`` (columns ``id,x,y,z,diameter,nx,ny,nz``; extra columns are ignored).

    Raises
    ------
    ValueError
        Naming the file and the problem: a missing column, a non-numeric or non-finite value, a
        non-positive diameter, a zero normal, duplicate ids.
    """
    path = os.fspath(path)
    rows = read_rows(path, REQUIRED_COLUMNS)
    values = numbers(path, rows, REQUIRED_COLUMNS[1:], finite=True, positive=("diameter",))
    try:
        return Catalogue(id_column(rows, "id"), values[:, 0:3], values[:, 4:7], values[:, 3] / 2.0)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def read_latlon_csv(path, columns=("id", "lat", "lon", "diameter_km")) -> tuple[np.ndarray, np.ndarray,
                                                                                np.ndarray, np.ndarray]:
    """A planetary catalogue's ids, latitudes, longitudes (deg) and diameters (m) from a CSV file whose
    ``columns`` (id, latitude, east longitude, diameter in km) hold them: for Robbins' lunar or Martian
    catalogue, ``("CRATER_ID", "LAT_CIRC_IMG", "LON_CIRC_IMG", "DIAM_CIRC_IMG")``. Extra columns are ignored.

    Raises
    ------
    ValueError
        Naming the file and a missing column, an id given twice, or the row and column of a value that is not a
        number, a diameter that is not > 0 or a latitude outside [-90, 90].
    """
    path = os.fspath(path)
    if len(columns) != 4:
        raise ValueError(f"columns: expected 4 names (id, latitude, longitude, diameter in km), got {len(columns)}")
    rows = read_rows(path, columns)
    values = numbers(path, rows, columns[1:], finite=True, positive=(columns[3],))
    off_sphere = np.flatnonzero(np.abs(values[:, 0]) > 90.0)
    if len(off_sphere):
        i = off_sphere[0]
        raise ValueError(f"{path}: row {i + 2}, column {columns[1]}: expected a latitude in [-90, 90] deg, "
                         f"got {rows[i][columns[1]]!r}")
    ids = id_column(rows, columns[0])
    # Over the whole table, not only the craters a site keeps: they are found back by id.
    unique, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"{path}: {columns[0]}: expected unique identifiers, got {unique[counts > 1][0]} "
                         f"{counts[counts > 1][0]} times")
    return ids, values[:, 0], values[:, 1], 1000.0 * values[:, 2]


def id_column(rows: list[dict], column: str) -> np.ndarray:
    """The ``column`` of ``rows`` (``csvfile.read_rows``') as integers, or as strings where they are not all
    integers: a catalogue's crater ids, wherever a table holds them."""
    raw = [(row[column] or "").strip() for row in rows]
    try:
        return np.array([int(s) for s in raw], dtype=np.int64)
    except ValueError:
        return np.array(raw, dtype=str)


def write_catalogue_csv(path, catalogue: Catalogue, extra: dict | None = None) -> None:
    """Write ``catalogue`` as a ``craters.csv`` (columns ``id,x,y,z,diameter,nx,ny,nz``, then those of
    ``extra``: name -> (N,) values), atomically."""
    if not isinstance(catalogue, Catalogue):
        raise ValueError(f"catalogue: expected a Catalogue, got {type(catalogue).__name__}")
    extra = extra or {}
    for name, values in extra.items():
        if len(values) != len(catalogue):
            raise ValueError(f"extra[{name!r}]: expected {len(catalogue)} values, got {len(values)}")
    cols = [catalogue.centers, 2 * catalogue.radii[:, None], catalogue.normals,
            *(np.asarray(v, dtype=float).reshape(-1, 1) for v in extra.values())]
    table = np.hstack(cols) if len(catalogue) else np.zeros((0, 7 + len(extra)))
    rows = ([str(i), *(repr(float(v)) for v in row)] for i, row in zip(catalogue.ids.tolist(), table))
    write_rows(path, (*REQUIRED_COLUMNS, *extra), rows, "catalogue")


def catalogue_from_latlon(lat_deg, lon_deg, diameter_m, site_lat_deg: float, site_lon_deg: float,
                          body_radius_m: float, *, ids=None, max_distance_m: float | None = None) -> Catalogue:
    """Craters on a spherical body, given by latitude, longitude and diameter, as rim circles in a site's frame.

    The site's frame is CONTRACT.md's world frame: x east, y north, z up, in metres, its origin on the sphere
    at (``site_lat_deg``, ``site_lon_deg``). Each rim's centre lies on the sphere and its plane is the local
    horizontal there, so the rims curve away below z = 0 with the body: 0.29 m at 1 km on the Moon, 29 m at
    10 km, which a flat map would put in the pose. Rows beyond ``max_distance_m`` (great-circle, from the
    site) or :data:`MAX_SITE_ANGLE_DEG` are left out.

    Parameters
    ----------
    lat_deg, lon_deg : array_like, shape (N,)
        Planetocentric latitude and east longitude (deg; longitudes in any range, e.g. 0-360 or -180-180).
    diameter_m : array_like, shape (N,)
        Rim diameters (m), > 0.
    site_lat_deg, site_lon_deg : float
        The site, the frame's origin.
    body_radius_m : float
        The sphere's radius (m): :data:`BODY_RADII_M` holds the Moon's and Mars's.
    ids : array_like, shape (N,), optional
        The craters' identifiers (default: their row numbers, 0 to N - 1).
    max_distance_m : float, optional
        Keep only the craters within this distance of the site.

    Returns
    -------
    Catalogue
        The rows kept, in their order, with their ids.

    References
    ----------
    .. [1] B. A. Archinal et al., "Report of the IAU Working Group on Cartographic Coordinates and Rotational
       Elements: 2015", Celestial Mechanics and Dynamical Astronomy 130, 22 (2018).
    """
    lat, lon, diam = (np.asarray(v, dtype=float).reshape(-1) for v in (lat_deg, lon_deg, diameter_m))
    n = len(lat)
    ids = np.arange(n) if ids is None else np.asarray(ids).reshape(-1)
    if not (len(lon) == len(diam) == len(ids) == n):
        raise ValueError(f"lat_deg, lon_deg, diameter_m, ids: expected equal lengths, got {n}, {len(lon)}, "
                         f"{len(diam)}, {len(ids)}")
    if not (np.isfinite(lat).all() and np.isfinite(lon).all() and np.isfinite(diam).all()):
        raise ValueError("lat_deg, lon_deg, diameter_m: expected finite values, got NaN or inf")
    if n and np.abs(lat).max() > 90.0:
        raise ValueError(f"lat_deg: expected latitudes in [-90, 90], got {lat[np.argmax(np.abs(lat))]}")
    if n and diam.min() <= 0.0:
        raise ValueError(f"diameter_m: expected values > 0, got minimum {diam.min()}")
    if not (math.isfinite(site_lat_deg) and abs(site_lat_deg) <= 90.0 and math.isfinite(site_lon_deg)):
        raise ValueError(f"site: expected a latitude in [-90, 90] and a finite longitude, got "
                         f"({site_lat_deg}, {site_lon_deg})")
    if not (math.isfinite(body_radius_m) and body_radius_m > 0.0):
        raise ValueError(f"body_radius_m: expected a radius > 0, got {body_radius_m}")
    if max_distance_m is not None and not (math.isfinite(max_distance_m) and max_distance_m > 0.0):
        raise ValueError(f"max_distance_m: expected a distance > 0, got {max_distance_m}")
    up = _unit_vectors(lat, lon)
    phi0, lam0 = math.radians(site_lat_deg), math.radians(site_lon_deg)
    # The site's east, north and up axes in body-fixed coordinates, as rows: world = enu @ body.
    enu = np.array([[-math.sin(lam0), math.cos(lam0), 0.0],
                    [-math.sin(phi0) * math.cos(lam0), -math.sin(phi0) * math.sin(lam0), math.cos(phi0)],
                    _unit_vectors(np.array([site_lat_deg]), np.array([site_lon_deg]))[0]])
    normals = up @ enu.T
    angle = np.arccos(np.clip(normals[:, 2], -1.0, 1.0))
    limit = math.radians(MAX_SITE_ANGLE_DEG)
    if max_distance_m is not None:
        limit = min(limit, max_distance_m / body_radius_m)
    keep = angle <= limit
    centers = body_radius_m * (normals[keep] - [0.0, 0.0, 1.0])
    return Catalogue(ids[keep], centers, normals[keep], diam[keep] / 2.0)


def _unit_vectors(lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """Body-fixed unit vectors (N, 3) of planetocentric latitudes and east longitudes (deg)."""
    phi, lam = np.radians(lat_deg), np.radians(lon_deg)
    return np.column_stack([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)])
