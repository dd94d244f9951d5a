"""Waypoint guidance on the terrain: the truth trajectory of paper section 3.

Per IMU step, from the state at t_k:

    yaw(k+1)   = yaw(k) + clip(wrap(bearing to the waypoint - yaw(k)), +-max_yaw_rate dt)
    speed(k+1) = V (ramped at max_accel from rest; braking onto the last waypoint when not looping)
    pitch(k+1) = arctan(slope of the ground surface along yaw(k+1) at p(k+1))
    C_bn(k+1)  = R_z(yaw) R_y(pitch),  roll = 0,    v(k+1) = C_bn(k+1) [speed, 0, 0]
    p(k+1)     = ins.position_update(p(k), v(k), v(k+1), dt)

p(k+1) needs v(k+1) and v(k+1) needs the slope at p(k+1): the slope is taken at the
position predicted with pitch(k), which differs from p(k+1) by V dt (cos pitch(k) -
cos pitch(k+1)) / 2, micrometres. The height is never forced onto the ground (through
the trapezoid that recursion oscillates): it integrates the slope of the ground.

The ground is the map's bicubic (Catmull-Rom, C1) surface, `terrain.height_bicubic`: it
passes through every grid height and its slope is continuous, so the pitch has no steps at
cell edges and the trapezoidal height integration stays on the surface to millimetres
(`surface_offset`); on the bilinear surface the slope jumps at every cell edge.
"""

import math
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tanjax import earth, ins, terrain
from tanjax.rotations import dcm_from_euler
from tanjax.scenario._config import ScenarioConfig, ScenarioError, ScenarioParams, _fmt
from tanjax.scenario._truth import Truth, errorless_imu
from tanjax.terrain import TerrainMap, covers


def _wrap(angle):
    """Angle wrapped to [-pi, pi)."""
    return (angle + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _velocity(speed, pitch, yaw):
    """C_bn [speed, 0, 0] for roll = 0."""
    cp = jnp.cos(pitch)
    return speed * jnp.stack([cp * jnp.cos(yaw), cp * jnp.sin(yaw), -jnp.sin(pitch)])


def _slope_pitch(m, lat, lon, h, yaw):
    """arctan of the ground slope along `yaw`, for travel at height h (a metre of ground
    distance at height h spans 1 / (R + h) rad)."""
    grad, _ = terrain.gradient_bicubic(m, lat, lon)
    r_m, r_n = earth.radii(lat)
    slope = grad[0] * jnp.cos(yaw) * r_m / (r_m + h) + grad[1] * jnp.sin(yaw) * r_n / (r_n + h)
    return jnp.arctan(slope)


class _Drive(NamedTuple):
    lat: jax.Array
    lon: jax.Array
    h: jax.Array
    v_ned: jax.Array
    yaw: jax.Array
    pitch: jax.Array
    speed: jax.Array
    waypoint: jax.Array  # index of the waypoint being driven to
    turned: jax.Array  # heading change since the last waypoint switch (rad)


@partial(jax.jit, static_argnames=("n_steps", "loop"))
def _drive(m: TerrainMap, wp_lat, wp_lon, limits, n_steps, loop):
    """The guidance loop; returns the _Drive record at t_0..t_T."""
    v_max, yaw_rate, accel, radius, sensor_height, dt, start_speed = limits
    n_wp = wp_lat.shape[0]

    def target(lat, lon, h, idx):
        d = earth.geodetic_to_ned_offset(lat, lon, h, wp_lat[idx], wp_lon[idx], h)
        return jnp.hypot(d[0], d[1]), jnp.arctan2(d[1], d[0])

    def step(s: _Drive, _):
        dist, _ = target(s.lat, s.lon, s.h, s.waypoint)
        final = (s.waypoint == n_wp - 1) & (not loop)
        switch = (dist < radius) & ~final
        idx = jnp.where(switch, (s.waypoint + 1) % n_wp, s.waypoint)
        dist, bearing = target(s.lat, s.lon, s.h, idx)
        parked = final & (dist < radius)
        dyaw = jnp.where(parked, 0.0, jnp.clip(_wrap(bearing - s.yaw), -yaw_rate * dt, yaw_rate * dt))
        yaw = _wrap(s.yaw + dyaw)
        braking = jnp.sqrt(2.0 * accel * jnp.maximum(dist - radius, 0.0))
        cruise = jnp.where(final, jnp.minimum(v_max, braking), v_max)
        speed = jnp.clip(cruise, s.speed - accel * dt, s.speed + accel * dt)
        predicted = ins.position_update(s.lat, s.lon, s.h, s.v_ned, _velocity(speed, s.pitch, yaw), dt)
        pitch = _slope_pitch(m, *predicted, yaw)
        v = _velocity(speed, pitch, yaw)
        lat, lon, h = ins.position_update(s.lat, s.lon, s.h, s.v_ned, v, dt)
        turned = jnp.where(switch, 0.0, s.turned) + dyaw
        new = _Drive(lat, lon, h, v, yaw, pitch, speed, idx, turned)
        return new, new

    lat0, lon0 = wp_lat[0], wp_lon[0]
    h0 = terrain.height_bicubic(m, lat0, lon0)[0] + sensor_height
    _, yaw0 = target(lat0, lon0, h0, 1)
    pitch0 = _slope_pitch(m, lat0, lon0, h0, yaw0)
    speed0 = jnp.asarray(start_speed, dtype=jnp.float64)
    first = _Drive(
        lat0,
        lon0,
        h0,
        _velocity(speed0, pitch0, yaw0),
        yaw0,
        pitch0,
        speed0,
        jnp.asarray(1, dtype=jnp.int32),
        jnp.zeros(()),
    )
    _, rest = jax.lax.scan(step, first, None, length=n_steps)
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)


