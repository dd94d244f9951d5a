"""Map loaders: the embedded Jacksboro DEM, DTED / GeoTIFF (rasterio), HDF5, resampling, void fill.

Heights from elevation models are orthometric (above the geoid); they are used as heights
above the ellipsoid, i.e. the geoid undulation (about -30 m in Tennessee) is ignored. The
simulation is self-consistent: the truth vehicle drives on the same map the filter uses.
"""

import h5py
import jax
import jax.numpy as jnp
import numpy as np

from tanjax._atomic import atomic_path
from tanjax._errors import InputError
from tanjax.terrain._map import TerrainMap, _bicubic, geographic_map

ARCSEC = np.pi / (180.0 * 3600.0)  # one arc-second (rad)
NODATA_MODES = ("error", "fill", "nan")
HDF5_FORMAT = "tanjax.terrain"
HDF5_VERSION = 1


class TerrainError(InputError):
    """A terrain that cannot be built; the message names the config key or the file."""


def jacksboro(resample_arcsec=None) -> TerrainMap:
    """The USGS 3-arc-second DEM of the Jacksboro fault area (TN/KY) shipped with matplotlib.

    File layout of `jacksboro_fault_dem.npz` (elevation [344, 403] int16 metres; dx = dy =
    3 arc-seconds; xmin, xmax, ymin, ymax in degrees): row 0 is the NORTH edge and column
    0 the WEST edge (raster order), so `ymin` = 36.7329 is the north bound and `ymax` =
    36.4462 the south one. The bounds are cell EDGES: (xmax - xmin) / dx = 403 and
    (ymin - ymax) / dy = 344 exactly, so cell centres lie half a cell inside, on whole
    multiples of 3" (south-west centre 36°26'48" N, 84°24'48" W). The orientation is
    confirmed by the geography: Pine Mountain trends NE-SW and the Jacksboro fault that
    cuts it trends NW-SE. The map flips the rows so they run north.

    resample_arcsec: optional output spacing (e.g. 1.0 for DTED level 2, ~30 m), bicubic.
    """
    from matplotlib import cbook

    dem = cbook.get_sample_data("jacksboro_fault_dem.npz")
    dx = np.deg2rad(float(dem["dx"]))
    dy = np.deg2rad(float(dem["dy"]))
    south, west = np.deg2rad(float(dem["ymax"])), np.deg2rad(float(dem["xmin"]))
    heights = np.asarray(dem["elevation"], dtype=np.float64)[::-1]
    m = geographic_map(heights, south + 0.5 * dy, west + 0.5 * dx, dy, dx)
    return resample(m, resample_arcsec) if resample_arcsec else m


@jax.jit
def _bicubic_grid(m: TerrainMap, rows_f, cols_f):
    h, _, _, _ = _bicubic(m, rows_f[:, None], cols_f[None, :])
    return h


def resample(m: TerrainMap, arcsec) -> TerrainMap:
    """Bicubic resampling onto an `arcsec` x `arcsec` geographic grid over the same extent.

    The new grid starts at the same cell centre (lat0, lon0); where its nodes coincide with
    old ones (e.g. 3" -> 1") the heights are the old heights.
    """
    d = float(arcsec) * ARCSEC
    rows, cols = m.heights.shape
    ratio_r, ratio_c = d / float(m.dlat), d / float(m.dlon)
    n_r = int(np.floor((rows - 1) / ratio_r + 1e-9)) + 1
    n_c = int(np.floor((cols - 1) / ratio_c + 1e-9)) + 1
    h = _bicubic_grid(m, np.arange(n_r) * ratio_r, np.arange(n_c) * ratio_c)
    return geographic_map(h, m.lat0, m.lon0, d, d)


