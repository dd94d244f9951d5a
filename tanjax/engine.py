"""The batched Monte Carlo program: nested scans over time, vmap over tracks, chunks, devices.

One track is a pure function of its PRNG key and of the shared truth: `_init` at t = 0,
then `_block` once per block. Time is four nested `lax.scan` levels, by rate:

    block  (one TERCOM fix interval; the fix runs once at its end)
      output epoch (errors and sigmas are recorded once at its end)
        filter epoch (covariance prediction, odometer / baro / GPS updates, profile sample)
          IMU step (sensor errors, bias compensation, strapdown)

Aiding follows per-epoch masks from the config's time windows, never Python control flow,
so every track runs the same program. Noise is drawn inside the scan from the track's key
(`noise_block`, counter-based), so a track's result does not depend on the batch size, the
chunking or the device count. Tracks run in chunks of `chunk_size` per device; each device
runs the same single-device program on its slice of a one-axis device mesh, one call per
block (`chunks`), so progress is reported as simulated time passes.
"""

import concurrent.futures
import functools
import math
import threading
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tanjax import earth, ins, metrics, sensors, tan
from tanjax import filter as filt
from tanjax.config import Config, ConfigError
from tanjax.rotations import dcm_from_euler, dot3, mat3, rotvec_log
from tanjax.scenario import initial_nav


class Schedule(NamedTuple):
    """Static rates and loop lengths of one scenario shape."""

    dt_imu: float
    imu_per_epoch: int
    epochs_per_output: int
    outputs_per_block: int
    n_blocks: int
    n_outputs: int  # real output epochs (the padded tail is dropped)
    epochs_per_sample: int  # TERCOM profile spacing in filter epochs
    tercom: bool  # any TERCOM window at all (else the correlation is not even built)
    gps: bool  # any GPS window at all (else no pseudoranges are formed)
    imu_terms: tuple  # the IMU error terms the config makes nonzero (`sensors.imu_terms`)

    @property
    def dt_epoch(self):
        return self.dt_imu * self.imu_per_epoch


class Shared(NamedTuple):
    """Inputs shared by all tracks (vmapped with in_axes=None)."""

    imu: jax.Array  # [B, O, E, I, 6] errorless f_b | w_ib
    epoch: jax.Array  # [B, O, E] global filter epoch index
    t_epoch: jax.Array  # [B, O, E] time at the end of each epoch
    truth_lat: jax.Array  # [B, O, E] truth at the end of each epoch
    truth_lon: jax.Array
    truth_h: jax.Array
    truth_v: jax.Array  # [B, O, E, 3]
    masks: jax.Array  # [B, O, E, 5] odometer, baro, gps, nonholonomic, profile sample
    fix_mask: jax.Array  # [B] TERCOM window at the block end
    truth_C_out: jax.Array  # [B, O, 3, 3] truth attitude at output epochs
    nav0: ins.NavState  # truth at t = 0


class Params(NamedTuple):
    """Model parameters (pytrees of arrays), shared by all tracks."""

    imu: sensors.ImuParams
    baro: sensors.BaroParams
    odometer: sensors.OdometerParams
    gps: sensors.GpsParams
    constellation: sensors.Constellation
    filter: filt.FilterParams
    terrain: object  # TerrainMap
    sensor_height_m: jax.Array


class TrackOutput(NamedTuple):
    """One track's decimated record: errors are estimate minus truth."""

    pos_err: jax.Array  # [K, 3] N/E/D (m)
    vel_err: jax.Array  # [K, 3]
    att_err: jax.Array  # [K, 3] rotation vector of C_est C_true^T (rad)
    pos_sigma: jax.Array  # [K, 3]
    vel_sigma: jax.Array
    att_sigma: jax.Array
    fix_accepted: jax.Array  # [B] bool
    fix_err: jax.Array  # [B, 2] TERCOM fix minus truth, N/E (m); NaN where no fix
    fix_checks: jax.Array  # [B, 7] the TERCOM acceptance checks (tan.TercomChecks order)
    fix_nis: jax.Array  # [B] e^T R^-1 e of the fix against its own model (tan.fix_nis); NaN where no fix
    fix_reacquired: jax.Array  # [B] bool: the integrity monitor re-opened the search (tan.monitor)


