"""Strapdown inertial navigation in NED on WGS-84, for one track.

IMU sample k holds the mean specific force f_b and angular rate w_ib over [t_k, t_k+1].
One step from t_k to t_k+1, with the earth and transport rates, gravity and Coriolis taken
at t_k:

    C_bn(k+1) = exp(-[w_in dt x]) C_bn(k) exp([w_ib dt x]),   w_in = w_ie + w_en
    f_n       = (C_bn(k) + C_bn(k+1)) / 2  f_b
    v(k+1)    = v(k) + (f_n + g_n - (2 w_ie + w_en) x v(k)) dt
    h(k+1)    = h(k) - v_D dt,                          v = (v(k) + v(k+1)) / 2
    lat(k+1)  = lat(k) + v_N dt / (R_M + h),            h = (h(k) + h(k+1)) / 2
    lon(k+1)  = lon(k) + v_E dt / ((R_N + h) cos lat(k)),   R_M, R_N at lat(k)

(trapezoidal position). exp([w_ib dt x]) is Rodrigues with the Taylor series of its
coefficients (`rotations.rotvec_exp_small`), exact to rounding for |w_ib dt| <= 1 rad
(100 rad/s at 100 Hz); the sine and cosine of latitude come from `earth.sin_cos_lat`. On
XLA CPU both vectorise, where float64 sin, cos and tan are scalar calls.

The two-sided attitude update is exact for constant body and navigation rates; the
scenario generator inverts these very equations (`specific_force_from_velocity`,
`body_rate_from_attitude`), so its errorless IMU reproduces the truth by construction.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth
from tanjax.rotations import mat3, matvec3, rodrigues, rotvec_exp_small, rotvec_log


class NavState(NamedTuple):
    """Navigation state: geodetic position (rad, rad, m), NED velocity (m/s), C_bn."""

    lat: jax.Array
    lon: jax.Array
    h: jax.Array
    v_ned: jax.Array
    C_bn: jax.Array


class NavRates(NamedTuple):
    """Earth rate, transport rate and normal gravity in NED at one navigation state."""

    w_ie: jax.Array
    w_en: jax.Array
    g_n: jax.Array


def nav_rates(lat, h, v_ned):
    """Earth rate, transport rate and gravity in NED (evaluated at the start of a step)."""
    return NavRates(earth.earth_rate_ned(lat), earth.transport_rate_ned(lat, h, v_ned), earth.gravity_ned(lat, h))


def _nav_rotation(w_in, dt):
    """exp(-[w_in dt x]) by its second-order series I + K + K^2 / 2, K = [-w_in dt x]
    (Rodrigues with a = 1, b = 1/2): |w_in dt| < 1e-4 rad makes it exact to 1e-13 (the
    third-order term); at 100 Hz it is below 1e-19."""
    return rodrigues(-w_in * dt, 1.0, 0.5)


def attitude_update(C_bn, w_ib, w_in, dt):
    """C_bn(k+1) = exp(-[w_in dt x]) C_bn(k) exp([w_ib dt x]), for |w_ib dt| <= 1 rad."""
    return mat3(_nav_rotation(w_in, dt), mat3(C_bn, rotvec_exp_small(w_ib * dt)))


def body_rate_from_attitude(C_bn, C_bn_next, w_in, dt):
    """Inverse of `attitude_update`: the w_ib that takes C_bn to C_bn_next."""
    c_nav = jnp.swapaxes(_nav_rotation(w_in, dt), -1, -2)
    return rotvec_log(mat3(jnp.swapaxes(C_bn, -1, -2), mat3(c_nav, C_bn_next))) / dt


def _acceleration_terms(v_ned, rates):
    """g_n - (2 w_ie + w_en) x v: everything in dv/dt but the specific force."""
    return rates.g_n - jnp.cross(2.0 * rates.w_ie + rates.w_en, v_ned)


def specific_force_from_velocity(nav, C_bn_next, v_next, dt):
    """Inverse of the velocity update: the f_b that takes nav.v_ned to v_next."""
    rates = nav_rates(nav.lat, nav.h, nav.v_ned)
    f_n = (v_next - nav.v_ned) / dt - _acceleration_terms(nav.v_ned, rates)
    return jnp.linalg.solve(0.5 * (nav.C_bn + C_bn_next), f_n)


def position_update(lat, lon, h, v_ned, v_next, dt):
    """Trapezoidal position update with the radii of curvature at the start of the step."""
    r_m, r_n = earth.radii(lat)
    v_mid = 0.5 * (v_ned + v_next)
    h_next = h - v_mid[..., 2] * dt
    h_mid = 0.5 * (h + h_next)
    lat_next = lat + v_mid[..., 0] * dt / (r_m + h_mid)
    lon_next = lon + v_mid[..., 1] * dt / ((r_n + h_mid) * earth.sin_cos_lat(lat)[1])
    return lat_next, lon_next, h_next


def step(nav: NavState, f_b, w_ib, dt, hold_vertical=False) -> NavState:
    """One strapdown step from t_k to t_k+1 with IMU sample k.

    With `hold_vertical` the down velocity keeps its value at t_k (so a stationary or
    level start keeps its height): the classic damped-vertical test configuration.
    """
    rates = nav_rates(nav.lat, nav.h, nav.v_ned)
    C_next = attitude_update(nav.C_bn, w_ib, rates.w_ie + rates.w_en, dt)
    f_n = matvec3(0.5 * (nav.C_bn + C_next), f_b)
    v_next = nav.v_ned + (f_n + _acceleration_terms(nav.v_ned, rates)) * dt
    if hold_vertical:
        v_next = v_next.at[..., 2].set(nav.v_ned[..., 2])
    lat, lon, h = position_update(nav.lat, nav.lon, nav.h, nav.v_ned, v_next, dt)
    return NavState(lat, lon, h, v_next, C_next)


def coning_sculling(increments, previous):
    """Coning and sculling corrections of one pair of increments [dv (3), dtheta (3)].

    dtheta' = dtheta + dtheta_prev x dtheta / 12
    dv'     = dv + (dtheta_prev x dv + dv_prev x dtheta) / 12
    The rotation compensation dtheta x dv / 2 is not added: `step` already applies it
    through the mean attitude (C_bn(k) + C_bn(k+1)) / 2.
    """
    dv, dth = increments[..., :3], increments[..., 3:]
    dv_p, dth_p = previous[..., :3], previous[..., 3:]
    dth_c = dth + jnp.cross(dth_p, dth) / 12.0
    dv_c = dv + (jnp.cross(dth_p, dv) + jnp.cross(dv_p, dth)) / 12.0
    return jnp.concatenate([dv_c, dth_c], axis=-1)


def strapdown(
    initial: NavState,
    imu,
    dt,
    decimation=1,
    hold_vertical=False,
    increments=False,
    coning=False,
) -> NavState:
    """Integrate an IMU record [T, 6] = [f_b | w_ib] (or [dv | dtheta] with `increments`).

    Returns the NavState at t_0, t_d, t_2d, ... (leading axis T // decimation + 1); T must
    be a multiple of `decimation`. With `coning` (increments only) the coning and sculling
    corrections use the previous sample's increments (zero before the first).

    One flat `lax.scan` over the samples; every `decimation`-th state is written into the
    output by a `lax.cond` on the step index, which stays a real branch under `vmap` (the
    index is never batched). Batched, pass a time-major [T, N, 6] record with
    `in_axes=1`: the scan reads it in place (a batch-first [N, T, 6] costs one transpose).
    """
    n_steps = imu.shape[0]
    if n_steps % decimation:
        raise ValueError(f"{n_steps} IMU samples are not a multiple of decimation {decimation}")
    if coning and not increments:
        raise ValueError("coning/sculling corrections apply to increment inputs")

    def _store(out, nav, index):
        return jax.tree.map(lambda o, x: jax.lax.dynamic_update_index_in_dim(o, x, index, 0), out, nav)

    def _imu_step(carry, xs):
        nav, previous, out = carry
        k, sample = xs
        if coning:
            sample, previous = coning_sculling(sample, previous), sample
        f_b, w_ib = sample[:3], sample[3:]
        if increments:
            f_b, w_ib = f_b / dt, w_ib / dt
        nav = step(nav, f_b, w_ib, dt, hold_vertical)
        done = k + 1
        out = jax.lax.cond(done % decimation == 0, _store, lambda out, *_: out, out, nav, done // decimation)
        return (nav, previous, out), None

    leaves = [jnp.asarray(x) for x in initial]
    dtype = jnp.result_type(imu, *leaves)  # the buffers must hold what `step` returns
    initial = NavState(*(x.astype(dtype) for x in leaves))
    out = jax.tree.map(lambda x: jnp.zeros((n_steps // decimation + 1,) + x.shape, x.dtype).at[0].set(x), initial)
    previous = jnp.zeros_like(imu[0]) if coning else None
    carry = (initial, previous, out)
    (_, _, out), _ = jax.lax.scan(_imu_step, carry, (jnp.arange(n_steps), imu))
    return out
