"""Does the point-mass filter reach the posterior Cramér–Rao bound after convergence
(Bergman's result)? RMSE / PCRB N/E of the PMF's own posterior at its fix attempts, and of
the filter's estimate at every output epoch, over the second half of a run, converged tracks.

    python experiments/pmf_efficiency.py [--tracks 128] [--config FILE] [--t0 120]
                                         [--set section.key=value ...]

Default scenario: the tests' small fractal map (sigma_T 60 m, correlation length 800 m,
30 m cells), lengthened to 240 s over 8 km (tests/conftest.py LONG_SMALL_OVERRIDES), the
low-grade IMU with odometer and barometer, tan.method = "pmf". The standard error of each
ratio is from the spread of the per-track mean squares (the delta method).
"""

import argparse
import sys
import time
import tomllib
from pathlib import Path

import numpy as np

import tanjax
from tanjax.config import apply_overrides, from_dict

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from conftest import LONG_SMALL_OVERRIDES, SMALL_CONFIG  # noqa: E402


def ratio_with_error(per_track_ms, bound_rms):
    """RMSE / bound [2] and its standard error from the per-track mean squares [n, 2]."""
    mse = per_track_ms.mean(axis=0)
    se_mse = per_track_ms.std(axis=0, ddof=1) / np.sqrt(per_track_ms.shape[0])
    ratio = np.sqrt(mse) / bound_rms
    return ratio, 0.5 * ratio * se_mse / mse


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tracks", type=int, default=128)
    ap.add_argument("--config", default=None, help="a config file (default: the long small scenario)")
    ap.add_argument("--t0", type=float, default=120.0, help="start of the statistics (s)")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    a = ap.parse_args()
    if a.config is None:
        data = apply_overrides(tomllib.loads(SMALL_CONFIG), LONG_SMALL_OVERRIDES)
    else:
        data = tomllib.loads(Path(a.config).read_text())
    cfg = from_dict(apply_overrides(data, ["tan.method=pmf", *a.overrides]))
    t0 = time.perf_counter()
    res = tanjax.run(cfg, n_tracks=a.tracks)
    o, c = res.output, res.stats.converged
    window = (a.t0, res.time_s[-1])
    eff = tanjax.metrics.posterior_efficiency(
        o.tan_posterior, res.fix_time_s, c, res.bound.pos_sigma, res.time_s, window
    )
    pmf, se = ratio_with_error(eff.track_mean_sq_ne_m2, eff.bound_rms_ne_m)
    w = tanjax.metrics.window_mask(res.time_s, window)
    bound = tanjax.metrics.bound_rms(res.bound.pos_sigma, res.time_s, window)[:2]
    filt, se_f = ratio_with_error(np.mean(o.pos_err[c][:, w, :2] ** 2, axis=1), bound)
    at = tanjax.metrics.window_mask(res.fix_time_s, window) & (res.fix_time_s <= res.time_s[-1])
    nees = np.nanmean((o.tan_posterior[c][:, at, :2] / o.tan_posterior[c][:, at, 2:4]) ** 2, axis=(0, 1))
    print(
        f"{a.tracks} tracks ({time.perf_counter() - t0:.0f} s), {c.sum()} converged, t >= {a.t0:g} s:\n"
        f"  PMF posterior at {eff.n_attempts} attempts: RMSE {eff.rmse_ne_m[0]:.2f} / {eff.rmse_ne_m[1]:.2f} m,"
        f" PCRB {eff.bound_rms_ne_m[0]:.2f} / {eff.bound_rms_ne_m[1]:.2f} m, RMSE/PCRB N {pmf[0]:.2f} +- {se[0]:.2f},"
        f" E {pmf[1]:.2f} +- {se[1]:.2f}; mean (e/sigma)^2 N/E {nees[0]:.2f} / {nees[1]:.2f}\n"
        f"  filter at every output epoch: RMSE/PCRB N {filt[0]:.2f} +- {se_f[0]:.2f}, E {filt[1]:.2f} +- {se_f[1]:.2f}"
        f" (fixes handed over {np.mean(o.fix_accepted[:, at]):.2f})",
        flush=True,
    )


if __name__ == "__main__":
    main()