_N_CHECKS = len(tan.TercomChecks._fields)
_STREAMS = ("init", "imu", "baro", "odometer", "gps", "filter")


def _in_windows(t, windows):
    m = np.zeros(t.shape, bool)
    for t0, t1 in windows:
        m |= (t >= t0) & (t <= t1)
    return m


def make_schedule(config: Config, truth, terrain_map) -> Schedule:
    """Loop lengths from the config's rates, the map spacing and the truth's duration."""
    src = config.source
    dt_imu = float(truth.dt)
    imu_per_epoch = round(1.0 / (config.filter.rate_hz * dt_imu))
    if imu_per_epoch < 1 or abs(imu_per_epoch * dt_imu * config.filter.rate_hz - 1.0) > 1e-9:
        raise ConfigError(
            f"{src}: filter.rate_hz = {config.filter.rate_hz:g}: the IMU rate "
            f"{1 / dt_imu:g} Hz must be a whole multiple of it"
        )
    epochs_per_output = round(config.filter.rate_hz / config.output.rate_hz)
    if epochs_per_output < 1 or abs(epochs_per_output * config.output.rate_hz - config.filter.rate_hz) > 1e-9:
        raise ConfigError(
            f"{src}: output.rate_hz = {config.output.rate_hz:g}: the filter rate "
            f"{config.filter.rate_hz:g} Hz must be a whole multiple of it"
        )
    dt_epoch = dt_imu * imu_per_epoch
    spacing_m = config.tercom.sample_spacing_cells * float(np.min(np.asarray(terrain_map.spacing_m)))
    epochs_per_sample = max(1, round(spacing_m / (config.scenario.speed_mps * dt_epoch)))
    block_epochs = config.tercom.fix_interval_samples * epochs_per_sample
    if block_epochs % epochs_per_output:
        raise ConfigError(
            f"{src}: output.rate_hz = {config.output.rate_hz:g}: a TERCOM fix interval of "
            f"{block_epochs} filter epochs must hold a whole number of output epochs"
        )
    n_outputs = truth.f_b.shape[0] // (imu_per_epoch * epochs_per_output)
    outputs_per_block = block_epochs // epochs_per_output
    return Schedule(
        dt_imu=dt_imu,
        imu_per_epoch=imu_per_epoch,
        epochs_per_output=epochs_per_output,
        outputs_per_block=outputs_per_block,
        n_blocks=math.ceil(n_outputs / outputs_per_block),
        n_outputs=n_outputs,
        epochs_per_sample=epochs_per_sample,
        tercom=bool(config.aiding.tercom),
        gps=bool(config.aiding.gps),
        imu_terms=sensors.imu_terms(config.imu.params()),
    )


def output_times(schedule: Schedule):
    """Times of the output epochs [K] (s), t = 0 excluded."""
    dt_out = schedule.dt_epoch * schedule.epochs_per_output
    return dt_out * np.arange(1, schedule.n_outputs + 1)


def fix_times(schedule: Schedule):
    """Times of the TERCOM fix attempts (block ends) [B] (s)."""
    dt_block = schedule.dt_epoch * schedule.epochs_per_output * schedule.outputs_per_block
    return dt_block * np.arange(1, schedule.n_blocks + 1)


