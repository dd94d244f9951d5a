"""The [scenario] config section and its SI parameters."""

import dataclasses
import math
from typing import NamedTuple

import numpy as np

from tanjax import earth
from tanjax._errors import InputError
from tanjax.terrain import TerrainMap

field = dataclasses.field


class ScenarioError(InputError):
    """A scenario that cannot be driven; the message names the config key and value."""


# A loop of 22.5 km (one lap in 750 s at 30 m/s) over the rough middle of the embedded
# Jacksboro DEM, crossing the fault valley twice; its pitch stays below the paper's 30 deg.
JACKSBORO_ROUTE = (
    (36.632, -84.255),
    (36.600, -84.211),
    (36.561, -84.248),
    (36.594, -84.300),
)


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """Waypoint route and vehicle limits (paper section 3).

    The vehicle starts on the first waypoint heading for the second, drives at
    `speed_mps` along its roll axis, turns toward the next waypoint at most at
    `max_yaw_rate_deg_per_s`, and switches to the following waypoint within
    `waypoint_radius_m` of it. With `loop` the route repeats; without, the vehicle brakes
    at `max_accel_mps2` to a stop on the last waypoint and stands there until
    `duration_s`. With `start_from_rest` it accelerates from zero at `max_accel_mps2`.
    """

    waypoints: tuple[tuple[float, float], ...] = field(
        default=JACKSBORO_ROUTE,
        metadata={
            "min": -1e7,
            "max": 1e7,
            "doc": "route points: [lat_deg, lon_deg], or [north_m, east_m] (waypoint_frame)",
        },
    )
    waypoint_frame: str = field(
        default="lat_lon_deg",
        metadata={"choices": ("lat_lon_deg", "north_east_m"), "doc": "how waypoints are given"},
    )
    waypoint_origin_deg: tuple[float, ...] = field(
        default=(),
        metadata={
            "min": -360.0,
            "max": 360.0,
            "doc": "[lat_deg, lon_deg] that north_east_m waypoints start from; empty: the "
            "map's metric origin (its centre for synthetic maps, cell [0, 0] for geographic ones)",
        },
    )
    waypoint_radius_m: float = field(
        default=10.0, metadata={"min": 0.1, "max": 10000.0, "doc": "switch to the next waypoint within this distance"}
    )
    speed_mps: float = field(default=30.0, metadata={"min": 0.1, "max": 200.0, "doc": "speed along the roll axis"})
    max_yaw_rate_deg_per_s: float = field(default=5.0, metadata={"min": 0.01, "max": 180.0})
    sensor_height_m: float = field(default=2.0, metadata={"min": 0.0, "max": 1000.0, "doc": "baro/IMU above ground"})
    imu_rate_hz: float = field(default=100.0, metadata={"min": 1.0, "max": 10000.0})
    duration_s: float = field(default=750.0, metadata={"min": 0.0, "max": 1e6})
    loop: bool = field(default=True, metadata={"doc": "repeat the route; else stop on the last waypoint"})
    max_pitch_deg: float | None = field(
        default=None,
        metadata={"min": 0.0, "max": 89.0, "doc": "reject a route whose pitch exceeds this (unset: no limit)"},
    )
    start_from_rest: bool = False
    max_accel_mps2: float = field(default=2.0, metadata={"min": 0.01, "max": 100.0})
    tercom_margin_m: float = field(
        default=1000.0,
        metadata={"min": 0.0, "max": 1e6, "doc": "distance the whole trajectory keeps from the map edge"},
    )

    def __post_init__(self):
        frames = ScenarioConfig.__dataclass_fields__["waypoint_frame"].metadata["choices"]
        if self.waypoint_frame not in frames:
            raise ScenarioError(f"waypoint_frame = {self.waypoint_frame!r}: expected one of {frames}")
        if len(self.waypoints) < 2:
            raise ScenarioError(f"waypoints = {_fmt(self.waypoints)}: a route needs at least 2 waypoints")
        for i, wp in enumerate(self.waypoints):
            if len(wp) != 2 or not all(math.isfinite(x) for x in wp):
                raise ScenarioError(f"waypoints[{i}] = {_fmt(wp)}: expected two finite numbers")
            if self.waypoint_frame == "lat_lon_deg" and not (abs(wp[0]) < 89.0 and abs(wp[1]) <= 360.0):
                raise ScenarioError(f"waypoints[{i}] = {_fmt(wp)}: not a [lat_deg, lon_deg] (|lat| < 89)")
        if len(self.waypoint_origin_deg) not in (0, 2) or (
            self.waypoint_origin_deg and abs(self.waypoint_origin_deg[0]) >= 89.0
        ):
            raise ScenarioError(
                f"waypoint_origin_deg = {_fmt(self.waypoint_origin_deg)}: "
                "expected [] or [lat_deg, lon_deg] (|lat| < 89)"
            )
        steps = self.duration_s * self.imu_rate_hz
        if abs(steps - round(steps)) > 1e-6 * max(1.0, steps) or round(steps) < 1:
            raise ScenarioError(
                f"duration_s = {self.duration_s}: must be a positive whole number of IMU steps "
                f"(imu_rate_hz = {self.imu_rate_hz})"
            )

    @property
    def turn_radius_m(self):
        """Smallest turn radius V / max yaw rate (m)."""
        return self.speed_mps / math.radians(self.max_yaw_rate_deg_per_s)

    def params(self, terrain_map: TerrainMap) -> "ScenarioParams":
        """SI parameters, with the waypoints as geodetic (rad) points on `terrain_map`."""
        lat, lon = waypoints_geodetic(self, terrain_map)
        nan = float("nan")
        return ScenarioParams(
            waypoint_lat=lat,
            waypoint_lon=lon,
            speed=self.speed_mps,
            max_yaw_rate=math.radians(self.max_yaw_rate_deg_per_s),
            sensor_height=self.sensor_height_m,
            dt=1.0 / self.imu_rate_hz,
            n_steps=int(round(self.duration_s * self.imu_rate_hz)),
            loop=self.loop,
            start_speed=0.0 if self.start_from_rest else self.speed_mps,
            max_accel=self.max_accel_mps2,
            waypoint_radius=self.waypoint_radius_m,
            max_pitch=nan if self.max_pitch_deg is None else math.radians(self.max_pitch_deg),
            margin=self.tercom_margin_m,
        )


