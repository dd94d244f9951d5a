"""One track, as pure functions: `init_track` at t = 0, `epoch_step` once per filter epoch,
`block_step` once per block (its output epochs, then the terrain fix at its end).

Everything that flows through the scans is a named pytree (docs/architecture.md, "State
types"). `epoch_step` is the engine's one epoch of navigation, built from one helper per
phase, as dynamax's `_step` calls `_predict` and `_condition_on`:

    _strapdown        IMU errors, bias compensation, strapdown over the epoch's IMU samples
    filt.predict      the covariance over the epoch
    _aid_baro, _aid_odometer, _aid_nonholonomic, _aid_gps    each masked by its time window
    _terrain_sample   the terrain profile sample under the vehicle (TERCOM)
    _pmf_sample       or the point-mass filter's prediction and update with that sample

Noise is drawn inside the step from the track's keys (`sensors.noise_block`, counter-based
on the global epoch and IMU sample), so a track's result depends on its key alone.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth, ins, sensors, tan
from tanjax import filter as filt
from tanjax.engine._schedule import EpochInputs, EpochShape, Schedule, Shared, TruthSample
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
    sensor_height_m: jax.Array


class NoiseKeys(NamedTuple):
    """A track's independent noise streams: fold_in(track key, index of the field)."""

    init: jax.Array
    imu: jax.Array
    baro: jax.Array
    odometer: jax.Array
    gps: jax.Array
    filter: jax.Array


class SensorStates(NamedTuple):
    """The sensors' error states of one track."""

    imu: sensors.ImuState
    baro: sensors.BaroState
    odometer: sensors.OdometerState
    gps: sensors.GpsState


class PmfTrack(NamedTuple):
    """One track's point-mass filter: the grid, and what has accumulated since its last
    sample: the INS's strapdown displacement (rad), the growth of the filter's position
    covariance by its predictions (m^2), the time (s); active once the grid was set up;
    lag: the baro's lag error as the INS's climb predicts it (m)."""

    grid: tan.PmfState
    dlat: jax.Array
    dlon: jax.Array
    q: jax.Array  # [2, 2]
    dt: jax.Array
    active: jax.Array
    lag: jax.Array


class TrackState(NamedTuple):
    """One track between epochs: the filter's estimate, the sensors' error states, the
    terrain profile (TERCOM) and the point-mass filter (None unless tan.method = "pmf")."""

    estimate: filt.Estimate
    sensors: SensorStates
    profile: tan.Profile
    pmf: PmfTrack | None = None


class EpochRecord(NamedTuple):
    """One output epoch of one track: errors (estimate minus truth) and the filter's sigmas."""

    pos_err: jax.Array  # [3] N/E/D (m)
    vel_err: jax.Array  # [3] (m/s)
    att_err: jax.Array  # [3] rotation vector of C_est C_true^T (rad)
    pos_sigma: jax.Array  # [3]
    vel_sigma: jax.Array
    att_sigma: jax.Array


class FixRecord(NamedTuple):
    """One terrain fix attempt of one track."""

    accepted: jax.Array  # bool: used by the filter
    error: jax.Array  # [2] fix minus truth, N/E (m); NaN where no fix was used
    checks: jax.Array  # [7] the TERCOM acceptance checks (tan.TercomChecks order)
    tan: jax.Array  # [6] the PMF posterior before the hand-over (NaN for TERCOM): its mean minus
    # the truth N/E (m), its sigma N/E (m), its N/E correlation, its multimodality (TV distance)


def _no_posterior():
    return jnp.full(6, jnp.nan)


class BlockOutput(NamedTuple):
    """One track's record of one block: its O output epochs and its fix attempt."""

    record: EpochRecord  # each leaf [O, 3]
    fix: FixRecord


N_CHECKS = len(tan.TercomChecks._fields)


def noise_keys(key) -> NoiseKeys:
    return NoiseKeys(*(jax.random.fold_in(key, i) for i in range(len(NoiseKeys._fields))))


