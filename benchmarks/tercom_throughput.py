"""TERCOM throughput: fixes per second for a batch of tracks (jitted, warm-up excluded, float64).

    python benchmarks/tercom_throughput.py [--tracks 1000] [--length 64] [--window 20] [--repeats 5]

Each track's profile is a curving N-sample INS track on a 400 x 400 rough map, offset from
the truth by a random fractional shift; one call correlates all tracks (jax.vmap) over the
full +/- W cell window (the filter sigma is wide, so the k-sigma ellipse masks nothing),
with the filter's position-velocity covariance as the engine passes it (velocity sigma 3
m/s: every drift hypothesis of `tercom.drift_search_cells` is admitted), for each metric
and, for the msd metrics, the drift search off (0) and at 1 and 3 cells per segment.
Timed on one device and sharded over all local devices (tanjax splits the CPU into one
device per core). Prints figures, asserts nothing about time.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from tanjax import terrain
from tanjax.tan import Profile, TercomConfig, tercom_fix


def rough_map(shape=(400, 400), corr_cells=3.0, std_m=40.0, seed=0):
    z = np.random.default_rng(seed).standard_normal(shape)
    ky, kx = np.fft.fftfreq(shape[0])[:, None], np.fft.fftfreq(shape[1])[None, :]
    h = np.fft.ifft2(np.fft.fft2(z) * np.exp(-2 * (np.pi * corr_cells) ** 2 * (kx**2 + ky**2))).real
    return terrain.metric_map(500.0 + std_m * h / h.std(), np.deg2rad(39.9), np.deg2rad(32.8), 30.0, 30.0)


def batch(m, tracks, n, seed=1):
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    row = 150.0 + 0.7 * k + 4 * np.sin(k / 9) + rng.uniform(-30, 30, (tracks, 1))
    col = 150.0 + 0.75 * k + 3 * np.cos(k / 7) + rng.uniform(-30, 30, (tracks, 1))
    off = rng.uniform(-15, 15, (tracks, 2))
    lat, lon = m.lat0 + row * m.dlat, m.lon0 + col * m.dlon
    h, _ = terrain.height(m, m.lat0 + (row + off[:, :1]) * m.dlat, m.lon0 + (col + off[:, 1:]) * m.dlon)
    h = h + rng.normal(0.0, 1.0, h.shape)
    z = jnp.zeros((tracks, n))
    prof = Profile(
        jnp.asarray(lat), jnp.asarray(lon), h, z, jnp.full(tracks, n, jnp.int32), jnp.zeros(tracks, jnp.int32)
    )
    P_pv = jnp.broadcast_to(jnp.diag(jnp.array([1000.0**2, 1000.0**2, 3.0**2, 3.0**2])), (tracks, 4, 4))
    return prof, P_pv, off


def timed(f, *args, repeats):
    jax.block_until_ready(f(*args))  # compile + warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        times.append(time.perf_counter() - t0)
    return min(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--length", type=int, default=64)
    ap.add_argument("--window", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    m = rough_map()
    prof, P_pv, off = batch(m, a.tracks, a.length)
    devices = jax.devices()
    print(
        f"{a.tracks} tracks, N = {a.length}, window +/- {a.window} cells, {jax.default_backend()} "
        f"({len(devices)} device(s)), dtype {prof.lat.dtype}"
    )
    rows = [("msd_demeaned", d) for d in (0, 1, 3)] + [("mad_demeaned", 0)] + [("msd", d) for d in (0, 1)]
    fix = jax.vmap(lambda m, pr, pa, P_pv: tercom_fix(m, pr, pa, P_pv[:2, :2], P_pv, 1.0), in_axes=(None, 0, None, 0))
    f = jax.jit(fix, static_argnums=2)
    for metric, drift in rows:
        params = TercomConfig(
            profile_length=a.length, window_cells=a.window, metric=metric, drift_search_cells=drift
        ).params()
        t1 = timed(f, m, prof, params, P_pv, repeats=a.repeats)
        line = f"  {metric:13s} drift {drift}: 1 device: {a.tracks / t1:9.0f} fixes/s ({t1 * 1e3:7.1f} ms)"
        if len(devices) > 1 and a.tracks % len(devices) == 0:
            shard = NamedSharding(Mesh(np.array(devices), ("tracks",)), PartitionSpec("tracks"))
            prof_s, P_s = jax.device_put((prof, P_pv), shard)
            tn = timed(f, m, prof_s, params, P_s, repeats=a.repeats)
            line += f"   {len(devices)} devices: {a.tracks / tn:9.0f} fixes/s ({tn * 1e3:7.1f} ms)"
        fx = f(m, prof, params, P_pv)
        err = np.abs(np.asarray(fx.shift) - off)[np.asarray(fx.accepted)]
        line += f"   accepted {np.mean(fx.accepted):.1%}, max |shift error| {err.max():.3f} cells"
        print(line)


if __name__ == "__main__":
    main()
