"""Continuous-time error model of the NED strapdown mechanization and its discretisation.

Error state x (17), every entry estimate minus truth:

    0:3   dp    position error NED (m): [(lat^ - lat)(R_M + h), (lon^ - lon)(R_N + h) cos lat,
                -(h^ - h)]  (`earth.geodetic_to_ned_offset` of the estimate from the truth)
    3:6   dv    velocity error NED (m/s)
    6:9   phi   attitude error (rad), phi-angle in the NED frame: C^_bn = exp([phi x]) C_bn
    9:12  dba   accelerometer bias estimate error (m/s^2)
    12:15 dbg   gyro drift estimate error (rad/s)
    15    dcb   receiver clock bias error (m)
    16    dcd   receiver clock drift error (m/s)
    17    dbb   barometer error estimate error (m): bias + atmospheric
    18    dsf   barometer scale-factor estimate error (-): the reading's error sf h

The INS is compensated with the bias estimates (f^ = f_meas - b^_a, w^ = w_meas - b^_g),
so the residual IMU errors are -dba + w_a and -dbg + w_g. With w_in = w_ie + w_en,
f^n = C_bn f^b, R_m = R_M + h, R_n = R_N + h (Groves, Principles of GNSS, Inertial and
Multisensor Integrated Navigation, 2nd ed., sec. 14.2.4; radius-of-curvature derivatives,
relative terms of order e^2 v / R, are neglected):

    dp_N'  = dv_N + (v_N dp_D - v_D dp_N) / R_m
    dp_E'  = dv_E + v_E tan L dp_N / R_m - (v_N tan L / R_m + v_D / R_n) dp_E + v_E dp_D / R_n
    dp_D'  = dv_D
    dv'    = -[f^n x] phi - (2 w_ie + w_en) x dv + v x (2 dw_ie + dw_en) + dg - C_bn dba + C_bn w_a
    phi'   = -w_in x phi - dw_ie - dw_en - C_bn dbg + C_bn w_g
    dba'   = -dba / tau_a + w_ba,     dbg' = -dbg / tau_g + w_bg   (tau = inf: random walk)
    dcb'   = dcd + w_cb,              dcd' = -dcd / tau_c + w_cd   (paper eq. 9)
    dbb'   = -dbb / tau_b + w_b               (w_b: the atmospheric drive)
    dsf'   = 0                                (a random constant: its error sf h follows the
                                               height, h enters through the baro update's H)

With `baro_bias_state` off (the paper's 17-state form) states 17 and 18 have zero variance
and zero driving noise, so they never move and the filter is the paper's 17-state filter.

where dw_ie = Omega [-sin L, 0, -cos L] dp_N / R_m, dw_en is the differential of
[v_E / R_n, -v_N / R_m, -v_E tan L / R_n] in (v, dp_N, dp_D), and the normal-gravity
change dg = (dg/dL dp_N / R_m - dg/dh dp_D) e_D (dg/dh ~ -2 g / R: the vertical-channel
instability).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth, ins
from tanjax.rotations import mat3, matvec3, rotvec_exp, skew

N_STATES = 19
POS, VEL, ATT, ACCEL_BIAS, GYRO_BIAS, CLOCK, BARO, BARO_SCALE = (
    slice(0, 3),
    slice(3, 6),
    slice(6, 9),
    slice(9, 12),
    slice(12, 15),
    slice(15, 17),
    slice(17, 18),
    slice(18, 19),
)


class ProcessNoise(NamedTuple):
    """Power spectral densities of the continuous-time driving noises (SI)."""

    vrw_psd: jax.Array  # [3] accelerometer white noise (m^2/s^3), body axes
    arw_psd: jax.Array  # [3] gyro white noise (rad^2/s), body axes
    accel_bias_tau: jax.Array  # [3] Gauss-Markov correlation time (s); inf = random walk
    accel_bias_psd: jax.Array  # [3] bias driving noise (m^2/s^5): 2 sigma^2 / tau for GM
    gyro_bias_tau: jax.Array  # [3] (s)
    gyro_bias_psd: jax.Array  # [3] (rad^2/s^3)
    clock_drift_tau: jax.Array  # () clock drift correlation time (s); inf = random walk
    clock_bias_psd: jax.Array  # () (m^2/s)
    clock_drift_psd: jax.Array  # () (m^2/s^3)
    baro_bias_tau: jax.Array  # () barometer error correlation time (s); inf = random walk
    baro_bias_psd: jax.Array  # () (m^2/s)


def _rate_jacobians(nav, rm, rn):
    """d w_ie / d dp, d w_en / d dp, d w_en / d dv (3x3 each); rm, rn = R_M + h, R_N + h."""
    vn, ve = nav.v_ned[0], nav.v_ned[1]
    sl, cl = jnp.sin(nav.lat), jnp.cos(nav.lat)
    tl = sl / cl
    z = jnp.zeros_like(rm)
    w_ie_p = jnp.stack(
        [jnp.stack([-earth.OMEGA_E * sl / rm, z, z]), jnp.stack([z, z, z]), jnp.stack([-earth.OMEGA_E * cl / rm, z, z])]
    )
    w_en_p = jnp.stack(
        [
            jnp.stack([z, z, ve / rn**2]),
            jnp.stack([z, z, -vn / rm**2]),
            jnp.stack([-ve / (rn * cl**2 * rm), z, -ve * tl / rn**2]),
        ]
    )
    w_en_v = jnp.stack([jnp.stack([z, 1.0 / rn, z]), jnp.stack([-1.0 / rm, z, z]), jnp.stack([z, -tl / rn, z])])
    return w_ie_p, w_en_p, w_en_v


def _position_jacobian(nav, rm, rn):
    """d(dp')/d(dp): the curvilinear terms of the position-error rate."""
    vn, ve, vd = nav.v_ned[0], nav.v_ned[1], nav.v_ned[2]
    tl = jnp.tan(nav.lat)
    z = jnp.zeros_like(rm)
    return jnp.stack(
        [
            jnp.stack([-vd / rm, z, vn / rm]),
            jnp.stack([ve * tl / rm, -(vn * tl / rm + vd / rn), ve / rn]),
            jnp.stack([z, z, z]),
        ]
    )


def error_dynamics(nav, C_bn, f_b, noise: ProcessNoise):
    """Continuous-time F [19, 19] and the driving-noise density G Q_c G^T [19, 19].

    `nav` supplies position and velocity; `C_bn` and `f_b` the attitude and specific force
    the couplings use (the epoch-mean values, see `transition`).
    """
    rates = ins.nav_rates(nav.lat, nav.h, nav.v_ned)
    r_m, r_n = earth.radii(nav.lat)
    rm, rn = r_m + nav.h, r_n + nav.h
    w_ie_p, w_en_p, w_en_v = _rate_jacobians(nav, rm, rn)
    v_x = skew(nav.v_ned)
    f_n = matvec3(C_bn, f_b)
    dg_dlat, dg_dh = jax.grad(earth.gravity, argnums=(0, 1))(nav.lat, nav.h)
    z = jnp.zeros_like(rm)
    dg_dp = jnp.stack([jnp.stack([z, z, z]), jnp.stack([z, z, z]), jnp.stack([dg_dlat / rm, z, -dg_dh])])
    f_vp = mat3(v_x, 2.0 * w_ie_p + w_en_p) + dg_dp
    f_vv = -skew(2.0 * rates.w_ie + rates.w_en) + mat3(v_x, w_en_v)
    z3 = jnp.zeros((3, 3))
    z32, z23 = jnp.zeros((3, 4)), jnp.zeros((4, 3))  # the last block: clock bias, drift, baro error, scale
    diag = lambda x: x * jnp.eye(3)
    zero = jnp.zeros(())
    clock = jnp.stack(
        [
            jnp.stack([zero, zero + 1.0, zero, zero]),
            jnp.stack([zero, -1.0 / noise.clock_drift_tau, zero, zero]),
            jnp.stack([zero, zero, -1.0 / noise.baro_bias_tau, zero]),
            jnp.stack([zero, zero, zero, zero]),
        ]
    )
    F = jnp.block(
        [
            [_position_jacobian(nav, rm, rn), jnp.eye(3), z3, z3, z3, z32],
            [f_vp, f_vv, -skew(f_n), -C_bn, z3, z32],
            [-(w_ie_p + w_en_p), -w_en_v, -skew(rates.w_ie + rates.w_en), z3, -C_bn, z32],
            [z3, z3, z3, diag(-1.0 / noise.accel_bias_tau), z3, z32],
            [z3, z3, z3, z3, diag(-1.0 / noise.gyro_bias_tau), z32],
            [z23, z23, z23, z23, z23, clock],
        ]
    )
    C_t = C_bn.T
    clock_q = jnp.diag(jnp.stack([noise.clock_bias_psd, noise.clock_drift_psd, noise.baro_bias_psd, zero]))
    Qc = jax.scipy.linalg.block_diag(
        z3,
        mat3(C_bn * noise.vrw_psd, C_t),
        mat3(C_bn * noise.arw_psd, C_t),
        diag(noise.accel_bias_psd),
        diag(noise.gyro_bias_psd),
        clock_q,
    )
    return F, Qc


def horizontal_acceleration_jacobian(nav):
    """d(dv_N, dv_E)'/dx [2, N_STATES]: the N/E rows of the velocity-error rate for a vehicle
    whose specific force is gravity's reaction (f^n = -g e_D, no acceleration): the tilt and
    the accelerometer bias terms, g (-phi_E, phi_N) - (C_bn dba)_NE."""
    g = earth.gravity(nav.lat, nav.h)
    J = jnp.zeros((2, N_STATES))
    J = J.at[0, 7].set(-g).at[1, 6].set(g)
    return J.at[:, 9:12].set(-nav.C_bn[:2])


def discretize(F, Qc, dt):
    """Phi and Q_d of x' = F x + w over dt, F constant, by the second-order series.

    Phi = I + F dt + (F dt)^2 / 2
    Q_d = int_0^dt (I + F s) Q_c (I + F s)^T ds = Q_c dt + (F Q_c + Q_c F^T) dt^2/2 + F Q_c F^T dt^3/3

    Exact to third order in |F dt|: the fastest modes of F (Schuler 1.2e-3 rad/s, the
    vertical channel 1.7e-3 /s, Gauss-Markov 1/tau) make it exact to ~1e-9 at 1 Hz. The
    nilpotent chains (bias -> attitude -> velocity -> position) lose their dt^3 terms in
    one step, but products of Phi recover them to relative order 1/n^2 after n epochs.
    """
    A = F * dt
    phi = jnp.eye(F.shape[0]) + A + 0.5 * (A @ A)
    fq = F @ Qc
    q = Qc * dt + (fq + fq.T) * (dt**2 / 2.0) + (fq @ F.T) * (dt**3 / 3.0)
    return phi, 0.5 * (q + q.T)


def transition(nav, f_b_mean, w_ib_mean, dt, noise: ProcessNoise):
    """Phi, Q_d of one filter epoch that ended at `nav` (the INS after the epoch's IMU steps).

    f_b_mean, w_ib_mean: mean compensated IMU over the epoch. The couplings use the
    mid-epoch attitude, C_bn(t_k+1) stepped back half an epoch by the inverse of the
    attitude update C' = C [w_ib x] - [w_in x] C:

        C_mid = exp([w_in dt/2 x]) C_bn exp(-[w_ib_mean dt/2 x]),

    so a turning vehicle's specific force is rotated into NED where it acted on average
    (second order in the turn angle), and a vehicle holding its attitude in NED keeps it.
    """
    rates = ins.nav_rates(nav.lat, nav.h, nav.v_ned)
    half = 0.5 * dt
    C_mid = mat3(rotvec_exp(half * (rates.w_ie + rates.w_en)), mat3(nav.C_bn, rotvec_exp(-half * w_ib_mean)))
    F, Qc = error_dynamics(nav, C_mid, f_b_mean, noise)
    return discretize(F, Qc, dt)
