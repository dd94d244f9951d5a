"""One track, as pure functions: `init_track` at t = 0, `epoch_step` once per filter epoch,
`block_step` once per block (its output epochs, then the terrain fix at its end).

Everything that flows through the scans is a named pytree (docs/architecture.md, "State
types"). `epoch_step` is the engine's one epoch of navigation, built from one helper per
phase, as dynamax's `_step` calls `_predict` and `_condition_on`:

    _strapdown        IMU errors, bias compensation, strapdown over the epoch's IMU samples
    filt.predict      the covariance over the epoch
    _aid_baro, _aid_odometer, _aid_nonholonomic, _aid_gps    each masked by its time window
    the terrain-aiding method's sample (engine/_tan.py: TERCOM, point-mass filter, SITAN)

Noise is drawn inside the step from the track's keys (`sensors.noise_block`, counter-based
on the global epoch and IMU sample), so a track's result depends on its key alone.
"""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth, ins, sensors, terrain
from tanjax import filter as filt
from tanjax.engine._schedule import EpochInputs, EpochShape, Schedule, Shared, TruthSample
from tanjax.engine._tan import FixRecord, Sample, method_of, no_fix
from tanjax.rotations import dot3, mat3, rotvec_log
from tanjax.terrain import TerrainMap


class Params(NamedTuple):
    """Model parameters (pytrees of arrays), shared by all tracks."""

    imu: sensors.ImuParams
    baro: sensors.BaroParams
    odometer: sensors.OdometerParams
    gps: sensors.GpsParams
    filter: filt.FilterParams
    terrain: TerrainMap | None  # None where no terrain aiding is compiled in
    terrain_height_var: jax.Array  # () m^2, the variance of the map's heights (0 without a map)
    terrain_interp_var: jax.Array  # () m^2, the map's bilinear against bicubic surface (interpolation_var)
    sensor_height_m: jax.Array


class NoiseKeys(NamedTuple):
    """A track's independent noise streams: fold_in(track key, index of the field)."""

    init: jax.Array
    imu: jax.Array
    baro: jax.Array
    odometer: jax.Array
    gps: jax.Array
    filter: jax.Array
    map: jax.Array  # the track's draw of a map error drawn per track


class SensorStates(NamedTuple):
    """The sensors' error states of one track."""

    imu: sensors.ImuState
    baro: sensors.BaroState
    odometer: sensors.OdometerState
    gps: sensors.GpsState


class TrackState(NamedTuple):
    """One track between epochs: the filter's estimate, the sensors' error states and the
    terrain-aiding method's state (a TERCOM profile, a point-mass grid or SITAN's bank)."""

    estimate: filt.Estimate
    sensors: SensorStates
    tan: object


class EpochRecord(NamedTuple):
    """One output epoch of one track: errors (estimate minus truth) and the filter's sigmas."""

    pos_err: jax.Array  # [3] N/E/D (m)
    vel_err: jax.Array  # [3] (m/s)
    att_err: jax.Array  # [3] rotation vector of C_est C_true^T (rad)
    pos_sigma: jax.Array  # [3]
    vel_sigma: jax.Array
    att_sigma: jax.Array


class BlockOutput(NamedTuple):
    """One track's record of one block: its O output epochs and its fix attempt."""

    record: EpochRecord  # each leaf [O, 3]
    fix: FixRecord


def noise_keys(key) -> NoiseKeys:
    return NoiseKeys(*(jax.random.fold_in(key, i) for i in range(len(NoiseKeys._fields))))


def track_params(params: Params, keys: NoiseKeys) -> Params:
    """The parameters of one track: its own navigation map where the map error is drawn per
    track (`terrain.with_error_shift`), else the run's."""
    return params._replace(terrain=terrain.with_error_shift(params.terrain, keys.map))


