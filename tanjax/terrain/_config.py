"""The [terrain] config section, `load_terrain`, and `open_map` for the CLI."""

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from tanjax.terrain import _synthetic as syn
from tanjax.terrain._loaders import NODATA_MODES, TerrainError, jacksboro, load_map, load_raster, resample
from tanjax.terrain._map import TerrainMap

field = dataclasses.field

SOURCES = ("jacksboro", "file", "fractal", "ridges", "flat", "plane", "paper_terrain1", "paper_terrain2")
PRESETS = {"paper_terrain1": syn.paper_terrain1, "paper_terrain2": syn.paper_terrain2}
RASTER_SUFFIXES = (".dt0", ".dt1", ".dt2", ".tif", ".tiff")
HDF5_SUFFIXES = (".h5", ".hdf5")
MAX_CELLS_PER_SIDE = 8001  # 64 M cells, 0.5 GB of float64
MAX_ERROR_POSTS = 2**26  # a map error field of 64 M posts, 0.5 GB of float64


@dataclasses.dataclass(frozen=True)
class TerrainConfig:
    """Where the map comes from, and the navigation map's error.

    source: "jacksboro" (the embedded USGS 3" DEM), "file" (`path`: .h5 / .dt0-2 / .tif),
    synthetic "fractal" (sigma_t_m, correlation_length_m, hurst, anisotropy, seed),
    "ridges" (sigma_t_m, period_m, hurst, period_north_m, seed), "flat", "plane"
    (slope_north, slope_east), or the fixed presets "paper_terrain1" / "paper_terrain2".
    Synthetic maps are square metric grids of `cell_m` cells whose outer cell centres are
    `size_km` apart, centred on (origin_lat_deg, origin_lon_deg), at mean_height_m.

    The map built is the ground the vehicle drives on; the navigator's map is that ground
    plus the map error (`navigation_map`): white per post (map_error_sigma_m) and spatially
    correlated (map_error_correlated_sigma_m, correlation map_error_correlation_m), drawn
    from map_error_seed: one draw shared by all tracks (one real map), or with
    map_error_per_track each track its own draw, the field cyclically shifted by a random
    number of posts per track (`terrain.with_error_shift`); that field spans
    map_error_field_scale map sizes per axis, so that the tracks' correlated errors are nearly
    independent (two tracks' mean correlation is about 2 pi L^2 / the field's area, L the
    correlation length). Both zero: a perfect map.
    """

    source: str = field(default="jacksboro", metadata={"choices": SOURCES, "doc": "where the map comes from"})
    path: str = field(default="", metadata={"doc": "map file for source = 'file' (relative to the config file)"})
    resample_arcsec: float = field(
        default=0.0, metadata={"min": 0.0, "max": 60.0, "doc": "bicubic resampling of jacksboro/file maps; 0: native"}
    )
    nodata: str = field(
        default="error", metadata={"choices": NODATA_MODES, "doc": "voids in DTED/GeoTIFF: error, fill, or keep as NaN"}
    )
    sigma_t_m: float = field(default=50.0, metadata={"min": 0.0, "max": 5000.0, "doc": "height std (fractal, ridges)"})
    correlation_length_m: float = field(
        default=2000.0, metadata={"min": 1.0, "max": 1e6, "doc": "fractal correlation length (east)"}
    )
    hurst: float = field(default=0.8, metadata={"min": 0.05, "max": 2.0, "doc": "Hurst exponent (fractal, ridges)"})
    anisotropy: float = field(
        default=1.0, metadata={"min": 0.05, "max": 20.0, "doc": "fractal north/east correlation-length ratio"}
    )
    period_m: float = field(default=6000.0, metadata={"min": 1.0, "max": 1e6, "doc": "ridge period west-east"})
    period_north_m: float = field(
        default=0.0, metadata={"min": 0.0, "max": 1e6, "doc": "ridge belts repeat north every this; 0: no belts"}
    )
    seed: int = field(default=0, metadata={"min": 0, "max": 2**32 - 1, "doc": "synthetic terrain seed"})
    size_km: float = field(default=36.0, metadata={"min": 0.01, "max": 2000.0, "doc": "synthetic map side"})
    cell_m: float = field(default=30.0, metadata={"min": 0.1, "max": 10000.0, "doc": "synthetic map cell"})
    origin_lat_deg: float = field(
        default=syn.DEFAULT_ORIGIN_LAT_DEG, metadata={"min": -85.0, "max": 85.0, "doc": "synthetic map centre"}
    )
    origin_lon_deg: float = field(
        default=syn.DEFAULT_ORIGIN_LON_DEG, metadata={"min": -180.0, "max": 180.0, "doc": "synthetic map centre"}
    )
    mean_height_m: float = field(
        default=syn.DEFAULT_MEAN_HEIGHT_M, metadata={"min": -500.0, "max": 9000.0, "doc": "synthetic mean height"}
    )
    slope_north: float = field(default=0.0, metadata={"min": -2.0, "max": 2.0, "doc": "plane slope dh/dnorth (m/m)"})
    slope_east: float = field(default=0.0, metadata={"min": -2.0, "max": 2.0, "doc": "plane slope dh/deast (m/m)"})
    map_error_sigma_m: float = field(
        default=0.0,
        metadata={"min": 0.0, "max": 1000.0, "doc": "navigation map height error, white per post (1-sigma)"},
    )
    map_error_correlated_sigma_m: float = field(
        default=0.0, metadata={"min": 0.0, "max": 1000.0, "doc": "its spatially correlated part (1-sigma)"}
    )
    map_error_correlation_m: float = field(
        default=1000.0, metadata={"min": 1.0, "max": 1e6, "doc": "correlation length of that part, exp(-r / L)"}
    )
    map_error_seed: int = field(default=0, metadata={"min": 0, "max": 2**32 - 1, "doc": "seed of the map error field"})
    map_error_per_track: bool = field(
        default=False, metadata={"doc": "each track its own draw (a per-track shift of the field); false: one map"}
    )
    map_error_field_scale: int = field(
        default=4,
        metadata={"min": 1, "max": 8, "doc": "per-track draws: the field's period in map sizes per axis"},
    )

    def map_error_model(self) -> "MapErrorModel":
        return MapErrorModel(
            float(self.map_error_sigma_m), float(self.map_error_correlated_sigma_m), float(self.map_error_correlation_m)
        )

    def __post_init__(self):
        for f in dataclasses.fields(self):
            meta, value = f.metadata, getattr(self, f.name)
            if "choices" in meta and value not in meta["choices"]:
                raise TerrainError(f"terrain.{f.name} = {value!r}: expected one of {meta['choices']}")
            if "min" in meta and not meta["min"] <= value <= meta.get("max", float("inf")):
                raise TerrainError(f"terrain.{f.name} = {value!r}: expected {meta['min']} .. {meta.get('max', 'inf')}")
        if self.source == "file" and not self.path:
            raise TerrainError("terrain.path: required when terrain.source = 'file'")
        if self.source in PRESETS:
            for name, fixed in (("size_km", syn.PAPER_SIZE_KM), ("cell_m", syn.PAPER_CELL_M)):
                if getattr(self, name) != fixed:
                    raise TerrainError(
                        f"terrain.{name} = {getattr(self, name)!r}: {self.source} has a fixed geometry "
                        f"({syn.PAPER_SIZE_KM:g} km, {syn.PAPER_CELL_M:g} m cells); remove the key"
                    )
        if grid_cells_of(self) > MAX_CELLS_PER_SIDE:
            raise TerrainError(
                f"terrain.size_km = {self.size_km!r} with cell_m = {self.cell_m!r}: "
                f"{grid_cells_of(self)} cells per side (at most {MAX_CELLS_PER_SIDE})"
            )
        if self.source == "ridges" and self.period_m < 2 * self.cell_m:
            raise TerrainError(f"terrain.period_m = {self.period_m!r}: at least two cells (2 * cell_m)")


