import os
import shutil
import tempfile
from pathlib import Path

# The suite compiles each of its programs once: a persistent compilation cache in a directory
# of its own, fresh for each session and shared by pytest-xdist's workers (they inherit the
# environment of the process that made it) and the processes the tests start, so a program
# another test compiled is loaded, not compiled again. tests/test_compile_cache.py tests the
# cache in directories of its own.
_SUITE_CACHE = "TANJAX_SUITE_COMPILE_CACHE"
_MADE_CACHE = _SUITE_CACHE not in os.environ
if _MADE_CACHE:
    os.environ[_SUITE_CACHE] = tempfile.mkdtemp(prefix="tanjax-suite-jax-")
os.environ["TANJAX_COMPILE_CACHE"] = os.environ[_SUITE_CACHE]

# One CPU device per process: each device compiles its own copy of a program, and a track's
# bits do not depend on the device count (tests/test_compile_cache.py runs the small config
# in a process of two devices against one device here), so the suite's two workers compile each program
# once instead of twice. An explicit device count in XLA_FLAGS wins.
if "xla_force_host_platform_device_count" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=1"

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

# A small end-to-end scenario shared by the engine, CLI and notebook tests: one compiled
# shape (the engine compile dominates their run time), 96 s on a 12 km fractal map with
# odometer, barometer and TERCOM fixes every 16 s.
SMALL_CONFIG = """
[terrain]
source = "fractal"
size_km = 12.0
cell_m = 30.0
sigma_t_m = 60.0
correlation_length_m = 800.0
seed = 5

[scenario]
waypoint_frame = "north_east_m"
waypoints = [[0.0, -2500.0], [0.0, 2500.0]]
loop = false
duration_s = 96.0
imu_rate_hz = 50.0
tercom_margin_m = 800.0

[imu]
grade = "paper_low"

[filter]
rate_hz = 1.0

[tercom]
profile_length = 16
fix_interval_samples = 16
window_cells = 10

[aiding]
baro = [[0.0, 96.0]]
odometer = [[0.0, 96.0]]
tercom = [[0.0, 96.0]]

[monte_carlo]
n_tracks = 6
seed = 11
chunk_size = 4

[output]
path = "small.h5"
"""


# The small scenario lengthened to 240 s over 8 km, for statistics after convergence (the
# point-mass filter against the bound: tests/test_bound.py, experiments/pmf_efficiency.py).
LONG_SMALL_OVERRIDES = [
    "scenario.duration_s=240.0",
    "scenario.waypoints=[[0.0, -4000.0], [0.0, 4000.0]]",
    "aiding.baro=[[0.0, 240.0]]",
    "aiding.odometer=[[0.0, 240.0]]",
    "aiding.tercom=[[0.0, 240.0]]",
]


@pytest.fixture(scope="session")
def small_config_path(tmp_path_factory):
    p = tmp_path_factory.mktemp("config") / "small.toml"
    p.write_text(SMALL_CONFIG)
    return p


@pytest.fixture(scope="session")
def small_config(small_config_path):
    from tanjax.config import load_config

    return load_config(small_config_path)


@pytest.fixture(scope="session")
def small_truth(small_config):
    from tanjax import simulate_truth

    return simulate_truth(small_config)


@pytest.fixture(scope="session")
def results_file(small_config_path, tmp_path_factory):
    """The small config run through the command line to a results file (6 tracks)."""
    from tanjax import cli

    out = tmp_path_factory.mktemp("cli") / "small.h5"
    assert cli.main(["run", str(small_config_path), "--out", str(out), "--quiet"]) == 0
    return out


@pytest.fixture
def cache_environment(tmp_path, monkeypatch):
    """This process with no TANJAX_COMPILE_CACHE and an empty XDG cache (the setting is read
    where `configure` is called); the suite's cache back afterwards."""
    monkeypatch.delenv("TANJAX_COMPILE_CACHE")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    yield monkeypatch
    monkeypatch.undo()
    from tanjax import _cache

    assert _cache.configure() == Path(os.environ[_SUITE_CACHE])


def pytest_unconfigure(config):
    if _MADE_CACHE:  # the session's process that made it (not an xdist worker)
        shutil.rmtree(os.environ[_SUITE_CACHE], ignore_errors=True)
