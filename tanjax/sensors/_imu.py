"""IMU error model (paper eq. 4-7), for one track, one sample at a time.

With f, w the true specific force and angular rate of sample k (means over the interval),

    f~ = (I + S_A + M_A) f + b_A + b_Ad + n_A                          (eq. 5, 7)
    w~ = (I + S_G + M_G) w + B_g f + b_G + b_Gd + n_G                  (eq. 4, 7)

S: diagonal scale-factor errors; M: misalignments (off-diagonal, zero diagonal, six
independent axis-to-axis angles); B_g: g-sensitive gyro drift (full 3x3); b_A, b_G: turn-on
bias and drift, random walking when a rate random walk is set,
b(k) = b(k-1) + q_rw sqrt(dt) z; b_Ad, b_Gd: first-order Gauss-Markov biases (eq. 6),
db/dt = -b / tau + w, discretised exactly (`gauss_markov`); n: white noise with
velocity / angle random walk N, whose mean over dt has standard deviation N / sqrt(dt).
Optional quantisation rounds the increments f~ dt, w~ dt to a quantum and carries the
remainder to the next sample (as an increment-output IMU does: no error accumulates).
All the constant matrices are drawn once per track by `init_imu`.

Named grades (`IMU_GRADES`, per-axis 1-sigma values; "assumed" marks what the source does
not give, chosen as a plausible value for the class):

- paper_low: the paper's low-quality IMU, 1 mg / 1 deg/h turn-on bias; white noise of the
  HG1700AG58 (VRW 0.0198 m/s/sqrt(h), ARW 0.125 deg/sqrt(h)), since the paper gives none;
  no scale factor, misalignment or Gauss-Markov terms (the paper varies only the biases).
- paper_high: the paper's high-quality IMU, 0.1 mg / 0.1 deg/h; white noise one tenth of
  paper_low (assumed).
- consumer_mems: InvenSense MPU-6000/6050 data sheet (PS-MPU-6000A-00 rev 3.4), its
  "+-" tolerances taken as 1-sigma: zero-g offset 50 mg (X, Y), zero-rate offset 20 deg/s,
  accel noise 400 ug/sqrt(Hz) (VRW 0.235 m/s/sqrt(h)), gyro noise 0.005 deg/s/sqrt(Hz)
  (ARW 0.3 deg/sqrt(h)), sensitivity tolerance 3 % (both), cross-axis sensitivity 2 %
  (20 mrad, both), linear-acceleration sensitivity 0.1 deg/s/g. In-run bias instability
  is not on the data sheet: 0.2 mg and 10 deg/h with tau 300 s (assumed).
- industrial_mems: Analog Devices ADIS16488 data sheet: bias repeatability 16 mg and
  0.2 deg/s, in-run bias stability 0.1 mg and 6.25 deg/h (as Gauss-Markov sigmas, tau 300 s
  assumed), VRW 0.029 m/s/sqrt(h), ARW 0.3 deg/sqrt(h), sensitivity repeatability 0.5 %
  (accel) and 1 % (gyro), axis-to-axis misalignment 0.035 deg (accel) and 0.05 deg (gyro),
  linear-acceleration effect on gyro bias 0.009 deg/s/g.
- tactical: Honeywell HG1700AG58 product sheet: 1 mg, 1 deg/h, VRW 0.065 ft/s/sqrt(h)
  (0.0198 m/s/sqrt(h)), ARW 0.125 deg/sqrt(h); scale factor 300 ppm (accel) and 150 ppm
  (gyro), misalignment 0.1 mrad, Gauss-Markov 0.3 mg / 0.3 deg/h with tau 3600 s (assumed);
  a ring-laser gyro has no g-sensitivity.
- navigation: Honeywell HG9900 product sheet: 25 ug, 0.0035 deg/h, ARW 0.002 deg/sqrt(h),
  scale factor 100 ppm (accel) and 5 ppm (gyro); VRW 0.003 m/s/sqrt(h) (about 5 ug/sqrt(Hz)),
  misalignment 0.02 mrad, Gauss-Markov 7.5 ug / 0.001 deg/h with tau 3600 s (assumed).
"""

import dataclasses
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tanjax.rotations import matvec3
from tanjax.sensors._noise import DEG, G0, gauss_markov