def shared_inputs(config: Config, truth, schedule: Schedule) -> Shared:
    """Reshape the truth into the nested-scan layout, padded to whole blocks.

    The padded tail repeats the last truth sample with every aid masked off; its outputs
    are dropped after the run.
    """
    s = schedule
    B, O, E, I = s.n_blocks, s.outputs_per_block, s.epochs_per_output, s.imu_per_epoch
    n_epochs = B * O * E
    n_imu = n_epochs * I
    n_real = s.n_outputs * E * I
    imu = np.concatenate([np.asarray(truth.f_b), np.asarray(truth.w_ib)], axis=-1)
    imu = np.concatenate([imu[:n_real], np.repeat(imu[n_real - 1 : n_real], n_imu - n_real, 0)])
    ends = np.minimum(np.arange(1, n_epochs + 1) * I, n_real)  # truth index at each epoch end
    t = np.arange(1, n_epochs + 1) * s.dt_epoch
    real = np.arange(1, n_epochs + 1) * I <= n_real
    a = config.aiding
    masks = (
        np.stack(
            [
                _in_windows(t, a.odometer),
                _in_windows(t, a.baro),
                _in_windows(t, a.gps),
                _in_windows(t, a.nonholonomic),
                _in_windows(t, a.tercom) & (np.arange(1, n_epochs + 1) % s.epochs_per_sample == 0),
            ],
            axis=-1,
        )
        & real[:, None]
    )
    t_fix = fix_times(s)
    fix_mask = _in_windows(t_fix, a.tercom) & (t_fix <= s.n_outputs * s.epochs_per_output * s.dt_epoch + 1e-9)
    out_idx = ends[E - 1 :: E]
    euler = np.asarray(truth.euler)[out_idx]
    C_out = np.asarray(dcm_from_euler(euler[:, 0], euler[:, 1], euler[:, 2]))
    shape = lambda x, *tail: jnp.asarray(x).reshape((B, O, E) + tail)
    return Shared(
        imu=jnp.asarray(imu).reshape(B, O, E, I, 6),
        epoch=shape(np.arange(n_epochs)),
        t_epoch=shape(t),
        truth_lat=shape(np.asarray(truth.lat)[ends]),
        truth_lon=shape(np.asarray(truth.lon)[ends]),
        truth_h=shape(np.asarray(truth.h)[ends]),
        truth_v=shape(np.asarray(truth.v_ned)[ends], 3),
        masks=shape(masks, masks.shape[-1]),
        fix_mask=jnp.asarray(fix_mask),
        truth_C_out=jnp.asarray(C_out).reshape(B, O, 3, 3),
        nav0=initial_nav(truth),
    )


class TrackState(NamedTuple):
    """One track between blocks: the filter's estimate, the sensors' error states
    (IMU, baro, odometer, GPS) and the TERCOM profile."""

    est: filt.Estimate
    sensors: tuple
    profile: tan.Profile


class BlockOutput(NamedTuple):
    """One track's record of one block: `TrackOutput`'s fields for its O output epochs and
    its one fix attempt."""

    series: tuple  # pos_err, vel_err, att_err, pos_sigma, vel_sigma, att_sigma, each [O, 3]
    fix_accepted: jax.Array  # bool
    fix_err: jax.Array  # [2]
    fix_checks: jax.Array  # [7]
    fix_nis: jax.Array
    fix_reacquired: jax.Array


def _streams(key):
    return {name: jax.random.fold_in(key, i) for i, name in enumerate(_STREAMS)}


def _init(key, shared: Shared, params: Params, schedule: Schedule, tercom_params) -> TrackState:
    """A track at t = 0: its initial estimate errors and sensor turn-on errors."""
    p = params
    k_imu, k_baro, k_odo, k_gps, k_est = jax.random.split(_streams(key)["init"], 5)
    est = filt.init_estimate(shared.nav0, k_est, p.filter)
    sens = (
        sensors.init_imu_errors(k_imu, p.imu),
        sensors.init_baro(k_baro, p.baro),
        sensors.init_odometer(k_odo, p.odometer),
        sensors.init_gps(k_gps, p.gps, p.constellation.n_satellites),
    )
    return TrackState(est, sens, tan.profile_init(tercom_params))


