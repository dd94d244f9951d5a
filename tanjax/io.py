"""HDF5 files: atomic writes, the truth file ("tanjax.truth") and results files
("tanjax.results"), both version 1.

Every file is written under a hidden temporary name in its target directory and renamed
onto its final name only once complete, so a crash or Ctrl-C never leaves a file that
looks finished. A results file is written to `.NAME.part` beside it, flushed after each
chunk of tracks, so a killed run can resume from its last completed chunk (`resume=True`).
Reading a file that is not what it should be (missing, corrupt, truncated, another
format, missing datasets) raises FileFormatError naming it. The layout is in
docs/architecture.md ("File formats").
"""

import contextlib
import hashlib
import os
import time
from pathlib import Path
from typing import NamedTuple

import h5py
import jax.numpy as jnp
import numpy as np

from tanjax import metrics, provenance, tan
from tanjax._atomic import atomic_path, commit, part_path
from tanjax._errors import InputError
from tanjax.engine import BoundRecord
from tanjax.scenario import Truth

TRUTH_FORMAT = "tanjax.truth"
TRUTH_VERSION = 1

# dataset -> (Truth field, trailing shape, rows: "T+1" states or "T" IMU samples)
_TRUTH_DATASETS = {
    "time_s": ("time_s", (), "T+1"),
    "truth/lat_rad": ("lat", (), "T+1"),
    "truth/lon_rad": ("lon", (), "T+1"),
    "truth/h_m": ("h", (), "T+1"),
    "truth/v_ned_mps": ("v_ned", (3,), "T+1"),
    "truth/euler_rad": ("euler", (3,), "T+1"),
    "imu/f_b_mps2": ("f_b", (3,), "T"),
    "imu/w_ib_radps": ("w_ib", (3,), "T"),
}


class FileFormatError(InputError):
    """A file that is not the expected tanjax format; the message names the file and dataset."""


