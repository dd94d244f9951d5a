"""The public run: the world once (map and truth), the programs, chunks of tracks, and the
per-chunk statistics and results (`Recorder`, shared with the sweep)."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tanjax import _cache, metrics, terrain
from tanjax import filter as filt
from tanjax.config import Config, ConfigError
from tanjax.engine._bound import BoundRecord, posterior_bound
from tanjax.engine._dispatch import Programs, Progress, TrackOutput, chunks, programs
from tanjax.engine._schedule import (
    Schedule,
    Shared,
    fix_times,
    make_schedule,
    output_times,
    shared_inputs,
    stats_window,
)
from tanjax.engine._step import Params


class World(NamedTuple):
    """What every track of a run shares: the truth trajectory (+ errorless IMU), the
    navigator's map and the ground the truth drives on (the same map when it is perfect)."""

    truth: object  # scenario.Truth
    terrain_map: object  # terrain.TerrainMap: the navigation map (TERCOM, the bound's R)
    ground: object  # terrain.TerrainMap: the true ground (the truth, the bound's H)


class Results(NamedTuple):
    """A finished run: time series (None when streamed to a file only) and the summary."""

    time_s: np.ndarray  # [K]
    output: TrackOutput | None  # [N, ...] arrays
    fix_time_s: np.ndarray  # [B]
    stats: metrics.TrackStats
    summary: metrics.Summary
    bound: BoundRecord  # the PCRB at the output epochs
    config: Config
    seed: int
    n_tracks: int


def load_map(config: Config):
    """The config's terrain map; its errors name the config file, as config errors do."""
    from tanjax.terrain import TerrainError, load_terrain

    try:
        return load_terrain(config.terrain, base_dir=config.base_dir)
    except TerrainError as e:
        raise ConfigError(f"{config.source}: {e}") from None


def simulate_truth(config: Config, ground=None) -> World:
    """The config's ground (loaded unless given), the truth trajectory + errorless IMU on it
    and the navigation map, the ground plus the map error (`terrain.navigation_map`); all
    computed once, shared by all tracks."""
    from tanjax.scenario import ScenarioError, build_truth
    from tanjax.terrain import TerrainError, navigation_map

    _cache.configure(config.monte_carlo.compile_cache)
    ground = load_map(config) if ground is None else ground
    try:
        truth = build_truth(config.scenario, ground)
        terrain_map = navigation_map(ground, config.terrain)
    except (ScenarioError, TerrainError) as e:
        raise ConfigError(f"{config.source}: {e}") from None
    return World(truth=truth, terrain_map=terrain_map, ground=ground)


def build_params(config: Config, terrain_map, ground=None) -> Params:
    """SI model parameters from a validated config; `ground` (default: the map) is the
    surface the truth drives on, whose bilinear-against-bicubic variance the methods take."""
    imu = config.imu.params()
    baro = config.baro.params()
    odometer = config.odometer.params()
    gps = config.gps.params()
    return Params(
        imu=imu,
        baro=baro,
        odometer=odometer,
        gps=gps,
        filter=filt.filter_params(config.filter, imu, baro, odometer, gps),
        terrain=terrain_map,
        # once per run, not per sample (the point-mass filter's scale-factor term): a leaf,
        # not a static, so programs shared across maps (sweeps) take each map's own
        terrain_height_var=jnp.asarray(
            0.0 if terrain_map is None else float(np.nanvar(np.asarray(terrain_map.heights))), dtype=jnp.float64
        ),
        terrain_interp_var=jnp.asarray(
            0.0
            if terrain_map is None
            else terrain.interpolation_var((terrain_map if ground is None else ground).heights),
            dtype=jnp.float64,
        ),
        sensor_height_m=jnp.asarray(config.scenario.sensor_height_m, dtype=jnp.float64),
    )


def method_params(config: Config):
    """The static parameters of the config's terrain-aiding method (`[tan] method`): they
    select its functions (engine/_tan.py) and its compiled program. Every method takes the
    terrain's map error model (`[terrain] map_error_*`) into its noise."""
    baro, map_error = config.baro.params(), config.terrain.map_error_model()
    return {
        "tercom": lambda: config.tercom.params(map_error),
        "pmf": lambda: config.pmf.params(baro, map_error, config.scenario.speed_mps),
        "sitan": lambda: config.sitan.params(map_error),
    }[config.tan.method]()


