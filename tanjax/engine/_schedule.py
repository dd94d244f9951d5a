"""The schedule: static loop lengths from the config's rates, and the truth laid out for the
nested scans (see docs/architecture.md, "Scan levels")."""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tanjax import ins, sensors
from tanjax.config import Config, ConfigError
from tanjax.rotations import dcm_from_euler
from tanjax.scenario import initial_nav


class EpochShape(NamedTuple):
    """What one filter epoch needs statically: the IMU rate and count, the IMU error terms
    the config makes nonzero (`sensors.imu_terms`), and which aids are compiled in at all
    (an aid with no time window is not even traced)."""

    dt_imu: float
    imu_per_epoch: int
    imu_terms: tuple
    gps: bool
    terrain: bool

    @property
    def dt_epoch(self):
        return self.dt_imu * self.imu_per_epoch


class Schedule(NamedTuple):
    """Static rates and loop lengths of one scenario shape."""

    epoch: EpochShape
    epochs_per_output: int
    outputs_per_block: int
    n_blocks: int
    n_outputs: int  # real output epochs (the padded tail is dropped)
    epochs_per_sample: int  # terrain profile spacing in filter epochs


class TruthSample(NamedTuple):
    """The truth at the end of a filter epoch."""

    lat: jax.Array
    lon: jax.Array
    h: jax.Array
    v_ned: jax.Array  # [3]
    C_bn: jax.Array  # [3, 3] attitude, body to NED


class AidMasks(NamedTuple):
    """Which aids run at the end of a filter epoch (bool, from the config's time windows)."""

    odometer: jax.Array
    baro: jax.Array
    gps: jax.Array
    nonholonomic: jax.Array
    terrain_sample: jax.Array  # a terrain profile sample is taken
    terrain_left: jax.Array  # int: the terrain samples after this epoch's until the block's end (its fix)


class EpochInputs(NamedTuple):
    """One filter epoch's inputs, shared by all tracks."""

    epoch: jax.Array  # global filter epoch index (the noise counter)
    t: jax.Array  # time at the end of the epoch (s)
    truth: TruthSample
    imu: jax.Array  # [I, 6] errorless f_b | w_ib over the epoch
    aids: AidMasks


class Shared(NamedTuple):
    """Inputs shared by all tracks (vmapped with in_axes=None), in the nested-scan layout."""

    epochs: EpochInputs  # each leaf [B, O, E, ...]
    fix_enabled: jax.Array  # [B] terrain aiding window at the block end
    nav0: ins.NavState  # truth at t = 0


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
    if config.aiding.tercom and n_outputs < outputs_per_block:
        raise ConfigError(
            f"{src}: scenario.duration_s = {config.scenario.duration_s:g}: shorter than one TERCOM fix interval "
            f"({block_epochs * dt_epoch:g} s: tercom.fix_interval_samples = {config.tercom.fix_interval_samples})"
        )
    epoch = EpochShape(
        dt_imu=dt_imu,
        imu_per_epoch=imu_per_epoch,
        imu_terms=sensors.imu_terms(config.imu.params()),
        gps=bool(config.aiding.gps),
        terrain=bool(config.aiding.tercom),
    )
    return Schedule(
        epoch=epoch,
        epochs_per_output=epochs_per_output,
        outputs_per_block=outputs_per_block,
        n_blocks=math.ceil(n_outputs / outputs_per_block),
        n_outputs=n_outputs,
        epochs_per_sample=epochs_per_sample,
    )


def output_times(schedule: Schedule):
    """Times of the output epochs [K] (s), t = 0 excluded."""
    dt_out = schedule.epoch.dt_epoch * schedule.epochs_per_output
    return dt_out * np.arange(1, schedule.n_outputs + 1)


def fix_times(schedule: Schedule):
    """Times of the terrain fix attempts (block ends) [B] (s)."""
    dt_block = schedule.epoch.dt_epoch * schedule.epochs_per_output * schedule.outputs_per_block
    return dt_block * np.arange(1, schedule.n_blocks + 1)


def stats_window(config: Config, schedule: Schedule):
    """The statistics window: output.stats_window_s, else the TERCOM span, else the run."""
    if config.output.stats_window_s:
        return tuple(config.output.stats_window_s)
    if config.aiding.tercom:
        return (min(w[0] for w in config.aiding.tercom), max(w[1] for w in config.aiding.tercom))
    return (0.0, float(output_times(schedule)[-1]))


def shared_inputs(config: Config, truth, schedule: Schedule) -> Shared:
    """Reshape the truth into the nested-scan layout, padded to whole blocks.

    The padded tail repeats the last truth sample with every aid masked off; its outputs
    are dropped after the run.
    """
    s = schedule
    n_block, n_out, n_epoch, n_imu = s.n_blocks, s.outputs_per_block, s.epochs_per_output, s.epoch.imu_per_epoch
    n_epochs = n_block * n_out * n_epoch
    n_samples = n_epochs * n_imu
    n_real = s.n_outputs * n_epoch * n_imu
    imu = np.concatenate([np.asarray(truth.f_b), np.asarray(truth.w_ib)], axis=-1)
    imu = np.concatenate([imu[:n_real], np.repeat(imu[n_real - 1 : n_real], n_samples - n_real, 0)])
    ends = np.minimum(np.arange(1, n_epochs + 1) * n_imu, n_real)  # truth index at each epoch end
    t = np.arange(1, n_epochs + 1) * s.epoch.dt_epoch
    real = np.arange(1, n_epochs + 1) * n_imu <= n_real
    a = config.aiding
    on_sample = np.arange(1, n_epochs + 1) % s.epochs_per_sample == 0
    t_fix = fix_times(s)
    fix_enabled = _in_windows(t_fix, a.tercom) & (t_fix <= s.n_outputs * s.epochs_per_output * s.epoch.dt_epoch + 1e-9)
    euler = np.asarray(truth.euler)[ends]
    layout = lambda x: jnp.asarray(x).reshape((n_block, n_out, n_epoch) + np.shape(x)[1:])
    epochs = EpochInputs(
        epoch=np.arange(n_epochs),
        t=t,
        truth=TruthSample(
            lat=np.asarray(truth.lat)[ends],
            lon=np.asarray(truth.lon)[ends],
            h=np.asarray(truth.h)[ends],
            v_ned=np.asarray(truth.v_ned)[ends],
            C_bn=np.asarray(dcm_from_euler(euler[:, 0], euler[:, 1], euler[:, 2])),
        ),
        imu=imu.reshape(n_epochs, n_imu, 6),
        aids=AidMasks(
            odometer=_in_windows(t, a.odometer) & real,
            baro=_in_windows(t, a.baro) & real,
            gps=_in_windows(t, a.gps) & real,
            nonholonomic=_in_windows(t, a.nonholonomic) & real,
            terrain_sample=_in_windows(t, a.tercom) & on_sample & real,
            terrain_left=(n_out * n_epoch - 1 - np.arange(n_epochs) % (n_out * n_epoch)) // s.epochs_per_sample,
        ),
    )
    return Shared(
        epochs=jax.tree.map(layout, epochs),
        fix_enabled=jnp.asarray(fix_enabled),
        nav0=initial_nav(truth),
    )
