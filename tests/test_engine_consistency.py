"""The engine itself is consistent where TERCOM matters: its sigmas tell the truth.

`engine.run` of the shipped configs, 200 tracks each, over the TERCOM window and ALL
tracks, diverged included: the mean of (error / filter sigma)^2 of N and E must lie in
[0.5, 2]. The configs: the quickstart and the Table 2 odometer row (real terrain, low-grade
IMU) and the Terrain 2 high-grade row (synthetic terrain, no odometer). Not yet here, as
they fail the bound (measured with experiments/consistency.py): the rows without odometer
on real terrain and with the low-grade IMU on Terrain 1 and 2, and Terrain 1 with the
high-grade IMU, where false fixes on the periodic ridges are accepted with an R far too
small (fix NIS 7-250). The fix-level NIS (`tan.fix_nis`, 2 for an honest single fix) is
not asserted: it measures 4.7 on the quickstart and 1.2 on Terrain 2, so the fix's own
R is too small on real terrain and the filter is honest there only through the overlap
inflation (x 2) of its R; that is an open item.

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
CONFIGS = ["quickstart.toml", "table2/with_odometer.toml", "table2/terrain2_high_imu.toml"]


@pytest.mark.slow
@pytest.mark.parametrize("name", CONFIGS)
def test_engine_sigmas_tell_the_truth(name):
    cfg = tanjax.load_config(ROOT / "configs" / name)
    res = tanjax.run(cfg, n_tracks=N_TRACKS)
    out = res.output
    c = report.consistency_of(res)
    w = metrics.window_mask(res.time_s, res.summary.window_s)
    per_track = ((out.pos_err[:, w] / out.pos_sigma[:, w]) ** 2).mean(axis=1)  # [n, 3]
    se = per_track.std(axis=0, ddof=1) / np.sqrt(N_TRACKS)
    assert np.all(se[:2] < 0.1), se
    assert np.all((c.nees_ned[:2] >= 0.5) & (c.nees_ned[:2] <= 2.0)), c.nees_ned
    assert c.n_fixes > N_TRACKS  # a few accepted fixes per track at least
