"""Table-2-style summaries of results files (markdown or CSV) and the report figures."""

import csv as _csv
import io as _io
from pathlib import Path

import numpy as np

COLUMNS = (
    "run",
    "tracks",
    "converged",
    "north_mean_m",
    "east_mean_m",
    "down_mean_m",
    "north_rms_m",
    "east_rms_m",
    "down_rms_m",
    "cep50_m",
    "cep90_m",
    "window_s",
    "north_rmse_over_pcrb",
    "east_rmse_over_pcrb",
    "down_rmse_over_pcrb",
)


def efficiency(s):
    """RMSE / PCRB per axis over the window [3]: the rms error of the converged tracks over
    the rms of the posterior Cramér–Rao bound (1 for an efficient estimator; NaN: no bound)."""
    return np.asarray(s.rms_error_ned_m) / np.asarray(s.bound_rms_ned_m)


def _row(label, s):
    m, r = np.asarray(s.mean_abs_error_ned_m), np.asarray(s.rms_error_ned_m)
    w = np.asarray(s.window_s)
    return [
        label,
        s.n_tracks,
        s.n_converged,
        *(f"{x:.1f}" for x in m),
        *(f"{x:.1f}" for x in r),
        f"{s.cep50_m:.1f}",
        f"{s.cep90_m:.1f}",
        f"{w[0]:g}-{w[1]:g}",
        *(f"{x:.3g}" for x in efficiency(s)),
    ]


def markdown(head, body):
    """A padded markdown table of header cells and rows of string cells."""
    widths = [max([len(h), *(len(b[i]) for b in body)]) for i, h in enumerate(head)]
    fmt = lambda cells: "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"
    return "\n".join([fmt(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(fmt, body)])


def table(rows):
    """Markdown table of (label, Summary) pairs: means over converged tracks, as Table 2,
    and the efficiency RMSE / PCRB per axis (`efficiency`)."""
    head = [
        "run",
        "tracks",
        "converged",
        "N mean (m)",
        "E mean (m)",
        "D mean (m)",
        "N rms (m)",
        "E rms (m)",
        "D rms (m)",
        "CEP50 (m)",
        "CEP90 (m)",
        "window (s)",
        "N RMSE/PCRB",
        "E RMSE/PCRB",
        "D RMSE/PCRB",
    ]
    return markdown(head, [[str(c) for c in _row(label, s)] for label, s in rows])


def csv(rows):
    """The same table as CSV with machine-readable column names."""
    buf = _io.StringIO()
    w = _csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for label, s in rows:
        w.writerow(_row(label, s))
    return buf.getvalue().rstrip("\n")


def consistency_table(rows):
    """Markdown table of (label, metrics.Consistency) pairs: the filter's honesty."""
    head = ["run", "mean (e/s)^2 N", "E", "D", "median N", "E", "D", "accepted fixes", "fix NIS (2)", "re-acquired"]
    f = lambda x: f"{x:.2f}"
    body = [
        [label, *map(f, c.nees_ned), *map(f, c.median_nees_ned), str(c.n_fixes), f(c.fix_nis), str(c.n_reacquired)]
        for label, c in rows
    ]
    return markdown(head, body)


def consistency_of(res):
    """metrics.Consistency of a run (engine.Results) or a results file read back (io.ResultsFile)."""
    from tanjax import metrics

    out = getattr(res, "output", res)
    return metrics.consistency(
        out.pos_err,
        out.pos_sigma,
        res.time_s,
        res.summary.window_s,
        out.fix_accepted,
        out.fix_nis,
        out.fix_reacquired,
    )


def figures(paths, out_dir):
    """Draw the paper's figures for each results file into out_dir and, for several files, a
    figure comparing their horizontal errors (`plots.plot_horizontal_comparison`); returns
    the files."""
    from tanjax import io, plots
    from tanjax._atomic import atomic_path

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written, runs = [], []
    for path in paths:
        res = io.read_results(path)
        stem = Path(path).stem
        written += plots.results_figures(res, out_dir, stem)
        runs.append((stem, res))
    if len(runs) > 1:
        written.append(out_dir / "comparison_horizontal_error.png")
        with atomic_path(written[-1]) as tmp:
            plots.plot_horizontal_comparison(runs).savefig(tmp, format="png", dpi=120)
    return written