class ScenarioParams(NamedTuple):
    """SI scenario parameters (rad, m, s); waypoints geodetic [n] (rad)."""

    waypoint_lat: np.ndarray
    waypoint_lon: np.ndarray
    speed: float
    max_yaw_rate: float
    sensor_height: float
    dt: float
    n_steps: int
    loop: bool
    start_speed: float
    max_accel: float
    waypoint_radius: float
    max_pitch: float  # NaN: no limit
    margin: float


def waypoints_geodetic(cfg: ScenarioConfig, terrain_map: TerrainMap):
    """Waypoints as geodetic (lat, lon) arrays in radians.

    north_east_m waypoints are tied to their origin with the radii of curvature there, the
    same first-order tie `tanjax.terrain.metric_map` uses for metric grids; the default
    origin is the map's metric origin, so on a metric map the waypoints are in its own
    north/east metres.
    """
    wp = np.asarray(cfg.waypoints, dtype=np.float64)
    if cfg.waypoint_frame == "lat_lon_deg":
        return np.radians(wp[:, 0]), np.radians(wp[:, 1])
    if cfg.waypoint_origin_deg:
        lat0, lon0 = (math.radians(x) for x in cfg.waypoint_origin_deg)
    else:
        lat0, lon0 = metric_origin(terrain_map)
    lat, lon, _ = earth.ned_offset_to_geodetic(lat0, lon0, 0.0, np.c_[wp, np.zeros(len(wp))])
    return np.asarray(lat), np.asarray(lon)


def metric_origin(m: TerrainMap):
    """(lat, lon) in rad of the point a metric map's north/east metres count from.

    Inverts `metric_map`'s cell [0, 0] = origin + first_ne_m / radii(origin) by fixed-point
    iteration (the radii change by 1e-7 relative per km: three passes reach round-off);
    a geographic map (origin_m = 0) gives its cell [0, 0].
    """
    first_n, first_e = (float(x) for x in m.origin_m)
    lat0, lon0 = float(m.lat0), float(m.lon0)
    lat = lat0
    for _ in range(3):
        lat = lat0 - first_n / float(earth.radii(lat)[0])
    return lat, lon0 - first_e / (float(earth.radii(lat)[1]) * math.cos(lat))


def _fmt(value):
    """A config value as TOML-like text."""
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else repr(value)