IMU_TERMS = ("white", "gauss_markov", "random_walk", "matrices", "g_sensitivity", "quantization")
"""The error terms of `imu_measure`: white noise (VRW, ARW), Gauss-Markov biases, bias
random walks, scale-factor and misalignment matrices, g-sensitivity, quantisation.
The first three are driven by z, six columns each (accel 0:3, gyro 3:6), laid out in
this order over the terms present: see `imu_terms`, `imu_noise_dim`."""
_NOISE_TERMS = IMU_TERMS[:3]
IMU_NOISE_DIM = 6 * len(_NOISE_TERMS)
"""Columns of z with every term present: white 0:6, Gauss-Markov 6:12, random walk 12:18."""


class ImuParams(NamedTuple):
    """IMU error parameters in SI, per-axis 1-sigma values.

    accel_bias (m/s^2), gyro_bias (rad/s): turn-on bias / drift.
    accel_gm_sigma (m/s^2), gyro_gm_sigma (rad/s): stationary sigma of the Gauss-Markov
    biases; accel_gm_tau, gyro_gm_tau (s): their correlation times.
    vrw (m/s/sqrt(s)), arw (rad/sqrt(s)): white-noise densities (velocity / angle random walk).
    accel_rrw (m/s^2/sqrt(s)), gyro_rrw (rad/s/sqrt(s)): bias random walks.
    accel_scale_factor, gyro_scale_factor (-): scale-factor errors.
    accel_misalignment, gyro_misalignment (rad): axis-to-axis misalignment angles.
    gyro_g_sensitivity (rad/s per m/s^2): elements of the g-sensitivity matrix B_g.
    accel_quantum (m/s), gyro_quantum (rad): increment quanta (0: no quantisation).
    """

    accel_bias: float
    gyro_bias: float
    accel_gm_sigma: float
    accel_gm_tau: float
    gyro_gm_sigma: float
    gyro_gm_tau: float
    vrw: float
    arw: float
    accel_rrw: float
    gyro_rrw: float
    accel_scale_factor: float
    gyro_scale_factor: float
    accel_misalignment: float
    gyro_misalignment: float
    gyro_g_sensitivity: float
    accel_quantum: float
    gyro_quantum: float


# Config key -> (ImuParams field, factor to SI). The grades are written in these keys.
_SI = {
    "accel_bias_mg": ("accel_bias", 1e-3 * G0),
    "gyro_bias_deg_per_h": ("gyro_bias", DEG / 3600.0),
    "accel_gm_sigma_mg": ("accel_gm_sigma", 1e-3 * G0),
    "accel_gm_tau_s": ("accel_gm_tau", 1.0),
    "gyro_gm_sigma_deg_per_h": ("gyro_gm_sigma", DEG / 3600.0),
    "gyro_gm_tau_s": ("gyro_gm_tau", 1.0),
    "vrw_m_per_s_per_sqrt_h": ("vrw", 1.0 / 60.0),
    "arw_deg_per_sqrt_h": ("arw", DEG / 60.0),
    "accel_rrw_mg_per_sqrt_h": ("accel_rrw", 1e-3 * G0 / 60.0),
    "gyro_rrw_deg_per_h_per_sqrt_h": ("gyro_rrw", DEG / 3600.0 / 60.0),
    "accel_scale_factor_ppm": ("accel_scale_factor", 1e-6),
    "gyro_scale_factor_ppm": ("gyro_scale_factor", 1e-6),
    "accel_misalignment_mrad": ("accel_misalignment", 1e-3),
    "gyro_misalignment_mrad": ("gyro_misalignment", 1e-3),
    "gyro_g_sensitivity_deg_per_h_per_g": ("gyro_g_sensitivity", DEG / 3600.0 / G0),
    "accel_quantum_mm_per_s": ("accel_quantum", 1e-3),
    "gyro_quantum_urad": ("gyro_quantum", 1e-6),
}
# Alternative white-noise keys: alias -> (key, factor to that key's unit).
_ALIASES = {
    "accel_noise_ug_per_sqrt_hz": ("vrw_m_per_s_per_sqrt_h", 1e-6 * G0 * 60.0),
    "gyro_noise_deg_per_s_per_sqrt_hz": ("arw_deg_per_sqrt_h", 60.0),
}

