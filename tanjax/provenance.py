"""Where a results file came from: the software, the devices, the inputs and the timings.

`describe(terrain_map, truth)` gives the attributes every results file (and so every sweep
point's file) carries: tanjax, JAX and NumPy versions, the git commit of the tanjax source
when it is a git checkout ("-dirty" with uncommitted changes to tracked files), the device
count and kind, the SHA-256 of the map heights (float64, row-major) and of the truth (its
datasets as the truth file stores them, `io.truth_sha256`). The writer adds `wall_s` (its
open to its finish) and `compile_s`: the XLA backend compile time reported by JAX's
monitoring events meanwhile, summed over the devices' compiles (which run in parallel, so
it can exceed the wall time they take).
"""

import hashlib
import subprocess
import threading
from pathlib import Path

import jax
import numpy as np

_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_lock = threading.Lock()
_compile_s = [0.0]


def _on_duration(event, duration, **_):
    if event == _COMPILE_EVENT:
        with _lock:
            _compile_s[0] += duration


jax.monitoring.register_event_duration_secs_listener(_on_duration)


def compile_seconds():
    """XLA backend compile seconds of this process so far (all threads)."""
    with _lock:
        return _compile_s[0]


def git_commit():
    """The commit of the tanjax source tree ("" when it is not a git checkout)."""
    root = Path(__file__).resolve().parents[1]

    def git(*args):
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 else None

    try:
        commit = git("rev-parse", "HEAD")
        dirty = git("status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return ""
    return "" if commit is None else commit + ("-dirty" if dirty else "")


def sha256(*arrays):
    """SHA-256 of arrays as float64 row-major bytes, in order."""
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())
    return h.hexdigest()


def describe(terrain_map=None, truth=None):
    """The provenance attributes of a run on `terrain_map` with `truth` (hashes omitted
    for the inputs not given)."""
    import tanjax
    from tanjax import io

    devices = jax.devices()
    attrs = {
        "tanjax_version": tanjax.__version__,
        "git_commit": git_commit(),
        "jax_version": jax.__version__,
        "numpy_version": np.__version__,
        "device_count": len(devices),
        "device_kind": f"{devices[0].platform}: {devices[0].device_kind}",
        "process_count": jax.process_count(),
    }
    if terrain_map is not None:
        attrs["map_heights_sha256"] = sha256(terrain_map.heights)
        if terrain_map.error is not None:  # drawn per track: the field the tracks shift
            attrs["map_error_sha256"] = sha256(terrain_map.error)
    if truth is not None:
        attrs["truth_sha256"] = io.truth_sha256(truth)
    return attrs


KEYS = (
    "tanjax_version",
    "git_commit",
    "jax_version",
    "numpy_version",
    "device_count",
    "device_kind",
    "process_count",
    "map_heights_sha256",
    "map_error_sha256",
    "truth_sha256",
    "wall_s",
    "compile_s",
    "resumed_at_track",
)


def line(path, attrs):
    """Provenance of one results file as one printable line (what `tanjax report` shows)."""
    a = {k: attrs[k] for k in KEYS if k in attrs}
    if not a:
        return f"{path}: no provenance recorded"
    short = lambda k: str(a.get(k, "-"))[:16]
    num = lambda k: float(a.get(k, float("nan")))
    git = f" (git {a['git_commit']})" if a.get("git_commit") else ""
    resumed = f", resumed at track {int(a['resumed_at_track'])}" if int(a.get("resumed_at_track", 0)) else ""
    error = f", map error sha256 {short('map_error_sha256')}" if "map_error_sha256" in a else ""
    return (
        f"{path}: tanjax {a.get('tanjax_version', '?')}{git}; jax {a.get('jax_version', '?')}, "
        f"numpy {a.get('numpy_version', '?')}; {a.get('device_count', '?')} x {a.get('device_kind', '?')}, "
        f"{a.get('process_count', 1)} process(es); map heights sha256 {short('map_heights_sha256')}{error}, "
        f"truth sha256 {short('truth_sha256')}; wall {num('wall_s'):.1f} s, compile {num('compile_s'):.1f} s{resumed}"
    )