def grid_cells_of(cfg: TerrainConfig):
    """Cells per side of the synthetic grid of `cfg`."""
    return syn.grid_cells(cfg.size_km, cfg.cell_m)


def load_file(path, nodata="error", resample_arcsec=0.0) -> TerrainMap:
    """A map file by suffix: .h5/.hdf5 (`save_map`), .dt0/.dt1/.dt2/.tif/.tiff (rasterio)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in HDF5_SUFFIXES + RASTER_SUFFIXES:
        raise TerrainError(f"{path}: unknown map format {suffix!r} (expected one of {HDF5_SUFFIXES + RASTER_SUFFIXES})")
    if not path.is_file():
        raise TerrainError(f"{path}: no such map file")
    m = load_map(path) if suffix in HDF5_SUFFIXES else load_raster(path, nodata)
    return resample(m, resample_arcsec) if resample_arcsec else m


def load_terrain(cfg: TerrainConfig, base_dir=None) -> TerrainMap:
    """Build the TerrainMap of a [terrain] section; a relative `path` is taken from base_dir."""
    if cfg.source == "jacksboro":
        return jacksboro(cfg.resample_arcsec or None)
    if cfg.source == "file":
        path = Path(cfg.path)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        return load_file(path, cfg.nodata, cfg.resample_arcsec)
    anchor = dict(origin_lat_deg=cfg.origin_lat_deg, origin_lon_deg=cfg.origin_lon_deg, mean_height_m=cfg.mean_height_m)
    if cfg.source in PRESETS:
        return PRESETS[cfg.source](**anchor)
    n = grid_cells_of(cfg)
    shape = (n, n)
    if cfg.source == "fractal":
        a = syn.fractal_heights(
            shape, cfg.cell_m, cfg.sigma_t_m, cfg.correlation_length_m, cfg.hurst, cfg.seed, cfg.anisotropy
        )
    elif cfg.source == "ridges":
        a = syn.ridge_heights(shape, cfg.cell_m, cfg.sigma_t_m, cfg.period_m, cfg.hurst, cfg.seed, cfg.period_north_m)
    elif cfg.source == "plane":
        a = syn.plane_heights(shape, cfg.cell_m, cfg.slope_north, cfg.slope_east)
    else:  # flat
        a = syn.plane_heights(shape, cfg.cell_m)
    return syn.synthetic_map(a, cfg.cell_m, **anchor)


class MapErrorModel(NamedTuple):
    """The navigation map's height error as the terrain-aiding methods model it (static):
    white per post, plus an exponentially correlated part, cov = sigma_c^2 exp(-r / L)."""

    white_sigma_m: float = 0.0
    correlated_sigma_m: float = 0.0
    correlation_m: float = 1000.0

    @property
    def variance_m2(self):
        """The height error variance at one point."""
        return self.white_sigma_m**2 + self.correlated_sigma_m**2


PERFECT_MAP = MapErrorModel()  # no map error


def navigation_map(ground: TerrainMap, cfg: TerrainConfig) -> TerrainMap:
    """The navigator's map: the ground's heights plus the configured map error
    (`_synthetic.map_error`); the ground itself when the map is perfect. With
    map_error_per_track the map keeps the ground's heights and carries the field (of
    map_error_field_scale map sizes per axis), each track drawing its shift of it
    (`with_error_shift`; shift zero until then)."""
    if not (cfg.map_error_sigma_m or cfg.map_error_correlated_sigma_m):
        return ground
    heights = np.asarray(ground.heights)
    scale = cfg.map_error_field_scale if cfg.map_error_per_track else 1
    if scale * scale * heights.size > MAX_ERROR_POSTS:
        raise TerrainError(
            f"terrain.map_error_field_scale = {scale!r}: a {scale * heights.shape[0]} x {scale * heights.shape[1]} "
            f"error field for a {heights.shape[0]} x {heights.shape[1]} map (at most {MAX_ERROR_POSTS} posts)"
        )
    error = syn.map_error(
        (scale * heights.shape[0], scale * heights.shape[1]),
        np.asarray(ground.spacing_m),
        cfg.map_error_sigma_m,
        cfg.map_error_correlated_sigma_m,
        cfg.map_error_correlation_m,
        cfg.map_error_seed,
    )
    if cfg.map_error_per_track:  # float32: 6e-8 of metres, and the tracks read it apart (docs/architecture.md)
        return ground._replace(error=jnp.asarray(error, jnp.float32), error_shift=jnp.zeros(2, jnp.int32))
    return ground._replace(heights=jnp.asarray(heights + error))


def open_map(spec, base_dir=None) -> TerrainMap:
    """A map named on the command line: a source name ("jacksboro", "paper_terrain1", ...,
    with default settings) or a map file (.h5 / .dt0-2 / .tif)."""
    spec = str(spec)
    if spec in SOURCES and spec != "file":
        return load_terrain(TerrainConfig(source=spec))
    return load_terrain(TerrainConfig(source="file", path=spec), base_dir)