def _place(lat, lon):
    return f"({math.degrees(lat):.5f}, {math.degrees(lon):.5f}) deg"


def _check_waypoints(cfg: ScenarioConfig, p: ScenarioParams, m: TerrainMap):
    """Waypoints on the map, legs long enough for the turns and for the final stop."""
    for i, (lat, lon) in enumerate(zip(p.waypoint_lat, p.waypoint_lon)):
        if not covers(m, np.array([lat]), np.array([lon]), p.margin)[0]:
            raise ScenarioError(
                f"scenario.waypoints[{i}] = {_fmt(cfg.waypoints[i])}: at {_place(lat, lon)}, off the map "
                f"or within tercom_margin_m = {p.margin:g} of its edge"
            )
    zero = np.zeros_like(p.waypoint_lat)
    ne = np.asarray(
        earth.geodetic_to_ned_offset(p.waypoint_lat[0], p.waypoint_lon[0], 0.0, p.waypoint_lat, p.waypoint_lon, zero)
    )[:, :2]
    n = len(ne)
    legs = range(n) if p.loop else range(n - 1)
    for i in legs:
        j = (i + 1) % n
        if np.hypot(*(ne[j] - ne[i])) <= p.waypoint_radius:
            raise ScenarioError(
                f"scenario.waypoints[{j}] = {_fmt(cfg.waypoints[j])}: within waypoint_radius_m = "
                f"{p.waypoint_radius:g} of waypoints[{i}]"
            )
    r_turn = p.speed / p.max_yaw_rate
    corners = range(n) if p.loop else range(1, n - 1)
    for i in corners:
        prev, nxt = ne[(i - 1) % n], ne[(i + 1) % n]
        u = (ne[i] - prev) / np.hypot(*(ne[i] - prev))
        start = ne[i] - p.waypoint_radius * u  # where the vehicle switches to the next waypoint
        to_next = nxt - start
        side = np.sign(u[0] * to_next[1] - u[1] * to_next[0])  # +1: next waypoint to the right
        centre = start + side * r_turn * np.array([-u[1], u[0]])
        if side != 0 and np.hypot(*(nxt - centre)) <= r_turn:
            k = (i + 1) % n
            raise ScenarioError(
                f"scenario.waypoints[{k}] = {_fmt(cfg.waypoints[k])}: too close after the turn at "
                f"waypoints[{i}]: it lies inside the turning circle of radius speed_mps / "
                f"max_yaw_rate = {r_turn:.0f} m (speed_mps = {p.speed:g}, max_yaw_rate_deg_per_s = "
                f"{math.degrees(p.max_yaw_rate):g})"
            )
    if not p.loop:
        last = np.hypot(*(ne[-1] - ne[-2]))
        braking = p.speed**2 / (2 * p.max_accel) + p.waypoint_radius
        if last < braking:
            raise ScenarioError(
                f"scenario.waypoints[{n - 1}] = {_fmt(cfg.waypoints[-1])}: the last leg ({last:.0f} m) is "
                f"shorter than the stopping distance speed_mps^2 / (2 max_accel_mps2) + waypoint_radius_m "
                f"= {braking:.0f} m (loop = false)"
            )


