"""The map view of a run (estimated tracks and TERCOM fix outcomes on the map) and the
results as labelled xarray arrays."""

import dataclasses
import sys

import numpy as np
import pytest

from tanjax import earth, io, plots, simulate_truth, tan


def test_fix_outcomes_name_the_first_failed_check(results_file):
    res = io.read_results(results_file, tracks=slice(0, 1))
    names = tan.TercomChecks._fields
    checks = np.ones((1, res.fix_time_s.size, len(names)), bool)
    accepted = np.zeros((1, res.fix_time_s.size), bool)
    accepted[0, 0] = True  # fix 0: every check passed, used
    checks[0, 1, names.index("unique")] = checks[0, 1, names.index("rough")] = False  # fix 1: unique fails first
    # fix 2: every check passed, refused by the filter's gate; fix 3: outside the TERCOM window
    crafted = res._replace(fix_accepted=accepted, fix_checks=checks)
    cfg = res.config()
    t = res.fix_time_s
    cfg = cfg.replace(aiding=dataclasses.replace(cfg.aiding, tercom=((0.0, float(t[2])),)))
    code = plots.fix_outcomes(crafted, cfg)[0]
    assert [plots.FIX_OUTCOMES[c] for c in code[:3]] == ["accepted", "rejected: unique", "rejected: filter gate"]
    assert (code[3:] == -1).all()


def test_fix_outcomes_of_a_run_match_its_records(results_file):
    res = io.read_results(results_file)
    code = plots.fix_outcomes(res, res.config())
    assert ((code == 0) == res.fix_accepted).all()
    attempted = code >= 0
    assert attempted.any() and (code[attempted & ~res.fix_accepted] > 0).all()
    failed = [plots.FIX_OUTCOMES.index(f"rejected: {n}") for n in tan.TercomChecks._fields]
    for c in failed:  # a fix refused for check c failed c and passed every check before it
        i = failed.index(c)
        assert (~res.fix_checks[code == c][:, i]).all() and res.fix_checks[code == c][:, :i].all()


def test_map_draws_truth_plus_error_and_every_fix_of_the_shown_tracks(results_file):
    res = io.read_results(results_file)
    cfg = res.config()
    world = simulate_truth(cfg)
    truth, terrain_map = world.truth, world.terrain_map
    fig = plots.plot_map(res, cfg, truth, terrain_map, n_tracks=4)
    main, zoom = fig.axes[:2]
    idx = np.rint(res.time_s / float(truth.dt)).astype(int)
    lat, lon, h = (np.asarray(a)[idx] for a in (truth.lat, truth.lon, truth.h))
    for i in range(4):
        (line,) = [ln for ln in main.lines if ln.get_gid() == f"track {i}"]
        x, y = line.get_data()
        back = earth.geodetic_to_ned_offset(lat, lon, h, np.deg2rad(y), np.deg2rad(x), h)
        # the inverse of the first-order offset the plot applied: round-off only (~1e-9 m at
        # Earth radius and float64), so 1e-6 m
        np.testing.assert_allclose(np.asarray(back)[:, :2], res.pos_err[i, :, :2], atol=1e-6)
    assert not [ln for ln in main.lines if ln.get_gid() == "track 4"]
    code = plots.fix_outcomes(res, cfg)[:4]
    for c in range(len(plots.FIX_OUTCOMES)):
        (marks,) = [ln for ln in main.lines if ln.get_gid() == f"fix {c}"]
        assert marks.get_xdata().size == (code == c).sum()
    # accepted fixes sit where TERCOM put them: truth at the fix time plus the recorded fix error
    (accepted,) = [ln for ln in main.lines if ln.get_gid() == "fix 0"]
    track, b = np.nonzero(code == 0)
    k = np.abs(res.time_s[None, :] - res.fix_time_s[b, None]).argmin(axis=1)
    fix_ne = earth.geodetic_to_ned_offset(
        lat[k], lon[k], h[k], np.deg2rad(accepted.get_ydata()), np.deg2rad(accepted.get_xdata()), h[k]
    )
    assert b.size > 0
    np.testing.assert_allclose(np.asarray(fix_ne)[:, :2], res.fix_err[track, b], atol=1e-6)  # round-off, as above
    # the zoom lies inside the main view
    (x0, x1), (y0, y1) = main.get_xlim(), main.get_ylim()
    (zx0, zx1), (zy0, zy1) = zoom.get_xlim(), zoom.get_ylim()
    assert x0 <= zx0 < zx1 <= x1 and y0 <= zy0 < zy1 <= y1


def test_to_xarray_labels_tracks_time_axis_and_units(results_file):
    res = io.read_results(results_file, tracks=slice(2, 5))
    ds = res.to_xarray()
    assert ds.pos_err.dims == ("track", "time", "axis")
    assert list(ds.track.values) == [2, 3, 4] and list(ds.axis.values) == ["north", "east", "down"]
    np.testing.assert_array_equal(ds.time.values, res.time_s)
    np.testing.assert_array_equal(ds.pos_err.sel(axis="east").values, res.pos_err[..., 1])
    np.testing.assert_array_equal(ds.vel_sigma.sel(track=3).values, res.vel_sigma[1])
    assert (ds.pos_err.attrs["units"], ds.vel_err.attrs["units"], ds.att_sigma.attrs["units"]) == ("m", "m/s", "rad")
    assert ds.time.attrs["units"] == "s"
    assert list(ds.check.values) == list(tan.TercomChecks._fields)
    np.testing.assert_array_equal(ds.fix_checks.sel(check="full").values, res.fix_checks[..., 0])
    assert ds.attrs["n_tracks"] == 6 and ds.attrs["config"] == res.config_text


def test_to_xarray_without_xarray_is_one_clear_line(results_file, monkeypatch):
    monkeypatch.setitem(sys.modules, "xarray", None)  # import xarray now raises ImportError
    with pytest.raises(ModuleNotFoundError, match=r"^to_xarray needs xarray: pip install 'tanjax\[analysis\]'") as e:
        io.read_results(results_file).to_xarray()
    assert "\n" not in str(e.value)


def test_results_remember_the_config_directory(results_file, small_config_path):
    res = io.read_results(results_file)
    assert res.config_dir == str(small_config_path.parent.resolve())
    assert res.config().base_dir == res.config_dir
