"""Text summary and hillshade figure of a map (for `tanjax terrain info` / `tanjax terrain plot`)."""

from pathlib import Path

import numpy as np

from tanjax._atomic import atomic_path
from tanjax.terrain._loaders import ARCSEC
from tanjax.terrain._map import TerrainMap
from tanjax.terrain._roughness import roughness


def bounds_deg(m: TerrainMap):
    """(south, north, west, east) of the cell edges, degrees."""
    rows, cols = m.heights.shape
    lat0, lon0, dlat, dlon = (float(x) for x in (m.lat0, m.lon0, m.dlat, m.dlon))
    s, n = lat0 - 0.5 * dlat, lat0 + (rows - 0.5) * dlat
    w, e = lon0 - 0.5 * dlon, lon0 + (cols - 0.5) * dlon
    return tuple(np.rad2deg([s, n, w, e]))


def describe(m: TerrainMap) -> str:
    """Extent, spacing, heights and roughness (along the standard profile) of a map."""
    rows, cols = m.heights.shape
    h = np.asarray(m.heights)
    s, n, w, e = bounds_deg(m)
    dn, de = (float(x) for x in m.spacing_m)
    voids = int(np.sum(~np.isfinite(h)))
    lines = [
        f"grid        {rows} rows (north) x {cols} columns (east)",
        f"spacing     {dn:.3f} m north x {de:.3f} m east "
        f'({float(m.dlat) / ARCSEC:.4f}" x {float(m.dlon) / ARCSEC:.4f}")',
        f"extent      {(rows - 1) * dn / 1000:.3f} km x {(cols - 1) * de / 1000:.3f} km between outer cell centres",
        f"bounds      lat {s:.6f} .. {n:.6f} deg, lon {w:.6f} .. {e:.6f} deg (cell edges)",
        f"heights     min {np.nanmin(h):.2f}  mean {np.nanmean(h):.2f}  max {np.nanmax(h):.2f} m"
        + (f"  ({voids} void cells)" if voids else ""),
    ]
    try:
        r = roughness(m)
        lines.append(
            f"roughness   sigma_T {r.sigma_t_m:.2f} m, sigma_Z {r.sigma_z_m:.2f} m, sigma_Z(area) "
            f"{r.sigma_z_area_m:.2f} m  (west->east profile through the centre, {r.length_m / 1000:.2f} km "
            f"at {r.spacing_m:.1f} m; area +-{r.half_width_m / 1000:.2f} km north/south)"
        )
    except ValueError as err:
        lines.append(f"roughness   n/a ({err})")
    return "\n".join(lines)


def _lat_lon_deg(points):
    """(lat, lon) in degrees from a pair of radian arrays or an [N, 2] radian array."""
    if isinstance(points, tuple | list) and len(points) == 2:
        lat, lon = points
    else:
        a = np.asarray(points)
        lat, lon = a[..., 0], a[..., 1]
    return np.rad2deg(np.asarray(lat)), np.rad2deg(np.asarray(lon))


def draw_hillshade(ax, m: TerrainMap, cmap="gist_earth", alpha=1.0):
    """Draw the map as a hillshade coloured by height with `cmap` into `ax` (longitude /
    latitude in degrees, aspect true at the map's mid-latitude; `alpha` < 1 pales it);
    returns the height Normalize for a colorbar."""
    from matplotlib import colormaps
    from matplotlib.colors import LightSource, Normalize

    h = np.asarray(m.heights)
    s, n, w, e = bounds_deg(m)
    shaded = LightSource(azdeg=315, altdeg=45).shade(
        np.nan_to_num(h[::-1], nan=np.nanmin(h)),
        cmap=colormaps[cmap],
        blend_mode="overlay",
        vert_exag=1.0,
        dx=float(m.spacing_m[1]),
        dy=float(m.spacing_m[0]),
    )
    ax.imshow(shaded, extent=(w, e, s, n), origin="upper", interpolation="nearest", alpha=alpha)
    ax.set_aspect(1.0 / np.cos(np.deg2rad(0.5 * (s + n))))
    ax.set_xlabel("longitude (deg)")
    ax.set_ylabel("latitude (deg)")
    return Normalize(np.nanmin(h), np.nanmax(h))


def plot_terrain(m: TerrainMap, path, track=None, waypoints=None, title=None):
    """Draw the map as a coloured hillshade (matplotlib Agg) to `path` (format from the suffix).

    track / waypoints: optional (lat, lon) radian arrays (a pair, or [N, 2]) overlaid as a
    line / markers. The file is written to a temporary name and renamed.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.figure import Figure

    h = np.asarray(m.heights)
    fig = Figure(figsize=(8, 7))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    norm = draw_hillshade(ax, m)
    if track is not None:
        lat, lon = _lat_lon_deg(track)
        ax.plot(lon, lat, color="red", lw=1.2, label="track")
    if waypoints is not None:
        lat, lon = _lat_lon_deg(waypoints)
        ax.plot(lon, lat, "o", color="yellow", mec="black", ms=5, label="waypoints")
    if track is not None or waypoints is not None:
        ax.legend(loc="upper right")
    ax.set_title(title or f"{h.shape[0]} x {h.shape[1]} cells, {np.nanmin(h):.0f} .. {np.nanmax(h):.0f} m")
    fig.colorbar(ScalarMappable(norm, "gist_earth"), ax=ax, shrink=0.8, label="height (m)")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=path.suffix.lstrip(".") or "png", dpi=120, bbox_inches="tight")
