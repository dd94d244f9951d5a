"""The point-mass filter: against a brute-force NumPy Bayes grid, the blur's exact moments,
flat terrain (no information: the prior's covariance), a periodic ridge terrain (modes
with the prior's masses, no hand-over until a discriminating feature), the regrid's mass
accounting and re-found lost mode, a 20 m baro bias (no position bias) over Monte Carlo,
its config errors, and the engine with tan.method = "pmf".

Maps are metric grids of 30 m cells made here: a seeded Gaussian-filtered random field
(rough), a constant (flat) and a periodic ridge field with one bump.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tanjax
from tanjax import cli, earth, terrain
from tanjax.config import ConfigError, build_section
from tanjax.tan import PmfConfig, TanConfig, pmf_fix, pmf_init, pmf_moments, pmf_predict, pmf_regrid, pmf_update

CELL_M = 30.0
SHAPE = (128, 128)
LAT0, LON0 = np.deg2rad(39.9), np.deg2rad(32.8)
MAP_SIGMA_M = 1.0  # each synthetic sample's white error beside the baro noise, modelled as the map error's white part
SIGMA_M = math.sqrt(0.5**2 + MAP_SIGMA_M**2)  # the sample error the tests simulate and `params` models


def smooth_field(seed, corr_cells=3.0, std_m=40.0):
    z = np.random.default_rng(seed).standard_normal(SHAPE)
    ky, kx = np.fft.fftfreq(SHAPE[0])[:, None], np.fft.fftfreq(SHAPE[1])[None, :]
    h = np.fft.ifft2(np.fft.fft2(z) * np.exp(-2 * (np.pi * corr_cells) ** 2 * (kx**2 + ky**2))).real
    return 500.0 + std_m * h / h.std()


def make_map(h, lat0=LAT0):
    return terrain.metric_map(h, lat0, LON0, CELL_M, CELL_M)


ROUGH = make_map(smooth_field(0))


class _Baro:  # the fields of sensors.BaroParams that PmfConfig.params reads
    noise_sigma, atmospheric_sigma, atmospheric_tau, scale_factor_sigma = 0.5, 0.0, 0.0, 0.01


def params(**kw):
    """Bilinear by default here: the tests' truths and the NumPy reference sample bilinearly;
    the likelihood's sigma is the simulated SIGMA_M (no allowance for unresolved cells unless
    map_height_sigma_m is given: the simulated error is white, whatever the grid's spacing)."""
    config = PmfConfig(**{"interpolation": "bilinear", "map_height_sigma_m": 0.0, **kw})
    return config.params(_Baro, terrain.MapErrorModel(white_sigma_m=MAP_SIGMA_M))


def at_cell(row, col, m=ROUGH):
    """Geodetic position of a fractional map cell."""
    return float(m.lat0 + row * m.dlat), float(m.lon0 + col * m.dlon)


def offset_geodetic(lat, lon, d_n, d_e):
    """The PMF's own first-order offset (on the ground), for the truth and the reference."""
    r_m, r_n = (float(x) for x in earth.radii(lat))
    return lat + d_n / r_m, lon + d_e / (r_n * math.cos(lat))


def np_bilinear(h, row, col):
    """NumPy bilinear sampling, NaN off the map (tanjax.terrain.height's rule)."""
    rows, cols = h.shape
    on = (row >= 0) & (row <= rows - 1) & (col >= 0) & (col <= cols - 1)
    r0 = np.clip(np.floor(row), 0, rows - 2).astype(int)
    c0 = np.clip(np.floor(col), 0, cols - 2).astype(int)
    fr, fc = row - r0, col - c0
    v = (1 - fr) * ((1 - fc) * h[r0, c0] + fc * h[r0, c0 + 1]) + fr * (
        (1 - fc) * h[r0 + 1, c0] + fc * h[r0 + 1, c0 + 1]
    )
    return np.where(on, v, np.nan)


def _jit(f, static):
    return jax.jit(f, static_argnames=static)


_predict = _jit(pmf_predict, ("params",))
_update = _jit(pmf_update, ("params",))
_regrid = _jit(pmf_regrid, ("params",))
_init = _jit(pmf_init, ("params",))
_fix = _jit(pmf_fix, ("params",))


