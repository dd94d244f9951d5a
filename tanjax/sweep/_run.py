"""Running a sweep: points grouped by compiled shape, batched, chunked over the devices by the
engine's own machinery (`engine.simulate_truth`, `engine.programs`, `engine.chunks`,
`engine.Recorder`), each point's results file written atomically, the index after each."""

import contextlib
import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from tanjax import engine, io, terrain
from tanjax.config import Config, ConfigError, difference
from tanjax.sweep._file import Point, expand, load_sweep
from tanjax.sweep._index import INDEX, POINTS_DIR, file_attrs, index_row, index_table, write_index


class _Prepared(NamedTuple):
    """A point ready to run: its program's static pieces and traced inputs."""

    point: Point
    schedule: engine.Schedule
    shared: engine.Shared
    params: engine.Params
    ground: object  # the ground the truth drives on (for the bound)
    truth: object  # for the results file's provenance


class _Worlds:
    """Maps, worlds (`engine.simulate_truth`) and roughness, each built once per distinct
    terrain / scenario."""

    def __init__(self):
        self._maps, self._worlds, self._rough = {}, {}, {}

    def map(self, c: Config):
        k = (c.terrain, c.base_dir)
        if k not in self._maps:
            self._maps[k] = engine.load_map(c)
        return self._maps[k]

    def world(self, c: Config) -> engine.World:
        k = (c.terrain, c.scenario, c.base_dir)
        if k not in self._worlds:
            self._worlds[k] = engine.simulate_truth(c, self.map(c))
        return self._worlds[k]

    def roughness(self, c: Config):
        """(sigma_T, sigma_Z, sigma_Z area) of the map's standard profile (m); NaN (with a
        note on stderr) where the profile meets a void."""
        k = (c.terrain, c.base_dir)
        if k not in self._rough:
            try:
                r = terrain.roughness(self.map(c))
                self._rough[k] = (r.sigma_t_m, r.sigma_z_m, r.sigma_z_area_m)
            except ValueError as e:
                print(f"tanjax sweep: {c.source}: roughness not measured ({e})", file=sys.stderr)
                self._rough[k] = (math.nan,) * 3
        return self._rough[k]


def _prepare(point: Point, worlds: _Worlds) -> _Prepared:
    c = point.config
    world = worlds.world(c)
    schedule = engine.make_schedule(c, world.truth, world.terrain_map)
    shared = engine.shared_inputs(c, world.truth, schedule)
    return _Prepared(
        point, schedule, shared, engine.build_params(c, world.terrain_map, world.ground), world.ground, world.truth
    )


def _shape_key(p: _Prepared):
    """Points with equal keys run in one compiled program (and share track keys)."""
    mc = p.point.config.monte_carlo
    leaves, treedef = jax.tree.flatten((p.shared, p.params))
    shapes = tuple((np.shape(x), np.dtype(getattr(x, "dtype", type(x))).str) for x in leaves)
    method = engine.method_params(p.point.config)
    return (p.schedule, method, treedef, shapes, mc.n_tracks, mc.seed, mc.chunk_size)


def _track_chunk(n_tracks, chunk_size, n_devices):
    """Tracks per program call, as `engine.run` chunks them."""
    return engine.tracks_per_device(chunk_size, n_tracks, n_devices) * n_devices