def _pmf_start(est: filt.Estimate, pmf_params, grid=None) -> PmfTrack:
    """A point-mass filter set up from the filter's estimate (its position covariance), the
    baro bias posterior of `grid` kept when given; nothing accumulated."""
    bias = {} if grid is None else dict(zip(("bias_mean", "bias_var"), tan.pmf_moments(grid)[3:]))
    start = tan.pmf_init(est.nav.lat, est.nav.lon, est.P[:2, :2], pmf_params, **bias)
    zero = jnp.zeros(())
    return PmfTrack(start, zero, zero, jnp.zeros((2, 2)), zero, jnp.zeros((), bool), zero)


def init_track(keys: NoiseKeys, nav0: ins.NavState, params: Params, tercom_params, pmf_params=None) -> TrackState:
    """A track at t = 0: its initial estimate errors and sensor turn-on errors."""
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
        profile=tan.profile_init(tercom_params),
        pmf=None if pmf_params is None else _pmf_start(estimate, pmf_params),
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


def _ground(est, h_baro, params: Params):
    """The terrain height under the vehicle: the baro reading, its first-order lag removed
    (it reads h - tau dh/dt = h + tau v_D), minus the sensor height."""
    return h_baro - params.baro.delay_tau * est.nav.v_ned[2] - params.sensor_height_m


def _terrain_sample(profile, est, nav_prior, h_baro, inputs: EpochInputs, params: Params):
    """Keep the stored profile consistent with the corrected INS (the epoch's updates moved
    it from `nav_prior`), then push the terrain sample under the vehicle."""
    profile = tan.profile_shift(profile, est.nav.lat - nav_prior.lat, est.nav.lon - nav_prior.lon)
    pushed = tan.profile_push(profile, est.nav.lat, est.nav.lon, _ground(est, h_baro, params))
    return jax.tree.map(lambda a, b: jnp.where(inputs.aids.terrain_sample, a, b), pushed, profile)


def _pmf_sample(pmf: PmfTrack, start, predicted, est, h_baro, inputs: EpochInputs, params: Params, shape, pmf_params):
    """Accumulate the epoch's strapdown displacement (`start` -> `predicted` INS, the aids'
    corrections excluded: the grid holds absolute positions) and the growth of the filter's
    position covariance by its prediction; at a sample epoch, predict the grid with them,
    update it with the terrain sample and regrid (the first sample sets it up from the
    filter instead of predicting). The sample test is shared by all tracks: a real branch.

    The terrain sample removes the baro's lag with the sensor's own discrete lag model
    (`sensors.baro_measure`) run on the INS's strapdown climb over each epoch,
    e <- phi e - tau (1 - phi) dh / dt, phi = exp(-dt / tau), instead of TERCOM's
    first-order tau v_D: at a 1 Hz filter that one leaves about half a sample of along-track
    lag (noiseless, on the small test scenario at 30 m/s: ground - terrain 3.9 m rms, best
    matched 0.5 s late), which the PMF's sharper posterior turns into an along-track bias."""
    tau, dt = params.baro.delay_tau, shape.dt_epoch
    phi = jnp.exp(-dt / jnp.maximum(tau, 1e-9))
    climb = (predicted.nav.h - start.nav.h) / dt  # the strapdown's mean dh/dt over the epoch
    pmf = pmf._replace(
        dlat=pmf.dlat + predicted.nav.lat - start.nav.lat,
        dlon=pmf.dlon + predicted.nav.lon - start.nav.lon,
        q=pmf.q + predicted.P[:2, :2] - start.P[:2, :2],
        dt=pmf.dt + dt,
        lag=phi * pmf.lag - tau * climb * (1.0 - phi),
    )
    ground = h_baro - pmf.lag - params.sensor_height_m

    def _sample(pmf):
        moved = tan.pmf_predict(pmf.grid, pmf.dlat, pmf.dlon, pmf.q, pmf.dt, pmf_params)
        fresh = _pmf_start(est, pmf_params).grid
        grid = jax.tree.map(lambda a, b: jnp.where(pmf.active, a, b), moved, fresh)
        grid = tan.pmf_update(grid, params.terrain, ground, pmf_params)
        grid = tan.pmf_regrid(grid, pmf_params)
        zero = jnp.zeros(())
        return PmfTrack(grid, zero, zero, jnp.zeros((2, 2)), zero, jnp.ones((), bool), pmf.lag)

    return jax.lax.cond(inputs.aids.terrain_sample, _sample, lambda pmf: pmf, pmf)