def test_config_validation():
    with pytest.raises(ConfigError, match=r"^f: pmf.grid_points = 4: must be >= 8$"):
        build_section(PmfConfig, {"grid_points": 4}, "f: pmf")
    with pytest.raises(ConfigError, match=r"^f: pmf.blur = 'fast': expected one of 'direct', 'fft'$"):
        build_section(PmfConfig, {"blur": "fast"}, "f: pmf")
    with pytest.raises(ConfigError, match="span_floor_m = 900: must not exceed pmf.span_cap_m"):
        build_section(PmfConfig, {"span_floor_m": 900.0, "span_cap_m": 800.0}, "f: pmf")


def np_cell_variance(h):
    """Per point, (dh_N^2 + dh_E^2) / 12 with dh half the central difference of the grid
    heights h [n, n] (NaN off the map); zero along an axis whose neighbour is missing."""
    hp = np.pad(h, 1, constant_values=np.nan)
    d_n = 0.5 * (hp[2:, 1:-1] - hp[:-2, 1:-1])
    d_e = 0.5 * (hp[1:-1, 2:] - hp[1:-1, :-2])
    return (np.nan_to_num(d_n) ** 2 + np.nan_to_num(d_e) ** 2) / 12.0


@pytest.mark.parametrize("cell_variance, n", [(False, 32), (True, 32), (True, 128)])
def test_against_numpy_bayes_grid(cell_variance, n):
    """Sequential PMF updates with the bias marginalised per point equal the batch Bayes
    posterior p0(x) N(d(x); 0, diag(r(x)) + sigma_b^2 1 1^T) of the same grid, including the
    grid points off the map's south edge (zero mass in both); r = sigma^2 + the allowance
    sigma_a^2 min(1, (2 s / d)^2) (s 20 m at 32 points over +-320 m: in full; 5 m at 128: 1/9
    of it, on 30 m posts), plus each sample's height spread over the point's cell with
    `cell_variance`."""
    p = params(
        grid_points=n,
        span_floor_m=320.0,
        span_cap_m=320.0,
        reseed_fraction=0.0,
        cell_variance=cell_variance,
        map_height_sigma_m=0.8,
    )
    lat, lon = at_cell(8.0, 40.0)  # 240 m from the south edge: 4 grid rows start off the map
    truth = np.array([40.0, -30.0])
    step_ne = np.array([12.0, 25.0])
    rng = np.random.default_rng(1)
    state = _init(lat, lon, np.diag([100.0**2, 80.0**2]), params=p)
    p0 = np.asarray(state.p)
    k = np.arange(n) - n // 2
    o_n, o_e = k * float(state.spacing[0]), k * float(state.spacing[1])
    allowance = 0.8**2 * min(1.0, (2 * max(float(state.spacing[0]), float(state.spacing[1])) / CELL_M) ** 2)
    d_all, r_all = [], []
    for _ in range(25):
        new_lat, new_lon = offset_geodetic(float(state.lat), float(state.lon), *step_ne)
        state = _predict(state, new_lat - float(state.lat), new_lon - float(state.lon), np.zeros((2, 2)), 1.0, params=p)
        c_lat, c_lon = float(state.lat), float(state.lon)
        t_lat, t_lon = offset_geodetic(c_lat, c_lon, *truth)
        h_true = np_bilinear(np.asarray(ROUGH.heights), (t_lat - LAT0) / ROUGH.dlat, (t_lon - LON0) / ROUGH.dlon)
        h = h_true + 20.0 + SIGMA_M * rng.standard_normal()
        state = _update(state, ROUGH, h, params=p, height_var=jnp.nanvar(ROUGH.heights))
        g_lat, g_lon = offset_geodetic(c_lat, c_lon, o_n[:, None], o_e[None, :])
        rows, cols = (g_lat - LAT0) / float(ROUGH.dlat), (g_lon - LON0) / float(ROUGH.dlon)
        h_grid = np_bilinear(np.asarray(ROUGH.heights), np.broadcast_to(rows, (n, n)), cols)
        d_all.append(h - h_grid)
        scale = _Baro.scale_factor_sigma**2 * np.var(np.asarray(ROUGH.heights))  # over the map's height spread
        spread = np_cell_variance(h_grid) if cell_variance else np.zeros((n, n))
        r_all.append(0.5**2 + MAP_SIGMA_M**2 + scale + allowance + spread)
    d = np.stack(d_all, -1)  # [n, n, K]
    r = np.stack(r_all, -1)
    K = d.shape[-1]
    C = r[..., :, None] * np.eye(K) + p.bias_var_m2 * np.ones((K, K))  # [n, n, K, K]
    Ci = np.linalg.inv(C)
    ok = np.all(np.isfinite(d), -1)
    dd = np.where(ok[..., None], d, 0.0)
    loglik = -0.5 * np.einsum("ijk,ijkl,ijl->ij", dd, Ci, dd) - 0.5 * np.linalg.slogdet(C)[1]
    logpost = np.where(ok & (p0 > 0), np.log(np.where(p0 > 0, p0, 1.0)) + loglik, -np.inf)
    post = np.exp(logpost - logpost.max())
    post /= post.sum()
    assert 0 < (~ok).sum() < ok.size  # some grid points really were off the map
    # Same Gaussian integrals, sequential (scalar Kalman in b) and batch (a K x K inverse):
    # they differ by round-off ~1e-16 x |log-likelihood| (<= 1e3 here) in the exponent.
    np.testing.assert_allclose(np.asarray(state.p), post, rtol=0, atol=1e-11)
    np.testing.assert_array_equal(np.asarray(state.p)[~ok], 0.0)
    # the bias posterior of each point: (sum d / sigma^2) / (K / sigma^2 + 1 / sigma_b^2)
    b_ref = (dd / r).sum(-1) / ((1.0 / r).sum(-1) + 1.0 / p.bias_var_m2)
    own = ok & (post > 1e-250)  # not the denormals, where p mu_b has lost its digits
    np.testing.assert_allclose(np.asarray(state.bias_mean)[own], b_ref[own], rtol=1e-10, atol=1e-9)
    # and the truth has the mass: 25 samples of 40 m relief pin it within a 20 m grid point
    i, j = np.unravel_index(np.argmax(post), post.shape)
    assert abs(o_n[i] - truth[0]) <= 20.0 and abs(o_e[j] - truth[1]) <= 20.0


