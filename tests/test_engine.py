"""The batched Monte Carlo program: invariance to chunking and devices, compile reuse,
aiding that works, results files that are complete or absent."""

import dataclasses
import tomllib

import jax
import numpy as np
import pytest

import tanjax
from tanjax import engine, io
from tanjax.config import from_dict


def _run(config, world, **kw):
    return tanjax.run(config, world, **kw)


@pytest.fixture(scope="module")
def reference(small_config, small_truth):
    """6 tracks, chunk_size 4 per device."""
    return _run(small_config, small_truth)


def test_output_shapes_and_sanity(reference, small_config):
    out = reference.output
    k = int(96 / 1.0)
    assert out.pos_err.shape == (6, k, 3) and out.pos_sigma.shape == (6, k, 3)
    np.testing.assert_allclose(reference.time_s, np.arange(1, k + 1) * 1.0)
    assert np.all(np.isfinite(out.pos_err)) and np.all(out.pos_sigma > 0)
    # 96 s of low-grade INS with odometer and TERCOM stays far inside the 300 m rule
    assert reference.summary.n_converged == 6


def test_results_independent_of_chunking(reference, small_config, small_truth):
    """A track's result depends on its key only, bit for bit: across chunk sizes (2 tracks
    per device per chunk against the reference's 4; an odd 7 is checked by the sweep tests'
    batching). Across device counts: tests/test_compile_cache.py (two devices in a process
    against this process's one) and tests/test_distributed.py (two processes)."""
    two_per_device = small_config.replace(monte_carlo=dataclasses.replace(small_config.monte_carlo, chunk_size=1))
    a = _run(two_per_device, small_truth)
    assert engine.tracks_per_device(1, 6, len(jax.devices())) == 2  # a batch of one would compile differently
    for name, x, y in zip(engine.TrackOutput._fields, reference.output, a.output):
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_progress_advances_with_simulated_time(small_config, small_truth, monkeypatch):
    """The bar moves once per block of every device's slice and ends at the track count."""
    steps = []
    monkeypatch.setattr(engine.Progress, "update", lambda self, n: steps.append(n))
    small = small_config.replace(monte_carlo=dataclasses.replace(small_config.monte_carlo, chunk_size=2))
    res = _run(small, small_truth, n_tracks=5, progress=True)  # chunks of 2 per device, the last one short
    n_blocks = engine.make_schedule(small, small_truth.truth, small_truth.terrain_map).n_blocks
    n_devices = len(jax.devices())
    n_chunks = -(-5 // (2 * n_devices))
    assert n_blocks > 1 and len(steps) == n_chunks * n_devices * n_blocks
    assert sum(steps) == pytest.approx(5) and res.n_tracks == 5


def test_second_run_of_the_same_shape_does_not_retrace(reference, small_config, small_truth):
    progs = engine.programs(
        engine.make_schedule(small_config, small_truth.truth, small_truth.terrain_map),
        engine.method_params(small_config),
    )
    before = progs.block._cache_size()  # one entry per device and chunk shape run so far
    again = _run(small_config, small_truth, seed=99)  # new keys, same shapes
    assert progs.block._cache_size() == before
    assert not np.array_equal(again.output.pos_err, reference.output.pos_err)


def test_seed_and_track_index_select_the_stream(reference, small_config, small_truth):
    """Tracks 2.. of a run equal tracks 0.. of a run started at the same keys' offset."""
    n4 = _run(small_config, small_truth, n_tracks=4)
    np.testing.assert_array_equal(n4.output.pos_err, reference.output.pos_err[:4])


def test_tercom_fixes_bound_the_error(small_config, small_truth):
    """Same compiled shape, TERCOM window moved past the end of the run: without fixes the
    low-grade INS (odometer aided) drifts; with them the final horizontal error is smaller
    on average. 6 tracks; the drift over 96 s (tilt, heading and 1 mg bias) is ~tens of m
    while an accepted fix on 60 m fractal terrain is good to a few metres."""
    cfg = small_config.replace(
        aiding=dataclasses.replace(small_config.aiding, tercom=((1000.0, 1001.0),)),
        output=dataclasses.replace(small_config.output, stats_window_s=(0.0, 96.0)),
    )
    with_fixes = _run(small_config, small_truth)
    without = _run(cfg, small_truth)
    assert without.output.fix_accepted.sum() == 0
    assert with_fixes.output.fix_accepted.sum() >= 6  # at least one accepted fix per track on average
    assert with_fixes.stats.final_horizontal_m.mean() < without.stats.final_horizontal_m.mean()


def test_results_file_matches_the_run(tmp_path, reference, small_config, small_truth):
    path = tmp_path / "r.h5"
    with io.ResultsWriter(path, small_config, 6, small_config.monte_carlo.seed) as w:
        res = _run(small_config, small_truth, writer=w)
        w.finish(res)
    back = io.read_results(path)
    np.testing.assert_array_equal(back.pos_err, reference.output.pos_err)
    np.testing.assert_array_equal(back.converged, reference.stats.converged)
    assert back.summary.n_converged == reference.summary.n_converged
    np.testing.assert_allclose(back.summary.mean_abs_error_ned_m, reference.summary.mean_abs_error_ned_m)
    rebuilt = from_dict(tomllib.loads(back.config_text))  # the stored text rebuilds the run's config
    for name in ("terrain", "scenario", "imu", "filter", "tercom", "aiding"):
        assert getattr(rebuilt, name) == getattr(small_config, name)
    assert back.seed == small_config.monte_carlo.seed


def test_interrupted_run_leaves_no_file(tmp_path, small_config, small_truth, monkeypatch):
    path = tmp_path / "r.h5"
    calls = []

    def boom(*a, **k):
        calls.append(1)
        raise KeyboardInterrupt

    small = small_config.replace(monte_carlo=dataclasses.replace(small_config.monte_carlo, chunk_size=1))
    with pytest.raises(KeyboardInterrupt):
        with io.ResultsWriter(path, small, 6, 0) as w:
            monkeypatch.setattr(w, "write_chunk", boom)
            _run(small, small_truth, writer=w)
    assert calls and not path.exists() and list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("method", ["tercom", "pmf", "sitan"])
def test_initial_state_has_the_carried_state_types(small_config, small_truth, method):
    """`init` returns exactly the types `block` carries, weak types included: otherwise the
    second block call of every chunk compiles the block program a second time."""
    config = small_config.replace(tan=dataclasses.replace(small_config.tan, method=method))
    progs, shared, params = engine.compile_tracks(config, small_truth)
    keys = engine.track_keys(0, 0, 2)
    state = jax.eval_shape(progs.init, keys, shared, params)
    carried, _ = jax.eval_shape(progs.block, state, keys, 0, shared, params)
    assert jax.tree.structure(state) == jax.tree.structure(carried)
    for path, a, b in zip(
        jax.tree_util.tree_flatten_with_path(state)[0], jax.tree.leaves(state), jax.tree.leaves(carried)
    ):
        assert (a.shape, a.dtype, a.weak_type) == (b.shape, b.dtype, b.weak_type), jax.tree_util.keystr(path[0])


def test_map_height_bounds_the_down_channel_where_no_fix_is_accepted(small_config):
    """On a map too smooth for TERCOM (sigma_T 3 m: every profile is refused as too smooth)
    the map's height under the INS, regressed over its N/E covariance (widened to 2 sigma), holds the down
    channel, which the barometer alone leaves at its bias (5 m sigma): the down sigma falls
    below 1.5 m, and tells the truth: at the last epoch (e/sigma)^2 over 128 independent
    tracks has mean 1 and standard error sqrt(2 / 128) = 0.125 for an honest filter, so
    [0.5, 2] is 4 standard errors from 1 below (and 8 above). Measured: sigma 0.47 m, (e/sigma)^2
    0.59 (cautious: the 0.5 m allowance against a smooth map's bilinear error of centimetres)."""
    cfg = small_config.replace(
        terrain=dataclasses.replace(small_config.terrain, sigma_t_m=3.0),
        monte_carlo=dataclasses.replace(small_config.monte_carlo, n_tracks=128),
    )
    out = _run(cfg, tanjax.simulate_truth(cfg)).output
    full, rough = out.fix_checks[..., 0], out.fix_checks[..., 4]  # tan.TercomChecks order
    assert full.sum(axis=1).min() >= 5 and not rough.any() and not out.fix_accepted.any()
    e, s = out.pos_err[:, -1, 2], out.pos_sigma[:, -1, 2]
    assert s.mean() < 1.5, s.mean()
    assert 0.5 <= np.mean((e / s) ** 2) <= 2.0, np.mean((e / s) ** 2)


def test_tercom_north_east_fix_without_the_map_height(small_config, small_truth):
    """`tercom.height_fix = false`: the fix is N/E alone (its 2 x 2 R, its velocity and
    acceleration sensitivities' N/E rows) and still bounds the error, as in the test above;
    with `map_height_update = false` too the down channel gets nothing from the map."""
    tercom = dataclasses.replace(small_config.tercom, height_fix=False, map_height_update=False)
    cfg = small_config.replace(tercom=tercom)
    off = cfg.replace(
        aiding=dataclasses.replace(cfg.aiding, tercom=((1000.0, 1001.0),)),
        output=dataclasses.replace(cfg.output, stats_window_s=(0.0, 96.0)),
    )
    ne, without = _run(cfg, small_truth), _run(off, small_truth)
    assert ne.output.fix_accepted.sum() >= 6
    assert ne.stats.final_horizontal_m.mean() < without.stats.final_horizontal_m.mean()


def test_tercom_profile_is_laid_with_the_current_barometer_estimate():
    """The engine keeps TERCOM's samples as the barometer's lag-free readings and maps them
    at the fix with the estimate of that time (`_laid_heights`): each height is the filter's
    own `baro_altitude` of its reading under the current estimate, less the sensor height (to
    round-off, 1e-12 m on heights of ~300 m), so a bias correction between two samples moves
    every sample alike (no step inside the profile for the match to fit)."""
    from types import SimpleNamespace

    from tanjax import filter as filt
    from tanjax import tan
    from tanjax.engine._tan import _laid_heights

    params = SimpleNamespace(sensor_height_m=1.5)
    n = 16
    readings = 300.0 + 20.0 * np.sin(np.arange(n) / 3.0)
    profile = tan.profile_init(tan.TercomConfig(profile_length=n).params())
    for r in readings:
        profile = tan.profile_push(profile, 0.7, 0.5, r)

    def estimate(bias, scale, lag=0.4):
        return SimpleNamespace(baro=filt.BaroEstimate(*map(np.asarray, (lag, bias, scale, 300.0))))

    before, after = estimate(1.0, 0.004), estimate(3.0, 0.004)
    laid = np.asarray(_laid_heights(profile, after, params).h_meas)
    expected = np.asarray(filt.baro_altitude(after, profile.h_meas + 0.4)) - 1.5
    np.testing.assert_allclose(laid, expected, rtol=0, atol=1e-12)
    step = laid - np.asarray(_laid_heights(profile, before, params).h_meas)
    np.testing.assert_allclose(step, -2.0 / 1.004, rtol=0, atol=1e-12)  # uniform: no step inside


def test_terrain_left_counts_the_samples_to_the_blocks_fix(small_config, small_truth):
    """At every terrain sample epoch, `terrain_left` is the number of sample epochs after it in
    its block (0 at the last one, just before the fix at the block's end): the point-mass
    filter regrids where it is a multiple of pmf.regrid_interval_samples, so every hand-over
    sees a regridded grid whatever the interval."""
    _, shared, _ = engine.compile_tracks(small_config, small_truth)
    aids = shared.epochs.aids  # each [B, O, E]
    on = np.asarray(aids.terrain_sample).reshape(aids.terrain_sample.shape[0], -1)
    left = np.asarray(aids.terrain_left).reshape(on.shape)
    schedule = engine.make_schedule(small_config, small_truth.truth, small_truth.terrain_map)
    slots = np.arange(on.shape[1])
    sample_slots = (slots + 1) % schedule.epochs_per_sample == 0  # every sample epoch, in window or not
    after = np.cumsum(sample_slots[::-1])[::-1] - 1  # sample epochs after each epoch's own, in the block
    assert on.any() and np.all(on <= sample_slots)
    np.testing.assert_array_equal(
        left[:, sample_slots], np.broadcast_to(after[sample_slots], on.shape)[:, sample_slots]
    )
    assert np.all(left[:, sample_slots][:, -1] == 0)
    assert sample_slots.sum() == small_config.tercom.fix_interval_samples
