"""The [filter] config section and the SI parameters the jitted filter uses."""

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import chi2

from tanjax.filter._model import N_STATES, ProcessNoise

field = dataclasses.field
DEG = math.pi / 180.0
MAX_GATE_ROWS = 128  # chi-square gate table size: measurements of up to 128 rows


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    """[filter]: rate, initial uncertainty, gate, measurement and process-noise tuning.

    The bias states follow the IMU model: with `bias_model = "random_walk"` a bias is a
    random constant (the turn-on bias plus the Gauss-Markov bias, variances added) driven
    by the rate random walk and the Gauss-Markov driving noise 2 sigma^2 / tau; with
    "gauss_markov" it is the IMU's Gauss-Markov process (tau, sigma), which is exact for
    an IMU without turn-on bias and rate random walk. Sigma overrides of 0 take the
    sensor model's value. Scale-factor, misalignment, g-sensitivity and quantisation
    errors of the IMU are not states (the 17-state model of the paper); the
    `*_psd_factor`s scale the process noise densities to cover them.
    """

    rate_hz: float = field(default=1.0, metadata={"min": 0.1, "max": 10.0, "doc": "filter epochs per second"})
    init_pos_sigma_m: float = field(
        default=5.0, metadata={"min": 0.0, "max": 1e5, "doc": "initial north/east error 1-sigma"}
    )
    init_alt_sigma_m: float = field(default=5.0, metadata={"min": 0.0, "max": 1e4, "doc": "initial down error 1-sigma"})
    init_vel_sigma_mps: float = field(
        default=0.1, metadata={"min": 0.0, "max": 1e3, "doc": "initial velocity error 1-sigma per axis"}
    )
    init_att_sigma_deg: float = field(
        default=0.05, metadata={"min": 0.0, "max": 10.0, "doc": "initial tilt error 1-sigma (north, east axes)"}
    )
    init_heading_sigma_deg: float = field(
        default=0.5, metadata={"min": 0.0, "max": 10.0, "doc": "initial heading error 1-sigma (down axis)"}
    )
    draw_initial_errors: bool = field(
        default=True, metadata={"doc": "each track starts with position/velocity/attitude errors drawn from the sigmas"}
    )
    bias_model: str = field(
        default="random_walk", metadata={"choices": ("random_walk", "gauss_markov"), "doc": "IMU bias state model"}
    )
    gate_probability: float = field(
        default=0.9999, metadata={"min": 0.5, "max": 1.0, "doc": "chi-square innovation gate (1: no gate)"}
    )
    nonholonomic_sigma_mps: float = field(
        default=0.1,
        metadata={"min": 1e-6, "max": 100.0, "doc": "zero lateral / vertical body velocity pseudo-measurement"},
    )
    odometer_sigma_mps: float = field(
        default=0.0, metadata={"min": 0.0, "max": 100.0, "doc": "odometer noise (0: the sensor's)"}
    )
    baro_vertical_only: bool = field(
        default=False,
        metadata={
            "doc": "the barometer corrects only the vertical channel (down position and velocity, "
            "and the barometer error state). "
            "Its bias, scale-factor and atmospheric errors are slow; taken as white noise "
            "they make the full update overconfident in the tilt and horizontal velocity "
            "it observes through the vertical channel, but that information is real, and "
            "the full update converges more TERCOM tracks (see the Table 2 notes)"
        },
    )
    baro_bias_state: bool = field(
        default=True,
        metadata={
            "doc": "the barometer's bias and atmospheric error as one error state (random "
            "constant + the atmospheric Gauss-Markov drive, as bias_model says) and its scale "
            "factor as another (a random constant, its error sf h following the height), "
            "observable through TERCOM's map heights; false: the paper's 17-state filter, "
            "which takes them as white noise"
        },
    )
    baro_sigma_m: float = field(
        default=0.0,
        metadata={"min": 0.0, "max": 1e3, "doc": "baro measurement sigma (0: all baro errors of the sensor model)"},
    )
    pseudorange_sigma_m: float = field(
        default=0.0, metadata={"min": 0.0, "max": 1e4, "doc": "pseudorange sigma (0: the sensor's)"}
    )
    vrw_psd_factor: float = field(
        default=1.0, metadata={"min": 0.0, "max": 1e6, "doc": "scales the accelerometer white-noise PSD"}
    )
    arw_psd_factor: float = field(
        default=1.0, metadata={"min": 0.0, "max": 1e6, "doc": "scales the gyro white-noise PSD"}
    )
    accel_bias_psd_factor: float = field(
        default=1.0, metadata={"min": 0.0, "max": 1e6, "doc": "scales the accel bias driving PSD"}
    )
    gyro_bias_psd_factor: float = field(
        default=1.0, metadata={"min": 0.0, "max": 1e6, "doc": "scales the gyro bias driving PSD"}
    )
    clock_psd_factor: float = field(
        default=1.0, metadata={"min": 0.0, "max": 1e6, "doc": "scales the receiver clock PSDs"}
    )

    def __post_init__(self):
        models = FilterConfig.__dataclass_fields__["bias_model"].metadata["choices"]
        if self.bias_model not in models:
            raise ValueError(f"filter.bias_model: {self.bias_model!r} is not one of {', '.join(models)}")
        if not 0.0 < self.gate_probability <= 1.0:
            raise ValueError(f"filter.gate_probability = {self.gate_probability!r}: must be in (0, 1]")