@pytest.mark.parametrize("blur", ["direct", "fft"])
def test_blur_adds_exactly_q(blur):
    """The discrete Gaussian has variance t exactly (t = 0.1 cell^2 here: a sampled Gaussian
    would add ~0.01), so the covariance grows by Q exactly when |Q_ne| <= min of the
    diagonals in cells, and by the conservative Q_used >= Q otherwise."""
    p = params(grid_points=32, span_floor_m=320.0, span_cap_m=320.0, reseed_fraction=0.0, blur=blur)
    state = _init(*at_cell(64.0, 64.0), np.diag([20.0**2, 15.0**2]), params=p)  # 16 sigma spans: no edge loss
    before = np.asarray(pmf_moments(state).cov)
    Q = np.array([[40.0, 15.0], [15.0, 25.0]])
    s1 = _predict(state, 0.0, 0.0, Q, 1.0, params=p)
    # fft: exact up to round-off; direct: truncated at r = 4 cells and renormalised, which
    # drops 2 sum_{k>4} k^2 T(k, t) ~ 1.3e-7 cells^2 of t = 0.1 (1.3e-6 relative)
    rtol = 1e-10 if blur == "fft" else 3e-6
    np.testing.assert_allclose(np.asarray(pmf_moments(s1).cov) - before, Q, rtol=rtol, atol=rtol * 40)
    np.testing.assert_allclose(np.asarray(s1.prior_cov) - np.asarray(state.prior_cov), Q, rtol=1e-12)
    Q2 = np.array([[40.0, -30.0], [-30.0, 25.0]])  # correlation 0.95, beyond the diagonal blur
    s2 = _predict(state, 0.0, 0.0, Q2, 1.0, params=p)
    used = np.asarray(s2.prior_cov) - np.asarray(state.prior_cov)
    np.testing.assert_allclose(np.asarray(pmf_moments(s2).cov) - before, used, rtol=rtol, atol=rtol * 45)
    assert np.linalg.eigvalsh(used - Q2).min() >= -1e-9  # conservative: Q_used - Q is PSD
    np.testing.assert_allclose(np.diag(used), np.diag(Q2) + 5.0)  # the excess |b| - min(a, c) = 5 m^2


