import os

# The suite compiles what it tests: no persistent compilation cache in this process or the
# processes it starts (tests/test_compile_cache.py tests the cache in processes of its own).
os.environ["TANJAX_COMPILE_CACHE"] = "0"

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
    where `configure` is called); the suite's setting (off) back afterwards."""
    monkeypatch.delenv("TANJAX_COMPILE_CACHE")
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    yield monkeypatch
    monkeypatch.undo()
    from tanjax import _cache

    assert _cache.configure() is None
