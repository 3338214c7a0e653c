"""Catalogues from planetary latitudes and longitudes (nav.catalogue), written and read as craters.csv."""

import math

import numpy as np
import pytest

from craternav.nav.catalogue import (BODY_RADII_M, Catalogue, catalogue_from_latlon, read_catalogue_csv,
                                     read_latlon_csv, write_catalogue_csv)
from craternav.nav.crlb import rotation_angle
from craternav.nav.identify import CatalogueIndex, identify
from craternav.nav.synthetic import nadir_pose, synthetic_catalogue, synthetic_detections
from craternav.nav.types import Camera
from craternav.scenes.cli import main

MOON = BODY_RADII_M["moon"]
K = Camera.table1().K


def _body_fixed(lat_deg, lon_deg):
    phi, lam = np.radians(lat_deg), np.radians(lon_deg)
    return MOON * np.column_stack([np.cos(phi) * np.cos(lam), np.cos(phi) * np.sin(lam), np.sin(phi)])


def test_rims_sit_on_the_sphere_in_the_sites_east_north_up_frame():
    lat = np.array([30.0, 30.1, 30.0, 29.5, 31.0])
    lon = np.array([200.0, 200.0, 200.2, 199.0, 201.5])
    cat = catalogue_from_latlon(lat, lon, [500.0, 800.0, 300.0, 2000.0, 900.0], 30.0, 200.0, MOON)
    assert cat.ids.tolist() == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(cat.centers[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(cat.normals[0], [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(cat.radii, [250.0, 400.0, 150.0, 1000.0, 450.0])
    # 0.1 deg due north: y = R sin(0.1 deg), the sphere's drop below the site's horizontal, the rim tilted north.
    d = math.radians(0.1)
    np.testing.assert_allclose(cat.centers[1], [0.0, MOON * math.sin(d), MOON * (math.cos(d) - 1.0)], atol=1e-6)
    np.testing.assert_allclose(cat.normals[1], [0.0, math.sin(d), math.cos(d)], atol=1e-12)
    assert cat.centers[2, 0] > 0 and abs(cat.centers[2, 1]) < 0.01 * cat.centers[2, 0]  # due east
    assert cat.centers[3, 0] < 0 and cat.centers[3, 1] < 0  # south-west
    # A rigid map of the sphere: every distance between rim centres is kept, and the normals point away from
    # the body's centre, which lies R below the site.
    body = _body_fixed(lat, lon)
    np.testing.assert_allclose(np.linalg.norm(cat.centers[:, None] - cat.centers[None], axis=2),
                               np.linalg.norm(body[:, None] - body[None], axis=2), atol=1e-6)
    np.testing.assert_allclose(cat.normals, (cat.centers + [0, 0, MOON]) / MOON, atol=1e-12)


def test_longitudes_in_any_range_and_the_distance_limits():
    a = catalogue_from_latlon([0.0, 0.2], [10.0, 10.0], [100.0, 100.0], 0.0, 370.0, MOON)
    b = catalogue_from_latlon([0.0, 0.2], [-350.0, 10.0], [100.0, 100.0], 0.0, 10.0, MOON)
    np.testing.assert_allclose(a.centers, b.centers, atol=1e-6)
    # 0.2 deg is 6.06 km on the Moon; the far side is never kept (a rim seen edge-on, or from below).
    near = catalogue_from_latlon([0.0, 0.2, 0.0, 50.0, 70.0], [10.0, 10.0, 190.0, 10.0, 10.0], [100.0] * 5, 0.0, 10.0,
                                 MOON, ids=["a", "b", "c", "d", "e"], max_distance_m=6000.0)
    assert near.ids.tolist() == ["a"]
    assert catalogue_from_latlon([0.0, 0.2, 0.0, 50.0, 70.0], [10.0, 10.0, 190.0, 10.0, 10.0], [100.0] * 5, 0.0,
                                 10.0, MOON).ids.tolist() == [0, 1, 3]


@pytest.mark.parametrize("kwargs, match", [
    (dict(lat_deg=[91.0]), r"^lat_deg: expected latitudes in \[-90, 90\], got 91"),
    (dict(diameter_m=[0.0]), r"^diameter_m: expected values > 0"),
    (dict(lon_deg=[np.nan]), r"expected finite values"),
    (dict(lon_deg=[1.0, 2.0]), r"expected equal lengths, got 1, 2, 1, 1"),
    (dict(site_lat_deg=-95.0), r"^site: expected a latitude in \[-90, 90\]"),
    (dict(body_radius_m=0.0), r"^body_radius_m: expected a radius > 0"),
    (dict(max_distance_m=-1.0), r"^max_distance_m: expected a distance > 0"),
])
def test_bad_catalogue_input_is_named(kwargs, match):
    args = dict(lat_deg=[1.0], lon_deg=[2.0], diameter_m=[100.0], site_lat_deg=1.0, site_lon_deg=2.0,
                body_radius_m=MOON) | kwargs
    with pytest.raises(ValueError, match=match):
        catalogue_from_latlon(**args)


def test_identification_and_pose_on_a_curved_body_need_the_curvature():
    """Craters over 32 km of the Moon at 30 deg latitude: 143 m below the site's horizontal at the edges. With
    the converted catalogue, lost in space gives the pose to 0.15 % of altitude; a flat map of the same craters
    (x, y along the ground, z = 0, normals up) is more than twice as far off, or gets no pose."""
    flat = synthetic_catalogue(3000, half_extent_m=16_000.0, seed=11)
    lat = 30.0 + np.degrees(flat.centers[:, 1] / MOON)
    lon = 200.0 + np.degrees(flat.centers[:, 0] / (MOON * math.cos(math.radians(30.0))))
    curved = catalogue_from_latlon(lat, lon, 2 * flat.radii, 30.0, 200.0, MOON)
    assert len(curved) == 3000 and curved.centers[:, 2].min() < -100.0
    rng = np.random.default_rng(1)
    indexes = CatalogueIndex(curved), CatalogueIndex(flat)
    for k in range(2):
        altitude = rng.uniform(4000.0, 8000.0)
        R, _ = nadir_pose(altitude, rng.uniform(0, 20), rng.uniform(-180, 180))
        position = np.r_[rng.uniform(-11_000, 11_000, 2), altitude]
        det, truth = synthetic_detections(curved, K, R, -R @ position, sigma_px=0.3, seed=k)
        res, res_flat = (identify(det, index, K, seed=k) for index in indexes)
        assert res.ok, res.reason
        assert np.mean(truth[res.detection_index] == res.catalogue_index) >= 0.95
        error = np.linalg.norm(res.pose.position - position)
        assert error < 0.0015 * altitude and np.degrees(rotation_angle(res.pose.R, R)) < 0.1
        assert not res_flat.ok or np.linalg.norm(res_flat.pose.position - position) > 2 * error


def test_write_and_read_a_catalogue_with_string_ids(tmp_path):
    cat = catalogue_from_latlon([0.0, 0.1], [10.0, 10.1], [1200.0, 800.0], 0.0, 10.0, MOON, ids=["A-1", "A-2"])
    path = tmp_path / "craters.csv"
    write_catalogue_csv(path, cat, {"lat_deg": [0.0, 0.1]})
    assert path.read_text().splitlines()[0] == "id,x,y,z,diameter,nx,ny,nz,lat_deg"
    back = read_catalogue_csv(path)
    assert back.ids.tolist() == ["A-1", "A-2"]
    np.testing.assert_allclose(back.centers, cat.centers)
    np.testing.assert_allclose(back.normals, cat.normals)
    np.testing.assert_allclose(back.radii, cat.radii)
    assert [p.name for p in tmp_path.iterdir()] == ["craters.csv"]
    with pytest.raises(ValueError, match=r"^extra\['lat_deg'\]: expected 2 values, got 1"):
        write_catalogue_csv(path, cat, {"lat_deg": [0.0]})
    with pytest.raises(ValueError, match="expected a Catalogue"):
        write_catalogue_csv(path, "craters")


def test_read_latlon_csv_names_the_file_and_column(tmp_path):
    path = tmp_path / "robbins.csv"
    path.write_text("CRATER_ID,LAT_CIRC_IMG,LON_CIRC_IMG,DIAM_CIRC_IMG\n00-1-1,1.5,20.0,2.5\n00-1-2,1.6,x,1.0\n")
    columns = ("CRATER_ID", "LAT_CIRC_IMG", "LON_CIRC_IMG", "DIAM_CIRC_IMG")
    with pytest.raises(ValueError, match=r"robbins\.csv: row 3, column LON_CIRC_IMG: expected a number, got 'x'"):
        read_latlon_csv(path, columns)
    with pytest.raises(ValueError, match=r"robbins\.csv: expected columns id,lat,lon,diameter_km, missing id"):
        read_latlon_csv(path)
    path.write_text("CRATER_ID,LAT_CIRC_IMG,LON_CIRC_IMG,DIAM_CIRC_IMG\n00-1-1,1.5,20.0,2.5\n00-1-2,-90.5,0,1\n")
    with pytest.raises(ValueError, match=r"robbins\.csv: row 3, column LAT_CIRC_IMG: expected a latitude in "
                                         r"\[-90, 90\] deg, got '-90.5'"):
        read_latlon_csv(path, columns)
    path.write_text("CRATER_ID,LAT_CIRC_IMG,LON_CIRC_IMG,DIAM_CIRC_IMG\n00-1-1,1.5,20.0,2.5\n")
    ids, lat, lon, diameter_m = read_latlon_csv(path, columns)
    assert ids.tolist() == ["00-1-1"] and lat.tolist() == [1.5] and lon.tolist() == [20.0]
    assert diameter_m.tolist() == [2500.0]


def test_cli_catalogue_converts_a_planetary_table(tmp_path, capsys):
    table = tmp_path / "latlon.csv"
    table.write_text("id,lat,lon,diameter_km\n7,-10.0,45.0,3.0\n8,-10.05,45.0,1.0\n9,20.0,45.0,1.0\n")
    out = tmp_path / "craters.csv"
    assert main(["catalogue", str(table), "--site", "-10", "45", "--body", "mars", "--within-km", "100",
                 "--out", str(out)]) == 0
    assert "2 of 3 craters within 100 km of (-10, 45) deg" in capsys.readouterr().out
    cat = read_catalogue_csv(out)
    assert cat.ids.tolist() == [7, 8]
    d = math.radians(0.05)
    np.testing.assert_allclose(cat.centers[1], [0.0, -BODY_RADII_M["mars"] * math.sin(d),
                                                BODY_RADII_M["mars"] * (math.cos(d) - 1.0)], atol=1e-6)
    assert isinstance(cat, Catalogue) and cat.radii.tolist() == [1500.0, 500.0]
    for argv, message in [
        (["--site", "95", "45", "--body", "moon", "--within-km", "5"],
         "--site: expected a latitude in [-90, 90] deg, got 95"),
        (["--site", "-12", "45", "--body", "mars", "--within-km", "1"],
         "latlon.csv: expected craters within 1 km of (-12, 45) deg, got none of 3"),
        (["--site", "0", "45", "--body-radius-km", "100", "--within-km", "5", "--columns", "id", "lat", "lon", "d"],
         "latlon.csv: expected columns id,lat,lon,d, missing d"),
        (["--site", "0", "45", "--body", "moon", "--within-km", "2000"],
         "--within-km: expected at most 1819 km (60 deg of arc"),
    ]:
        assert main(["catalogue", str(table), "--out", str(tmp_path / "other.csv"), *argv]) == 2
        assert message in capsys.readouterr().err
        assert not (tmp_path / "other.csv").exists()


def test_csv_tables_take_a_byte_order_mark_and_name_a_file_that_is_not_text(tmp_path):
    from craternav.nav.csvfile import read_rows

    (tmp_path / "bom.csv").write_bytes("\ufeffid,x\n1,2\n".encode("utf-8"))
    assert read_rows(tmp_path / "bom.csv", ("id", "x")) == [{"id": "1", "x": "2"}]
    (tmp_path / "bin.csv").write_bytes(b"id,x\n\xf9\xfa,1\n")
    with pytest.raises(ValueError, match=r"bin\.csv: expected CSV text, got bytes that are not UTF-8"):
        read_rows(tmp_path / "bin.csv", ("id", "x"))


def test_max_distance_is_the_great_circle_distance_from_the_site():
    """Rows beyond max_distance_m along the sphere from the site are left out: craters due north and due east at 0.97
    and 1.03 times that distance (an arc of distance / R) are kept and dropped."""
    limit = 20_000.0
    arc = np.degrees(np.array([0.97, 1.03]) * limit / MOON)
    site_lat, site_lon = 30.0, 200.0
    # Due east along the great circle through the site: on the sphere, not along the parallel of latitude.
    site = np.array([math.cos(math.radians(site_lat)), 0.0, math.sin(math.radians(site_lat))])  # at lon 0 + site_lon
    lats, lons = [], []
    for a in np.radians(arc):
        v = np.cos(a) * site + np.sin(a) * np.array([0.0, 1.0, 0.0])  # turned from the site towards east
        lats.append(math.degrees(math.asin(v[2])))
        lons.append(site_lon + math.degrees(math.atan2(v[1], v[0])))
    lat = np.r_[site_lat + arc, lats]
    lon = np.r_[[site_lon, site_lon], lons]
    cat = catalogue_from_latlon(lat, lon, [100.0] * 4, site_lat, site_lon, MOON, ids=["n97", "n103", "e97", "e103"],
                                max_distance_m=limit)
    assert cat.ids.tolist() == ["n97", "e97"]
