"""The TerrainMap pytree and its batched sampling: bilinear and bicubic height and gradient.

A map is a height grid whose fractional (row, col) index is an affine function of
geodetic (lat, lon): row = (lat - lat0) / dlat, col = (lon - lon0) / dlon. Rows run north,
columns east, and (lat0, lon0) is the centre of cell [0, 0]. Geographic grids (DTED,
arc-second spacing) are this exactly; a local metric grid (north/east metres from an
origin) is mapped onto it with the radii of curvature at its origin: its cells are exactly
`spacing_m` on the origin's parallel, and an east cell shrinks as cos(lat) away from it
(relative tan(lat) * dn / R: 2e-3 at 18 km north at 36.6 deg). Sampling and gradients work
in geodetic coordinates with the local radii, so everything stays self-consistent.

Bicubic sampling is the Catmull-Rom (Keys, a = -1/2) cubic convolution: per axis, with t
the fraction in the cell and p_-1 .. p_2 the four neighbouring heights,

    h(t) = sum_i w_i(t) p_i,
    w(t) = [-t^3 + 2t^2 - t, 3t^3 - 5t^2 + 2, -3t^3 + 4t^2 + t, t^3 - t^2] / 2.

It passes through every grid height, is C1 (continuous slope), reproduces quadratics
exactly, and its error on a smooth surface is
|e| <= (h_r^3 max|f_rrr| + h_c^3 max|f_ccc|) / (36 sqrt 3) + O(h^4). At the map edge the
missing neighbour is Keys' cubic extrapolation p_-1 = 3 p_0 - 3 p_1 + p_2 (and mirror),
which keeps the O(h^3) accuracy up to the edge; a map needs >= 3 cells per axis for it.

A navigation map whose error is drawn per track carries the ground's heights, one periodic
error field E [R, C] (a whole number of map sizes per axis) and the track's cyclic shift s of
it (`with_error_shift`): its height at post (i, j) is heights[i, j] + E[(i + s_r) mod R,
(j + s_c) mod C] (E held in float32). E is synthesised by FFT on its own grid, so its
covariance is circulant and every shift is an exact draw of the same stationary error;
tracks' errors are shifts of one another, uncorrelated at shifts apart beyond the error's
correlation length. Every sampler here (and `windows`) reads posts so.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tanjax import earth
from tanjax._linalg import cholesky2


class TerrainMap(NamedTuple):
    """Heights [rows, cols] (m above the ellipsoid) with geo-referencing.

    lat0, lon0: centre of cell [0, 0] (rad); dlat, dlon: cell spacing (rad, > 0);
    spacing_m: nominal (north, east) cell size in metres at the map centre;
    origin_m: for metric grids, the (north, east) offset of cell [0, 0] from the metric
    origin at (lat0, lon0) (zero for geographic grids);
    error, error_shift: a map error drawn per track (module doc): the field [R, C] and this
    track's shift (int32 [2], rows and cols); None for a map whose heights are its own.
    """

    heights: jax.Array
    lat0: jax.Array
    lon0: jax.Array
    dlat: jax.Array
    dlon: jax.Array
    spacing_m: jax.Array
    origin_m: jax.Array
    error: jax.Array | None = None
    error_shift: jax.Array | None = None

    @property
    def shape(self):
        return self.heights.shape


def geographic_map(heights, lat0, lon0, dlat, dlon) -> TerrainMap:
    """A geographic grid: rows north from lat0 by dlat, columns east from lon0 by dlon (rad)."""
    heights = jnp.asarray(heights, dtype=jnp.float64)
    rows = heights.shape[0]
    lat_c = lat0 + 0.5 * (rows - 1) * dlat
    r_m, r_n = earth.radii(lat_c)
    spacing = jnp.array([dlat * r_m, dlon * r_n * np.cos(lat_c)])
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)
    return TerrainMap(heights, f(lat0), f(lon0), f(dlat), f(dlon), spacing, jnp.zeros(2))


def metric_map(heights, origin_lat, origin_lon, spacing_n_m, spacing_e_m, first_ne_m=(0.0, 0.0)):
    """A local metric grid: cell [0, 0] lies first_ne_m north/east of (origin_lat, origin_lon).

    The grid is tied to the geodetic frame by the radii of curvature at the origin.
    """
    heights = jnp.asarray(heights, dtype=jnp.float64)
    r_m, r_n = earth.radii(origin_lat)
    dlat = spacing_n_m / r_m
    dlon = spacing_e_m / (r_n * np.cos(origin_lat))
    lat0 = origin_lat + first_ne_m[0] / r_m
    lon0 = origin_lon + first_ne_m[1] / (r_n * np.cos(origin_lat))
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)
    return TerrainMap(
        heights,
        f(lat0),
        f(lon0),
        f(dlat),
        f(dlon),
        jnp.array([spacing_n_m, spacing_e_m], dtype=jnp.float64),
        jnp.asarray(first_ne_m, dtype=jnp.float64),
    )


def with_error_shift(m: TerrainMap, key) -> TerrainMap:
    """The map of one track: a per-track map error shifted by a uniform random number of
    posts on each axis (drawn from `key`); any other map as it is."""
    if m is None or m.error is None:
        return m
    shift = jax.random.randint(key, (2,), 0, jnp.array(m.error.shape, dtype=jnp.int32))
    return m._replace(error_shift=shift.astype(jnp.int32))


def _error_index(m: TerrainMap, r, c):
    """Where post (r, c) of the map reads the track's shifted error field."""
    period = m.error.shape
    return (r + m.error_shift[0]) % period[0], (c + m.error_shift[1]) % period[1]


