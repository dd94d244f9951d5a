"""Sensor error models (paper section 4): IMU, barometer, odometer, GPS pseudoranges.

One interface for every sensor, written for one track and one sample:

    init_<sensor>(key, params) -> <Sensor>State            the track's turn-on constants
    <sensor>_measure(state, params, z, truth..., dt) -> (state, measurement)

The per-sample function takes the standard-normal draws `z` [*_NOISE_DIM] explicitly,
advances the error state over the interval dt that ends at the sample and returns the
new state and the measurement. Draw z with `noise_block(key, first, n, dim)`
(a counter-based stream: sample k's normals depend on the key and k alone), and a track's
errors depend on its key alone.
"""

from tanjax.sensors._baro import BARO_NOISE_DIM, BaroConfig, BaroParams, BaroState, baro_measure, init_baro
from tanjax.sensors._gps import (
    C_LIGHT,
    GPS_NOISE_DIM,
    N_SATELLITES,
    Constellation,
    GpsConfig,
    GpsMeasurement,
    GpsParams,
    GpsState,
    clock_transition,
    gps_constellation,
    gps_measure,
    gps_noise_dim,
    init_gps,
    satellite_positions,
)
from tanjax.sensors._imu import (
    IMU_GRADES,
    IMU_NOISE_DIM,
    IMU_TERMS,
    ImuConfig,
    ImuMeasurement,
    ImuParams,
    ImuState,
    imu_bias,
    imu_grade,
    imu_measure,
    imu_noise_dim,
    imu_terms,
    init_imu,
)
from tanjax.sensors._noise import G0, gauss_markov, noise_block
from tanjax.sensors._odometer import (
    ODOMETER_NOISE_DIM,
    OdometerConfig,
    OdometerParams,
    OdometerState,
    init_odometer,
    odometer_measure,
)

__all__ = [
    "BARO_NOISE_DIM",
    "C_LIGHT",
    "G0",
    "GPS_NOISE_DIM",
    "IMU_GRADES",
    "IMU_NOISE_DIM",
    "IMU_TERMS",
    "N_SATELLITES",
    "ODOMETER_NOISE_DIM",
    "BaroConfig",
    "BaroParams",
    "BaroState",
    "Constellation",
    "GpsConfig",
    "GpsMeasurement",
    "GpsParams",
    "GpsState",
    "ImuConfig",
    "ImuMeasurement",
    "ImuState",
    "ImuParams",
    "OdometerConfig",
    "OdometerParams",
    "OdometerState",
    "baro_measure",
    "clock_transition",
    "gauss_markov",
    "gps_constellation",
    "gps_measure",
    "gps_noise_dim",
    "imu_bias",
    "imu_measure",
    "imu_grade",
    "imu_noise_dim",
    "imu_terms",
    "init_baro",
    "init_gps",
    "init_imu",
    "init_odometer",
    "noise_block",
    "odometer_measure",
    "satellite_positions",
]
