"""Loaders: the embedded Jacksboro DEM, resampling, DTED / GeoTIFF via rasterio, HDF5, void fill."""

import h5py
import numpy as np
import pytest
import rasterio
from matplotlib import cbook
from rasterio.transform import Affine

from tanjax.terrain import (
    fill_voids,
    geographic_map,
    height,
    jacksboro,
    load_map,
    load_raster,
    metric_map,
    resample,
    save_map,
)


def north_up(west, north, dx, dy):
    """The affine transform of a north-up raster (rasterio's from_origin, without its warning)."""
    return Affine(dx, 0.0, west, 0.0, -dy, north)


DEG = np.deg2rad(1.0)
ATOL_DEG = 1e-12  # "exact": the rounding of a few degree-sized sums (1e-7 m on the ground)


def assert_georef(m, lat0_deg, lon0_deg, dlat_deg, dlon_deg):
    np.testing.assert_allclose(np.rad2deg([m.lat0, m.lon0]), [lat0_deg, lon0_deg], rtol=0, atol=ATOL_DEG)
    np.testing.assert_allclose(np.rad2deg([m.dlat, m.dlon]), [dlat_deg, dlon_deg], rtol=1e-13, atol=0)


def test_jacksboro_orientation_bounds_and_cell_centres():
    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")
    m = jacksboro()
    assert m.shape == (344, 403)
    # Bounds are cell edges; the south-west cell centre is half a 3" cell inside them.
    assert_georef(m, 36.44625 + 1.5 / 3600, -84.41375 + 1.5 / 3600, 3 / 3600, 3 / 3600)
    north_edge = np.rad2deg(m.lat0 + (m.shape[0] - 0.5) * m.dlat)
    east_edge = np.rad2deg(m.lon0 + (m.shape[1] - 0.5) * m.dlon)
    np.testing.assert_allclose([north_edge, east_edge], [dem["ymin"], dem["xmax"]], rtol=0, atol=1e-9)
    # File row 0 is the north edge: the map's last row.
    elevation = dem["elevation"].astype(float)
    np.testing.assert_array_equal(m.heights, elevation[::-1])
    # Geography as a guard on that reading: the dissected Cumberland Mountains (up to 1076 m)
    # fill the south-west, the valley beyond the NW-SE Jacksboro fault the south-east.
    h = np.asarray(m.heights)
    sw, se = h[:172, :200].mean(), h[:172, 203:].mean()
    assert sw > se + 200.0
    assert h.max() == 1076.0 and np.unravel_index(h.argmax(), h.shape)[0] < 172


def test_jacksboro_resampled_to_one_arcsecond_keeps_the_original_posts():
    m3 = jacksboro()
    m1 = jacksboro(resample_arcsec=1.0)
    assert m1.shape == (3 * 343 + 1, 3 * 402 + 1)
    assert_georef(m1, np.rad2deg(m3.lat0), np.rad2deg(m3.lon0), 1 / 3600, 1 / 3600)
    np.testing.assert_allclose(np.asarray(m1.heights)[::3, ::3], m3.heights, rtol=0, atol=1e-9)
    np.testing.assert_allclose(m1.spacing_m, np.asarray(m3.spacing_m) / 3, rtol=1e-12)


def test_resample_is_exact_on_quadratic_surfaces():
    # Bicubic (Catmull-Rom with Keys' edges) reproduces quadratics, so the resampled grid
    # equals the surface at its own nodes, edges included.
    f = lambda r, c: 500.0 + 3.0 * r - 2.0 * c + 0.1 * r * r + 0.05 * r * c - 0.02 * c * c
    r, c = np.mgrid[0:12, 0:15].astype(float)
    m = geographic_map(f(r, c), 36.0 * DEG, -84.0 * DEG, 3 / 3600 * DEG, 3 / 3600 * DEG)
    m2 = resample(m, 1.25)  # 12 x 15 cells of 3" -> floor(11 * 3 / 1.25) + 1 = 27 rows
    assert m2.shape == (27, 34)
    rr, cc = np.mgrid[0:27, 0:34] * (1.25 / 3)
    np.testing.assert_allclose(m2.heights, f(rr, cc), rtol=0, atol=1e-9)


def write_dted(path, heights, south_deg, west_deg, void=None):
    """A DTED level 0 tile (121 x 121 posts, 30"), rows north-first as on file."""
    d = 1 / 120
    transform = north_up(west_deg - d / 2, south_deg + 1 + d / 2, d, d)
    data = np.array(heights[::-1], dtype=np.int16)
    if void is not None:
        data[void] = -32767
    with rasterio.open(
        path,
        "w",
        driver="DTED",
        width=121,
        height=121,
        count=1,
        dtype="int16",
        crs="EPSG:4326",
        transform=transform,
        nodata=-32767,
    ) as ds:
        ds.write(data, 1)


def dted_plane():
    r, c = np.mgrid[0:121, 0:121]
    return 200 + 2 * r + 3 * c  # integer heights, rows north from the south edge


def test_dted_round_trips_the_georeferencing_and_heights(tmp_path):
    path = tmp_path / "n36_w085.dt0"
    h = dted_plane()
    write_dted(path, h, 36, -85)
    m = load_raster(path)
    assert m.shape == (121, 121)
    assert_georef(m, 36.0, -85.0, 30 / 3600, 30 / 3600)  # posts: SW post on the integer degree
    np.testing.assert_array_equal(m.heights, h)
    # Sampling at a post's coordinates returns the post.
    v, ok = height(m, (36.0 + 57 * 30 / 3600) * DEG, (-85.0 + 11 * 30 / 3600) * DEG)
    assert bool(ok)
    np.testing.assert_allclose(v, h[57, 11], rtol=0, atol=1e-9)  # row/col rounding ~1e-15 cell