def _block(state: TrackState, key, b, shared: Shared, params: Params, schedule: Schedule, tercom_params):
    """Block b of one track: its output epochs, then the TERCOM fix at its end.

    Returns (state, BlockOutput). The noise of every stream is indexed by the global epoch
    and IMU sample, so a track's result does not depend on how its run is cut into calls.
    """
    s, p, k = schedule, params, _streams(key)

    def _imu_step(carry, xs):
        nav, imu_err, f_sum, w_sum, accel_bias, gyro_bias = carry
        z, truth_imu = xs
        imu_err, f_meas, w_meas = sensors.corrupt_imu(
            imu_err, p.imu, z, truth_imu[:3], truth_imu[3:], s.dt_imu, s.imu_terms
        )
        f_b, w_ib = f_meas - accel_bias, w_meas - gyro_bias  # compensate with the estimates
        nav = ins.step(nav, f_b, w_ib, s.dt_imu)
        return (nav, imu_err, f_sum + f_b, w_sum + w_ib, accel_bias, gyro_bias), None

    def _epoch_step(carry, xs):
        est, (imu_err, baro, odo, gps), profile = carry
        epoch, t, lat, lon, h, v, masks, truth_imu = xs
        m_odo, m_baro, m_gps, m_nhc, m_sample = (masks[i] for i in range(5))
        # Strapdown over the epoch with the compensated IMU.
        dim = sensors.imu_noise_dim(s.imu_terms)
        z = sensors.noise_block(k["imu"], epoch * s.imu_per_epoch, s.imu_per_epoch, dim)
        zero = jnp.zeros(3)
        (nav, imu_err, f_sum, w_sum, _, _), _ = jax.lax.scan(
            _imu_step, (est.nav, imu_err, zero, zero, est.accel_bias, est.gyro_bias), (z, truth_imu)
        )
        n = s.imu_per_epoch
        est = filt.predict(est._replace(nav=nav), f_sum / n, w_sum / n, s.dt_epoch, p.filter)
        lat_prior, lon_prior = est.nav.lat, est.nav.lon
        # Aiding at the epoch end, each update masked by its time window.
        draw = lambda stream, dim: sensors.noise_block(k[stream], epoch, 1, dim)[0]
        baro, h_baro = sensors.baro_measure(baro, p.baro, draw("baro", sensors.BARO_NOISE_DIM), h, s.dt_epoch)
        est, _ = filt.update_baro(est, h_baro, p.filter, m_baro)
        speed_true = jnp.sqrt(dot3(v, v))
        odo, speed = sensors.odometer_measure(
            odo, p.odometer, draw("odometer", sensors.ODOMETER_NOISE_DIM), speed_true, s.dt_epoch
        )
        est, _ = filt.update_odometer(est, speed, p.filter, m_odo)
        est, _ = filt.update_nonholonomic(est, p.filter, m_nhc)
        if s.gps:
            r_user = earth.geodetic_to_ecef(lat, lon, h)
            z_gps = draw("gps", sensors.gps_noise_dim(p.constellation.n_satellites))
            gps, meas = sensors.gps_measure(gps, p.gps, z_gps, p.constellation, r_user, t, s.dt_epoch)
            est, _ = filt.update_pseudoranges(est, meas, p.filter, m_gps)
        if s.tercom:
            # Keep the stored profile consistent with the corrected INS, then sample the
            # terrain height under the vehicle: the baro reading, its lag and estimated
            # error removed (`filt.baro_altitude`), minus the sensor height.
            profile = tan.profile_shift(profile, est.nav.lat - lat_prior, est.nav.lon - lon_prior)
            ground = filt.baro_altitude(est, h_baro) - p.sensor_height_m
            pushed = tan.profile_push(profile, est.nav.lat, est.nav.lon, ground)
            profile = jax.tree.map(lambda a, b: jnp.where(m_sample, a, b), pushed, profile)
        return TrackState(est, (imu_err, baro, odo, gps), profile), None

    def _output_step(carry, xs):
        epoch_xs, C_true = xs
        carry, _ = jax.lax.scan(_epoch_step, carry, epoch_xs)
        est = carry[0]
        _, _, lat, lon, h, v, _, _ = (a[-1] for a in epoch_xs)
        nav = est.nav
        sigma = jnp.sqrt(jnp.diagonal(est.P))
        out = (
            earth.geodetic_to_ned_offset(lat, lon, h, nav.lat, nav.lon, nav.h),
            nav.v_ned - v,
            rotvec_log(mat3(nav.C_bn, C_true.T)),
            sigma[0:3],
            sigma[3:6],
            sigma[6:9],
        )
        return carry, out

    # Block b of the shared inputs (b may be traced: one compile serves every block).
    at = lambda a: jax.lax.dynamic_index_in_dim(a, b, keepdims=False)
    epoch_xs = tuple(
        at(a)
        for a in (
            shared.epoch,
            shared.t_epoch,
            shared.truth_lat,
            shared.truth_lon,
            shared.truth_h,
            shared.truth_v,
            shared.masks,
            shared.imu,
        )
    )
    fix_mask = at(shared.fix_mask)
    state, out = jax.lax.scan(_output_step, state, (epoch_xs, at(shared.truth_C_out)))
    if not s.tercom:
        no = jnp.zeros((), bool)
        return state, BlockOutput(out, no, jnp.full(2, jnp.nan), jnp.zeros(_N_CHECKS, bool), jnp.nan, no)
    est, sens, profile = state
    lat, lon, h, v = (a[-1, -1] for a in epoch_xs[2:6])
    ne = jnp.array([0, 1, 3, 4])  # position and velocity N/E: the fix's misregistration
    sample_dt = s.epochs_per_sample * s.dt_epoch
    fix = tan.tercom_fix(p.terrain, profile, tercom_params, est.P[:2, :2], est.P[ne][:, ne], sample_dt)
    lat_prior, lon_prior, v_prior = est.nav.lat, est.nav.lon, est.nav.v_ned
    if tercom_params.height_fix:  # N/E/D fix: the vertical channel from the map
        enabled = fix_mask & fix.accepted & fix.height_accepted
        fix3 = filt.PositionFix(fix.lat, fix.lon, fix.R_ned, fix.h + p.sensor_height_m, fix.H_vel)
        est, info = filt.update_position_fix(est, fix3, p.filter, enabled)
    else:
        est, info = filt.update_position_fix(est, fix, p.filter, fix_mask & fix.accepted)
    profile = tan.profile_shift(profile, est.nav.lat - lat_prior, est.nav.lon - lon_prior)
    profile, reopen = tan.monitor(profile, fix, tercom_params, fix_mask)
    est = filt.widen_position(est, jnp.outer(fix.offset, fix.offset), reopen)
    fix_err = earth.geodetic_to_ned_offset(lat, lon, h, fix.lat, fix.lon, h)[:2]
    used = info.accepted & fix_mask & fix.accepted
    nis = tan.fix_nis(fix, fix_err, v_prior[:2] - v[:2])
    checks = jnp.stack(fix.checks) & fix_mask
    record = BlockOutput(
        out, used, jnp.where(used, fix_err, jnp.nan), checks, jnp.where(used, nis, jnp.nan), reopen & fix_mask
    )
    return TrackState(est, sens, profile), record


