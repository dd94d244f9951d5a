"""The posterior Cramér–Rao bound (`engine.posterior_bound`): a plane gives the covariance of
a linear Kalman filter with the plane's gradient in H, flat ground gives no horizontal
terrain information, the engine's errors never beat the bound, and the point-mass filter
reaches it on a rough map."""

import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import LONG_SMALL_OVERRIDES, SMALL_CONFIG
from scipy.stats import chi2

import tanjax
from tanjax import engine, ins, terrain
from tanjax import filter as filt
from tanjax.config import apply_overrides, from_dict

# The point-mass filter as Bergman runs it: a grid that resolves the posterior (the
# default 120 m span floor, kept for the search after a false lock, gives 3.75 m cells),
# the likelihood of the modelled errors alone (the default's 1 m allowance keeps the
# drifting Table 2 rows honest) and frequent hand-overs.
PMF_AT_THE_BOUND = [
    "tan.method=pmf",
    "pmf.grid_points=64",  # over the 30 m span floor: 0.94 m cells, as measured below
    "pmf.span_floor_m=30.0",
    "pmf.map_height_sigma_m=0.0",
    "tercom.fix_interval_samples=4",
]


@pytest.fixture(scope="module")
def compiled(small_config, small_truth):
    _, shared, params = engine.compile_tracks(small_config, small_truth)
    schedule = engine.make_schedule(small_config, small_truth.truth, small_truth.terrain_map)
    return shared, params, schedule


def _with_heights(params, heights):
    return params._replace(terrain=params.terrain._replace(heights=jnp.asarray(heights)))


def _numpy_bound(shared, params, schedule, gradient, terrain_var):
    """The recursion written out: P <- Phi P Phi^T + Q, then per measurement row
    P <- P - P h h^T P / (h^T P h + r) (the standard form, not Joseph), with Phi, Q, H and R
    of the filter's own models at the truth and H = (gradient, 1) on N/E/D for the terrain
    samples (zero clearance)."""
    flat = jax.tree.map(lambda a: np.asarray(a).reshape((-1,) + a.shape[3:]), shared.epochs)
    fp, shape = params.filter, schedule.epoch
    start = filt.init_estimate(jax.random.PRNGKey(0), shared.nav0, fp._replace(draw_initial_errors=jnp.asarray(False)))
    P = np.asarray(start.P)  # P0 = diag(init_sigma^2), the baro scale factor at the initial height in state 17
    out = []
    for k in range(flat.epoch.shape[0]):
        tr = jax.tree.map(lambda a, k=k: a[k], flat.truth)
        nav = ins.NavState(tr.lat, tr.lon, tr.h, tr.v_ned, tr.C_bn)
        imu = flat.imu[k]
        phi, q = filt.transition(nav, imu[:, :3].mean(0), imu[:, 3:].mean(0), shape.dt_epoch, fp.noise)
        phi, q = np.asarray(phi), np.asarray(q)
        P = phi @ P @ phi.T + q
        est = start._replace(nav=nav, P=jnp.asarray(P))
        rows = []
        if flat.aids.baro[k]:
            lin = filt.baro_model(est, tr.h, fp)
            rows.append((np.asarray(lin.H)[0], float(lin.R[0])))
        if flat.aids.odometer[k]:
            lin = filt.odometer_model(est, 0.0, fp)
            rows.append((np.asarray(lin.H)[0], float(lin.R[0])))
        if flat.aids.terrain_sample[k]:
            h = np.zeros(P.shape[0])
            h[:2], h[2] = gradient[k], 1.0
            rows.append((h, terrain_var))
        for h, r in rows:
            u = P @ h
            P = P - np.outer(u, u) / (h @ u + r)
        if (k + 1) % schedule.epochs_per_output == 0:
            out.append(np.sqrt(np.diag(P)[:3]))
    return np.array(out)[: schedule.n_outputs]


