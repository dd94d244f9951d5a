"""Dispatch: the jitted programs of one scenario shape, and tracks run chunk by chunk,
each chunk split over the devices (one thread per device) and gathered across processes.

Every device runs the same single-device program on its slice of a one-axis device mesh
("tracks"), one call per block, so a track's bits depend on its key alone, not on the
chunking, the device count or the process count (docs/architecture.md, "Dispatch").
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

from tanjax.engine._schedule import Schedule
from tanjax.engine._step import BlockOutput, EpochRecord, block_step, init_track, noise_keys


class TrackOutput(NamedTuple):
    """The host record of a run's tracks [N, ...]: errors are estimate minus truth."""

    pos_err: np.ndarray  # [N, K, 3] N/E/D (m)
    vel_err: np.ndarray  # [N, K, 3]
    att_err: np.ndarray  # [N, K, 3] rotation vector of C_est C_true^T (rad)
    pos_sigma: np.ndarray  # [N, K, 3]
    vel_sigma: np.ndarray
    att_sigma: np.ndarray
    fix_accepted: np.ndarray  # [N, B] bool
    fix_err: np.ndarray  # [N, B, 2] fix minus truth, N/E (m); NaN where no fix
    fix_checks: np.ndarray  # [N, B, 7] the TERCOM acceptance checks (tan.TercomChecks order)
    fix_nis: np.ndarray  # [N, B] e^T R^-1 e of a used fix against its own model; NaN otherwise
    fix_reacquired: np.ndarray  # [N, B] bool: the integrity monitor re-opened the search
    tan_posterior: np.ndarray  # [N, B, 6] the PMF's posterior at each fix attempt (FixRecord.tan); NaN for TERCOM


def assemble(blocks: BlockOutput, schedule: Schedule, axis=0) -> TrackOutput:
    """Host arrays of the blocks, stacked on the axis after the track axis `axis`
    ([..., n, B, O, ...]), as a TrackOutput: the output epochs flattened and the padded
    tail dropped."""

    def flat(a):
        a = a.reshape(a.shape[: axis + 1] + (-1,) + a.shape[axis + 3 :])
        return a[(slice(None),) * (axis + 1) + (slice(schedule.n_outputs),)]

    record = EpochRecord(*(flat(a) for a in blocks.record))
    fix = blocks.fix
    return TrackOutput(
        **record._asdict(),
        fix_accepted=fix.accepted,
        fix_err=fix.error,
        fix_checks=fix.checks,
        fix_nis=fix.nis,
        fix_reacquired=fix.reacquired,
        tan_posterior=fix.tan,
    )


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


def _init(key, shared, params, method):
    return init_track(noise_keys(key), shared.nav0, params, method)


def _block(state, key, b, shared, params, schedule, method, batch_axes):
    return block_step(state, noise_keys(key), b, shared, params, schedule, method, batch_axes)


def programs(schedule: Schedule, method, points=False) -> Programs:
    """Cached on the static pieces (the schedule and the terrain-aiding method's static
    parameters, `method_params`), however they are passed, so runs (and sweep points) of the
    same shape reuse one trace and, per device, one compile."""
    return _programs(schedule, method, points)


@functools.cache
def _programs(schedule, method, points) -> Programs:
    axes = ("points", "tracks") if points else ("tracks",)
    init = jax.vmap(partial(_init, method=method), (0, None, None))
    block = partial(_block, schedule=schedule, method=method, batch_axes=axes)
    block = jax.vmap(block, (0, 0, None, None, None), axis_name="tracks")
    if points:
        init = jax.vmap(init, (None, 0, 0))
        block = jax.vmap(block, (0, None, None, 0, 0), axis_name="points")
    return Programs(jax.jit(init), jax.jit(block), schedule, points)


def tracks_per_device(chunk_size, n_tracks, n_devices):
    """Tracks per device in each compiled chunk: chunk_size, fewer for a small run, but at
    least 2, because XLA compiles a batch of one differently (a track's last bits would
    then depend on the chunking)."""
    return max(2, min(chunk_size, math.ceil(n_tracks / n_devices)))


def track_keys(seed, start, count):
    """Keys of tracks start .. start+count-1: fold_in(PRNGKey(seed), index)."""
    root = jax.random.PRNGKey(seed)
    return jax.vmap(jax.random.fold_in, (None, 0))(root, jnp.arange(start, start + count))


def chunks(progs: Programs, shared, params, n_tracks, seed, chunk_size, devices=None, progress=None, first_track=0):
    """Run tracks first_track .. n_tracks-1 chunk by chunk; yield (start, count, TrackOutput)
    with host arrays [(p,) count, ...] as each chunk finishes.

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
        for start in range(first_track, n_tracks, chunk):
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
            real = (slice(None),) * progs.track_axis + (slice(count),)
            out = jax.tree.map(lambda a, real=real: a[real], out)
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


class Progress:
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