def assemble(blocks: BlockOutput, schedule: Schedule, axis=0) -> TrackOutput:
    """Host arrays of the blocks, stacked on the axis after the track axis `axis`
    ([..., n, B, O, ...]), as a TrackOutput: the output epochs flattened and the padded
    tail dropped."""

    def flat(a):
        a = a.reshape(a.shape[: axis + 1] + (-1,) + a.shape[axis + 3 :])
        return a[(slice(None),) * (axis + 1) + (slice(schedule.n_outputs),)]

    return TrackOutput(
        *(flat(a) for a in blocks.series),
        blocks.fix_accepted,
        blocks.fix_err,
        blocks.fix_checks,
        blocks.fix_nis,
        blocks.fix_reacquired,
    )


class Results(NamedTuple):
    """A finished run: time series (None when streamed to a file only) and the summary."""

    time_s: np.ndarray  # [K]
    output: TrackOutput | None  # [N, ...] arrays
    fix_time_s: np.ndarray  # [B]
    stats: metrics.TrackStats
    summary: metrics.Summary
    config: Config
    seed: int
    n_tracks: int


def simulate_truth(config: Config, return_map=False):
    """The config's terrain map and the truth trajectory + errorless IMU on it (computed
    once, shared by all tracks)."""
    from tanjax.scenario import ScenarioError, build_truth
    from tanjax.terrain import TerrainError, load_terrain

    try:
        terrain_map = load_terrain(config.terrain, base_dir=config.base_dir)
        truth = build_truth(config.scenario, terrain_map)
    except (ScenarioError, TerrainError) as e:  # name the config file, as config errors do
        raise ConfigError(f"{config.source}: {e}") from None
    return (truth, terrain_map) if return_map else truth


def build_params(config: Config, terrain_map) -> Params:
    """SI model parameters from a validated config."""
    imu = config.imu.params()
    baro = config.baro.params()
    odo = config.odometer.params()
    gps = config.gps.params()
    return Params(
        imu=imu,
        baro=baro,
        odometer=odo,
        gps=gps,
        constellation=config.gps.constellation(),
        filter=filt.filter_params(config.filter, imu, baro, odo, gps),
        terrain=terrain_map,
        sensor_height_m=jnp.asarray(config.scenario.sensor_height_m, dtype=jnp.float64),
    )