class FilterParams(NamedTuple):
    """SI parameters of the filter (a pytree of arrays, shared by all tracks)."""

    init_sigma: jax.Array  # [19] initial 1-sigma of the error state
    draw_initial_errors: jax.Array  # () bool
    noise: ProcessNoise
    odometer_sigma: jax.Array  # () m/s, white noise
    odometer_scale_sigma: jax.Array  # () -, scale-factor error (R grows with (sigma v)^2)
    nonholonomic_sigma: jax.Array  # () m/s
    baro_sigma: jax.Array  # () m, height-independent part of the baro error
    baro_scale_sigma: jax.Array  # () -, baro scale-factor error (R grows with (sigma h)^2)
    baro_delay_tau: jax.Array  # () s, baro first-order lag time constant
    baro_gain_mask: jax.Array  # [19] bool, states the baro update may correct
    pseudorange_sigma: jax.Array  # () m
    gate_threshold: jax.Array  # [MAX_GATE_ROWS + 1] chi2 quantile per number of rows


def gate_thresholds(probability):
    """chi2.ppf(probability, m) for m = 0 .. MAX_GATE_ROWS (inf everywhere for p = 1)."""
    m = np.arange(MAX_GATE_ROWS + 1)
    t = np.where(m > 0, chi2.ppf(probability, np.maximum(m, 1)), 0.0)
    return jnp.asarray(t if probability < 1.0 else np.full(m.shape, np.inf))


def _bias_state(model, turn_on, gm_sigma, gm_tau, rrw, tau_key):
    """(initial sigma, tau, driving PSD) of one bias state from the sensor model:
    b = turn-on (random walk of density rrw) + Gauss-Markov (gm_sigma, gm_tau); `tau_key`
    (e.g. "imu.accel_gm_tau_s") names the time constant's config key in the error."""
    sigma = math.hypot(turn_on, gm_sigma)
    if (model == "gauss_markov" or gm_sigma > 0) and not gm_tau > 0:
        why = "filter.bias_model = 'gauss_markov'" if model == "gauss_markov" else "a Gauss-Markov sigma > 0"
        raise ValueError(f"{tau_key} = {gm_tau:g}: with {why} the filter needs a time constant > 0")
    if model == "gauss_markov":
        return sigma, gm_tau, 2.0 * sigma**2 / gm_tau + rrw**2
    return sigma, math.inf, (2.0 * gm_sigma**2 / gm_tau if gm_sigma > 0 else 0.0) + rrw**2


class NoiseModel(NamedTuple):
    """The filter's noise model from the sensor models, in Python floats (checked)."""

    accel_bias: tuple  # (initial sigma, tau, driving PSD)
    gyro_bias: tuple
    baro_bias: tuple  # states 17, 18: (initial sigma, tau, driving PSD, scale-factor sigma); zeros without
    baro: tuple  # the baro update's (sigma, scale-factor sigma)
    odometer: tuple  # (sigma, scale-factor sigma)
    pseudorange_sigma: float


def noise_model(cfg: FilterConfig, imu, baro, odo, gps) -> NoiseModel:
    """The bias states' and measurements' noise the filter takes from the sensor models
    and [filter] (see `filter_params`); pure Python, so configs are checked with it before
    anything runs. Raises ValueError, naming the config keys, where a time constant the
    filter divides by is 0 or a measurement it uses would have no noise."""
    accel = _bias_state(
        cfg.bias_model, imu.accel_bias, imu.accel_gm_sigma, imu.accel_gm_tau, imu.accel_rrw, "imu.accel_gm_tau_s"
    )
    gyro = _bias_state(
        cfg.bias_model, imu.gyro_bias, imu.gyro_gm_sigma, imu.gyro_gm_tau, imu.gyro_rrw, "imu.gyro_gm_tau_s"
    )
    if cfg.baro_bias_state:
        b_sig, b_tau, b_psd = _bias_state(
            cfg.bias_model, baro.bias_sigma, baro.atmospheric_sigma, baro.atmospheric_tau, 0.0, "baro.atmospheric_tau_s"
        )
        baro_state = (b_sig, b_tau, b_psd, baro.scale_factor_sigma)
    else:  # the paper's 17-state form: state 17 never moves
        baro_state = (0.0, math.inf, 0.0, 0.0)
    if not gps.clock_drift_tau > 0:
        raise ValueError(f"gps.clock_drift_tau_s = {gps.clock_drift_tau:g}: the filter's clock model needs tau > 0")
    if cfg.baro_sigma_m > 0:
        baro_sigma, baro_scale = cfg.baro_sigma_m, 0.0
    elif cfg.baro_bias_state:
        baro_sigma, baro_scale = baro.noise_sigma, 0.0
    else:
        baro_sigma = math.sqrt(baro.noise_sigma**2 + baro.bias_sigma**2 + baro.atmospheric_sigma**2)
        baro_scale = baro.scale_factor_sigma
    if cfg.odometer_sigma_mps > 0:
        odo_sigma, odo_scale = cfg.odometer_sigma_mps, 0.0
    else:
        odo_sigma, odo_scale = odo.noise_sigma, odo.scale_factor_sigma
    pr_sigma = cfg.pseudorange_sigma_m or math.hypot(gps.noise_sigma, gps.range_error_sigma)
    for key, value, sensor in (
        ("odometer_sigma_mps", odo_sigma, "odometer.noise_sigma_m_per_s"),
        ("baro_sigma_m", baro_sigma, "baro.*_sigma_m"),
        ("pseudorange_sigma_m", pr_sigma, "gps.noise_sigma_m and gps.range_error_sigma_m"),
    ):
        if not value > 0:
            raise ValueError(
                f"filter.{key} = {getattr(cfg, key):g}: the sensor model has no noise ({sensor} = 0), "
                f"so the filter needs filter.{key} > 0"
            )
    return NoiseModel(accel, gyro, baro_state, (baro_sigma, baro_scale), (odo_sigma, odo_scale), pr_sigma)


