"""Sampling: bilinear / bicubic height and gradient, off-map flags, covers, the variance of
the bilinear surface against the bicubic one, the height's moments under an uncertain position."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tanjax import earth
from tanjax.terrain import (
    covers,
    geographic_map,
    gradient,
    gradient_bicubic,
    height,
    height_bicubic,
    height_moments,
    interpolation_var,
    metric_map,
)

ROWS, COLS = 40, 50
LAT0, LON0 = np.deg2rad(36.5), np.deg2rad(-84.3)
DLAT, DLON = np.deg2rad(1 / 3600), np.deg2rad(1 / 3600)


def grid_map(f):
    """A 1" geographic map whose height at fractional grid point (row, col) is f(row, col)."""
    r, c = np.mgrid[0:ROWS, 0:COLS].astype(float)
    return geographic_map(f(r, c), LAT0, LON0, DLAT, DLON)


def at(row, col):
    return LAT0 + np.asarray(row) * DLAT, LON0 + np.asarray(col) * DLON


def random_points(n, seed=0, margin=0.0):
    rng = np.random.default_rng(seed)
    return rng.uniform(margin, ROWS - 1 - margin, n), rng.uniform(margin, COLS - 1 - margin, n)


def test_bilinear_exact_on_planes_and_bilinear_surfaces():
    # A bilinear interpolant reproduces any a + b r + c s + d r s exactly (rounding only).
    f = lambda r, c: 400.0 + 2.5 * r - 1.25 * c + 0.03 * r * c
    m = grid_map(f)
    row, col = random_points(2000)
    h, ok = height(m, *at(row, col))
    assert np.all(ok)
    np.testing.assert_allclose(h, f(row, col), rtol=0, atol=1e-9)


def test_bicubic_exact_on_quadratics_up_to_the_edges():
    # Catmull-Rom reproduces quadratics; Keys' edge extrapolation is exact for them too.
    f = lambda r, c: 300.0 + 0.7 * r - 0.4 * c + 0.02 * r * r - 0.015 * r * c + 0.01 * c * c
    m = grid_map(f)
    row, col = random_points(2000, seed=1)
    eps = 1e-7  # the corner cells' far corners, just inside (lat0 + 49 dlon may round past the edge)
    row[:4], col[:4] = [eps, eps, ROWS - 1 - eps, ROWS - 1 - eps], [eps, COLS - 1 - eps, eps, COLS - 1 - eps]
    h, ok = height_bicubic(m, *at(row, col))
    assert np.all(ok)
    np.testing.assert_allclose(h, f(row, col), rtol=0, atol=1e-9)


def test_bicubic_passes_through_the_grid_heights():
    rng = np.random.default_rng(2)
    heights = rng.normal(400.0, 30.0, (ROWS, COLS))
    m = geographic_map(heights, LAT0, LON0, DLAT, DLON)
    r, c = np.mgrid[0:ROWS, 0:COLS].astype(float)
    r[-1], c[:, -1] = ROWS - 1 - 1e-9, COLS - 1 - 1e-9  # the last node, just inside the edge
    h, _ = height_bicubic(m, *at(r, c))
    # 1e-9 cell from a node with slopes of ~100 m/cell: 1e-7 m
    np.testing.assert_allclose(h, heights, rtol=0, atol=1e-6)


def _sine_error(k, method, interior=True, n=200_000, seed=3):
    """Max |interpolated - f| for f = sin(k r + 0.75 k c + 0.3) (radians per cell)."""
    f = lambda r, c: np.sin(k * r + 0.75 * k * c + 0.3)
    m = grid_map(f)
    margin = 1.0 if interior else 0.0
    row, col = random_points(n, seed, margin)
    h, _ = method(m, *at(row, col))
    return np.max(np.abs(np.asarray(h) - f(row, col)))