@contextlib.contextmanager
def atomic_h5(path):
    """`with atomic_h5(path) as f:` an h5py.File open for writing that appears at `path`
    only when the block completes; on any exception (KeyboardInterrupt included) the
    partial file is deleted and `path` is left as it was."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        yield f


def truth_sha256(truth: Truth):
    """SHA-256 of a truth: its datasets as the truth file stores them (float64, in the
    file's dataset order), then dt; equal to attrs['truth_sha256'] of its truth file."""
    h = hashlib.sha256()
    for fld, _, _ in _TRUTH_DATASETS.values():
        h.update(np.ascontiguousarray(np.asarray(getattr(truth, fld), dtype=np.float64)).tobytes())
    h.update(np.float64(truth.dt).tobytes())
    return h.hexdigest()


def write_truth(path, truth: Truth, config_text=""):
    """Write a truth trajectory and its errorless IMU (float64, exact round trip)."""
    with atomic_h5(path) as f:
        f.attrs["format"] = TRUTH_FORMAT
        f.attrs["version"] = TRUTH_VERSION
        f.attrs["config"] = config_text
        f.attrs["dt_s"] = float(truth.dt)
        f.attrs["truth_sha256"] = truth_sha256(truth)
        for name, (fld, _, _) in _TRUTH_DATASETS.items():
            f.create_dataset(name, data=np.asarray(getattr(truth, fld), dtype=np.float64))


def _one_line(e):
    return " ".join(str(e).split())


def _open(path, fmt):
    """Open a tanjax HDF5 file for reading and check its format attribute."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise FileFormatError(f"{path}: cannot open as HDF5 ({_one_line(e)})") from None
    if f.attrs.get("format") != fmt:
        found = f.attrs.get("format")
        f.close()
        raise FileFormatError(f"{path}: attrs['format'] = {found!r}, expected {fmt!r}")
    return f


@contextlib.contextmanager
def _reading(path, fmt):
    """`with _reading(path, fmt) as f:` a tanjax file open for reading; a damaged one
    (truncated data, missing datasets or attributes) raises FileFormatError naming it."""
    with _open(path, fmt) as f:
        try:
            yield f
        except (OSError, KeyError) as e:  # h5py's errors for truncated data and absent names
            raise FileFormatError(f"{path}: damaged or incomplete {fmt} file ({_one_line(e)})") from None


def read_config_text(path, fmt=TRUTH_FORMAT):
    """The TOML text stored in attrs['config'] of a tanjax file of format `fmt`."""
    with _reading(path, fmt) as f:
        return str(f.attrs.get("config", ""))


def read_truth(path) -> Truth:
    """Read a truth file (ours, or an external truth + IMU record in the same layout).

    Checks the format and version, every dataset's presence, shape and finiteness, and
    that time_s is sampled every attrs['dt_s'] seconds.
    """
    with _reading(path, TRUTH_FORMAT) as f:
        version = f.attrs.get("version")
        if version != TRUTH_VERSION:
            raise FileFormatError(f"{path}: attrs['version'] = {version!r}, expected {TRUTH_VERSION}")
        if "dt_s" not in f.attrs or not float(f.attrs["dt_s"]) > 0:
            raise FileFormatError(f"{path}: attrs['dt_s'] missing or not positive")
        dt = float(f.attrs["dt_s"])
        data = {}
        for name, (fld, trailing, rows) in _TRUTH_DATASETS.items():
            if name not in f:
                raise FileFormatError(f"{path}: dataset {name!r} missing")
            data[fld] = (np.asarray(f[name][()], dtype=np.float64), trailing, rows, name)
    n_states = data["time_s"][0].shape[0] if data["time_s"][0].ndim == 1 else -1
    if n_states < 2:
        raise FileFormatError(f"{path}: dataset 'time_s' must be 1-D with at least 2 samples")
    for arr, trailing, rows, name in data.values():
        expected = (n_states if rows == "T+1" else n_states - 1, *trailing)
        if arr.shape != expected:
            raise FileFormatError(f"{path}: dataset {name!r} has shape {arr.shape}, expected {expected}")
        if not np.all(np.isfinite(arr)):
            raise FileFormatError(f"{path}: dataset {name!r} has non-finite values")
    steps = np.diff(data["time_s"][0])
    if np.max(np.abs(steps - dt)) > 1e-3 * dt:
        raise FileFormatError(f"{path}: dataset 'time_s' is not sampled every dt_s = {dt:g} s")
    return Truth(**{fld: jnp.asarray(v[0]) for fld, v in data.items()}, dt=dt)


# --- results files -------------------------------------------------------------------

RESULTS_FORMAT = "tanjax.results"
RESULTS_VERSION = 1

_SERIES = {
    "error/pos_ned_m": "pos_err",
    "error/vel_ned_mps": "vel_err",
    "error/att_rad": "att_err",
    "sigma/pos_ned_m": "pos_sigma",
    "sigma/vel_ned_mps": "vel_sigma",
    "sigma/att_rad": "att_sigma",
}
_BOUND = {"bound/pos_ned_m": "pos_sigma", "bound/vel_ned_mps": "vel_sigma", "bound/att_rad": "att_sigma"}


class ResultsWriter:
    """Streams a run into a results file chunk by chunk; the file appears only when complete.

    Use as a context manager: the data go to `.NAME.part` beside `path`, flushed after each
    chunk (`write_chunk`) with the count of completed tracks in attrs['tracks_done'], and
    renamed onto `path` after `finish`. An exception or Ctrl-C removes the part file,
    unless `keep_part` and a chunk was completed (a kill leaves it too). With `resume=True` an
    existing part file of the same run (config text, seed, track count, map and truth
    hashes) is continued: `tracks_done` tracks are kept, `stored_pos_err` gives their
    errors back chunk by chunk, and `engine.run` runs the rest; a part file of another run
    is refused (ConfigError). Datasets are allocated in full when created, so a chunk's
    write changes no HDF5 metadata and a kill mid-chunk leaves the completed ones intact.
    The attributes carry the run's provenance (`tanjax.provenance`).
    """

    def __init__(self, path, config, n_tracks, seed, terrain_map=None, truth=None, resume=False, keep_part=False):
        self.path = Path(path)
        self.part = part_path(self.path)
        self.config, self.n_tracks, self.seed = config, n_tracks, seed
        self.resume, self.keep_part = resume, keep_part
        self._provenance = provenance.describe(terrain_map, truth)
        self._file = None
        self._finished = False

    def __enter__(self):
        self._t0, self._compile0 = time.perf_counter(), provenance.compile_seconds()
        self.part.parent.mkdir(parents=True, exist_ok=True)
        if self.resume and self.part.exists():
            self._file = self._reopen()
            return self
        self._file = h5py.File(self.part, "w")
        a = self._file.attrs
        a["format"], a["version"] = RESULTS_FORMAT, RESULTS_VERSION
        a["config"], a["seed"], a["n_tracks"] = self.config.text, self.seed, self.n_tracks
        a["config_dir"] = str(Path(self.config.base_dir).resolve())  # where a relative terrain.path starts
        a.update(self._provenance)
        a["tracks_done"], a["chunk_tracks"], a["resumed_at_track"] = 0, 0, 0
        return self

    def _run_id(self):
        """What must match for a part file to be continued."""
        p = self._provenance
        return {
            "config": self.config.text,
            "seed": self.seed,
            "n_tracks": self.n_tracks,
            "map_heights_sha256": p.get("map_heights_sha256", ""),
            "map_error_sha256": p.get("map_error_sha256", ""),
            "truth_sha256": p.get("truth_sha256", ""),
        }

    def _reopen(self):
        from tanjax.config import ConfigError, difference

        try:
            f = h5py.File(self.part, "r+")
            a = f.attrs
            stored = {k: a.get(k, "") for k in self._run_id()}
            done = int(a["tracks_done"])
        except (OSError, KeyError) as e:
            raise FileFormatError(
                f"{self.part}: cannot resume from this part file ({_one_line(e)}); remove it"
            ) from None
        new = self._run_id()
        changed = [k for k in new if str(stored[k]) != str(new[k])]
        if a.get("format") != RESULTS_FORMAT or changed:
            f.close()
            what = (
                difference(str(stored["config"]), new["config"])
                if "config" in changed
                else "; ".join(f"{k}: stored {stored[k]}, this run {new[k]}" for k in changed)
            )
            raise ConfigError(
                f"{self.part}: a partial run of a different config ({what}); "
                "run without --resume to start afresh, or remove the file"
            )
        a.update(self._provenance)
        a.modify("resumed_at_track", done)
        return f

    @property
    def tracks_done(self):
        """Tracks 0 .. tracks_done - 1 are in the file (nonzero only when resuming)."""
        return int(self._file.attrs["tracks_done"])

    def stored_pos_err(self):
        """The position errors [count, K, 3] of the completed tracks, in the chunks they
        were written in."""
        done, size = self.tracks_done, int(self._file.attrs["chunk_tracks"])
        for start in range(0, done, size):
            yield self._file["error/pos_ned_m"][start : min(done, start + size)]

    def _create(self, out):
        n = self.n_tracks

        def create(name, shape, dtype):
            return self._file.create_dataset(name, shape, dtype=dtype, dcpl=_early_allocation())

        for name, field in _SERIES.items():
            create(name, (n, getattr(out, field).shape[1], 3), "f8")
        b = out.fix_accepted.shape[1]
        create("fixes/accepted", (n, b), bool)
        create("fixes/error_ne_m", (n, b, 2), "f8")
        checks = create("fixes/checks", (n, b, out.fix_checks.shape[-1]), bool)
        checks.attrs["names"] = list(tan.TercomChecks._fields)
        create("fixes/nis", (n, b), "f8")
        create("fixes/reacquired", (n, b), bool)
        create("fixes/reason", (n, b), "i1").attrs["codes"] = FIX_REASONS
        create("tan/posterior", (n, b, 6), "f8").attrs["names"] = list(TAN_POSTERIOR)
        create("tracks/converged", (n,), bool)
        create("tracks/final_horizontal_m", (n,), "f8")
        create("tracks/mean_abs_error_ned_m", (n, 3), "f8")
        create("tracks/rms_error_ned_m", (n, 3), "f8")

    def write_chunk(self, start, out, stats):
        """Write tracks start .. start + len(chunk) - 1 (the next ones), then flush and
        count them done."""
        count = out.pos_err.shape[0]
        if start != self.tracks_done:
            raise ValueError(f"{self.part}: chunk at track {start}, expected {self.tracks_done}")
        if "error" not in self._file:
            self._create(out)
            self._file.attrs.modify("chunk_tracks", count)
        sl = slice(start, start + count)
        f = self._file
        for name, field in _SERIES.items():
            f[name][sl] = getattr(out, field)
        f["fixes/accepted"][sl] = out.fix_accepted
        f["fixes/error_ne_m"][sl] = out.fix_err
        f["fixes/checks"][sl] = out.fix_checks
        f["fixes/nis"][sl] = out.fix_nis
        f["fixes/reacquired"][sl] = out.fix_reacquired
        f["fixes/reason"][sl] = fix_reasons(out.fix_accepted, out.fix_checks)
        f["tan/posterior"][sl] = out.tan_posterior
        f["tracks/converged"][sl] = stats.converged
        f["tracks/final_horizontal_m"][sl] = stats.final_horizontal_m
        f["tracks/mean_abs_error_ned_m"][sl] = stats.mean_abs_ned_m
        f["tracks/rms_error_ned_m"][sl] = np.sqrt(stats.mean_sq_ned_m2)
        f.flush()  # the data on disk before they are counted
        f.attrs.modify("tracks_done", start + count)
        f.flush()

    def finish(self, results):
        """Write the time axes, the summary and the timings; the file is renamed into
        place on exit."""
        f = self._file
        for name in ("time_s", "fixes/time_s", "summary"):  # a run killed while finishing, resumed
            if name in f:
                del f[name]
        f["time_s"] = results.time_s
        f["fixes/time_s"] = results.fix_time_s
        for name, field in _BOUND.items():
            f[name] = getattr(results.bound, field)
        s = f.create_group("summary").attrs
        summary = results.summary
        s["n_converged"] = summary.n_converged
        s["mean_abs_error_ned_m"] = summary.mean_abs_error_ned_m
        s["rms_error_ned_m"] = summary.rms_error_ned_m
        s["cep50_m"], s["cep90_m"] = summary.cep50_m, summary.cep90_m
        s["window_s"] = summary.window_s
        s["bound_rms_ned_m"] = summary.bound_rms_ned_m
        f.attrs["wall_s"] = time.perf_counter() - self._t0
        f.attrs["compile_s"] = provenance.compile_seconds() - self._compile0
        self._finished = True

    def __exit__(self, exc_type, exc, tb):
        done = self.tracks_done
        self._file.close()
        if exc_type is None and self._finished:
            commit(self.part, self.path)
            return False
        if exc_type is None or not (done and self.keep_part):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.part)
        if exc_type is None:
            raise RuntimeError(f"{self.path}: results writer closed before finish()")
        return False


def _early_allocation():
    """Dataset creation properties: storage allocated (and filled) at creation."""
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
    return dcpl


FIX_REASONS = (
    "-2: no attempt (every check false), -1: accepted, 0-6: the first failed TERCOM check "
    + (", ".join(f"{i} {name}" for i, name in enumerate(tan.TercomChecks._fields)))
    + f", {len(tan.TercomChecks._fields)}: the filter's innovation gate"
)


def fix_reasons(accepted, checks):
    """Why each fix attempt was rejected [..., B] int8 (codes in FIX_REASONS)."""
    accepted, checks = np.asarray(accepted), np.asarray(checks)
    first = np.where(checks.all(-1), checks.shape[-1], np.argmin(checks, axis=-1))
    return np.where(accepted, -1, np.where(~checks.any(-1), -2, first)).astype(np.int8)


TAN_POSTERIOR = ("mean_error_n_m", "mean_error_e_m", "sigma_n_m", "sigma_e_m", "corr_ne", "tv")
"""The columns of tan/posterior: the point-mass filter's posterior at each fix attempt,
before the hand-over (NaN for TERCOM): mean minus truth, sigmas, correlation, the total
variation distance from its Gaussian (the multimodality measure)."""


class ResultsFile(NamedTuple):
    """A results file read back: series as arrays [N, K, 3], summary as metrics.Summary."""

    time_s: np.ndarray
    pos_err: np.ndarray
    vel_err: np.ndarray
    att_err: np.ndarray
    pos_sigma: np.ndarray
    vel_sigma: np.ndarray
    att_sigma: np.ndarray
    converged: np.ndarray
    fix_time_s: np.ndarray
    fix_accepted: np.ndarray
    fix_err: np.ndarray
    fix_checks: np.ndarray
    fix_nis: np.ndarray
    fix_reacquired: np.ndarray
    fix_reason: np.ndarray
    bound: "BoundRecord | None"  # the PCRB [K, 3] (None in files written before it existed)
    summary: "metrics.Summary"
    config_text: str
    seed: int
    track: np.ndarray  # [N] the track indices read (a run's track i has key fold_in(seed, i))
    config_dir: str  # the directory of the config file the run read ("." in files without it)
    tan_posterior: np.ndarray | None = None  # [N, B, 6] (TAN_POSTERIOR); None in files without tan/

    def config(self):
        """The run's Config, rebuilt from the stored TOML text (relative paths from config_dir)."""
        import tomllib

        from tanjax.config import from_dict

        return from_dict(tomllib.loads(self.config_text), source="(stored config)", base_dir=self.config_dir)

    def to_xarray(self):
        """The results as an xarray.Dataset: dimensions track / time / axis (north, east, down)
        and fix / axis_ne / check for the TERCOM fixes, units in each variable's attrs."""
        try:
            import xarray as xr
        except ImportError:
            raise ModuleNotFoundError(
                "to_xarray needs xarray: pip install 'tanjax[analysis]' (or pip install xarray)"
            ) from None
        tka, units = ("track", "time", "axis"), {"pos": "m", "vel": "m/s", "att": "rad"}
        data = {}
        for name, field in _SERIES.items():
            kind, quantity = name.split("/")
            long = {"error": "estimate minus truth", "sigma": "filter 1-sigma"}[kind]
            data[field] = (
                tka,
                getattr(self, field),
                {"units": units[field[:3]], "long_name": f"{quantity} {long}"},
            )
        data["converged"] = ("track", self.converged, {"long_name": "converged (divergence rule)"})
        data["fix_accepted"] = (("track", "fix"), self.fix_accepted, {"long_name": "TERCOM fix used by the filter"})
        data["fix_err"] = (
            ("track", "fix", "axis_ne"),
            self.fix_err,
            {"units": "m", "long_name": "TERCOM fix minus truth (NaN where not used)"},
        )
        data["fix_checks"] = (("track", "fix", "check"), self.fix_checks, {"long_name": "TERCOM acceptance checks"})
        s = self.summary
        attrs = {
            "config": self.config_text,
            "seed": self.seed,
            "n_tracks": s.n_tracks,
            "n_converged": s.n_converged,
            "cep50_m": s.cep50_m,
            "cep90_m": s.cep90_m,
            "window_s": np.asarray(s.window_s),
        }
        coords = {
            "track": self.track,
            "time": ("time", self.time_s, {"units": "s"}),
            "axis": ["north", "east", "down"],
            "fix": ("fix", self.fix_time_s, {"units": "s", "long_name": "fix attempt time"}),
            "axis_ne": ["north", "east"],
            "check": list(tan.TercomChecks._fields),
        }
        return xr.Dataset(data, coords=coords, attrs=attrs)


def _summary(f):
    s = f["summary"].attrs
    return metrics.Summary(
        n_tracks=int(f.attrs["n_tracks"]),
        n_converged=int(s["n_converged"]),
        mean_abs_error_ned_m=np.asarray(s["mean_abs_error_ned_m"]),
        rms_error_ned_m=np.asarray(s["rms_error_ned_m"]),
        cep50_m=float(s["cep50_m"]),
        cep90_m=float(s["cep90_m"]),
        window_s=np.asarray(s["window_s"]),
        bound_rms_ned_m=np.asarray(s.get("bound_rms_ned_m", np.full(3, np.nan))),
    )


def read_summary(path) -> "metrics.Summary":
    """The summary of a results file (no time series are read)."""
    with _reading(path, RESULTS_FORMAT) as f:
        return _summary(f)


def read_provenance(path) -> dict:
    """The provenance attributes of a results file (`tanjax.provenance.KEYS` it has)."""
    with _reading(path, RESULTS_FORMAT) as f:
        return {k: f.attrs[k] for k in provenance.KEYS if k in f.attrs}


def read_results(path, tracks=slice(None)) -> ResultsFile:
    """Read a results file (optionally a slice of its tracks)."""
    with _reading(path, RESULTS_FORMAT) as f:
        series = {field: f[name][tracks] for name, field in _SERIES.items()}
        return ResultsFile(
            time_s=f["time_s"][()],
            **series,
            converged=f["tracks/converged"][tracks],
            fix_time_s=f["fixes/time_s"][()],
            fix_accepted=f["fixes/accepted"][tracks],
            fix_err=f["fixes/error_ne_m"][tracks],
            fix_checks=f["fixes/checks"][tracks],
            fix_nis=f["fixes/nis"][tracks],
            fix_reacquired=f["fixes/reacquired"][tracks],
            fix_reason=f["fixes/reason"][tracks],
            bound=BoundRecord(**{field: f[name][()] for name, field in _BOUND.items()}) if "bound" in f else None,
            summary=_summary(f),
            config_text=str(f.attrs["config"]),
            seed=int(f.attrs["seed"]),
            track=np.arange(int(f.attrs["n_tracks"]))[tracks],
            config_dir=str(f.attrs.get("config_dir", ".")),
            tan_posterior=f["tan/posterior"][tracks] if "tan" in f else None,
        )
