"""Measurement models of the aiding sensors: residual = predicted - measured = H x + v.

Sensitivities to the error state (order in `tanjax.filter._model`), with C^_bn =
exp([phi x]) C_bn, so C^_nb = C_nb (I - [phi x]):

    body velocity   v^_b = C^_nb v^ = v_b + C_nb dv + C_nb [v x] phi
    height          h^ = h - dp_D,  v^_D = v_D + dv_D
    baro reading    h^ + lag^ + b^ = h_b + (-dp_D + tau dv_D + dbb)   (lag^ - lag = tau dv_D
                    for a velocity error slow against tau)
    position        NED offset of the estimate from a fix = dp
    pseudorange     rho^_i = |r_s,i - r^| + c^_b = rho_i - u_i^T C_en dp + dcb
                    (u_i the unit line of sight user -> satellite in ECEF)
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth
from tanjax.filter._model import N_STATES
from tanjax.filter._update import Linearized, error_update
from tanjax.rotations import mat3, matvec3, skew


def _body_velocity(nav):
    """Body-frame velocity v^_b = C^_nb v^ and its sensitivity H [3, 17] to the error state."""
    C_nb = nav.C_bn.T
    H = jnp.concatenate([jnp.zeros((3, 3)), C_nb, mat3(C_nb, skew(nav.v_ned)), jnp.zeros((3, N_STATES - 9))], axis=1)
    return matvec3(C_nb, nav.v_ned), H


def _row(entries):
    """One measurement row [1, 17] with the given {state index: value}."""
    return jnp.stack([jnp.asarray(entries.get(i, 0.0), dtype=float) for i in range(N_STATES)])[None]


def _all(n):
    return jnp.ones(n, dtype=bool)


def odometer_model(est, speed, params) -> Linearized:
    """Odometer speed as the velocity along body x (see `update_odometer`)."""
    v_b, H = _body_velocity(est.nav)
    R = jnp.reshape(params.odometer_sigma**2 + (params.odometer_scale_sigma * v_b[0]) ** 2, (1,))
    return Linearized((v_b[0] - speed)[None], H[:1], R, _all(1))


def nonholonomic_model(est, params) -> Linearized:
    """Zero lateral and vertical body velocity (see `update_nonholonomic`)."""
    v_b, H = _body_velocity(est.nav)
    return Linearized(v_b[1:], H[1:], jnp.full(2, params.nonholonomic_sigma**2), _all(2))


def baro_model(est, h_baro, params) -> Linearized:
    """Barometric altitude through the sensor's lag (see `update_baro`)."""
    nav = est.nav
    b = est.baro
    residual = (nav.h * (1.0 + b.scale) + b.lag + b.bias - h_baro)[None]
    H = _row({2: -(1.0 + b.scale), 5: params.baro_delay_tau, 17: 1.0, 18: nav.h})
    R = jnp.reshape(params.baro_sigma**2 + (params.baro_scale_sigma * nav.h) ** 2, (1,))
    return Linearized(residual, H, R, _all(1), params.baro_gain_mask)


def position_fix_model(est, fix) -> Linearized:
    """A N/E or N/E/D position fix (see `update_position_fix`)."""
    nav = est.nav
    n = fix.R.shape[-1]
    h_fix = fix.h if n == 3 else nav.h
    residual = earth.geodetic_to_ned_offset(fix.lat, fix.lon, h_fix, nav.lat, nav.lon, nav.h)[:n]
    H = jnp.eye(n, N_STATES)
    if fix.H_vel is not None:
        H = H.at[:, 3:5].set(fix.H_vel[:n])
    if fix.H_err is not None:
        H = H + fix.H_err[:n]
    return Linearized(residual, H, fix.R, _all(n))


def map_height_model(est, h_map, slope, var) -> Linearized:
    """The altitude of a vehicle on the ground, h_map (the map height under the INS position
    plus the sensor height), regressed on the N/E position error (see `update_map_height`)."""
    residual = (h_map - est.nav.h)[None]  # the down offset of the estimate from h_map
    H = _row({0: slope[0], 1: slope[1], 2: 1.0})
    return Linearized(residual, H, jnp.reshape(var, (1,)), _all(1))