def _posts(m: TerrainMap, r, c):
    """The map's heights at integer posts (r, c) on the map: the heights, plus the track's
    shifted error where the error is drawn per track."""
    h = m.heights[r, c]
    return h if m.error is None else h + m.error[_error_index(m, r, c)]


def windows(m: TerrainMap, size: int):
    """A function (r, c) -> the map's heights [size, size] at posts r .. r + size - 1 by
    c .. c + size - 1, zero off the map, for any r, c with |r|, |c| <= size beyond the map:
    many windows of one map, padded once (`lax.dynamic_slice`: r, c may be traced)."""
    rows, cols = m.heights.shape
    padded = jnp.pad(m.heights, size)
    if m.error is None:
        return lambda r, c: jax.lax.dynamic_slice(padded, (r + size, c + size), (size, size))
    wrapped = jnp.pad(m.error, ((0, size), (0, size)), mode="wrap")
    k = jnp.arange(size)

    def window(r, c):
        h = jax.lax.dynamic_slice(padded, (r + size, c + size), (size, size))
        e = jax.lax.dynamic_slice(wrapped, _error_index(m, r, c), (size, size))
        on = ((r + k >= 0) & (r + k < rows))[:, None] & ((c + k >= 0) & (c + k < cols))[None, :]
        return h + jnp.where(on, e, 0.0)

    return window


def grid_coords(m: TerrainMap, lat, lon):
    """Fractional (row, col) of geodetic points."""
    return (lat - m.lat0) / m.dlat, (lon - m.lon0) / m.dlon


def _cell(m: TerrainMap, row, col):
    """Lower-left cell index, fractions, and the on-map flag of fractional grid points."""
    rows, cols = m.heights.shape
    on_map = (row >= 0) & (row <= rows - 1) & (col >= 0) & (col <= cols - 1)
    r0 = jnp.clip(jnp.floor(row), 0, rows - 2).astype(jnp.int32)
    c0 = jnp.clip(jnp.floor(col), 0, cols - 2).astype(jnp.int32)
    return r0, c0, row - r0, col - c0, on_map


