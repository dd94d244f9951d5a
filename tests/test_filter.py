"""The error-state filter (17 states and the barometer error): error model, discretisation, updates, conventions.

Closed-loop Monte Carlo statistics (NEES, aiding gains, bias convergence, a 1 h run) are
in test_filter_consistency.py.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _closed_loop import level_trajectory, turning_profile
from scipy.stats import chi2

from tanjax import earth, ins, sensors
from tanjax import filter as filt
from tanjax.rotations import dcm_from_euler, mat3, rotvec_log

IMU = sensors.imu_grade("paper_low")
BARO = sensors.BaroConfig().params()
ODO = sensors.OdometerConfig().params()
GPS = sensors.GpsConfig().params()
N = filt.N_STATES  # 17 paper states and the barometer error


def params(**cfg):
    return filt.filter_params(filt.FilterConfig(**cfg), IMU, BARO, ODO, GPS)


def moving_estimate(seed, P=None):
    """A tilted, moving estimate with non-zero biases and clock, and a random SPD P
    (NumPy draws: eager jax.random would compile a kernel per shape)."""
    nav = ins.NavState(
        jnp.asarray(0.6),
        jnp.asarray(0.2),
        jnp.asarray(350.0),
        jnp.array([12.0, -15.0, 0.8]),
        jnp.asarray(np.asarray(dcm_from_euler(0.05, -0.03, 2.2))),
    )
    if P is None:
        a = np.random.default_rng(seed).normal(size=(N, N)) * 0.3
        d = np.ones(N)
        d[18] = 0.01  # the baro scale factor is dimensionless: sigma ~ 0.01, not ~1
        P = jnp.asarray(d[:, None] * (a @ a.T + 0.05 * np.eye(N)) * d[None, :])
    baro = filt.BaroEstimate(jnp.asarray(-0.7), jnp.asarray(2.5), jnp.asarray(0.004), jnp.asarray(349.2))
    return filt.Estimate(
        nav, jnp.array([1e-3, -2e-3, 5e-4]), jnp.array([1e-6, 2e-6, -3e-6]), jnp.array([35.0, 0.4]), P, baro
    )


# --- the error model against the nonlinear INS -------------------------------------------


def test_linear_error_model_matches_two_strapdown_runs():
    """Each INS error state alone (and all together), propagated 60 s by the product of the
    1 Hz Phi's, equals the difference of a perturbed and an errorless strapdown run.

    Moving, tilted (roll 5 deg, pitch -3 deg) vehicle at 20 m/s with 10 s turns at 9 deg/s,
    50 Hz IMU. Perturbations: 10 m, 0.1 m/s, 1 mrad, 1 mg, 10 deg/h (x1.03 so the bias runs
    differ from the turn-on grade). Tolerance per column and per group (position, velocity,
    attitude): 5e-3 of that group's peak response, plus a round-off floor (1e-6 m, 1e-9 m/s,
    1e-11 rad: float64 lat/lon resolution 1e-9 m and 3000 IMU steps of DCM products). The
    5e-3 covers the second-order terms of the nonlinear INS (perturbation x relative size,
    about 1e-3 for 1 mrad tilts with 60 s of growth) and the mid-epoch attitude of a 9 deg
    turn step (theta^2 / 24 = 1e-3); measured worst case 2e-3. A wrong sign or a missing
    coupling (Coriolis, Earth-rate gradient, gravity gradient, Schuler) changes its column by
    tens of percent or more.
    """
    dt, ipe, T = 0.02, 50, 60.0
    n = int(T / dt)
    traj = level_trajectory(
        20.0,
        turning_profile(n, dt, leg_s=15.0, turn_s=10.0, rate_deg_s=9.0),
        dt,
        roll=np.deg2rad(5.0),
        pitch=np.deg2rad(-3.0),
    )
    noise = params().noise
    nav0 = jax.tree.map(lambda a: a[0], traj.nav)
    truth = jax.tree.map(lambda a: a[::ipe], traj.nav)
    scale = 1.03 * np.array([10.0] * 3 + [0.1] * 3 + [1e-3] * 3 + [sensors.G0 * 1e-3] * 3 + [np.deg2rad(10 / 3600)] * 3)
    signs = np.array([1, -1, 1, -1, 1, 1, -1, 1, 1, 1, -1, 1, 1, 1, -1])
    e0 = np.concatenate([np.diag(scale), (signs * scale)[None]])

    def columns(e0):
        nav = filt.correct_nav(nav0, -e0[:9])  # the INS starts with errors e0[:9]
        imu = traj.imu + (-e0[9:15])  # bias estimate 0, so the bias error is -bias
        out = ins.strapdown(nav, imu, dt, decimation=ipe)
        nonlinear = jnp.concatenate(
            [
                earth.geodetic_to_ned_offset(truth.lat, truth.lon, truth.h, out.lat, out.lon, out.h),
                out.v_ned - truth.v_ned,
                rotvec_log(mat3(out.C_bn, jnp.swapaxes(truth.C_bn, -1, -2))),
            ],
            -1,
        )
        mean = imu.reshape(-1, ipe, 6).mean(1)
        ends = jax.tree.map(lambda a: a[1:], out)
        phis = jax.vmap(lambda nv, m: filt.transition(nv, m[:3], m[3:], ipe * dt, noise)[0])(ends, mean)

        def _step(x, phi):
            x = phi @ x
            return x, x[:9]

        x0 = jnp.concatenate([e0, jnp.zeros(N - 15)])
        _, linear = jax.lax.scan(_step, x0, phis)
        return nonlinear, jnp.concatenate([x0[None, :9], linear])

    nonlinear, linear = (np.asarray(a) for a in jax.jit(jax.vmap(columns))(jnp.asarray(e0)))
    floors = {0: 1e-6, 3: 1e-9, 6: 1e-11}
    for i in range(e0.shape[0]):
        for g, floor in floors.items():
            peak = np.abs(nonlinear[i, :, g : g + 3]).max()
            err = np.abs(nonlinear[i, :, g : g + 3] - linear[i, :, g : g + 3]).max()
            assert err <= 5e-3 * peak + floor, (i, g, err, peak)
    # The responses are not trivially small: 1 mg of bias gives ~18 m in 60 s.
    assert np.abs(nonlinear[9, -1, 0:3]).max() > 10.0


def test_clock_and_bias_blocks_match_exact_discretisation():
    """Phi and Q_d of the clock block against the sensor model's exact discretisation
    (`sensors.clock_transition`, an independent closed form), and a Gauss-Markov bias
    (and the barometer error) over one 1 s epoch against exp(-dt/tau). The second-order series is exact to
    O((dt/tau)^2) in Phi and O(dt/tau) in the q_d dt^3 part of Q11: tolerances 1e-5 and
    2 dt/tau_c = 2e-3 relative."""
    cfg_gm = filt.FilterConfig(bias_model="gauss_markov")
    imu = IMU._replace(accel_bias=0.0, accel_gm_sigma=1e-3, accel_gm_tau=100.0)
    p = filt.filter_params(cfg_gm, imu, BARO, ODO, GPS)
    nav = moving_estimate(0).nav
    phi, q = jax.jit(filt.transition)(nav, jnp.array([0.1, 0.2, -9.8]), jnp.array([0.0, 0.0, 0.1]), 1.0, p.noise)
    phi_c, q_c = sensors.clock_transition(GPS, 1.0)
    np.testing.assert_allclose(phi[15:17, 15:17], phi_c, rtol=1e-5)
    np.testing.assert_allclose(q[15:17, 15:17], q_c, rtol=1e-3)
    # the barometer error as the sensor's Gauss-Markov process (tau 500 s, sigma^2 = bias^2
    # + atmosphere^2); the scale factor a random constant (no drive, no coupling)
    b = np.exp(-1.0 / 500.0)
    np.testing.assert_allclose(phi[17, 17], b, rtol=1e-6)
    np.testing.assert_allclose(q[17, 17], 26.0 * (1 - b**2), rtol=1e-4)
    np.testing.assert_array_equal(phi[18], np.eye(N)[18])
    np.testing.assert_array_equal(q[18], 0.0)
    a = np.exp(-1.0 / 100.0)
    np.testing.assert_allclose(np.diag(phi[9:12, 9:12]), a, rtol=1e-6)
    # Q_bb of a Gauss-Markov bias: sigma^2 (1 - a^2).
    np.testing.assert_allclose(np.diag(q[9:12, 9:12]), 1e-6 * (1 - a**2), rtol=1e-4)


def test_predict_propagates_estimates_and_keeps_P_symmetric():
    """predict moves the bias and clock estimates with the mean of their models
    (b <- e^{-dt/tau} b, c_bias <- c_bias + tau (1 - e^{-dt/tau}) c_drift) and gives an
    exactly symmetric P; with random constants the bias estimates stay. The second-order
    series differs from the exponential by (dt/tau)^3 / 6 = 1.3e-6 at tau = 50 s:
    tolerance 1e-5."""
    imu = IMU._replace(accel_gm_sigma=1e-3, accel_gm_tau=100.0, gyro_gm_sigma=1e-6, gyro_gm_tau=50.0)
    est = moving_estimate(1)
    f, w = jnp.array([0.3, -0.1, -9.7]), jnp.array([0.01, 0.0, 0.05])
    for model, a_acc, a_gyr in (("gauss_markov", np.exp(-0.01), np.exp(-0.02)), ("random_walk", 1.0, 1.0)):
        p = filt.filter_params(filt.FilterConfig(bias_model=model), imu, BARO, ODO, GPS)
        out = jax.jit(filt.predict)(est, f, w, 1.0, p)
        np.testing.assert_allclose(out.accel_bias, a_acc * est.accel_bias, rtol=1e-5)
        np.testing.assert_allclose(out.gyro_bias, a_gyr * est.gyro_bias, rtol=1e-5)
        tau = GPS.clock_drift_tau
        drift = est.clock[1]
        np.testing.assert_allclose(
            out.clock, [est.clock[0] + tau * (1 - np.exp(-1 / tau)) * drift, np.exp(-1 / tau) * drift], rtol=1e-5
        )
        assert np.array_equal(np.asarray(out.P), np.asarray(out.P).T)
        assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(out.nav), jax.tree.leaves(est.nav)))


def test_predicted_baro_lag_is_the_sensor_lag():
    """predict's lag estimate is the barometer model's own discrete lag (`baro_measure`)
    when the INS height is the true height: a terrain-following climb and descent (+-6 m/s,
    changing within a second) read through tau = 1 s, the filter's lag equal to the
    sensor's to round-off (1e-12 m on errors of metres), and the reading minus lag and
    bias estimate (`baro_altitude`) is the true height plus the sensor's other errors."""
    t = np.arange(1.0, 61.0)
    h = 350.0 + 30.0 * np.sin(0.2 * t) + 8.0 * np.sin(1.3 * t)
    baro = BARO._replace(bias_sigma=0.0, scale_factor_sigma=0.0, atmospheric_sigma=0.0, noise_sigma=0.0)
    p = filt.filter_params(filt.FilterConfig(), IMU, BARO, ODO, GPS)  # the lag of BARO, tau = 1 s
    est = moving_estimate(9)
    nav0 = est.nav._replace(h=jnp.asarray(h[0]))
    est = est._replace(nav=nav0, baro=filt.BaroEstimate(jnp.asarray(0.0), jnp.asarray(0.0), jnp.asarray(0.0), nav0.h))
    state = sensors.init_baro(jax.random.PRNGKey(0), baro)
    state, _ = sensors.baro_measure(state, baro, jnp.zeros(2), h[0], 1.0)  # the sensor starts settled at h[0]
    f, w = jnp.array([0.0, 0.0, -9.8]), jnp.zeros(3)
    step = jax.jit(lambda e, hk: filt.predict(e._replace(nav=e.nav._replace(h=hk)), f, w, 1.0, p))
    lags, sensor = [], []
    for hk in h[1:]:
        est = step(est, jnp.asarray(hk))
        state, reading = sensors.baro_measure(state, baro, jnp.zeros(2), hk, 1.0)
        lags.append(float(est.baro.lag))
        sensor.append(float(reading - hk))
        np.testing.assert_allclose(filt.baro_altitude(est, reading), hk, rtol=0, atol=1e-9)
    np.testing.assert_allclose(lags, sensor, rtol=0, atol=1e-12)
    assert np.abs(sensor).max() > 5.0  # the lag error the steady-state form gets wrong is metres