_NONE = dict.fromkeys(_SI, 0.0) | {"accel_gm_tau_s": 3600.0, "gyro_gm_tau_s": 3600.0}
IMU_GRADES = {
    "paper_low": _NONE
    | dict(accel_bias_mg=1.0, gyro_bias_deg_per_h=1.0, vrw_m_per_s_per_sqrt_h=0.0198, arw_deg_per_sqrt_h=0.125),
    "paper_high": _NONE
    | dict(accel_bias_mg=0.1, gyro_bias_deg_per_h=0.1, vrw_m_per_s_per_sqrt_h=0.00198, arw_deg_per_sqrt_h=0.0125),
    "consumer_mems": _NONE
    | dict(
        accel_bias_mg=50.0,
        gyro_bias_deg_per_h=20.0 * 3600.0,
        accel_gm_sigma_mg=0.2,
        accel_gm_tau_s=300.0,
        gyro_gm_sigma_deg_per_h=10.0,
        gyro_gm_tau_s=300.0,
        vrw_m_per_s_per_sqrt_h=400e-6 * G0 * 60.0,
        arw_deg_per_sqrt_h=0.005 * 60.0,
        accel_scale_factor_ppm=30000.0,
        gyro_scale_factor_ppm=30000.0,
        accel_misalignment_mrad=20.0,
        gyro_misalignment_mrad=20.0,
        gyro_g_sensitivity_deg_per_h_per_g=0.1 * 3600.0,
    ),
    "industrial_mems": _NONE
    | dict(
        accel_bias_mg=16.0,
        gyro_bias_deg_per_h=0.2 * 3600.0,
        accel_gm_sigma_mg=0.1,
        accel_gm_tau_s=300.0,
        gyro_gm_sigma_deg_per_h=6.25,
        gyro_gm_tau_s=300.0,
        vrw_m_per_s_per_sqrt_h=0.029,
        arw_deg_per_sqrt_h=0.3,
        accel_scale_factor_ppm=5000.0,
        gyro_scale_factor_ppm=10000.0,
        accel_misalignment_mrad=0.035 * 1e3 * DEG,
        gyro_misalignment_mrad=0.05 * 1e3 * DEG,
        gyro_g_sensitivity_deg_per_h_per_g=0.009 * 3600.0,
    ),
    "tactical": _NONE
    | dict(
        accel_bias_mg=1.0,
        gyro_bias_deg_per_h=1.0,
        accel_gm_sigma_mg=0.3,
        gyro_gm_sigma_deg_per_h=0.3,
        vrw_m_per_s_per_sqrt_h=0.065 * 0.3048,
        arw_deg_per_sqrt_h=0.125,
        accel_scale_factor_ppm=300.0,
        gyro_scale_factor_ppm=150.0,
        accel_misalignment_mrad=0.1,
        gyro_misalignment_mrad=0.1,
    ),
    "navigation": _NONE
    | dict(
        accel_bias_mg=0.025,
        gyro_bias_deg_per_h=0.0035,
        accel_gm_sigma_mg=0.0075,
        gyro_gm_sigma_deg_per_h=0.001,
        vrw_m_per_s_per_sqrt_h=0.003,
        arw_deg_per_sqrt_h=0.002,
        accel_scale_factor_ppm=100.0,
        gyro_scale_factor_ppm=5.0,
        accel_misalignment_mrad=0.02,
        gyro_misalignment_mrad=0.02,
    ),
}


def _override(doc, maximum):
    return field(default=None, metadata={"min": 0.0, "max": maximum, "doc": doc + " (unset: the grade's value)"})


@dataclass(frozen=True)
class ImuConfig:
    """[imu]: a named grade plus optional per-parameter overrides (1-sigma, per axis)."""

    grade: str = field(default="paper_low", metadata={"choices": tuple(IMU_GRADES), "doc": "IMU grade"})
    accel_bias_mg: float | None = _override("accelerometer turn-on bias", 1e3)
    gyro_bias_deg_per_h: float | None = _override("gyro turn-on drift", 3.6e5)
    accel_gm_sigma_mg: float | None = _override("accelerometer Gauss-Markov bias sigma", 1e3)
    accel_gm_tau_s: float | None = _override("accelerometer Gauss-Markov time constant", 1e7)
    gyro_gm_sigma_deg_per_h: float | None = _override("gyro Gauss-Markov drift sigma", 3.6e5)
    gyro_gm_tau_s: float | None = _override("gyro Gauss-Markov time constant", 1e7)
    vrw_m_per_s_per_sqrt_h: float | None = _override("velocity random walk", 100.0)
    accel_noise_ug_per_sqrt_hz: float | None = _override("accelerometer noise density (instead of VRW)", 1e6)
    arw_deg_per_sqrt_h: float | None = _override("angle random walk", 100.0)
    gyro_noise_deg_per_s_per_sqrt_hz: float | None = _override("gyro noise density (instead of ARW)", 10.0)
    accel_rrw_mg_per_sqrt_h: float | None = _override("accelerometer bias random walk", 1e3)
    gyro_rrw_deg_per_h_per_sqrt_h: float | None = _override("gyro rate random walk", 1e4)
    accel_scale_factor_ppm: float | None = _override("accelerometer scale-factor error", 1e5)
    gyro_scale_factor_ppm: float | None = _override("gyro scale-factor error", 1e5)
    accel_misalignment_mrad: float | None = _override("accelerometer axis misalignment", 100.0)
    gyro_misalignment_mrad: float | None = _override("gyro axis misalignment", 100.0)
    gyro_g_sensitivity_deg_per_h_per_g: float | None = _override("g-sensitive gyro drift", 1e4)
    accel_quantum_mm_per_s: float | None = _override("velocity-increment quantum", 1e3)
    gyro_quantum_urad: float | None = _override("angle-increment quantum", 1e5)

    def __post_init__(self):
        if self.grade not in IMU_GRADES:
            raise ValueError(f"imu.grade: {self.grade!r} is not one of {', '.join(IMU_GRADES)}")
        for alias, (key, _) in _ALIASES.items():
            if getattr(self, alias) is not None and getattr(self, key) is not None:
                raise ValueError(f"imu: set {key} or {alias}, not both")

    def params(self) -> ImuParams:
        """The grade's values with the overrides applied, in SI."""
        values = dict(IMU_GRADES[self.grade])
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "grade" or v is None:
                continue
            key, factor = _ALIASES.get(f.name, (f.name, 1.0))
            values[key] = float(v) * factor
        return ImuParams(**{name: float(values[key] * factor) for key, (name, factor) in _SI.items()})


