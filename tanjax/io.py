"""HDF5 files: atomic writes, the truth file ("tanjax.truth") and results files
("tanjax.results"), both version 1.

Every file is written under a hidden temporary name in its target directory and renamed
onto its final name only once complete, so a crash or Ctrl-C never leaves a file that
looks finished. The layout is in DESIGN.md ("File formats").
"""

import contextlib
from pathlib import Path
from typing import NamedTuple

import h5py
import jax.numpy as jnp
import numpy as np

from tanjax import metrics, tan
from tanjax._atomic import atomic_path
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


class FileFormatError(ValueError):
    """A file that is not the expected tanjax format; the message names the file and dataset."""


@contextlib.contextmanager
def atomic_h5(path):
    """`with atomic_h5(path) as f:` an h5py.File open for writing that appears at `path`
    only when the block completes; on any exception (KeyboardInterrupt included) the
    partial file is deleted and `path` is left as it was."""
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as f:
        yield f


def write_truth(path, truth: Truth, config_text=""):
    """Write a truth trajectory and its errorless IMU (float64, exact round trip)."""
    with atomic_h5(path) as f:
        f.attrs["format"] = TRUTH_FORMAT
        f.attrs["version"] = TRUTH_VERSION
        f.attrs["config"] = config_text
        f.attrs["dt_s"] = float(truth.dt)
        for name, (fld, _, _) in _TRUTH_DATASETS.items():
            f.create_dataset(name, data=np.asarray(getattr(truth, fld), dtype=np.float64))


def _open(path, fmt):
    """Open a tanjax HDF5 file for reading and check its format attribute."""
    path = Path(path)
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise FileFormatError(f"{path}: cannot open as HDF5 ({e})") from None
    if f.attrs.get("format") != fmt:
        found = f.attrs.get("format")
        f.close()
        raise FileFormatError(f"{path}: attrs['format'] = {found!r}, expected {fmt!r}")
    return f


def read_config_text(path, fmt=TRUTH_FORMAT):
    """The TOML text stored in attrs['config'] of a tanjax file of format `fmt`."""
    with _open(path, fmt) as f:
        return str(f.attrs.get("config", ""))


def read_truth(path) -> Truth:
    """Read a truth file (ours, or an external truth + IMU record in the same layout).

    Checks the format and version, every dataset's presence, shape and finiteness, and
    that time_s is sampled every attrs['dt_s'] seconds.
    """
    with _open(path, TRUTH_FORMAT) as f:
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


class ResultsWriter:
    """Streams a run into a results file chunk by chunk; the file appears only when complete.

    Use as a context manager: the data go to a temporary file beside `path`, renamed onto
    `path` by `finish`; an exception or Ctrl-C before that removes the temporary file.
    """

    def __init__(self, path, config, n_tracks, seed):
        self.path = Path(path)
        self.config, self.n_tracks, self.seed = config, n_tracks, seed
        self._atomic = atomic_h5(self.path)
        self._file = None

    def __enter__(self):
        import tanjax

        self._file = self._atomic.__enter__()
        a = self._file.attrs
        a["format"], a["version"] = RESULTS_FORMAT, RESULTS_VERSION
        a["config"], a["seed"], a["n_tracks"] = self.config.text, self.seed, self.n_tracks
        a["tanjax_version"] = tanjax.__version__
        return self

    def _create(self, out):
        n = self.n_tracks
        for name, field in _SERIES.items():
            k = getattr(out, field).shape[1]
            self._file.create_dataset(name, (n, k, 3), dtype="f8", chunks=(min(n, 64), k, 3))
        b = out.fix_accepted.shape[1]
        self._file.create_dataset("fixes/accepted", (n, b), dtype=bool)
        self._file.create_dataset("fixes/error_ne_m", (n, b, 2), dtype="f8")
        checks = self._file.create_dataset("fixes/checks", (n, b, out.fix_checks.shape[-1]), dtype=bool)
        checks.attrs["names"] = list(tan.TercomChecks._fields)
        post = self._file.create_dataset("tan/posterior", (n, b, 6), dtype="f8")
        post.attrs["names"] = list(TAN_POSTERIOR)
        self._file.create_dataset("tracks/converged", (n,), dtype=bool)
        self._file.create_dataset("tracks/final_horizontal_m", (n,), dtype="f8")
        self._file.create_dataset("tracks/mean_abs_error_ned_m", (n, 3), dtype="f8")
        self._file.create_dataset("tracks/rms_error_ned_m", (n, 3), dtype="f8")

    def write_chunk(self, start, out, stats):
        """Write tracks start .. start + len(chunk) - 1."""
        if "error" not in self._file:
            self._create(out)
        sl = slice(start, start + out.pos_err.shape[0])
        f = self._file
        for name, field in _SERIES.items():
            f[name][sl] = getattr(out, field)
        f["fixes/accepted"][sl] = out.fix_accepted
        f["fixes/error_ne_m"][sl] = out.fix_err
        f["fixes/checks"][sl] = out.fix_checks
        f["tan/posterior"][sl] = out.tan_posterior
        f["tracks/converged"][sl] = stats.converged
        f["tracks/final_horizontal_m"][sl] = stats.final_horizontal_m
        f["tracks/mean_abs_error_ned_m"][sl] = stats.mean_abs_ned_m
        f["tracks/rms_error_ned_m"][sl] = np.sqrt(stats.mean_sq_ned_m2)

    def finish(self, results):
        """Write the time axes and the summary; the file is renamed into place on exit."""
        f = self._file
        f["time_s"] = results.time_s
        f["fixes/time_s"] = results.fix_time_s
        s = f.create_group("summary").attrs
        summary = results.summary
        s["n_converged"] = summary.n_converged
        s["mean_abs_error_ned_m"] = summary.mean_abs_error_ned_m
        s["rms_error_ned_m"] = summary.rms_error_ned_m
        s["cep50_m"], s["cep90_m"] = summary.cep50_m, summary.cep90_m
        s["window_s"] = summary.window_s
        self._finished = True

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None and not getattr(self, "_finished", False):
            exc = RuntimeError(f"{self.path}: results writer closed before finish()")
            self._atomic.__exit__(type(exc), exc, None)
            raise exc
        return self._atomic.__exit__(exc_type, exc, tb)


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
    summary: "metrics.Summary"
    config_text: str
    seed: int
    tan_posterior: np.ndarray | None = None  # [N, B, 6] (TAN_POSTERIOR); None in files without tan/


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
    )


def read_summary(path) -> "metrics.Summary":
    """The summary of a results file (no time series are read)."""
    with _open(path, RESULTS_FORMAT) as f:
        return _summary(f)


def read_results(path, tracks=slice(None)) -> ResultsFile:
    """Read a results file (optionally a slice of its tracks)."""
    with _open(path, RESULTS_FORMAT) as f:
        series = {field: f[name][tracks] for name, field in _SERIES.items()}
        return ResultsFile(
            time_s=f["time_s"][()],
            **series,
            converged=f["tracks/converged"][tracks],
            fix_time_s=f["fixes/time_s"][()],
            fix_accepted=f["fixes/accepted"][tracks],
            fix_err=f["fixes/error_ne_m"][tracks],
            fix_checks=f["fixes/checks"][tracks],
            summary=_summary(f),
            config_text=str(f.attrs["config"]),
            seed=int(f.attrs["seed"]),
            tan_posterior=f["tan/posterior"][tracks] if "tan" in f else None,
        )
