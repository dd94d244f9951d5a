"""Strapdown INS throughput: nanoseconds per track-step of `tanjax.strapdown` under vmap.

Float64, 100 Hz, 1 Hz output (decimation 100), the track axis sharded over every CPU core
(one XLA host device per core, `jax.sharding.Mesh` + `NamedSharding`). Each track has its
own IMU record, time-major [T, N, 6] (vmap in_axes=1, which the scan reads in place).
Compilation and a warm-up call are excluded; the figure is the best wall time of --repeats
calls, per track-step; "CPU ns" is the process CPU time (all threads) per track-step, which
on a shared machine shows what the wall time would be with the cores to ourselves
(wall ~ CPU / devices).

    python benchmarks/ins_throughput.py [--tracks 1 100 1000 10000] [--repeats 5] [--variants]

--variants adds, at the largest track count: the bare `ins.step` scan (no decimation, no
output), a batch-first [N, T, 6] record (in_axes=0) and one IMU record shared by all tracks
(in_axes=None, the engine's case: truth shared, noise per track); and, for scale, the
numba-compiled single-track integration loop of python-ins (`pip install tanjax[bench]`),
the same kind of mechanization, per step.
"""

import argparse
import os


def _parse():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--tracks", type=int, nargs="+", default=[1, 100, 1000, 10000])
    p.add_argument("--devices", type=int, default=os.cpu_count(), help="XLA host devices (default: CPU cores)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--track-steps", type=float, default=5e6, help="work per timed call (tracks x steps)")
    p.add_argument("--variants", action="store_true")
    return p.parse_args()


ARGS = _parse()
# Must precede the first jax import: one host device per core.
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={ARGS.devices}"

import functools  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding, PartitionSpec  # noqa: E402

import tanjax  # noqa: E402,F401  (enables float64)
from tanjax import earth, ins, rotations  # noqa: E402

DT = 0.01
DECIMATION = 100
LAT0, LON0, H0 = 0.7, 0.2, 300.0


def _mesh(n_tracks):
    devices = jax.devices()
    n_dev = max(d for d in range(1, len(devices) + 1) if n_tracks % d == 0)
    return Mesh(np.array(devices[:n_dev]), ("tracks",))


def _inputs(n_tracks, n_steps, mesh, layout):
    """Per-track initial states and a random-motion IMU record, created on the devices."""
    track = NamedSharding(mesh, PartitionSpec("tracks"))
    imu_spec = {
        "time_major": PartitionSpec(None, "tracks"),
        "batch_first": PartitionSpec("tracks"),
        "shared": PartitionSpec(),
    }[layout]
    imu_shape = {"time_major": (n_steps, n_tracks, 6), "batch_first": (n_tracks, n_steps, 6), "shared": (n_steps, 6)}[
        layout
    ]
    g = float(earth.gravity(LAT0, H0))

    @functools.partial(jax.jit, out_shardings=(track, NamedSharding(mesh, imu_spec)))
    def make(key):
        k_att, k_imu = jax.random.split(key)
        att = 0.1 * jax.random.normal(k_att, (n_tracks, 3))
        nav = ins.NavState(
            jnp.full(n_tracks, LAT0),
            jnp.full(n_tracks, LON0),
            jnp.full(n_tracks, H0),
            jnp.zeros((n_tracks, 3)).at[:, 0].set(10.0),
            rotations.rotvec_exp(att),
        )
        noise = jax.random.normal(k_imu, imu_shape) * jnp.array([0.5, 0.5, 0.5, 0.05, 0.05, 0.05])
        return nav, noise + jnp.array([0.0, 0.0, -g, 0.0, 0.0, 0.0])

    return make(jax.random.key(0))


def _strapdown_fn(mesh, layout):
    run = functools.partial(ins.strapdown, dt=DT, decimation=DECIMATION)
    in_axes = {"time_major": 1, "batch_first": 0, "shared": None}[layout]
    return jax.jit(jax.vmap(run, in_axes=(0, in_axes)), out_shardings=NamedSharding(mesh, PartitionSpec("tracks")))


