"""Truth files: exact round trip, external truth + IMU records, atomic writes, bad files."""

import math

import h5py
import numpy as np
import pytest

import tanjax
from tanjax import io, scenario, terrain


@pytest.fixture(scope="module")
def truth():
    """400 s over a tilted plane (pitch and climb are non-zero) with one 90 deg turn."""
    north, east = np.meshgrid(np.arange(301) * 100.0, np.arange(301) * 100.0, indexing="ij")
    m = terrain.metric_map(200.0 + 0.05 * north - 0.02 * east, math.radians(36.5), math.radians(-84.2), 100.0, 100.0)
    cfg = scenario.ScenarioConfig(
        waypoints=((1000.0, 1000.0), (1000.0, 6000.0), (20000.0, 6000.0)),
        waypoint_frame="north_east_m",
        duration_s=400.0,
        tercom_margin_m=100.0,
        loop=False,
    )
    return scenario.build_truth(cfg, m)


def test_truth_file_round_trip_is_exact(truth, tmp_path):
    path = tmp_path / "truth.h5"
    text = "[scenario]\nspeed_mps = 30.0\n"
    io.write_truth(path, truth, text)
    back = io.read_truth(path)
    for name in truth._fields:
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(truth, name)), err_msg=name)
    assert back.dt == truth.dt
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == "tanjax.truth" and f.attrs["version"] == 1 and f.attrs["dt_s"] == truth.dt
        assert f["truth/euler_rad"].shape == (40001, 3) and f["imu/w_ib_radps"].dtype == np.float64
    assert io.read_config_text(path) == text
    assert sorted(p.name for p in tmp_path.iterdir()) == ["truth.h5"]  # no temporary left behind


def test_external_truth_and_imu_file_loads_and_integrates(tmp_path):
    """A record written by another tool in the docs/architecture.md layout: a vehicle standing still at
    45 N heading 30 deg, with its IMU in closed form (NumPy): the accelerometers read
    C_bn^T (-g_n), the gyros the earth rate C_bn^T w_ie. Standing still, the discrete
    mechanization keeps C_bn and v exactly, so the strapdown of the loaded record stays
    on the truth to round-off (1e-9 m over 10 s)."""
    n, dt = 1000, 0.01
    lat, yaw, h = math.radians(45.0), math.radians(30.0), 250.0
    C = np.array([[math.cos(yaw), -math.sin(yaw), 0.0], [math.sin(yaw), math.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    g = float(tanjax.earth.gravity(lat, h))
    w_ie = 7.292115e-5 * np.array([math.cos(lat), 0.0, -math.sin(lat)])
    path = tmp_path / "external.h5"
    with h5py.File(path, "w") as f:
        f.attrs.update({"format": "tanjax.truth", "version": 1, "config": "", "dt_s": dt})
        f["time_s"] = np.arange(n + 1) * dt
        f["truth/lat_rad"] = np.full(n + 1, lat)
        f["truth/lon_rad"] = np.full(n + 1, math.radians(7.0))
        f["truth/h_m"] = np.full(n + 1, h)
        f["truth/v_ned_mps"] = np.zeros((n + 1, 3))
        f["truth/euler_rad"] = np.tile([0.0, 0.0, yaw], (n + 1, 1))
        f["imu/f_b_mps2"] = np.tile(C.T @ np.array([0.0, 0.0, -g]), (n, 1))
        f["imu/w_ib_radps"] = np.tile(C.T @ w_ie, (n, 1))
    truth = io.read_truth(path)
    nav = tanjax.strapdown(scenario.initial_nav(truth), scenario.imu_record(truth), truth.dt)
    assert np.abs(np.asarray(nav.h - truth.h)).max() < 1e-9
    assert np.abs(np.asarray(nav.lat - truth.lat)).max() * 6.4e6 < 1e-9
    assert np.abs(np.asarray(nav.v_ned)).max() < 1e-9


def test_an_interrupted_write_leaves_no_file(truth, tmp_path):
    path = tmp_path / "out.h5"
    with pytest.raises(KeyboardInterrupt):
        with io.atomic_h5(path) as f:
            f["x"] = np.arange(3)
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []
    io.write_truth(path, truth, "first")
    with pytest.raises(RuntimeError):
        with io.atomic_h5(path) as f:
            f.attrs["format"] = "half-written"
            raise RuntimeError("crash")
    assert io.read_config_text(path) == "first"  # the finished file is untouched
    assert [p.name for p in tmp_path.iterdir()] == ["out.h5"]


def test_bad_truth_files_name_the_file_and_dataset(truth, tmp_path):
    good = tmp_path / "good.h5"
    io.write_truth(good, truth)

    def variant(name, edit):
        path = tmp_path / name
        path.write_bytes(good.read_bytes())
        with h5py.File(path, "a") as f:
            edit(f)
        return path

    wrong = variant("wrong.h5", lambda f: f.attrs.__setitem__("format", "tanjax.results"))
    with pytest.raises(
        io.FileFormatError, match=r"wrong\.h5: attrs\['format'\] = 'tanjax.results', expected 'tanjax.truth'"
    ):
        io.read_truth(wrong)
    missing = variant("missing.h5", lambda f: f.__delitem__("imu/f_b_mps2"))
    with pytest.raises(io.FileFormatError, match=r"missing\.h5: dataset 'imu/f_b_mps2' missing"):
        io.read_truth(missing)

    def short_imu(f):
        w = f["imu/w_ib_radps"][()]
        del f["imu/w_ib_radps"]
        f["imu/w_ib_radps"] = w[:-1]

    with pytest.raises(
        io.FileFormatError, match=r"dataset 'imu/w_ib_radps' has shape \(39999, 3\), expected \(40000, 3\)"
    ):
        io.read_truth(variant("short.h5", short_imu))

    def jitter(f):
        f["time_s"][5] += 0.005

    with pytest.raises(io.FileFormatError, match=r"'time_s' is not sampled every dt_s = 0.01 s"):
        io.read_truth(variant("jitter.h5", jitter))
    with pytest.raises(io.FileFormatError, match=r"nothere\.h5: no such file"):
        io.read_truth(tmp_path / "nothere.h5")


def test_fix_reasons_name_the_first_failed_check():
    """fixes/reason: -1 accepted, -2 no attempt (every check false), else the first failed
    TERCOM check, or 7 when every check passed and the filter's gate rejected it."""
    from tanjax.io import fix_reasons

    checks = np.array(
        [
            [True] * 7,
            [False] * 7,
            [True, True, True, False, True, False, True],
            [True] * 6 + [False],
            [True] * 7,
        ]
    )
    accepted = np.array([True, False, False, False, False])
    np.testing.assert_array_equal(fix_reasons(accepted, checks), [-1, -2, 3, 6, 7])
