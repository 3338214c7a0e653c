"""Terrain files: GeoTIFF, CSVs, PLY, JSON; round trip, byte-identical determinism, atomic writing; the mesh."""

from __future__ import annotations

import json

import numpy as np
import pytest
import tifffile
import trimesh

from craternav.terrain import COLUMNS, CraterCatalogue, TerrainParams, generate, read_terrain, write_terrain
from craternav.terrain import io as terrain_io

PARAMS = TerrainParams(size_px=128, min_diameter_m=8.0)


@pytest.fixture(scope="module")
def tile():
    return generate(PARAMS, seed=21)


@pytest.fixture(scope="module")
def written(tile, tmp_path_factory):
    return write_terrain(tile, tmp_path_factory.mktemp("terrain") / "out")


def test_files_exist_and_contract_columns(written, tile):
    for name in ("dem.tif", "craters.csv", "craters_all.csv", "terrain.ply", "terrain.json", "hillshade.png"):
        assert (written / name).is_file()
    assert not [p for p in written.iterdir() if p.name.startswith(".")]
    header = (written / "craters.csv").read_text().splitlines()[0].split(",")
    assert header[:8] == ["id", "x", "y", "z", "diameter", "nx", "ny", "nz"]
    rows = (written / "craters.csv").read_text().splitlines()[1:]
    assert len(rows) == int(tile.catalogue.surviving.sum()) > 0
    assert len((written / "craters_all.csv").read_text().splitlines()) == len(tile.catalogue) + 1


def test_geotiff_is_georeferenced_float32(written, tile):
    with tifffile.TiffFile(written / "dem.tif") as tif:
        assert tif.is_geotiff
        geo = tif.geotiff_metadata
        page = tif.pages[0]
        assert page.dtype == np.float32 and page.shape == tile.dem.shape
        np.testing.assert_array_equal(page.asarray(), tile.dem)
    sp = tile.spacing_m
    np.testing.assert_allclose(geo["ModelPixelScale"][:2], [sp, sp])
    x0, y0 = tile.origin_m
    np.testing.assert_allclose(geo["ModelTiepoint"][3:5], [x0 - sp / 2, y0 + sp / 2])
    assert geo["GTRasterTypeGeoKey"] == 1 and geo["ProjLinearUnitsGeoKey"] == 9001
    # The tile is centred on world (0, 0).
    assert x0 == pytest.approx(-(tile.dem.shape[1] - 1) / 2 * sp) and y0 == pytest.approx(-x0)


def test_round_trip(written, tile):
    back = read_terrain(written)
    assert back.params == tile.params and back.seed == tile.seed
    assert back.origin_m == pytest.approx(tile.origin_m) and back.spacing_m == tile.spacing_m
    np.testing.assert_array_equal(back.dem, tile.dem)
    for name in COLUMNS:
        a, b = getattr(back.catalogue, name), getattr(tile.catalogue, name)
        if a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9, equal_nan=True)
        else:
            np.testing.assert_array_equal(a, b)
    meta = json.loads((written / "terrain.json").read_text())
    assert meta["seed"] == 21 and meta["params"]["size_px"] == 128
    assert {"numpy", "scipy", "tifffile", "trimesh", "python", "craternav"} <= set(meta["versions"])


def test_ply_is_the_mesh(written, tile):
    mesh = trimesh.load(written / "terrain.ply", process=False)
    v, f = tile.mesh_arrays()
    np.testing.assert_array_equal(np.asarray(mesh.vertices, np.float32), v)
    np.testing.assert_array_equal(mesh.faces, f)


def test_same_seed_identical_files_other_seed_differs(written, tile, tmp_path):
    again = write_terrain(generate(PARAMS, seed=21), tmp_path / "again")
    for name in ("dem.tif", "craters.csv", "craters_all.csv", "terrain.ply"):
        assert (again / name).read_bytes() == (written / name).read_bytes(), name
    other = write_terrain(generate(PARAMS, seed=22), tmp_path / "other")
    for name in ("dem.tif", "craters.csv"):
        assert (other / name).read_bytes() != (written / name).read_bytes(), name


def test_failed_write_leaves_folder_untouched(tile, tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "dem.tif").write_bytes(b"previous")

    def broken_ply(path, terrain):
        path.write_bytes(b"ply\npartial")
        raise OSError("disk full")

    monkeypatch.setattr(terrain_io, "_write_ply", broken_ply)
    with pytest.raises(OSError, match="disk full"):
        write_terrain(tile, out)
    assert sorted(p.name for p in out.iterdir()) == ["dem.tif"]
    assert (out / "dem.tif").read_bytes() == b"previous"


def test_bad_io_arguments(tmp_path):
    with pytest.raises(ValueError, match="^terrain: expected"):
        write_terrain("not a terrain", tmp_path)
    with pytest.raises(ValueError, match="^out_dir: expected"):
        read_terrain(tmp_path / "missing")
    with pytest.raises(ValueError, match="^craters.csv: expected the header"):
        CraterCatalogue.from_csv("a,b\n1,2\n")