def test_direct_and_fft_agree():
    """Both implement the same discrete Gaussian; the direct one is truncated at r = 4 cells
    and renormalised: the tail beyond holds 2 e^-t I_5(t) ~ 2 (t/2)^5 / 5! ~ 1e-6 of each
    kernel (t <= 0.34 cells^2 here), so a point's mass moves by ~1e-6 of the largest (3e-3):
    1e-8 allows for it."""
    p = params(grid_points=32, reseed_fraction=0.0)
    state = _init(*at_cell(64.0, 64.0), np.array([[900.0, 300.0], [300.0, 400.0]]), params=p)
    Q = np.array([[30.0, 8.0], [8.0, 12.0]])
    a = _predict(state, 0.0, 0.0, Q, 1.0, params=p)
    b = _predict(state, 0.0, 0.0, Q, 1.0, params=p._replace(blur="fft"))
    np.testing.assert_allclose(np.asarray(a.p), np.asarray(b.p), rtol=0, atol=1e-8)


def test_flat_terrain_follows_the_prior():
    """On flat ground the terrain carries no information: the posterior covariance follows
    the prior P0 + sum Q through 60 predictions, updates and regrids, and no fix is handed."""
    flat = make_map(np.full(SHAPE, 500.0))
    p = params(grid_points=64, reseed_fraction=0.0)
    P0 = np.diag([60.0**2, 40.0**2])
    Q = np.array([[150.0, 40.0], [40.0, 60.0]])
    rng = np.random.default_rng(2)
    state = _init(*at_cell(64.0, 64.0), P0, params=p)
    for _ in range(60):
        state = _predict(state, 0.0, 1e-7, Q, 1.0, params=p)
        state = _update(
            state, flat, 520.0 + SIGMA_M * rng.standard_normal(), params=p, height_var=jnp.nanvar(flat.heights)
        )
        state = _regrid(state, params=p)
    mom = pmf_moments(state)
    expected = P0 + 60 * Q
    # Regrids resize the grid twice here (sigma 60 -> 120 m N); each resize splats the masses
    # linearly onto a grid of spacing s = 5 sigma / 32, which adds at most s^2 / 4 = 0.6 % of
    # sigma^2 per axis; 1.5 % covers both, and the mean stays within 1 % of sigma.
    np.testing.assert_allclose(np.asarray(mom.cov), expected, rtol=0.015, atol=0.015 * expected[0, 0])
    assert np.all(np.abs(np.asarray(mom.mean)) <= 0.01 * np.sqrt(np.diag(expected)))
    assert float(mom.tv) < 0.05  # Gaussian: no multimodality
    fix = _fix(state, state.lat, state.lon, params=p)
    assert not bool(fix.accepted) and not bool(fix.gain_pd)


def ridge_map():
    """North-south ridges 240 m (8 cells) apart, a long swell north, and one bump at cell
    (70, 73) that breaks the east-west periodicity. On the equator: a metric grid's east
    cell is then 30 m to 1e-8 over the map (tan(lat) = 0), so the periods are exact."""
    r, c = np.meshgrid(np.arange(SHAPE[0]), np.arange(SHAPE[1]), indexing="ij")
    h = 500.0 + 30.0 * np.sin(2 * np.pi * c / 8.0) + 40.0 * np.sin(2 * np.pi * r / 100.0)
    h = h + 60.0 * np.exp(-0.5 * ((r - 70.0) ** 2 + (c - 73.0) ** 2) / 2.0**2)
    return make_map(h, lat0=0.0)