# --- measurement models ------------------------------------------------------------------


def _with_error(est, e):
    """The estimate whose error state is e (feedback removes -e, i.e. adds e)."""
    return filt.feedback(est, -e, est.P, params())


@pytest.mark.parametrize("name", ["odometer", "nonholonomic", "baro", "fix_ne", "fix_ned", "pseudoranges"])
def test_measurement_sensitivity_is_the_jacobian_of_the_prediction(name):
    """H of every measurement model equals the exact derivative (jax.jacfwd) of its
    residual with respect to the error state, where an error state e means the estimate
    feedback(est, -e): the H's and the feedback use one convention.

    The odometer, non-holonomic, baro and pseudorange H's are the exact derivatives: they
    must agree to float64 round-off, 1e-12 relative to the largest entry (measured: 2e-16).
    A position fix's H is the first-order NED offset, which drops the dependence of the
    metres-per-radian scale (R + h) on the height and latitude errors: terms of relative
    size |fix - estimate| / R (here 12 m / 6.4e6 m = 1.9e-6; measured 1.7e-6), so the
    bound is twice that."""
    est = moving_estimate(2)
    p = params()
    r_u = earth.geodetic_to_ecef(est.nav.lat, est.nav.lon, est.nav.h)
    _, gps_meas = jax.jit(sensors.gps_measure)(
        sensors.init_gps(jax.random.PRNGKey(3), GPS), GPS, jnp.zeros(50), r_u, 100.0, 1.0
    )
    fix2 = filt.PositionFix(est.nav.lat + 1e-6, est.nav.lon - 2e-6, jnp.diag(jnp.array([25.0, 16.0])))
    fix3 = filt.PositionFix(fix2.lat, fix2.lon, jnp.eye(3) * 9.0, est.nav.h + 3.0)
    model = {
        "odometer": lambda e: filt.odometer_model(e, 20.0, p),
        "nonholonomic": lambda e: filt.nonholonomic_model(e, p),
        "baro": lambda e: filt.baro_model(e, 349.0, p),
        "fix_ne": lambda e: filt.position_fix_model(e, fix2),
        "fix_ned": lambda e: filt.position_fix_model(e, fix3),
        "pseudoranges": lambda e: filt.pseudorange_model(e, gps_meas, p),
    }[name]
    H = np.asarray(jax.jit(lambda e: model(e).H)(est))
    J = np.asarray(jax.jit(jax.jacfwd(lambda e: model(_with_error(est, e)).residual))(jnp.zeros(N)))
    if name.startswith("fix"):
        offset = earth.geodetic_to_ned_offset(est.nav.lat, est.nav.lon, est.nav.h, fix2.lat, fix2.lon, est.nav.h)
        relative = 2 * float(np.linalg.norm(np.asarray(offset))) / earth.A
    else:
        relative = 1e-12
    np.testing.assert_allclose(H, J, rtol=0, atol=relative * np.abs(J).max())
    assert np.abs(J).max() > 0.5


