"""Seeded synthetic terrain on local metric grids: fractal, periodic ridges, flat, plane.

The `*_heights` functions return zero-mean height anomalies [rows, cols] (NumPy) on a grid
of `cell_m` cells, rows north and columns east, with north/east offsets measured from the
grid centre; `synthetic_map` anchors such a grid at an origin (lat, lon) at its centre
and adds the mean height. Randomness is `numpy.random.default_rng(seed)` (a build-time,
platform-independent stream: the same seed gives the same map on every machine).

Fractal terrain (spectral synthesis). White noise w on the periodic grid is coloured by
the von Karman spectrum of a Matern field with Hurst exponent H and correlation length l,

    S(k) ∝ (1 + (l_N k_N)^2 + (l_E k_E)^2)^-(H + 1),   k in rad/m, l_N = anisotropy * l_E,
    f = IFFT( FFT(w) * a_k ),   a_k^2 = sigma_T^2 * R C * S(k) / sum_k S(k),   a_0 = 0,

whose correlation is rho(r) = 2^(1-H) / Gamma(H) (r/l)^H K_H(r/l) (exp(-r/l) for H = 1/2):
fractal (dimension 3 - H) below l, flat beyond. The map mean is exactly zero and the
expected sample variance over the (periodic) map is exactly sigma_T^2.

Ridge-and-valley terrain. Crests run north-south; across them (west -> east) the profile
is a periodic fractal of period P with harmonics up to the grid's Nyquist,

    r(e) = sum_{k=1}^{K} c_k cos(2 pi k e / P + phi_k),  c_k ∝ k^-(H + 1/2),
    sum_k c_k^2 / 2 = sigma_T^2,   K < P / (2 cell) (below Nyquist),  phi_k ~ U(0, 2 pi),

so it is rough along an east-west profile yet repeats every P east and is constant
north-south: a shifted profile matches itself. An optional north-south modulation
g(n) = cos^2(pi n / P_N) makes belts of ridges that repeat every P_N north (periodic
self-similarity in both directions, the paper's Terrain 1 effect); sigma_T is the
height std over a whole period at a belt crest (g = 1).
"""

import numpy as np

from tanjax.terrain._map import height, metric_map
from tanjax.terrain._roughness import centre_profile, sigma_t

DEFAULT_ORIGIN_LAT_DEG = 36.6  # near the Jacksboro fault DEM
DEFAULT_ORIGIN_LON_DEG = -84.25
DEFAULT_MEAN_HEIGHT_M = 400.0


def grid_cells(size_km, cell_m):
    """Cells per side of a square grid whose outer cell centres are size_km apart (odd when
    size is a whole even number of cells, so the centre is a grid node)."""
    return int(round(size_km * 1000.0 / cell_m)) + 1


def _centred(n, cell_m):
    return (np.arange(n) - 0.5 * (n - 1)) * cell_m


def fractal_heights(shape, cell_m, sigma_t_m, correlation_length_m, hurst=0.8, seed=0, anisotropy=1.0):
    """Isotropic (anisotropy = 1) fractal terrain by spectral synthesis; see the module doc.
    `cell_m` is the cell size, or its (north, east) sizes for a grid of unequal spacing."""
    rows, cols = shape
    cell_n, cell_e = np.broadcast_to(np.asarray(cell_m, float), 2)
    k_n = 2 * np.pi * np.fft.fftfreq(rows, d=cell_n)[:, None] * (correlation_length_m * anisotropy)
    k_e = 2 * np.pi * np.fft.fftfreq(cols, d=cell_e)[None, :] * correlation_length_m
    s = (1.0 + k_n**2 + k_e**2) ** -(hurst + 1.0)
    s[0, 0] = 0.0
    amp = sigma_t_m * np.sqrt(rows * cols * s / s.sum())
    w = np.random.default_rng(seed).standard_normal(shape)
    return np.fft.ifft2(np.fft.fft2(w) * amp).real


def ridge_harmonics(period_m, cell_m, sigma_t_m, hurst=1.0, seed=0):
    """Wavenumbers k, amplitudes c_k and phases phi_k of the periodic ridge profile."""
    k = np.arange(1, int(np.ceil(period_m / (2 * cell_m))))  # strictly below Nyquist
    c = k ** -(hurst + 0.5)
    c *= sigma_t_m / np.sqrt(0.5 * np.sum(c**2))
    phi = np.random.default_rng(seed).uniform(0.0, 2 * np.pi, k.size)
    return k, c, phi


def ridge_heights(shape, cell_m, sigma_t_m, period_m, hurst=1.0, seed=0, period_north_m=0.0):
    """North-south ridges, periodic (period_m) and rough across; optional belts every period_north_m."""
    rows, cols = shape
    k, c, phi = ridge_harmonics(period_m, cell_m, sigma_t_m, hurst, seed)
    e = _centred(cols, cell_m)
    profile = np.sum(c[:, None] * np.cos(2 * np.pi * k[:, None] * e[None, :] / period_m + phi[:, None]), axis=0)
    n = _centred(rows, cell_m)
    belt = np.cos(np.pi * n / period_north_m) ** 2 if period_north_m > 0 else np.ones(rows)
    return belt[:, None] * profile[None, :]


