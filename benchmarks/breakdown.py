"""Where a track-step goes: the quickstart pipeline with its pieces taken away one at a time.

    python benchmarks/breakdown.py                 # 1,000 tracks of the --quick scenario
    python benchmarks/breakdown.py --tracks 10000 --full

Each row is `benchmarks/engine.py`'s own worker (a fresh process, the compile outside the
timing) on the same config with more switched off: TERCOM, then the odometer, then the
barometer (the filter then only predicts). The difference between two rows is the cost of
the piece removed, per track-step (one IMU step of one track); the last row is what is left:
the IMU's noise, the strapdown, the filter's prediction, the output records and the host
transfers. Of these, the IMU noise is then timed alone (`sensors.noise_block`, the engine's
draw of an epoch's normals, over the tracks sharded on every device, as the engine runs
it); `benchmarks/ins_throughput.py` times the strapdown alone. Figures are printed, nothing
is asserted.
"""

import argparse
import importlib.util
import os
from pathlib import Path

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("engine_benchmark", HERE / "engine.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

STEPS = [
    ("the full pipeline", []),
    ("without TERCOM", ["aiding.tercom=[]"]),
    ("and without the odometer", ["aiding.odometer=[]"]),
    ("and without the barometer (the filter only predicts)", ["aiding.baro=[]"]),
]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=bench.DEFAULT_CONFIG)
    ap.add_argument("--tracks", type=int, default=1000)
    ap.add_argument("--full", action="store_true", help="the whole 650 s quickstart, not --quick's 256 s")
    ap.add_argument("--repeats", type=int, default=1, help="timed runs per row (the best is kept)")
    args = ap.parse_args()
    args.config, args.seed = args.config.resolve(), 0
    base = [] if args.full else list(bench.QUICK["overrides"])
    print(
        f"{args.config.name}, {args.tracks:,} tracks, overrides {' '.join(base) or '-'}; load {os.getloadavg()[0]:.1f}"
    )
    rows, sets = [], list(base)
    for name, more in STEPS:
        sets += more
        args.set = list(sets)
        r = bench._spawn(args, "tanjax", args.tracks)
        ns = r["t_run"] / (r["n"] * r["steps"]) * 1e9
        rows.append((name, ns, r["t_compile"], r["rss_mib"], r["load"]))
        print(f"  {name}: {ns:.0f} ns/track-step, compile {r['t_compile']:.1f} s", flush=True)
    print("\n| pipeline | ns/track-step | the piece removed costs | compile s | peak RSS MiB | load |")
    print("|---|---:|---:|---:|---:|---:|")
    for i, (name, ns, comp, rss, load) in enumerate(rows):
        piece = f"{rows[i - 1][1] - ns:.0f}" if i else ""
        print(f"| {name} | {ns:.0f} | {piece} | {comp:.1f} | {rss:.0f} | {load:.1f} |")
    print(f"\nthe IMU noise alone: {_noise_ns(args):.0f} ns/track-step")


def _noise_ns(args, epochs=64):
    """ns per track-step of the engine's IMU noise draw (an epoch of normals per call, as
    `engine._step._strapdown` draws them), the tracks sharded over every device."""
    import time

    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding, PartitionSpec

    import tanjax
    from tanjax import engine, sensors

    config = tanjax.load_config(args.config, args.set)
    schedule = engine.compile_tracks(config, tanjax.simulate_truth(config))[0].schedule
    shape = schedule.epoch
    dim = sensors.imu_noise_dim(shape.imu_terms)
    sharding = NamedSharding(Mesh(np.array(jax.devices()), ("tracks",)), PartitionSpec("tracks"))
    keys = jax.device_put(engine.track_keys(0, 0, args.tracks), sharding)
    n = shape.imu_per_epoch
    draw = jax.jit(jax.vmap(lambda k, e: sensors.noise_block(k, e * n, n, dim), (0, None)))
    jax.block_until_ready(draw(keys, 0))
    t0 = time.perf_counter()
    for e in range(epochs):
        out = draw(keys, e)
    jax.block_until_ready(out)
    return (time.perf_counter() - t0) / (epochs * n * args.tracks) * 1e9


if __name__ == "__main__":
    main()
