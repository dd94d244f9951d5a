"""Scaling: ns per track-step and peak RSS of the engine from 1 to 100,000 tracks.

    python benchmarks/scaling.py                       # --quick scenario, 1 .. 100,000 tracks
    python benchmarks/scaling.py --tracks 1,100,10000 --out scaling.png

Each size is `benchmarks/engine.py`'s own worker (a fresh process: its peak RSS is its own;
the compile outside the timing) on the --quick scenario (256 s of the quickstart, TERCOM from
64 s). The engine runs chunks of `monte_carlo.chunk_size` tracks per device, so past one
chunk the memory should stay flat while the tracks grow. Prints a table and draws the figure
(`benchmarks/scaling.png` by default). Figures are printed, nothing is asserted.
"""

import argparse
import importlib.util
import os
from pathlib import Path

HERE = Path(__file__).resolve().parent
_spec = importlib.util.spec_from_file_location("engine_benchmark", HERE / "engine.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=bench.DEFAULT_CONFIG)
    ap.add_argument("--tracks", default="1,10,100,1000,10000,100000")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--out", type=Path, default=HERE / "scaling.png")
    args = ap.parse_args()
    args.config, args.seed, args.repeats = args.config.resolve(), 0, 1
    args.set = list(bench.QUICK["overrides"]) + args.set
    print(f"{args.config.name}, overrides {' '.join(args.set)}; load at start {os.getloadavg()[0]:.1f}")
    rows = []
    for n in (int(x) for x in args.tracks.split(",")):
        r = bench._spawn(args, "tanjax", n)
        r["ns"] = r["t_run"] / (r["n"] * r["steps"]) * 1e9
        rows.append(r)
        print(f"  {n:,} tracks: {r['ns']:.0f} ns/track-step, peak RSS {r['rss_mib']:.0f} MiB", flush=True)
    print("\n| tracks | ns/track-step | tracks/s | run s | compile s | peak RSS MiB | chunks | load |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['n']:,} | {r['ns']:.0f} | {r['n'] / r['t_run']:.1f} | {r['t_run']:.1f} | {r['t_compile']:.1f} "
            f"| {r['rss_mib']:.0f} | {r['n_chunks']} x {r['chunk']} | {r['load']:.1f} |"
        )
    _figure(rows, args.out)
    print(f"wrote {args.out}")


def _figure(rows, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = [r["n"] for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    a.loglog(n, [r["ns"] for r in rows], "o-")
    a.set(xlabel="tracks", ylabel="ns per track-step", title="time per IMU step of one track")
    b.semilogx(n, [r["rss_mib"] / 1024 for r in rows], "o-")
    b.set(xlabel="tracks", ylabel="peak RSS (GiB)", title="peak memory of the process", ylim=(0, None))
    for ax in (a, b):
        ax.grid(True, which="both", alpha=0.3)
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
