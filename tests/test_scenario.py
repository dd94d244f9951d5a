"""Scenario planning: guidance, the ground-following truth, the errorless IMU, route errors."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

import tanjax
from tanjax import earth, scenario, terrain
from tanjax.rotations import mat3, rotvec_log
from tanjax.scenario import ScenarioConfig, ScenarioError

SPEED = 30.0


@pytest.fixture(scope="module")
def jacksboro():
    """The embedded real DEM (matplotlib's Jacksboro fault sample, 3 arc-second cells)."""
    return terrain.jacksboro()


@pytest.fixture(scope="module")
def paper_run(jacksboro):
    """750 s at 30 m/s around the default Jacksboro loop (one lap, four sharp corners)."""
    cfg = ScenarioConfig(speed_mps=SPEED, duration_s=750.0)
    return cfg, scenario.build_truth(cfg, jacksboro)


def _flat_map(height_m=100.0):
    """A level 30 km square (constant ellipsoidal height) with its origin at 45 N, 10 E."""
    return terrain.metric_map(np.full((301, 301), height_m), math.radians(45.0), math.radians(10.0), 100.0, 100.0)


def _flat_route(waypoints, **kw):
    """Three north/east waypoints, 400 s, no loop: one compiled drive for all flat-map tests."""
    kw = {"waypoint_frame": "north_east_m", "duration_s": 400.0, "loop": False, **kw}
    return ScenarioConfig(waypoints=waypoints, **kw)


def _horizontal_m(lat, lon, lat_ref, lon_ref):
    r_m, r_n = earth.radii(lat_ref)
    return np.hypot((lat - lat_ref) * r_m, (lon - lon_ref) * r_n * np.cos(lat_ref))


def test_strapdown_of_the_errorless_imu_reproduces_the_truth(paper_run):
    """The issue's round trip on real terrain, 750 s at 30 m/s.

    The IMU is the exact inverse of the discrete mechanization, so only round-off
    separates the two: ~1e-16 relative per step, amplified over 75k steps by the
    unstable vertical channel (time constant ~ sqrt(R / 2g) = 570 s) to ~1e-8 m.
    1e-5 m / 1e-9 rad leave three orders of margin and are far inside the issue's
    0.5 m / 1e-4 rad (asserted too).
    """
    cfg, truth = paper_run
    assert truth.f_b.shape == (75_000, 3) and truth.lat.shape == (75_001,)
    nav = tanjax.strapdown(scenario.initial_nav(truth), scenario.imu_record(truth), truth.dt)
    horizontal = _horizontal_m(np.asarray(nav.lat), np.asarray(nav.lon), np.asarray(truth.lat), np.asarray(truth.lon))
    vertical = np.abs(np.asarray(nav.h - truth.h))
    attitude = np.linalg.norm(
        np.asarray(rotvec_log(mat3(jnp.swapaxes(scenario.attitude(truth), -1, -2), nav.C_bn))), axis=-1
    )
    assert horizontal.max() < 0.5 and vertical.max() < 0.5 and attitude.max() < 1e-4
    assert horizontal.max() < 1e-5 and vertical.max() < 1e-5 and attitude.max() < 1e-9
    assert np.abs(np.asarray(nav.v_ned - truth.v_ned)).max() < 1e-7


def test_truth_stays_on_the_ground(paper_run, jacksboro):
    """h = ground + sensor height along the whole lap: the height integrates the slope of
    the C1 bicubic surface with the trapezoid, whose error per 0.3 m step is
    ~ ds^2 |jump of h''| / 8 at a cell edge (~1e-5 m) and averages out; 1 cm is the
    cm-level bound the design asks for (measured: 0.2 mm)."""
    cfg, truth = paper_run
    offset = np.asarray(scenario.surface_offset(truth, jacksboro, cfg.sensor_height_m))
    assert np.abs(offset).max() < 0.01
    # The terrain really is rough here: the lap climbs and descends hundreds of metres.
    assert np.ptp(np.asarray(truth.h)) > 300.0


def test_motion_is_constant_speed_along_the_roll_axis(paper_run):
    """v(k) = C_bn(k) [V, 0, 0] and roll = 0 at every step (to round-off)."""
    _, truth = paper_run
    C = np.asarray(scenario.attitude(truth))
    v_body = np.einsum("kji,kj->ki", C, np.asarray(truth.v_ned))
    np.testing.assert_allclose(v_body[:, 0], SPEED, rtol=1e-13)
    np.testing.assert_allclose(v_body[:, 1:], 0.0, atol=1e-12)
    assert np.all(np.asarray(truth.euler)[:, 0] == 0.0)


def test_yaw_rate_never_exceeds_the_limit(paper_run):
    """|d yaw / dt| <= max_yaw_rate at every step (the guidance clips it; 1e-9 relative
    covers the round-off of the angle wrapping), and the corners do use the full rate."""
    cfg, truth = paper_run
    limit = math.radians(cfg.max_yaw_rate_deg_per_s)
    rate = np.abs(np.diff(np.unwrap(np.asarray(truth.euler)[:, 2]))) / truth.dt
    assert rate.max() <= limit * (1 + 1e-9)
    assert rate.max() >= limit * (1 - 1e-9)
    # The gyros see it: the body z rate minus the navigation-frame rate is yaw_dot cos(pitch).
    assert np.abs(np.asarray(truth.w_ib)[:, 2]).max() < limit + 2 * earth.OMEGA_E


def test_pitch_is_the_arctangent_of_the_along_track_slope(paper_run, jacksboro):
    """pitch(k) = arctan(dh/ds) of the ground along the heading at the truth position.

    The slope is an independent central difference of the bicubic height over +-1 mm
    along the heading. Its error: a jump of h'' (up to ~1e-2 /m on this terrain) at a cell
    edge costs eps |jump| / 4 ~ 3e-6; the guidance takes the slope at the position
    predicted with the previous pitch (micrometres off: ~1e-8 rad). Tolerance 1e-5 rad.
    """
    cfg, truth = paper_run
    k = np.arange(0, truth.lat.shape[0], 37)
    lat, lon, h = (np.asarray(a)[k] for a in (truth.lat, truth.lon, truth.h))
    pitch, yaw = np.asarray(truth.euler)[k, 1], np.asarray(truth.euler)[k, 2]
    eps = 1e-3
    r_m, r_n = earth.radii(lat)
    dlat = eps * np.cos(yaw) / (r_m + h)
    dlon = eps * np.sin(yaw) / ((r_n + h) * np.cos(lat))
    ground = lambda s: np.asarray(terrain.height_bicubic(jacksboro, lat + s * dlat, lon + s * dlon)[0])
    slope = (ground(1.0) - ground(-1.0)) / (2 * eps)
    np.testing.assert_allclose(pitch, np.arctan(slope), atol=1e-5)
    assert np.abs(pitch).max() > math.radians(20.0)  # the test covers real slopes


@pytest.mark.parametrize("heading", ["north", "east"])
def test_straight_level_motion_gives_the_closed_form_imu(heading):
    """Straight, level, constant speed over a level map: C_bn and v are constant, so eq. 3
    reduces to f_b = C_bn^T ((2 w_ie + w_en) x v - g_n) (= -g up to the Coriolis terms)
    and the gyros see only the navigation-frame rate, w_ib = C_bn^T (w_ie + w_en).
    Reference: NumPy, from the WGS-84 formulas. Tolerances: the differencing
    (v(k+1) - v(k)) / dt of 30 m/s values is good to ~1e-12 m/s^2, the rotation log of
    a 1e-6 rad step to ~1e-15 rad/s.
    """
    m = _flat_map()
    north, east = (15_000.0, 0.0) if heading == "north" else (0.0, 15_000.0)
    # 400 s cover 12 km of the 15 km first leg: no waypoint is reached, no turn.
    cfg = _flat_route(((1000.0, 1000.0), (1000.0 + north, 1000.0 + east), (29000.0, 29000.0)), tercom_margin_m=0.0)
    truth = scenario.build_truth(cfg, m)
    lat, h, v = np.asarray(truth.lat)[:-1], np.asarray(truth.h)[:-1], np.asarray(truth.v_ned)[:-1]
    np.testing.assert_allclose(h, 100.0 + cfg.sensor_height_m, atol=1e-9)
    np.testing.assert_allclose(np.asarray(truth.euler)[:, 1], 0.0, atol=1e-15)
    yaw = 0.0 if heading == "north" else math.pi / 2
    C = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(v, np.broadcast_to(C[:, 0] * SPEED, v.shape), atol=1e-12)

    a, e2, omega = 6378137.0, 6.69437999014e-3, 7.292115e-5
    r_n = a / np.sqrt(1 - e2 * np.sin(lat) ** 2)
    r_m = r_n * (1 - e2) / (1 - e2 * np.sin(lat) ** 2)
    w_ie = omega * np.stack([np.cos(lat), 0 * lat, -np.sin(lat)], -1)
    w_en = np.stack([v[:, 1] / (r_n + h), -v[:, 0] / (r_m + h), -v[:, 1] * np.tan(lat) / (r_n + h)], -1)
    g_n = np.stack([0 * lat, 0 * lat, np.asarray(earth.gravity(lat, h))], -1)
    f_ref = (np.cross(2 * w_ie + w_en, v) - g_n) @ C  # rows: C^T (...)
    w_ref = (w_ie + w_en) @ C
    np.testing.assert_allclose(np.asarray(truth.f_b), f_ref, atol=1e-9)
    np.testing.assert_allclose(np.asarray(truth.w_ib), w_ref, atol=1e-14)
    coriolis = 2 * omega * SPEED + SPEED**2 / a
    assert np.abs(np.asarray(truth.f_b) - np.array([0.0, 0.0, -9.806])).max() < coriolis + 0.01


def test_start_from_rest_and_stop_on_the_last_waypoint():
    """Speed ramps up at max_accel from zero, and without `loop` the vehicle brakes at
    max_accel to a stop within waypoint_radius_m of the last waypoint and stays there;
    the strapdown round trip still holds through the stop (tolerances as above)."""
    m = _flat_map()
    cfg = _flat_route(
        ((2000.0, 2000.0), (2000.0, 6000.0), (5000.0, 6000.0)),
        start_from_rest=True,
        max_accel_mps2=1.5,
        tercom_margin_m=500.0,
    )
    truth = scenario.build_truth(cfg, m)
    speed = np.linalg.norm(np.asarray(truth.v_ned), axis=-1)
    t = np.asarray(truth.time_s)
    ramp = t < SPEED / 1.5
    np.testing.assert_allclose(speed[ramp], 1.5 * t[ramp], atol=1e-9)
    assert np.all(np.abs(np.diff(speed)) <= 1.5 * truth.dt * (1 + 1e-9))
    lat, lon = scenario.waypoints_geodetic(cfg, m)
    stopped = (speed == 0.0) & (t > 0.0)
    assert stopped[-1] and np.all(stopped[np.argmax(stopped) :])
    dist = _horizontal_m(np.asarray(truth.lat), np.asarray(truth.lon), lat[-1], lon[-1])
    assert dist[stopped].max() < cfg.waypoint_radius_m
    nav = tanjax.strapdown(scenario.initial_nav(truth), scenario.imu_record(truth), truth.dt)
    assert (
        _horizontal_m(np.asarray(nav.lat), np.asarray(nav.lon), np.asarray(truth.lat), np.asarray(truth.lon)).max()
        < 1e-5
    )


def test_north_east_waypoints_are_metres_from_their_origin():
    """north_east_m waypoints are tied to the origin with its radii of curvature (the
    metric_map tie): an independent NumPy conversion agrees to 1e-12 rad."""
    m = _flat_map()
    cfg = ScenarioConfig(
        waypoints=((1000.0, 2000.0), (-500.0, 800.0)), waypoint_frame="north_east_m", waypoint_origin_deg=(45.1, 10.1)
    )
    lat, lon = scenario.waypoints_geodetic(cfg, m)
    lat0, lon0 = math.radians(45.1), math.radians(10.1)
    a, e2 = 6378137.0, 6.69437999014e-3
    r_n = a / math.sqrt(1 - e2 * math.sin(lat0) ** 2)
    r_m = r_n * (1 - e2) / (1 - e2 * math.sin(lat0) ** 2)
    np.testing.assert_allclose(lat, lat0 + np.array([1000.0, -500.0]) / r_m, atol=1e-12)
    np.testing.assert_allclose(lon, lon0 + np.array([2000.0, 800.0]) / (r_n * math.cos(lat0)), atol=1e-12)
    # Without an origin they are the map's own metric coordinates: on a map centred on
    # its origin (cell [0, 0] at -15 km, -15 km) the point [0, 0] is that origin.
    centred = terrain.metric_map(np.zeros((301, 301)), lat0, lon0, 100.0, 100.0, first_ne_m=(-15000.0, -15000.0))
    default = ScenarioConfig(waypoints=((0.0, 0.0), (-15000.0, -15000.0)), waypoint_frame="north_east_m")
    lat, lon = scenario.waypoints_geodetic(default, centred)
    np.testing.assert_allclose([lat[0], lon[0]], [lat0, lon0], atol=1e-12)
    np.testing.assert_allclose([lat[1], lon[1]], [float(centred.lat0), float(centred.lon0)], atol=1e-12)


def test_pitch_limit_rejects_the_route_naming_time_and_place(paper_run, jacksboro):
    cfg, truth = paper_run
    worst = scenario.scenario_summary(truth, jacksboro, cfg.sensor_height_m)
    assert 20.0 < abs(worst.max_pitch_deg) < 30.0  # the default loop keeps the paper's 30 deg
    limited = ScenarioConfig(speed_mps=SPEED, duration_s=750.0, max_pitch_deg=20.0)
    with pytest.raises(
        ScenarioError,
        match=r"max_pitch_deg = 20: the pitch reaches -?2\d\.\d\d deg at t = [\d.]+ s, \(36\.\d+, -84\.\d+\) deg",
    ):
        scenario.build_truth(limited, jacksboro)
    scenario.build_truth(ScenarioConfig(speed_mps=SPEED, duration_s=750.0, max_pitch_deg=30.0), jacksboro)


def test_waypoint_off_the_map_is_an_error(jacksboro):
    cfg = ScenarioConfig(waypoints=((36.60, -84.25), (36.80, -84.25)))
    with pytest.raises(ScenarioError, match=r"scenario\.waypoints\[1\] = \[36\.8, -84\.25\]: .*off the map"):
        scenario.build_truth(cfg, jacksboro)
    # Inside the map but within the TERCOM margin of its north edge (36.7329 N, ~3.7 km away):
    near_edge = ScenarioConfig(waypoints=((36.60, -84.25), (36.70, -84.25)), tercom_margin_m=5000.0)
    with pytest.raises(ScenarioError, match=r"waypoints\[1\].*tercom_margin_m = 5000"):
        scenario.build_truth(near_edge, jacksboro)


def test_trajectory_leaving_the_map_margin_is_an_error():
    """Waypoints inside the margin, but the U-turn after the east one swings a turn radius
    (344 m) past it, across the margin line 100 m beyond."""
    m = _flat_map()  # 30 km square; margin 1 km: east limit at 29 km
    cfg = _flat_route(((15000.0, 20000.0), (15000.0, 28900.0), (13000.0, 20000.0)), tercom_margin_m=1000.0)
    # wp 1 is reached after 8.9 km (297 s); the turn crosses the line 100 m later.
    with pytest.raises(ScenarioError, match=r"tercom_margin_m = 1000: the trajectory leaves .* at t = 29\d\.\d\d s"):
        scenario.build_truth(cfg, m)


def test_a_void_in_the_map_under_the_track_is_an_error():
    heights = np.full((301, 301), 100.0)
    heights[100:103, 150:153] = np.nan  # 300 m of the track at 10 km north
    m = terrain.metric_map(heights, math.radians(45.0), math.radians(10.0), 100.0, 100.0)
    cfg = _flat_route(((1000.0, 15100.0), (20000.0, 15100.0), (29000.0, 29000.0)), tercom_margin_m=0.0)
    # The bicubic stencil of cell [r, r+1] reads row r-1 .. r+2: the first NaN (row 100) is
    # met in cell 98, 9800 m north, 8.8 km = 293.3 s after the start.
    with pytest.raises(ScenarioError, match=r"crosses map cells without heights \(voids\) at t = 293\.3\d s"):
        scenario.build_truth(cfg, m)


def test_waypoints_inside_the_turning_circle_are_an_error():
    """At 30 m/s and 5 deg/s the turn radius is 344 m: a right-angle turn needs the next
    waypoint more than 2 x 344 m to the side; 600 m is too close, 800 m is fine."""
    m = _flat_map()
    route = lambda side: ((5000.0, 5000.0), (5000.0, 15000.0), (5000.0 - side, 15000.0))
    bad = _flat_route(route(600.0))
    with pytest.raises(
        ScenarioError, match=r"waypoints\[2\] = \[4400, 15000\]: too close after the turn at waypoints\[1\].*344 m"
    ):
        scenario.build_truth(bad, m)
    ok = _flat_route(route(800.0))
    scenario.build_truth(ok, m)


def test_a_waypoint_the_vehicle_only_circles_is_an_error():
    """Two sharp corners in a row: the 160 deg turn at waypoints[2] leaves the vehicle
    approaching waypoints[3] along the tangent from its turning circle, 32 deg off the leg
    direction. The corner check at waypoints[3] assumes the approach along the leg and
    passes, but waypoints[0] ends up inside the actual turning circle and pure pursuit
    circles it; the drive detects a heading change of more than 360 deg on one leg."""
    m = _flat_map()
    cfg = ScenarioConfig(
        waypoints=((14099.0, 14492.0), (15207.0, 15130.0), (15743.0, 15145.0), (14492.0, 14791.0)),
        waypoint_frame="north_east_m",
        duration_s=300.0,
        tercom_margin_m=0.0,
    )
    with pytest.raises(
        ScenarioError,
        match=r"waypoints\[0\] = \[14099, 14492\]: unreachable, the vehicle circles around it from t = 2\d\d\.\d\d s",
    ):
        scenario.build_truth(cfg, m)


def test_config_errors_name_the_key():
    with pytest.raises(ScenarioError, match=r"waypoints = \[\[1, 2\]\]: a route needs at least 2"):
        ScenarioConfig(waypoints=((1.0, 2.0),))
    with pytest.raises(ScenarioError, match=r"duration_s = 0.005: must be a positive whole number of IMU steps"):
        ScenarioConfig(duration_s=0.005)
    with pytest.raises(ScenarioError, match=r"waypoint_frame = 'utm'"):
        ScenarioConfig(waypoint_frame="utm")


def test_scenario_figures_are_written(paper_run, jacksboro, tmp_path):
    from tanjax import plots

    cfg, truth = paper_run
    paths = plots.scenario_figures(truth, jacksboro, cfg, tmp_path)
    assert [p.name for p in paths] == ["trajectory.png", "pitch.png", "terrain_profile.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000 for p in paths)
