"""TerrainConfig validation, load_terrain for every source, open_map, describe, plot_terrain."""

import dataclasses

import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from tanjax.terrain import (
    SOURCES,
    TerrainConfig,
    TerrainError,
    describe,
    fractal_heights,
    gradient,
    jacksboro,
    load_terrain,
    map_centre,
    open_map,
    paper_terrain2,
    plot_terrain,
    roughness,
    save_map,
)


def north_up(west, north, dx, dy):
    """The affine transform of a north-up raster (rasterio's from_origin, without its warning)."""
    return Affine(dx, 0.0, west, 0.0, -dy, north)


SMALL = dict(size_km=3.0, cell_m=30.0)  # 101 x 101 cells


def test_every_field_has_a_default_and_documented_validation():
    cfg = TerrainConfig()
    assert cfg.source == "jacksboro" and set(SOURCES) >= {"fractal", "ridges", "paper_terrain1"}
    for f in dataclasses.fields(TerrainConfig):
        assert f.default is not dataclasses.MISSING, f.name
        assert "doc" in f.metadata, f.name
        if f.type in (float, int):
            assert "min" in f.metadata, f.name
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 3


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(source="moon"), "terrain.source = 'moon'"),
        (dict(source="file"), "terrain.path: required"),
        (dict(nodata="zero"), "terrain.nodata"),
        (dict(sigma_t_m=-1.0), "terrain.sigma_t_m = -1.0"),
        (dict(hurst=3.0), "terrain.hurst"),
        (dict(source="paper_terrain1", cell_m=10.0), "fixed geometry"),
        (dict(source="ridges", period_m=50.0), "terrain.period_m"),
        (dict(size_km=1000.0, cell_m=1.0), "cells per side"),
    ],
)
def test_bad_values_name_the_key(kwargs, match):
    with pytest.raises(TerrainError, match=match):
        TerrainConfig(**kwargs)


def test_fractal_source_is_driven_by_sigma_and_correlation_length():
    base = dict(source="fractal", seed=4, **SMALL)
    m1 = load_terrain(TerrainConfig(sigma_t_m=10.0, correlation_length_m=300.0, **base))
    m2 = load_terrain(TerrainConfig(sigma_t_m=25.0, correlation_length_m=300.0, **base))
    m3 = load_terrain(TerrainConfig(sigma_t_m=10.0, correlation_length_m=900.0, **base))
    assert m1.shape == (101, 101)
    a1, a2, a3 = (np.asarray(m.heights) - 400.0 for m in (m1, m2, m3))
    np.testing.assert_allclose(a2, 2.5 * a1, rtol=1e-12, atol=1e-9)  # same field, scaled
    # the keys reach the generator (its statistics are tested in test_terrain_synthetic.py)
    np.testing.assert_allclose(a1, fractal_heights((101, 101), 30.0, 10.0, 300.0, 0.8, 4), rtol=0, atol=1e-9)
    np.testing.assert_allclose(a3, fractal_heights((101, 101), 30.0, 10.0, 900.0, 0.8, 4), rtol=0, atol=1e-9)
    assert not np.allclose(a3, a1)
    np.testing.assert_allclose(np.rad2deg(map_centre(m1)), [36.6, -84.25], rtol=0, atol=1e-12)


def test_synthetic_sources_build_what_they_say():
    ridges = load_terrain(TerrainConfig(source="ridges", sigma_t_m=20.0, period_m=600.0, **SMALL))
    h = np.asarray(ridges.heights)
    np.testing.assert_allclose(h[:, 20:], h[:, :-20], rtol=0, atol=1e-9)
    flat = load_terrain(TerrainConfig(source="flat", mean_height_m=123.0, **SMALL))
    np.testing.assert_array_equal(flat.heights, 123.0)
    plane = load_terrain(TerrainConfig(source="plane", slope_north=0.03, slope_east=0.01, **SMALL))
    g, _ = gradient(plane, *map_centre(plane))
    np.testing.assert_allclose(g, [0.03, 0.01], rtol=1e-9)
    moved = load_terrain(TerrainConfig(source="flat", origin_lat_deg=10.0, origin_lon_deg=20.0, **SMALL))
    np.testing.assert_allclose(np.rad2deg(map_centre(moved)), [10.0, 20.0], rtol=0, atol=1e-12)


def test_presets_and_jacksboro_through_the_config():
    m = load_terrain(TerrainConfig(source="paper_terrain2", mean_height_m=600.0))
    np.testing.assert_allclose(np.asarray(m.heights) - 600.0, np.asarray(paper_terrain2().heights) - 400.0, atol=1e-9)
    j = load_terrain(TerrainConfig(resample_arcsec=1.0))
    assert j.shape == jacksboro(1.0).shape == (1030, 1207)


def test_file_source_resolves_relative_paths_and_suffixes(tmp_path):
    m = load_terrain(TerrainConfig(source="flat", **SMALL))
    save_map(m, tmp_path / "flat.h5")
    back = load_terrain(TerrainConfig(source="file", path="flat.h5"), base_dir=tmp_path)
    np.testing.assert_array_equal(back.heights, m.heights)
    data = np.arange(120.0).reshape(10, 12).astype(np.float32)
    with rasterio.open(
        tmp_path / "dem.tif",
        "w",
        driver="GTiff",
        width=12,
        height=10,
        count=1,
        dtype="float32",
        crs="EPSG:4326",
        transform=north_up(-84.0, 36.0, 1 / 3600, 1 / 3600),
    ) as ds:
        ds.write(data, 1)
    tif = open_map(tmp_path / "dem.tif")
    np.testing.assert_array_equal(tif.heights, data[::-1])
    with pytest.raises(TerrainError, match="unknown map format"):
        open_map(tmp_path / "dem.png")
    with pytest.raises(TerrainError, match="no such map file"):
        open_map(tmp_path / "missing.h5")


def test_open_map_takes_source_names():
    np.testing.assert_array_equal(open_map("jacksboro").heights, jacksboro().heights)


def test_describe_reports_extent_spacing_and_roughness():
    m = load_terrain(TerrainConfig(source="fractal", sigma_t_m=15.0, correlation_length_m=400.0, **SMALL))
    text = describe(m)
    r = roughness(m)
    assert "101 rows (north) x 101 columns (east)" in text
    assert "30.000 m north x 30.000 m east" in text
    assert "3.000 km x 3.000 km" in text
    assert f"sigma_T {r.sigma_t_m:.2f} m, sigma_Z {r.sigma_z_m:.2f} m, sigma_Z(area) {r.sigma_z_area_m:.2f} m" in text


def test_plot_terrain_writes_a_png_with_overlays(tmp_path):
    m = load_terrain(TerrainConfig(source="fractal", **SMALL))
    lat_c, lon_c = map_centre(m)
    track = (lat_c + np.linspace(-20, 20, 50) * m.dlat, lon_c + np.linspace(-30, 30, 50) * m.dlon)
    waypoints = np.stack([track[0][::10], track[1][::10]], axis=-1)
    out = tmp_path / "map.png"
    plot_terrain(m, out, track=track, waypoints=waypoints)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.png"]
