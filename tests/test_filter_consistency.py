"""Closed-loop Monte Carlo tests of the filter: consistency (NEES), aiding gains, bias
convergence, and a one-hour run with every update.

200 seeded tracks, 250 s, 1 Hz filter, 10 Hz IMU (`_closed_loop`): the sensor models of
`tanjax.sensors`, the strapdown INS compensated with the bias estimates, predict and
updates. For the consistency tests the sensors are set up so that the filter's
assumptions hold: the paper's low-grade IMU (turn-on biases, random constants in the
filter, and white noise), white barometer noise (no bias, scale factor, atmospheric or
lag error: the 17-state filter has no barometer states, and a constant baro bias would be
averaged down as if it were white, so the height error would be inconsistent), white
pseudorange noise (no lumped range error, for the same reason), the receiver clock of
eq. 9, and no non-holonomic pseudo-measurement (the true lateral body velocity is exactly
zero, less than its sigma says, which would make the filter conservative).

The NEES of position and velocity averaged over N = 200 tracks is chi2(6 N) / N for a
consistent filter; it must lie inside the two-sided 95 % interval [5.53, 6.49].
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from _closed_loop import Aids, Sensors, level_trajectory, nees, nees_pos_vel, run_tracks, turning_profile
from scipy.stats import chi2

from tanjax import filter as filt
from tanjax import sensors

N_TRACKS, T_S, DT_IMU, IMU_PER_EPOCH = 200, 250.0, 0.1, 10
IMU = sensors.imu_grade("paper_low")
WHITE = Sensors(
    IMU,
    sensors.BaroConfig(bias_sigma_m=0.0, scale_factor_sigma=0.0, atmospheric_sigma_m=0.0, delay_tau_s=0.0).params(),
    sensors.OdometerConfig().params(),
    sensors.GpsConfig(range_error_sigma_m=0.0).params(),
)
FP = filt.filter_params(filt.FilterConfig(), *WHITE)
KEYS = jax.random.split(jax.random.PRNGKey(1), N_TRACKS)


def interval(dof_per_track, level=0.95):
    """Two-sided interval of the track-averaged NEES of a consistent filter."""
    lo, hi = chi2.ppf([(1 - level) / 2, (1 + level) / 2], dof_per_track * N_TRACKS)
    return lo / N_TRACKS, hi / N_TRACKS


@pytest.fixture(scope="module")
def turning():
    """20 m/s with a 10 s turn of 90 deg (9 deg/s, alternating sides) every 50 s."""
    n = int(T_S / DT_IMU)
    return level_trajectory(20.0, turning_profile(n, DT_IMU), DT_IMU)


@pytest.fixture(scope="module")
def gps_run(turning):
    return run_tracks(KEYS, turning, FP, WHITE, Aids(gps=True), IMU_PER_EPOCH)


def test_gps_aided_filter_is_consistent(gps_run):
    """Tightly coupled GPS at 1 Hz: average NEES of (dp, dv) at the last epoch inside the
    95 % interval of chi2(1200) / 200."""
    lo, hi = interval(6)
    value = nees_pos_vel(gps_run)[:, -1].mean()
    assert lo <= value <= hi, (lo, value, hi)


def test_gps_aiding_makes_accelerometer_bias_estimates_converge(gps_run):
    """The accelerometer bias estimates converge to the true biases: after 250 s the RMS
    bias error over the tracks is below 1/10 of the initial 1 mg on every axis, and the
    bias errors are consistent with the filter's covariance (NEES inside the 95 % interval
    of chi2(600) / 200). The vertical bias is observed directly through the vertical
    velocity; the horizontal ones only once the turns rotate them against the tilt errors,
    which the filter predicts to about 0.06 mg after four turns."""
    err = np.asarray(gps_run.accel_bias_err[:, -1])
    sigma0 = float(FP.init_sigma[9])
    rms = np.sqrt((err**2).mean(0))
    assert np.all(rms < 0.1 * sigma0), rms / sigma0
    assert np.all(np.asarray(gps_run.sigma[:, -1, 9:12]) < 0.1 * sigma0)
    lo, hi = interval(3)
    value = nees(err, gps_run.P_accel_bias[:, -1]).mean()
    assert lo <= value <= hi, (lo, value, hi)


def test_odometer_and_baro_aided_filter_is_consistent(turning):
    """Odometer speed and barometric height at 1 Hz (the paper's dead-reckoning aids): the
    horizontal position is unobserved and grows, and the filter's covariance follows it;
    average NEES of (dp, dv) at the last epoch inside the 95 % interval."""
    rec = run_tracks(KEYS, turning, FP, WHITE, Aids(odometer=True, baro=True), IMU_PER_EPOCH)
    lo, hi = interval(6)
    value = nees_pos_vel(rec)[:, -1].mean()
    assert lo <= value <= hi, (lo, value, hi)


def test_odometer_aiding_reduces_the_horizontal_error_of_a_low_grade_ins():
    """Paper section 6 set-up: 30 m/s straight, the low-grade IMU (1 mg, 1 deg/h), 250 s.

    Free inertial, the radial RMS error is sqrt(2) x the per-axis RSS of the accelerometer
    bias (sigma_a t^2 / 2 = 306 m), the initial tilt (g sigma_tilt t^2 / 2 = 267 m), the gyro
    drift (g sigma_g t^3 / 6 = 124 m), the initial velocity (sigma_v t = 25 m) and position
    (5 m): 600 m, less 1 % of Schuler feedback; the Monte Carlo must match it within 10 %
    (twice the 3.5 % sampling error of a 200-track RMS, plus the Schuler term).
    With odometer and non-holonomic constraints the velocity is observed, and what remains
    is dead reckoning along an uncertain heading: at most V t sigma_heading = 65 m for the
    initial 0.5 deg (if the heading were unobservable), V sigma_g t^2 / 2 = 4.5 m of drift
    and the initial 5 m: 66 m. So aiding must cut the error by at least 600 / 66 = 9; we
    require 8, leaving the sampling error of the two RMS values."""
    n = int(T_S / DT_IMU)
    straight = level_trajectory(30.0, jnp.zeros(n), DT_IMU)
    t = T_S
    fp = FP
    sig = np.asarray(fp.init_sigma)
    g = 9.80
    per_axis = np.sqrt(
        (sig[9] * t**2 / 2) ** 2
        + (g * sig[6] * t**2 / 2) ** 2
        + (g * sig[12] * t**3 / 6) ** 2
        + (sig[3] * t) ** 2
        + sig[0] ** 2
    )
    expected_free = np.sqrt(2) * per_axis * (1 - (t * np.sqrt(g / 6.37e6)) ** 2 / 12)

    def radial_rms(aids):
        rec = run_tracks(KEYS, straight, fp, WHITE, aids, IMU_PER_EPOCH)
        return float(np.sqrt((np.asarray(rec.pos_err[:, -1, :2]) ** 2).sum(-1).mean()))

    free = radial_rms(Aids())
    aided = radial_rms(Aids(odometer=True, nonholonomic=True))
    assert abs(free / expected_free - 1) < 0.10, (free, expected_free)
    assert free / aided >= 8.0, (free, aided)


def test_covariance_stays_symmetric_positive_definite_for_an_hour_with_all_updates():
    """One hour, 4 tracks, every update: GPS pseudoranges, odometer, non-holonomic, baro
    every epoch and a N/E/D position fix every 30 s, with the realistic (time-correlated)
    sensor errors of the default configs and the tactical IMU (Gauss-Markov biases, scale
    factors, misalignments). P must be exactly symmetric and positive definite at every
    epoch (smallest eigenvalue > 0), and the GPS-aided estimate must stay within 30 m
    (3 sigma of PDOP 2.5 x the 4 m lumped range error, which the filter treats as white
    and so cannot average out)."""
    n = int(3600.0 / DT_IMU)
    traj = level_trajectory(15.0, turning_profile(n, DT_IMU, leg_s=120.0, turn_s=20.0, rate_deg_s=4.5), DT_IMU)
    imu = sensors.imu_grade("tactical")
    real = Sensors(imu, sensors.BaroConfig().params(), sensors.OdometerConfig().params(), sensors.GpsConfig().params())
    fp = filt.filter_params(filt.FilterConfig(), *real)
    aids = Aids(gps=True, odometer=True, nonholonomic=True, baro=True, fix_every=30)
    rec = run_tracks(KEYS[:4], traj, fp, real, aids, IMU_PER_EPOCH, spd=True)
    assert np.all(np.asarray(rec.P_asym) == 0.0)
    assert np.all(np.asarray(rec.P_min_eig) > 0.0), np.asarray(rec.P_min_eig).min()
    assert np.all(np.isfinite(np.asarray(rec.sigma)))
    assert np.abs(np.asarray(rec.pos_err)).max() < 30.0
