"""Time update of the error covariance and the bias / clock estimates at the filter rate."""

import jax.numpy as jnp

from tanjax.filter._model import ACCEL_BIAS, CLOCK, GYRO_BIAS, transition
from tanjax.filter._state import BaroEstimate, Estimate
from tanjax.rotations import matvec3


def predict(est: Estimate, f_b_mean, w_ib_mean, dt, params) -> Estimate:
    """Propagate one filter epoch of length dt.

    Call it after the INS has integrated the epoch's IMU samples (compensated with the
    bias estimates), with their mean f_b_mean, w_ib_mean:

        P      <- Phi P Phi^T + Q_d                       (symmetrised)
        b^, c^ <- Phi_bb b^, Phi_cc c^                    (the mean of the Gauss-Markov /
                                                           clock models, eq. 9)
        lag    <- a lag - tau r (1 - a),  a = exp(-dt / tau),  r = (h^ - h_ref) / dt
                                                          (the sensor's exact discrete lag,
                                                           `tanjax.sensors.baro_measure`)

    Propagating the estimates with the same transition as their errors keeps the error
    dynamics homogeneous: for a Gauss-Markov bias b' = -b / tau + w the error b^ - b then
    obeys the same equation.
    """
    phi, q = transition(est.nav, f_b_mean, w_ib_mean, dt, params.noise)
    P = phi @ est.P @ phi.T + q
    tau = params.baro_delay_tau
    a = jnp.exp(-dt / tau)
    b = est.baro
    rate = jnp.where(jnp.isnan(b.h_ref), 0.0, (est.nav.h - b.h_ref) / dt)  # the first epoch starts settled
    lag = a * b.lag - tau * rate * (1.0 - a)
    return Estimate(
        est.nav,
        matvec3(phi[ACCEL_BIAS, ACCEL_BIAS], est.accel_bias),
        matvec3(phi[GYRO_BIAS, GYRO_BIAS], est.gyro_bias),
        phi[CLOCK, CLOCK] @ est.clock,
        0.5 * (P + P.T),
        BaroEstimate(lag, phi[17, 17] * b.bias, b.scale, est.nav.h),
    )