def test_map_height_residual_is_its_h_times_the_error_on_a_plane():
    """A vehicle on a planar ground of slope g (N/E, m/m): the map under the estimate reads
    the true altitude plus g . (p^ - p), so h_map - h^ = g . dp_NE + dp_D = H e for the
    estimate whose error state is e. The N/E offset is first order in e (relative |e| / R,
    1e-6 here, as the position fix's bound in the test above); the D part is exact."""
    truth = moving_estimate(4)
    e = np.zeros(N)
    e[:3] = [12.0, -7.0, 2.5]
    est = _with_error(truth, jnp.asarray(e))
    g = np.array([0.12, -0.05])
    t, n = truth.nav, est.nav
    offset = np.asarray(earth.geodetic_to_ned_offset(t.lat, t.lon, t.h, n.lat, n.lon, n.h))  # p^ - p
    h_map = float(t.h) + g @ offset[:2]
    model = filt.map_height_model(est, h_map, jnp.asarray(g), 0.5)
    H = np.asarray(model.H)[0]
    np.testing.assert_array_equal(H[:3], [g[0], g[1], 1.0])
    assert not np.any(H[3:])
    np.testing.assert_allclose(float(model.residual[0]), H @ e, rtol=0, atol=2 * np.abs(e).max() ** 2 / earth.A + 1e-9)
    np.testing.assert_allclose(model.R, [0.5])


