"""GPS pseudoranges (paper eq. 8-9) from a Walker constellation, one track, one epoch.

Constellation: circular orbits of radius a, mean motion n = sqrt(GM / a^3), inclination i,
P planes with right ascensions Omega_k = 360 k / P, Q satellites per plane, Walker phasing
F (satellite m of plane k at argument of latitude u = 360 m / Q + 360 F k / (P Q) at
the epoch). Default 24/6/1 at 55 deg, a = 26,560 km. In ECEF at time t the node longitude
is lambda = Omega - omega_e t, so the earth rotation is in the geometry:

    r = a [cos(lam) cos(u) - sin(lam) sin(u) cos(i),
           sin(lam) cos(u) + cos(lam) sin(u) cos(i),
           sin(u) sin(i)],   u = u0 + n t.

Pseudorange (eq. 8): the signal received at t left the satellite at t - tau; its position
then, expressed in the ECEF frame of time t (orbit at t - tau, node longitude at t: the
Sagnac rotation omega_e tau), gives the geometric range rho = c tau, solved by fixed-point
iteration (each pass shrinks the error by |range rate| / c < 3e-6: three reach 1e-8 m).
`GpsMeasurement.sat_pos` is that position, so |sat_pos - r_u| is exactly the range in

    pseudorange = rho + x1 + e_s + v,   v ~ N(0, sigma_v^2),

with x1 the receiver clock bias and e_s the lumped satellite clock/ephemeris and
atmospheric error of satellite s, a Gauss-Markov process. The receiver clock (eq. 9) is

    x1' = x2 + w_b,   x2' = -x2 / tau_c + w_d,

a phase random walk of PSD q_b (m^2/s) plus a Gauss-Markov frequency error of stationary
sigma_d (PSD 2 sigma_d^2 / tau_c), discretised exactly by `clock_transition`. Defaults
match Brown & Hwang's typical TCXO (h0 = 2e-19, h-2 = 2e-20): q_b = h0 c^2 / 2 = 0.009
m^2/s and, with tau_c = 1000 s, sigma_d = sqrt(pi^2 h-2 c^2 tau_c) = 4.2 m/s. The lumped
range error (4 m, 1800 s) and the code noise (0.5 m) are our choice for a single-frequency
receiver. A satellite is visible above the elevation mask.
"""

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth
from tanjax.rotations import dot3
from tanjax.sensors._noise import DEG, gauss_markov

C_LIGHT = 299_792_458.0  # m/s


def gps_noise_dim(n_satellites):
    """Columns of z per GPS epoch: clock 0:2, range-error drive 2:2+S, white noise 2+S:2+2S."""
    return 2 + 2 * n_satellites


N_SATELLITES = 24
GPS_NOISE_DIM = gps_noise_dim(N_SATELLITES)


class Constellation(NamedTuple):
    """Circular-orbit constellation: radius (m), mean motion (rad/s), inclination (rad),
    right ascension of the node raan [S] and argument of latitude arg_lat [S] (rad) at the
    epoch, and epoch_s, the constellation time at simulation time 0 (s)."""

    radius: jax.Array
    mean_motion: jax.Array
    inclination: jax.Array
    raan: jax.Array
    arg_lat: jax.Array
    epoch_s: jax.Array

    @property
    def n_satellites(self):
        return self.raan.shape[-1]


def gps_constellation(
    n_planes=6, sats_per_plane=4, inclination_deg=55.0, radius_m=26_560e3, phasing=1, epoch_s=0.0
) -> Constellation:
    """A Walker delta constellation n_planes * sats_per_plane / n_planes / phasing."""
    total = n_planes * sats_per_plane
    k = jnp.repeat(jnp.arange(n_planes), sats_per_plane)
    m = jnp.tile(jnp.arange(sats_per_plane), n_planes)
    f = lambda x: jnp.asarray(x, dtype=jnp.float64)
    return Constellation(
        radius=f(radius_m),
        mean_motion=f(jnp.sqrt(earth.GM / radius_m**3)),
        inclination=f(inclination_deg * DEG),
        raan=f(2 * jnp.pi * k / n_planes),
        arg_lat=f(2 * jnp.pi * (m / sats_per_plane + phasing * k / total)),
        epoch_s=f(epoch_s),
    )


def _orbit_positions(const, t_orbit, t_frame):
    """Satellite positions [S, 3] on their orbits at t_orbit, in the ECEF frame of t_frame."""
    u = const.arg_lat + const.mean_motion * (t_orbit + const.epoch_s)
    lam = const.raan - earth.OMEGA_E * (t_frame + const.epoch_s)
    cu, su, cl, sl = jnp.cos(u), jnp.sin(u), jnp.cos(lam), jnp.sin(lam)
    ci, si = jnp.cos(const.inclination), jnp.sin(const.inclination)
    return const.radius * jnp.stack([cl * cu - sl * su * ci, sl * cu + cl * su * ci, su * si], axis=-1)


