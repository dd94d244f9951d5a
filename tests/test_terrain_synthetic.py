"""Synthetic terrain: fractal statistics, periodic ridges, planes, anchoring, the paper presets."""

import numpy as np
import pytest
from scipy.special import gamma, kv

from tanjax.terrain import (
    PAPER_TABLE1,
    fractal_heights,
    gradient,
    grid_cells,
    map_centre,
    paper_terrain1,
    paper_terrain2,
    plane_heights,
    ridge_heights,
    roughness,
    synthetic_map,
)
from tanjax.terrain._synthetic import ridge_harmonics

N, CELL = 256, 30.0
SEEDS = range(16)


def matern_rho(r, length, hurst):
    """Matern correlation 2^(1-H)/Gamma(H) (r/l)^H K_H(r/l), the von Karman field's."""
    x = r / length
    return 2 ** (1 - hurst) / gamma(hurst) * x**hurst * kv(hurst, x)


def test_fractal_sigma_t_within_5_percent_of_target_over_seeds():
    # The expected sample variance over the periodic map is exactly sigma_T^2 (the spectrum is
    # normalised and the mean mode removed). With l = 10 cells on 256 x 256 one map's std
    # scatters by ~4 %, so the mean of 16 seeds has ~1 %: 5 % is a 5-sigma bound.
    for sigma, length, hurst in ((50.0, 300.0, 0.8), (12.0, 450.0, 0.5)):
        stds = [fractal_heights((N, N), CELL, sigma, length, hurst, seed=s).std() for s in SEEDS]
        assert abs(np.mean(stds) / sigma - 1) < 0.05
        # a negative control: another target is not matched
        assert abs(np.mean(stds) / (1.1 * sigma) - 1) > 0.05


@pytest.mark.parametrize("anisotropy", [1.0, 2.0])
def test_fractal_structure_function_follows_the_matern_correlation(anisotropy):
    # E[(h(x + r) - h(x))^2] = 2 sigma^2 (1 - rho(r / l)) with l_N = anisotropy * l_E. At lags
    # of >= 5 cells the grid's Nyquist truncation changes it by < 1 %; 16 seeds put the
    # sampling error near 1.5 %: a 5 % tolerance.
    sigma, length, hurst = 50.0, 300.0, 0.8
    maps = [fractal_heights((N, N), CELL, sigma, length, hurst, seed=s, anisotropy=anisotropy) for s in SEEDS]
    for lag in (5, 10):
        for axis, scale in ((1, 1.0), (0, anisotropy)):
            d = np.sqrt(np.mean([np.mean((np.roll(a, -lag, axis) - a) ** 2) for a in maps]))
            theory = np.sqrt(2 * sigma**2 * (1 - matern_rho(lag * CELL, scale * length, hurst)))
            assert abs(d / theory - 1) < 0.05, (lag, axis, d, theory)


def test_fractal_is_seeded_and_zero_mean():
    a = fractal_heights((64, 80), CELL, 20.0, 500.0, 0.7, seed=5)
    np.testing.assert_array_equal(a, fractal_heights((64, 80), CELL, 20.0, 500.0, 0.7, seed=5))
    assert not np.allclose(a, fractal_heights((64, 80), CELL, 20.0, 500.0, 0.7, seed=6))
    assert abs(a.mean()) < 1e-12 and a.shape == (64, 80)


