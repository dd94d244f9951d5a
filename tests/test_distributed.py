"""A run over several processes (`jax.distributed`): the same results as one process."""

import os
import socket
import subprocess
import sys

import numpy as np

import tanjax
from tanjax import engine, io


def _free_port():
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def test_two_processes_give_the_one_process_results(tmp_path, small_config_path, small_config, small_truth):
    """Two processes with one CPU device each form one two-device mesh: each runs its half
    of the chunk, the halves are gathered (gloo) and process 0 alone writes the file, bit
    for bit the file of an ordinary in-process run."""
    out = tmp_path / "r.h5"
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=1")
    address = f"localhost:{_free_port()}"
    cmd = [
        sys.executable,
        "-m",
        "tanjax.cli",
        "run",
        str(small_config_path),
        "--tracks",
        "6",
        "--out",
        str(out),
        "--quiet",
        "--coordinator",
        address,
        "--num-processes",
        "2",
        "--process-id",
    ]
    procs = [
        subprocess.Popen(cmd + [str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        for i in range(2)
    ]
    logs = [p.communicate(timeout=600)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], logs
    assert f"wrote {out}" in logs[0] and "wrote" not in logs[1]
    assert sorted(x.name for x in tmp_path.iterdir()) == ["r.h5"]

    ref = tanjax.run(small_config, small_truth, n_tracks=6)
    got = io.read_results(out)
    for name in engine.TrackOutput._fields:
        np.testing.assert_array_equal(getattr(got, name), getattr(ref.output, name), err_msg=name)
    np.testing.assert_array_equal(got.converged, ref.stats.converged)