def satellite_positions(const: Constellation, t):
    """ECEF positions [S, 3] of the satellites at time t (s)."""
    return _orbit_positions(const, t, t)


class GpsParams(NamedTuple):
    """GPS error parameters (SI): elevation mask (rad), code noise (m), lumped range-error
    Gauss-Markov sigma (m) and tau (s), initial clock-bias sigma (m), clock-drift
    Gauss-Markov sigma (m/s) and tau (s), clock phase random-walk PSD (m^2/s), and the
    satellites."""

    elevation_mask: float
    noise_sigma: float
    range_error_sigma: float
    range_error_tau: float
    clock_bias_sigma: float
    clock_drift_sigma: float
    clock_drift_tau: float
    clock_phase_psd: float
    constellation: Constellation


@dataclass(frozen=True)
class GpsConfig:
    """[gps]: constellation and pseudorange errors (1-sigma values)."""

    elevation_mask_deg: float = field(default=10.0, metadata={"min": 0.0, "max": 90.0, "doc": "elevation mask"})
    noise_sigma_m: float = field(default=0.5, metadata={"min": 0.0, "max": 1e3, "doc": "white code noise"})
    range_error_sigma_m: float = field(
        default=4.0, metadata={"min": 0.0, "max": 1e4, "doc": "lumped sat/atmosphere error"}
    )
    range_error_tau_s: float = field(default=1800.0, metadata={"min": 0.0, "max": 1e7, "doc": "its time constant"})
    clock_bias_sigma_m: float = field(
        default=100.0, metadata={"min": 0.0, "max": 1e7, "doc": "initial receiver clock bias"}
    )
    clock_drift_sigma_m_per_s: float = field(default=4.2, metadata={"min": 0.0, "max": 1e4, "doc": "clock drift sigma"})
    clock_drift_tau_s: float = field(
        default=1000.0, metadata={"above": 0.0, "max": 1e7, "doc": "clock drift time constant"}
    )
    clock_phase_psd_m2_per_s: float = field(
        default=0.009, metadata={"min": 0.0, "max": 1e4, "doc": "clock phase random walk"}
    )
    n_planes: int = field(default=6, metadata={"min": 1, "max": 10, "doc": "orbital planes"})
    sats_per_plane: int = field(default=4, metadata={"min": 1, "max": 12, "doc": "satellites per plane"})
    inclination_deg: float = field(default=55.0, metadata={"min": 0.0, "max": 180.0, "doc": "orbit inclination"})
    orbit_radius_km: float = field(default=26_560.0, metadata={"min": 6_500.0, "max": 1e5, "doc": "orbit radius"})
    walker_phasing: int = field(default=1, metadata={"min": 0, "max": 100, "doc": "Walker phasing factor F"})
    epoch_s: float = field(
        default=0.0, metadata={"min": -1e9, "max": 1e9, "doc": "constellation time at simulation time 0"}
    )

    def params(self) -> GpsParams:
        return GpsParams(
            elevation_mask=float(self.elevation_mask_deg * DEG),
            noise_sigma=float(self.noise_sigma_m),
            range_error_sigma=float(self.range_error_sigma_m),
            range_error_tau=float(self.range_error_tau_s),
            clock_bias_sigma=float(self.clock_bias_sigma_m),
            clock_drift_sigma=float(self.clock_drift_sigma_m_per_s),
            clock_drift_tau=float(self.clock_drift_tau_s),
            clock_phase_psd=float(self.clock_phase_psd_m2_per_s),
            constellation=self.constellation(),
        )

    def constellation(self) -> Constellation:
        return gps_constellation(
            self.n_planes,
            self.sats_per_plane,
            self.inclination_deg,
            self.orbit_radius_km * 1e3,
            self.walker_phasing,
            self.epoch_s,
        )


class GpsState(NamedTuple):
    """Per-track GPS error state: receiver clock [2] (bias m, drift m/s), range errors [S] (m)."""

    clock: jax.Array
    range_error: jax.Array


class GpsMeasurement(NamedTuple):
    """Pseudoranges [S] (m), satellite ECEF positions [S, 3] (reception-time frame), visible [S]."""

    pseudorange: jax.Array
    sat_pos: jax.Array
    visible: jax.Array