def test_mesh_follows_grid_convention(tile):
    v, f = tile.mesh_arrays()
    h, w = tile.dem.shape
    assert v.shape == (h * w, 3) and v.dtype == np.float32
    assert f.shape == (2 * (h - 1) * (w - 1), 3) and f.dtype == np.int32
    x0, y0 = tile.origin_m
    sp = tile.spacing_m
    # dem[i, j] sits at x = x0 + j sp, y = y0 - i sp: row 0 is north.
    i, j = 7, 11
    np.testing.assert_allclose(v[i * w + j], [x0 + j * sp, y0 - i * sp, tile.dem[i, j]], rtol=1e-6)
    assert v[0, 1] > v[-1, 1]
    tri = v[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(normals[:, 2] > 0)
    mesh = tile.to_trimesh()
    assert len(mesh.vertices) == h * w and len(mesh.faces) == len(f)


def test_height_at_is_bilinear(tile):
    x0, y0 = tile.origin_m
    sp = tile.spacing_m
    assert tile.height_at(x0 + 3 * sp, y0 - 5 * sp) == pytest.approx(tile.dem[5, 3])
    mid = tile.height_at(x0 + 3.5 * sp, y0 - 5.5 * sp)
    assert mid == pytest.approx(tile.dem[5:7, 3:5].astype(float).mean(), rel=1e-6)
    assert np.isnan(tile.height_at(x0 - sp, y0))


# --- second-round checks: the preview's Sun, the PLY's row blocks, the tile's extent -----------------------------

@pytest.mark.parametrize("azimuth_deg", [0.0, 90.0, 200.0, 315.0])
def test_hillshade_is_lambert_under_a_sun_clockwise_from_north(azimuth_deg):
    """On planes facing north, east, south and west (row 0 north, columns east), hillshade is Lambert's n . s,
    with s = (sin az cos el, cos az cos el, sin el): azimuth clockwise from north, as CONTRACT.md's Sun."""
    sp, slope, el = 2.0, 0.4, 30.0
    n = 24
    x = np.arange(n) * sp                      # east along a row
    y = -np.arange(n)[:, None] * sp            # north: rows run south
    az, e = np.radians(azimuth_deg), np.radians(el)
    sun = np.array([np.sin(az) * np.cos(e), np.cos(az) * np.cos(e), np.sin(e)])
    for fx, fy in [(0, 1), (1, 0), (0, -1), (-1, 0)]:
        dem = (-slope * (fx * x[None, :] + fy * y)).astype(np.float32)  # descends towards (fx, fy)
        normal = np.array([slope * fx, slope * fy, 1.0]) / np.hypot(slope, 1.0)
        want = np.clip(normal @ sun, 0, 1) * 255
        got = terrain_io.hillshade(dem, sp, azimuth_deg, el).astype(float)
        assert np.all(np.abs(got - want) <= 1.0), (fx, fy, got[5, 5], want)


def test_ply_written_in_several_row_blocks_is_the_mesh(tile, tmp_path, monkeypatch):
    """The PLY is streamed a block of DEM rows at a time (256 on real tiles): with blocks of 5 rows over this
    128-row tile it must still be `Terrain.mesh_arrays`' vertices and faces exactly."""
    monkeypatch.setattr(terrain_io, "_PLY_BLOCK_ROWS", 5)
    terrain_io._write_ply(tmp_path / "blocks.ply", tile)
    mesh = trimesh.load(tmp_path / "blocks.ply", process=False)
    v, f = tile.mesh_arrays()
    np.testing.assert_array_equal(np.asarray(mesh.vertices, np.float32), v)
    np.testing.assert_array_equal(mesh.faces, f)


def test_extent_is_the_hull_of_the_cell_centres(tile):
    """``extent_m`` is (xmin, xmax, ymin, ymax) of the cell centres, i.e. of the mesh's vertices; height_at is
    defined on all of it, corners and last row and column included, and NaN just beyond."""
    v, _ = tile.mesh_arrays()
    x_lo, x_hi, y_lo, y_hi = tile.extent_m
    np.testing.assert_allclose([x_lo, x_hi, y_lo, y_hi], [v[:, 0].min(), v[:, 0].max(), v[:, 1].min(), v[:, 1].max()],
                               rtol=0, atol=1e-4)
    corners = tile.height_at([x_lo, x_hi, x_lo, x_hi], [y_hi, y_hi, y_lo, y_lo])
    np.testing.assert_allclose(corners, tile.dem[[0, 0, -1, -1], [0, -1, 0, -1]], rtol=1e-6)
    sp = tile.spacing_m
    assert tile.height_at(x_hi - 0.25 * sp, y_lo) == pytest.approx(0.75 * tile.dem[-1, -1] + 0.25 * tile.dem[-1, -2])
    beyond = tile.height_at([x_hi + 1e-3, x_lo, x_lo - 1e-3, x_lo], [y_lo, y_lo - 1e-3, y_hi, y_hi + 1e-3])
    assert np.all(np.isnan(beyond))
