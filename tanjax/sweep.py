"""Parameter sweeps: a base config, axes of config keys, one results file per point.

A sweep file (TOML)::

    base = "../quickstart.toml"               # relative to the sweep file
    mode = "grid"                             # every combination; "zip": the i-th values together
    [axes]
    "imu.grade" = ["paper_low", "tactical"]   # or: [axes.imu] grade = [...]
    "terrain.sigma_t_m" = [10, 20, 40]
    [set]                                     # applied to every point
    "terrain.source" = "fractal"

A point's config is the base with [set] and then its axis values applied as `--set`
overrides, validated like any config. Points whose programs have one compiled shape
(same schedule, TERCOM parameters and array shapes) form a group; a group runs in batches
of points through `engine.programs(..., points=True)`, one compile for all of them, with the
point-stacked `Shared` / `Params` as traced inputs and at most
`monte_carlo.chunk_size x devices` tracks (points x tracks) in flight. Every point runs
the same track keys as a single `engine.run` (common random numbers), chunked and spread
over the devices the same way (`engine.chunks`), so its results are those of the single
run (to round-off: the points-batched program is compiled separately).

The sweep directory:

    DIR/points/<id>.h5   one "tanjax.results" file per point, written atomically
    DIR/index.csv        one row per finished point (rewritten atomically after each one):
                         axis values, summary statistics, the terrain's measured roughness

A rerun of the same sweep skips the points whose file exists with the same config, seed
and track count, and refuses (ConfigError) a file whose stored run differs: a finished
point is never rewritten.

Roughness (sigma_T, sigma_Z, sigma_Z over the area) is measured on the point's map along
the standard profile of `tanjax.terrain.roughness` (the west -> east line through the map
centre), not along the vehicle's ground track: the terrain package has no ground-track
measure, and the standard profile is the same for every point on one map.
"""

import contextlib
import csv
import itertools
import json
import math
import sys
import time
import tomllib
from pathlib import Path
from typing import NamedTuple

import jax
import numpy as np

from tanjax import engine, io, metrics, terrain
from tanjax._atomic import atomic_path
from tanjax.config import SECTIONS, Config, ConfigError, apply_overrides, difference, from_dict, load_config, read_toml
from tanjax.report import markdown
from tanjax.scenario import build_truth

MODES = ("grid", "zip")
INDEX = "index.csv"
POINTS_DIR = "points"
ROUGHNESS = ("sigma_t_m", "sigma_z_m", "sigma_z_area_m")
METRICS = (
    "n_tracks",
    "n_converged",
    "convergence_rate",
    "mean_north_m",
    "mean_east_m",
    "mean_down_m",
    "mean_horizontal_m",
    "rms_north_m",
    "rms_east_m",
    "rms_down_m",
    "rms_horizontal_m",
    "cep50_m",
    "cep90_m",
    *ROUGHNESS,
)
_TOP_KEYS = ("base", "mode", "axes", "set")
_READ_TRACKS = 1024  # tracks per read when the index reduces a results file


class Sweep(NamedTuple):
    """A validated sweep file: axes and [set] as dotted config keys, in file order."""

    path: Path
    base: Path
    mode: str
    axes: dict  # "section.key" -> tuple of values
    set: dict  # "section.key" -> value


class Point(NamedTuple):
    """One point of a sweep: its id, its axis values and its validated config."""

    id: str
    values: dict  # "section.key" -> value
    config: Config


# --- sweep files ---------------------------------------------------------------------


def _flatten(table, prefix=""):
    """Nested TOML tables -> [("section.key", value)]: `"imu.grade" = ...` and
    `[axes.imu] grade = ...` give the same key."""
    items = []
    for k, v in table.items():
        dotted = f"{prefix}{k}"
        items += _flatten(v, dotted + ".") if isinstance(v, dict) else [(dotted, v)]
    return items


