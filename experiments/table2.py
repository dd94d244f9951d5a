"""Reproduce the paper's Table 2: run the six configs of configs/table2/ and print the
table next to the paper's values (markdown), also written to OUT/table2.md and .csv.

    python experiments/table2.py [--tracks N] [--method tercom,pmf,sitan] [--cases a,b] [--configs DIR]
                                 [--set k=v] [--out DIR] [--figures]

With several methods, each case runs once per method (tan.method) and the table has one
row per case and method.
"""

import argparse
import sys
from pathlib import Path

import tanjax
from tanjax import cli, io, report

ROOT = Path(__file__).resolve().parents[1]

# Sönmez & Bingöl, Table 2: converged tracks of 100, mean N/E/D errors (m) of the
# converged tracks over the TERCOM window.
PAPER = {
    "with_odometer": ("With Odometer", 100, 30.5, 41.5, 22.5),
    "without_odometer": ("Without Odometer", 94, 72.8, 56.1, 21.2),
    "terrain1_low_imu": ("Terrain-1 with low performance IMU", 55, 107.4, 85.8, 10.9),
    "terrain2_low_imu": ("Terrain-2 with low performance IMU", 98, 65.5, 42.4, 10.13),
    "terrain1_high_imu": ("Terrain-1 with high performance IMU", 100, 30.5, 8.9, 3.16),
    "terrain2_high_imu": ("Terrain-2 with high performance IMU", 100, 24.7, 13.7, 2.4),
}


def comparison(rows):
    """Markdown table: tanjax (converged / tracks, mean N/E/D) beside the paper, with the
    filter's consistency over all tracks and the efficiency RMSE / PCRB; rows are (case,
    method, Summary, metrics.Consistency)."""
    head = [
        "case",
        "method",
        "converged (paper)",
        "N mean m (paper)",
        "E mean m (paper)",
        "D mean m (paper)",
        "CEP50 m",
        "mean (e/σ)² N / E, all tracks",
        "RMSE/PCRB N / E",
    ]
    body = []
    for name, method, s, c in rows:
        label, conv, n, e, d = PAPER[name]
        m, eff = s.mean_abs_error_ned_m, report.efficiency(s)
        body.append(
            [
                label,
                method,
                f"{s.n_converged}/{s.n_tracks} ({conv}/100)",
                f"{m[0]:.1f} ({n})",
                f"{m[1]:.1f} ({e})",
                f"{m[2]:.1f} ({d})",
                f"{s.cep50_m:.1f}",
                f"{c.nees_ned[0]:.2f} / {c.nees_ned[1]:.2f}",
                f"{eff[0]:.1f} / {eff[1]:.1f}",
            ]
        )
    return report.markdown(head, body)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, help="tracks per case (default: each config's, 100)")
    ap.add_argument("--out", default=str(ROOT / "results" / "table2"), help="results directory")
    ap.add_argument("--figures", action="store_true", help="also draw each case's figures into OUT/figures")
    ap.add_argument("--method", default="tercom", help="terrain-aiding methods, comma-separated (tercom, pmf, sitan)")
    ap.add_argument("--cases", default=",".join(PAPER), help="cases, comma-separated (default: all six)")
    ap.add_argument(
        "--configs", default=str(ROOT / "configs" / "table2"), help="the cases' configs (configs/realistic: map error)"
    )
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="override in every case")
    args = ap.parse_args(argv)
    out = Path(args.out)
    methods = args.method.split(",")
    cases = args.cases.split(",")
    unknown = [c for c in cases if c not in PAPER]
    if unknown:
        raise cli.UsageError(f"--cases: {unknown[0]!r} is not a Table 2 case (one of {', '.join(PAPER)})")
    # every config read before the first run: bad input writes nothing
    configs = [
        (name, method, tanjax.load_config(Path(args.configs) / f"{name}.toml", [f"tan.method={method}", *args.set]))
        for name in cases
        for method in methods
    ]
    rows, files = [], []
    for name, method, cfg in configs:
        n = args.tracks or cfg.monte_carlo.n_tracks
        path = out / (f"{name}.h5" if methods == ["tercom"] else f"{name}_{method}.h5")
        world = tanjax.simulate_truth(cfg)
        with io.ResultsWriter(path, cfg, n, cfg.monte_carlo.seed) as writer:
            res = tanjax.run(cfg, world, n_tracks=n, writer=writer, keep_output=False, progress=True)
            writer.finish(res)
        print(f"{name} ({method}): {res.summary.n_converged}/{n} converged", file=sys.stderr)
        rows.append((name, method, res.summary, report.consistency_of(io.read_results(path))))
        files.append(path)
    table = comparison(rows)
    print(table)
    (out / "table2.md").write_text(
        table + "\n\n" + report.table([(str(p), s) for p, (_, _, s, _) in zip(files, rows)]) + "\n"
    )
    label = (lambda n, m: n) if methods == ["tercom"] else (lambda n, m: f"{n}_{m}")
    (out / "table2.csv").write_text(report.csv([(label(n, m), s) for n, m, s, _ in rows]) + "\n")
    if args.figures:
        report.figures(files, out / "figures")
    return 0


if __name__ == "__main__":
    sys.exit(cli.exit_status(main, "table2.py"))