def test_bicubic_error_matches_its_leading_order_bound():
    # Catmull-Rom = cubic Hermite with central-difference slopes, whose error is h^3 f'''/6
    # per node; the Hermite blend gives e = -(h^3 f'''/6) t(1-t)(1-2t) + O(h^4) per axis, and
    # max |t(1-t)(1-2t)| = 1/(6 sqrt 3). For a plane wave f''' = -k^3 cos(.) along both axes
    # with the same phase, so the two axes add: max |e| -> (k_r^3 + k_c^3) / (36 sqrt 3).
    # With k = 0.05 rad/cell the O(h^4) terms are a few % of it: +-10 % covers them, and
    # 200k random points reach within a few % of the maximum.
    k = 0.05
    bound = (k**3 + (0.75 * k) ** 3) / (36 * np.sqrt(3))
    err = _sine_error(k, height_bicubic)
    assert 0.9 * bound < err < 1.1 * bound
    # Third-order convergence: halving the wavenumber divides the error by 2^3 (edges included).
    ratio = _sine_error(0.2, height_bicubic, interior=False) / _sine_error(0.1, height_bicubic, interior=False)
    assert 7.0 < ratio < 9.0
    # Bilinear is second order with max error (k_r^2 + k_c^2)/8 (1 + O(h^2)), far above bicubic.
    err_bilinear = _sine_error(k, height)
    assert err_bilinear < (k**2 + (0.75 * k) ** 2) / 8 * 1.01
    assert err_bilinear > 20 * err


def _fd_gradient(m, method, lat, lon, step_rad):
    """Central differences of the sampled height, converted to m/m with the radii at lat
    (dividing by the rounded step actually taken)."""
    r_m, r_n = earth.radii(lat)
    lat_p, lat_m, lon_p, lon_m = lat + step_rad, lat - step_rad, lon + step_rad, lon - step_rad
    dn = (method(m, lat_p, lon)[0] - method(m, lat_m, lon)[0]) / ((lat_p - lat_m) * r_m)
    de = (method(m, lat, lon_p)[0] - method(m, lat, lon_m)[0]) / ((lon_p - lon_m) * r_n * np.cos(lat))
    return np.stack([dn, de], axis=-1)


@pytest.mark.parametrize("method,grad", [(height, gradient), (height_bicubic, gradient_bicubic)])
def test_gradient_matches_finite_differences(method, grad):
    rng = np.random.default_rng(4)
    m = geographic_map(rng.normal(400.0, 20.0, (ROWS, COLS)), LAT0, LON0, DLAT, DLON)
    # Fractions kept off the cell edges so the +-1e-4-cell stencil stays in one cell, where
    # both surfaces are polynomials: the central-difference error is step^2 h''' / 6 with
    # |h'''| <~ 600 m/cell^3 for these 20 m random heights (sum |w'''| = 24 per axis), i.e.
    # 1e-8 m/cell^3 * 600 / 6 / 30 m/cell = 3e-8 m/m; height rounding adds ~1e-11 m/m.
    row = rng.integers(0, ROWS - 1, 500) + rng.uniform(0.05, 0.95, 500)
    col = rng.integers(0, COLS - 1, 500) + rng.uniform(0.05, 0.95, 500)
    lat, lon = at(row, col)
    g, ok = grad(m, lat, lon)
    assert np.all(ok)
    np.testing.assert_allclose(g, _fd_gradient(m, method, lat, lon, 1e-4 * DLAT), rtol=0, atol=1e-6)


def test_bicubic_gradient_is_continuous_across_cell_edges():
    rng = np.random.default_rng(5)
    m = geographic_map(rng.normal(400.0, 20.0, (ROWS, COLS)), LAT0, LON0, DLAT, DLON)
    col = np.full(9, 10.3)
    row = np.arange(1, 10) + 0.0
    eps = 1e-9
    below, _ = gradient_bicubic(m, *at(row - eps, col))
    above, _ = gradient_bicubic(m, *at(row + eps, col))
    # C1: the slope jump over a cell edge is O(eps) (slopes ~ 1 m/m, second derivatives ~ 1 /cell).
    np.testing.assert_allclose(below, above, rtol=0, atol=1e-6)
    bil_below, _ = gradient(m, *at(row - eps, col))
    bil_above, _ = gradient(m, *at(row + eps, col))
    assert np.max(np.abs(bil_below - bil_above)) > 1e-2  # bilinear kinks there (negative control)