def compile_tracks(config: Config, world: World) -> tuple[Programs, Shared, Params]:
    """The programs and their inputs for one config: (Programs, Shared, Params)."""
    schedule = make_schedule(config, world.truth, world.terrain_map)
    progs = programs(schedule, method_params(config))
    return progs, shared_inputs(config, world.truth, schedule), build_params(config, world.terrain_map, world.ground)


class Recorder:
    """One run's chunks as they arrive: per-chunk track statistics, the results writer (if
    any, see `tanjax.io.ResultsWriter`) and, with `keep_output`, the time series; then the
    `Results`, with the run's bound. A writer resuming a part file gives back its completed
    tracks' errors (their statistics are recomputed), and the run continues after them
    (`first_track`)."""

    def __init__(
        self, config: Config, schedule: Schedule, bound: BoundRecord, n_tracks, seed, writer=None, keep_output=True
    ):
        self.config, self.bound, self.n_tracks, self.seed = config, bound, n_tracks, seed
        self.time_s, self.fix_time_s = output_times(schedule), fix_times(schedule)
        self.window = stats_window(config, schedule)
        self.writer, self.keep_output = writer, keep_output
        self.first_track = 0 if writer is None else writer.tracks_done  # > 0 when resuming a part file
        if self.first_track and keep_output:
            raise ValueError("a resumed run cannot keep the output of the tracks it does not run")
        self._parts = []
        self._stats = [self._reduce(pos_err) for pos_err in writer.stored_pos_err()] if self.first_track else []

    def _reduce(self, pos_err):
        oc = self.config.output
        return metrics.track_stats(pos_err, self.time_s, self.window, oc.divergence_m, oc.convergence_window_s)

    def add(self, start, out: TrackOutput):
        st = self._reduce(out.pos_err)
        self._stats.append(st)
        if self.writer is not None:
            self.writer.write_chunk(start, out, st)
        if self.keep_output:
            self._parts.append(out)

    def results(self) -> Results:
        stats = metrics.concatenate(self._stats)
        output = jax.tree.map(lambda *a: np.concatenate(a), *self._parts) if self.keep_output else None
        bound_rms = metrics.bound_rms(self.bound.pos_sigma, self.time_s, self.window)
        summary = metrics.summarize(stats, self.window, bound_rms)
        return Results(
            self.time_s, output, self.fix_time_s, stats, summary, self.bound, self.config, self.seed, self.n_tracks
        )


def run(
    config: Config,
    world: World | None = None,
    n_tracks=None,
    seed=None,
    writer=None,
    keep_output=True,
    progress=False,
    devices=None,
) -> Results:
    """Run a Monte Carlo study: the world once, the posterior Cramér–Rao bound along its
    truth (`posterior_bound`), then chunks of tracks over the devices (`chunks`).

    `writer` (see `tanjax.io.ResultsWriter`) receives each chunk as it finishes, so a run
    to a file never holds all tracks' time series; `keep_output=False` drops them here.
    The progress bar counts tracks, advancing as each block of simulated time finishes.
    """
    n_tracks = config.monte_carlo.n_tracks if n_tracks is None else n_tracks
    seed = config.monte_carlo.seed if seed is None else seed
    world = simulate_truth(config) if world is None else world
    _cache.configure(config.monte_carlo.compile_cache)
    progs, shared, params = compile_tracks(config, world)
    bound = posterior_bound(shared, params, progs.schedule, world.ground)
    recorder = Recorder(config, progs.schedule, bound, n_tracks, seed, writer, keep_output)
    first, chunk_size = recorder.first_track, config.monte_carlo.chunk_size
    with Progress(n_tracks, progress) as bar:
        if first:
            bar.update(first)
        for start, _, out in chunks(progs, shared, params, n_tracks, seed, chunk_size, devices, bar.update, first):
            recorder.add(start, out)
    return recorder.results()
