"""Filter estimate, its initialisation and the closed-loop feedback of an error estimate."""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth
from tanjax.ins import NavState
from tanjax.rotations import mat3, rotvec_exp


class BaroEstimate(NamedTuple):
    """The barometer as the filter predicts it: its reading is h + lag + bias + scale h (+ noise).

    lag: the first-order device lag error h_lag - h (m), propagated with the sensor's own
    exact discrete form (`tanjax.sensors.baro_measure`) from the INS height change over
    each epoch; bias: the estimate of the barometer error state 17 (bias and atmospheric
    error), scale: of the scale factor, state 18 (both zero for ever in the paper's 17-state
    form); h_ref: the INS
    height at the end of the last epoch, moved with every correction, so the lag sees the
    INS's propagation, not its corrections (NaN before the first epoch: the first reading
    takes the rate as zero, as the sensor model does, which starts settled).
    """

    lag: jax.Array
    bias: jax.Array
    scale: jax.Array
    h_ref: jax.Array


class Estimate(NamedTuple):
    """One track's estimate: corrected INS, IMU bias and clock estimates, error covariance,
    barometer estimate.

    The error state (order in `tanjax.filter._model`) is zero between updates: every
    update feeds its estimate back here, so only P carries it.
    """

    nav: NavState
    accel_bias: jax.Array  # [3] m/s^2, subtracted from the measured specific force
    gyro_bias: jax.Array  # [3] rad/s, subtracted from the measured angular rate
    clock: jax.Array  # [2] receiver clock bias (m), drift (m/s)
    P: jax.Array  # [19, 19]
    baro: BaroEstimate


def correct_nav(nav: NavState, dx) -> NavState:
    """Remove an estimated navigation error dx[:9] = (dp NED, dv NED, phi) from `nav`.

    position: (lat, lon, h) offset by -dp (`earth.ned_offset_to_geodetic`)
    velocity: v - dv
    attitude: C_bn <- exp(-[phi x]) C_bn   (inverse of C^_bn = exp([phi x]) C_bn)
    """
    lat, lon, h = earth.ned_offset_to_geodetic(nav.lat, nav.lon, nav.h, -dx[0:3])
    return NavState(lat, lon, h, nav.v_ned - dx[3:6], mat3(rotvec_exp(-dx[6:9]), nav.C_bn))


def feedback(est: Estimate, dx, P, params) -> Estimate:
    """Closed loop: subtract the estimated error dx [19] from the INS, the bias, clock and
    barometer estimates, and reset the error state to zero (P, the posterior, is kept as
    it is: the reset Jacobian differs from I by the second-order term [phi x] / 2).

    The lag estimate's error is tau dv_D (the baro model's H, for a velocity error slow
    against tau), so a velocity correction dx_vD moves it by tau dx_vD."""
    b = est.baro
    return Estimate(
        correct_nav(est.nav, dx),
        est.accel_bias - dx[9:12],
        est.gyro_bias - dx[12:15],
        est.clock - dx[15:17],
        P,
        BaroEstimate(b.lag - params.baro_delay_tau * dx[5], b.bias - dx[17], b.scale - dx[18], b.h_ref + dx[2]),
    )


def init_estimate(key, true_nav: NavState, params) -> Estimate:
    """Initial estimate of one track: the truth plus errors drawn from the initial
    1-sigma (when `params.draw_initial_errors`), zero bias, clock, lag and barometer
    estimates, and P0 = diag(init_sigma^2).

    Only position, velocity and attitude errors are drawn here; the bias and clock errors
    are the negated true sensor errors that the sensor models draw from the same sigmas.
    """
    e = jax.random.normal(key, (9,)) * params.init_sigma[:9]
    e = jnp.where(params.draw_initial_errors, e, 0.0)
    nav = correct_nav(true_nav, -e)
    P0 = jnp.diag(params.init_sigma**2)
    zero = jnp.zeros(())
    baro = BaroEstimate(zero, zero, zero, jnp.full((), jnp.nan, zero.dtype))
    return Estimate(nav, jnp.zeros(3), jnp.zeros(3), jnp.zeros(2), P0, baro)


def widen_position(est: Estimate, C_pos, C_vel, enabled) -> Estimate:
    """Add C_pos [2, 2] (m^2) to the N/E position covariance and C_vel [2, 2] ((m/s)^2) to
    the N/E velocity covariance where enabled (re-open a search)."""
    P = est.P.at[:2, :2].add(jnp.where(enabled, C_pos, 0.0))
    return est._replace(P=P.at[3:5, 3:5].add(jnp.where(enabled, C_vel, 0.0)))
