"""The persistent compilation cache (tanjax/_cache.py): on by default in the XDG cache
directory, reused by a second process (the engine's programs on every device, the same
results), switched off by the environment (the config and the command line: tests/test_cli.py),
and kept under its size limit. The suite itself runs with a cache of its own (tests/conftest.py);
each test here starts processes of its own or restores the setting."""

import json
import os
import subprocess
import sys

import h5py
import jax
import numpy as np
import pytest

import tanjax
from tanjax import _cache, engine, io

# A fresh process runs the command line and counts JAX's persistent-cache hits and misses
# (a miss is a program compiled and written).
_RUN = """
import collections, json, sys, jax
from tanjax import cli
events = collections.Counter()
jax.monitoring.register_event_listener(lambda event, **kw: events.update([event.rsplit("/", 1)[-1]]))
assert cli.main(sys.argv[1:]) == 0
print(json.dumps({"hits": events["cache_hits"], "misses": events["cache_misses"]}))
"""


def _python(tmp_path, program, *args):
    """Run `program` in a fresh process with the default setting and XDG_CACHE_HOME=tmp_path,
    on two CPU devices (tanjax's default on two cores; the suite runs on one)."""
    environ = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "TANJAX_", "XLA_FLAGS"))}
    environ.update(XDG_CACHE_HOME=str(tmp_path), XLA_FLAGS="--xla_force_host_platform_device_count=2")
    out = subprocess.run([sys.executable, "-c", program, *args], env=environ, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "setting, where",
    [("0", None), ("off", None), ("False", None), ("no", None), ("1", "xdg"), ("yes", "xdg"), ("on", "xdg")]
    + [("elsewhere", "elsewhere")],
)
def test_the_environment_switches_it_off_or_names_the_directory(tmp_path, cache_environment, setting, where):
    if setting == "elsewhere":
        setting = str(tmp_path / "elsewhere")
    cache_environment.setenv("TANJAX_COMPILE_CACHE", setting)
    expected = {None: None, "xdg": tmp_path / "xdg" / "tanjax" / "jax", "elsewhere": tmp_path / "elsewhere"}[where]
    assert _cache.configure() == expected == tanjax.compile_cache_dir()
    assert _cache.configure(enabled=False) is None  # the config's or the command line's opt-out wins
    assert jax.config.jax_enable_compilation_cache is False


def test_on_by_default_a_second_run_loads_every_engine_program_and_gives_the_same_bits(
    small_config_path, small_config, small_truth, tmp_path
):
    """With the default setting the programs go to the XDG cache. The engine compiles one
    program per device (the devices' threads compile at once); the second process finds
    every program the first one compiled or loaded (nothing compiled), and its tracks are
    bit for bit the first run's, and an in-process run's on the suite's one device (a track's
    bits do not depend on the device count: every device runs the same single-device program
    on its slice)."""
    outs = [tmp_path / "first.h5", tmp_path / "second.h5"]
    args = [["run", str(small_config_path), "--out", str(o), "--quiet"] for o in outs]
    first = _python(tmp_path, _RUN, *args[0])
    assert any((tmp_path / "tanjax" / "jax").iterdir())
    second = _python(tmp_path, _RUN, *args[1])
    # init and block per device (two here) and the bound, at least (tanjax keeps every
    # program, however short its compile), each written once; the first process also loads
    # what it wrote where it compiles a program twice
    assert first["misses"] >= 5
    assert second == {"hits": first["hits"] + first["misses"], "misses": 0}
    with h5py.File(outs[0]) as a, h5py.File(outs[1]) as b:
        for name in ("error/pos_ned_m", "sigma/pos_ned_m", "fixes/error_ne_m"):
            np.testing.assert_array_equal(a[name][...], b[name][...])
    assert int(io.read_provenance(outs[0])["device_count"]) == 2
    one_device = tanjax.run(small_config, small_truth, devices=jax.devices()[:1]).output
    two_devices = io.read_results(outs[0])
    for name in engine.TrackOutput._fields:
        np.testing.assert_array_equal(getattr(two_devices, name), getattr(one_device, name), err_msg=name)


def test_prune_removes_the_least_recently_written_programs_down_to_the_limit(tmp_path):
    for i, size in enumerate([300, 200, 100, 400]):  # written at times 0, 1, 2, 3
        p = tmp_path / f"jit_f{i}-{i:04x}-cache"
        p.write_bytes(b"x" * size)
        os.utime(p, (i, i))
    (tmp_path / "jit_f0-0000-atime").write_bytes(b"t" * 8)  # not a program: never counted or removed
    assert _cache.prune(tmp_path, max_bytes=1000) == 0  # 1,000 bytes: at the limit, kept
    assert _cache.prune(tmp_path, max_bytes=600) == 500  # the two oldest (300 + 200) go
    assert sorted(p.name for p in tmp_path.iterdir()) == ["jit_f0-0000-atime", "jit_f2-0002-cache", "jit_f3-0003-cache"]
    assert _cache.prune(tmp_path / "absent") == 0
