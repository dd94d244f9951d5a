"""Strapdown INS against theory (stationary error dynamics, coning) and an independent NumPy
reference of the mechanization equations in the `tanjax.ins` docstring."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tanjax import earth, ins
from tanjax import rotations as rot
from tanjax.ins import NavState

DT = 0.01  # 100 Hz
HOUR_STEPS = 360_000  # 1 h at 100 Hz
DECIMATION = 100  # 1 Hz output for the 1-h runs
EPS_1DPH = np.radians(1.0) / 3600.0  # 1 deg/h in rad/s
MG = 9.80665e-3  # 1 mg in m/s^2

strapdown = jax.jit(ins.strapdown, static_argnames=("decimation", "hold_vertical", "increments", "coning"))


# ---------------------------------------------------------------- stationary error dynamics


def _stationary_hour(lat, h, euler, accel_bias=(0.0, 0.0, 0.0), gyro_bias=(0.0, 0.0, 0.0), hold_vertical=False):
    """1 h at 100 Hz at rest with the exact specific force and earth rate of the site (plus
    constant body-frame biases). Returns t, north/east/down position error (m) and the
    attitude error angle (rad) at 1 Hz."""
    lon0 = 0.3
    c_bn = np.asarray(rot.dcm_from_euler(*np.radians(euler)))
    w_ib = c_bn.T @ np.asarray(earth.earth_rate_ned(lat)) + np.asarray(gyro_bias)
    f_b = c_bn.T @ -np.asarray(earth.gravity_ned(lat, h)) + np.asarray(accel_bias)
    imu = jnp.broadcast_to(jnp.asarray(np.concatenate([f_b, w_ib])), (HOUR_STEPS, 6))
    nav0 = NavState(jnp.asarray(lat), jnp.asarray(lon0), jnp.asarray(h), jnp.zeros(3), jnp.asarray(c_bn))
    out = strapdown(nav0, imu, DT, decimation=DECIMATION, hold_vertical=hold_vertical)
    r_m, r_n = (float(r) for r in earth.radii(lat))
    err_ned = np.stack(
        [
            (np.asarray(out.lat) - lat) * (r_m + h),
            (np.asarray(out.lon) - lon0) * (r_n + h) * np.cos(lat),
            h - np.asarray(out.h),
        ],
        axis=-1,
    )
    att = np.linalg.norm(np.asarray(rot.rotvec_log(jnp.asarray(c_bn.T) @ out.C_bn)), axis=-1)
    t = np.arange(out.lat.shape[0]) * DT * DECIMATION
    return t, err_ned, att


def test_stationary_perfect_imu_one_hour():
    t, err, att = _stationary_hour(np.radians(45.0), 300.0, (2.0, -3.0, 40.0))
    assert t[-1] == 3600.0
    # Requirement: < 1 mm and < 1e-8 rad. With the exact inputs the mechanization is exact
    # (the two-sided attitude update cancels the earth rate to its 1e-19 series error);
    # what drifts is rounding, seeded at 1e-16 per step, amplified by the free vertical
    # channel (e^(t sqrt(2g/R)) ~ 270 over the hour) and leaking into the horizontal through
    # Coriolis. Measured: ~2e-5 m horizontal, ~7e-12 rad.
    assert np.max(np.hypot(err[:, 0], err[:, 1])) < 1e-3
    assert np.max(att) < 1e-8


def _peak(t, y):
    """First interior maximum of a sampled curve, refined by a parabola through 3 samples."""
    k = int(np.argmax((y[1:-1] > y[:-2]) & (y[1:-1] >= y[2:]))) + 1
    y0, y1, y2 = y[k - 1 : k + 2]
    off = 0.5 * (y0 - y2) / (y0 - 2.0 * y1 + y2)
    return t[k] + off * (t[1] - t[0]), y1 - 0.25 * (y0 - y2) * off


def test_schuler_oscillation_from_accelerometer_bias():
    # 45 N, level, heading north, 1 mg on the body x (north) accelerometer, vertical held.
    lat, b = np.radians(45.0), MG
    t, err, _ = _stationary_hour(lat, 0.0, (0.0, 0.0, 0.0), accel_bias=(b, 0.0, 0.0), hold_vertical=True)
    r_m, _ = earth.radii(lat)
    w_s = np.sqrt(float(earth.gravity(lat, 0.0)) / float(r_m))  # north channel: R = R_M + h
    horiz = np.hypot(err[:, 0], err[:, 1])
    t_peak, peak = _peak(t, horiz)
    # Requirement: the first peak within 1 % of 2 b / w_s^2 (12.7 km) and of pi / w_s
    # (2532 s). The closed form neglects the earth rate: its vertical component
    # W = Omega sin(lat) turns the error (Foucault), shrinking the peak by cos(W t / 2) =
    # 0.998 and raising the frequency to sqrt(w_s^2 + W^2) (+0.09 %). Measured -0.21 % and
    # -0.09 %: exactly those two effects.
    assert peak == pytest.approx(2.0 * b / w_s**2, rel=0.01)
    assert 2.0 * b / w_s**2 == pytest.approx(12.7e3, rel=0.005)
    assert t_peak == pytest.approx(np.pi / w_s, rel=0.01)
    # The whole curve follows (b / w_s^2)(1 - cos w_s t): the same Foucault factor bounds
    # the difference by 0.5 % of the peak over the hour; allow 1 %.
    model = b / w_s**2 * (1.0 - np.cos(w_s * t))
    assert np.max(np.abs(horiz - model)) < 0.01 * 2.0 * b / w_s**2


@pytest.mark.parametrize(
    "lat_deg, gyro_axis, rel_tol",
    [
        # North gyro bias at the equator: the bias axis is the earth-rate axis, so the
        # attitude error psi = eps t stays parallel to Omega and the earth-rate coupling
        # Omega x psi that the closed form neglects vanishes; the Foucault term is zero at
        # the equator and the vertical is held. Left: terms second order in psi, at most
        # psi^2 / 2 = 1.5e-4 at psi = 1 deg (measured: 3.8e-6 relative).
        # The east error then follows R eps (t - sin(w_s t) / w_s) with R = R_N + h.
        (0.0, 0, 1.5e-4),
        # East gyro bias at 45 N, the requirement's 2 %: here Omega x psi builds an azimuth
        # error Omega cos(lat) eps t^2 / 2 that feeds back into the level error, which is
        # low by (Omega t)^2 / 6 = 1.15 % at 1 h (the position, an integral, by about half).
        (45.0, 1, 0.02),
    ],
)
def test_position_error_from_level_gyro_bias(lat_deg, gyro_axis, rel_tol):
    lat = np.radians(lat_deg)
    bias = np.zeros(3)
    bias[gyro_axis] = EPS_1DPH
    t, err, _ = _stationary_hour(lat, 0.0, (0.0, 0.0, 0.0), gyro_bias=bias, hold_vertical=True)
    r_m, r_n = (float(r) for r in earth.radii(lat))
    radius = r_n if gyro_axis == 0 else r_m  # north bias -> east error, east bias -> north
    w_s = np.sqrt(float(earth.gravity(lat, 0.0)) / radius)
    expected = radius * EPS_1DPH * (t[-1] - np.sin(w_s * t[-1]) / w_s)  # ~135 km
    horiz = np.hypot(err[-1, 0], err[-1, 1])
    assert horiz == pytest.approx(expected, rel=rel_tol)
    if gyro_axis == 0:
        # Sign: a positive north gyro bias rolls the computed attitude by +eps t about north,
        # so the measured 1 g reaction (-g on body z) resolves as +g eps t east: the east
        # error grows positive (g eps t^3 / 6 at first); the north one stays at rounding.
        assert err[-1, 1] == pytest.approx(expected, rel=rel_tol)
        assert abs(err[-1, 0]) < 1e-6 * expected


# ---------------------------------------------------------------- independent NumPy reference


def _rodrigues(phi):
    """exp([phi x]) for [..., 3] in NumPy (np.sinc keeps phi = 0 finite)."""
    t = np.linalg.norm(phi, axis=-1)[..., None, None]
    k = np.zeros(phi.shape[:-1] + (3, 3))
    k[..., 0, 1], k[..., 0, 2], k[..., 1, 2] = -phi[..., 2], phi[..., 1], -phi[..., 0]
    k = k - np.swapaxes(k, -1, -2)
    return np.eye(3) + np.sinc(t / np.pi) * k + 0.5 * np.sinc(t / (2.0 * np.pi)) ** 2 * (k @ k)


# WGS-84 (NIMA TR8350.2), written out here so that the reference shares nothing with tanjax.
_A, _F, _OMEGA = 6378137.0, 1.0 / 298.257223563, 7.292115e-5
_E2 = _F * (2.0 - _F)
_GAMMA_E, _K, _M = 9.7803253359, 0.00193185265241, 0.00344978650684


def _reference_step(lat, lon, h, v, c_bn, f_b, w_ib, dt):
    """One step of the equations in the `tanjax.ins` docstring, in NumPy, with the exact
    matrix exponential (Rodrigues, `_rodrigues`) for both rotations."""
    s2 = np.sin(lat) ** 2
    r_n = _A / np.sqrt(1.0 - _E2 * s2)
    r_m = _A * (1.0 - _E2) / (1.0 - _E2 * s2) ** 1.5
    w_ie = _OMEGA * np.array([np.cos(lat), 0.0, -np.sin(lat)])
    w_en = np.array([v[1] / (r_n + h), -v[0] / (r_m + h), -v[1] * np.tan(lat) / (r_n + h)])
    g0 = _GAMMA_E * (1.0 + _K * s2) / np.sqrt(1.0 - _E2 * s2)
    g = g0 * (1.0 - 2.0 / _A * (1.0 + _F + _M - 2.0 * _F * s2) * h + 3.0 * h * h / _A**2)
    c_next = _rodrigues(-(w_ie + w_en) * dt) @ c_bn @ _rodrigues(w_ib * dt)
    f_n = 0.5 * (c_bn + c_next) @ f_b
    v_next = v + (f_n + np.array([0.0, 0.0, g]) - np.cross(2.0 * w_ie + w_en, v)) * dt
    v_mid = 0.5 * (v + v_next)
    h_next = h - v_mid[2] * dt
    h_mid = 0.5 * (h + h_next)
    lat_next = lat + v_mid[0] * dt / (r_m + h_mid)
    lon_next = lon + v_mid[1] * dt / ((r_n + h_mid) * np.cos(lat))
    return lat_next, lon_next, h_next, v_next, c_next


def _random_motion(rng, n_steps):
    """A tumbling, accelerating vehicle: random-walk specific force around 1 g and body
    rates up to ~1 rad/s, starting at 20 m/s."""
    f = np.array([0.0, 0.0, -9.8]) + np.cumsum(rng.normal(0.0, 0.3, (n_steps, 3)), axis=0)
    w = np.cumsum(rng.normal(0.0, 0.05, (n_steps, 3)), axis=0)
    return np.concatenate([f, w], axis=1)


def test_random_motion_matches_numpy_reference():
    rng = np.random.default_rng(11)
    n_steps = 1000
    imu = _random_motion(rng, n_steps)
    lat, lon, h = 0.61, -1.9, 850.0
    v = np.array([14.0, -12.0, 0.8])
    c = np.asarray(rot.dcm_from_euler(0.1, -0.05, 2.3))
    nav0 = NavState(*(jnp.asarray(x) for x in (lat, lon, h, v, c)))
    out = strapdown(nav0, jnp.asarray(imu), DT)

    ref = [(lat, lon, h, v, c)]
    for k in range(n_steps):
        ref.append(_reference_step(*ref[-1], imu[k, :3], imu[k, 3:], DT))
    r_lat, r_lon, r_h = (np.array([s[i] for s in ref]) for i in range(3))
    r_v = np.array([s[3] for s in ref])
    r_c = np.array([s[4] for s in ref])

    # Relative agreement over the 1000 steps: positions as displacements in metres against
    # the largest displacement (560 m), velocity against the largest speed, C entries
    # (scale 1) absolutely. Requirement 1e-9; the two implementations differ only in
    # rounding (exact exp vs tanjax's series for the navigation rotation, summation order),
    # 1e-16 per step: measured 1.3e-15 (position), 1e-15 (velocity), 4e-15 (C).
    r_m, r_n = (float(x) for x in earth.radii(lat))
    disp = np.stack([(r_lat - lat) * r_m, (r_lon - lon) * r_n * np.cos(lat), r_h - h], axis=-1)
    got = np.stack(
        [(np.asarray(out.lat) - lat) * r_m, (np.asarray(out.lon) - lon) * r_n * np.cos(lat), np.asarray(out.h) - h],
        axis=-1,
    )
    rel_pos = np.max(np.abs(got - disp)) / np.max(np.abs(disp))
    rel_vel = np.max(np.abs(np.asarray(out.v_ned) - r_v)) / np.max(np.abs(r_v))
    rel_att = np.max(np.abs(np.asarray(out.C_bn) - r_c))
    assert np.max(np.linalg.norm(disp, axis=1)) > 100.0  # it really moved
    assert max(rel_pos, rel_vel, rel_att) < 1e-9, (rel_pos, rel_vel, rel_att)


def test_inverse_functions_recover_the_imu_sample():
    # body_rate_from_attitude and specific_force_from_velocity invert one step: the
    # scenario generator relies on it. Recovered to rounding: rotvec_log of a 1e-2 rad step
    # carries ~1e-16 absolute, i.e. 1e-14 rad/s after / dt; f to ~1e-13 m/s^2.
    rng = np.random.default_rng(5)
    for _ in range(5):
        nav = NavState(
            jnp.asarray(rng.uniform(-1.2, 1.2)),
            jnp.asarray(0.4),
            jnp.asarray(rng.uniform(0, 2000)),
            jnp.asarray(rng.normal(0, 15, 3)),
            rot.rotvec_exp(jnp.asarray(rng.normal(0, 1, 3))),
        )
        f_b, w_ib = jnp.asarray(rng.normal(0, 3, 3) + [0, 0, -9.8]), jnp.asarray(rng.normal(0, 0.5, 3))
        nxt = ins.step(nav, f_b, w_ib, DT)
        rates = ins.nav_rates(nav.lat, nav.h, nav.v_ned)
        w_back = ins.body_rate_from_attitude(nav.C_bn, nxt.C_bn, rates.w_ie + rates.w_en, DT)
        f_back = ins.specific_force_from_velocity(nav, nxt.C_bn, nxt.v_ned, DT)
        np.testing.assert_allclose(np.asarray(w_back), np.asarray(w_ib), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(f_back), np.asarray(f_b), rtol=0, atol=1e-11)


@pytest.mark.parametrize("angle", [1e-9, 0.1, 1.0])
def test_one_step_matches_reference_over_the_increment_range(angle):
    # The body rotation of `step` is Rodrigues with the Taylor series of its coefficients,
    # documented exact to rounding for |w_ib dt| <= 1 rad; the reference uses the closed
    # form. Up to the range's end one step agrees to rounding: C to a few ulp of 1
    # (measured 3.3e-16), v to a few ulp of speeds up to ~60 m/s (ulp 7e-15; measured
    # 7e-15), the position to a few ulp of itself (measured: identical). And the inverse
    # recovers w_ib as in the test above.
    rng = np.random.default_rng(12)
    for _ in range(20):
        lat, lon, h = rng.uniform(-1.4, 1.4), rng.uniform(-3.0, 3.0), rng.uniform(0.0, 3000.0)
        v, c = rng.normal(0.0, 20.0, 3), np.asarray(rot.rotvec_exp(jnp.asarray(rng.normal(0.0, 1.0, 3))))
        axis = rng.normal(size=3)
        w_ib = axis / np.linalg.norm(axis) * angle / DT
        f_b = rng.normal(0.0, 3.0, 3) + [0.0, 0.0, -9.8]
        nav = NavState(*(jnp.asarray(x) for x in (lat, lon, h, v, c)))
        nxt = ins.step(nav, jnp.asarray(f_b), jnp.asarray(w_ib), DT)
        r_lat, r_lon, r_h, r_v, r_c = _reference_step(lat, lon, h, v, c, f_b, w_ib, DT)
        np.testing.assert_allclose(np.asarray(nxt.C_bn), r_c, rtol=0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(nxt.v_ned), r_v, rtol=0, atol=3e-14)
        np.testing.assert_allclose([float(nxt.lat), float(nxt.lon)], [r_lat, r_lon], rtol=0, atol=2e-15)
        assert float(nxt.h) == pytest.approx(r_h, abs=2e-12)
        rates = ins.nav_rates(nav.lat, nav.h, nav.v_ned)
        w_back = ins.body_rate_from_attitude(nav.C_bn, nxt.C_bn, rates.w_ie + rates.w_en, DT)
        np.testing.assert_allclose(np.asarray(w_back), w_ib, rtol=0, atol=1e-12)


def test_hold_vertical_keeps_down_velocity():
    nav = NavState(jnp.asarray(0.5), jnp.asarray(0.1), jnp.asarray(100.0), jnp.array([3.0, 1.0, -0.5]), jnp.eye(3))
    nxt = ins.step(nav, jnp.array([0.2, 0.1, -8.0]), jnp.array([0.01, 0.0, 0.02]), DT, hold_vertical=True)
    assert float(nxt.v_ned[2]) == -0.5
    assert float(nxt.h) == pytest.approx(100.0 + 0.5 * DT, abs=1e-12)


def test_strapdown_decimation_increments_and_argument_checks():
    rng = np.random.default_rng(3)
    imu = jnp.asarray(_random_motion(rng, 1000))  # the reference test's shape: no new compile
    nav0 = NavState(jnp.asarray(0.7), jnp.asarray(0.2), jnp.asarray(10.0), jnp.array([5.0, 0.0, 0.0]), jnp.eye(3))
    full = strapdown(nav0, imu, DT)
    dec = strapdown(nav0, imu, DT, decimation=20)
    assert dec.lat.shape == (51,) and full.lat.shape == (1001,)
    for a, b in zip(dec, full):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[::20])
    # Increment input without corrections is the rate input times dt: equal up to the
    # rounding of (x dt) / dt, one ulp per sample, ~1e-13 relative after 1000 steps.
    inc = strapdown(nav0, imu * DT, DT, increments=True)
    for a, b in zip(inc, full):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="multiple of decimation"):
        ins.strapdown(nav0, imu[:999], DT, decimation=20)
    with pytest.raises(ValueError, match="increment"):
        ins.strapdown(nav0, imu, DT, coning=True)


# ---------------------------------------------------------------- batching and compilation


def _random_tracks(n_tracks, n_steps, seed):
    rng = np.random.default_rng(seed)
    imu = np.stack([_random_motion(rng, n_steps) for _ in range(n_tracks)])
    nav = NavState(
        jnp.asarray(rng.uniform(-1.0, 1.0, n_tracks)),
        jnp.asarray(rng.uniform(-3.0, 3.0, n_tracks)),
        jnp.asarray(rng.uniform(0.0, 3000.0, n_tracks)),
        jnp.asarray(rng.normal(0.0, 10.0, (n_tracks, 3))),
        rot.rotvec_exp(jnp.asarray(rng.normal(0.0, 1.0, (n_tracks, 3)))),
    )
    return nav, jnp.asarray(imu)


def test_vmap_equals_single_track_runs_bitwise():
    n_tracks, n_steps = 1000, 100
    nav, imu = _random_tracks(n_tracks, n_steps, seed=21)
    run = functools.partial(ins.strapdown, dt=DT, decimation=10)
    batched = [np.asarray(a) for a in jax.jit(jax.vmap(run))(nav, imu)]
    # The time-major layout [T, N, 6] (in_axes=1, the one the scan reads in place) too.
    time_major = jax.jit(jax.vmap(run, in_axes=(0, 1)))(nav, jnp.swapaxes(imu, 0, 1))
    for a, b in zip(time_major, batched):
        assert np.array_equal(np.asarray(a), b)
    single = jax.jit(run)
    nav_np, imu_np = [np.asarray(a) for a in nav], np.asarray(imu)
    for i in range(n_tracks):
        one = single(NavState(*(a[i] for a in nav_np)), imu_np[i])
        for a, b in zip(one, batched):
            # Same operations on the same values; XLA's CPU code is elementwise either way
            # (no reassociation, no fast-math), so the results must be identical bits.
            assert np.array_equal(np.asarray(a), b[i]), i


def test_second_call_of_the_same_shape_does_not_retrace():
    traces = []

    def counted(nav, imu):
        traces.append(imu.shape)  # runs only while tracing
        return ins.strapdown(nav, imu, DT, decimation=10)

    f = jax.jit(jax.vmap(counted))
    jax.block_until_ready(f(*_random_tracks(8, 50, seed=1)))
    jax.block_until_ready(f(*_random_tracks(8, 50, seed=2)))
    assert len(traces) == 1
    jax.block_until_ready(f(*_random_tracks(8, 60, seed=3)))  # a new shape does retrace
    assert len(traces) == 2


# ---------------------------------------------------------------- coning and sculling


def test_coning_correction_removes_the_coning_drift():
    # Classic coning: the body attitude relative to inertial space is
    # q(t) = [cos(b/2), 0, sin(b/2) cos(W t), sin(b/2) sin(W t)], body rate
    # w = [-2 W sin^2(b/2), -W sin(b) sin(W t), W sin(b) cos(W t)]; b = 1 deg, W = 2 Hz.
    # The vehicle is at rest: C_bn(t) = exp(-[w_ie t x]) C(q(t)), f_b = C_bn^T (-g_n).
    beta, w_c, n_steps = np.radians(1.0), 2.0 * np.pi * 2.0, 2000
    lat, h = 0.7, 100.0
    w_ie = np.asarray(earth.earth_rate_ned(lat))
    g_n = np.asarray(earth.gravity_ned(lat, h))

    def c_true(t):
        q = np.stack(
            [
                np.full_like(t, np.cos(beta / 2)),
                np.zeros_like(t),
                np.sin(beta / 2) * np.cos(w_c * t),
                np.sin(beta / 2) * np.sin(w_c * t),
            ],
            axis=-1,
        )
        return _rodrigues(-w_ie * t[..., None]) @ np.asarray(rot.dcm_from_quat(jnp.asarray(q)))

    t = np.arange(n_steps + 1) * DT
    sb = np.sin(beta)
    dtheta = np.stack(
        [
            np.full(n_steps, -2.0 * w_c * np.sin(beta / 2) ** 2 * DT),
            sb * (np.cos(w_c * t[1:]) - np.cos(w_c * t[:-1])),
            sb * (np.sin(w_c * t[1:]) - np.sin(w_c * t[:-1])),
        ],
        axis=-1,
    )
    # Velocity increments by 8-point Gauss-Legendre per step: exact to (W dt)^16.
    x_gl, w_gl = np.polynomial.legendre.leggauss(8)
    t_gl = t[:-1, None] + 0.5 * DT * (x_gl + 1.0)
    f_gl = np.einsum("tqji,j->tqi", c_true(t_gl), -g_n)
    dv = 0.5 * DT * np.einsum("tqi,q->ti", f_gl, w_gl)
    imu = jnp.asarray(np.concatenate([dv, dtheta], axis=1))
    c_t = c_true(t)
    nav0 = NavState(jnp.asarray(lat), jnp.asarray(0.0), jnp.asarray(h), jnp.zeros(3), jnp.asarray(c_t[0]))

    # Analytic drift about the cone axis (rotation-vector expansion phi = dtheta +
    # 1/2 int alpha x w; x = W dt, a = W sin b): without correction
    # -(a^2 / 2W)(1 - sin x / x); with the previous-sample correction dtheta_prev x dtheta / 12
    # it leaves -(a^2 / (2 W^2 dt))(x - sin x - (1 - cos x) sin x / 3) ~ x^2 / 5 of that.
    # In the navigation frame the body x axis cones about the cone axis: project by cos b.
    x, a = w_c * DT, w_c * sb
    analytic = {
        False: -(a * a / (2.0 * w_c)) * (1.0 - np.sin(x) / x) * np.cos(beta),
        True: -(a * a / (2.0 * w_c**2 * DT)) * (x - np.sin(x) - (1.0 - np.cos(x)) * np.sin(x) / 3.0) * np.cos(beta),
    }
    period = int(round(2.0 * np.pi / w_c / DT))
    whole = np.arange(period, n_steps + 1, period)  # sample at whole coning periods
    drift, speed = {}, {}
    for coning in (False, True):
        out = strapdown(nav0, imu, DT, increments=True, coning=coning)
        err = np.asarray(rot.rotvec_log(out.C_bn @ jnp.asarray(np.swapaxes(c_t, -1, -2))))  # nav frame
        drift[coning] = np.polyfit(t[whole], err[whole, 0], 1)[0]
        speed[coning] = np.linalg.norm(np.asarray(out.v_ned)[-1])
    # The analytic forms neglect third-order terms of the rotation vector, O(b^2) relative
    # (3e-4): measured 6e-5 and 2e-5; allow 1 % and 2 %.
    assert drift[False] == pytest.approx(analytic[False], rel=0.01)  # -5.0e-6 rad/s
    assert drift[True] == pytest.approx(analytic[True], rel=0.02)  # -1.6e-8 rad/s
    assert abs(drift[True]) < abs(drift[False]) / 100.0
    # The sculling terms likewise cut the velocity error (0.01 m/s -> 6e-5 m/s after 20 s).
    assert speed[True] < speed[False] / 20.0