def plane_heights(shape, cell_m, slope_north=0.0, slope_east=0.0):
    """A plane h = slope_north * n + slope_east * e (m/m slopes, offsets from the centre)."""
    rows, cols = shape
    return slope_north * _centred(rows, cell_m)[:, None] + slope_east * _centred(cols, cell_m)[None, :]


def synthetic_map(
    anomaly,
    cell_m,
    origin_lat_deg=DEFAULT_ORIGIN_LAT_DEG,
    origin_lon_deg=DEFAULT_ORIGIN_LON_DEG,
    mean_height_m=DEFAULT_MEAN_HEIGHT_M,
):
    """A metric TerrainMap of mean_height_m + anomaly, centred on (origin_lat_deg, origin_lon_deg)."""
    rows, cols = np.shape(anomaly)
    first = (-0.5 * (rows - 1) * cell_m, -0.5 * (cols - 1) * cell_m)
    return metric_map(
        mean_height_m + np.asarray(anomaly),
        np.deg2rad(origin_lat_deg),
        np.deg2rad(origin_lon_deg),
        cell_m,
        cell_m,
        first_ne_m=first,
    )


# The paper's two terrains (Table 1). Fixed geometry: 36 km x 36 km, 30 m cells (1201 x 1201),
# measured along the standard profile (`tanjax.terrain.centre_profile`: the 22.5 km
# west -> east line through the centre, 30 m spacing; neighbourhood +-11.25 km).
PAPER_CELL_M = 30.0
PAPER_SIZE_KM = 36.0
PAPER_TABLE1 = {"paper_terrain1": (65.80, 3.09, 1.28), "paper_terrain2": (44.08, 2.28, 1.97)}


def _paper_map(anomaly, sigma_t_m, origin_lat_deg, origin_lon_deg, mean_height_m):
    """Scale the anomaly so the standard profile's sigma_T is sigma_t_m (its shape sets the sigma_Z's)."""
    m = synthetic_map(anomaly, PAPER_CELL_M, origin_lat_deg, origin_lon_deg, mean_height_m)
    h, _ = height(m, *centre_profile(m))
    scale = sigma_t_m / sigma_t(h)
    return synthetic_map(anomaly * scale, PAPER_CELL_M, origin_lat_deg, origin_lon_deg, mean_height_m)


def paper_terrain1(
    origin_lat_deg=DEFAULT_ORIGIN_LAT_DEG, origin_lon_deg=DEFAULT_ORIGIN_LON_DEG, mean_height_m=DEFAULT_MEAN_HEIGHT_M
):
    """The paper's Terrain 1: rough along the profile, periodically self-similar around it.

    Belts of north-south ridges (period 6 km east, Hurst 1.25, belts every 12.5 km north,
    seed 3) with a 5 % fractal texture (l = 1 km, H = 0.8, seed 2), scaled to sigma_T =
    65.80 m on the standard profile, which runs along a belt crest. Achieves sigma_T 65.80,
    sigma_Z 3.10, sigma_Z,area 1.29 m (Table 1: 65.80 / 3.09 / 1.28); steepest profile
    slope 14.9 deg.
    """
    n = grid_cells(PAPER_SIZE_KM, PAPER_CELL_M)
    ridges = ridge_heights((n, n), PAPER_CELL_M, 1.0, 6000.0, hurst=1.25, seed=3, period_north_m=12_500.0)
    texture = fractal_heights((n, n), PAPER_CELL_M, 0.05, 1000.0, hurst=0.8, seed=2)
    return _paper_map(ridges + texture, 65.80, origin_lat_deg, origin_lon_deg, mean_height_m)


def paper_terrain2(
    origin_lat_deg=DEFAULT_ORIGIN_LAT_DEG, origin_lon_deg=DEFAULT_ORIGIN_LON_DEG, mean_height_m=DEFAULT_MEAN_HEIGHT_M
):
    """The paper's Terrain 2: smoother along the profile but distinctive in two dimensions.

    Fractal terrain (l_E = 2.5 km, l_N = 1.375 l_E, H = 0.8, seed 3) scaled to sigma_T =
    44.08 m on the standard profile. Achieves sigma_T 44.08, sigma_Z 2.26, sigma_Z,area
    1.95 m (Table 1: 44.08 / 2.28 / 1.97); steepest profile slope 16.8 deg.
    """
    n = grid_cells(PAPER_SIZE_KM, PAPER_CELL_M)
    anomaly = fractal_heights((n, n), PAPER_CELL_M, 1.0, 2500.0, hurst=0.8, seed=3, anisotropy=1.375)
    return _paper_map(anomaly, 44.08, origin_lat_deg, origin_lon_deg, mean_height_m)


def map_error(shape, spacing_m, white_sigma_m, correlated_sigma_m, correlation_m, seed=0):
    """A navigation map's height error [rows, cols] (m): white noise of white_sigma_m per map
    post plus a spatially correlated field of correlated_sigma_m with the exponential
    correlation exp(-r / correlation_m) (the H = 1/2 Matern field of `fractal_heights`),
    on a grid of (north, east) `spacing_m`; the two parts from independent seeded streams."""
    white_seed, field_seed = np.random.SeedSequence(seed).spawn(2)
    error = white_sigma_m * np.random.default_rng(white_seed).standard_normal(shape)
    if correlated_sigma_m > 0:
        error += fractal_heights(shape, spacing_m, correlated_sigma_m, correlation_m, hurst=0.5, seed=field_seed)
    return error
