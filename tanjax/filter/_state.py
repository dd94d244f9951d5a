"""Filter estimate, its initialisation and the closed-loop feedback of an error estimate."""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth
from tanjax.ins import NavState
from tanjax.rotations import mat3, rotvec_exp


class Estimate(NamedTuple):
    """One track's estimate: corrected INS, IMU bias and clock estimates, error covariance.

    The error state (order in `tanjax.filter._model`) is zero between updates: every
    update feeds its estimate back here, so only P carries it.
    """

    nav: NavState
    accel_bias: jax.Array  # [3] m/s^2, subtracted from the measured specific force
    gyro_bias: jax.Array  # [3] rad/s, subtracted from the measured angular rate
    clock: jax.Array  # [2] receiver clock bias (m), drift (m/s)
    P: jax.Array  # [17, 17]


def correct_nav(nav: NavState, dx) -> NavState:
    """Remove an estimated navigation error dx[:9] = (dp NED, dv NED, phi) from `nav`.

    position: (lat, lon, h) offset by -dp (`earth.ned_offset_to_geodetic`)
    velocity: v - dv
    attitude: C_bn <- exp(-[phi x]) C_bn   (inverse of C^_bn = exp([phi x]) C_bn)
    """
    lat, lon, h = earth.ned_offset_to_geodetic(nav.lat, nav.lon, nav.h, -dx[0:3])
    return NavState(lat, lon, h, nav.v_ned - dx[3:6], mat3(rotvec_exp(-dx[6:9]), nav.C_bn))


def feedback(est: Estimate, dx, P) -> Estimate:
    """Closed loop: subtract the estimated error dx [17] from the INS, the bias and clock
    estimates, and reset the error state to zero (P, the posterior, is kept as it is:
    the reset Jacobian differs from I by the second-order term [phi x] / 2)."""
    return Estimate(
        correct_nav(est.nav, dx),
        est.accel_bias - dx[9:12],
        est.gyro_bias - dx[12:15],
        est.clock - dx[15:17],
        P,
    )


def init_estimate(key, true_nav: NavState, params) -> Estimate:
    """Initial estimate of one track: the truth plus errors drawn from the initial
    1-sigma (when `params.draw_initial_errors`), zero bias and clock estimates, and
    P0 = diag(init_sigma^2).

    Only position, velocity and attitude errors are drawn here; the bias and clock errors
    are the negated true sensor errors that the sensor models draw from the same sigmas.
    """
    e = jax.random.normal(key, (9,)) * params.init_sigma[:9]
    e = jnp.where(params.draw_initial_errors, e, 0.0)
    return Estimate(
        correct_nav(true_nav, -e),
        jnp.zeros(3),
        jnp.zeros(3),
        jnp.zeros(2),
        jnp.diag(params.init_sigma**2),
    )