def _keys(path, name, table):
    """Flatten and check the dotted keys of [axes] / [set] against the config sections."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: {name}: expected a table")
    out = {}
    for dotted, value in _flatten(table):
        where = f"{path}: {name}.{dotted}"
        section, _, key = dotted.partition(".")
        if section not in SECTIONS:
            raise ConfigError(f"{where}: unknown section {section!r} (known: {', '.join(SECTIONS)})")
        fields = SECTIONS[section].__dataclass_fields__
        if key not in fields:
            raise ConfigError(f"{where}: unknown key (known: {', '.join(fields)})")
        if dotted in out:
            raise ConfigError(f"{where}: given twice")
        out[dotted] = value
    return out


def load_sweep(path) -> Sweep:
    """Read and check a sweep file (its points are validated by `expand`)."""
    path = Path(path)
    data = read_toml(path)
    for k in data:
        if k not in _TOP_KEYS:
            raise ConfigError(f"{path}: {k}: unknown key (known: {', '.join(_TOP_KEYS)})")
    base = data.get("base")
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base = {base!r}: expected the path of the base config")
    base_path = path.parent / base
    if not base_path.is_file():
        raise ConfigError(f"{path}: base = {base!r}: no such file ({base_path})")
    mode = data.get("mode", "grid")
    if mode not in MODES:
        raise ConfigError(f"{path}: mode = {mode!r}: expected one of {', '.join(repr(m) for m in MODES)}")
    if "axes" not in data:
        raise ConfigError(f"{path}: [axes]: missing (config keys with lists of values)")
    axes = _keys(path, "axes", data["axes"])
    if not axes:
        raise ConfigError(f"{path}: [axes]: empty")
    for k, values in axes.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: axes.{k} = {values!r}: expected a non-empty list of values")
        for i, v in enumerate(values):
            if v in values[:i]:
                raise ConfigError(f"{path}: axes.{k} = {values!r}: repeats the value {v!r}")
    if mode == "zip" and len({len(v) for v in axes.values()}) > 1:
        lengths = ", ".join(f"{k}: {len(v)}" for k, v in axes.items())
        raise ConfigError(f"{path}: mode = 'zip': the axes have different lengths ({lengths})")
    fixed = _keys(path, "set", data.get("set", {}))
    for k in fixed:
        if k in axes:
            raise ConfigError(f"{path}: set.{k}: also an axis")
    return Sweep(path, base_path, mode, {k: tuple(v) for k, v in axes.items()}, fixed)


def _override(path, dotted, value):
    """A `section.key=value` override whose value parses back to `value` (JSON literals of
    strings, numbers, booleans and lists are TOML)."""
    try:
        return f"{dotted}={json.dumps(value)}"
    except TypeError:
        raise ConfigError(f"{path}: {dotted} = {value!r}: expected a string, number, boolean or list") from None


def expand(sweep: Sweep, overrides=()) -> list[Point]:
    """The sweep's points in order (grid: the first axis varies slowest), each config
    validated; a bad value is one ConfigError line naming the sweep file, point, key and value.

    `overrides` ("section.key=value", as `--set`) apply to every point after [set]; they
    may not name an axis.
    """
    for item in overrides:
        dotted = item.split("=", 1)[0].strip()
        if dotted in sweep.axes:
            raise ConfigError(f"{sweep.path}: --set {item!r}: {dotted} is an axis of the sweep")
    load_config(sweep.base)  # the base on its own: its errors name the base file
    data = read_toml(sweep.base)
    columns = sweep.axes.values()
    combos = list(itertools.product(*columns) if sweep.mode == "grid" else zip(*columns))
    width = max(3, len(str(len(combos) - 1)))
    points = []
    for i, combo in enumerate(combos):
        pid = f"p{i:0{width}d}"
        values = dict(zip(sweep.axes, combo))
        fixed = [_override(sweep.path, k, v) for k, v in sweep.set.items()]
        axis = [_override(sweep.path, k, v) for k, v in values.items()]
        source = f"{sweep.path}: point {pid}"
        d = apply_overrides(data, [*fixed, *overrides, *axis], source=source)
        points.append(Point(pid, values, from_dict(d, source=source, base_dir=sweep.base.parent)))
    return points


# --- running -------------------------------------------------------------------------


class _Prepared(NamedTuple):
    """A point ready to run: its program's static pieces and traced inputs."""

    point: Point
    schedule: engine.Schedule
    shared: engine.Shared
    params: engine.Params
    time_s: np.ndarray
    fix_time_s: np.ndarray
    window: tuple
    truth: object  # for the results file's provenance