def init_track(keys: NoiseKeys, nav0: ins.NavState, params: Params, method) -> TrackState:
    """A track at t = 0: its initial estimate errors, sensor turn-on errors and the state of
    the terrain-aiding method whose static parameters are `method`."""
    params = track_params(params, keys)
    k_imu, k_baro, k_odometer, k_gps, k_estimate = jax.random.split(keys.init, 5)
    estimate = filt.init_estimate(k_estimate, nav0, params.filter)
    return TrackState(
        estimate=estimate,
        sensors=SensorStates(
            imu=sensors.init_imu(k_imu, params.imu),
            baro=sensors.init_baro(k_baro, params.baro),
            odometer=sensors.init_odometer(k_odometer, params.odometer),
            gps=sensors.init_gps(k_gps, params.gps),
        ),
        tan=method_of(method).init(method, estimate),
    )


class _Strapdown(NamedTuple):
    """The IMU-rate loop state: the INS, the IMU errors, the sums of the compensated IMU
    over the epoch (for the filter's mean f_b and w_ib) and the bias estimates."""

    nav: ins.NavState
    imu: sensors.ImuState
    f_sum: jax.Array
    w_sum: jax.Array
    accel_bias: jax.Array
    gyro_bias: jax.Array


def _strapdown(est: filt.Estimate, imu: sensors.ImuState, inputs: EpochInputs, key, params: Params, shape):
    """The IMU samples of the epoch: sensor errors, compensation with the estimated biases,
    strapdown. -> (Estimate with the new INS, ImuState, mean f_b, mean w_ib)."""
    dim = sensors.imu_noise_dim(shape.imu_terms)
    z = sensors.noise_block(key, inputs.epoch * shape.imu_per_epoch, shape.imu_per_epoch, dim)

    def _sample(carry: _Strapdown, xs):
        z_k, truth_imu = xs
        imu, meas = sensors.imu_measure(
            carry.imu, params.imu, z_k, truth_imu[:3], truth_imu[3:], shape.dt_imu, shape.imu_terms
        )
        f_b, w_ib = meas.f_b - carry.accel_bias, meas.w_ib - carry.gyro_bias
        nav = ins.step(carry.nav, f_b, w_ib, shape.dt_imu)
        return carry._replace(nav=nav, imu=imu, f_sum=carry.f_sum + f_b, w_sum=carry.w_sum + w_ib), None

    zero = jnp.zeros(3)
    start = _Strapdown(est.nav, imu, zero, zero, est.accel_bias, est.gyro_bias)
    end, _ = jax.lax.scan(_sample, start, (z, inputs.imu))
    n = shape.imu_per_epoch
    return est._replace(nav=end.nav), end.imu, end.f_sum / n, end.w_sum / n


def _draw(key, inputs: EpochInputs, dim):
    """The epoch's standard normals [dim] of one aid's stream."""
    return sensors.noise_block(key, inputs.epoch, 1, dim)[0]


def _aid_baro(est, baro, inputs: EpochInputs, key, params: Params, shape):
    """Barometric height update. -> (est, baro state, h_baro)."""
    z = _draw(key, inputs, sensors.BARO_NOISE_DIM)
    baro, h_baro = sensors.baro_measure(baro, params.baro, z, inputs.truth.h, shape.dt_epoch)
    est, _ = filt.update_baro(est, h_baro, params.filter, inputs.aids.baro)
    return est, baro, h_baro


def _aid_odometer(est, odometer, inputs: EpochInputs, key, params: Params, shape):
    """Odometer speed update. -> (est, odometer state)."""
    v = inputs.truth.v_ned
    z = _draw(key, inputs, sensors.ODOMETER_NOISE_DIM)
    odometer, speed = sensors.odometer_measure(odometer, params.odometer, z, jnp.sqrt(dot3(v, v)), shape.dt_epoch)
    est, _ = filt.update_odometer(est, speed, params.filter, inputs.aids.odometer)
    return est, odometer


def _aid_nonholonomic(est, inputs: EpochInputs, params: Params):
    """Zero lateral and vertical body velocity (pseudo-measurement)."""
    est, _ = filt.update_nonholonomic(est, params.filter, inputs.aids.nonholonomic)
    return est


def _aid_gps(est, gps, inputs: EpochInputs, key, params: Params, shape):
    """Tightly coupled pseudorange update. -> (est, GPS state)."""
    truth = inputs.truth
    r_user = earth.geodetic_to_ecef(truth.lat, truth.lon, truth.h)
    z = _draw(key, inputs, sensors.gps_noise_dim(params.gps.constellation.n_satellites))
    gps, meas = sensors.gps_measure(gps, params.gps, z, r_user, inputs.t, shape.dt_epoch)
    est, _ = filt.update_pseudoranges(est, meas, params.filter, inputs.aids.gps)
    return est, gps


