"""The persistent compilation cache: every compiled program is kept on disk, so a second
process of the same shape loads it instead of compiling (XLA's compile dominates a run's
start-up).

On by default, in `$XDG_CACHE_HOME/tanjax/jax` (`~/.cache/tanjax/jax` without it). Three
opt-outs, any one of which switches it off: the environment (`TANJAX_COMPILE_CACHE=0`, `off`,
`false` or `no`; `1`, `on`, `true` or `yes` is the default directory, any other value is the
directory), the config (`[monte_carlo] compile_cache = false`) and the command line
(`tanjax run --no-compile-cache`). `JAX_COMPILATION_CACHE_DIR`, when set, names the directory
(JAX reads it itself). Every program is kept, however short its compile (JAX's default keeps
those over 1 s; `JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS` still sets it). The directory is
kept under `MAX_BYTES`: when it has grown past that, the least recently written programs are
removed when the cache is switched on.
"""

import os
from pathlib import Path

_OFF = ("0", "off", "false", "no")
_ON = ("", "1", "on", "true", "yes")
MAX_BYTES = 2 * 2**30  # a quickstart run writes ~2 MB; a test suite's worth of shapes ~0.3 GB
_SUFFIX = "-cache"  # JAX's file name for a compiled program (and "-atime" beside it with eviction)

_current: Path | None = None  # the directory in use, None when off


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tanjax" / "jax"


def directory() -> Path | None:
    """The cache directory in use, or None when the cache is off."""
    return _current


def configure(enabled=True):
    """Switch JAX's persistent compilation cache on in tanjax's directory (`enabled` and the
    environment not switching it off), or off; returns the directory in use, or None when
    off. Sets configuration only (no JAX backend is started); call it where no program is
    compiling, since a change resets JAX's cache."""
    global _current
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    setting = os.environ.get("TANJAX_COMPILE_CACHE", "").strip()
    if not enabled or setting.lower() in _OFF:
        path = None
    elif "JAX_COMPILATION_CACHE_DIR" in os.environ:
        path = Path(os.environ["JAX_COMPILATION_CACHE_DIR"])
    else:
        path = default_dir() if setting.lower() in _ON else Path(setting)
    if path == _current and jax.config.jax_enable_compilation_cache == (path is not None):
        return path
    compilation_cache.reset_cache()  # JAX decides at its first compile; this lets it decide again
    jax.config.update("jax_compilation_cache_dir", None if path is None else str(path))
    jax.config.update("jax_enable_compilation_cache", path is not None)
    if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
        # every program, not only those over JAX's default 1 s: the truth's and the run's
        # small ones cost ~4 s of a warm quickstart run when compiled (loaded: ~0.3 s)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    _current = path
    if path is not None:
        prune(path)
    return path


def prune(path: Path, max_bytes: int = MAX_BYTES) -> int:
    """Remove the least recently written programs until the directory holds at most
    max_bytes of them (nothing when it already does); returns the bytes removed."""
    try:
        entries = [(e, e.stat()) for e in Path(path).iterdir() if e.name.endswith(_SUFFIX)]
    except OSError:  # not there yet, or not readable: JAX reports what it cannot write
        return 0
    total, removed = sum(st.st_size for _, st in entries), 0
    for entry, st in sorted(entries, key=lambda e: e[1].st_mtime):
        if total - removed <= max_bytes:
            break
        try:
            entry.unlink()
            removed += st.st_size
        except OSError:  # another process removed it first
            pass
    return removed