def epoch_step(
    state: TrackState, inputs: EpochInputs, keys: NoiseKeys, params: Params, shape: EpochShape, pmf_params=None
):
    """One filter epoch of one track: strapdown, predict, then each aid at the epoch end."""
    sens = state.sensors
    est, imu, f_mean, w_mean = _strapdown(state.estimate, sens.imu, inputs, keys.imu, params, shape)
    est = filt.predict(est, f_mean, w_mean, shape.dt_epoch, params.filter)
    predicted = est
    nav_prior = est.nav
    est, baro, h_baro = _aid_baro(est, sens.baro, inputs, keys.baro, params, shape)
    est, odometer = _aid_odometer(est, sens.odometer, inputs, keys.odometer, params, shape)
    est = _aid_nonholonomic(est, inputs, params)
    gps = sens.gps
    if shape.gps:
        est, gps = _aid_gps(est, gps, inputs, keys.gps, params, shape)
    profile, pmf = state.profile, state.pmf
    if shape.terrain and pmf_params is None:
        profile = _terrain_sample(profile, est, nav_prior, h_baro, inputs, params)
    elif shape.terrain:
        pmf = _pmf_sample(pmf, state.estimate, predicted, est, h_baro, inputs, params, shape, pmf_params)
    return TrackState(est, SensorStates(imu=imu, baro=baro, odometer=odometer, gps=gps), profile, pmf)


def epoch_record(est: filt.Estimate, truth: TruthSample, C_true) -> EpochRecord:
    """Errors and sigmas of an estimate against the truth."""
    nav = est.nav
    sigma = jnp.sqrt(jnp.diagonal(est.P))
    return EpochRecord(
        pos_err=earth.geodetic_to_ned_offset(truth.lat, truth.lon, truth.h, nav.lat, nav.lon, nav.h),
        vel_err=nav.v_ned - truth.v_ned,
        att_err=rotvec_log(mat3(nav.C_bn, C_true.T)),
        pos_sigma=sigma[0:3],
        vel_sigma=sigma[3:6],
        att_sigma=sigma[6:9],
    )


def _terrain_fix(state: TrackState, truth: TruthSample, enabled, params: Params, tercom_params):
    """The TERCOM fix at a block end, masked by the terrain-aiding window. -> (state, FixRecord)."""
    est = state.estimate
    fix = tan.tercom_fix(params.terrain, state.profile, tercom_params, est.P[:2, :2])
    nav_prior = est.nav
    if tercom_params.height_fix:  # N/E/D fix: the vertical channel from the map
        fix3 = filt.PositionFix(fix.lat, fix.lon, fix.R_ned, fix.h + params.sensor_height_m)
        est, info = filt.update_position_fix(est, fix3, params.filter, enabled & fix.accepted & fix.height_accepted)
    else:
        est, info = filt.update_position_fix(est, fix, params.filter, enabled & fix.accepted)
    profile = tan.profile_shift(state.profile, est.nav.lat - nav_prior.lat, est.nav.lon - nav_prior.lon)
    error = earth.geodetic_to_ned_offset(truth.lat, truth.lon, truth.h, fix.lat, fix.lon, truth.h)[:2]
    used = info.accepted & enabled & fix.accepted
    record = FixRecord(
        accepted=used,
        error=jnp.where(used, error, jnp.nan),
        checks=jnp.stack(fix.checks) & enabled,
        tan=_no_posterior(),
    )
    return state._replace(estimate=est, profile=profile), record