# The parameters that switch each optional term on (the white noise is always drawn).
_TERM_PARAMS = {
    "gauss_markov": ("accel_gm_sigma", "gyro_gm_sigma"),
    "random_walk": ("accel_rrw", "gyro_rrw"),
    "matrices": ("accel_scale_factor", "gyro_scale_factor", "accel_misalignment", "gyro_misalignment"),
    "g_sensitivity": ("gyro_g_sensitivity",),
    "quantization": ("accel_quantum", "gyro_quantum"),
}


def imu_terms(params: ImuParams) -> tuple:
    """The terms of IMU_TERMS that params' (Python float) parameters make nonzero, in order.

    An absent term contributes exactly zero, so `imu_measure` with these terms has the law
    of the full model with fewer normals to draw and fewer operations per sample: the
    engine fixes them statically per config (`Schedule.imu_terms`).
    """
    return ("white",) + tuple(t for t, names in _TERM_PARAMS.items() if any(getattr(params, f) for f in names))


def imu_noise_dim(terms=IMU_TERMS):
    """Columns of z that `imu_measure` needs for `terms`: 6 per noise-driven term."""
    return 6 * sum(t in terms for t in _NOISE_TERMS)


def imu_grade(name) -> ImuParams:
    """The SI parameters of a named grade (see the module docstring for the sources)."""
    return ImuConfig(grade=name).params()


class ImuMeasurement(NamedTuple):
    """One IMU sample as measured: specific force f_b (m/s^2) and angular rate w_ib (rad/s) [3]."""

    f_b: jax.Array
    w_ib: jax.Array


class ImuState(NamedTuple):
    """Per-track IMU error state.

    accel_bias, gyro_bias [3]: turn-on bias (plus its random walk); accel_gm, gyro_gm [3]:
    Gauss-Markov biases; accel_matrix, gyro_matrix [3,3]: I + S + M; gyro_g_matrix [3,3]: B_g;
    accel_residual (m/s), gyro_residual (rad) [3]: quantisation remainders carried forward.
    After `imu_measure` the biases are those of the sample it returned.
    """

    accel_bias: jax.Array
    gyro_bias: jax.Array
    accel_gm: jax.Array
    gyro_gm: jax.Array
    accel_matrix: jax.Array
    gyro_matrix: jax.Array
    gyro_g_matrix: jax.Array
    accel_residual: jax.Array
    gyro_residual: jax.Array


_OFF_DIAGONAL = np.array([1, 2, 3, 5, 6, 7])  # NumPy: importing tanjax must not start a JAX backend


def _sensor_matrix(scale_factor, misalignment):
    """I + diag(scale_factor) + M, with the six off-diagonal misalignments of M."""
    m = jnp.zeros(9).at[_OFF_DIAGONAL].set(misalignment).reshape(3, 3)
    return jnp.eye(3) + jnp.diag(scale_factor) + m


