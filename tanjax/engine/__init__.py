"""The batched Monte Carlo program: nested scans over time, vmap over tracks, chunks, devices.

One track is a pure function of its PRNG key and of the shared world: `init_track` at
t = 0, then `block_step` once per block. Time is four nested `lax.scan` levels, by rate:

    block  (one terrain fix interval; the fix runs once at its end)
      output epoch (an `EpochRecord` of errors and sigmas at its end)
        filter epoch (`epoch_step`: strapdown, predict, each aid, the terrain sample)
          IMU sample (sensor errors, bias compensation, strapdown)

Aiding follows per-epoch `AidMasks` from the config's time windows, never Python control
flow, so every track runs the same program. The modules follow the seams: `_schedule`
(static loop lengths and the truth in the scan layout), `_step` (the per-track kernel and
its named state), `_dispatch` (programs, chunks, devices, processes, progress) and `_run`
(the world, the parameters and the public `run`). docs/architecture.md describes the whole.
"""

from tanjax.engine._bound import BoundRecord, bound_epoch, posterior_bound, terrain_variance
from tanjax.engine._dispatch import (
    Programs,
    Progress,
    TrackOutput,
    assemble,
    chunks,
    programs,
    track_keys,
    tracks_per_device,
)
from tanjax.engine._run import (
    Recorder,
    Results,
    World,
    build_params,
    compile_tracks,
    load_map,
    method_params,
    run,
    simulate_truth,
)
from tanjax.engine._schedule import (
    AidMasks,
    EpochInputs,
    EpochShape,
    Schedule,
    Shared,
    TruthSample,
    fix_times,
    make_schedule,
    output_times,
    shared_inputs,
    stats_window,
)
from tanjax.engine._step import (
    BlockOutput,
    EpochRecord,
    NoiseKeys,
    Params,
    SensorStates,
    TrackState,
    block_step,
    epoch_record,
    epoch_step,
    init_track,
    noise_keys,
)
from tanjax.engine._tan import METHODS, FixRecord, Method, PmfTrack, Sample, SitanTrack, method_of

__all__ = [
    "AidMasks",
    "BlockOutput",
    "BoundRecord",
    "EpochInputs",
    "EpochRecord",
    "EpochShape",
    "FixRecord",
    "METHODS",
    "Method",
    "NoiseKeys",
    "Params",
    "PmfTrack",
    "Programs",
    "Progress",
    "Recorder",
    "Results",
    "Sample",
    "Schedule",
    "SensorStates",
    "Shared",
    "SitanTrack",
    "TrackOutput",
    "TrackState",
    "TruthSample",
    "World",
    "assemble",
    "block_step",
    "bound_epoch",
    "build_params",
    "chunks",
    "compile_tracks",
    "epoch_record",
    "epoch_step",
    "fix_times",
    "init_track",
    "load_map",
    "make_schedule",
    "method_of",
    "noise_keys",
    "output_times",
    "method_params",
    "posterior_bound",
    "programs",
    "run",
    "shared_inputs",
    "simulate_truth",
    "stats_window",
    "terrain_variance",
    "track_keys",
    "tracks_per_device",
]
