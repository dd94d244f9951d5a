"""IMU error model: unit conversions, the deterministic terms against NumPy, and the random
terms against theory with statistics over many seeded tracks.

Tolerances: a sample standard deviation from n independent normals has relative standard
error 1 / sqrt(2 n); a sample correlation rho from n pairs has standard error
(1 - rho^2) / sqrt(n). Each test allows 4-5 of those standard errors (a false failure
rate below 1e-4 per check), computed from its own sample size.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tanjax import sensors
from tanjax.sensors import IMU_TERMS, ImuConfig, imu_measure, imu_noise_dim, imu_terms, init_imu, noise_block

DEG = np.pi / 180.0
G0 = 9.80665


@partial(jax.jit, static_argnames=("n", "dt", "block", "terms"))
def _run_imu(p, keys, f_b, w_ib, *, n, dt, block, terms=IMU_TERMS):
    """Corrupt n constant samples (f_b, w_ib) for each key, the noise drawn in blocks as
    the engine does; -> (f_meas, w_meas) [tracks, n, 3] and the final errors. The
    parameters are traced, so tests of the same shapes share one compilation."""

    def track(key):
        k_init, k_noise = jax.random.split(key)

        def do_block(errors, b):
            z = noise_block(k_noise, b * block, block, imu_noise_dim(terms))

            def step(e, zk):
                e, m = imu_measure(e, p, zk, f_b, w_ib, dt, terms)
                return e, (m.f_b, m.w_ib)

            return jax.lax.scan(step, errors, z)

        errors, (f, w) = jax.lax.scan(do_block, init_imu(k_init, p), jnp.arange(n // block))
        return f.reshape(n, 3), w.reshape(n, 3), errors

    return jax.vmap(track)(keys)


def _keys(seed, n):
    return jax.random.split(jax.random.key(seed), n)


def _quiet(**overrides):
    """Parameters with every error off except the overrides (config units)."""
    aliases = ("accel_noise_ug_per_sqrt_hz", "gyro_noise_deg_per_s_per_sqrt_hz")
    values = {f: 0.0 for f in ImuConfig.__dataclass_fields__ if f != "grade" and f not in aliases}
    values.update(accel_gm_tau_s=3600.0, gyro_gm_tau_s=3600.0)
    values.update(overrides)
    return ImuConfig(**values).params()


def test_unit_conversions():
    # Reference values computed by hand: 1 mg = 9.80665e-3 m/s^2, 1 deg/h = pi/180/3600
    # rad/s, 1 deg/sqrt(h) = pi/180/60 rad/sqrt(s), 1 m/s/sqrt(h) = 1/60 m/s/sqrt(s),
    # 1 ug/sqrt(Hz) = 9.80665e-6 m/s^2/sqrt(Hz) = m/s/sqrt(s), 1 deg/s/sqrt(Hz) = 60 deg/sqrt(h).
    p = ImuConfig(
        accel_bias_mg=2.0,
        gyro_bias_deg_per_h=3.0,
        accel_gm_sigma_mg=0.5,
        gyro_gm_sigma_deg_per_h=0.25,
        vrw_m_per_s_per_sqrt_h=0.06,
        arw_deg_per_sqrt_h=0.3,
        accel_rrw_mg_per_sqrt_h=0.6,
        gyro_rrw_deg_per_h_per_sqrt_h=6.0,
        accel_scale_factor_ppm=250.0,
        gyro_misalignment_mrad=0.5,
        gyro_g_sensitivity_deg_per_h_per_g=36.0,
        accel_quantum_mm_per_s=0.5,
        gyro_quantum_urad=2.0,
    ).params()
    np.testing.assert_allclose(p.accel_bias, 2 * 9.80665e-3, rtol=1e-15)
    np.testing.assert_allclose(p.gyro_bias, 3 * 4.84813681109536e-6, rtol=1e-14)
    np.testing.assert_allclose(p.accel_gm_sigma, 4.903325e-3, rtol=1e-15)
    np.testing.assert_allclose(p.gyro_gm_sigma, 1.21203420277384e-6, rtol=1e-14)
    np.testing.assert_allclose(p.vrw, 1e-3, rtol=1e-15)
    np.testing.assert_allclose(p.arw, 0.3 * 2.908882086657216e-4, rtol=1e-14)
    np.testing.assert_allclose(p.accel_rrw, 0.6 * 9.80665e-3 / 60, rtol=1e-15)
    np.testing.assert_allclose(p.gyro_rrw, 6.0 * 4.84813681109536e-6 / 60, rtol=1e-14)
    np.testing.assert_allclose(p.accel_scale_factor, 2.5e-4, rtol=1e-15)
    np.testing.assert_allclose(p.gyro_misalignment, 5e-4, rtol=1e-15)
    np.testing.assert_allclose(p.gyro_g_sensitivity, 36 * 4.84813681109536e-6 / 9.80665, rtol=1e-14)
    np.testing.assert_allclose((p.accel_quantum, p.gyro_quantum), (5e-4, 2e-6), rtol=1e-15)
    # Unset overrides keep the grade's values; the noise-density aliases convert.
    base = sensors.imu_grade("paper_low")
    assert p.accel_gm_tau == base.accel_gm_tau and p.gyro_scale_factor == base.gyro_scale_factor
    alias = ImuConfig(accel_noise_ug_per_sqrt_hz=100.0, gyro_noise_deg_per_s_per_sqrt_hz=0.005).params()
    np.testing.assert_allclose(alias.vrw, 100 * 9.80665e-6, rtol=1e-15)
    np.testing.assert_allclose(alias.arw, 0.005 * DEG, rtol=1e-15)
    np.testing.assert_allclose(sensors.imu_grade("consumer_mems").arw, 0.3 * DEG / 60, rtol=1e-15)
    # The paper's two grades: 1 mg / 1 deg/h and 0.1 mg / 0.1 deg/h.
    low, high = sensors.imu_grade("paper_low"), sensors.imu_grade("paper_high")
    np.testing.assert_allclose((low.accel_bias, low.gyro_bias), (1e-3 * G0, DEG / 3600), rtol=1e-15)
    np.testing.assert_allclose((high.accel_bias, high.gyro_bias), (1e-4 * G0, DEG / 36000), rtol=1e-15)


def test_config_errors():
    with pytest.raises(ValueError, match="imu.grade"):
        ImuConfig(grade="perfect")
    with pytest.raises(ValueError, match="not both"):
        ImuConfig(arw_deg_per_sqrt_h=0.1, gyro_noise_deg_per_s_per_sqrt_hz=0.01)
    p = _quiet(gyro_rrw_deg_per_h_per_sqrt_h=1.0)
    e = init_imu(jax.random.key(0), p)
    with pytest.raises(ValueError, match="random_walk"):  # a term that is set but left out
        imu_measure(e, p, jnp.zeros(6), jnp.zeros(3), jnp.zeros(3), 0.01, ("white",))
    with pytest.raises(ValueError, match="need z of 12 columns"):
        imu_measure(e, p, jnp.zeros(18), jnp.zeros(3), jnp.zeros(3), 0.01, imu_terms(p))


def test_terms_follow_the_parameters():
    # Only the terms a grade sets are computed, and z has six columns per noise-driven one.
    grade = lambda name: imu_terms(sensors.imu_grade(name))
    assert grade("paper_low") == grade("paper_high") == ("white",)
    assert grade("tactical") == grade("navigation") == ("white", "gauss_markov", "matrices")
    assert grade("consumer_mems") == ("white", "gauss_markov", "matrices", "g_sensitivity")
    assert imu_terms(_quiet(gyro_rrw_deg_per_h_per_sqrt_h=1.0, accel_quantum_mm_per_s=1.0)) == (
        "white",
        "random_walk",
        "quantization",
    )
    assert imu_terms(_quiet(gyro_misalignment_mrad=0.1)) == ("white", "matrices")
    assert [imu_noise_dim(t) for t in (("white",), grade("tactical"), IMU_TERMS)] == [6, 12, 18]


@pytest.mark.parametrize("grade", ["paper_low", "industrial_mems"])
def test_absent_terms_contribute_nothing(grade):
    # imu_measure with the grade's terms against every term, fed the same normals in the
    # full layout (white 0:6, Gauss-Markov 6:12, random walk 12:18), over 50 samples:
    # the errors agree to the rounding of the skipped quantisation's increment f dt / dt
    # (two roundings, 4.4e-16 relative; 1e-15 allows for the sums) and the states exactly.
    p = sensors.imu_grade(grade)
    terms = imu_terms(p)
    columns = {"white": slice(0, 6), "gauss_markov": slice(6, 12), "random_walk": slice(12, 18)}
    take = np.concatenate([np.arange(18)[columns[t]] for t in terms if t in columns])
    z = jax.random.normal(jax.random.key(8), (50, 18))
    f_b, w_ib = jnp.array([0.5, 0.1, -9.8]), jnp.array([0.01, -0.02, 0.1])

    def run(terms, z):
        def step(e, zk):
            e, m = imu_measure(e, p, zk, f_b, w_ib, 0.01, terms)
            return e, (m.f_b, m.w_ib)

        return jax.lax.scan(step, init_imu(jax.random.key(9), p), z)

    (e_some, (f_some, w_some)), (e_all, (f_all, w_all)) = run(terms, z[:, take]), run(IMU_TERMS, z)
    np.testing.assert_allclose(f_some, f_all, rtol=1e-15)
    np.testing.assert_allclose(w_some, w_all, rtol=1e-15)
    for name, a, b in zip(e_all._fields, e_some, e_all):
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert not np.allclose(f_all[0], f_all[1])  # the noise is on


def test_deterministic_terms_match_numpy():
    # Noise off, every constant error on: f~ = (I + S_A + M_A) f + b_A,
    # w~ = (I + S_G + M_G) w + B_g f + b_G, checked against NumPy to rounding (1e-15 relative).
    p = _quiet(
        accel_bias_mg=5.0,
        gyro_bias_deg_per_h=100.0,
        accel_scale_factor_ppm=3000.0,
        gyro_scale_factor_ppm=5000.0,
        accel_misalignment_mrad=2.0,
        gyro_misalignment_mrad=3.0,
        gyro_g_sensitivity_deg_per_h_per_g=500.0,
    )
    e = init_imu(jax.random.key(3), p)
    rng = np.random.default_rng(0)
    f, w = rng.normal(size=3) * 5, rng.normal(size=3) * 0.5
    _, (fm, wm) = jax.jit(imu_measure)(e, p, jnp.zeros(18), jnp.asarray(f), jnp.asarray(w), 0.01)
    a, g, bg = (np.asarray(m) for m in (e.accel_matrix, e.gyro_matrix, e.gyro_g_matrix))
    np.testing.assert_allclose(fm, a @ f + np.asarray(e.accel_bias), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(wm, g @ w + bg @ f + np.asarray(e.gyro_bias), rtol=1e-14, atol=1e-17)


def test_turn_on_spread_matches_sigmas():
    # 4000 tracks: each per-axis sigma is estimated from n = 12000 (vectors), 24000
    # (off-diagonal misalignments) or 36000 (B_g) draws; relative standard error
    # 1 / sqrt(2 n) <= 0.0065, tolerance 4 of it. Means within 4 sigma / sqrt(n).
    p = sensors.imu_grade("industrial_mems")
    e = jax.jit(jax.vmap(lambda k: init_imu(k, p)))(_keys(1, 4000))
    eye = np.eye(3, dtype=bool)
    samples = {
        "accel_bias": (e.accel_bias, p.accel_bias),
        "gyro_bias": (e.gyro_bias, p.gyro_bias),
        "accel_gm": (e.accel_gm, p.accel_gm_sigma),
        "gyro_gm": (e.gyro_gm, p.gyro_gm_sigma),
        "accel_sf": (np.asarray(e.accel_matrix)[:, eye] - 1.0, p.accel_scale_factor),
        "gyro_sf": (np.asarray(e.gyro_matrix)[:, eye] - 1.0, p.gyro_scale_factor),
        "accel_mis": (np.asarray(e.accel_matrix)[:, ~eye], p.accel_misalignment),
        "gyro_mis": (np.asarray(e.gyro_matrix)[:, ~eye], p.gyro_misalignment),
        "g_sens": (e.gyro_g_matrix, p.gyro_g_sensitivity),
    }
    for name, (x, sigma) in samples.items():
        x = np.asarray(x).ravel()
        n = x.size
        assert abs(x.std() / sigma - 1) < 4 / np.sqrt(2 * n), name
        assert abs(x.mean()) < 4 * sigma / np.sqrt(n), name


def _allan(y, m):
    """Non-overlapping Allan variance of rate samples y [..., n] for clusters of m samples."""
    k = y.shape[-1] // m
    means = y[..., : k * m].reshape(*y.shape[:-1], k, m).mean(-1)
    d = np.diff(means, axis=-1)
    return 0.5 * np.mean(d**2), d[..., 0].size * d.shape[-1]


def test_white_noise_density_and_allan_slope():
    # Only VRW and ARW on. 32 tracks x 20000 samples at 100 Hz, 3 axes:
    # - density: sqrt(var dt) from n = 1.92e6 samples, relative standard error
    #   1 / sqrt(2 n) = 5e-4;
    # - Allan deviation at tau = m dt must equal N / sqrt(tau): for white noise the
    #   cluster differences are MA(1) with correlation -1/2, which gives the Allan
    #   deviation a relative standard error 0.866 / sqrt(K) for K differences;
    # - the log-log slope between tau = 0.01 s and 1 s has standard error
    #   sqrt(e_1^2 + e_100^2) / ln(100).
    # Each check allows 5 standard errors, which must itself be within the required 5 %.
    vrw, arw = 0.05, 0.15  # m/s/sqrt(h), deg/sqrt(h)
    p = _quiet(vrw_m_per_s_per_sqrt_h=vrw, arw_deg_per_sqrt_h=arw)
    dt, n = 0.01, 20000
    f_true = jnp.array([0.3, -0.2, -9.8])
    f, w, _ = _run_imu(p, _keys(2, 32), f_true, jnp.zeros(3), n=n, dt=dt, block=1000, terms=imu_terms(p))
    for y, density in ((np.asarray(f) - np.asarray(f_true), vrw / 60), (np.asarray(w), arw * DEG / 60)):
        y = np.moveaxis(y, -1, 1)  # [tracks, axis, n]
        est = y.std() * np.sqrt(dt)
        tol = 5 / np.sqrt(2 * y.size)
        assert tol < 0.05 and abs(est / density - 1) < tol
        adev = {}
        for m in (1, 10, 100):
            avar, k = _allan(y, m)
            adev[m] = np.sqrt(avar)
            se = 0.866 / np.sqrt(k)
            assert 5 * se < 0.05 and abs(adev[m] / (density / np.sqrt(m * dt)) - 1) < 5 * se
        slope = np.log(adev[100] / adev[1]) / np.log(100)
        se1, se100 = (0.866 / np.sqrt(_allan(y, m)[1]) for m in (1, 100))
        assert abs(slope + 0.5) < 5 * np.hypot(se1, se100) / np.log(100)


def test_gauss_markov_autocorrelation_at_tau():
    # Only the Gauss-Markov biases on (tau_a = 2 s, tau_g = 5 s, 100 Hz). Over 4000 tracks
    # x 3 axes (n = 12000 pairs) the correlation between the bias at the first sample and
    # tau later is exp(-1), standard error (1 - e^-2) / sqrt(n) = 0.0079; tolerance 4 of it.
    # The bias stays stationary: its sigma at lag tau within 4 / sqrt(2 n).
    p = _quiet(accel_gm_sigma_mg=1.0, accel_gm_tau_s=2.0, gyro_gm_sigma_deg_per_h=10.0, gyro_gm_tau_s=5.0)
    dt = 0.01
    f_true = jnp.array([0.0, 0.0, -9.8])
    f, w, _ = _run_imu(p, _keys(4, 4000), f_true, jnp.zeros(3), n=501, dt=dt, block=501)
    series = ((np.asarray(f) - np.asarray(f_true), 2.0, p.accel_gm_sigma), (np.asarray(w), 5.0, p.gyro_gm_sigma))
    for y, tau, sigma in series:
        lag = int(round(tau / dt))
        x0, x1 = y[:, 0].ravel(), y[:, lag].ravel()
        n = x0.size
        rho = np.sum(x0 * x1) / np.sqrt(np.sum(x0**2) * np.sum(x1**2))
        assert abs(rho - np.exp(-1)) < 4 * (1 - np.exp(-2)) / np.sqrt(n)
        assert abs(x1.std() / sigma - 1) < 4 / np.sqrt(2 * n)


def test_bias_random_walk_growth():
    # Rate random walk only: after T = 5.01 s the bias has moved by N(0, q^2 T). 4000 tracks
    # x 3 axes: relative standard error of the sigma 1 / sqrt(2 n) = 0.0065, tolerance 4 of it.
    p = _quiet(accel_rrw_mg_per_sqrt_h=6.0, gyro_rrw_deg_per_h_per_sqrt_h=60.0)
    dt, n = 0.01, 501
    _, _, e = _run_imu(p, _keys(5, 4000), jnp.zeros(3), jnp.zeros(3), n=n, dt=dt, block=n)
    for b, q in ((e.accel_bias, p.accel_rrw), (e.gyro_bias, p.gyro_rrw)):
        b = np.asarray(b).ravel()
        assert abs(b.std() / (q * np.sqrt(n * dt)) - 1) < 4 / np.sqrt(2 * b.size)


def test_quantisation_carries_the_remainder():
    # Increments are whole quanta, and the summed increments never leave the true sum
    # by more than half a quantum (round-to-nearest with the remainder carried).
    p = _quiet(accel_quantum_mm_per_s=2.0, gyro_quantum_urad=10.0)
    dt, n = 0.01, 40
    f_true, w_true = jnp.array([0.1234, -0.0567, -9.80123]), jnp.array([1e-3, -3.3e-4, 2.2e-2])
    f, w, _ = _run_imu(p, _keys(6, 1), f_true, w_true, n=n, dt=dt, block=n)
    for y, truth, q in ((f[0], f_true, 2e-3), (w[0], w_true, 1e-5)):
        inc = np.asarray(y) * dt / q
        np.testing.assert_allclose(inc, np.round(inc), atol=1e-6)
        drift = np.cumsum(inc, axis=0) - np.arange(1, n + 1)[:, None] * np.asarray(truth) * dt / q
        assert np.abs(drift).max() <= 0.5 + 1e-6


def test_track_errors_independent_of_batch_and_blocking():
    # The same track key gives bit-identical IMU errors whether it runs in a batch of 7 or
    # alone, in one chunk or another, with noise blocks of 10, 20 or 40 samples.
    p = sensors.imu_grade("industrial_mems")
    keys = _keys(7, 7)
    f_b, w_ib = jnp.array([0.5, 0.1, -9.8]), jnp.array([0.01, -0.02, 0.1])
    all7, _, _ = _run_imu(p, keys, f_b, w_ib, n=40, dt=0.01, block=10)
    chunk, _, _ = _run_imu(p, keys[2:5], f_b, w_ib, n=40, dt=0.01, block=20)
    alone, _, _ = _run_imu(p, keys[3:4], f_b, w_ib, n=40, dt=0.01, block=40)
    np.testing.assert_array_equal(all7[2:5], chunk)
    np.testing.assert_array_equal(all7[3:4], alone)
    assert not np.array_equal(all7[2], all7[3])