def fill_voids(heights):
    """Fill NaN cells by harmonic interpolation: the discrete Laplace equation over the voids.

    Each void cell equals the mean of its 4-neighbours that lie on the grid, so a void
    inside a plane is filled exactly with the plane.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.linalg import spsolve

    h = np.array(heights, dtype=np.float64)
    void = ~np.isfinite(h)
    if not void.any():
        return h
    if void.all():
        raise ValueError("every cell is void; nothing to fill from")
    rows, cols = h.shape
    n = int(void.sum())
    vr, vc = np.nonzero(void)
    index = np.full(h.shape, -1)
    index[vr, vc] = np.arange(n)
    diag, rhs = np.zeros(n), np.zeros(n)
    i_off, j_off = [], []  # coupling between neighbouring void cells
    for dr, dc in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        k = np.flatnonzero((vr + dr >= 0) & (vr + dr < rows) & (vc + dc >= 0) & (vc + dc < cols))
        nr, nc = vr[k] + dr, vc[k] + dc
        diag[k] += 1.0
        known = ~void[nr, nc]
        rhs[k[known]] += h[nr[known], nc[known]]  # k is unique within one direction
        i_off.append(k[~known])
        j_off.append(index[nr[~known], nc[~known]])
    i_off, j_off = np.concatenate(i_off), np.concatenate(j_off)
    values = np.concatenate([diag, -np.ones(i_off.size)])
    a = coo_matrix((values, (np.r_[np.arange(n), i_off], np.r_[np.arange(n), j_off])), shape=(n, n))
    h[vr, vc] = spsolve(a.tocsr(), rhs)
    return h


def _handle_voids(heights, nodata, where):
    void = ~np.isfinite(heights)
    if not void.any() or nodata == "nan":
        return heights
    if void.all():
        raise TerrainError(f"{where}: every cell is void (nodata)")
    if nodata == "fill":
        return fill_voids(heights)
    if nodata == "error":
        raise TerrainError(
            f"{where}: {int(void.sum())} void (nodata) cells; load with nodata='fill' to fill them "
            "by interpolation or nodata='nan' to keep them as off-map"
        )
    raise TerrainError(f"nodata must be one of {NODATA_MODES}, not {nodata!r}")


def load_raster(path, nodata="error") -> TerrainMap:
    """A DTED (.dt0/.dt1/.dt2) or GeoTIFF elevation raster in geographic (lat/lon) coordinates.

    Needs rasterio (`pip install tanjax[geo]`). Pixel (i, j) is centred at the affine
    transform of (j + 1/2, i + 1/2) (GDAL's area convention, which it also uses for DTED
    posts and point-registered GeoTIFFs); rows are flipped to run north. Voids (the
    raster's nodata value, masked or non-finite pixels) raise by default; nodata='fill'
    fills them (`fill_voids`), nodata='nan' keeps them (they then sample as off-map).
    A file rasterio cannot read (corrupt, truncated) raises TerrainError naming it.
    """
    try:
        import rasterio
        from rasterio.errors import RasterioError
    except ImportError:  # pragma: no cover - depends on the installation
        raise TerrainError(f"{path}: reading DTED / GeoTIFF needs rasterio: pip install 'tanjax[geo]'") from None
    if nodata not in NODATA_MODES:
        raise TerrainError(f"nodata must be one of {NODATA_MODES}, not {nodata!r}")
    try:
        with rasterio.open(path) as ds:
            if ds.crs is None or not ds.crs.is_geographic:
                raise TerrainError(
                    f"{path}: CRS {ds.crs} is not geographic lat/lon; reproject it first (gdalwarp -t_srs EPSG:4326)"
                )
            t = ds.transform
            if t.b != 0 or t.d != 0:
                raise TerrainError(f"{path}: rotated rasters are not supported")
            band = ds.read(1, masked=True)
            rows, cols = ds.height, ds.width
    except RasterioError as e:
        raise TerrainError(f"{path}: cannot read as DTED / GeoTIFF ({_one_line(e)})") from None
    if rows < 3 or cols < 3 or not (t.a and t.e):
        raise TerrainError(f"{path}: {rows} x {cols} pixels of {t.e:g} x {t.a:g} deg: not an elevation grid")
    heights = np.ma.filled(band.astype(np.float64), np.nan)
    lat_first, lon_first = t.f + 0.5 * t.e, t.c + 0.5 * t.a  # centre of pixel (0, 0), degrees
    if t.e < 0:  # north-up: pixel row 0 is the north edge
        heights, lat_first = heights[::-1], t.f + (rows - 0.5) * t.e
    if t.a < 0:
        heights, lon_first = heights[:, ::-1], t.c + (cols - 0.5) * t.a
    heights = _handle_voids(heights, nodata, str(path))
    return geographic_map(
        heights, np.deg2rad(lat_first), np.deg2rad(lon_first), np.deg2rad(abs(t.e)), np.deg2rad(abs(t.a))
    )


def save_map(m: TerrainMap, path):
    """Write a TerrainMap to HDF5 (written to a temporary name, then renamed).

    Layout: attrs format = "tanjax.terrain", version = 1, lat0_rad, lon0_rad, dlat_rad,
    dlon_rad, spacing_m [2], origin_m [2]; dataset `heights` [rows, cols] (m, float64).
    """
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        f.attrs["format"] = HDF5_FORMAT
        f.attrs["version"] = HDF5_VERSION
        for name in ("lat0", "lon0", "dlat", "dlon"):
            f.attrs[f"{name}_rad"] = float(getattr(m, name))
        f.attrs["spacing_m"] = np.asarray(m.spacing_m, dtype=np.float64)
        f.attrs["origin_m"] = np.asarray(m.origin_m, dtype=np.float64)
        f.create_dataset("heights", data=np.asarray(m.heights, dtype=np.float64), compression="gzip")


def _one_line(e):
    return " ".join(str(e).split())


_MAP_ATTRS = {"lat0_rad": (), "lon0_rad": (), "dlat_rad": (), "dlon_rad": (), "spacing_m": (2,), "origin_m": (2,)}


def load_map(path) -> TerrainMap:
    """Read a TerrainMap written by `save_map`; a file that is not one (corrupt, truncated,
    missing attributes, non-finite or misshapen values) raises TerrainError naming it."""
    try:
        with h5py.File(path, "r") as f:
            if f.attrs.get("format") != HDF5_FORMAT:
                raise TerrainError(f"{path}: not a tanjax terrain file (format attribute {f.attrs.get('format')!r})")
            if int(f.attrs.get("version", -1)) not in range(1, HDF5_VERSION + 1):
                raise TerrainError(f"{path}: terrain file version {f.attrs.get('version')!r} (this tanjax reads 1)")
            missing = [k for k in ("heights",) if k not in f] + [k for k in _MAP_ATTRS if k not in f.attrs]
            if missing:
                raise TerrainError(f"{path}: missing {', '.join(missing)}")
            heights = np.asarray(f["heights"][...], dtype=np.float64)
            a = {k: np.asarray(f.attrs[k], dtype=np.float64) for k in _MAP_ATTRS}
    except (OSError, KeyError, TypeError) as e:  # h5py's errors for a damaged file
        raise TerrainError(f"{path}: cannot read as a tanjax terrain file ({_one_line(e)})") from None
    if heights.ndim != 2 or min(heights.shape) < 3:
        raise TerrainError(f"{path}: heights has shape {heights.shape}, expected [rows >= 3, cols >= 3]")
    for k, shape in _MAP_ATTRS.items():
        if a[k].shape != shape or not np.all(np.isfinite(a[k])):
            raise TerrainError(f"{path}: attrs[{k!r}] = {a[k].tolist()}: expected {len(shape) or 1} finite number(s)")
    if not (a["dlat_rad"] > 0 and a["dlon_rad"] > 0):
        raise TerrainError(f"{path}: cell spacing {a['dlat_rad']} x {a['dlon_rad']} rad: must be > 0")
    f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
    return TerrainMap(
        f64(heights),
        f64(a["lat0_rad"]),
        f64(a["lon0_rad"]),
        f64(a["dlat_rad"]),
        f64(a["dlon_rad"]),
        f64(a["spacing_m"]),
        f64(a["origin_m"]),
    )
