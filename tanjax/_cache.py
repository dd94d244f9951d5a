"""The persistent compilation cache: every compiled program is kept on disk, so a second
process of the same shape loads it instead of compiling (XLA's compile dominates a run's
start-up).

On by default, in `$XDG_CACHE_HOME/tanjax/jax` (`~/.cache/tanjax/jax` without it).
`TANJAX_COMPILE_CACHE` overrides: `0`, `off`, `false` or `no` switch it off; any other value
is the cache directory. `JAX_COMPILATION_CACHE_DIR`, when set, wins (JAX reads it itself).
"""

import os
from pathlib import Path

_OFF = ("0", "off", "false", "no")


def default_dir() -> Path:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "tanjax" / "jax"


def configure(enabled=True):
    """Point JAX's persistent compilation cache at tanjax's directory (`enabled`, and the
    environment not switching it off), or switch it off; returns the directory in use, or
    None when off. Sets configuration only: no JAX backend is started."""
    import jax

    setting = os.environ.get("TANJAX_COMPILE_CACHE", "").strip()
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        path = os.environ["JAX_COMPILATION_CACHE_DIR"]
    elif not enabled or setting.lower() in _OFF:
        path = None
    else:
        path = setting or str(default_dir())
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_enable_compilation_cache", path is not None)
    return None if path is None else Path(path)