def stats_window(config: Config, schedule: Schedule):
    """The statistics window: output.stats_window_s, else the TERCOM span, else the run."""
    if config.output.stats_window_s:
        return tuple(config.output.stats_window_s)
    if config.aiding.tercom:
        return (min(w[0] for w in config.aiding.tercom), max(w[1] for w in config.aiding.tercom))
    return (0.0, float(output_times(schedule)[-1]))


class Programs(NamedTuple):
    """The jitted programs of one scenario shape: `init` (keys, shared, params) -> TrackState
    and `block` (state, keys, b, shared, params) -> (TrackState, BlockOutput), vmapped over
    tracks [n], and with `points` over points [p] first (keys shared, so every point runs
    the same tracks: common random numbers)."""

    init: object
    block: object
    schedule: Schedule
    points: bool

    @property
    def track_axis(self):
        return int(self.points)


@functools.cache
def programs(schedule: Schedule, tercom_params, points=False) -> Programs:
    """Cached on the static pieces, so runs (and sweep points) of the same shape reuse one
    trace and, per device, one compile."""
    init = jax.vmap(partial(_init, schedule=schedule, tercom_params=tercom_params), (0, None, None))
    block = jax.vmap(partial(_block, schedule=schedule, tercom_params=tercom_params), (0, 0, None, None, None))
    if points:
        init = jax.vmap(init, (None, 0, 0))
        block = jax.vmap(block, (0, None, None, 0, 0))
    return Programs(jax.jit(init), jax.jit(block), schedule, points)


def compile_tracks(config: Config, truth, terrain_map):
    """The programs and their inputs for one config: (Programs, Shared, Params)."""
    schedule = make_schedule(config, truth, terrain_map)
    progs = programs(schedule, config.tercom.params())
    return progs, shared_inputs(config, truth, schedule), build_params(config, terrain_map)


def tracks_per_device(chunk_size, n_tracks, n_devices):
    """Tracks per device in each compiled chunk: chunk_size, fewer for a small run, but at
    least 2, because XLA compiles a batch of one differently (a track's last bits would
    then depend on the chunking)."""
    return max(2, min(chunk_size, math.ceil(n_tracks / n_devices)))


def track_keys(seed, start, count):
    """Keys of tracks start .. start+count-1: fold_in(PRNGKey(seed), index)."""
    root = jax.random.PRNGKey(seed)
    return jax.vmap(jax.random.fold_in, (None, 0))(root, jnp.arange(start, start + count))


def chunks(progs: Programs, shared, params, n_tracks, seed, chunk_size, devices=None, progress=None):
    """Run tracks 0 .. n_tracks-1 chunk by chunk; yield (start, count, TrackOutput) with host
    arrays [(p,) count, ...] as each chunk finishes.

    A chunk is split evenly over `devices` (default `jax.devices()`: every device of every
    process once `jax.distributed.initialize()` has run), in the order of a one-axis device
    mesh ("tracks"). Each device runs the same single-device programs on its slice, block
    by block, from a thread of its own: so a track's bits depend on its key alone, not on
    the device count, and the compiles run in parallel. Each process runs its own devices;
    the chunk is then gathered from all of them. `progress(tracks)` is called as blocks
    finish (fractions of a track).
    """
    devices = jax.devices() if devices is None else list(devices)
    mesh = Mesh(np.array(devices), ("tracks",))
    local = [d for d in devices if d.process_index == jax.process_index()]
    per_device = tracks_per_device(chunk_size, n_tracks, len(devices))
    chunk = per_device * len(devices)
    n_blocks = progs.schedule.n_blocks
    inputs = {d: jax.device_put((shared, params), d) for d in local}
    stop = threading.Event()

    def _device(d, keys, real):
        shared_d, params_d = inputs[d]
        keys = jax.device_put(keys, d)
        blocks = []

        def _fetch(out):  # waits for the block's results
            blocks.append(jax.device_get(out))
            if progress is not None:
                progress(real * len(devices) / len(local) / n_blocks)  # this process's share, scaled

        state, previous = progs.init(keys, shared_d, params_d), None
        for b in range(n_blocks):
            if stop.is_set():
                return None
            state, out = progs.block(state, keys, b, shared_d, params_d)  # dispatch b, then fetch b - 1
            if previous is not None:
                _fetch(previous)
            previous = out
        _fetch(previous)
        return jax.tree.map(lambda *a: np.stack(a, progs.track_axis + 1), *blocks)

    slots = [(d, i * per_device) for i, d in enumerate(devices) if d in inputs]  # (device, first track)
    with concurrent.futures.ThreadPoolExecutor(len(local)) as pool:
        for start in range(0, n_tracks, chunk):
            count = min(chunk, n_tracks - start)
            keys = np.asarray(track_keys(seed, start, chunk))  # a full chunk: one compiled shape
            futures = [
                pool.submit(_device, d, keys[i : i + per_device], min(per_device, max(0, count - i))) for d, i in slots
            ]
            try:
                parts = [f.result() for f in futures]
            except BaseException:
                stop.set()
                raise
            out = _gather(parts, local, mesh, progs.track_axis)
            out = jax.tree.map(lambda a: a[(slice(None),) * progs.track_axis + (slice(count),)], out)
            yield start, count, assemble(out, progs.schedule, progs.track_axis)