def test_position_fix_carries_its_misregistration_rows():
    """A fix of a position behind the last (TERCOM's profile): H = [I 0] with H_vel in the
    N/E velocity columns and H_err added over the whole state, exactly as given."""
    est = moving_estimate(2)
    rng = np.random.default_rng(1)
    H_vel, H_err = rng.normal(size=(3, 2)), rng.normal(size=(3, N))
    fix = filt.PositionFix(est.nav.lat, est.nav.lon, jnp.eye(3), est.nav.h, jnp.asarray(H_vel), jnp.asarray(H_err))
    H = np.eye(3, N)
    H[:, 3:5] = H_vel
    np.testing.assert_array_equal(np.asarray(filt.position_fix_model(est, fix).H), H + H_err)


def test_widen_position_adds_to_the_horizontal_position_and_velocity_blocks():
    """A re-opened search: C_pos on P's N/E position block, C_vel on its N/E velocity block,
    every other entry untouched; nothing where not enabled."""
    est = moving_estimate(2)
    C_pos, C_vel = np.array([[4.0, 1.0], [1.0, 9.0]]), np.array([[0.25, -0.1], [-0.1, 0.5]])
    wide = filt.widen_position(est, jnp.asarray(C_pos), jnp.asarray(C_vel), jnp.asarray(True))
    expected = np.asarray(est.P).copy()
    expected[:2, :2] += C_pos
    expected[3:5, 3:5] += C_vel
    np.testing.assert_array_equal(np.asarray(wide.P), expected)
    same = filt.widen_position(est, jnp.asarray(C_pos), jnp.asarray(C_vel), jnp.asarray(False))
    np.testing.assert_array_equal(np.asarray(same.P), np.asarray(est.P))