class _Terrains:
    """Maps, truths and roughness, each built once per distinct terrain / scenario."""

    def __init__(self):
        self._maps, self._truths, self._rough = {}, {}, {}

    def map(self, c: Config):
        k = (c.terrain, c.base_dir)
        if k not in self._maps:
            self._maps[k] = terrain.load_terrain(c.terrain, base_dir=c.base_dir)
        return self._maps[k]

    def truth(self, c: Config):
        k = (c.terrain, c.scenario, c.base_dir)
        if k not in self._truths:
            self._truths[k] = build_truth(c.scenario, self.map(c))
        return self._truths[k]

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


def _prepare(point: Point, terrains: _Terrains) -> _Prepared:
    c = point.config
    truth, terrain_map = terrains.truth(c), terrains.map(c)
    schedule = engine.make_schedule(c, truth, terrain_map)
    return _Prepared(
        point,
        schedule,
        engine.shared_inputs(c, truth, schedule),
        engine.build_params(c, terrain_map),
        engine.output_times(schedule),
        engine.fix_times(schedule),
        engine.stats_window(c, schedule),
        truth,
    )


def _shape_key(p: _Prepared):
    """Points with equal keys run in one compiled program (and share track keys)."""
    mc = p.point.config.monte_carlo
    leaves, treedef = jax.tree.flatten((p.shared, p.params))
    shapes = tuple((np.shape(x), np.dtype(getattr(x, "dtype", type(x))).str) for x in leaves)
    return (p.schedule, p.point.config.tercom.params(), treedef, shapes, mc.n_tracks, mc.seed, mc.chunk_size)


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
    """Run a batch of one shape: all its points' tracks, chunk by chunk; write each point's
    file and call on_finished(point) in order."""
    first = batch[0]
    cfg = first.point.config
    n, seed = cfg.monte_carlo.n_tracks, cfg.monte_carlo.seed
    progs = engine.programs(first.schedule, cfg.tercom.params(), points=True)
    members = batch + [batch[-1]] * (size - len(batch))
    shared, params = _stack([m.shared for m in members]), _stack([m.params for m in members])
    stats = [[] for _ in batch]
    with contextlib.ExitStack() as stack:
        writers = []
        for m in batch:
            own = stack.enter_context(contextlib.ExitStack())  # closed when the point is done
            writers.append(
                (
                    own.enter_context(
                        io.ResultsWriter(paths[m.point.id], m.point.config, n, seed, m.params.terrain, m.truth)
                    ),
                    own,
                )
            )
        for start, _, out in engine.chunks(progs, shared, params, n, seed, cfg.monte_carlo.chunk_size):
            for i, m in enumerate(batch):
                o = jax.tree.map(lambda a: a[i], out)
                oc = m.point.config.output
                st = metrics.track_stats(o.pos_err, m.time_s, m.window, oc.divergence_m, oc.convergence_window_s)
                writers[i][0].write_chunk(start, o, st)
                stats[i].append(st)
        for i, m in enumerate(batch):
            st = metrics.concatenate(stats[i])
            writer, own = writers[i]
            writer.finish(
                engine.Results(
                    m.time_s, None, m.fix_time_s, st, metrics.summarize(st, m.window), m.point.config, seed, n
                )
            )
            own.close()  # renames the file into place
            on_finished(m.point)


def _is_finished(path, point: Point):
    """Whether the point's results file exists; a file of a different run is an error."""
    if not path.exists():
        return False
    text = io.read_config_text(path, io.RESULTS_FORMAT)
    with _attrs(path) as a:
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


@contextlib.contextmanager
def _attrs(path):
    """The root attributes of an HDF5 file (read only)."""
    import h5py

    with h5py.File(path, "r") as f:
        yield f.attrs