def test_ridges_are_periodic_rough_across_and_constant_along():
    sigma, period = 40.0, 600.0  # 20 cells per period
    a = ridge_heights((50, 200), CELL, sigma, period, hurst=1.0, seed=1)
    np.testing.assert_allclose(a[:, 20:], a[:, :-20], rtol=0, atol=1e-9)  # repeats every period east
    np.testing.assert_allclose(a, np.broadcast_to(a[0], a.shape), rtol=0, atol=0)  # crests run north
    # Over whole periods the harmonics are orthogonal: the height variance is sum c_k^2 / 2
    # = sigma^2, and the lag-d difference variance sum c_k^2 (1 - cos(2 pi k d / P)).
    k, c, _ = ridge_harmonics(period, CELL, sigma, 1.0, seed=1)
    row = a[0, :160]  # 8 periods
    np.testing.assert_allclose(row.std(), sigma, rtol=1e-12)
    diff = np.roll(row, -1) - row  # periodic difference over whole periods
    np.testing.assert_allclose(
        np.sqrt(np.mean(diff**2)), np.sqrt(np.sum(c**2 * (1 - np.cos(2 * np.pi * k * CELL / period)))), rtol=1e-12
    )
    assert k.max() == 9  # harmonics strictly below Nyquist (period / 2 cells)


def test_ridge_belts_repeat_north():
    a = ridge_heights((201, 100), CELL, 40.0, 600.0, hurst=1.0, seed=2, period_north_m=1500.0)
    centre = 100  # n = 0: a belt crest
    np.testing.assert_allclose(a[centre + 50], a[centre], rtol=0, atol=1e-9)  # one belt period north
    np.testing.assert_allclose(a[centre + 25], 0.0, rtol=0, atol=1e-9)  # between belts: flat
    np.testing.assert_allclose(a[centre + 10], np.cos(np.pi * 300 / 1500) ** 2 * a[centre], rtol=1e-12)


def test_plane_flat_and_anchoring():
    n = grid_cells(3.0, CELL)
    assert n == 101
    a = plane_heights((n, n), CELL, slope_north=0.02, slope_east=-0.01)
    m = synthetic_map(a, CELL, origin_lat_deg=36.6, origin_lon_deg=-84.25, mean_height_m=400.0)
    # the origin is the centre node, at the mean height
    np.testing.assert_allclose(np.rad2deg(map_centre(m)), [36.6, -84.25], rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.heights[50, 50], 400.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(m.spacing_m, [CELL, CELL], rtol=0, atol=0)
    g, _ = gradient(m, *map_centre(m))
    np.testing.assert_allclose(g, [0.02, -0.01], rtol=1e-9)
    flat = synthetic_map(plane_heights((n, n), CELL), CELL, mean_height_m=250.0)
    np.testing.assert_array_equal(flat.heights, np.full((n, n), 250.0))


@pytest.fixture(scope="module")
def presets():
    return {f.__name__: f() for f in (paper_terrain1, paper_terrain2)}


@pytest.mark.parametrize(
    "name,achieved",
    [("paper_terrain1", (65.800, 3.100, 1.295)), ("paper_terrain2", (44.080, 2.262, 1.954))],
)
def test_paper_presets_reproduce_their_documented_roughness(presets, name, achieved):
    m = presets[name]
    assert m.shape == (1201, 1201)
    r = roughness(m)
    assert (r.length_m, r.spacing_m, r.half_width_m) == (22_500.0, 30.0, 11_250.0)
    got = (r.sigma_t_m, r.sigma_z_m, r.sigma_z_area_m)
    # reproducible: the documented values to 3 decimals, i.e. within half a unit of the
    # third decimal (FFT rounding differs by ~1e-12)
    np.testing.assert_allclose(got, achieved, rtol=0, atol=5e-4)
    # and close to the paper's Table 1
    np.testing.assert_allclose(got, PAPER_TABLE1[name], rtol=0.015)
    np.testing.assert_allclose(np.mean(m.heights), 400.0, atol=2.0)


def test_paper_terrains_order_like_table_1(presets):
    r1, r2 = (roughness(presets[name]) for name in ("paper_terrain1", "paper_terrain2"))
    # Terrain 1 is rougher along the profile, Terrain 2 rougher over the neighbourhood.
    assert r1.sigma_t_m > r2.sigma_t_m and r1.sigma_z_m > r2.sigma_z_m
    assert r2.sigma_z_area_m > r1.sigma_z_area_m
