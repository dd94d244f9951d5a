"""The engine itself is consistent where TERCOM matters: its sigmas tell the truth.

`engine.run` of the shipped configs, 200 tracks each, over the TERCOM window and ALL
tracks, diverged included: the mean of (error / filter sigma)^2 of N and E must lie in
[0.5, 2]. The configs: the quickstart and the Table 2 odometer row (real terrain, low-grade
IMU) and the Terrain 2 high-grade row (synthetic terrain, no odometer), with TERCOM; the
quickstart with SITAN (measured 1.14 / 1.22 at commit 44d4427; its rows without the odometer,
11.42 / 12.16, and on the paper's terrains, cautious at 0.34-0.79 in one axis or both at 100
tracks, are not here). The other TERCOM rows are in the band too but not run here, for the
suite's time (experiments/table2.py, commit c66d165, N / E at 100 / 1,000 tracks): without the
odometer 0.80 / 0.86 and 0.82 / 0.91, Terrain 1 low 1.57 / 0.91 and 1.65 / 0.86, Terrain 2 low
0.62 / 0.66 and 0.66 / 0.62, Terrain 1 high 0.93 / 0.80 and 0.88 / 0.76. The fix-level NIS
(`tan.fix_nis`, 2 for an honest single fix) is not asserted: it measures 1.7 on the quickstart
and Terrain 2 high and 3.7 on Terrain 1 low (100 tracks; it keeps the acceleration
misregistration the filter models), with a tail (medians 0.8-1.9 in the Table 2 rows); SITAN's one hand-over per
track (its information gain's error against its R) 2.72 on the quickstart (median 1.76, 2 of
200 beyond chi2(2)'s 99.9 % point).

The bound. For an honest filter (e / sigma)^2 is chi2(1) at every epoch, mean 1; its samples
within a track are correlated, but the tracks are independent, so the Monte Carlo error of
the mean is the spread of the per-track means over sqrt(200). The test asserts that this
standard error is below 0.1 (so the test can tell 1 from 2: its power), and the band
[0.5, 2] is then more than 5 standard errors from 1 on either side: an honest filter
fails it with probability below 1e-6, while one whose sigmas are too small by a factor
sqrt(2) (or too large by it) fails.
"""

from pathlib import Path

import numpy as np
import pytest

import tanjax
from tanjax import metrics, report

ROOT = Path(__file__).resolve().parents[1]
N_TRACKS = 200
CASES = [
    ("quickstart.toml", "tercom"),
    ("table2/with_odometer.toml", "tercom"),
    ("table2/terrain2_high_imu.toml", "tercom"),
    ("quickstart.toml", "sitan"),
]


@pytest.mark.slow
@pytest.mark.parametrize(("name", "method"), CASES)
def test_engine_sigmas_tell_the_truth(name, method):
    cfg = tanjax.load_config(ROOT / "configs" / name, [f"tan.method={method}"])
    res = tanjax.run(cfg, n_tracks=N_TRACKS)
    out = res.output
    c = report.consistency_of(res)
    w = metrics.window_mask(res.time_s, res.summary.window_s)
    per_track = ((out.pos_err[:, w] / out.pos_sigma[:, w]) ** 2).mean(axis=1)  # [n, 3]
    se = per_track.std(axis=0, ddof=1) / np.sqrt(N_TRACKS)
    assert np.all(se[:2] < 0.1), se
    assert np.all((c.nees_ned[:2] >= 0.5) & (c.nees_ned[:2] <= 2.0)), c.nees_ned
    # the terrain was used: TERCOM, a few accepted fixes per track at least; SITAN, every
    # track's bank collapsed (once, then it tracks with every sample)
    assert c.n_fixes > N_TRACKS if method == "tercom" else c.n_fixes >= N_TRACKS
    # every used fix has its e^T R^-1 e (not asserted near 2: the module doc), none other
    used = out.fix_accepted
    assert np.all(out.fix_nis[used] >= 0) and np.all(np.isnan(out.fix_nis[~used]))


@pytest.mark.slow
def test_baro_aided_inertial_sigmas_tell_the_truth_over_hills():
    """Before any terrain aiding, the INS aided by the barometer alone, over Terrain 1's
    hills with the low-grade IMU: its position, velocity and attitude sigmas tell the truth
    over 200-260 s, every axis in [0.5, 2] (the bound of the module doc, over the tracks'
    mean (e / sigma)^2 at the window's epochs). This needs the barometer's scale factor as its
    own random-constant state: its error sf h follows the height up and down each hill,
    and taken as white increments of the baro error (as it was) the filter fitted the hills
    into its tilt: over the window (e/sigma)^2 was 2.5 in E position, 2.4 in E velocity (and
    1.95 in D) and 1.8 in N attitude, now 0.97 / 0.97 / 1.04 (every axis 0.94-1.13). The
    window's epochs are one draw per track, nearly: the standard error of the mean is
    sqrt(2 / 200) = 0.1 (measured at most 0.103; asserted below 0.12), so the band is more
    than 4 standard errors from 1 on either side."""
    cfg = tanjax.load_config(
        ROOT / "configs" / "table2" / "terrain1_low_imu.toml",
        overrides=["aiding.tercom=[]", "aiding.baro=[[0.0, 260.0]]", "scenario.duration_s=260.0"],
    )
    res = tanjax.run(cfg, n_tracks=N_TRACKS)
    out = res.output
    w = (res.time_s >= 200.0) & (res.time_s <= 260.0)
    for err, sigma in ((out.pos_err, out.pos_sigma), (out.vel_err, out.vel_sigma), (out.att_err, out.att_sigma)):
        per_track = ((err[:, w] / sigma[:, w]) ** 2).mean(axis=1)  # [n, 3]
        nees = per_track.mean(axis=0)
        assert np.all(per_track.std(axis=0, ddof=1) / np.sqrt(N_TRACKS) < 0.12)
        assert np.all((nees >= 0.5) & (nees <= 2.0)), nees
