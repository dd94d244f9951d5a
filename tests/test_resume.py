"""`tanjax run --resume` after a real kill: a run SIGKILLed at about half way resumes from
its last completed chunk and gives a results file equal, dataset by dataset and bit for
bit, to an uninterrupted run; a part file of another config is refused in one line. And
the provenance every results file carries, printed by `tanjax report`.

The killed and the resumed runs are processes of their own (they load the programs the
uninterrupted run compiled from the suite's compilation cache); the uninterrupted run they are
compared with runs in this process, through the same command-line entry point.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from tanjax import cli, io

ROOT = Path(__file__).resolve().parents[1]
N_TRACKS = 16
ARGS = ["--quiet", "--tracks", str(N_TRACKS), "--set", "monte_carlo.chunk_size=2"]  # chunks of 2 tracks per device
TIMING = ("wall_s", "compile_s", "resumed_at_track")  # the attributes that differ between the runs


def _cli(*argv):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen(
        [sys.executable, "-m", "tanjax.cli", *argv], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _tracks_done(part):
    """attrs['tracks_done'] of a part file another process is writing (None while it cannot be read)."""
    try:
        with h5py.File(part, "r", locking=False) as f:
            return int(f.attrs["tracks_done"])
    except (OSError, KeyError):
        return None


def _datasets(path):
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()]) if isinstance(obj, h5py.Dataset) else None)
        attrs = {k: v for k, v in f.attrs.items() if k not in TIMING}
        summary = dict(f["summary"].attrs)
    return out, attrs, summary


def _same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and a.tobytes() == b.tobytes()


@pytest.fixture(scope="module")
def killed_and_resumed(small_config_path, tmp_path_factory):
    """(resumed file, uninterrupted file, tracks done when killed, resume stderr)."""
    d = tmp_path_factory.mktemp("resume")
    out, whole = d / "r.h5", d / "whole.h5"
    part = out.parent / f".{out.name}.part"
    assert cli.main(["run", str(small_config_path), "--out", str(whole), *ARGS]) == 0
    proc = _cli("run", str(small_config_path), "--out", str(out), *ARGS)
    done, deadline = None, time.monotonic() + 600
    while proc.poll() is None and time.monotonic() < deadline:
        done = _tracks_done(part)
        if done is not None and done >= N_TRACKS // 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed half way: " + proc.stderr.read()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL and not out.exists() and part.exists()
    killed_at = _tracks_done(part)
    assert N_TRACKS // 2 <= killed_at < N_TRACKS
    resumed = _cli("run", str(small_config_path), "--out", str(out), *ARGS, "--resume")
    _, err = resumed.communicate(timeout=600)
    assert resumed.returncode == 0, err
    assert out.exists() and not part.exists()
    return out, whole, killed_at, err


def test_killed_run_resumes_to_the_bits_of_an_uninterrupted_run(killed_and_resumed):
    out, whole, killed_at, err = killed_and_resumed
    assert f"tracks 0 .. {killed_at - 1} of {N_TRACKS} are done" in err
    (a, a_attrs, a_sum), (b, b_attrs, b_sum) = _datasets(out), _datasets(whole)
    assert (
        sorted(a) == sorted(b) and len(a) == 22
    )  # every dataset: the fixes' NIS, reasons, re-acquisitions, tan/ and the bound too
    assert [name for name in a if not _same_bits(a[name], b[name])] == []
    assert sorted(a_sum) == sorted(b_sum) and all(_same_bits(a_sum[k], b_sum[k]) for k in a_sum)
    assert a_attrs.keys() == b_attrs.keys() and all(str(a_attrs[k]) == str(b_attrs[k]) for k in a_attrs)
    assert int(io.read_provenance(out)["resumed_at_track"]) == killed_at
    assert int(io.read_provenance(whole)["resumed_at_track"]) == 0


def test_a_part_file_of_another_config_is_refused(killed_and_resumed, small_config_path, tmp_path, capsys):
    out = tmp_path / "r.h5"
    part = out.parent / f".{out.name}.part"
    with h5py.File(killed_and_resumed[0], "r") as src, h5py.File(part, "w") as f:  # a stale part of the same run
        for k, v in src.attrs.items():
            f.attrs[k] = v
        f.attrs["tracks_done"] = 4
    argv = ["run", str(small_config_path), "--out", str(out), *ARGS, "--resume", "--set", "output.divergence_m=250"]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(part) in err[0] and "a partial run of a different config" in err[0]
    assert "this run: output.divergence_m = 250" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == [part.name]  # left as it was, nothing else written


def test_provenance_is_recorded_and_reported(killed_and_resumed, capsys):
    import jax

    out, whole = killed_and_resumed[:2]
    p = io.read_provenance(out)
    assert p["jax_version"] == jax.__version__ and p["numpy_version"] == np.__version__
    assert int(p["device_count"]) == len(jax.devices()) and str(p["device_kind"]).startswith("cpu")
    assert len(p["map_heights_sha256"]) == 64 and len(p["truth_sha256"]) == 64
    assert float(p["wall_s"]) > 0 and float(p["compile_s"]) > 0  # the resumed process compiled or loaded its programs
    assert cli.main(["report", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[-1].startswith(f"{out}: tanjax ") and p["truth_sha256"][:16] in lines[-1]
    assert f"resumed at track {int(p['resumed_at_track'])}" in lines[-1]


def test_truth_hash_matches_the_truth_file(small_config_path, small_truth, tmp_path):
    truth = small_truth.truth
    path = tmp_path / "t.h5"
    io.write_truth(path, truth)
    with h5py.File(path, "r") as f:
        stored = f.attrs["truth_sha256"]
    assert stored == io.truth_sha256(io.read_truth(path)) == io.truth_sha256(truth)
