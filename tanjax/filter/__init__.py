"""Error-state Kalman filter integrated with the strapdown INS (paper section 5): the paper's
17 states and the barometer's error and scale factor (`baro_bias_state`; off, the paper's
17-state form).

Error state (estimate minus truth): position NED (m) 0:3, velocity NED (m/s) 3:6,
attitude error phi (rad, C^_bn = exp([phi x]) C_bn) 6:9, accelerometer bias 9:12, gyro
drift 12:15, receiver clock bias (m) 15, clock drift (m/s) 16, barometer error (m) 17,
barometer scale factor (-) 18.
Closed loop: every update feeds its error estimate back into the INS, the bias, clock and
barometer estimates and resets the error state, so an `Estimate` carries only the corrected
states and P.

Per track and filter epoch: integrate the IMU compensated with `est.accel_bias`,
`est.gyro_bias`, then `predict`, then any of the `update_*` functions, each with an
`enabled` mask; each returns (est, UpdateInfo). `<aid>_model` builds the aid's
`Linearized` measurement (residual, H, R) at an estimate, for `error_update`.
"""

from tanjax.filter._config import (
    MAX_GATE_ROWS,
    FilterConfig,
    FilterParams,
    NoiseModel,
    filter_params,
    gate_thresholds,
    noise_model,
)
from tanjax.filter._measurements import (
    PositionFix,
    baro_altitude,
    baro_model,
    map_height_model,
    nonholonomic_model,
    odometer_model,
    position_fix_model,
    pseudorange_model,
    update_baro,
    update_map_height,
    update_nonholonomic,
    update_odometer,
    update_position_fix,
    update_pseudoranges,
)
from tanjax.filter._model import (
    BARO_SCALE,
    N_STATES,
    ProcessNoise,
    discretize,
    error_dynamics,
    horizontal_acceleration_jacobian,
    transition,
)
from tanjax.filter._predict import predict
from tanjax.filter._state import BaroEstimate, Estimate, correct_nav, feedback, init_estimate, widen_position
from tanjax.filter._update import Linearized, UpdateInfo, error_update

__all__ = [
    "BARO_SCALE",
    "MAX_GATE_ROWS",
    "BaroEstimate",
    "N_STATES",
    "Estimate",
    "FilterConfig",
    "FilterParams",
    "NoiseModel",
    "Linearized",
    "PositionFix",
    "ProcessNoise",
    "UpdateInfo",
    "baro_altitude",
    "baro_model",
    "map_height_model",
    "correct_nav",
    "discretize",
    "error_dynamics",
    "horizontal_acceleration_jacobian",
    "error_update",
    "feedback",
    "filter_params",
    "noise_model",
    "gate_thresholds",
    "init_estimate",
    "nonholonomic_model",
    "odometer_model",
    "position_fix_model",
    "predict",
    "pseudorange_model",
    "transition",
    "update_baro",
    "update_map_height",
    "update_nonholonomic",
    "update_odometer",
    "update_position_fix",
    "update_pseudoranges",
    "widen_position",
]