@jax.jit
def height(m: TerrainMap, lat, lon):
    """Bilinear terrain height at geodetic points; (NaN, False) off the map, never clamped."""
    r0, c0, fr, fc, on_map = _cell(m, *grid_coords(m, lat, lon))
    p00, p01, p10, p11 = (_posts(m, r0 + i, c0 + j) for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    h = (1 - fr) * ((1 - fc) * p00 + fc * p01) + fr * ((1 - fc) * p10 + fc * p11)
    on_map = on_map & jnp.isfinite(h)
    return jnp.where(on_map, h, jnp.nan), on_map


class HeightMoments(NamedTuple):
    """The map height h(p + delta) under a position known to delta ~ N(0, P) (N/E, m):
    its mean, the slope b of its statistical linear regression on delta (h ~ mean + b^T
    delta + w, b = P^-1 cov(delta, h)), the variance of the remainder w (var h - b^T P b),
    and whether every quadrature point lies on the map."""

    mean: jax.Array  # () m
    slope: jax.Array  # [2] m/m, N/E
    residual_var: jax.Array  # () m^2
    on_map: jax.Array  # () bool


def height_moments(m: TerrainMap, lat, lon, h, P, order: int = 7) -> HeightMoments:
    """`HeightMoments` of the bilinear map at (lat, lon) (rad; h the altitude, m) under the
    N/E covariance P [2, 2] (m^2) by order x order Gauss-Hermite quadrature on the whitened
    offset u (delta = L u, P = L L^T): with weights w_ij at nodes u_ij, d = h(p + L u) - mean,
    mean = sum w h, c = sum w u d (so b = L^-T c and b^T P b = |c|^2), var w = sum w d^2 - |c|^2
    (exact for heights polynomial in delta to degree 2 order - 1)."""
    x, wx = np.polynomial.hermite_e.hermegauss(order)
    u = np.stack(np.meshgrid(x, x, indexing="ij"), -1).reshape(-1, 2)  # [n^2, 2] standard normal nodes
    w = jnp.asarray(np.outer(wx, wx).ravel() / np.sum(wx) ** 2)
    L = cholesky2(P + 1e-9 * jnp.eye(2))  # a zero P: every node at the position itself
    delta = jnp.asarray(u) @ L.T  # [n^2, 2] m
    dlat, dlon = earth.ne_to_lat_lon(lat, h, delta[:, 0], delta[:, 1])
    hs, ok = height(m, lat + dlat, lon + dlon)
    on_map = jnp.all(ok)
    hs = jnp.where(ok, hs, 0.0)
    # sums as elementwise products reduced over the nodes, not dots: a vmapped dot becomes a
    # matrix product whose summation order follows the batch size (bits across chunkings)
    mean = jnp.sum(w * hs)
    d = hs - mean
    c = jnp.sum((w * d)[:, None] * jnp.asarray(u), axis=0)
    b = jnp.stack([c[0] / L[0, 0] - L[1, 0] * c[1] / (L[0, 0] * L[1, 1]), c[1] / L[1, 1]])  # L^-T c
    var = jnp.maximum(jnp.sum(w * d * d) - jnp.sum(c * c), 0.0)
    return HeightMoments(mean, b, var, on_map)


def _ned_gradient(m: TerrainMap, lat, dh_drow, dh_dcol, on_map):
    """(dh/drow, dh/dcol) -> (dh/dnorth, dh/deast) in m/m; NaN where off the map."""
    r_m, r_n = earth.radii(lat)
    g_n = dh_drow / (m.dlat * r_m)
    g_e = dh_dcol / (m.dlon * r_n * jnp.cos(lat))
    on_map = on_map & jnp.isfinite(g_n) & jnp.isfinite(g_e)  # elementwise: no reduction over [..., 2]
    return jnp.stack([jnp.where(on_map, g_n, jnp.nan), jnp.where(on_map, g_e, jnp.nan)], axis=-1), on_map


@jax.jit
def gradient(m: TerrainMap, lat, lon):
    """Gradient of the bilinear surface (dh/dnorth, dh/deast) in m/m; NaN off the map."""
    r0, c0, fr, fc, on_map = _cell(m, *grid_coords(m, lat, lon))
    p00, p01, p10, p11 = (_posts(m, r0 + i, c0 + j) for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    dh_drow = (1 - fc) * (p10 - p00) + fc * (p11 - p01)
    dh_dcol = (1 - fr) * (p01 - p00) + fr * (p11 - p10)
    return _ned_gradient(m, lat, dh_drow, dh_dcol, on_map)


def _cubic_weights(t, first, last):
    """Catmull-Rom weights and d/dt for the stencil p_-1 .. p_2, with the edge extrapolation.

    first: the cell touches the low edge (p_-1 missing, replaced by 3 p_0 - 3 p_1 + p_2);
    last: the cell touches the high edge (p_2 missing, replaced by 3 p_1 - 3 p_0 + p_-1).
    Returns two 4-tuples (weights, derivatives); the missing point's weight is zero.
    """
    t2, t3 = t * t, t * t * t
    w = ((-t3 + 2 * t2 - t) / 2, (3 * t3 - 5 * t2 + 2) / 2, (-3 * t3 + 4 * t2 + t) / 2, (t3 - t2) / 2)
    dw = ((-3 * t2 + 4 * t - 1) / 2, (9 * t2 - 10 * t) / 2, (-9 * t2 + 8 * t + 1) / 2, (3 * t2 - 2 * t) / 2)

    def fold(a, b, c, d):
        a0 = jnp.where(first, 0.0, a)
        b0 = jnp.where(first, b + 3 * a, b)
        c0 = jnp.where(first, c - 3 * a, c)
        d0 = jnp.where(first, d + a, d)
        return (
            jnp.where(last, a0 + d0, a0),
            jnp.where(last, b0 - 3 * d0, b0),
            jnp.where(last, c0 + 3 * d0, c0),
            jnp.where(last, 0.0, d0),
        )

    return fold(*w), fold(*dw)


def _bicubic(m: TerrainMap, row, col):
    """Bicubic height and (dh/drow, dh/dcol) at fractional grid points, and the on-map flag.

    The 16 taps are written out elementwise (no [..., 4, 4] reduction) so that they fuse.
    """
    rows, cols = m.heights.shape
    if rows < 3 or cols < 3:
        raise ValueError(f"bicubic sampling needs at least 3 x 3 cells, not {rows} x {cols}")
    on_map = (row >= 0) & (row <= rows - 1) & (col >= 0) & (col <= cols - 1)
    r0 = jnp.clip(jnp.floor(row), 0, rows - 2)
    c0 = jnp.clip(jnp.floor(col), 0, cols - 2)
    wr, dwr = _cubic_weights(row - r0, r0 == 0, r0 == rows - 2)
    wc, dwc = _cubic_weights(col - c0, c0 == 0, c0 == cols - 2)
    r0 = r0.astype(jnp.int32)
    c0 = c0.astype(jnp.int32)
    ri = [jnp.clip(r0 + k, 0, rows - 1) for k in range(-1, 3)]
    ci = [jnp.clip(c0 + k, 0, cols - 1) for k in range(-1, 3)]
    h = dh_drow = dh_dcol = 0.0
    for i in range(4):
        taps = [_posts(m, ri[i], c) for c in ci]
        line = sum(w * p for w, p in zip(wc, taps))
        dline = sum(w * p for w, p in zip(dwc, taps))
        h = h + wr[i] * line
        dh_drow = dh_drow + dwr[i] * line
        dh_dcol = dh_dcol + wr[i] * dline
    return h, dh_drow, dh_dcol, on_map


@jax.jit
def height_bicubic(m: TerrainMap, lat, lon):
    """Bicubic (Catmull-Rom) terrain height at geodetic points; (NaN, False) off the map."""
    h, _, _, on_map = _bicubic(m, *grid_coords(m, lat, lon))
    on_map = on_map & jnp.isfinite(h)
    return jnp.where(on_map, h, jnp.nan), on_map


@jax.jit
def gradient_bicubic(m: TerrainMap, lat, lon):
    """Gradient of the bicubic surface (dh/dnorth, dh/deast) in m/m; NaN off the map."""
    _, dh_drow, dh_dcol, on_map = _bicubic(m, *grid_coords(m, lat, lon))
    return _ned_gradient(m, lat, dh_drow, dh_dcol, on_map)


def interpolation_var(heights) -> float:
    """The mean square (m^2) of the bilinear surface against the bicubic one through the same
    posts, at the cell centres (where the two differ most: an upper bound of the mean over a
    cell), over the cells whose 4 x 4 stencil is on the map and finite. NumPy, once per map.

    At a centre the bilinear height is the mean of the cell's corners and the Catmull-Rom
    one the tensor product of `_cubic_weights` at t = 1/2, (-1, 9, 9, -1) / 16, over the
    4 x 4 stencil."""
    h = np.asarray(heights, dtype=np.float64)
    if min(h.shape) < 4:
        return 0.0
    cubic = np.array([float(w) for w in _cubic_weights(0.5, False, False)[0]])
    linear = np.array([0.0, 0.5, 0.5, 0.0])
    kernel = np.outer(cubic, cubic) - np.outer(linear, linear)
    rows, cols = h.shape[0] - 3, h.shape[1] - 3
    diff = sum(kernel[i, j] * h[i : i + rows, j : j + cols] for i in range(4) for j in range(4))
    return float(np.nanmean(diff**2)) if np.isfinite(diff).any() else 0.0


def covers(m: TerrainMap, lat, lon, margin_m=0.0):
    """Whether every point (lat, lon arrays) lies on the map at least margin_m inside its edge.

    Returns (ok, index of the first offending point or -1); NumPy, for build-time checks.
    """
    row, col = (np.asarray(a) for a in grid_coords(m, np.asarray(lat), np.asarray(lon)))
    rows, cols = m.heights.shape
    mr = margin_m / float(m.spacing_m[0])
    mc = margin_m / float(m.spacing_m[1])
    inside = (row >= mr) & (row <= rows - 1 - mr) & (col >= mc) & (col <= cols - 1 - mc)
    bad = np.flatnonzero(~inside.ravel())
    return bad.size == 0, int(bad[0]) if bad.size else -1