def _pmf_fix(state: TrackState, truth: TruthSample, enabled, params: Params, pmf_params):
    """The point-mass filter's information gain as a N/E fix at a block end, masked by the
    terrain-aiding window; once the filter takes it, the grid restarts from the filter's
    posterior (so no information is handed twice), keeping the baro bias. The FixRecord's
    checks in TERCOM's slots: full = set up, unique = unimodal, conditioned = positive
    definite gain, in_gate = taken by the filter's gate; the rest True. -> (state, FixRecord)."""
    est, pmf = state.estimate, state.pmf
    fix = tan.pmf_fix(pmf.grid, est.nav.lat, est.nav.lon, pmf_params)
    offered = enabled & pmf.active & fix.accepted
    est, info = filt.update_position_fix(est, fix, params.filter, offered)
    used = info.accepted & offered
    restart = _pmf_start(est, pmf_params, pmf.grid)._replace(active=jnp.ones((), bool), lag=pmf.lag)
    pmf = jax.tree.map(lambda a, b: jnp.where(used, a, b), restart, pmf)
    error = earth.geodetic_to_ned_offset(truth.lat, truth.lon, truth.h, fix.lat, fix.lon, truth.h)[:2]
    yes = jnp.ones((), bool)
    checks = jnp.stack([state.pmf.active, yes, yes, fix.unimodal, yes, fix.gain_pd, used]) & enabled
    ins_err = earth.geodetic_to_ned_offset(
        truth.lat, truth.lon, truth.h, state.estimate.nav.lat, state.estimate.nav.lon, truth.h
    )
    sigma = jnp.sqrt(jnp.diagonal(fix.cov))
    posterior = jnp.concatenate(
        [fix.mean + ins_err[:2], sigma, (fix.cov[0, 1] / (sigma[0] * sigma[1]))[None], fix.tv[None]]
    )
    posterior = jnp.where(enabled & state.pmf.active, posterior, jnp.nan)
    record = FixRecord(used, jnp.where(used, error, jnp.nan), checks, posterior)
    return state._replace(estimate=est, pmf=pmf), record


def block_step(
    state: TrackState,
    keys: NoiseKeys,
    b,
    shared: Shared,
    params: Params,
    schedule: Schedule,
    tercom_params,
    pmf_params=None,
):
    """Block b of one track: its output epochs, then the terrain fix at its end.

    b may be traced: one compile serves every block. -> (state, BlockOutput).
    """
    at = lambda a: jax.lax.dynamic_index_in_dim(a, b, keepdims=False)
    epochs = jax.tree.map(at, shared.epochs)  # each leaf [O, E, ...]
    step = lambda s, inputs: (epoch_step(s, inputs, keys, params, schedule.epoch, pmf_params), None)

    def _output(s, xs):
        inputs, C_true = xs
        s, _ = jax.lax.scan(step, s, inputs)
        last = jax.tree.map(lambda a: a[-1], inputs.truth)
        return s, epoch_record(s.estimate, last, C_true)

    state, record = jax.lax.scan(_output, state, (epochs, at(shared.truth_C_out)))
    if not schedule.epoch.terrain:
        none = FixRecord(
            accepted=jnp.zeros((), bool),
            error=jnp.full(2, jnp.nan),
            checks=jnp.zeros(N_CHECKS, bool),
            tan=_no_posterior(),
        )
        return state, BlockOutput(record, none)
    truth = jax.tree.map(lambda a: a[-1, -1], epochs.truth)
    if pmf_params is None:
        state, fix = _terrain_fix(state, truth, at(shared.fix_enabled), params, tercom_params)
    else:
        state, fix = _pmf_fix(state, truth, at(shared.fix_enabled), params, pmf_params)
    return state, BlockOutput(record, fix)