def _mean_horizontal(path, window_s):
    """Mean over the converged tracks of each track's mean horizontal error
    sqrt(dN^2 + dE^2) over the statistics window (NaN when none converged)."""
    total, count = 0.0, 0
    with _attrs(path) as a:
        n = int(a["n_tracks"])
    for start in range(0, n, _READ_TRACKS):
        r = io.read_results(path, tracks=slice(start, start + _READ_TRACKS))
        w = metrics.window_mask(r.time_s, window_s)
        h = np.hypot(r.pos_err[:, w, 0], r.pos_err[:, w, 1]).mean(axis=1)
        total += float(h[r.converged].sum())
        count += int(r.converged.sum())
    return total / count if count else math.nan


def _index_row(point: Point, path, roughness):
    s = io.read_summary(path)
    mean, rms = np.asarray(s.mean_abs_error_ned_m), np.asarray(s.rms_error_ned_m)
    values = (
        s.n_tracks,
        s.n_converged,
        s.n_converged / s.n_tracks,
        *mean,
        _mean_horizontal(path, s.window_s),
        *rms,
        float(np.hypot(rms[0], rms[1])),
        s.cep50_m,
        s.cep90_m,
        *roughness,
    )
    row = {"point": point.id, **point.values}
    row.update((k, int(v) if k.startswith("n_") else float(v)) for k, v in zip(METRICS, values))
    row["file"] = f"{POINTS_DIR}/{Path(path).name}"
    return row


def _cell(v):
    """An index cell: strings as they are, floats by repr (nan, inf parse back as TOML), others as JSON."""
    if isinstance(v, str):
        return v
    return repr(v) if isinstance(v, float) else json.dumps(v)


def _write_index(out_dir, axes, rows):
    columns = ["point", *axes, *METRICS, "file"]
    with atomic_path(Path(out_dir) / INDEX) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(columns)
            for r in rows:
                w.writerow([_cell(r[c]) for c in columns])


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
    terrains = _Terrains()
    pending = [_prepare(p, terrains) for p in points if p.id not in finished]
    rough = {p.id: terrains.roughness(p.config) for p in points}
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

    rows = {p.id: _index_row(p, paths[p.id], rough[p.id]) for p in points if p.id in finished}
    write = lambda: _write_index(out, sweep.axes, [rows[p.id] for p in points if p.id in rows])
    if rows:
        write()
    t0 = time.perf_counter()

    def on_finished(point):
        rows[point.id] = r = _index_row(point, paths[point.id], rough[point.id])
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


# --- reading and reporting -----------------------------------------------------------


def _parse_cell(text):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def read_index(sweep_dir):
    """(axes, rows) of a sweep directory's index: rows are dicts with parsed values."""
    path = Path(sweep_dir) / INDEX
    try:
        with open(path, newline="", encoding="utf-8") as f:
            table = list(csv.reader(f))
    except FileNotFoundError:
        raise io.FileFormatError(f"{path}: no sweep index (run `tanjax sweep SWEEP.toml --out {sweep_dir}`)") from None
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise io.FileFormatError(f"{path}: cannot read as a sweep index ({e})") from None
    head = table[0] if table else []
    if head[:1] != ["point"] or "n_tracks" not in head or head[-1:] != ["file"]:
        raise io.FileFormatError(f"{path}: not a sweep index (header {head!r})")
    axes = head[1 : head.index("n_tracks")]
    rows = [{c: (v if c in ("point", "file") else _parse_cell(v)) for c, v in zip(head, r)} for r in table[1:]]
    return axes, rows


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) < 1 else f"{v:.1f}"
    return str(v)


def index_table(axes, rows):
    """The index as a markdown table."""
    head = [
        "point",
        *axes,
        "tracks",
        "converged",
        "rate",
        "N mean (m)",
        "E mean (m)",
        "D mean (m)",
        "horiz. mean (m)",
        "horiz. rms (m)",
        "CEP50 (m)",
        "CEP90 (m)",
        "sigma_T (m)",
        "sigma_Z (m)",
        "sigma_Z area (m)",
    ]
    cols = [
        "point",
        *axes,
        "n_tracks",
        "n_converged",
        "convergence_rate",
        "mean_north_m",
        "mean_east_m",
        "mean_down_m",
        "mean_horizontal_m",
        "rms_horizontal_m",
        "cep50_m",
        "cep90_m",
        *ROUGHNESS,
    ]
    return markdown(head, [[_fmt(r[c]) for c in cols] for r in rows])


