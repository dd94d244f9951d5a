"""GPS constellation, pseudoranges and error processes against independent NumPy/SciPy
references and statistics over seeded tracks.

Tolerances of the statistics: relative standard error 1 / sqrt(2 n) for a sample sigma,
(1 - rho^2) / sqrt(n) for a sample correlation, each check allowing 4 of them.
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from scipy import integrate, linalg, optimize

from tanjax import earth
from tanjax.sensors import (
    C_LIGHT,
    GpsConfig,
    clock_transition,
    gps_measure,
    gps_noise_dim,
    init_gps,
    noise_block,
    satellite_positions,
)

GM, OMEGA_E = 3.986004418e14, 7.292115e-5
JACKSBORO = (np.radians(36.6), np.radians(-84.25), 300.0)


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _walker_ecef(t, a=26_560e3, inc=None, planes=6, per_plane=4, phasing=1):
    """Independent reference: r_ecef = Rz(-w_e t) Rz(Omega) Rx(i) a [cos u, sin u, 0]."""
    inc = np.radians(55.0) if inc is None else inc
    n = np.sqrt(GM / a**3)
    out = []
    for k in range(planes):
        for m in range(per_plane):
            u = 2 * np.pi * (m / per_plane + phasing * k / (planes * per_plane)) + n * t
            r_orbit = a * np.array([np.cos(u), np.sin(u), 0.0])
            out.append(_rz(-OMEGA_E * t) @ _rz(2 * np.pi * k / planes) @ _rx(inc) @ r_orbit)
    return np.array(out)


def test_constellation_matches_numpy_and_kepler():
    const = GpsConfig().constellation()
    for t in (0.0, 1234.5, 43_000.0, 86_000.0):
        np.testing.assert_allclose(satellite_positions(const, t), _walker_ecef(t), rtol=0, atol=1e-6)
    # From the ECEF output alone: radius 26,560 km, orbit normals at 55 deg from the earth
    # axis, and the period of a circular orbit 2 pi sqrt(a^3 / GM) = 11.966 h (half a
    # sidereal day to 0.01 %): back in the inertial frame the satellites have returned.
    period = 2 * np.pi * np.sqrt(26_560e3**3 / GM)
    assert abs(period / 3600 - 11.966) < 1e-3
    eci = lambda t: np.asarray(satellite_positions(const, t)) @ _rz(-OMEGA_E * t)
    r0, r1 = eci(0.0), eci(600.0)
    np.testing.assert_allclose(np.linalg.norm(r0, axis=1), 26_560e3, rtol=1e-14)
    normal = np.cross(r0, r1)
    incl = np.degrees(np.arccos(normal[:, 2] / np.linalg.norm(normal, axis=1)))
    np.testing.assert_allclose(incl, 55.0, atol=1e-9)
    np.testing.assert_allclose(eci(period), r0, rtol=0, atol=1e-3)


def _quiet_config(**kw):
    zero = dict(
        noise_sigma_m=0.0,
        range_error_sigma_m=0.0,
        clock_bias_sigma_m=0.0,
        clock_drift_sigma_m_per_s=0.0,
        clock_phase_psd_m2_per_s=0.0,
    )
    return GpsConfig(**(zero | kw))


def test_visible_count_over_a_day_at_jacksboro():
    # 10 deg mask, one epoch a minute for a day near Jacksboro (36.6 N, 84.25 W): between
    # 4 and 12 satellites always. The mask agrees with elevations computed independently
    # (geodetic up from the known latitude and longitude) away from the mask edge, where
    # the light time (< 1e-3 deg of elevation) could flip a satellite.
    cfg = GpsConfig(elevation_mask_deg=10.0)
    const, p = cfg.constellation(), cfg.params()
    r_u = earth.geodetic_to_ecef(*JACKSBORO)
    state = init_gps(jax.random.key(0), p)
    times = jnp.arange(0.0, 86_400.0, 60.0)
    z = jnp.zeros(gps_noise_dim(const.n_satellites))
    meas = jax.jit(jax.vmap(lambda t: gps_measure(state, p, z, r_u, t, 1.0)[1]))(times)
    count = np.asarray(meas.visible).sum(axis=1)
    assert count.min() >= 4 and count.max() <= 12
    lat, lon, _ = JACKSBORO
    up = np.array([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
    los = np.stack([_walker_ecef(t) for t in np.asarray(times)]) - np.asarray(r_u)
    elev = np.degrees(np.arcsin(los @ up / np.linalg.norm(los, axis=-1)))
    clear = np.abs(elev - 10.0) > 1e-2
    np.testing.assert_array_equal(np.asarray(meas.visible)[clear], (elev >= 10.0)[clear])


def test_pseudorange_is_the_light_time_range_in_the_reception_frame():
    # Every error off: the pseudorange is c tau with tau solving
    # c tau = |Rz(-w_e tau) r_ecef(t - tau) - r_u| (the satellite at emission, rotated
    # into the frame of reception: the Sagnac term), found here by Brent's method.
    const = GpsConfig().constellation()
    p = _quiet_config().params()
    r_u = np.asarray(earth.geodetic_to_ecef(*JACKSBORO))
    t = 5000.0
    z = jnp.zeros(gps_noise_dim(const.n_satellites))
    _, meas = jax.jit(gps_measure)(init_gps(jax.random.key(0), p), p, z, jnp.asarray(r_u), t, 1.0)
    for s in range(const.n_satellites):
        sat = lambda tau, s=s: _rz(-OMEGA_E * tau) @ _walker_ecef(t - tau)[s]
        tau = optimize.brentq(lambda tau, sat=sat: C_LIGHT * tau - np.linalg.norm(sat(tau) - r_u), 0.0, 0.2, xtol=1e-16)
        np.testing.assert_allclose(meas.pseudorange[s], C_LIGHT * tau, rtol=0, atol=1e-6)
        np.testing.assert_allclose(meas.sat_pos[s], sat(tau), rtol=0, atol=1e-6)


def test_clock_transition_matches_matrix_exponential_and_quadrature():
    # Phi = expm(F dt) with F = [[0, 1], [0, -1/tau]]; Q = int_0^dt Phi(s) diag(q_b, q_d)
    # Phi(s)^T ds with q_d = 2 sigma_d^2 / tau, by adaptive quadrature (rel. 1e-12),
    # covering the series branch (dt / tau < 0.1), its edge and the closed form.
    for dt, tau, sigma_d, q_b in (
        (0.1, 1000.0, 4.2, 0.009),
        (1.0, 1000.0, 4.2, 0.0),
        (100.0, 50.0, 1.0, 0.5),
        (1e-3, 1e4, 3.0, 0.0),
        (0.5, 10.0, 2.0, 0.0),
        (10.0, 100.0, 2.0, 0.0),
        (5.0, 2.0, 0.3, 0.01),
    ):
        p = GpsConfig(clock_drift_sigma_m_per_s=sigma_d, clock_drift_tau_s=tau, clock_phase_psd_m2_per_s=q_b).params()
        phi, q = (np.asarray(m) for m in clock_transition(p, dt))
        np.testing.assert_allclose(phi, linalg.expm(np.array([[0.0, 1.0], [0.0, -1.0 / tau]]) * dt), rtol=1e-12)
        q_d = 2 * sigma_d**2 / tau

        def integrand(s, i, j, tau=tau, q_b=q_b, q_d=q_d):
            ps = np.array([[1.0, -tau * np.expm1(-s / tau)], [0.0, np.exp(-s / tau)]])
            return (ps @ np.diag([q_b, q_d]) @ ps.T)[i, j]

        ref = [
            [integrate.quad(integrand, 0, dt, args=(i, j), epsabs=0, epsrel=1e-13)[0] for j in range(2)]
            for i in range(2)
        ]
        np.testing.assert_allclose(q, ref, rtol=1e-10)


@partial(jax.jit, static_argnames=("n", "dt"))
def _run_gps(p, const, keys, r_u, *, n, dt):
    """n epochs dt apart for each key: -> (measurements, states) stacked over epochs."""
    dim = gps_noise_dim(const.n_satellites)

    def track(key):
        k_init, k_noise = jax.random.split(key)
        z = noise_block(k_noise, 0, n, dim)

        def step(state, x):
            state, meas = gps_measure(state, p, x[0], r_u, x[1], dt)
            return state, (meas, state)

        return jax.lax.scan(step, init_gps(k_init, p), (z, dt * jnp.arange(n)))[1]

    return jax.vmap(track)(keys)


def test_clock_range_error_and_noise_statistics():
    # 2000 tracks, 101 epochs of 1 s:
    # - lumped range errors (tau 100 s): correlation at lag tau over n = 48000 pairs is
    #   exp(-1), standard error 0.0039; stationary sigma;
    # - white code noise: pseudorange - |sat_pos - r_u| - clock bias - range error has the
    #   noise sigma (n = 4.8e6);
    # - receiver clock, started at zero bias: the sample covariance after 100 s matches
    #   the propagation P <- Phi P Phi^T + Q (sigmas within 4 / sqrt(2 n), n = 2000, and
    #   the bias-drift correlation within 4 (1 - rho^2) / sqrt(n)).
    cfg = GpsConfig(range_error_tau_s=100.0, clock_bias_sigma_m=0.0)
    p, const = cfg.params(), cfg.constellation()
    r_u = earth.geodetic_to_ecef(*JACKSBORO)
    meas, states = _run_gps(p, const, jax.random.split(jax.random.key(9), 2000), r_u, n=101, dt=1.0)
    e = np.asarray(states.range_error)
    x0, x1 = e[:, 0].ravel(), e[:, 100].ravel()
    rho = np.sum(x0 * x1) / np.sqrt(np.sum(x0**2) * np.sum(x1**2))
    assert abs(rho - np.exp(-1)) < 4 * (1 - np.exp(-2)) / np.sqrt(x0.size)
    assert abs(x1.std() / p.range_error_sigma - 1) < 4 / np.sqrt(2 * x1.size)

    rho_geo = np.linalg.norm(np.asarray(meas.sat_pos) - np.asarray(r_u), axis=-1)
    clock = np.asarray(states.clock)
    v = np.asarray(meas.pseudorange) - rho_geo - clock[..., :1] - e
    assert abs(v.std() / p.noise_sigma - 1) < 4 / np.sqrt(2 * v.size)

    phi, q = (np.asarray(m) for m in clock_transition(p, 1.0))
    cov = np.diag([0.0, p.clock_drift_sigma**2])
    for _ in range(101):
        cov = phi @ cov @ phi.T + q
    sample = np.cov(clock[:, -1].T)
    n = clock.shape[0]
    np.testing.assert_allclose(np.sqrt(np.diag(sample)), np.sqrt(np.diag(cov)), rtol=4 / np.sqrt(2 * n))
    corr = lambda c: c[0, 1] / np.sqrt(c[0, 0] * c[1, 1])
    assert abs(corr(sample) - corr(cov)) < 4 * (1 - corr(cov) ** 2) / np.sqrt(n)