def test_initial_errors_and_feedback_conventions():
    """init_estimate draws errors with the configured sigmas, measured exactly as the
    engine measures errors (NED offset estimate minus truth, rotation vector of
    C^ C^T); feedback of an error state removes it."""
    p = params(
        init_pos_sigma_m=3.0,
        init_alt_sigma_m=2.0,
        init_vel_sigma_mps=0.2,
        init_att_sigma_deg=0.1,
        init_heading_sigma_deg=1.0,
    )
    truth = moving_estimate(4).nav
    keys = jax.random.split(jax.random.PRNGKey(5), 4000)
    init = jax.jit(jax.vmap(filt.init_estimate, (0, None, None)))
    est = init(keys, truth, p)

    @jax.jit
    def errors(nav):
        return jnp.concatenate(
            [
                earth.geodetic_to_ned_offset(truth.lat, truth.lon, truth.h, nav.lat, nav.lon, nav.h),
                nav.v_ned - truth.v_ned,
                rotvec_log(mat3(nav.C_bn, truth.C_bn.T)),
            ],
            axis=-1,
        )

    err = np.asarray(errors(est.nav))
    # 4000 draws: the sample sigma is within 4 sigma of the 1/sqrt(2n) = 1.1 % sampling error.
    np.testing.assert_allclose(err.std(0), np.asarray(p.init_sigma[:9]), rtol=0.045)
    P0 = np.diag(np.asarray(p.init_sigma) ** 2)
    np.testing.assert_allclose(np.asarray(est.P[0]), P0, rtol=1e-15)
    # Feedback with the drawn error gives back the truth.
    first = jax.tree.map(lambda a: a[0], est)
    back = jax.jit(filt.feedback)(first, jnp.concatenate([jnp.asarray(err[0]), jnp.zeros(N - 9)]), first.P, p).nav
    # Velocity and attitude come back to round-off; position to the second-order terms
    # of the first-order geodetic offsets, (5 m)^2 / R = 4e-6 m.
    back_err = np.asarray(errors(back))
    assert np.abs(back_err[3:]).max() < 1e-12 and np.abs(back_err[:3]).max() < 1e-5
    off = jax.tree.map(lambda a: a[0], init(keys, truth, p._replace(draw_initial_errors=jnp.asarray(False))))
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(off.nav), jax.tree.leaves(truth)))


# --- the generic update ------------------------------------------------------------------


def _reference_update(P, r, H, R):
    """Textbook Kalman update in NumPy: dx, P+ = (I - K H) P, NIS."""
    P, r, H, R = (np.asarray(a, dtype=float) for a in (P, r, H, R))
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    return K @ r, (np.eye(P.shape[0]) - K @ H) @ P, r @ np.linalg.solve(S, r)