def test_periodic_ridges_keep_modes_until_a_feature():
    """Ridges repeat every 240 m east: the likelihood is periodic, so the posterior keeps one
    mode per period with the prior's mass ratio, and no fix is handed while it does; the
    bump then picks the true mode and the fix is handed over."""
    m = ridge_map()
    # The grid spacing divides the ridge period (15 m = 240 m / 16), so the likelihood is
    # periodic on the grid too; a fixed span (+-6.4 sigma: no mass off the grid, no floor)
    # and no blur keep the prior's ratios exact.
    p = params(grid_points=128, span_floor_m=960.0, span_cap_m=960.0, reseed_fraction=0.0)
    sigma_e = 150.0
    lat, lon = at_cell(40.0, 40.0, m)
    state = _init(lat, lon, np.diag([15.0**2, sigma_e**2]), params=p)
    prior = np.asarray(state.p)
    truth = np.array([0.0, 90.0])  # 90 m east of the INS (and of the prior mean)
    # north-east, 28 m per sample: the truth crosses the bump at sample 45; the candidates
    # one period east or west pass it >= 170 m (4 bump sigmas) away; the one that runs on the
    # truth's path 240 m north and east (12 samples ahead) has a prior e^-128 (sigma_N 15 m)
    step = np.array([20.0, 20.0])
    rng = np.random.default_rng(3)
    handed = []
    for i in range(60):
        lat1, lon1 = offset_geodetic(float(state.lat), float(state.lon), *step)
        state = _predict(state, lat1 - float(state.lat), lon1 - float(state.lon), np.zeros((2, 2)), 1.0, params=p)
        t_lat, t_lon = offset_geodetic(float(state.lat), float(state.lon), *truth)
        h, _ = terrain.height(m, t_lat, t_lon)
        state = _update(
            state, m, float(h) + SIGMA_M * rng.standard_normal(), params=p, height_var=jnp.nanvar(m.heights)
        )
        fix = _fix(state, state.lat, state.lon, params=p)
        handed.append(bool(fix.accepted))
        if i == 29:  # 30 samples in: the truth is still 15 samples (14 bump sigmas) from the bump
            mid = np.asarray(state.p)
            mid_tv = float(fix.tv)
    o_e = (np.arange(128) - 64) * float(state.spacing[1])
    marg = mid.sum(0)
    modes = (-3, -2, -1, 0, 1, 2)  # the modes on the grid (+-960 m): -630 .. 570 m east
    window = lambda j: np.abs(o_e - (truth[1] + j * 240.0)) < 100.0  # 13 columns about the mode
    mass = {j: marg[window(j)].sum() for j in modes}
    # The likelihood repeats every 16 grid columns, so post(x + 240 m) / post(x) is the prior's
    # ratio point by point (Bayes, no blur): mode j's mass is sum_x p0(x + 240 j) / p0(x) post(x)
    # over mode 0's window. The grid's east offsets use the radii at its centre, the map's at
    # the equator: 240 m differ by <= 240 lat^2 / 2 = 1e-5 m (lat <= 3e-4 rad), i.e. <= 8e-6 m
    # of height (slope 0.8), so 30 samples of |nu| <= 3 sigma move a log-ratio by <= 2.4e-4.
    cols = np.flatnonzero(window(0))
    jt = 64 + 6  # the truth's column: 90 m / 15 m
    for j in (-2, -1, 1):
        live = prior[:, cols] > 0  # rows far north underflow: no mass there, before or after
        expected = np.sum(
            np.where(live, prior[:, cols + 16 * j] / np.where(live, prior[:, cols], 1.0), 0.0) * mid[:, cols]
        )
        np.testing.assert_allclose(mass[j], expected, rtol=1e-3)
        # and so the prior's ratio at the true column (the Gaussian's), as each mode is one
        # column (30 samples make it ~1 m wide), to the same bound
        ratio = prior[:, jt + 16 * j].sum() / prior[:, jt].sum()
        np.testing.assert_allclose(mass[j] / mass[0], ratio, rtol=1e-3)
    assert sum(mass.values()) > 0.999 and min(mass[j] for j in (-1, 0, 1)) > 0.05  # live modes hold the mass
    assert mid_tv > p.unimodal_tv
    assert not any(handed[:30])  # no hand-over while multimodal
    # after the bump: one mode, at the truth, handed over
    mom = pmf_moments(state)
    assert float(mom.tv) <= p.unimodal_tv and handed[-1]
    assert np.all(np.abs(np.asarray(mom.mean) - truth) < 3 * np.sqrt(np.diag(np.asarray(mom.cov))) + 15.0)