@pytest.mark.parametrize("method", [height, height_bicubic, gradient, gradient_bicubic])
def test_off_map_points_are_nan_and_flagged_never_clamped(method):
    m = grid_map(lambda r, c: 100.0 + r + c)
    row = np.array([-0.01, 5.0, ROWS - 1 + 0.01, 5.0, -3.0, 0.01, ROWS - 1.01])
    col = np.array([5.0, -0.01, 5.0, COLS - 1 + 0.01, COLS + 7.0, 0.01, COLS - 1.01])
    v, ok = method(m, *at(row, col))
    np.testing.assert_array_equal(ok, [False] * 5 + [True] * 2)
    v = np.asarray(v).reshape(len(row), -1)
    assert np.all(np.isnan(v[:5])) and np.all(np.isfinite(v[5:]))


def test_voids_sample_as_off_map():
    heights = np.full((ROWS, COLS), 250.0)
    heights[10, 10] = np.nan
    m = geographic_map(heights, LAT0, LON0, DLAT, DLON)
    row, col = np.array([10.5, 9.2, 20.0]), np.array([10.5, 8.5, 20.0])
    for method, flags in ((height, [False, True, True]), (height_bicubic, [False, False, True])):
        # bilinear touches the void from its 4 surrounding cells, bicubic from the 4x4 stencil
        _, ok = method(m, *at(row, col))
        np.testing.assert_array_equal(ok, flags)


def test_sampling_inside_jit_and_vmap_matches_eager():
    rng = np.random.default_rng(6)
    m = metric_map(rng.normal(400.0, 20.0, (ROWS, COLS)), LAT0, LON0, 30.0, 30.0, first_ne_m=(-600.0, -700.0))
    row, col = random_points(64, seed=7)
    lat, lon = m.lat0 + row * m.dlat, m.lon0 + col * m.dlon
    for method in (height, height_bicubic, gradient, gradient_bicubic):
        batched = jax.jit(jax.vmap(lambda la, lo, f=method: f(m, la, lo)))(jnp.asarray(lat), jnp.asarray(lon))
        eager = method(m, lat, lon)
        np.testing.assert_allclose(batched[0], eager[0], rtol=1e-14, atol=1e-12)
    # The map as a traced argument (the engine passes it through jit as a pytree).
    h_traced, _ = jax.jit(height_bicubic)(m, lat, lon)
    np.testing.assert_allclose(h_traced, height_bicubic(m, lat, lon)[0], rtol=1e-14)


def test_metric_map_grid_is_metric_at_its_origin():
    # A plane of slope 0.1 north and -0.05 east (m/m per grid metre) on a metric grid.
    n, e = np.mgrid[0:ROWS, 0:COLS] * 30.0
    m = metric_map(0.1 * n - 0.05 * e, LAT0, LON0, 30.0, 30.0)
    for grad in (gradient, gradient_bicubic):
        g, _ = grad(m, m.lat0, m.lon0 + 11.6 * m.dlon)  # on the origin's parallel: exact
        np.testing.assert_allclose(g, [0.1, -0.05], rtol=1e-12)
        # 219 m north the true east cell is 30 cos(lat)/cos(lat_0) m (the grid is an affine
        # lat/lon grid): the east slope grows by tan(lat) * dn / R to first order.
        lat = m.lat0 + 7.3 * m.dlat
        g, _ = grad(m, lat, m.lon0 + 11.6 * m.dlon)
        r_m, r_n = earth.radii(LAT0)
        scale = np.cos(LAT0) * r_n / (np.cos(lat) * earth.radii(lat)[1])
        np.testing.assert_allclose(g, [0.1 * r_m / earth.radii(lat)[0], -0.05 * scale], rtol=1e-9)


def test_covers_reports_the_first_point_off_the_map_or_inside_the_margin():
    m = metric_map(np.zeros((ROWS, COLS)), LAT0, LON0, 30.0, 30.0)
    row = np.linspace(5, 30, 50)
    col = np.linspace(5, 40, 50)
    lat, lon = np.asarray(m.lat0 + row * m.dlat), np.asarray(m.lon0 + col * m.dlon)
    assert covers(m, lat, lon, margin_m=100.0) == (True, -1)  # 5 cells = 150 m from the edge
    assert covers(m, lat, lon, margin_m=200.0) == (False, 0)
    lat_bad = lat.copy()
    lat_bad[17] = m.lat0 - 0.5 * m.dlat
    assert covers(m, lat_bad, lon) == (False, 17)


def test_bicubic_needs_three_cells_per_axis():
    m = geographic_map(np.zeros((2, 5)), LAT0, LON0, DLAT, DLON)
    with pytest.raises(ValueError, match="at least 3 x 3"):
        height_bicubic(m, LAT0, LON0)


