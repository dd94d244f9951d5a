"""The persistent compilation cache: every compiled program is kept on disk, so a second
process of the same shape loads it instead of compiling (XLA's compile dominates a run's
start-up).

Off by default: with it on, a process aborted once in JAX's cache write
(`compilation_cache.put_executable_and_time`) while the engine's per-device threads compiled
their programs at the same time, and a crash is worse than a slow start. `TANJAX_COMPILE_CACHE`
switches it on: `1`, `on`, `true` or `yes` for `$XDG_CACHE_HOME/tanjax/jax`
(`~/.cache/tanjax/jax` without it), any other value but `0`/`off`/`false`/`no` is the cache
directory. `JAX_COMPILATION_CACHE_DIR`, when set, wins (JAX reads it itself).
"""

import os
from pathlib import Path

_OFF = ("", "0", "off", "false", "no")
_ON = ("1", "on", "true", "yes")


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tanjax" / "jax"


def configure(enabled=True):
    """Point JAX's persistent compilation cache at tanjax's directory (`enabled` and the
    environment switching it on), or switch it off; returns the directory in use, or None
    when off. Sets configuration only: no JAX backend is started."""
    import jax

    setting = os.environ.get("TANJAX_COMPILE_CACHE", "").strip()
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        path = os.environ["JAX_COMPILATION_CACHE_DIR"]
    elif not enabled or setting.lower() in _OFF:
        path = None
    else:
        path = str(default_dir()) if setting.lower() in _ON else setting
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_enable_compilation_cache", path is not None)
    return None if path is None else Path(path)
