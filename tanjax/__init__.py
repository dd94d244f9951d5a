"""tanjax: batch Monte Carlo simulation of map-aided inertial navigation for land vehicles."""

import os

# Both CPU cores as two JAX devices, so the engine shards tracks over them (docs/architecture.md, "Dispatch").
# An explicit device count in XLA_FLAGS wins; accelerators are unaffected.
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={os.cpu_count() or 1}"
    ).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from tanjax import _cache  # noqa: E402

_cache.configure()  # the persistent compilation cache, on unless TANJAX_COMPILE_CACHE=0 (tanjax/_cache.py)
compile_cache_dir = _cache.directory  # the directory in use, None when off

__version__ = "0.1.0"

from tanjax import earth, filter, ins, metrics, rotations, scenario, sensors, tan, terrain  # noqa: E402
from tanjax.config import Config, ConfigError, load_config  # noqa: E402
from tanjax.engine import Results, run, simulate_truth  # noqa: E402
from tanjax.ins import NavState, strapdown  # noqa: E402

__all__ = [
    "Config",
    "ConfigError",
    "NavState",
    "Results",
    "__version__",
    "earth",
    "filter",
    "ins",
    "load_config",
    "metrics",
    "rotations",
    "run",
    "scenario",
    "sensors",
    "simulate_truth",
    "strapdown",
    "tan",
    "terrain",
]