def test_interpolation_var_is_the_mean_square_of_bilinear_against_bicubic_at_cell_centres():
    """The closed-form stencil against both samplers evaluated at every interior cell centre
    (the cells whose 4 x 4 Catmull-Rom stencil lies on the map: rows 1 .. R-3), round-off; on
    a bilinear surface the two agree and the variance is zero (the bicubic is exact on
    quadratics, and a + b r + c s + d r s is quadratic)."""
    rng = np.random.default_rng(4)
    m = grid_map(lambda r, c: 300.0 + 40.0 * rng.standard_normal(r.shape))
    row, col = np.meshgrid(np.arange(1, ROWS - 2) + 0.5, np.arange(1, COLS - 2) + 0.5, indexing="ij")
    lat, lon = at(row.ravel(), col.ravel())
    d = np.asarray(height(m, lat, lon)[0]) - np.asarray(height_bicubic(m, lat, lon)[0])
    np.testing.assert_allclose(interpolation_var(m.heights), np.mean(d**2), rtol=1e-9)
    assert interpolation_var(m.heights) > 1.0  # metres on a 40 m white-noise map
    flat = grid_map(lambda r, c: 400.0 + 2.5 * r - 1.25 * c + 0.03 * r * c)
    assert interpolation_var(flat.heights) < 1e-20


def _moments_map(f):
    """A 6 km metric map (200 x 200 cells of 30 m) of f(n, e) (m north and east of its centre),
    and the centre's lat, lon."""
    n, e = (np.mgrid[0:200, 0:200] - 100.0) * 30.0
    m = metric_map(f(n, e), LAT0, LON0, 30.0, 30.0, first_ne_m=(-3000.0, -3000.0))
    return m, LAT0, LON0


P_NE = np.array([[300.0**2, 0.4 * 300.0 * 200.0], [0.4 * 300.0 * 200.0, 200.0**2]])  # m^2, correlated


def test_height_moments_of_a_plane_are_its_height_and_slope():
    # A plane is linear in the offset: the regression is exact, the remainder zero. The map's
    # affine lat/lon grid and the first-order offsets bend it by ~d/R (1e-4 over 1 km).
    m, lat, lon = _moments_map(lambda n, e: 400.0 + 0.1 * n - 0.05 * e)
    mom = height_moments(m, lat, lon, 0.0, P_NE)
    h0, _ = height(m, lat, lon)
    g0, _ = gradient(m, lat, lon)
    assert bool(mom.on_map)
    np.testing.assert_allclose(mom.mean, h0, rtol=0, atol=1e-6)
    np.testing.assert_allclose(mom.slope, g0, rtol=1e-3)
    assert float(mom.residual_var) < 1e-6 * float(g0 @ P_NE @ g0)  # of the plane's variance, 1,000 m^2


def test_height_moments_of_a_bowl_match_the_normal_moments():
    # h = c dn^2 under dn ~ N(0, s^2): mean c s^2, no regression on the offset (odd moments
    # vanish), remainder var = 2 c^2 s^4; Gauss-Hermite of order 7 is exact to degree 13. The
    # bilinear map lies above the parabola by at most c cell^2 / 4 = 0.0225 m, which bounds
    # the mean's error and moves the variance by at most 2 sqrt(162) 0.0225 = 0.6 m^2 (0.4 %).
    c = 1e-4
    m, lat, lon = _moments_map(lambda n, e: c * n * n)
    mom = height_moments(m, lat, lon, 0.0, P_NE)
    s2 = P_NE[0, 0]
    np.testing.assert_allclose(mom.mean, c * s2, rtol=0, atol=0.0225)
    np.testing.assert_allclose(mom.residual_var, 2 * c * c * s2 * s2, rtol=0.01)
    np.testing.assert_allclose(mom.slope, 0.0, atol=1e-3)  # m/m: against c s = 0.03 m/m at one sigma


def test_height_moments_off_the_map_are_flagged():
    m, lat, lon = _moments_map(lambda n, e: 0.0 * n)
    assert bool(height_moments(m, lat, lon, 0.0, P_NE).on_map)
    assert not bool(height_moments(m, lat, lon, 0.0, 100.0 * P_NE).on_map)  # 3.8 sigma of 3 km: off
