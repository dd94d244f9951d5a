"""Test harness for the filter: exact level trajectories and a small closed-loop Monte Carlo.

The truth is level driving at constant speed with a prescribed yaw-rate profile (straight
legs and turns), its errorless IMU solved from the mechanization itself
(`tanjax.scenario.errorless_imu`), so `ins.step` reproduces it to round-off. A track is
the engine's own `engine.epoch_step` (sensor models, compensated strapdown, predict, the
aids) once per filter epoch, plus a test-only aid: a position fix from the truth.
"""

from functools import lru_cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tanjax import earth, engine, ins, sensors, tan
from tanjax import filter as filt
from tanjax.rotations import dcm_from_euler
from tanjax.scenario import errorless_imu

LAT0, LON0, H0 = 0.6, 0.2, 300.0  # rad, rad, m


class Trajectory(NamedTuple):
    nav: ins.NavState  # [T+1] truth
    imu: jax.Array  # [T, 6] errorless f_b | w_ib
    dt: float


def level_trajectory(speed, yaw_rate, dt, yaw0=0.3, roll=0.0, pitch=0.0):
    """Level motion at constant speed along the heading, with yaw rate yaw_rate[k] (rad/s)
    over step k; `roll`, `pitch` tilt the body (then it no longer moves along its x axis)."""
    yaw = yaw0 + jnp.concatenate([jnp.zeros(1), jnp.cumsum(yaw_rate * dt)])
    C = dcm_from_euler(jnp.full_like(yaw, roll), jnp.full_like(yaw, pitch), yaw)
    v = speed * jnp.stack([jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)], axis=-1)

    def _position(p, vv):
        nxt = ins.position_update(p[0], p[1], p[2], vv[0], vv[1], dt)
        return jnp.stack(nxt), p

    last, pos = jax.lax.scan(_position, jnp.array([LAT0, LON0, H0]), (v[:-1], v[1:]))
    pos = jnp.concatenate([pos, last[None]])
    f_b, w_ib = errorless_imu(pos[:, 0], pos[:, 1], pos[:, 2], v, C, dt)
    nav = ins.NavState(pos[:, 0], pos[:, 1], pos[:, 2], v, C)
    return Trajectory(nav, jnp.concatenate([f_b, w_ib], axis=-1), dt)