def grid_error(state, ins_lat, ins_lon, truth_ne):
    """Posterior mean minus the truth (m, N/E), the truth given relative to the INS."""
    r_m, r_n = (float(x) for x in earth.radii(ins_lat))
    centre = np.array([(float(state.lat) - ins_lat) * r_m, (float(state.lon) - ins_lon) * r_n * math.cos(ins_lat)])
    return np.asarray(pmf_moments(state).mean) + centre - truth_ne


def np_resample(x, axis, shift, s_old, s_new):
    """NumPy reference of the regrid's resampling along one axis, point by point: refining,
    each new point's density interpolated linearly between the old points around it (times
    s_new / s_old, mass per point); coarsening, each old point's mass split linearly between
    the two new points around it. Nothing from beyond the old grid, nothing kept off the new."""
    n = x.shape[axis]
    rows = np.moveaxis(np.asarray(x), axis, 0)
    out = np.zeros_like(rows)
    old = (np.arange(n) - n // 2) * s_old
    new = shift + (np.arange(n) - n // 2) * s_new
    for i in range(n):
        for j in range(n):
            if s_new > s_old:  # splat old j onto the new points around it
                u = (old[j] - new[0]) / s_new
                w = 1.0 - abs(u - i)
            else:  # interpolate new i from the old points around it
                u = (new[i] - old[0]) / s_old
                w = (1.0 - abs(u - j)) * s_new / s_old
            if w > 0.0:
                out[i] += w * rows[j]
    return np.moveaxis(out, 0, axis)


@pytest.mark.parametrize(("s_old", "s_new", "shift"), [(4.0, 3.0, 5.3), (3.0, 4.5, -7.9), (4.0, 4.0, 8.0)])
def test_regrid_resampling_matches_numpy(s_old, s_new, shift):
    """The regrid's resampling matrix, applied as `pmf_regrid` applies it (one product per
    axis over the three channels), against the point-by-point NumPy reference: refining,
    coarsening and a whole-cell shift, along both axes. Each output is a sum of at most two
    products, in float64 to round-off (1e-14 relative, 1e-15 absolute on values of order 1)."""
    from tanjax.tan.pmf import _resample_matrix

    x = np.random.default_rng(3).random((3, 12, 12))
    W = np.asarray(_resample_matrix(12, shift, s_old, s_new))
    rows, cols = np.einsum("ik,ckj->cij", W, x), np.einsum("jk,cik->cij", W, x)
    np.testing.assert_allclose(rows, np_resample(x, 1, shift, s_old, s_new), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(cols, np_resample(x, 2, shift, s_old, s_new), rtol=1e-14, atol=1e-15)


def test_regrid_accounts_for_the_mass_outside():
    """A regrid that moves the grid 140 m west leaves a 0.3 mass outside: it becomes the
    uniform floor (lost_mass counts it), the rest is copied exactly (whole-cell shift)."""
    eps = 1e-5
    p = params(grid_points=32, span_floor_m=320.0, span_cap_m=320.0, reseed_fraction=eps)
    state = _init(*at_cell(64.0, 64.0), np.diag([30.0**2, 30.0**2]), params=p)
    q = np.zeros((32, 32))
    q[16, 0], q[16, 30] = 0.7, 0.3  # -320 m and +280 m east: mean -140 m, 7 cells
    st = _regrid(state._replace(p=jnp.asarray(q)), params=p)
    np.testing.assert_allclose(float(st.lost_mass - state.lost_mass), 0.3, rtol=1e-12)
    np.testing.assert_allclose(float(jnp.sum(st.p)), 1.0, rtol=1e-12)
    floor = ((1 - eps) * 0.3 + eps) / 32**2
    np.testing.assert_allclose(float(st.p[16, 7]), (1 - eps) * 0.7 + floor, rtol=1e-12)
    np.testing.assert_allclose(float(st.p[0, 0]), floor, rtol=1e-12)
    assert float(st.spacing[1]) == float(state.spacing[1])


def test_reseeding_refinds_a_lost_mode():
    """After a false lock (all the mass within 5 m of a point 200 m north of the truth), the
    reseeded floor lets 80 samples of rough terrain bring the posterior to the truth."""
    p = params(grid_points=32, span_floor_m=320.0, span_cap_m=320.0, reseed_fraction=1e-5)
    rng = np.random.default_rng(4)
    ins_lat, ins_lon = at_cell(64.0, 64.0)
    lock = _regrid(_init(ins_lat, ins_lon, np.diag([5.0**2, 5.0**2]), params=p), params=p)
    truth = np.array([-200.0, 0.0])
    assert np.linalg.norm(grid_error(lock, ins_lat, ins_lon, truth)) > 190.0
    for _ in range(80):
        lat1, lon1 = offset_geodetic(ins_lat, ins_lon, 15.0, 22.0)
        lock = _predict(lock, lat1 - ins_lat, lon1 - ins_lon, np.eye(2) * 4.0, 1.0, params=p)
        ins_lat, ins_lon = lat1, lon1
        t_lat, t_lon = offset_geodetic(ins_lat, ins_lon, *truth)
        h, _ = terrain.height(ROUGH, t_lat, t_lon)
        lock = _update(
            lock, ROUGH, float(h) + SIGMA_M * rng.standard_normal(), params=p, height_var=jnp.nanvar(ROUGH.heights)
        )
        lock = _regrid(lock, params=p)
    # found again: within two 20 m grid cells of the truth
    assert np.all(np.abs(grid_error(lock, ins_lat, ins_lon, truth)) < 40.0)


def _mc_track(key, lat, lon, bias, p, n_samples):
    """One Monte Carlo track: truth drawn from the prior N(0, P0), the INS moving
    north-east, samples with the given bias; -> (posterior mean - truth, cov + quantisation)."""
    P0 = jnp.diag(jnp.array([80.0**2, 80.0**2]))
    k1, k2 = jax.random.split(key)
    truth = jax.random.normal(k1, (2,)) * 80.0
    noise = jax.random.normal(k2, (n_samples,)) * SIGMA_M
    state = pmf_init(lat, lon, P0, p)
    r_m, r_n = earth.radii(lat)
    ins = jnp.stack([jnp.asarray(lat), jnp.asarray(lon)])

    def step(carry, z):
        state, ins = carry
        d = jnp.array([15.0 / r_m, 22.0 / (r_n * jnp.cos(ins[0]))])
        state = pmf_predict(state, d[0], d[1], jnp.zeros((2, 2)), 1.0, p)
        ins = ins + d
        t_lat, t_lon = ins[0] + truth[0] / r_m, ins[1] + truth[1] / (r_n * jnp.cos(ins[0]))
        h, _ = terrain.height(ROUGH, t_lat, t_lon)
        state = pmf_update(state, ROUGH, h + bias + z, p, jnp.nanvar(ROUGH.heights))
        return (pmf_regrid(state, p), ins), None

    (state, ins), _ = jax.lax.scan(step, (state, ins), noise)
    mom = pmf_moments(state)
    centre = jnp.stack([(state.lat - ins[0]) * r_m, (state.lon - ins[1]) * r_n * jnp.cos(ins[0])])
    return mom.mean + centre - truth, mom.cov + jnp.diag(state.spacing**2) / 12


def test_baro_bias_gives_no_position_bias():
    """200 tracks, 30 samples on rough terrain, a 20 m baro bias: the mean position error is
    zero within 3 standard errors per axis (the bias is marginalised per grid point)."""
    p = params(grid_points=32, span_floor_m=20.0)
    lat, lon = at_cell(40.0, 40.0)
    keys = jax.random.split(jax.random.PRNGKey(7), 200)
    run = jax.jit(jax.vmap(lambda k, b: _mc_track(k, lat, lon, b, p, 30), (0, None)))
    err, cov = (np.asarray(a) for a in run(keys, 20.0))
    ok = np.all(np.abs(err) < 100.0, axis=1)  # tracks not locked on a false mode
    assert ok.mean() >= 0.95
    e = err[ok]
    se = e.std(axis=0, ddof=1) / math.sqrt(len(e))
    assert np.all(np.abs(e.mean(axis=0)) <= 3 * se)  # 3 SE: 0.3 % false alarm per axis
    # and the same tracks without the bias: the bias moved no track's estimate by more than a metre
    err0, _ = (np.asarray(a) for a in run(keys, 0.0))
    assert np.median(np.abs(err - err0)) < 1.0
    # The posterior is consistent (its covariance plus the cells' quantisation) where the model
    # is the simulation's: without the cells' height spread (cell_variance, on by default: a
    # conservative allowance for the coarse early grid, which gives 0.59 here and fewer false
    # locks). The median of chi2(2) is 1.39; the sample median of ~190 has a 1-sigma error of
    # 10 %, and the mean is no test here (a few partly locked tracks have NEES in the hundreds).
    exact = params(grid_points=32, span_floor_m=20.0, cell_variance=False)
    err, cov = (np.asarray(a) for a in jax.jit(jax.vmap(lambda k: _mc_track(k, lat, lon, 20.0, exact, 30)))(keys))
    ok = np.all(np.abs(err) < 100.0, axis=1)
    nees = np.einsum("ti,tij,tj->t", err[ok], np.linalg.inv(cov[ok]), err[ok])
    assert 0.6 <= np.median(nees) / 1.386 <= 1.3


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (["--set", "tan.method=kalman"], "tan.method = 'kalman': expected one of 'tercom', 'pmf', 'sitan'"),
        (["--set", "pmf.grid_points=4"], "pmf.grid_points = 4: must be >= 8"),
        (["--set", "pmf.regrid_interval_samples=0"], "pmf.regrid_interval_samples = 0: must be >= 1"),
    ],
)
def test_bad_pmf_input_is_one_line_exit_2(small_config_path, tmp_path, capsys, extra, fragment):
    out = tmp_path / "r.h5"
    assert cli.main(["run", str(small_config_path), "--out", str(out), "--quiet", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and fragment in err and str(small_config_path) in err
    assert list(tmp_path.iterdir()) == []


def test_engine_runs_the_pmf(small_config, small_truth):
    """tan.method = "pmf" in the engine: the small scenario's 4 tracks take PMF fixes (the
    hand-over needs a unimodal posterior and a positive definite gain, and the filter's gate)
    and stay converged; the fix record's checks carry the PMF's tests."""
    cfg = small_config.replace(tan=TanConfig(method="pmf"))
    res = tanjax.run(cfg, small_truth, n_tracks=4)
    out = res.output
    assert res.summary.n_converged == 4
    assert out.fix_accepted.sum(axis=1).min() >= 2  # every track, at least two of six blocks
    used = out.fix_accepted
    np.testing.assert_array_equal(out.fix_checks[..., 6], used)  # in_gate: taken by the filter
    assert np.all(out.fix_checks[used][:, [0, 3, 5]])  # set up, unimodal, positive definite
    assert np.all(np.isfinite(out.fix_err[used])) and np.all(np.isnan(out.fix_err[~used]))
    # each used fix's e^T R^-1 e (its information gain's error against its R), NaN elsewhere
    assert np.all(out.fix_nis[used] >= 0) and np.all(np.isnan(out.fix_nis[~used]))
    # the tan/ record: the posterior at every attempt in the window (all six blocks here)
    post = out.tan_posterior
    assert post.shape == (4, 6, 6) and np.all(np.isfinite(post))
    assert np.all(post[..., 2:4] > 0) and np.all(np.abs(post[..., 4]) <= 1) and np.all(post[..., 5] >= 0)
    assert np.all(post[used][:, 5] <= cfg.pmf.unimodal_tv)  # handed over only when unimodal
    # its mean is the fix's information-weighted partner: within 5 sigma of the truth
    assert np.all(np.abs(post[..., :2]) <= 5 * post[..., 2:4] + 5.0)
