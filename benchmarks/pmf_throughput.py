"""Point-mass filter throughput: ns per grid-point update for a batch of tracks (jitted,
warm-up excluded, float64, one device).

    python benchmarks/pmf_throughput.py [--tracks 1000] [--n 32,64,128] [--repeats 3]

Each track holds an n x n grid on a 400 x 400 rough map (30 m cells) with a correlated
prior; one call runs `--steps` steps of every track (jax.vmap) in a loop, as the engine
runs them inside its scan (a lone call per step would time the allocation of its outputs,
not the arithmetic): the prediction by each blur
("direct": three 1-D passes of the truncated discrete Gaussian; "fft": a 2n x 2n real FFT
with its exact transfer function), the measurement update, the regrid, and the whole
sample (predict + update + regrid, as the engine runs it). Prints ns per grid point and
track (time / (tracks n^2)); asserts nothing about time.
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from tercom_throughput import timed  # benchmarks/ is the script's directory

from tanjax import terrain
from tanjax.tan import PmfConfig, pmf_init, pmf_predict, pmf_regrid, pmf_update


def rough_map(shape=(400, 400), corr_cells=3.0, std_m=40.0, seed=0):
    z = np.random.default_rng(seed).standard_normal(shape)
    ky, kx = np.fft.fftfreq(shape[0])[:, None], np.fft.fftfreq(shape[1])[None, :]
    h = np.fft.ifft2(np.fft.fft2(z) * np.exp(-2 * (np.pi * corr_cells) ** 2 * (kx**2 + ky**2))).real
    return terrain.metric_map(500.0 + std_m * h / h.std(), np.deg2rad(39.9), np.deg2rad(32.8), 30.0, 30.0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--n", default="32,64,128", help="grid sizes, comma-separated")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=10, help="steps per timed call")
    a = ap.parse_args()
    m = rough_map()
    height_var = jnp.nanvar(m.heights)  # once, as the engine's Params.terrain_height_var
    rng = np.random.default_rng(1)
    lat = m.lat0 + (200.0 + rng.uniform(-50, 50, a.tracks)) * m.dlat
    lon = m.lon0 + (200.0 + rng.uniform(-50, 50, a.tracks)) * m.dlon
    h = jnp.asarray(500.0 + rng.normal(0.0, 40.0, a.tracks))
    P = jnp.array([[150.0**2, 3000.0], [3000.0, 100.0**2]])
    Q = jnp.array([[4.0, 1.0], [1.0, 2.0]])
    print(f"{a.tracks} tracks, {jax.default_backend()} (1 device), ns per grid point and track")
    print(f"{'n':>5} {'predict direct':>15} {'predict fft':>12} {'update':>8} {'regrid':>8} {'sample':>8}")
    for n in (int(x) for x in a.n.split(",")):
        params = PmfConfig(grid_points=n).params()
        fft = params._replace(blur="fft")
        init = jax.jit(jax.vmap(lambda la, lo, p: pmf_init(la, lo, P, p), (0, 0, None)), static_argnums=2)
        states = init(lat, lon, params)

        def looped(step):
            """`--steps` steps of step(state, z, params) for every track, one jitted call."""
            batched = jax.vmap(step, (0, 0, None))
            run = lambda s, z, p: lax.fori_loop(0, a.steps, lambda i, s: batched(s, z, p), s)
            return jax.jit(run, static_argnums=2)

        pred = looped(lambda s, z, p: pmf_predict(s, 1e-6, 1e-6, Q, 1.0, p))
        upd = looped(lambda s, z, p: pmf_update(s, m, z, p, height_var))
        reg = looped(lambda s, z, p: pmf_regrid(s, p))
        full = looped(
            lambda s, z, p: pmf_regrid(pmf_update(pmf_predict(s, 1e-6, 1e-6, Q, 1.0, p), m, z, p, height_var), p)
        )
        per = 1e9 / (a.tracks * n * n * a.steps)
        row = [
            timed(pred, states, h, params, repeats=a.repeats),
            timed(pred, states, h, fft, repeats=a.repeats),
            timed(upd, states, h, params, repeats=a.repeats),
            timed(reg, states, h, params, repeats=a.repeats),
            timed(full, states, h, params, repeats=a.repeats),
        ]
        print(
            f"{n:>5} {row[0] * per:15.2f} {row[1] * per:12.2f} "
            f"{row[2] * per:8.2f} {row[3] * per:8.2f} {row[4] * per:8.2f}"
        )


if __name__ == "__main__":
    main()