def _batches(group, n_devices):
    """Split a group into batches of equal size (the last padded by repeating its last
    point, so one compiled shape serves them all) with points x tracks per call at most
    chunk_size x devices; returns (size, [batch, ...])."""
    mc = group[0].point.config.monte_carlo
    per_call = max(1, mc.chunk_size * n_devices // _track_chunk(mc.n_tracks, mc.chunk_size, n_devices))
    n_batches = math.ceil(len(group) / per_call)
    size = math.ceil(len(group) / n_batches)
    return size, [group[i : i + size] for i in range(0, len(group), size)]


def _stack(trees):
    return jax.tree.map(lambda *a: np.stack([np.asarray(x) for x in a]), *trees)


def _run_batch(batch, size, paths, on_finished):
    """Run a batch of one shape: all its points' tracks, chunk by chunk (`engine.chunks`,
    one `engine.Recorder` per point); write each point's file and call on_finished(point)
    in order."""
    first = batch[0]
    cfg = first.point.config
    n, seed = cfg.monte_carlo.n_tracks, cfg.monte_carlo.seed
    progs = engine.programs(first.schedule, engine.method_params(cfg), points=True)
    members = batch + [batch[-1]] * (size - len(batch))
    shared, params = _stack([m.shared for m in members]), _stack([m.params for m in members])
    with contextlib.ExitStack() as stack:
        recorders, closers = [], []
        for m in batch:
            own = stack.enter_context(contextlib.ExitStack())  # closed when the point is done
            writer = own.enter_context(
                io.ResultsWriter(paths[m.point.id], m.point.config, n, seed, m.params.terrain, m.truth)
            )
            bound = engine.posterior_bound(m.shared, m.params, m.schedule, m.ground)
            recorders.append(engine.Recorder(m.point.config, m.schedule, bound, n, seed, writer, keep_output=False))
            closers.append(own)
        for start, _, out in engine.chunks(progs, shared, params, n, seed, cfg.monte_carlo.chunk_size):
            for i, recorder in enumerate(recorders):
                recorder.add(start, jax.tree.map(lambda a, i=i: a[i], out))
        for m, recorder, own in zip(batch, recorders, closers):
            recorder.writer.finish(recorder.results())
            own.close()  # renames the file into place
            on_finished(m.point)


def _is_finished(path, point: Point):
    """Whether the point's results file exists; a file of a different run is an error."""
    if not path.exists():
        return False
    text = io.read_config_text(path, io.RESULTS_FORMAT)
    with file_attrs(path) as a:
        seed, n = int(a["seed"]), int(a["n_tracks"])
    mc = point.config.monte_carlo
    if text != point.config.text or seed != mc.seed or n != mc.n_tracks:
        what = (
            difference(text, point.config.text, "this sweep")
            if text != point.config.text
            else (f"stored: seed {seed}, n_tracks {n}; this sweep: seed {mc.seed}, n_tracks {mc.n_tracks}")
        )
        raise ConfigError(
            f"{path}: finished point {point.id} was run with a different config ({what}); "
            f"it is never overwritten: use another --out directory or remove the file"
        )
    return True


def run_sweep(sweep_path, out_dir, progress=False, overrides=()) -> int:
    """`tanjax sweep SWEEP.toml --out DIR`: run the sweep's unfinished points, write each
    point's results file and the index; returns the exit status (0). `overrides`
    ("section.key=value") apply to every point (see `expand`).

    Everything is checked before anything is written: the sweep file, every point's
    config, the files of finished points, and every pending point's truth and schedule.
    """
    sweep = load_sweep(sweep_path)
    points = expand(sweep, overrides)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: not a directory")
    paths = {p.id: out / POINTS_DIR / f"{p.id}.h5" for p in points}
    finished = {p.id for p in points if _is_finished(paths[p.id], p)}
    worlds = _Worlds()
    pending = [_prepare(p, worlds) for p in points if p.id not in finished]
    rough = {p.id: worlds.roughness(p.config) for p in points}
    groups = {}
    for p in pending:
        groups.setdefault(_shape_key(p), []).append(p)
    n_devices = len(jax.devices())
    batched = [_batches(g, n_devices) for g in groups.values()]
    log = (lambda msg: print(msg, file=sys.stderr, flush=True)) if progress else (lambda msg: None)
    log(
        f"{sweep.path}: {len(points)} points, {len(finished)} finished; {len(pending)} to run as "
        f"{len(groups)} compiled shape(s) in {sum(len(b) for _, b in batched)} batch(es) on {n_devices} device(s)"
    )

    rows = {p.id: index_row(p, paths[p.id], rough[p.id]) for p in points if p.id in finished}
    write = lambda: write_index(out, sweep.axes, [rows[p.id] for p in points if p.id in rows])
    if rows:
        write()
    t0 = time.perf_counter()

    def on_finished(point):
        rows[point.id] = r = index_row(point, paths[point.id], rough[point.id])
        write()
        values = ", ".join(f"{k}={v}" for k, v in point.values.items())
        log(
            f"{point.id} ({values}): {r['n_converged']}/{r['n_tracks']} converged, mean horizontal "
            f"{r['mean_horizontal_m']:.1f} m [{time.perf_counter() - t0:.0f} s]"
        )

    for size, batches in batched:
        for batch in batches:
            _run_batch(batch, size, paths, on_finished)
    if rows:
        print(index_table(list(sweep.axes), [rows[p.id] for p in points if p.id in rows]))
    print(f"wrote {out / INDEX} ({len(rows)} of {len(points)} points)")
    return 0
