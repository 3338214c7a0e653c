"""CONTRACT.md's terrain files, written whole or not at all, and read back.

``dem.tif``: float32 GeoTIFF (ModelPixelScale, ModelTiepoint and GeoKeyDirectory tags: a user-defined projected
frame in metres, pixel-is-area) so that GIS tools open it. ``craters.csv``: the surviving craters (the navigation
map; every row is a rim on the DEM). ``craters_all.csv``: every drawn crater with its destroyed/erased flags.
``terrain.ply``: the mesh (binary little-endian PLY, streamed in row blocks so that large tiles never hold the
whole mesh in memory; trimesh reads it back exactly). ``terrain.json``: every parameter, the seed, the grid and
the software versions. ``hillshade.png``: a preview.

References
----------
Ritter, N., & Ruth, M. (2000). GeoTIFF Format Specification, revision 1.0, sec. 2.6 (tags 33550, 33922, 34735)
    and 6.3 (geokey codes).
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import uuid
from pathlib import Path

import numpy as np

from .catalogue import CraterCatalogue
from .generate import Terrain
from .params import TerrainParams

__all__ = ["write_terrain", "read_terrain", "hillshade", "TERRAIN_FILES", "FORMAT"]

FORMAT = "craternav.terrain/1"
TERRAIN_FILES = ("dem.tif", "craters.csv", "craters_all.csv", "terrain.ply", "terrain.json")

_PIXEL_SCALE, _TIEPOINT, _GEOKEYS = 33550, 33922, 34735
# GeoKeyDirectory: version 1.1.0, 4 keys: projected model, pixel-is-area, user-defined projected CS, metres.
_GEOKEY_DIRECTORY = (1, 1, 0, 4, 1024, 0, 1, 1, 1025, 0, 1, 1, 3072, 0, 1, 32767, 3076, 0, 1, 9001)


def _versions() -> dict[str, str]:
    import importlib.metadata as md

    import scipy
    import tifffile
    import trimesh

    try:
        own = md.version("craternav")
    except md.PackageNotFoundError:
        own = "unknown"
    return {"craternav": own, "python": platform.python_version(), "numpy": np.__version__,
            "scipy": scipy.__version__, "tifffile": tifffile.__version__, "trimesh": trimesh.__version__}


def hillshade(dem: np.ndarray, spacing_m: float, azimuth_deg: float = 315.0, elevation_deg: float = 30.0):
    """Lambertian shading of the DEM under a sun at the given azimuth (clockwise from north) and elevation, uint8.

    References
    ----------
    Horn, B. K. P. (1981). Hill shading and the reflectance map. *Proc. IEEE* 69(1), 14-47.
    """
    gy, gx = np.gradient(dem.astype(np.float32), spacing_m)
    # Rows run south, so the northward slope is -d/drow.
    nx, ny = -gx, gy
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    sun = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)], np.float32)
    shade = (nx * sun[0] + ny * sun[1] + sun[2]) / np.sqrt(nx * nx + ny * ny + 1)
    return (np.clip(shade, 0, 1) * 255).astype(np.uint8)


_PLY_BLOCK_ROWS = 256


def _write_ply(path: Path, terrain: Terrain) -> None:
    """Binary PLY of `Terrain.mesh_arrays`'s vertices and faces, written a block of DEM rows at a time.

    References
    ----------
    Turk, G. (1994). The PLY polygon file format (binary_little_endian, element vertex / face).
    """
    h, w = terrain.dem.shape
    x0, y0 = terrain.origin_m
    n_faces = 2 * (h - 1) * (w - 1)
    header = ("ply\nformat binary_little_endian 1.0\ncomment craternav terrain, world metres\n"
              f"element vertex {h * w}\nproperty float x\nproperty float y\nproperty float z\n"
              f"element face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n")
    xs = (x0 + np.arange(w) * terrain.spacing_m).astype("<f4")
    face_t = np.dtype([("n", "u1"), ("v", "<i4", (3,))])
    with open(path, "wb") as fh:
        fh.write(header.encode("ascii"))
        for i0 in range(0, h, _PLY_BLOCK_ROWS):
            i1 = min(h, i0 + _PLY_BLOCK_ROWS)
            v = np.empty((i1 - i0, w, 3), "<f4")
            v[..., 0] = xs[None, :]
            v[..., 1] = (y0 - np.arange(i0, i1) * terrain.spacing_m).astype("<f4")[:, None]
            v[..., 2] = terrain.dem[i0:i1]
            fh.write(v.tobytes())
        for i0 in range(0, h - 1, _PLY_BLOCK_ROWS):
            i1 = min(h - 1, i0 + _PLY_BLOCK_ROWS)
            nw = (np.arange(i0, i1)[:, None] * w + np.arange(w - 1)[None, :]).astype(np.int32)
            f = np.empty((i1 - i0, w - 1, 2), face_t)
            f["n"] = 3
            # Same winding as Terrain.mesh_arrays: (nw, sw, se) and (nw, se, ne).
            f["v"][..., 0, :] = np.stack([nw, nw + w, nw + w + 1], -1)
            f["v"][..., 1, :] = np.stack([nw, nw + w + 1, nw + 1], -1)
            fh.write(f.tobytes())


def _write_geotiff(path: Path, terrain: Terrain) -> None:
    import tifffile

    sp = terrain.spacing_m
    x0, y0 = terrain.origin_m
    tags = [(_PIXEL_SCALE, "d", 3, (sp, sp, 0.0), True),
            # Raster (0, 0) is the outer corner of cell [0, 0] under pixel-is-area.
            (_TIEPOINT, "d", 6, (0.0, 0.0, 0.0, x0 - sp / 2, y0 + sp / 2, 0.0), True),
            (_GEOKEYS, "H", len(_GEOKEY_DIRECTORY), _GEOKEY_DIRECTORY, True)]
    tifffile.imwrite(path, terrain.dem.astype(np.float32, copy=False), photometric="minisblack", metadata=None,
                     extratags=tags)


def _metadata(terrain: Terrain) -> dict:
    cat = terrain.catalogue
    return {
        "format": FORMAT,
        "seed": terrain.seed,
        "params": dataclasses.asdict(terrain.params),
        "grid": {"shape": list(terrain.dem.shape), "spacing_m": terrain.spacing_m,
                 "origin_m": list(terrain.origin_m),
                 "convention": "dem[i, j] at x = x0 + j*spacing, y = y0 - i*spacing"},
        "craters": {"diameter_range_m": list(terrain.params.diameter_range_m), "drawn": len(cat),
                    "surviving": int(cat.surviving.sum()), "destroyed": int(cat.destroyed.sum()),
                    "erased": int(cat.erased.sum()), "obscured": int(cat.obscured.sum())},
        "versions": _versions(),
    }


def write_terrain(terrain: Terrain, out_dir, *, preview: bool = True) -> Path:
    """Write the terrain files into ``out_dir`` (created if needed), atomically.

    Every file is first written under a temporary name in ``out_dir``; only when all are complete are they
    renamed into place with ``os.replace``, so a failure leaves the folder as it was.

    Parameters
    ----------
    terrain : Terrain
    out_dir : path-like
    preview : bool
        Also write ``hillshade.png``.

    Returns
    -------
    Path
        ``out_dir``.
    """
    if not isinstance(terrain, Terrain):
        raise ValueError(f"terrain: expected a Terrain, got {type(terrain).__name__}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tag = f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    pending: list[tuple[Path, Path]] = []

    def target(name: str) -> Path:
        tmp = out / f".{name}{tag}"
        pending.append((tmp, out / name))
        return tmp

    try:
        _write_geotiff(target("dem.tif"), terrain)
        target("craters.csv").write_text(terrain.catalogue.survivors().to_csv())
        target("craters_all.csv").write_text(terrain.catalogue.to_csv())
        _write_ply(target("terrain.ply"), terrain)
        target("terrain.json").write_text(json.dumps(_metadata(terrain), indent=2, sort_keys=True) + "\n")
        if preview:
            from PIL import Image  # Pillow, installed with matplotlib

            Image.fromarray(hillshade(terrain.dem, terrain.spacing_m)).save(
                target("hillshade.png"), format="PNG", compress_level=1)
    except BaseException:
        for tmp, _ in pending:
            tmp.unlink(missing_ok=True)
        raise
    for tmp, final in pending:
        os.replace(tmp, final)
    return out


def read_terrain(out_dir) -> Terrain:
    """Read a folder written by :func:`write_terrain` back into a `Terrain`.

    Raises
    ------
    ValueError
        If a file is missing or the files disagree with each other.
    """
    import tifffile

    out = Path(out_dir)
    for name in ("dem.tif", "craters_all.csv", "terrain.json"):
        if not (out / name).is_file():
            raise ValueError(f"out_dir: expected {out / name} to exist, got no such file")
    meta = json.loads((out / "terrain.json").read_text())
    if meta.get("format") != FORMAT:
        raise ValueError(f"terrain.json: expected format {FORMAT!r}, got {meta.get('format')!r}")
    params = TerrainParams(**meta["params"])
    with tifffile.TiffFile(out / "dem.tif") as tif:
        page = tif.pages[0]
        dem = page.asarray()
        sx, sy = page.tags[_PIXEL_SCALE].value[:2]
        tie = page.tags[_TIEPOINT].value
    if dem.dtype != np.float32 or dem.shape != (params.size_px, params.size_px):
        raise ValueError(f"dem.tif: expected float32 of shape {(params.size_px,) * 2}, got {dem.dtype} {dem.shape}")
    if not (sx == sy == params.spacing_m):
        raise ValueError(f"dem.tif: expected pixel scale {params.spacing_m}, got ({sx}, {sy})")
    origin = (float(tie[3] + sx / 2), float(tie[4] - sy / 2))
    cat = CraterCatalogue.from_csv((out / "craters_all.csv").read_text())
    return Terrain(dem=dem, spacing_m=float(sx), origin_m=origin, catalogue=cat, params=params,
                   seed=int(meta["seed"]))