_Y = (("convergence_rate", "convergence rate"), ("mean_horizontal_m", "mean horizontal error (m)"))
_X_ROUGH = (
    ("sigma_t_m", "measured sigma_T (m)"),
    ("sigma_z_m", "measured sigma_Z (m)"),
    ("sigma_z_area_m", "measured sigma_Z area (m)"),
)


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _draw(ax, rows, others, xkey, ykey):
    """One line per combination of the other axes' values (a single line when no two
    points share them, as in a zip sweep); a non-numeric x is categorical."""
    groups = {}
    for r in rows:
        groups.setdefault(tuple(_cell(r[o]) for o in others), []).append(r)
    if len(rows) > 1 and all(len(g) == 1 for g in groups.values()):
        groups = {(): rows}
    xs = [r[xkey] for r in rows]
    if all(_is_number(x) for x in xs):
        pos = lambda x: x
    else:
        labels = list(dict.fromkeys(_cell(x) for x in xs))
        pos = lambda x: labels.index(_cell(x))
        ax.set_xticks(range(len(labels)), labels)
        ax.set_xlim(-0.5, len(labels) - 0.5)  # every category in view, even where y is NaN
    for key, g in groups.items():
        g = sorted(g, key=lambda r: pos(r[xkey]))
        label = ", ".join(f"{o} = {v}" for o, v in zip(others, key)) if key else None
        ax.plot([pos(r[xkey]) for r in g], [r[ykey] for r in g], marker="o", label=label)
    if any(key for key in groups):
        ax.legend(fontsize="small")
    ax.grid(alpha=0.3)


def sweep_figures(axes, rows):
    """{name: Figure}: convergence rate and mean horizontal error against each axis, and
    against the measured roughness for each terrain axis."""
    from matplotlib.figure import Figure

    figs = {}
    for axis in axes:
        others = [a for a in axes if a != axis]
        name = axis.replace(".", "_")
        panels = [(name, [(axis, axis)], f"sweep over {axis}")]
        if axis.startswith("terrain."):
            panels.append(
                (
                    f"{name}_roughness",
                    list(_X_ROUGH),
                    f"sweep over {axis}: roughness measured along the map's standard profile",
                )
            )
        for fig_name, xset, title in panels:
            fig = Figure(figsize=(max(6.0, 4.5 * len(xset)), 6.5), layout="constrained")
            grid = fig.subplots(2, len(xset), squeeze=False)
            for j, (xkey, xlabel) in enumerate(xset):
                for i, (ykey, ylabel) in enumerate(_Y):
                    _draw(grid[i, j], rows, others, xkey, ykey)
                    grid[i, j].set_xlabel(xlabel)
                    grid[i, j].set_ylabel(ylabel)
                grid[0, j].set_ylim(-0.05, 1.05)
            fig.suptitle(title)
            figs[fig_name] = fig
    return figs


def save_figures(sweep_dir, out_dir):
    """Draw the sweep figures of a sweep directory into out_dir (PNG, each written
    atomically); returns the paths."""
    paths = []
    for name, fig in sweep_figures(*read_index(sweep_dir)).items():
        paths.append(Path(out_dir) / f"{name}.png")
        with atomic_path(paths[-1]) as tmp:
            fig.savefig(tmp, format="png", dpi=120)
    return paths


def report(sweep_dir, figures=None) -> int:
    """`tanjax report --sweep DIR`: print the index as a markdown table and, with
    `figures`, save the sweep figures there; returns the exit status (0)."""
    print(index_table(*read_index(sweep_dir)))
    for path in save_figures(sweep_dir, figures) if figures else ():
        print(f"wrote {path}")
    return 0
