"""SITAN (tanjax.tan.sitan): the stochastic linearisation and tracking update against a linear
Kalman update on a plane, no update on flat ground, the misfit counted once per span, a bank
member's update against a linear Kalman update of its N/E/height state, and the acquisition
bank on a map with one distinct feature (with and without a height offset) and on a map
that repeats itself."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tanjax import earth, ins, sensors, terrain
from tanjax import filter as filt
from tanjax.tan import sitan
from tanjax.terrain._roughness import map_centre

CELL = 30.0
N = 201  # 6 km square maps
PARAMS = sitan.SitanConfig(map_height_sigma_m=0.5).params()
FP = filt.filter_params(
    filt.FilterConfig(),
    sensors.ImuConfig(grade="paper_low").params(),
    sensors.BaroConfig().params(),
    sensors.OdometerConfig().params(),
    sensors.GpsConfig().params(),
)


def _map(heights):
    return terrain.synthetic_map(heights, CELL)


def _estimate(lat, lon, P):
    nav = ins.NavState(jnp.asarray(lat), jnp.asarray(lon), jnp.asarray(400.0), jnp.array([0.0, 20.0, 0.0]), jnp.eye(3))
    return filt.init_estimate(jax.random.PRNGKey(0), nav, FP._replace(draw_initial_errors=jnp.asarray(False)))._replace(
        P=P
    )


def test_tracking_update_on_a_plane_is_the_linear_kalman_update():
    slope = np.array([0.04, -0.07])
    m = _map(terrain.plane_heights((N, N), CELL, *slope))
    lat, lon = (float(x) for x in map_centre(m))
    P = jnp.diag(jnp.asarray(np.r_[40.0**2, 25.0**2, np.full(filt.N_STATES - 2, 0.01)]))
    plane = sitan.plane_fit(m, lat, lon, P[:2, :2], PARAMS)
    # The plane is its own least-squares plane and bilinear interpolant: slope, height and
    # a zero fit residual to round-off (heights of ~400 m: 1e-12 relative).
    np.testing.assert_allclose(plane.slope, slope, rtol=1e-9)
    np.testing.assert_allclose(plane.height, float(terrain.height(m, lat, lon)[0]), rtol=1e-12)
    assert float(plane.residual_var) < 1e-18
    z = float(plane.height) - 3.0  # the terrain reads 3 m lower: the estimate is uphill of the truth
    lin = sitan.tracking_measurement(plane, z, filt.N_STATES, PARAMS)
    est, info = filt.error_update(_estimate(lat, lon, P), lin, True, FP)
    assert bool(info.accepted)
    # The linear Kalman update with H = (g_N, g_E, 1, 0, ...), R = sigma_map^2 + sigma_fit^2, residual
    # a - z (NumPy, standard form; the filter's Joseph form agrees to round-off).
    H = np.r_[np.asarray(plane.slope), 1.0, np.zeros(filt.N_STATES - 3)]
    Pn = np.asarray(P)
    S = H @ Pn @ H + PARAMS.measurement_var + float(plane.residual_var)
    K = Pn @ H / S
    np.testing.assert_allclose(np.asarray(est.P), Pn - np.outer(K, H @ Pn), rtol=1e-12, atol=1e-12)
    moved = earth.geodetic_to_ned_offset(lat, lon, 400.0, est.nav.lat, est.nav.lon, est.nav.h)
    # The estimate moves by -K (a - z) (closed loop), to the first-order geodetic offsets.
    np.testing.assert_allclose(np.asarray(moved)[:2], -K[:2] * 3.0, rtol=1e-9)


def test_flat_ground_gives_no_update():
    m = _map(np.zeros((N, N)))
    lat, lon = (float(x) for x in map_centre(m))
    P = jnp.diag(jnp.array([100.0**2, 100.0**2]))
    plane = sitan.plane_fit(m, lat, lon, P, PARAMS)
    assert np.all(np.asarray(plane.slope) == 0.0)
    assert not bool(sitan.informative(plane, P, PARAMS))


def test_misfit_is_counted_once_per_span_along_the_track():
    """n_c = max(1, 2 k sqrt(t^T P t) / |step|) times the plane's misfit, t the step's direction:
    200 m north, 50 m east sigmas (both above the min_span floor, so the fit's factor is P's
    Cholesky factor), k = 2; NumPy's span against the fit's, round-off."""
    m = _map(terrain.fractal_heights((N, N), CELL, 40.0, 600.0, seed=2))
    lat, lon = (float(x) for x in map_centre(m))
    P = np.diag([200.0**2, 50.0**2])
    white = float(sitan.plane_fit(m, lat, lon, jnp.asarray(P), PARAMS).residual_var)
    assert white > 1.0  # a rough map: the misfit is metres
    k = PARAMS.plane_sigma_k
    # along E, along N, diagonal, and 600 m east: beyond the 200 m span east, so n_c = 1 there
    for step in ([0.0, CELL], [CELL, 0.0], [CELL / np.sqrt(2)] * 2, [0.0, 600.0]):
        step = np.asarray(step)
        t = step / np.linalg.norm(step)
        n_c = max(1.0, 2 * k * np.sqrt(t @ P @ t) / np.linalg.norm(step))
        counted = float(sitan.plane_fit(m, lat, lon, jnp.asarray(P), PARAMS, jnp.asarray(step), 0.25).residual_var)
        np.testing.assert_allclose(counted, n_c * white + 0.25, rtol=1e-12)


def test_covariance_takes_the_misfit_at_the_filters_own_spread():
    """local_var = n_c sigma_fit^2 s + interp_var, s = sqrt(tr P / tr P_w): all of the misfit
    where P spans at least min_span_m (s = 1), the fraction s where the fit was widened (a
    converged filter: 3 / 2 m sigmas against the 15 m of min_span_m / k); the tracking row's R
    holds the widened misfit and its R_true the local one (NumPy, round-off)."""
    m = _map(terrain.fractal_heights((N, N), CELL, 40.0, 600.0, seed=2))
    lat, lon = (float(x) for x in map_centre(m))
    step = jnp.array([0.0, CELL])
    wide = sitan.plane_fit(m, lat, lon, jnp.diag(jnp.array([200.0**2, 50.0**2])), PARAMS, step, 0.25)
    np.testing.assert_array_equal(wide.local_var, wide.residual_var)
    P = np.diag([3.0**2, 2.0**2])
    narrow = sitan.plane_fit(m, lat, lon, jnp.asarray(P), PARAMS, step, 0.25)
    floor = (PARAMS.min_span_m / PARAMS.plane_sigma_k) ** 2  # the widened variance per axis
    s = np.sqrt(np.trace(P) / (2 * floor))
    misfit = float(narrow.residual_var) - 0.25
    assert misfit > 0.1  # 30 m half-spans of a rough map: a misfit to scale
    np.testing.assert_allclose(float(narrow.local_var), s * misfit + 0.25, rtol=1e-12)
    lin = sitan.tracking_measurement(narrow, 400.0, filt.N_STATES, PARAMS)
    np.testing.assert_allclose(lin.R, [PARAMS.measurement_var + float(narrow.residual_var)], rtol=1e-15)
    np.testing.assert_allclose(lin.R_true, [PARAMS.measurement_var + float(narrow.local_var)], rtol=1e-15)


def test_member_update_is_the_linear_kalman_update_of_its_position_and_height():
    """On a plane a member's update is the linear Kalman update of its state (N/E correction,
    height correction) with H = (g_N, g_E, -1) and nu = a(member) - z - dh, to round-off
    (NumPy), and its log-likelihood is log N(nu; 0, S). The plane is one in grid coordinates,
    so its metric slope at a member 100-200 m off the centre differs from the centre's by
    ~1e-5 (the east metres per radian change with latitude): a and g are the plane fit's at
    the member (the fit itself is the first test's)."""
    slope = np.array([0.05, -0.08])
    m = _map(terrain.plane_heights((N, N), CELL, *slope))
    lat, lon = (float(x) for x in map_centre(m))
    bank = sitan.bank_init(jnp.diag(jnp.array([60.0**2, 40.0**2])), 9.0, PARAMS)
    bank = bank._replace(correction=bank.correction.at[:, 2].set(1.5))  # a height correction already
    z = float(terrain.height(m, lat, lon)[0]) + 4.0  # the filter's height reads 4 m high
    step = jnp.array([0.0, CELL])
    new = sitan.bank_update(bank, m, lat, lon, z, step, 0.0, PARAMS)
    for i in (0, 7, len(bank.P) - 1):
        c, P = np.asarray(bank.correction[i]), np.asarray(bank.P[i])
        d = np.r_[c[:2], 0.0]
        lat_i, lon_i, _ = earth.ned_offset_to_geodetic(lat, lon, 0.0, jnp.asarray(d))
        plane = sitan.plane_fit(m, lat_i, lon_i, jnp.asarray(P[:2, :2]), PARAMS)
        np.testing.assert_allclose(plane.slope, slope, rtol=1e-4)  # the plane's, to its metric scale
        assert float(plane.residual_var) < 1e-12  # no misfit: n_c does not matter
        H = np.r_[np.asarray(plane.slope), -1.0]
        nu = float(plane.height) - z - c[2]
        S = H @ P @ H + PARAMS.measurement_var
        K = P @ H / S
        np.testing.assert_allclose(np.asarray(new.correction[i]), c - K * nu, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(np.asarray(new.P[i]), P - np.outer(K, H @ P), rtol=1e-9, atol=1e-9)
        loglik = -0.5 * (nu**2 / S + np.log(2 * np.pi * S))
        np.testing.assert_allclose(float(new.log_weight[i] - bank.log_weight[i]), loglik, rtol=1e-9)


def _drive(m, offset_ne, n=120, seed=0, height_offset=0.0):
    """Terrain samples along an eastward line through the map centre (one per cell), the INS
    displaced from the truth by offset_ne (m) and its height by height_offset (m);
    -> (INS lat [n], lon [n], z [n])."""
    lat0, lon0 = (float(x) for x in map_centre(m))
    east = (np.arange(n) - n / 2) * CELL
    d = np.stack([np.zeros(n), east, np.zeros(n)], axis=1)
    lat_t, lon_t, _ = earth.ned_offset_to_geodetic(lat0, lon0, 0.0, jnp.asarray(d))
    z = np.asarray(terrain.height_bicubic(m, lat_t, lon_t)[0])
    z = z + height_offset + 0.5 * np.random.default_rng(seed).standard_normal(n)  # the map sigma
    d_ins = d + np.r_[offset_ne, 0.0]
    lat_i, lon_i, _ = earth.ned_offset_to_geodetic(lat0, lon0, 0.0, jnp.asarray(d_ins))
    return np.asarray(lat_i), np.asarray(lon_i), z


def _run_bank(m, offset_ne, P_ne, height_offset=0.0, height_var=0.0):
    bank = sitan.bank_init(jnp.asarray(P_ne), height_var, PARAMS)
    lat, lon, z = _drive(m, offset_ne, height_offset=height_offset)
    step_ne = jnp.array([0.0, CELL])
    step = jax.jit(lambda b, x: (sitan.bank_update(b, m, x[0], x[1], x[2], step_ne, 0.0, PARAMS), None))
    bank, _ = jax.lax.scan(step, bank, jnp.stack([lat, lon, z], axis=1))
    return bank


def test_bank_collapses_onto_the_member_nearest_the_truth():
    """One distinct feature in flat land, a hill with a lower shoulder: the eastward track
    crosses its flank (the hill's centre 250 m north of it, which alone would leave the
    mirror track 500 m north as likely), the shoulder 300 m south. The INS is 5 cells
    (150 m) north-east of the truth: the bank (+-3 sigma of 100 m) collapses onto the member
    seeded nearest the true correction, and its fix is within 3 sigma of the truth."""
    north, east = ((np.arange(N) - N // 2)[:, None] * CELL, (np.arange(N) - N // 2)[None, :] * CELL)
    bump = lambda n0, e0, width: np.exp(-((north - n0) ** 2 + (east - e0) ** 2) / (2 * width**2))
    hill = 60.0 * bump(250.0, -300.0, 250.0) + 25.0 * bump(-300.0, 300.0, 200.0)
    m = _map(hill)
    offset = np.array([150.0 / np.sqrt(2)] * 2)  # INS minus truth
    bank = _run_bank(m, offset, np.diag([100.0**2, 100.0**2]))
    fix = sitan.bank_fix(bank, PARAMS)
    assert bool(fix.collapsed)
    nearest = int(np.argmin(np.linalg.norm(np.asarray(bank.seed_correction[:, :2]) + offset, axis=1)))
    assert int(fix.best) == nearest
    err = np.asarray(fix.correction) + offset  # the fix's position minus the truth
    assert err @ np.linalg.solve(np.asarray(fix.R), err) < 3.0**2 * 2


def test_bank_shift_keeps_the_hand_over_where_it_was():
    """Another aid moving the INS by d during the acquisition moves every member's correction
    and every seed's by -d (`bank_shift`): the hand-over's fix, INS + z, its R and its winner
    stay where they were. A seed left behind puts the information gain's prior d off:
    z = R (P_post^-1 c - P_seed^-1 c0) then moves by -R P_post^-1 d, not -d (here ~0.2 m
    of d = 43 m: the seed 100 m wide, the winner a few metres)."""
    north, east = ((np.arange(N) - N // 2)[:, None] * CELL, (np.arange(N) - N // 2)[None, :] * CELL)
    bump = lambda n0, e0, width: np.exp(-((north - n0) ** 2 + (east - e0) ** 2) / (2 * width**2))
    m = _map(60.0 * bump(250.0, -300.0, 250.0) + 25.0 * bump(-300.0, 300.0, 200.0))
    bank = _run_bank(m, np.array([150.0 / np.sqrt(2)] * 2), np.diag([100.0**2, 100.0**2]))
    d = jnp.array([37.0, -21.0])
    fix, moved = sitan.bank_fix(bank, PARAMS), sitan.bank_fix(sitan.bank_shift(bank, d), PARAMS)
    assert bool(fix.collapsed) and bool(moved.collapsed) and int(moved.best) == int(fix.best)
    # z is a difference of information-weighted means of ~100 m: round-off ~1e-12 m
    np.testing.assert_allclose(np.asarray(moved.correction), np.asarray(fix.correction - d), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(moved.R), np.asarray(fix.R))
    left_behind = bank._replace(correction=bank.correction.at[:, :2].add(-d))  # the seeds not moved
    off = np.asarray(sitan.bank_fix(left_behind, PARAMS).correction - (fix.correction - d))
    assert np.linalg.norm(off) > 0.01  # the check above would see it


def test_bank_estimates_a_height_offset_and_still_collapses_onto_the_truth():
    """The same feature, the filter's height 8 m high (2 sigma of a 4 m barometer bias; the
    members' height prior is the filter's 4 m): every member's innovations carry the offset,
    which each estimates in its height correction, so the bank still collapses onto the
    member seeded nearest the truth, whose height correction is within 3 of its sigmas of
    -8 m, and the fix within 3 sigma of the truth."""
    north, east = ((np.arange(N) - N // 2)[:, None] * CELL, (np.arange(N) - N // 2)[None, :] * CELL)
    bump = lambda n0, e0, width: np.exp(-((north - n0) ** 2 + (east - e0) ** 2) / (2 * width**2))
    m = _map(60.0 * bump(250.0, -300.0, 250.0) + 25.0 * bump(-300.0, 300.0, 200.0))
    offset = np.array([150.0 / np.sqrt(2)] * 2)
    bank = _run_bank(m, offset, np.diag([100.0**2, 100.0**2]), height_offset=8.0, height_var=16.0)
    fix = sitan.bank_fix(bank, PARAMS)
    assert bool(fix.collapsed)
    nearest = int(np.argmin(np.linalg.norm(np.asarray(bank.seed_correction[:, :2]) + offset, axis=1)))
    assert int(fix.best) == nearest
    dh, var_h = float(bank.correction[nearest, 2]), float(bank.P[nearest, 2, 2])
    assert abs(dh + 8.0) < 3.0 * np.sqrt(var_h)
    err = np.asarray(fix.correction) + offset
    assert err @ np.linalg.solve(np.asarray(fix.R), err) < 3.0**2 * 2


@pytest.mark.parametrize("north_offset", [0.0, 120.0])
def test_bank_does_not_collapse_while_the_candidates_tie(north_offset):
    """North-south ridges (constant along north, rough across): driving east, members that
    differ only by their north correction see the same terrain and tie, and the group that
    agrees with the best one stays far below collapse_weight: nothing is handed over."""
    m = _map(terrain.ridge_heights((N, N), CELL, 40.0, 1500.0, hurst=1.0, seed=3))
    bank = _run_bank(m, np.array([north_offset, 60.0]), np.diag([100.0**2, 100.0**2]))
    w = np.asarray(sitan.bank_weights(bank)).reshape(PARAMS.bank_side, PARAMS.bank_side)
    assert not bool(sitan.bank_fix(bank, PARAMS).collapsed)
    # Members of one column tie up to the geodetic conversion of their offsets (a member's
    # east offset becomes a longitude at its own latitude, so the profiles it samples differ
    # by millimetres): measured 0.45 % apart in weight; allow 2 %.
    column = w[:, np.argmax(w.sum(axis=0))]
    assert column.max() <= 1.02 * column.min()
    # The east correction is found: the column of members nearest 60 m east holds the mass.
    assert w.sum(axis=0).max() > 0.9


def test_bank_has_no_lapack_calls():
    """The bank's linear algebra is closed-form array arithmetic: a batched LAPACK call over
    tracks x members splits its batch over XLA's CPU thread pool from inside a device's
    execution, and with one device per core the two devices' runs deadlocked (SITAN at 500
    tracks per device on two cores hung with both pool threads in lapack_dgetrf). The
    vmapped bank update and collapse test lower to no custom call."""
    m = _map(terrain.fractal_heights((N, N), CELL, 40.0, 600.0, seed=2))
    lat, lon = map_centre(m)
    P = jnp.eye(2) * 150.0**2
    bank = jax.vmap(lambda _: sitan.bank_init(P, 16.0, PARAMS))(jnp.arange(4))
    update = jax.vmap(sitan.bank_update, (0,) + (None,) * 7)
    for f, args in (
        (update, (bank, m, lat, lon, 400.0, jnp.array([0.0, CELL]), 0.01, PARAMS)),
        (jax.vmap(sitan.bank_fix, (0, None)), (bank, PARAMS)),
    ):
        text = jax.jit(f, static_argnums=len(args) - 1).lower(*args).as_text()
        assert "custom_call" not in text