def _gather(parts, local, mesh, axis):
    """The chunk's per-device host arrays as whole arrays on this host, in mesh order
    (gathered across processes when the mesh spans several)."""
    if len(local) == mesh.devices.size:
        return jax.tree.map(lambda *a: np.concatenate(a, axis), *parts)
    from jax.experimental import multihost_utils

    spec = PartitionSpec(*([None] * axis + ["tracks"]))

    def _global(*shards):
        shape = list(shards[0].shape)
        shape[axis] *= mesh.devices.size
        arrays = [jax.device_put(x, d) for x, d in zip(shards, local)]
        a = jax.make_array_from_single_device_arrays(tuple(shape), NamedSharding(mesh, spec), arrays)
        return np.asarray(multihost_utils.process_allgather(a, tiled=True))

    return jax.tree.map(_global, *parts)


def run(
    config: Config,
    truth=None,
    terrain_map=None,
    n_tracks=None,
    seed=None,
    writer=None,
    keep_output=True,
    progress=False,
    devices=None,
) -> Results:
    """Run a Monte Carlo study: truth once, then chunks of tracks over the devices (`chunks`).

    `writer` (see `tanjax.io.ResultsWriter`) receives each chunk as it finishes, so a run
    to a file never holds all tracks' time series; `keep_output=False` drops them here.
    The progress bar counts tracks, advancing as each block of simulated time finishes.
    """
    n_tracks = config.monte_carlo.n_tracks if n_tracks is None else n_tracks
    seed = config.monte_carlo.seed if seed is None else seed
    if truth is None or terrain_map is None:
        truth, terrain_map = simulate_truth(config, return_map=True)
    progs, shared, params = compile_tracks(config, truth, terrain_map)
    schedule = progs.schedule
    time_s, window = output_times(schedule), stats_window(config, schedule)
    parts, stats = [], []
    with _progress(n_tracks, progress) as bar:
        for start, count, out in chunks(
            progs, shared, params, n_tracks, seed, config.monte_carlo.chunk_size, devices, bar.update
        ):
            st = metrics.track_stats(
                out.pos_err, time_s, window, config.output.divergence_m, config.output.convergence_window_s
            )
            stats.append(st)
            if writer is not None:
                writer.write_chunk(start, out, st)
            if keep_output:
                parts.append(out)
    all_stats = metrics.concatenate(stats)
    output = jax.tree.map(lambda *a: np.concatenate(a), *parts) if keep_output else None
    return Results(
        time_s, output, fix_times(schedule), all_stats, metrics.summarize(all_stats, window), config, seed, n_tracks
    )


class _progress:
    """A thread-safe tqdm bar over tracks (disabled unless asked for)."""

    def __init__(self, total, enabled):
        from tqdm import tqdm

        self._bar = tqdm(
            total=total,
            unit="track",
            disable=not enabled,
            dynamic_ncols=True,
            bar_format="{l_bar}{bar}| {n:.0f}/{total} [{elapsed}<{remaining}]",
        )
        self._lock = threading.Lock()

    def update(self, n):
        with self._lock:
            self._bar.update(n)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self._bar.close()