def _step_loop_fn(mesh):
    def run(nav, imu):
        def body(nav, sample):
            return ins.step(nav, sample[:3], sample[3:], DT), None

        return jax.lax.scan(body, nav, imu)[0]

    return jax.jit(jax.vmap(run, in_axes=(0, 1)), out_shardings=NamedSharding(mesh, PartitionSpec("tracks")))


def _time(fn, args, repeats):
    """Best wall time and best process CPU time (all threads) of `repeats` calls."""
    jax.block_until_ready(fn(*args))  # compile + warm-up
    wall = cpu = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        wall, cpu = min(wall, time.perf_counter() - t0), min(cpu, time.process_time() - c0)
    return wall, cpu


def _pyins_ns_per_step(n_steps=100_000):
    """python-ins' numba strapdown kernel on one track (lat/lon in degrees, increments)."""
    from pyins import _numba_integrate

    rng = np.random.default_rng(0)
    g = float(earth.gravity(LAT0, H0))
    dv = (np.array([0.0, 0.0, -g]) + 0.5 * rng.standard_normal((n_steps, 3))) * DT
    theta = 0.05 * rng.standard_normal((n_steps, 3)) * DT

    def run():
        lla = np.zeros((n_steps + 1, 3))
        lla[0] = np.degrees(LAT0), np.degrees(LON0), H0
        vel = np.zeros((n_steps + 1, 3))
        vel[0, 0] = 10.0
        mat = np.zeros((n_steps + 1, 3, 3))
        mat[0] = np.eye(3)
        t0 = time.perf_counter()
        _numba_integrate.integrate(np.full(n_steps, DT), lla, vel, mat, theta, dv, 0, True)
        return time.perf_counter() - t0

    run()  # numba compile
    return min(run() for _ in range(ARGS.repeats)) / n_steps * 1e9


def _steps_for(n_tracks):
    n = int(min(100_000, max(1_000, ARGS.track_steps // n_tracks)))
    return n - n % DECIMATION


def main():
    print(
        f"jax {jax.__version__}, {len(jax.devices())} CPU devices, float64, dt = {DT} s, "
        f"output every {DECIMATION} steps; best of {ARGS.repeats}"
    )
    print(f"{'case':<34}{'tracks':>8}{'devices':>9}{'steps':>9}{'ns/track-step':>15}{'CPU ns':>14}")

    def report(case, n_tracks, fn_maker, layout):
        n_steps = _steps_for(n_tracks)
        mesh = _mesh(n_tracks)
        args = _inputs(n_tracks, n_steps, mesh, layout)
        wall, cpu = _time(fn_maker(mesh), args, ARGS.repeats)
        ns, cpu_ns = (x / (n_tracks * n_steps) * 1e9 for x in (wall, cpu))
        print(f"{case:<34}{n_tracks:>8}{mesh.size:>9}{n_steps:>9}{ns:>15.1f}{cpu_ns:>14.1f}", flush=True)

    for n_tracks in ARGS.tracks:
        report("strapdown, IMU [T, N, 6]", n_tracks, lambda m: _strapdown_fn(m, "time_major"), "time_major")
    if ARGS.variants:
        n_tracks = max(ARGS.tracks)
        report("bare ins.step scan, [T, N, 6]", n_tracks, _step_loop_fn, "time_major")
        report("strapdown, IMU [N, T, 6]", n_tracks, lambda m: _strapdown_fn(m, "batch_first"), "batch_first")
        report("strapdown, shared IMU [T, 6]", n_tracks, lambda m: _strapdown_fn(m, "shared"), "shared")
        try:
            ns = _pyins_ns_per_step()
        except ImportError:
            print("python-ins not installed: no comparison (pip install tanjax[bench])")
        else:
            print(f"{'python-ins numba loop (1 core)':<34}{1:>8}{1:>9}{100_000:>9}{ns:>15.1f}{'':>14}")


if __name__ == "__main__":
    main()