def pseudorange_model(est, meas, params) -> Linearized:
    """GPS pseudoranges, tightly coupled (see `update_pseudoranges`)."""
    nav = est.nav
    los = meas.sat_pos - earth.geodetic_to_ecef(nav.lat, nav.lon, nav.h)
    rng = jnp.sqrt(jnp.sum(los**2, axis=-1))
    h_pos = -((los / rng[:, None]) @ earth.dcm_ecef_from_ned(nav.lat, nav.lon))
    n_sat = meas.pseudorange.shape[0]
    H = jnp.concatenate(
        [h_pos, jnp.zeros((n_sat, 12)), jnp.ones((n_sat, 1)), jnp.zeros((n_sat, N_STATES - 16))], axis=1
    )
    residual = rng + est.clock[0] - meas.pseudorange
    return Linearized(residual, H, jnp.full(n_sat, params.pseudorange_sigma**2), meas.visible)


def update_odometer(est, speed, params, enabled):
    """Odometer speed (m/s) as the velocity along body x;
    R = odometer_sigma^2 + (odometer_scale_sigma v^_b,x)^2."""
    return error_update(est, odometer_model(est, speed, params), enabled, params)


def update_nonholonomic(est, params, enabled):
    """Non-holonomic constraints of a land vehicle: zero lateral and vertical body
    velocity, v_b,y = v_b,z = 0, with R = nonholonomic_sigma^2 I."""
    return error_update(est, nonholonomic_model(est, params), enabled, params)


def baro_altitude(est, h_baro):
    """The altitude a barometer reading h_baro says: its lag and estimated errors removed,
    h = (h_baro - lag - bias) / (1 + scale)."""
    return (h_baro - est.baro.lag - est.baro.bias) / (1.0 + est.baro.scale)


def update_baro(est, h_baro, params, enabled):
    """Barometric altitude (m), read through the sensor's first-order lag and error:
    predicted h^ (1 + s^) + lag^ + b^ (`BaroEstimate`, the lag in the sensor's exact discrete
    form), H = [-(1 + s^) on dp_D, tau_dy on dv_D, 1 on the baro error state 17, h^ on the
    scale factor, state 18].

    With `baro_bias_state` the bias and atmospheric errors are state 17, the scale factor
    state 18 (a constant: its error sf h follows the height up and down a hill, which white
    increments of state 17 would not; with them the filter fitted the hills into its tilt and
    its horizontal errors outgrew their sigmas) and R = noise^2; in the paper's 17-state
    form they enter as white noise, R = baro_sigma^2 + (baro_scale_sigma h^)^2 (see
    `filter_params`). With `baro_vertical_only` the update
    corrects the down position and velocity alone (see `error_update`'s gain mask)."""
    return error_update(est, baro_model(est, h_baro, params), enabled, params)


class PositionFix(NamedTuple):
    """A position fix: north/east from (lat, lon) with R [2, 2], or north/east/down from
    (lat, lon, h) with R [3, 3] (`tanjax.tan.TercomFix` serves as a north/east fix)."""

    lat: jax.Array
    lon: jax.Array
    R: jax.Array
    h: jax.Array | None = None
    H_vel: jax.Array | None = None  # [n, 2] sensitivity to the N/E velocity error (s)
    H_err: jax.Array | None = None  # [n, N_STATES] further sensitivity to the error state


def update_position_fix(est, fix, params, enabled):
    """Position fix (e.g. TERCOM), any `fix` with lat, lon, R and, for a 3x3 R, h:
    residual = NED offset of the estimate from the fix, H = [I 0], with H_vel in the N/E
    velocity columns when given (a fix of a position behind the last one)."""
    return error_update(est, position_fix_model(est, fix), enabled, params)


def update_map_height(est, h_map, slope, var, params, enabled):
    """A land vehicle's altitude from the map without a position fix: the true altitude is
    h(p) + sensor height at the true position p = p^ - dp_NE, regressed on the prior as
    h_map + b^T (p - p^) + w (`terrain.height_moments`: b its slope, var the remainder's
    variance plus the map's), so the residual h_map - h^ = dp_D + b^T dp_NE - w."""
    return error_update(est, map_height_model(est, h_map, slope, var), enabled, params)


def update_pseudoranges(est, meas, params, enabled):
    """GPS pseudoranges, tightly coupled: `meas` (a `tanjax.sensors.GpsMeasurement`) has
    pseudorange [S] (m), sat_pos [S, 3] (ECEF at reception, m) and visible [S] (bool);
    invisible satellites are masked rows.

    rho^_i = |r_s,i - r^| + c^_b;  H_i = [-u_i^T C_en, 0, ..., 0, 1 (clock bias), 0].
    R = pseudorange_sigma^2 I (code noise and lumped range error, see `filter_params`).
    """
    return error_update(est, pseudorange_model(est, meas, params), enabled, params)
