"""Terrain roughness as TERCOM sees it: sigma_T, sigma_Z along a profile, and sigma_Z over an area.

The measures of Siouris (Missile Guidance and Control Systems, ch. 7) used by the paper's
Table 1. For heights h_1 .. h_N sampled along a straight profile at spacing d, with
differences z_i = h_{i+1} - h_i (i = 1 .. N-1):

    sigma_T = sqrt( sum_i (h_i - mean h)^2 / (N - 1) )          height spread
    sigma_Z = sqrt( sum_i (z_i - mean z)^2 / (N - 2) )          point-to-point roughness

(sample standard deviations; removing mean z makes a uniform slope contribute nothing).
sigma_Z over an area pools the differences of both grid directions of a neighbourhood
block H[a, b] sampled at the same spacing d, each direction about its own mean:

    zN = H[a+1, b] - H[a, b],  zE = H[a, b+1] - H[a, b]
    sigma_Z,area = sqrt( (sum (zN - mean zN)^2 + sum (zE - mean zE)^2) / (nN + nE - 2) )

so a tilted plane has zero roughness, and a terrain that is rough along the profile but
self-similar across it (periodic ridges) has a small sigma_Z,area.

The standard profile (`centre_profile`) is the straight west -> east line through the
map centre, `PROFILE_LENGTH_M` long (a 30 m/s vehicle over 750 s) and centred on the map
centre, sampled at the map's east spacing; the standard neighbourhood is the square
around it (half-width = half the profile length: the band of +-11.25 km north and south
over the profile's extent). Heights come from the bilinear `height`, which at grid nodes
is the grid value itself.
"""

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from tanjax import earth
from tanjax.terrain._map import TerrainMap, height

PROFILE_LENGTH_M = 22_500.0  # 30 m/s for 750 s, the paper's terrain runs


class Roughness(NamedTuple):
    """Roughness of a map along its standard profile (all in metres)."""

    sigma_t_m: float
    sigma_z_m: float
    sigma_z_area_m: float
    length_m: float
    spacing_m: float
    half_width_m: float


def sigma_t(h, axis=-1):
    """sigma_T = sqrt(sum (h_i - mean h)^2 / (N - 1)) along `axis`."""
    return np.std(np.asarray(h, dtype=np.float64), axis=axis, ddof=1)


def sigma_z(h, axis=-1):
    """sigma_Z = sample std (ddof 1) of the point-to-point differences h_{i+1} - h_i."""
    return np.std(np.diff(np.asarray(h, dtype=np.float64), axis=axis), axis=axis, ddof=1)


def sigma_z_area(block):
    """sigma_Z over an area: both grid directions' differences pooled, each about its mean."""
    block = np.asarray(block, dtype=np.float64)
    z_n = np.diff(block, axis=0).ravel()
    z_e = np.diff(block, axis=1).ravel()
    ss = np.sum((z_n - z_n.mean()) ** 2) + np.sum((z_e - z_e.mean()) ** 2)
    return np.sqrt(ss / (z_n.size + z_e.size - 2))


def map_centre(m: TerrainMap):
    """Geodetic (lat, lon) of the map's centre (rad)."""
    rows, cols = m.heights.shape
    return float(m.lat0 + 0.5 * (rows - 1) * m.dlat), float(m.lon0 + 0.5 * (cols - 1) * m.dlon)


def _offsets(extent_m, spacing_m):
    """Offsets (m) at `spacing_m`, centred on zero, spanning at most `extent_m`."""
    n = int(np.floor(extent_m / spacing_m + 1e-9)) + 1
    return (np.arange(n) - 0.5 * (n - 1)) * spacing_m


def _defaults(m: TerrainMap, length_m, spacing_m, half_width_m):
    rows, cols = m.heights.shape
    spacing_m = float(m.spacing_m[1]) if spacing_m is None else float(spacing_m)
    # caps keep one sample spacing inside each edge (the end points then never round off it)
    width = (cols - 1) * float(m.spacing_m[1]) - 2 * spacing_m
    length_m = min(PROFILE_LENGTH_M, width) if length_m is None else float(length_m)
    half_height = 0.5 * (rows - 1) * float(m.spacing_m[0]) - spacing_m
    half_width_m = min(0.5 * length_m, half_height) if half_width_m is None else float(half_width_m)
    return length_m, spacing_m, half_width_m


def centre_profile(m: TerrainMap, length_m=None, spacing_m=None):
    """The standard profile: (lat, lon) [N] (rad) of the west -> east line through the centre.

    Defaults: length PROFILE_LENGTH_M (capped at the map width less two spacings), spacing
    the map's east spacing.
    """
    length_m, spacing_m, _ = _defaults(m, length_m, spacing_m, 0.0)
    lat_c, lon_c = map_centre(m)
    _, r_n = earth.radii(lat_c)
    e = _offsets(length_m, spacing_m)
    return np.full_like(e, lat_c), lon_c + e / (float(r_n) * np.cos(lat_c))


def _sample(m: TerrainMap, lat, lon, what):
    h, on_map = height(m, jnp.asarray(lat), jnp.asarray(lon))
    if not bool(np.all(on_map)):
        raise ValueError(f"the {what} leaves the map (or meets a void); shorten it")
    return np.asarray(h)


def roughness(m: TerrainMap, length_m=None, spacing_m=None, half_width_m=None) -> Roughness:
    """sigma_T, sigma_Z along `centre_profile` and sigma_Z,area over the band around it.

    The neighbourhood is the block of points at `spacing_m` within +-half_width_m north and
    south of the profile over its east extent (default half-width: half the profile
    length, capped one spacing inside the map).
    """
    length_m, spacing_m, half_width_m = _defaults(m, length_m, spacing_m, half_width_m)
    lat, lon = centre_profile(m, length_m, spacing_m)
    h = _sample(m, lat, lon, "profile")
    r_m, _ = earth.radii(lat[0])
    lat_band = lat[0] + _offsets(2.0 * half_width_m, spacing_m) / float(r_m)
    block = _sample(m, lat_band[:, None], lon[None, :], "neighbourhood")
    return Roughness(
        float(sigma_t(h)),
        float(sigma_z(h)),
        float(sigma_z_area(block)),
        length_m,
        spacing_m,
        half_width_m,
    )
