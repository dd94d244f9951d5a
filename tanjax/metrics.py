"""Monte Carlo statistics as the paper defines them: divergence, mean / RMS errors, CEP.

A track has diverged when its position error exceeds the threshold (300 m) in any axis;
the paper's mean N/E/D errors are means of |error| over the converged tracks and a time
window (the TERCOM window in Table 2). The per-track reductions (`track_stats`) are
computed chunk by chunk, so a summary never needs all tracks' time series at once.
"""

from typing import NamedTuple

import numpy as np


class TrackStats(NamedTuple):
    """Per-track reductions of the position error [n, K, 3] (estimate minus truth)."""

    converged: np.ndarray  # [n] bool
    mean_abs_ned_m: np.ndarray  # [n, 3] mean |error| over the statistics window
    mean_sq_ned_m2: np.ndarray  # [n, 3] mean error^2 over the statistics window
    final_horizontal_m: np.ndarray  # [n] horizontal error at the last output epoch


class Summary(NamedTuple):
    n_tracks: int
    n_converged: int
    mean_abs_error_ned_m: np.ndarray  # [3] over the converged tracks
    rms_error_ned_m: np.ndarray  # [3] over the converged tracks
    cep50_m: float  # median final horizontal error, all tracks
    cep90_m: float
    window_s: np.ndarray  # [2]
    bound_rms_ned_m: np.ndarray  # [3] the PCRB's rms over the window (NaN: no bound)


def window_mask(time_s, window_s):
    """Output epochs inside the closed window [t0, t1]."""
    t0, t1 = window_s
    return (time_s >= t0) & (time_s <= t1)


def track_stats(pos_err, time_s, window_s, divergence_m=300.0, convergence_window_s=0.0):
    """Reduce a chunk of position errors [n, K, 3] to per-track statistics.

    A track converged if |error| <= divergence_m in every axis at every output epoch of
    the last `convergence_window_s` seconds (0: the final epoch only).
    """
    pos_err = np.asarray(pos_err)
    time_s = np.asarray(time_s)
    tail = time_s >= time_s[-1] - convergence_window_s
    converged = np.all(np.abs(pos_err[:, tail, :]) <= divergence_m, axis=(1, 2))
    w = window_mask(time_s, window_s)
    if not w.any():
        raise ValueError(f"statistics window {tuple(window_s)} s holds no output epoch")
    e = pos_err[:, w, :]
    return TrackStats(
        converged,
        np.mean(np.abs(e), axis=1),
        np.mean(e**2, axis=1),
        np.hypot(pos_err[:, -1, 0], pos_err[:, -1, 1]),
    )


def concatenate(stats):
    """Join the TrackStats of several chunks."""
    return TrackStats(*(np.concatenate(parts) for parts in zip(*stats)))


def cep(horizontal_m, p=0.5):
    """Circular error probable: the p-quantile of horizontal radial errors."""
    return float(np.quantile(np.asarray(horizontal_m), p))


def bound_rms(sigma, time_s, window_s):
    """The rms of a bound's 1-sigma [K, 3] over the window: sqrt(mean sigma^2) [3]."""
    return np.sqrt(np.mean(np.asarray(sigma)[window_mask(np.asarray(time_s), window_s)] ** 2, axis=0))


def summarize(stats: TrackStats, window_s, bound_rms_ned_m=None) -> Summary:
    """Paper-style summary: counts, means over converged tracks, CEP over all tracks, and
    the bound's rms over the window (`bound_rms`) when there is one."""
    c = stats.converged
    if c.any():
        mean_abs = stats.mean_abs_ned_m[c].mean(axis=0)
        rms = np.sqrt(stats.mean_sq_ned_m2[c].mean(axis=0))
    else:
        mean_abs = rms = np.full(3, np.nan)
    return Summary(
        n_tracks=int(c.size),
        n_converged=int(c.sum()),
        mean_abs_error_ned_m=mean_abs,
        rms_error_ned_m=rms,
        cep50_m=cep(stats.final_horizontal_m, 0.5),
        cep90_m=cep(stats.final_horizontal_m, 0.9),
        window_s=np.asarray(window_s, dtype=float),
        bound_rms_ned_m=np.full(3, np.nan) if bound_rms_ned_m is None else np.asarray(bound_rms_ned_m, float),
    )


class Consistency(NamedTuple):
    """Does the filter's sigma tell the truth? Over the statistics window and ALL tracks
    (a diverged track is the filter's failure too); 1 for an honest filter."""

    nees_ned: np.ndarray  # [3] mean (e / sigma)^2 per axis
    median_nees_ned: np.ndarray  # [3]
    fix_nis: float  # mean e^T R^-1 e of the accepted fixes (2 dof: 2 when honest); NaN: none
    n_fixes: int  # accepted fixes
    n_reacquired: int  # searches re-opened by the integrity monitor