@pytest.mark.parametrize("full_R", [True, False])
def test_update_matches_numpy_reference_and_masks_rows(full_R):
    """The sequential Joseph update with feedback equals the textbook batch update
    (P+ = (I - K H) P, the same for the optimal gain), for a full R (whitened by its
    Cholesky factor) and for independent rows (R a vector); masked rows, filled with
    garbage, give the update of the other rows alone. Tolerance 1e-9 relative (an 18-state
    solve at condition ~1e3)."""
    est = moving_estimate(6)
    rng = np.random.default_rng(6)
    H = jnp.asarray(rng.normal(size=(5, N)))
    b = rng.normal(size=(5, 5))
    R = jnp.asarray(b @ b.T + np.eye(5) if full_R else np.diag(np.arange(1.0, 6.0)))
    r = jnp.asarray(rng.normal(size=5))
    valid = jnp.array([True, False, True, True, False])
    keep = np.asarray(valid)
    garbage_H = H.at[1].set(jnp.nan).at[4].set(1e9)
    garbage_r = r.at[1].set(jnp.inf).at[4].set(jnp.nan)
    p = params(gate_probability=1.0)
    out, info = jax.jit(filt.error_update)(
        est, filt.Linearized(garbage_r, garbage_H, R if full_R else jnp.diag(R), valid), True, p
    )
    dx, P_ref, nis = _reference_update(est.P, r[keep], H[keep], R[np.ix_(keep, keep)])
    np.testing.assert_allclose(out.P, P_ref, rtol=1e-9, atol=1e-9 * np.abs(P_ref).max())
    assert np.array_equal(np.asarray(out.P), np.asarray(out.P).T)
    ref = jax.jit(filt.feedback)(est, jnp.asarray(dx), est.P, p)
    for a, b_ in zip(jax.tree.leaves(out._replace(P=est.P)), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b_, rtol=1e-9, atol=1e-12)
    assert bool(info.accepted)
    np.testing.assert_allclose(info.innovation[keep], -r[keep])
    assert np.all(np.asarray(info.innovation)[~keep] == 0)
    np.testing.assert_allclose(
        np.asarray(info.S)[np.ix_(keep, keep)],
        np.asarray(H[keep] @ est.P @ H[keep].T + R[np.ix_(keep, keep)]),
        rtol=1e-12,
    )


def test_update_with_a_true_variance_keeps_the_gain_and_takes_its_covariance():
    """With R_true each row's gain stays R's and the covariance is the Joseph form's with
    R_true, row after row (NumPy): K_i = P h_i^T / (h_i P h_i^T + R_i), dx += K_i (r_i - h_i dx),
    P <- (I - K_i h_i) P (I - K_i h_i)^T + R_true_i K_i K_i^T, each row's gain from the covariance
    the rows before left. A single row keeps the update's state correction, S and gate bit for
    bit; R_true = R gives the update without it bit for bit. Tolerance 1e-9 relative, as the
    reference test above."""
    est = moving_estimate(8)
    rng = np.random.default_rng(8)
    H = jnp.asarray(rng.normal(size=(3, N)))
    R = jnp.array([4.0, 2.0, 9.0])
    R_true = jnp.array([1.0, 2.0, 0.25])
    r = jnp.asarray(rng.normal(size=3))
    p = params(gate_probability=1.0)
    update = jax.jit(lambda lin: filt.error_update(est, lin, True, p))
    out, _ = update(filt.Linearized(r, H, R, jnp.ones(3, bool), R_true=R_true))
    P, dx = np.asarray(est.P), np.zeros(N)
    for h, r_i, var, var_true in zip(np.asarray(H), np.asarray(r), np.asarray(R), np.asarray(R_true)):
        K = P @ h / (h @ P @ h + var)
        dx = dx + K * (r_i - h @ dx)
        A = np.eye(N) - np.outer(K, h)
        P = A @ P @ A.T + var_true * np.outer(K, K)
    np.testing.assert_allclose(out.P, P, rtol=1e-9, atol=1e-9 * np.abs(P).max())
    ref = jax.jit(filt.feedback)(est, jnp.asarray(dx), est.P, p)
    for a, b_ in zip(jax.tree.leaves(out._replace(P=est.P)), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b_, rtol=1e-9, atol=1e-12)
    one = lambda **kw: update(filt.Linearized(r[:1], H[:1], R[:1], jnp.ones(1, bool), **kw))  # noqa: E731
    (single, info), (plain, plain_info) = one(R_true=R_true[:1]), one()
    for a, b_ in zip(jax.tree.leaves(single._replace(P=est.P)), jax.tree.leaves(plain._replace(P=est.P))):
        np.testing.assert_array_equal(a, b_)
    np.testing.assert_array_equal(info.S, plain_info.S)
    assert bool(info.accepted) and float(np.trace(np.asarray(single.P))) < float(np.trace(np.asarray(plain.P)))
    same, _ = one(R_true=R[:1])
    assert all(np.array_equal(a, b_) for a, b_ in zip(jax.tree.leaves(same), jax.tree.leaves(plain)))