def filter_params(cfg: FilterConfig, imu, baro, odo, gps) -> FilterParams:
    """FilterParams from the [filter] section and the sensor parameters (ImuParams,
    BaroParams, OdometerParams, GpsParams of `tanjax.sensors`).

    Measurement noise: the odometer's white noise and scale factor (R = sigma^2 +
    (sigma_s v)^2); the barometer's white noise, its device lag in the predicted reading
    (`BaroEstimate`), and its bias, atmospheric and scale-factor errors either as error
    states (`baro_bias_state`: state 17 the bias and atmospheric error, P0 = bias^2 + atm^2,
    driven by the atmospheric Gauss-Markov noise; state 18 the scale factor, a random
    constant of the sensor's sigma) or, in the paper's 17-state form, as
    white noise (bias and atmosphere added in variance, (sigma_sf h)^2); the pseudorange
    code noise and lumped range error added in variance. The time-correlated parts taken
    as white (odometer scale factor, lumped range errors, and the baro errors without
    the state) are averaged down by a long run, which becomes overconfident in the aided
    components; with white-only sensors the filter is consistent.
    """
    m = noise_model(cfg, imu, baro, odo, gps)
    (a_sig, a_tau, a_psd), (g_sig, g_tau, g_psd) = m.accel_bias, m.gyro_bias
    b_sig, b_tau, b_psd, state_scale = m.baro_bias
    (baro_sigma, baro_scale), (odo_sigma, odo_scale), pr_sigma = m.baro, m.odometer, m.pseudorange_sigma
    p, t, hd = cfg.init_pos_sigma_m, cfg.init_att_sigma_deg * DEG, cfg.init_heading_sigma_deg * DEG
    init_sigma = np.array(
        [p, p, cfg.init_alt_sigma_m]
        + [cfg.init_vel_sigma_mps] * 3
        + [t, t, hd]
        + [a_sig] * 3
        + [g_sig] * 3
        + [gps.clock_bias_sigma, gps.clock_drift_sigma, b_sig, state_scale]
    )
    three = lambda x: jnp.full(3, x, dtype=jnp.float64)
    f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)
    noise = ProcessNoise(
        vrw_psd=three(imu.vrw**2 * cfg.vrw_psd_factor),
        arw_psd=three(imu.arw**2 * cfg.arw_psd_factor),
        accel_bias_tau=three(a_tau),
        accel_bias_psd=three(a_psd * cfg.accel_bias_psd_factor),
        gyro_bias_tau=three(g_tau),
        gyro_bias_psd=three(g_psd * cfg.gyro_bias_psd_factor),
        clock_drift_tau=f64(gps.clock_drift_tau),
        clock_bias_psd=f64(gps.clock_phase_psd * cfg.clock_psd_factor),
        clock_drift_psd=f64(2.0 * gps.clock_drift_sigma**2 / gps.clock_drift_tau * cfg.clock_psd_factor),
        baro_bias_tau=f64(b_tau),
        baro_bias_psd=f64(b_psd),
    )
    return FilterParams(
        init_sigma=jnp.asarray(init_sigma),
        draw_initial_errors=jnp.asarray(cfg.draw_initial_errors),
        noise=noise,
        odometer_sigma=f64(odo_sigma),
        odometer_scale_sigma=f64(odo_scale),
        nonholonomic_sigma=f64(cfg.nonholonomic_sigma_mps),
        baro_sigma=f64(baro_sigma),
        baro_scale_sigma=f64(baro_scale),
        baro_delay_tau=f64(baro.delay_tau),
        baro_gain_mask=jnp.asarray(np.isin(np.arange(N_STATES), (2, 5, 17, 18)) | (not cfg.baro_vertical_only)),
        pseudorange_sigma=f64(pr_sigma),
        gate_threshold=gate_thresholds(cfg.gate_probability),
    )