def turning_profile(n_steps, dt, leg_s=40.0, turn_s=10.0, rate_deg_s=9.0):
    """Yaw rates [n_steps]: straight legs of leg_s, then turns of turn_s at +-rate, alternating."""
    t = jnp.arange(n_steps) * dt
    period = leg_s + turn_s
    phase = t % period
    sign = jnp.where((t // period) % 2 == 0, 1.0, -1.0)
    return jnp.where(phase >= leg_s, sign * jnp.deg2rad(rate_deg_s), 0.0)


class Aids(NamedTuple):
    """Which updates run, every epoch unless noted. These are traced masks (as the
    engine's time windows are), so one compiled program serves every combination."""

    gps: bool = False
    odometer: bool = False
    nonholonomic: bool = False
    baro: bool = False
    fix_every: int = 0  # position fix (N/E/D from the truth + noise) every n epochs; 0: never
    fix_sigma: float = 10.0


class Sensors(NamedTuple):
    imu: sensors.ImuParams
    baro: sensors.BaroParams
    odometer: sensors.OdometerParams
    gps: sensors.GpsParams


class Record(NamedTuple):
    """Per track and epoch: errors (estimate minus truth) and what the filter believes."""

    pos_err: jax.Array  # [K, 3]
    vel_err: jax.Array  # [K, 3]
    att_err: jax.Array  # [K, 3] phi: C^ C^T = exp([phi x])
    accel_bias_err: jax.Array  # [K, 3]
    gyro_bias_err: jax.Array  # [K, 3]
    clock_err: jax.Array  # [K, 2]
    sigma: jax.Array  # [K, 17] sqrt(diag P)
    P_pos_vel: jax.Array  # [K, 6, 6] covariance of (dp, dv)
    P_accel_bias: jax.Array  # [K, 3, 3]
    P_min_eig: jax.Array  # [K] smallest eigenvalue of P (with `spd`, else 0)
    P_asym: jax.Array  # [K] max |P - P^T|


_FIX_STREAM = 1000  # fold_in index of the test-only position fix noise (beyond the engine's streams)
_TERCOM = tan.TercomConfig().params()  # the method's state is carried but never sampled (terrain off)


def _epoch_inputs(traj: Trajectory, aids: Aids, imu_per_epoch):
    """The engine's EpochInputs [K] of a trajectory, with the aids' masks every epoch."""
    n_epochs = traj.imu.shape[0] // imu_per_epoch
    truth = jax.tree.map(lambda a: a[imu_per_epoch::imu_per_epoch], traj.nav)
    every = lambda on: jnp.broadcast_to(on, (n_epochs,))
    return engine.EpochInputs(
        epoch=jnp.arange(n_epochs),
        t=(jnp.arange(n_epochs) + 1) * traj.dt * imu_per_epoch,
        truth=engine.TruthSample(lat=truth.lat, lon=truth.lon, h=truth.h, v_ned=truth.v_ned, C_bn=truth.C_bn),
        imu=traj.imu[: n_epochs * imu_per_epoch].reshape(n_epochs, imu_per_epoch, 6),
        aids=engine.AidMasks(
            odometer=every(aids.odometer),
            baro=every(aids.baro),
            gps=every(aids.gps),
            nonholonomic=every(aids.nonholonomic),
            terrain_sample=every(False),
            terrain_left=jnp.zeros(n_epochs, int),
        ),
    )


def _track(key, traj: Trajectory, params: engine.Params, aids: Aids, shape: engine.EpochShape, spd):
    keys = engine.noise_keys(key)
    k_fix = jax.random.fold_in(key, _FIX_STREAM)
    nav0 = jax.tree.map(lambda a: a[0], traj.nav)
    state = engine.init_track(keys, nav0, params, _TERCOM)
    inputs = _epoch_inputs(traj, aids, shape.imu_per_epoch)

    def _epoch(state, inputs):
        state = engine.epoch_step(state, inputs, keys, params, shape, _TERCOM)  # the engine's own epoch
        tr, e = inputs.truth, inputs.epoch
        dn = aids.fix_sigma * jax.random.normal(jax.random.fold_in(k_fix, e), (3,))
        lat, lon, h = earth.ned_offset_to_geodetic(tr.lat, tr.lon, tr.h, dn)
        fix = filt.PositionFix(lat, lon, aids.fix_sigma**2 * jnp.eye(3), h)
        fix_now = (aids.fix_every > 0) & ((e + 1) % jnp.maximum(aids.fix_every, 1) == 0)
        est, _ = filt.update_position_fix(state.estimate, fix, params.filter, fix_now)
        state = state._replace(estimate=est)
        errors = engine.epoch_record(est, tr)
        ba, bg = sensors.imu_bias(state.sensors.imu)
        P = est.P
        rec = Record(
            pos_err=errors.pos_err,
            vel_err=errors.vel_err,
            att_err=errors.att_err,
            accel_bias_err=est.accel_bias - ba,
            gyro_bias_err=est.gyro_bias - bg,
            clock_err=est.clock - state.sensors.gps.clock,
            sigma=jnp.sqrt(jnp.diagonal(P)),
            P_pos_vel=P[:6, :6],
            P_accel_bias=P[9:12, 9:12],
            P_min_eig=jnp.linalg.eigvalsh(P)[0] if spd else jnp.zeros(()),
            P_asym=jnp.max(jnp.abs(P - P.T)),
        )
        return state, rec

    _, rec = jax.lax.scan(_epoch, state, inputs)
    return rec


def run_tracks(keys, traj, fp, sp: Sensors, aids, imu_per_epoch, spd=False):
    """Record [N, K, ...] of len(keys) tracks, each the engine's `epoch_step` once per epoch
    (vmapped and jitted; one compile per trajectory shape, IMU error terms, imu_per_epoch
    and spd); with `spd` the smallest eigenvalue of P at every epoch too."""
    params = engine.Params(
        imu=sp.imu,
        baro=sp.baro,
        odometer=sp.odometer,
        gps=sp.gps,
        filter=fp,
        terrain=None,
        terrain_height_var=jnp.zeros(()),
        terrain_interp_var=jnp.zeros(()),
        sensor_height_m=jnp.zeros(()),
    )
    shape = engine.EpochShape(
        dt_imu=float(traj.dt), imu_per_epoch=imu_per_epoch, imu_terms=sensors.imu_terms(sp.imu), gps=True, terrain=False
    )
    aids = Aids(*(jnp.asarray(a) for a in aids))
    return _compiled(shape, spd)(keys, traj, params, aids)


@lru_cache
def _compiled(shape, spd):
    track = partial(_track, shape=shape, spd=spd)
    return jax.jit(jax.vmap(track, in_axes=(0, None, None, None)))


def nees(err, P):
    """e^T P^-1 e over the trailing axis of err [..., n] and P [..., n, n] (NumPy)."""
    err, P = np.asarray(err), np.asarray(P)
    return np.sum(err * np.linalg.solve(P, err[..., None])[..., 0], axis=-1)


def nees_pos_vel(rec: Record):
    """NEES [N, K] of the 6 position and velocity errors."""
    return nees(np.concatenate([rec.pos_err, rec.vel_err], axis=-1), rec.P_pos_vel)