def test_gate_and_enabled_mask():
    """A disabled update or one outside the chi-square gate returns the estimate bit for
    bit; the gate threshold is the chi2 quantile for the number of valid rows; a NaN
    measurement is rejected without touching the estimate."""
    est = moving_estimate(7, P=jnp.eye(N))
    H = jnp.zeros((2, N)).at[0, 0].set(1.0).at[1, 1].set(1.0)
    R = jnp.eye(2)  # S = 2 I: NIS = |r|^2 / 2
    p = params(gate_probability=0.99)
    limit = chi2.ppf(0.99, 2)
    np.testing.assert_allclose(p.gate_threshold[2], limit)
    update = jax.jit(lambda e, r, on: filt.error_update(e, filt.Linearized(r, H, R, jnp.ones(2, bool)), on, p))
    inside = jnp.array([np.sqrt(limit), np.sqrt(limit)]) * 0.99  # NIS = 0.98 limit
    outside = inside / 0.99 * 1.01
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    for r, on, accepted in (
        (inside, True, True),
        (outside, True, False),
        (inside, False, False),
        (jnp.array([jnp.nan, 0.0]), True, False),
    ):
        out, info = update(est, r, on)
        assert bool(info.accepted) == accepted
        assert same(out, est) != accepted
    assert np.isinf(params(gate_probability=1.0).gate_threshold[1:]).all()


def test_pseudorange_update_ignores_invisible_satellites():
    """Tight coupling with a visibility mask: the update with invisible satellites (their
    pseudoranges garbage) equals the update with those satellites removed."""
    est = moving_estimate(8, P=jnp.diag(params().init_sigma ** 2))
    p = params(gate_probability=1.0)
    r_u = earth.geodetic_to_ecef(est.nav.lat + 2e-6, est.nav.lon, est.nav.h - 4.0)
    z = jnp.asarray(np.random.default_rng(10).normal(size=50))
    _, m = jax.jit(sensors.gps_measure)(sensors.init_gps(jax.random.PRNGKey(9), GPS), GPS, z, r_u, 600.0, 1.0)
    vis = np.asarray(m.visible)
    assert 5 <= vis.sum() < vis.size
    garbage = m._replace(
        pseudorange=jnp.where(m.visible, m.pseudorange, 1e12), sat_pos=jnp.where(m.visible[:, None], m.sat_pos, jnp.nan)
    )
    update = jax.jit(filt.update_pseudoranges)
    out, info = update(est, garbage, p, True)
    alone = sensors.GpsMeasurement(m.pseudorange[vis], m.sat_pos[vis], m.visible[vis])
    ref, info_ref = update(est, alone, p, True)
    assert bool(info.accepted) and bool(info_ref.accepted)
    for a, b in zip(jax.tree.leaves(out), jax.tree.leaves(ref)):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    # The fix pulled the estimate toward the true receiver position (4 m low, 13 m south).
    moved = earth.geodetic_to_ned_offset(est.nav.lat, est.nav.lon, est.nav.h, out.nav.lat, out.nav.lon, out.nav.h)
    assert moved[0] > 5.0 and moved[2] > 1.0


# --- parameters --------------------------------------------------------------------------


