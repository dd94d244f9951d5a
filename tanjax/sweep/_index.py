"""The sweep index (one CSV row per finished point), its table and its figures."""

import contextlib
import csv
import json
import math
import tomllib
from pathlib import Path

import numpy as np

from tanjax import io, metrics
from tanjax._atomic import atomic_path
from tanjax.report import markdown
from tanjax.sweep._file import Point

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
    "pcrb_horizontal_m",
    "cep50_m",
    "cep90_m",
    *ROUGHNESS,
)
_READ_TRACKS = 1024  # tracks per read when the index reduces a results file


@contextlib.contextmanager
def file_attrs(path):
    """The root attributes of an HDF5 file (read only)."""
    import h5py

    with h5py.File(path, "r") as f:
        yield f.attrs


def _mean_horizontal(path, window_s):
    """Mean over the converged tracks of each track's mean horizontal error
    sqrt(dN^2 + dE^2) over the statistics window (NaN when none converged)."""
    total, count = 0.0, 0
    with file_attrs(path) as a:
        n = int(a["n_tracks"])
    for start in range(0, n, _READ_TRACKS):
        r = io.read_results(path, tracks=slice(start, start + _READ_TRACKS))
        w = metrics.window_mask(r.time_s, window_s)
        h = np.hypot(r.pos_err[:, w, 0], r.pos_err[:, w, 1]).mean(axis=1)
        total += float(h[r.converged].sum())
        count += int(r.converged.sum())
    return total / count if count else math.nan


def index_row(point: Point, path, roughness):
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
        float(np.hypot(*np.asarray(s.bound_rms_ned_m)[:2])),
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


def write_index(out_dir, axes, rows):
    columns = ["point", *axes, *METRICS, "file"]
    with atomic_path(Path(out_dir) / INDEX) as tmp:
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f, lineterminator="\n")
            w.writerow(columns)
            for r in rows:
                w.writerow([_cell(r[c]) for c in columns])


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


_TABLE = (  # index column -> table heading
    ("n_tracks", "tracks"),
    ("n_converged", "converged"),
    ("convergence_rate", "rate"),
    ("mean_north_m", "N mean (m)"),
    ("mean_east_m", "E mean (m)"),
    ("mean_down_m", "D mean (m)"),
    ("mean_horizontal_m", "horiz. mean (m)"),
    ("rms_horizontal_m", "horiz. rms (m)"),
    ("pcrb_horizontal_m", "horiz. PCRB (m)"),
    ("cep50_m", "CEP50 (m)"),
    ("cep90_m", "CEP90 (m)"),
    ("sigma_t_m", "sigma_T (m)"),
    ("sigma_z_m", "sigma_Z (m)"),
    ("sigma_z_area_m", "sigma_Z area (m)"),
)


def index_table(axes, rows):
    """The index as a markdown table."""
    cols = ["point", *axes, *(c for c, _ in _TABLE)]
    head = ["point", *axes, *(h for _, h in _TABLE)]
    return markdown(head, [[_fmt(r[c]) for c in cols] for r in rows])


_Y = (("convergence_rate", "convergence rate"), ("mean_horizontal_m", "mean horizontal error (m)"))
_X_ROUGH = (
    ("sigma_t_m", "measured sigma_T (m)"),
    ("sigma_z_m", "measured sigma_Z (m)"),
    ("sigma_z_area_m", "measured sigma_Z area (m)"),
)


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _draw(ax, rows, others, xkey, ykey, ls="-", suffix=""):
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
    for k, (key, g) in enumerate(groups.items()):  # colour by group, so two calls pair up
        g = sorted(g, key=lambda r: pos(r[xkey]))
        label = ", ".join(f"{o} = {v}" for o, v in zip(others, key)) if key else None
        label = f"{label or ''}{suffix}" or None
        ax.plot([pos(r[xkey]) for r in g], [r[ykey] for r in g], marker="o", ls=ls, color=f"C{k}", label=label)
    if any(key for key in groups) or suffix:
        ax.legend(fontsize="small")
    ax.grid(alpha=0.3)


def sweep_figures(axes, rows):
    """{name: Figure}: convergence rate, mean horizontal error, and the horizontal RMSE with
    the posterior Cramér–Rao bound (dashed) against each axis, and against the measured
    roughness for each terrain axis."""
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
            fig = Figure(figsize=(max(6.0, 4.5 * len(xset)), 9.5), layout="constrained")
            grid = fig.subplots(3, len(xset), squeeze=False)
            for j, (xkey, xlabel) in enumerate(xset):
                for i, (ykey, ylabel) in enumerate(_Y):
                    _draw(grid[i, j], rows, others, xkey, ykey)
                    grid[i, j].set_ylabel(ylabel)
                _draw(grid[2, j], rows, others, xkey, "rms_horizontal_m", suffix=" RMSE")
                _draw(grid[2, j], rows, others, xkey, "pcrb_horizontal_m", ls="--", suffix=" PCRB")
                grid[2, j].set_yscale("log")
                grid[2, j].set_ylabel("horizontal RMSE and PCRB (m)")
                for i in range(3):
                    grid[i, j].set_xlabel(xlabel)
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