def _check_trajectory(cfg: ScenarioConfig, p: ScenarioParams, m: TerrainMap, d: _Drive):
    """The drive stays on the map, reaches its waypoints and keeps the pitch limit."""
    lat, lon = np.asarray(d.lat), np.asarray(d.lon)
    void = ~(np.isfinite(np.asarray(d.pitch)) & np.isfinite(np.asarray(d.h)))
    if void.any():  # NaN heights met well inside the map (near the edge: the map ends, below)
        k = max(int(np.argmax(void)) - 1, 0)  # the last finite point (a NaN slope makes p(k+1) NaN)
        if covers(m, lat[k : k + 1], lon[k : k + 1], 2.0 * float(np.max(m.spacing_m)))[0]:
            raise ScenarioError(
                f"scenario.waypoints: the trajectory crosses map cells without heights (voids) at "
                f"t = {k * p.dt:.2f} s, {_place(lat[k], lon[k])}"
            )
    ok, k = covers(m, lat, lon, p.margin)
    if not ok:
        raise ScenarioError(
            f"scenario.tercom_margin_m = {p.margin:g}: the trajectory leaves the map or comes within "
            f"the margin of its edge at t = {k * p.dt:.2f} s, {_place(lat[k], lon[k])} (check the waypoints)"
        )
    turned = np.abs(np.asarray(d.turned))
    if turned.max() > 2 * np.pi:
        k = int(np.argmax(turned > 2 * np.pi))
        i = int(d.waypoint[k])
        raise ScenarioError(
            f"scenario.waypoints[{i}] = {_fmt(cfg.waypoints[i])}: unreachable, the vehicle circles "
            f"around it from t = {k * p.dt:.2f} s: it is too close to the previous waypoint for the turn "
            f"radius speed_mps / max_yaw_rate = {p.speed / p.max_yaw_rate:.0f} m"
        )
    pitch = np.abs(np.asarray(d.pitch))
    if np.isfinite(p.max_pitch) and pitch.max() > p.max_pitch:
        k = int(np.argmax(pitch > p.max_pitch))
        raise ScenarioError(
            f"scenario.max_pitch_deg = {cfg.max_pitch_deg:g}: the pitch reaches "
            f"{math.degrees(float(d.pitch[k])):.2f} deg at t = {k * p.dt:.2f} s, {_place(lat[k], lon[k])}"
        )


