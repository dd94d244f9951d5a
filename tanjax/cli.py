"""`tanjax` command line: run, report, scenario, terrain, sweep.

Bad input (a missing file, bad TOML, an unknown key, a value out of range, a waypoint off
the map) is one line on stderr naming the file, key and value, exit status 2, and nothing
written.
"""

import argparse
import contextlib
import sys
from pathlib import Path

EXIT_BAD_INPUT = 2


class UsageError(ValueError):
    """Bad command-line input that is not a config problem."""


def _load(args):
    from tanjax.config import load_config

    return load_config(args.config, overrides=args.set or ())


def _out_path(path, flag="--out"):
    """Check that a result can be written at `path` before any work is done."""
    p = Path(path)
    parent = p.parent if str(p.parent) else Path(".")
    if p.exists() and p.is_dir():
        raise UsageError(f"{flag} {path}: is a directory")
    if parent.exists() and not parent.is_dir():
        raise UsageError(f"{flag} {path}: {parent} is not a directory")
    return p


def _distributed(args):
    """Join a multi-process run (`--coordinator`, `--num-processes`, `--process-id`): every
    device of every process then serves the run. True on the process that writes."""
    given = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if not any(given):
        return True
    if not all(given):
        raise UsageError("run: --coordinator, --num-processes and --process-id go together")
    if not 0 <= args.process_id < args.num_processes:
        raise UsageError(f"run: --process-id {args.process_id}: must be in 0 .. {args.num_processes - 1}")
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # cross-process gathers on CPU
    jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    return args.process_id == 0


def cmd_run(args):
    import tanjax
    from tanjax import io, report

    writes = _distributed(args)
    config = _load(args)
    n = args.tracks if args.tracks is not None else config.monte_carlo.n_tracks
    seed = args.seed if args.seed is not None else config.monte_carlo.seed
    out = _out_path(args.out or config.output.path)
    if not Path(out).is_absolute() and args.out is None:
        out = Path.cwd() / out
    truth, terrain_map = tanjax.simulate_truth(config, return_map=True)
    with io.ResultsWriter(out, config, n, seed) if writes else contextlib.nullcontext() as writer:
        results = tanjax.run(
            config,
            truth=truth,
            terrain_map=terrain_map,
            n_tracks=n,
            seed=seed,
            writer=writer,
            keep_output=False,
            progress=writes and not args.quiet,
        )
        if writes:
            writer.finish(results)
    if writes:
        print(report.table([(str(out), results.summary)]))
        print(f"wrote {out}")
    return 0


def cmd_report(args):
    from tanjax import io, report

    if args.sweep:
        from tanjax import sweep

        return sweep.report(args.sweep, figures=args.figures)
    if not args.results:
        raise UsageError("report: give RESULTS.h5 files or --sweep DIR")
    loaded = [io.read_summary(p) for p in args.results]
    rows = [(str(p), s) for p, s in zip(args.results, loaded)]
    print(report.csv(rows) if args.csv else report.table(rows))
    if not args.csv:  # the consistency of the filter over the window, all tracks
        print()
        print(report.consistency_table([(str(p), report.consistency_of(io.read_results(p))) for p in args.results]))
    if args.figures:
        written = report.figures(args.results, args.figures)
        for w in written:
            print(f"wrote {w}")
    return 0


def cmd_scenario(args):
    import tanjax
    from tanjax import io, scenario

    config = _load(args)
    out = _out_path(args.out)
    truth, terrain_map = tanjax.simulate_truth(config, return_map=True)
    io.write_truth(out, truth, config.text)
    print(scenario.scenario_summary(truth, terrain_map, config.scenario.sensor_height_m).describe())
    print(f"wrote {out} ({truth.f_b.shape[0]} IMU samples at {1 / float(truth.dt):g} Hz)")
    return 0


def cmd_terrain(args):
    from tanjax import terrain

    m = terrain.open_map(args.map)
    if args.action == "info":
        print(terrain.describe(m))
        return 0
    if not args.out:
        raise UsageError("terrain plot: --out FILE.png is required")
    out = _out_path(args.out)
    terrain.plot_terrain(m, out)
    print(f"wrote {out}")
    return 0


def cmd_sweep(args):
    from tanjax import sweep

    return sweep.run_sweep(args.sweep, args.out, progress=not args.quiet, overrides=args.set or ())


def parser():
    ap = argparse.ArgumentParser(prog="tanjax", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="run a Monte Carlo study from a config")
    p.add_argument("config")
    p.add_argument("--tracks", type=int, help="number of tracks (overrides monte_carlo.n_tracks)")
    p.add_argument("--seed", type=int, help="root seed (overrides monte_carlo.seed)")
    p.add_argument("--out", help="results file (overrides output.path)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a config key")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    g = p.add_argument_group("multi-process (every process runs the same command; process 0 writes)")
    g.add_argument("--coordinator", metavar="HOST:PORT", help="address of process 0's coordinator")
    g.add_argument("--num-processes", type=int, metavar="N")
    g.add_argument("--process-id", type=int, metavar="I")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("report", help="summarise results files (a Table-2-style table)")
    p.add_argument("results", nargs="*")
    p.add_argument("--csv", action="store_true", help="CSV instead of markdown")
    p.add_argument("--figures", metavar="DIR", help="also draw the figures into DIR")
    p.add_argument("--sweep", metavar="DIR", help="report a sweep directory")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("scenario", help="build the truth trajectory and errorless IMU")
    p.add_argument("config")
    p.add_argument("--out", required=True, help="truth file (HDF5)")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE")
    p.set_defaults(func=cmd_scenario)

    p = sub.add_parser("terrain", help="inspect an elevation map")
    p.add_argument("action", choices=("info", "plot"))
    p.add_argument("map", help="map file (.h5, .dt0/.dt1/.dt2, .tif) or a source name (jacksboro)")
    p.add_argument("--out", help="figure file for plot")
    p.set_defaults(func=cmd_terrain)

    p = sub.add_parser("sweep", help="run a parameter sweep")
    p.add_argument("sweep")
    p.add_argument("--out", required=True, help="sweep directory")
    p.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override a key at every point")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_sweep)
    return ap


def main(argv=None):
    args = parser().parse_args(argv)
    from tanjax.config import ConfigError
    from tanjax.io import FileFormatError
    from tanjax.scenario import ScenarioError
    from tanjax.terrain import TerrainError

    bad_input = (ConfigError, UsageError, FileNotFoundError, FileFormatError, ScenarioError, TerrainError)
    try:
        return args.func(args)
    except bad_input as e:
        msg = str(e) if not isinstance(e, FileNotFoundError) else f"{e.filename}: no such file"
        print(f"tanjax: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("tanjax: interrupted; nothing written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
