"""The persistent compilation cache (tanjax/_cache.py): off by default, in the XDG cache
directory with TANJAX_COMPILE_CACHE=1, and reused there by a second process."""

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
    first = _run(tmp_path, TANJAX_COMPILE_CACHE="1")
    assert first["dir"] == str(tmp_path / "tanjax" / "jax") and first["hits"] == 0
    assert any((tmp_path / "tanjax" / "jax").iterdir())  # the program was written
    second = _run(tmp_path, TANJAX_COMPILE_CACHE="1")
    assert second["hits"] >= 1


def test_cache_is_off_by_default_and_can_be_given_a_directory(tmp_path):
    assert _run(tmp_path) == {"dir": None, "hits": 0}
    assert not (tmp_path / "tanjax").exists()
    where = tmp_path / "elsewhere"
    assert _run(tmp_path, TANJAX_COMPILE_CACHE=str(where))["dir"] == str(where)
    assert any(where.iterdir())