def epoch_step(state: TrackState, inputs: EpochInputs, keys: NoiseKeys, params: Params, shape: EpochShape, method):
    """One filter epoch of one track: strapdown, predict, then each aid at the epoch end,
    the terrain-aiding method (`method`, its static parameters) last."""
    sens = state.sensors
    est, imu, f_mean, w_mean = _strapdown(state.estimate, sens.imu, inputs, keys.imu, params, shape)
    predicted = filt.predict(est, f_mean, w_mean, shape.dt_epoch, params.filter)
    est, baro, h_baro = _aid_baro(predicted, sens.baro, inputs, keys.baro, params, shape)
    est, odometer = _aid_odometer(est, sens.odometer, inputs, keys.odometer, params, shape)
    est = _aid_nonholonomic(est, inputs, params)
    gps = sens.gps
    if shape.gps:
        est, gps = _aid_gps(est, gps, inputs, keys.gps, params, shape)
    tan_state = state.tan
    if shape.terrain:
        sample = Sample(
            start=state.estimate,
            predicted=predicted,
            estimate=est,
            ground=filt.baro_altitude(est, h_baro) - params.sensor_height_m,
            reading=h_baro - est.baro.lag,
            on=inputs.aids.terrain_sample,
            left=inputs.aids.terrain_left,
            dt=shape.dt_epoch,
        )
        tan_state, est = method_of(method).sample(method, tan_state, sample, params)
    return TrackState(est, SensorStates(imu=imu, baro=baro, odometer=odometer, gps=gps), tan_state)


def epoch_record(est: filt.Estimate, truth: TruthSample) -> EpochRecord:
    """Errors and sigmas of an estimate against the truth."""
    nav = est.nav
    sigma = jnp.sqrt(jnp.diagonal(est.P))
    return EpochRecord(
        pos_err=earth.geodetic_to_ned_offset(truth.lat, truth.lon, truth.h, nav.lat, nav.lon, nav.h),
        vel_err=nav.v_ned - truth.v_ned,
        att_err=rotvec_log(mat3(nav.C_bn, truth.C_bn.T)),
        pos_sigma=sigma[0:3],
        vel_sigma=sigma[3:6],
        att_sigma=sigma[6:9],
    )


def _all_tracks(flag, axes):
    """Whether `flag` holds for every track along the vmapped `axes` (none: this one)."""
    return jax.lax.pmin(flag.astype(jnp.int32), axes) > 0 if axes else flag


def block_step(
    state: TrackState, keys: NoiseKeys, b, shared: Shared, params: Params, schedule: Schedule, method, batch_axes=()
):
    """Block b of one track: its output epochs, then the terrain fix at its end.

    b may be traced: one compile serves every block. batch_axes: the names of the vmapped
    axes this track runs in (the terrain fix may branch once for all of them).
    -> (state, BlockOutput).
    """
    params = track_params(params, keys)
    at = lambda a: jax.lax.dynamic_index_in_dim(a, b, keepdims=False)
    epochs = jax.tree.map(at, shared.epochs)  # each leaf [O, E, ...]
    step = lambda s, inputs: (epoch_step(s, inputs, keys, params, schedule.epoch, method), None)

    def _output(s, inputs):
        s, _ = jax.lax.scan(step, s, inputs)
        return s, epoch_record(s.estimate, jax.tree.map(lambda a: a[-1], inputs.truth))

    state, record = jax.lax.scan(_output, state, epochs)
    if not schedule.epoch.terrain:
        return state, BlockOutput(record, no_fix())
    truth = jax.tree.map(lambda a: a[-1, -1], epochs.truth)
    enabled = at(shared.fix_enabled)
    sample_dt = schedule.epochs_per_sample * schedule.epoch.dt_epoch
    tan_state, est, fix = method_of(method).fix(
        method, state.tan, state.estimate, truth, enabled, params, sample_dt, partial(_all_tracks, axes=batch_axes)
    )
    return state._replace(estimate=est, tan=tan_state), BlockOutput(record, fix)
