"""The engine's GPS and non-holonomic paths, judged by the engine itself: over 200 tracks of
the small scenario with tightly coupled pseudoranges, the odometer, the barometer and the
non-holonomic constraints, the filter's covariance describes its errors.

The sensors are set up so that the filter's assumptions hold (as in
tests/test_filter_consistency.py): white pseudorange noise (no lumped range error, which
the 17-state filter would take as white and average down), and a barometer without bias,
scale factor, atmospheric error or lag. With the default sensors the same run is not
consistent (mean (e/sigma)^2 of position 11 / 25 / 24 N/E/D at 200 tracks): the filter has
no range-error states.
"""

import tomllib

import numpy as np

import tanjax
from tanjax.config import apply_overrides, from_dict

WHITE = [
    "aiding.gps=[[0.0, 96.0]]",
    "aiding.nonholonomic=[[0.0, 96.0]]",
    "aiding.tercom=[]",
    "gps.range_error_sigma_m=0",
    "baro.bias_sigma_m=0",
    "baro.scale_factor_sigma=0",
    "baro.atmospheric_sigma_m=0",
    "baro.delay_tau_s=0",
]


def test_gps_and_nonholonomic_aided_engine_is_consistent(small_config):
    """Mean (e/sigma)^2 over all 200 tracks and the output epochs after the first 10 s, per
    axis, for position and velocity: within [0.5, 2] (1 for an honest filter; 200 tracks x
    86 epochs make the sampling error of the mean a few per cent even with errors correlated
    over the whole run, so the band is the filter's, not the Monte Carlo's). Measured:
    position 0.88 / 0.97 / 0.93, velocity 0.76 / 0.91 / 0.77. The attitude is not held to
    it: the truth meets the non-holonomic constraints exactly, less than their sigma says,
    so the heading sigma is conservative (yaw 0.26)."""
    d = apply_overrides(tomllib.loads(small_config.text), WHITE, source="gps test")
    res = tanjax.run(from_dict(d, source="gps test"), n_tracks=200)
    w = res.time_s >= 10.0
    out = res.output
    for err, sigma in ((out.pos_err, out.pos_sigma), (out.vel_err, out.vel_sigma)):
        nees = np.mean((err[:, w] / sigma[:, w]) ** 2, axis=(0, 1))
        assert np.all((nees >= 0.5) & (nees <= 2.0)), nees