def init_gps(key, params: GpsParams) -> GpsState:
    """Draw the initial clock (bias sigma, stationary drift) and stationary range errors."""
    z = jax.random.normal(key, (2 + params.constellation.n_satellites,))
    return GpsState(
        clock=jnp.stack([params.clock_bias_sigma * z[0], params.clock_drift_sigma * z[1]]),
        range_error=params.range_error_sigma * z[2:],
    )


# g(x) = x - 2 (1 - e^-x) + (1 - e^-2x) / 2 = sum_k>=3 (-1)^(k+1) (2^(k-1) - 2) x^k / k!,
# by its series (k <= 12, relative error < 1e-15) below x = 0.1, where the closed form
# cancels: its rounding error is 1e-16 x / g = 3e-16 / x^2 relative.
_G_SERIES = [(-1) ** (k + 1) * (2 ** (k - 1) - 2) / math.factorial(k) for k in range(12, 2, -1)]


def _g(x):
    small = x < 0.1
    xs = jnp.where(small, 1.0, x)
    closed = xs + 2.0 * jnp.expm1(-xs) - 0.5 * jnp.expm1(-2.0 * xs)
    return jnp.where(small, x**3 * jnp.polyval(jnp.array(_G_SERIES), x), closed)


def clock_transition(params: GpsParams, dt):
    """Exact discrete receiver-clock model over dt: (Phi [2, 2], Q [2, 2]).

    With x = dt / tau_c, phi = e^-x and sigma_d^2 = q_d tau_c / 2:
    Phi = [[1, tau_c (1 - phi)], [0, phi]],
    Q11 = 2 sigma_d^2 tau_c^2 (x - 2 (1 - phi) + (1 - phi^2) / 2) + q_b dt,
    Q12 = sigma_d^2 tau_c (1 - phi)^2,   Q22 = sigma_d^2 (1 - phi^2).
    """
    tau = params.clock_drift_tau
    x = jnp.asarray(dt, float) / tau
    one_minus_phi = -jnp.expm1(-x)
    s2 = params.clock_drift_sigma**2
    q11 = 2.0 * s2 * tau**2 * _g(x) + params.clock_phase_psd * dt
    q12 = s2 * tau * one_minus_phi**2
    q22 = -s2 * jnp.expm1(-2.0 * x)
    phi = jnp.array([[1.0, tau * one_minus_phi], [0.0, 1.0 - one_minus_phi]])
    return phi, jnp.stack([jnp.stack([q11, q12]), jnp.stack([q12, q22])])


def _clock_step(clock, params, z, dt):
    """x <- Phi x + L z with L the Cholesky factor of Q."""
    phi, q = clock_transition(params, dt)
    l11 = jnp.sqrt(q[0, 0])
    l21 = jnp.where(l11 > 0, q[0, 1] / jnp.where(l11 > 0, l11, 1.0), 0.0)
    l22 = jnp.sqrt(jnp.maximum(q[1, 1] - l21**2, 0.0))
    return jnp.stack(
        [
            phi[0, 0] * clock[0] + phi[0, 1] * clock[1] + l11 * z[0],
            phi[1, 1] * clock[1] + l21 * z[0] + l22 * z[1],
        ]
    )


def _transmit_positions(const, t, r_user):
    """Satellite positions at transmission in the frame of reception t, and the ranges."""
    tau = jnp.zeros(const.n_satellites)
    for _ in range(3):
        sat = _orbit_positions(const, t - tau, t)
        d = sat - r_user
        rho = jnp.sqrt(dot3(d, d))
        tau = rho / C_LIGHT
    return sat, rho


def gps_measure(state: GpsState, params: GpsParams, z, r_user_ecef, t, dt):
    """Advance the clock and range errors over dt and form the pseudoranges at t.

    z [gps_noise_dim(S)]; r_user_ecef [3] the true receiver position. -> (state, GpsMeasurement).
    """
    const = params.constellation
    s = const.n_satellites
    clock = _clock_step(state.clock, params, z, dt)
    range_error = gauss_markov(state.range_error, z[2 : 2 + s], params.range_error_sigma, params.range_error_tau, dt)
    sat, rho = _transmit_positions(const, t, r_user_ecef)
    pseudorange = rho + clock[0] + range_error + params.noise_sigma * z[2 + s : 2 + 2 * s]
    lat, lon, _ = earth.ecef_to_geodetic(r_user_ecef)
    up = jnp.stack([jnp.cos(lat) * jnp.cos(lon), jnp.cos(lat) * jnp.sin(lon), jnp.sin(lat)])
    visible = dot3(sat - r_user_ecef, up) >= rho * jnp.sin(params.elevation_mask)
    return GpsState(clock, range_error), GpsMeasurement(pseudorange, sat, visible)