def init_imu(key, params: ImuParams) -> ImuState:
    """Draw a track's turn-on errors; the Gauss-Markov biases start in their stationary law."""
    z = jax.random.normal(key, (39,))
    return ImuState(
        accel_bias=params.accel_bias * z[0:3],
        gyro_bias=params.gyro_bias * z[3:6],
        accel_gm=params.accel_gm_sigma * z[6:9],
        gyro_gm=params.gyro_gm_sigma * z[9:12],
        accel_matrix=_sensor_matrix(params.accel_scale_factor * z[12:15], params.accel_misalignment * z[18:24]),
        gyro_matrix=_sensor_matrix(params.gyro_scale_factor * z[15:18], params.gyro_misalignment * z[24:30]),
        gyro_g_matrix=params.gyro_g_sensitivity * z[30:39].reshape(3, 3),
        accel_residual=jnp.zeros(3),
        gyro_residual=jnp.zeros(3),
    )


def _quantize(rate, residual, quantum, dt):
    """Round the increment rate dt + residual to the quantum; return (rate, new residual)."""
    increment = rate * dt + residual
    on = quantum > 0
    q = jnp.where(on, quantum, 1.0)
    out = jnp.where(on, q * jnp.round(increment / q), increment)
    return out / dt, increment - out


def imu_measure(state: ImuState, params: ImuParams, z, f_b, w_ib, dt, terms=IMU_TERMS):
    """One IMU sample: true (f_b, w_ib) [3] -> (state, ImuMeasurement), with only the error
    terms in `terms` (`imu_terms`; the others are taken as zero).

    z: [imu_noise_dim(terms)] standard normals, six per noise-driven term present, in the
    order of IMU_TERMS (accel 0:3, gyro 3:6 of each).
    """
    if z.shape[-1] != imu_noise_dim(terms):
        raise ValueError(f"imu_measure: terms {terms} need z of {imu_noise_dim(terms)} columns, got {z.shape[-1]}")
    for t, names in _TERM_PARAMS.items():
        if t not in terms and any(isinstance(v, (int, float)) and v != 0 for v in (getattr(params, f) for f in names)):
            raise ValueError(f"imu_measure: the parameters set a {t} term, but terms {terms} leave it out")
    start = {t: 6 * i for i, t in enumerate(t for t in _NOISE_TERMS if t in terms)}
    noise = {t: (z[i : i + 3], z[i + 3 : i + 6]) for t, i in start.items()}  # accel, gyro
    sqrt_dt = jnp.sqrt(dt)
    f, w = f_b, w_ib
    if "matrices" in terms:
        f, w = matvec3(state.accel_matrix, f_b), matvec3(state.gyro_matrix, w_ib)
    if "g_sensitivity" in terms:
        w = w + matvec3(state.gyro_g_matrix, f_b)
    accel_bias, gyro_bias = state.accel_bias, state.gyro_bias
    if "random_walk" in terms:
        z_a, z_g = noise["random_walk"]
        accel_bias = accel_bias + params.accel_rrw * sqrt_dt * z_a
        gyro_bias = gyro_bias + params.gyro_rrw * sqrt_dt * z_g
    f, w = f + accel_bias, w + gyro_bias
    accel_gm, gyro_gm = state.accel_gm, state.gyro_gm
    if "gauss_markov" in terms:
        z_a, z_g = noise["gauss_markov"]
        accel_gm = gauss_markov(accel_gm, z_a, params.accel_gm_sigma, params.accel_gm_tau, dt)
        gyro_gm = gauss_markov(gyro_gm, z_g, params.gyro_gm_sigma, params.gyro_gm_tau, dt)
        f, w = f + accel_gm, w + gyro_gm
    z_a, z_g = noise["white"]
    f, w = f + (params.vrw / sqrt_dt) * z_a, w + (params.arw / sqrt_dt) * z_g
    accel_residual, gyro_residual = state.accel_residual, state.gyro_residual
    if "quantization" in terms:
        f, accel_residual = _quantize(f, accel_residual, params.accel_quantum, dt)
        w, gyro_residual = _quantize(w, gyro_residual, params.gyro_quantum, dt)
    state = state._replace(
        accel_bias=accel_bias,
        gyro_bias=gyro_bias,
        accel_gm=accel_gm,
        gyro_gm=gyro_gm,
        accel_residual=accel_residual,
        gyro_residual=gyro_residual,
    )
    return state, ImuMeasurement(f, w)


def imu_bias(state: ImuState):
    """The additive (accel, gyro) bias [3] of the current sample: turn-on + Gauss-Markov.

    This is what the filter's bias states estimate (estimate minus this = bias error).
    """
    return state.accel_bias + state.accel_gm, state.gyro_bias + state.gyro_gm