def test_bound_on_a_plane_is_the_linear_kalman_filter_with_its_gradient(compiled):
    shared, params, schedule = compiled
    rows, cols = params.terrain.heights.shape
    cell = float(np.asarray(params.terrain.spacing_m)[0])
    plane = 400.0 + terrain.plane_heights((rows, cols), cell, slope_north=0.03, slope_east=-0.05)
    params = _with_heights(params, plane)
    got = engine.posterior_bound(shared, params, schedule, params.terrain).pos_sigma
    flat = shared.epochs.truth
    lat, lon = (np.asarray(a).ravel() for a in (flat.lat, flat.lon))
    gradient = np.asarray(terrain.gradient_bicubic(params.terrain, lat, lon)[0])
    # The gradient used is the plane's: Catmull-Rom reproduces a plane, and the fractal map is
    # a metric grid, so its slope in m/m is the plane's to round-off (measured 1.4e-13).
    np.testing.assert_allclose(gradient, np.broadcast_to([0.03, -0.05], gradient.shape), rtol=1e-9)
    var = float(engine.terrain_variance(shared, params, params.terrain))
    # A perfect map: nothing the navigator cannot know, R = baro noise^2 (on the fractal map
    # too, whose bilinear interpolant differs from the bicubic ground: that is a navigator's
    # choice, not in the bound).
    np.testing.assert_allclose(var, params.baro.noise_sigma**2, rtol=1e-9)
    fractal = compiled[1]
    assert float(engine.terrain_variance(shared, fractal, fractal.terrain)) == fractal.baro.noise_sigma**2
    ref = _numpy_bound(shared, params, schedule, gradient, var)
    # Two float64 evaluations of one recursion (Joseph vs standard form) over 96 epochs:
    # measured 1.8e-15 relative; 1e-12 leaves room for other summation orders.
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    # The route runs west -> east: the odometer holds the east (along-track) error, the north
    # (cross-track) one grows unaided; the plane's north slope observes it.
    level = _with_heights(params, np.full((rows, cols), 400.0))
    flat_ground = engine.posterior_bound(shared, level, schedule, level.terrain)
    assert got[-1, 0] < 0.5 * flat_ground.pos_sigma[-1, 0]


def test_bound_on_flat_ground_has_no_horizontal_terrain_information(compiled):
    """Level ground tells the vehicle its height (zero clearance) but nothing of where it is:
    the N/E bound is the bound without terrain aiding, up to the weak coupling of the
    vertical channel into the horizontal one (measured 1.6e-4 relative; 1e-3 allowed), while
    the down bound falls from the barometer's metres to below 1 m."""
    shared, params, schedule = compiled
    flat = _with_heights(params, np.full(params.terrain.heights.shape, 400.0))
    got = engine.posterior_bound(shared, flat, schedule, flat.terrain)
    off = schedule._replace(epoch=schedule.epoch._replace(terrain=False))
    unaided = engine.posterior_bound(shared, flat, off, flat.terrain)
    np.testing.assert_allclose(got.pos_sigma[:, :2], unaided.pos_sigma[:, :2], rtol=1e-3)
    assert got.pos_sigma[-1, 2] < 1.0 < unaided.pos_sigma[-1, 2]


def test_engine_errors_are_not_below_the_bound(small_config, small_truth):
    """The bound is a lower bound on the error covariance of any estimator: over the TERCOM
    window, each axis's mean square error over the tracks and epochs may not lie below the
    bound's mean square beyond sampling error. With N tracks, sum e^2 / sigma^2 over the
    tracks is at least chi2(N) at a single epoch (time-correlated errors make the window
    average no better than one epoch): the bound is the 0.1 % quantile of chi2(N) / N."""
    res = tanjax.run(small_config, small_truth, n_tracks=8)
    w = tanjax.metrics.window_mask(res.time_s, res.summary.window_s)
    mse = np.mean(res.output.pos_err[:, w, :] ** 2, axis=(0, 1))
    bound = np.mean(res.bound.pos_sigma[w] ** 2, axis=0)
    n = res.output.pos_err.shape[0]
    assert np.all(mse >= bound * chi2.ppf(1e-3, n) / n), (mse, bound)
    np.testing.assert_allclose(res.summary.bound_rms_ned_m, np.sqrt(bound), rtol=1e-12)


def test_point_mass_filter_reaches_the_bound_on_a_rough_map():
    """Bergman's result: after convergence the point-mass filter's posterior mean is
    efficient. The small fractal map (sigma_T 60 m over 800 m), 240 s, 128 tracks; over the
    second half, at its fix attempts, the PMF's own RMSE is within 25 % of the PCRB on each
    axis (measured 1.06 / 1.16 N/E at seed 11, 1.04 / 1.18 at seed 2, standard error 0.03 from
    the tracks' spread) and not below it beyond sampling error (the chi2 quantile of
    `test_engine_errors_are_not_below_the_bound`). The grid resolves the posterior (a 30 m
    span floor: 0.94 m cells), takes no allowance beyond the modelled errors and hands over
    every 4 samples; with 3.75 m cells and every 16 samples 1.29 / 2.17
    (experiments/pmf_efficiency.py)."""
    data = apply_overrides(tomllib.loads(SMALL_CONFIG), LONG_SMALL_OVERRIDES)
    cfg = from_dict(apply_overrides(data, PMF_AT_THE_BOUND))
    res = tanjax.run(cfg, n_tracks=128)
    assert res.summary.n_converged == 128
    window = (120.0, res.time_s[-1])
    c = res.stats.converged
    eff = tanjax.metrics.posterior_efficiency(
        res.output.tan_posterior, res.fix_time_s, c, res.bound.pos_sigma, res.time_s, window
    )
    ratio = eff.rmse_ne_m / eff.bound_rms_ne_m
    assert np.all(ratio <= 1.25), ratio
    assert np.all(ratio**2 >= chi2.ppf(1e-3, c.sum()) / c.sum()), ratio