def test_dted_voids_raise_fill_or_stay_off_map(tmp_path):
    path = tmp_path / "n36_w085.dt0"
    h = dted_plane()
    write_dted(path, h, 36, -85, void=(slice(40, 44), slice(60, 63)))  # file rows 40..43
    with pytest.raises(ValueError, match="12 void"):
        load_raster(path)
    filled = load_raster(path, nodata="fill")
    # harmonic fill is exact on a plane (linear functions solve the discrete Laplace equation)
    np.testing.assert_allclose(filled.heights, h, rtol=0, atol=1e-9)
    kept = load_raster(path, nodata="nan")
    void_rows = 120 - np.arange(40, 44)
    assert np.all(np.isnan(np.asarray(kept.heights)[void_rows][:, 60:63]))
    _, ok = height(kept, kept.lat0 + 78.5 * kept.dlat, kept.lon0 + 61.5 * kept.dlon)
    assert not bool(ok)
    with pytest.raises(ValueError, match="nodata must be"):
        load_raster(path, nodata="zero")


def write_geotiff(path, data_north_first, transform, crs="EPSG:4326", nodata=-9999.0):
    with rasterio.open(
        path,
        "w",
        driver="GTiff",
        width=data_north_first.shape[1],
        height=data_north_first.shape[0],
        count=1,
        dtype="float32",
        crs=crs,
        transform=transform,
        nodata=nodata,
    ) as ds:
        ds.write(data_north_first.astype(np.float32), 1)


def test_geotiff_round_trips_the_georeferencing_in_both_row_orders(tmp_path):
    rng = np.random.default_rng(0)
    rows, cols = 30, 40
    dy, dx = 1.5 / 3600, 2.0 / 3600
    west, north = -84.4, 36.7
    data = rng.normal(500.0, 50.0, (rows, cols)).astype(np.float32)  # row 0 = north
    write_geotiff(tmp_path / "north_up.tif", data, north_up(west, north, dx, dy))
    south = north - rows * dy
    write_geotiff(tmp_path / "south_up.tif", data[::-1], Affine(dx, 0, west, 0, dy, south))
    for name in ("north_up.tif", "south_up.tif"):
        m = load_raster(tmp_path / name)
        assert_georef(m, south + 0.5 * dy, west + 0.5 * dx, dy, dx)
        np.testing.assert_array_equal(m.heights, data[::-1].astype(np.float64))
    # The pixel centre of file pixel (i, j) samples to that pixel.
    i, j = 7, 23
    v, _ = height(m, (north - (i + 0.5) * dy) * DEG, (west + (j + 0.5) * dx) * DEG)
    np.testing.assert_allclose(v, data[i, j], rtol=0, atol=1e-6)


def test_geotiff_nodata_and_projected_crs_errors(tmp_path):
    data = np.full((10, 12), 321.0)
    data[3, 4] = -9999.0
    write_geotiff(tmp_path / "void.tif", data, north_up(-84.0, 36.0, 1 / 3600, 1 / 3600))
    with pytest.raises(ValueError, match="1 void"):
        load_raster(tmp_path / "void.tif")
    np.testing.assert_allclose(load_raster(tmp_path / "void.tif", nodata="fill").heights, 321.0, rtol=0, atol=1e-9)
    write_geotiff(tmp_path / "utm.tif", data, north_up(500000.0, 4000000.0, 30.0, 30.0), crs="EPSG:32616")
    with pytest.raises(ValueError, match="not geographic"):
        load_raster(tmp_path / "utm.tif")


@pytest.mark.parametrize("kind", ["geographic", "metric"])
def test_hdf5_round_trip_is_bitwise(tmp_path, kind):
    rng = np.random.default_rng(1)
    h = rng.normal(400.0, 30.0, (17, 23))
    if kind == "geographic":
        m = geographic_map(h, 36.5 * DEG, -84.3 * DEG, 1 / 3600 * DEG, 1.5 / 3600 * DEG)
    else:
        m = metric_map(h, 36.6 * DEG, -84.25 * DEG, 30.0, 25.0, first_ne_m=(-240.0, -275.0))
    path = tmp_path / "map.h5"
    save_map(m, path)
    save_map(m, path)  # overwriting goes through a temporary name as well
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.h5"]
    back = load_map(path)
    for a, b in zip(m, back):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with h5py.File(path) as f:
        assert f.attrs["format"] == "tanjax.terrain" and f.attrs["version"] == 1


def test_hdf5_rejects_other_files(tmp_path):
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.attrs["format"] = "tanjax.results"
    with pytest.raises(ValueError, match="not a tanjax terrain file"):
        load_map(path)


def test_fill_voids_is_harmonic():
    r, c = np.mgrid[0:20, 0:30].astype(float)
    plane = 3.0 + 0.5 * r - 0.2 * c
    h = plane.copy()
    h[5:9, 10:15] = np.nan
    h[12, 20] = np.nan
    np.testing.assert_allclose(fill_voids(h), plane, rtol=0, atol=1e-9)
    # On an edge the stencil loses a neighbour; each filled cell is still the mean of its
    # grid neighbours (the discrete Laplace equation holds on the void).
    h = plane.copy()
    h[0, 3:6] = np.nan
    f = fill_voids(h)
    for j in range(3, 6):
        np.testing.assert_allclose(f[0, j], (f[1, j] + f[0, j - 1] + f[0, j + 1]) / 3, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="every cell is void"):
        fill_voids(np.full((3, 3), np.nan))