def test_filter_params_follow_the_sensor_models():
    """FilterParams in SI from FilterConfig and the sensor parameters."""
    imu = sensors.imu_grade("tactical")  # turn-on + Gauss-Markov biases
    gps = sensors.GpsConfig().params()
    p = filt.filter_params(filt.FilterConfig(init_att_sigma_deg=0.2), imu, BARO, ODO, gps)
    deg = np.pi / 180
    np.testing.assert_allclose(p.init_sigma[6:9], [0.2 * deg, 0.2 * deg, 0.5 * deg])
    np.testing.assert_allclose(p.init_sigma[9], np.hypot(imu.accel_bias, imu.accel_gm_sigma))
    np.testing.assert_allclose(p.init_sigma[15:17], [gps.clock_bias_sigma, gps.clock_drift_sigma])
    np.testing.assert_allclose(p.noise.vrw_psd, imu.vrw**2)
    np.testing.assert_allclose(p.noise.arw_psd, imu.arw**2)
    # random_walk: a random constant driven by the Gauss-Markov drive 2 sigma^2 / tau.
    assert np.isinf(p.noise.accel_bias_tau).all()
    np.testing.assert_allclose(p.noise.gyro_bias_psd, 2 * imu.gyro_gm_sigma**2 / imu.gyro_gm_tau)
    np.testing.assert_allclose(p.noise.clock_drift_psd, 2 * gps.clock_drift_sigma**2 / gps.clock_drift_tau)
    # the barometer error states: bias + atmosphere, driven by the atmospheric Gauss-Markov
    # drive, and the scale factor, a random constant; R is the white noise alone
    np.testing.assert_allclose(p.init_sigma[17], np.hypot(5.0, 1.0))
    np.testing.assert_allclose(p.init_sigma[18], 0.01)
    np.testing.assert_allclose(p.noise.baro_bias_psd, 2 * 1.0**2 / 500.0)
    assert np.isinf(p.noise.baro_bias_tau) and float(p.baro_scale_sigma) == 0.0
    np.testing.assert_allclose(p.baro_sigma, 0.5)
    # the paper's 17-state form: no state (zero variance and drive), the errors as white noise
    paper = filt.filter_params(filt.FilterConfig(baro_bias_state=False), imu, BARO, ODO, gps)
    assert float(paper.init_sigma[17]) == 0.0 and float(paper.noise.baro_bias_psd) == 0.0
    assert float(paper.init_sigma[18]) == 0.0
    np.testing.assert_allclose(paper.baro_sigma, np.sqrt(0.5**2 + 5.0**2 + 1.0**2))
    np.testing.assert_allclose(paper.baro_scale_sigma, 0.01)
    np.testing.assert_allclose(p.pseudorange_sigma, np.hypot(gps.noise_sigma, gps.range_error_sigma))
    over = filt.filter_params(
        filt.FilterConfig(baro_sigma_m=2.0, odometer_sigma_mps=0.3, vrw_psd_factor=4.0), imu, BARO, ODO, gps
    )
    assert float(over.baro_sigma) == 2.0 and float(over.baro_scale_sigma) == 0.0
    assert float(over.odometer_sigma) == 0.3
    np.testing.assert_allclose(over.noise.vrw_psd, 4 * imu.vrw**2)
    np.testing.assert_allclose(p.gate_threshold[1:25], chi2.ppf(0.9999, np.arange(1, 25)))


def test_baro_vertical_only_masks_the_gain_and_keeps_joseph_exact():
    """With filter.baro_vertical_only the baro update corrects the down position and
    velocity and the baro error alone, and P+ is the Joseph covariance of that suboptimal
    gain (NumPy)."""
    p = params(baro_vertical_only=True)
    est = moving_estimate(3)
    h_baro = est.nav.h + 7.0  # a 7 m disagreement, far inside the gate
    new, info = filt.update_baro(est, h_baro, p, True)
    assert bool(info.accepted)
    lin = filt.baro_model(est, h_baro, p)
    P, H, R = np.asarray(est.P), np.asarray(lin.H), float(lin.R[0])
    K = P @ H.T / (H @ P @ H.T + R)
    K[~np.isin(np.arange(N), (2, 5, 17, 18))] = 0.0
    A = np.eye(N) - K @ H
    np.testing.assert_allclose(new.P, A @ P @ A.T + R * K @ K.T, rtol=1e-10, atol=1e-12)
    # horizontal position, attitude, biases and clock are untouched; height moved
    assert new.nav.lat == est.nav.lat and new.nav.lon == est.nav.lon
    np.testing.assert_array_equal(new.nav.C_bn, est.nav.C_bn)
    np.testing.assert_array_equal(new.accel_bias, est.accel_bias)
    np.testing.assert_array_equal(new.nav.v_ned[:2], est.nav.v_ned[:2])
    assert abs(float(new.nav.h - est.nav.h)) > 0.1
    # the default (full gain) does correct the other states through the cross-covariance
    full, _ = filt.update_baro(est, h_baro, params(), True)
    assert full.nav.lat != est.nav.lat
