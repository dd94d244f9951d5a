"""Consistency of a config as the engine runs it: converged count, (e/sigma)^2 N/E/D over the
statistics window for ALL tracks (diverged included), the accepted TERCOM fixes' error
(mean, its standard error with the tracks as clusters, rms) and their normalised error e^T R^-1 e.

    python experiments/consistency.py CONFIG [CONFIG ...] [--tracks N] [--seed S] [--set k=v ...]
"""

import argparse
import sys

import numpy as np

import tanjax
from tanjax import cli, engine, metrics, report


def consistency(res):
    """A dict of the run's consistency figures (see the module doc)."""
    out = res.output
    c = report.consistency_of(res)
    w = metrics.window_mask(res.time_s, res.summary.window_s)
    acc = np.asarray(out.fix_accepted)
    fe = np.asarray(out.fix_err)[acc]  # [m, 2]
    fix_mean = metrics.fix_error_mean(out.fix_err, acc)
    row = {
        "tracks": res.n_tracks,
        "converged": res.summary.n_converged,
        "nees_mean": c.nees_ned,
        "nees_median": c.median_nees_ned,
        "fix_nis": c.fix_nis,
        "reacquired": c.n_reacquired,
        "mean_abs": np.abs(out.pos_err[:, w]).reshape(-1, 3).mean(axis=0),
        "n_fix": fix_mean.n_fixes,
        "fix_mean": fix_mean.mean_ne_m,
        "fix_se": fix_mean.se_ne_m,
        "fix_rms": np.sqrt(np.mean(fe**2, axis=0)) if len(fe) else np.full(2, np.nan),
        "fix_attempts": int(np.sum(np.asarray(out.fix_checks)[..., 0])),
    }
    return row


def line(name, r):
    f = lambda a: "/".join(f"{x:.2f}" for x in a)
    s = (
        f"| {name} | {r['converged']}/{r['tracks']} | {f(r['nees_mean'])} | {f(r['nees_median'])} | "
        f"{f(r['mean_abs'])} | {r['n_fix']}/{r['fix_attempts']} | {f(r['fix_mean'])} | {f(r['fix_se'])} | "
        f"{f(r['fix_rms'])} |"
    )
    return s + f" {r['fix_nis']:.2f} | {r['reacquired']} |"


HEAD = (
    "| run | converged | mean (e/s)^2 N/E/D | median (e/s)^2 N/E/D | mean abs err N/E/D m (all) | fixes acc/att | "
    "fix mean err N/E m | fix s.e. (tracks) N/E | fix rms N/E m | fix NIS | re-acq |"
)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("configs", nargs="+")
    ap.add_argument("--tracks", type=int, default=50)
    ap.add_argument("--seed", type=int)
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    ap.add_argument("--name", default="")
    args = ap.parse_args(argv)
    configs = [(path, tanjax.load_config(path, overrides=args.overrides)) for path in args.configs]
    print(HEAD)
    print("|" + "---|" * (HEAD.count("|") - 1))
    for path, cfg in configs:
        res = engine.run(cfg, n_tracks=args.tracks, seed=args.seed)
        name = (args.name + " " if args.name else "") + path.rsplit("/", 1)[-1].removesuffix(".toml")
        print(line(name + (f" s{args.seed}" if args.seed is not None else ""), consistency(res)), flush=True)


if __name__ == "__main__":
    sys.exit(cli.exit_status(main, "consistency.py"))