def build_truth(cfg: ScenarioConfig, terrain_map: TerrainMap) -> Truth:
    """The truth trajectory and its errorless IMU for a scenario on a map.

    Raises ScenarioError (naming the config key) for a waypoint off the map, legs too
    short for the turn radius or the final stop, a trajectory that leaves the map (with
    `tercom_margin_m`), or a pitch beyond `max_pitch_deg`.
    """
    p = cfg.params(terrain_map)
    _check_waypoints(cfg, p, terrain_map)
    limits = jnp.array([p.speed, p.max_yaw_rate, p.max_accel, p.waypoint_radius, p.sensor_height, p.dt, p.start_speed])
    d = _drive(
        terrain_map, jnp.asarray(p.waypoint_lat), jnp.asarray(p.waypoint_lon), limits, n_steps=p.n_steps, loop=p.loop
    )
    _check_trajectory(cfg, p, terrain_map, d)
    euler = jnp.stack([jnp.zeros_like(d.pitch), d.pitch, d.yaw], axis=-1)
    C_bn = dcm_from_euler(euler[:, 0], euler[:, 1], euler[:, 2])
    f_b, w_ib = errorless_imu(d.lat, d.lon, d.h, d.v_ned, C_bn, p.dt)
    time_s = jnp.arange(p.n_steps + 1) * p.dt
    return Truth(time_s, d.lat, d.lon, d.h, d.v_ned, euler, f_b, w_ib, p.dt)


class ScenarioSummary(NamedTuple):
    """What a built trajectory did: extent, pitch extremes, how well it kept to the ground."""

    duration_s: float
    path_length_m: float
    max_pitch_deg: float  # signed pitch of largest magnitude
    max_pitch_time_s: float
    max_pitch_lat_deg: float
    max_pitch_lon_deg: float
    max_yaw_rate_deg_per_s: float
    max_surface_offset_m: float  # max |h - sensor height - ground|
    rms_surface_offset_m: float

    def describe(self) -> str:
        """A few lines for the CLI."""
        return "\n".join(
            [
                f"duration      {self.duration_s:.2f} s, path {self.path_length_m / 1000:.3f} km",
                f"max pitch     {self.max_pitch_deg:+.2f} deg at t = {self.max_pitch_time_s:.2f} s "
                f"({self.max_pitch_lat_deg:.5f}, {self.max_pitch_lon_deg:.5f}) deg",
                f"max yaw rate  {self.max_yaw_rate_deg_per_s:.3f} deg/s",
                f"on the ground max |offset| {self.max_surface_offset_m * 1000:.3f} mm, "
                f"rms {self.rms_surface_offset_m * 1000:.3f} mm",
            ]
        )


def surface_offset(truth: Truth, terrain_map: TerrainMap, sensor_height_m):
    """h - sensor height - ground height (`terrain.height_bicubic`) along the truth [T+1] (m)."""
    ground, _ = terrain.height_bicubic(terrain_map, jnp.asarray(truth.lat), jnp.asarray(truth.lon))
    return jnp.asarray(truth.h) - sensor_height_m - ground


def scenario_summary(truth: Truth, terrain_map: TerrainMap, sensor_height_m) -> ScenarioSummary:
    """Summary numbers of a truth trajectory (for reports and the CLI)."""
    pitch = np.asarray(truth.euler)[:, 1]
    k = int(np.argmax(np.abs(pitch)))
    yaw_rate = np.abs(np.diff(np.unwrap(np.asarray(truth.euler)[:, 2]))) / truth.dt
    v = np.asarray(truth.v_ned)
    offset = np.asarray(surface_offset(truth, terrain_map, sensor_height_m))
    return ScenarioSummary(
        duration_s=float(truth.time_s[-1] - truth.time_s[0]),
        path_length_m=float(
            np.sum(0.5 * (np.linalg.norm(v[1:], axis=-1) + np.linalg.norm(v[:-1], axis=-1))) * truth.dt
        ),
        max_pitch_deg=math.degrees(pitch[k]),
        max_pitch_time_s=float(truth.time_s[k]),
        max_pitch_lat_deg=math.degrees(float(truth.lat[k])),
        max_pitch_lon_deg=math.degrees(float(truth.lon[k])),
        max_yaw_rate_deg_per_s=math.degrees(float(yaw_rate.max())) if yaw_rate.size else 0.0,
        max_surface_offset_m=float(np.max(np.abs(offset))),
        rms_surface_offset_m=float(np.sqrt(np.mean(offset**2))),
    )