def consistency(pos_err, pos_sigma, time_s, window_s, fix_accepted, fix_nis, fix_reacquired) -> Consistency:
    """The Consistency of a run from its errors and sigmas [n, K, 3] and fix records [n, B]."""
    w = window_mask(np.asarray(time_s), window_s)
    z2 = ((np.asarray(pos_err)[:, w] / np.asarray(pos_sigma)[:, w]) ** 2).reshape(-1, 3)
    acc = np.asarray(fix_accepted, bool)
    nis = np.asarray(fix_nis)[acc]
    return Consistency(
        z2.mean(axis=0),
        np.median(z2, axis=0),
        float(nis.mean()) if nis.size else float("nan"),
        int(acc.sum()),
        int(np.asarray(fix_reacquired).sum()),
    )


class FixErrorMean(NamedTuple):
    """The mean error of the accepted fixes and its standard error, the tracks as clusters."""

    mean_ne_m: np.ndarray  # [2] mean fix error N/E (fix minus truth, m); NaN: no fix
    se_ne_m: np.ndarray  # [2] its standard error (NaN with fewer than two tracks with fixes)
    n_fixes: int
    n_tracks: int  # tracks with at least one accepted fix


def fix_error_mean(fix_err, fix_accepted) -> FixErrorMean:
    """Mean of the accepted fixes' errors fix_err [n, B, 2] (mask fix_accepted [n, B]) and its
    cluster-robust standard error over the tracks: the fixes of one track share its INS errors
    and, half-overlapping, their samples (successive fixes correlated), so the independent-fix
    form s / sqrt(M) understates it; the tracks are independent draws, so

        se^2 = c / (c - 1) sum_i (sum_j (e_ij - m))^2 / M^2

    (c tracks with fixes, M fixes, m their mean): s^2 / M with one fix per track, the standard
    error of the c track means when each track repeats one error."""
    acc = np.asarray(fix_accepted, bool)
    e = np.where(acc[..., None], np.asarray(fix_err, float), 0.0)
    n_fixes, per_track = int(acc.sum()), acc.sum(axis=1)
    c = int((per_track > 0).sum())
    if n_fixes == 0:
        return FixErrorMean(np.full(2, np.nan), np.full(2, np.nan), 0, 0)
    m = e.sum(axis=(0, 1)) / n_fixes
    cluster = e.sum(axis=1) - per_track[:, None] * m  # [n, 2] sum_j (e_ij - m) per track
    se = np.sqrt(c / (c - 1) * (cluster**2).sum(axis=0)) / n_fixes if c > 1 else np.full(2, np.nan)
    return FixErrorMean(m, se, n_fixes, c)


class PosteriorEfficiency(NamedTuple):
    """A terrain-aiding method's own posterior (the point-mass filter's, before its
    hand-over) against the bound at its fix attempts: N/E (m)."""

    rmse_ne_m: np.ndarray  # [2] rms of its mean's error over the converged tracks and attempts
    bound_rms_ne_m: np.ndarray  # [2] rms of the PCRB at the same attempts
    n_attempts: int  # attempts counted per track
    track_mean_sq_ne_m2: np.ndarray  # [n converged, 2] each track's mean square error (its spread: the MC error)


def posterior_efficiency(tan_posterior, fix_time_s, converged, bound_pos_sigma, time_s, window_s):
    """RMSE / PCRB of the posterior that a method records at its fix attempts
    (`tan_posterior` [n, B, 6], io.TAN_POSTERIOR: its mean minus the truth first) inside the
    window, over the converged tracks, against the bound [K, 3] at the output epochs at
    those times. The filter's RMSE also holds the drift between hand-overs; this is the
    method's own (Bergman's comparison)."""
    fix_time_s, time_s = np.asarray(fix_time_s), np.asarray(time_s)
    at = window_mask(fix_time_s, window_s) & (fix_time_s <= time_s[-1])
    err = np.asarray(tan_posterior)[np.asarray(converged, bool)][:, at, :2]
    bound = np.stack([np.interp(fix_time_s[at], time_s, np.asarray(bound_pos_sigma)[:, i]) for i in range(2)], -1)
    per_track = np.mean(err**2, axis=1)
    return PosteriorEfficiency(
        rmse_ne_m=np.sqrt(np.mean(per_track, axis=0)),
        bound_rms_ne_m=np.sqrt(np.mean(bound**2, axis=0)),
        n_attempts=int(at.sum()),
        track_mean_sq_ne_m2=per_track,
    )
