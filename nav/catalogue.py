"""The crater catalogue: rim circles in world metres, read from CONTRACT.md's ``craters.csv``."""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .conics import plane_conics, project_crater_ellipses
from .csvfile import numbers, read_rows
from .types import Crater, set_read_only_fields

__all__ = ["Catalogue", "read_catalogue_csv", "REQUIRED_COLUMNS"]

REQUIRED_COLUMNS = ("id", "x", "y", "z", "diameter", "nx", "ny", "nz")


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
    values = numbers(path, rows, REQUIRED_COLUMNS[1:])
    raw_ids = [(row["id"] or "").strip() for row in rows]
    try:
        ids = np.array([int(s) for s in raw_ids], dtype=np.int64)
    except ValueError:
        ids = np.array(raw_ids, dtype=str)
    try:
        return Catalogue(ids, values[:, 0:3], values[:, 4:7], values[:, 3] / 2.0)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
