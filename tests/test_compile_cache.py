"""The persistent compilation cache (tanjax/_cache.py): on by default in the XDG cache
directory, reused by a second process, and switched off by TANJAX_COMPILE_CACHE=0."""

import json
import os
import subprocess
import sys

# A fresh process compiles one small program and reports the cache directory in use and
# the persistent-cache hits JAX records (its own monitoring event).
_PROGRAM = """
import json, jax, jax.numpy as jnp
import tanjax
hits = []
jax.monitoring.register_event_listener(lambda event, **kw: hits.append(event) if event.endswith("cache_hits") else None)
jax.block_until_ready(jax.jit(lambda x: jnp.sin(x) @ x.T)(jnp.ones((8, 8))))
where = tanjax.compile_cache_dir
print(json.dumps({"dir": None if where is None else str(where), "hits": len(hits)}))
"""


def _run(tmp_path, **env):
    environ = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE", "TANJAX_"))}
    # Cache every program, however fast its compile (JAX's default keeps those over 1 s).
    environ.update(XDG_CACHE_HOME=str(tmp_path), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **env)
    out = subprocess.run([sys.executable, "-c", _PROGRAM], env=environ, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_second_process_reuses_the_first_ones_compiled_program(tmp_path):
    first = _run(tmp_path)
    assert first["dir"] == str(tmp_path / "tanjax" / "jax") and first["hits"] == 0
    assert any((tmp_path / "tanjax" / "jax").iterdir())  # the program was written
    second = _run(tmp_path)
    assert second["hits"] >= 1


def test_cache_can_be_switched_off(tmp_path):
    off = _run(tmp_path, TANJAX_COMPILE_CACHE="0")
    assert off == {"dir": None, "hits": 0}
    assert not (tmp_path / "tanjax").exists()
