"""`tanjax` command line: run, report, scenario, terrain, sweep.

Bad input (a missing file, bad TOML, an unknown key, a value out of range, a waypoint off
the map, a damaged map or results file) is one line on stderr naming the file, key and
value, exit status 2, and nothing written: every such error is a `tanjax._errors.InputError`,
raised before any work that writes, and `main` is the one place that reports it. Any other
exception is a bug and keeps its traceback.
"""

import argparse
import contextlib
import dataclasses
import os
import sys
from pathlib import Path

from tanjax._errors import InputError

EXIT_BAD_INPUT = 2


class UsageError(InputError):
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
    existing = next(a for a in (parent, *parent.parents, Path(".")) if a.exists())
    if not existing.is_dir():
        raise UsageError(f"{flag} {path}: {existing} is not a directory")
    if not os.access(existing, os.W_OK | os.X_OK):
        raise UsageError(f"{flag} {path}: {existing} is not writable")
    return p


def _distributed(args):
    """Join a multi-process run (`--coordinator`, `--num-processes`, `--process-id`): every
    device of every process then serves the run. True on the process that writes."""
    given = [args.coordinator is not None, args.num_processes is not None, args.process_id is not None]
    if not any(given):
        return True
    if not all(given):
        raise UsageError("run: --coordinator, --num-processes and --process-id go together")
    if args.num_processes < 1:
        raise UsageError(f"run: --num-processes {args.num_processes}: must be >= 1")
    if args.resume and args.num_processes > 1:
        raise UsageError("run: --resume runs in one process (a multi-process run restarts from the start)")
    if not 0 <= args.process_id < args.num_processes:
        raise UsageError(f"run: --process-id {args.process_id}: must be in 0 .. {args.num_processes - 1}")
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # cross-process gathers on CPU
    jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)
    return args.process_id == 0


def _flag(value, section, key, flag):
    """A flag that stands for a config key, validated as that key (None: not given)."""
    from tanjax.config import check_value

    return None if value is None else check_value(section, key, value, f"{flag} ({section}.{key})")


def cmd_run(args):
    import tanjax
    from tanjax import engine, io, report

    n = _flag(args.tracks, "monte_carlo", "n_tracks", "--tracks")
    seed = _flag(args.seed, "monte_carlo", "seed", "--seed")
    writes = _distributed(args)  # before anything starts JAX
    config = _load(args)
    if args.no_compile_cache:
        config = config.replace(monte_carlo=dataclasses.replace(config.monte_carlo, compile_cache=False))
    n = config.monte_carlo.n_tracks if n is None else n
    seed = config.monte_carlo.seed if seed is None else seed
    out = _out_path(args.out or config.output.path)
    if not Path(out).is_absolute() and args.out is None:
        out = Path.cwd() / out
    world = tanjax.simulate_truth(config)  # also switches the compilation cache as the config says
    if args.verbose:
        where = tanjax.compile_cache_dir()
        print(f"compilation cache: {where if where else 'off'}", file=sys.stderr)
    engine.make_schedule(config, world.truth, world.terrain_map)  # its checks, before anything is written
    writer = (
        io.ResultsWriter(out, config, n, seed, world.terrain_map, world.truth, args.resume, keep_part=True)
        if writes
        else None
    )
    with writer or contextlib.nullcontext():
        resumed = writer.tracks_done if writes else 0
        if resumed:
            print(f"resuming {writer.part}: tracks 0 .. {resumed - 1} of {n} are done", file=sys.stderr)
        elif args.resume:
            print(f"no partial run in {writer.part}: running from the start", file=sys.stderr)
        results = tanjax.run(
            config,
            world,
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
    from tanjax import io, provenance, report

    if args.sweep:
        from tanjax import sweep

        return sweep.report(args.sweep, figures=args.figures)
    if not args.results:
        raise UsageError("report: give RESULTS.h5 files or --sweep DIR")
    loaded = [io.read_summary(p) for p in args.results]
    rows = [(str(p), s) for p, s in zip(args.results, loaded)]
    print(report.csv(rows) if args.csv else report.table(rows))
    if not args.csv:  # the consistency of the filter over the window, all tracks; then the provenance
        print()
        print(report.consistency_table([(str(p), report.consistency_of(io.read_results(p))) for p in args.results]))
        print()
        for p in args.results:
            print(provenance.line(p, io.read_provenance(p)))
    if args.figures:
        written = report.figures(args.results, _figures_dir(args.figures))
        for w in written:
            print(f"wrote {w}")
    return 0


def _figures_dir(path):
    """Check that figures can be written into the directory `path` before any work is done."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UsageError(f"--figures {path}: is not a directory")
    return p


def cmd_scenario(args):
    import tanjax
    from tanjax import io, plots, scenario

    if not (args.out or args.figures):
        raise UsageError("scenario: give --out TRUTH.h5 and/or --figures DIR")
    config = _load(args)
    out = _out_path(args.out) if args.out else None
    figures = _figures_dir(args.figures) if args.figures else None
    world = tanjax.simulate_truth(config)
    truth = world.truth
    print(scenario.scenario_summary(truth, world.ground, config.scenario.sensor_height_m).describe())
    if out:
        io.write_truth(out, truth, config.text)
        print(f"wrote {out} ({truth.f_b.shape[0]} IMU samples at {1 / float(truth.dt):g} Hz)")
    if figures:
        for path in plots.scenario_figures(truth, world.ground, config.scenario, figures):
            print(f"wrote {path}")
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
    p.add_argument("-v", "--verbose", action="store_true", help="say where compiled programs are cached")
    p.add_argument(
        "--no-compile-cache",
        action="store_true",
        help="compile afresh, keep nothing on disk (as monte_carlo.compile_cache = false)",
    )
    p.add_argument(
        "--resume", action="store_true", help="continue a killed run from its part file (.OUT.part) if there is one"
    )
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

    p = sub.add_parser("scenario", help="build the truth trajectory and errorless IMU; draw the route")
    p.add_argument("config")
    p.add_argument("--out", help="truth file (HDF5)")
    p.add_argument("--figures", metavar="DIR", help="draw the route on the map, the pitch and the terrain profile")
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


def exit_status(command, prog="tanjax"):
    """command()'s exit status; the one place where bad input (an InputError) becomes one
    line `PROG: error: ...` on stderr and exit status 2 (the experiments' scripts call it too)."""
    try:
        return command()
    except InputError as e:
        print(f"{prog}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT


def main(argv=None):
    """Run a command: bad input is one `tanjax: error: ...` line and exit 2 (`exit_status`)."""
    args = parser().parse_args(argv)
    try:
        return exit_status(lambda: args.func(args))
    except KeyboardInterrupt:
        print("tanjax: interrupted (a run continues with --resume from its last completed chunk)", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
