"""The navigation map's error (`terrain.map_error`, `terrain.navigation_map`): its white and
correlated parts have the configured sigma and correlation, a perfect map is the ground
itself, and the engine drives the truth on the ground while the navigator gets the map."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tanjax
from tanjax import engine, scenario, terrain
from tanjax.config import ConfigError


def test_map_error_has_its_sigmas_and_exponential_correlation():
    shape, cell, L = (512, 512), 30.0, 300.0  # 10 cells
    white = terrain.map_error(shape, (cell, cell), 3.0, 0.0, L, seed=4)
    # 262,144 posts: the sample std is within 0.3 % (1/sqrt(2n)) of sigma; allow 1 %.
    np.testing.assert_allclose(white.std(), 3.0, rtol=0.01)
    field = terrain.map_error(shape, (cell, cell), 0.0, 5.0, L, seed=4)
    # The spectral synthesis makes the expected sample variance exactly sigma^2 on the
    # periodic grid; one draw of a field correlated over 10 cells has about (512/10)^2 =
    # 2,600 independent patches: a 1.4 % sampling error of the std; allow 5 %.
    np.testing.assert_allclose(field.std(), 5.0, rtol=0.05)
    # Correlation exp(-r / L): at a lag of L (10 cells) east and north, exp(-1) = 0.368; the
    # sample correlation of 2,600 patches has a standard error of about 0.02, so 0.06 is 3.
    for lagged in (np.roll(field, 10, axis=1), np.roll(field, 10, axis=0)):
        rho = np.mean(field * lagged) / np.mean(field**2)
        assert abs(rho - np.exp(-1.0)) < 0.06, rho
    # The two parts are independent streams of one seed: each is reproducible.
    both = terrain.map_error(shape, (cell, cell), 3.0, 5.0, L, seed=4)
    np.testing.assert_array_equal(both, white + field)


def test_perfect_map_is_the_ground_and_an_erroneous_one_is_ground_plus_error(small_config, small_truth):
    assert small_truth.terrain_map is small_truth.ground  # the test config's map is perfect
    cfg = dataclasses.replace(small_config.terrain, map_error_sigma_m=2.0, map_error_seed=3)
    nav = terrain.navigation_map(small_truth.ground, cfg)
    ground = np.asarray(small_truth.ground.heights)
    expected = terrain.map_error(ground.shape, np.asarray(small_truth.ground.spacing_m), 2.0, 0.0, 1000.0, seed=3)
    np.testing.assert_array_equal(np.asarray(nav.heights), ground + expected)


def test_engine_drives_on_the_ground_and_navigates_on_the_map(small_config):
    c = dataclasses.replace(
        small_config, terrain=dataclasses.replace(small_config.terrain, map_error_sigma_m=3.0, map_error_seed=2)
    )
    world = tanjax.simulate_truth(c)
    truth, ground = world.truth, world.ground
    assert world.terrain_map is not ground
    # The truth is built on the ground: the planner keeps it on the ground's surface to
    # millimetres (tests/test_scenario.py), while the navigation map is metres off it.
    on_ground = np.asarray(scenario.surface_offset(truth, ground, c.scenario.sensor_height_m))
    on_map = np.asarray(scenario.surface_offset(truth, world.terrain_map, c.scenario.sensor_height_m))
    assert np.abs(on_ground).max() < 0.01 and np.sqrt(np.mean(on_map**2)) > 1.0
    # The navigator's map differs from the ground by the 3 m white error.
    diff = np.asarray(world.terrain_map.heights) - np.asarray(ground.heights)
    np.testing.assert_allclose(diff.std(), 3.0, rtol=0.02)


def _rolled(error, shift, shape):
    """An independent reference of a track's draw on a map of `shape`: the field rolled so
    that post (i, j) holds error[(i + s_r) mod R, (j + s_c) mod C], cut to the map."""
    return np.roll(error, (-int(shift[0]), -int(shift[1])), axis=(0, 1))[: shape[0], : shape[1]]


def test_a_per_track_map_samples_its_shifted_error_as_an_explicit_map():
    rng = np.random.default_rng(7)
    rows, cols = 40, 52
    ground = terrain.metric_map(rng.normal(300.0, 40.0, (rows, cols)), 0.6, -1.4, 30.0, 25.0)
    error = terrain.map_error((2 * rows, 3 * cols), (30.0, 25.0), 2.0, 4.0, 120.0, seed=1)  # a larger period
    shift = (57, 130)  # wraps both axes
    per_track = ground._replace(error=jnp.asarray(error), error_shift=jnp.array(shift, jnp.int32))
    explicit = ground._replace(heights=ground.heights + _rolled(error, shift, (rows, cols)))
    # Points over the whole map and beyond its edge (NaN there in both).
    row, col = rng.uniform(-2, rows + 1, 500), rng.uniform(-2, cols + 1, 500)
    lat, lon = ground.lat0 + row * ground.dlat, ground.lon0 + col * ground.dlon
    for sample in (terrain.height, terrain.gradient, terrain.height_bicubic, terrain.gradient_bicubic):
        (a, on_a), (b, on_b) = sample(per_track, lat, lon), sample(explicit, lat, lon)
        np.testing.assert_array_equal(on_a, on_b)
        # The same posts summed in another order: equal to round-off of 300 m heights.
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    # TERCOM's windows, on the map, across its edge and wholly off it (zero there).
    size = 12
    win_a, win_b = terrain.windows(per_track, size), terrain.windows(explicit, size)
    for r, c in ((3, 5), (-size, 40), (rows - 4, -7), (30, cols - 2), (-size, -size), (rows, cols)):
        np.testing.assert_allclose(win_a(r, c), win_b(r, c), rtol=0, atol=1e-9)


def test_each_track_draws_a_uniform_shift_and_other_maps_are_left_alone(small_truth):
    rows, cols = 40, 52  # the field's shape: the shift covers its whole period
    m = small_truth.ground._replace(error=jnp.zeros((rows, cols)), error_shift=jnp.zeros(2, jnp.int32))
    keys = jax.random.split(jax.random.PRNGKey(0), 4000)
    shifts = np.asarray(jax.vmap(lambda k: terrain.with_error_shift(m, k).error_shift)(keys))
    assert shifts.min(axis=0).tolist() == [0, 0] and shifts.max(axis=0).tolist() == [rows - 1, cols - 1]
    # Uniform on 0 .. n-1: mean (n - 1) / 2, std (n^2 - 1) / 12 per draw; 4,000 draws put
    # the mean within 4 standard errors (0.4 / 0.5 posts here) but for 6e-5 of seeds.
    for axis, n in enumerate((rows, cols)):
        se = np.sqrt((n * n - 1) / 12 / len(keys))
        assert abs(shifts[:, axis].mean() - (n - 1) / 2) < 4 * se
    assert terrain.with_error_shift(small_truth.ground, keys[0]) is small_truth.ground


def _per_track(config, **map_error):
    t = dataclasses.replace(config.terrain, map_error_per_track=True, map_error_seed=2, **map_error)
    return dataclasses.replace(config, terrain=t)


def test_a_track_navigates_on_its_own_draw_of_the_map(small_config):
    c = _per_track(small_config, map_error_sigma_m=3.0, map_error_correlated_sigma_m=5.0, map_error_correlation_m=300.0)
    world = tanjax.simulate_truth(c)
    assert world.terrain_map.heights is world.ground.heights  # the field rides beside the ground
    scale = c.terrain.map_error_field_scale
    assert world.terrain_map.error.shape == tuple(scale * n for n in world.ground.shape)
    run = tanjax.run(c, world, n_tracks=2)
    error, ground = np.asarray(world.terrain_map.error), np.asarray(world.ground.heights)
    shifts = []
    for i in range(2):
        keys = engine.noise_keys(engine.track_keys(c.monte_carlo.seed, i, 1)[0])
        shifts.append(np.asarray(terrain.with_error_shift(world.terrain_map, keys.map).error_shift))
        # The same track (its key) on the one map of its draw, made explicitly.
        own = world.ground._replace(heights=jnp.asarray(ground + _rolled(error, shifts[i], ground.shape)))
        alone = tanjax.run(c, world._replace(terrain_map=own), n_tracks=2)
        # The same posts summed in another order: equal to round-off (metres of error).
        np.testing.assert_allclose(run.output.pos_err[i], alone.output.pos_err[i], rtol=0, atol=1e-9)
        # and the other track, on another draw, navigates differently (metres apart).
        assert np.abs(run.output.pos_err[1 - i] - alone.output.pos_err[1 - i]).max() > 1.0
    assert not np.array_equal(shifts[0], shifts[1])


def _catmull_rom_square_sum(t):
    """sum_i w_i(t)^2 of the Catmull-Rom weights (the module doc of terrain/_map.py)."""
    w = np.stack([-(t**3) + 2 * t**2 - t, 3 * t**3 - 5 * t**2 + 2, -3 * t**3 + 4 * t**2 + t, t**3 - t**2]) / 2
    return np.sum(w**2, axis=0)


def test_bound_takes_the_expected_error_of_per_track_draws(small_config):
    c = _per_track(small_config, map_error_sigma_m=3.0)
    world = tanjax.simulate_truth(c)
    _, shared, params = engine.compile_tracks(c, world)
    r = float(engine.terrain_variance(shared, params, world.ground))
    # Theory: the ground minus the map is minus the bicubic interpolant of the white error,
    # whose variance over the draws at fractions (a, b) of a cell is sigma^2 S(a) S(b), S
    # the sum of the squared cubic weights (the route keeps 800 m inside the map: no edge).
    truth, on = shared.epochs.truth, np.asarray(shared.epochs.aids.terrain_sample)
    m = world.ground
    row = (np.asarray(truth.lat)[on] - float(m.lat0)) / float(m.dlat)
    col = (np.asarray(truth.lon)[on] - float(m.lon0)) / float(m.dlon)
    expected = 3.0**2 * np.mean(_catmull_rom_square_sum(row % 1) * _catmull_rom_square_sum(col % 1))
    # The bound averages 32 x 32 shifts of one field (4 x 4 maps) at each of the route's 96
    # samples: ~98,000 squares (relative std sqrt 2 each), correlated over a few samples 1.7
    # cells apart, so a relative standard error near 1 %; over 8 field seeds the ratio to
    # theory measured 0.99-1.02 (std 0.8 %). 3 % is more than three of them.
    np.testing.assert_allclose(r - params.baro.noise_sigma**2, expected, rtol=0.03)


def test_a_per_track_field_too_large_is_one_line_naming_the_key(small_config):
    c = _per_track(small_config, map_error_sigma_m=3.0, map_error_field_scale=8)
    big = dataclasses.replace(c.terrain, size_km=33.0)  # 1,101 cells a side: 8 x 8 maps of it are 77 M posts
    with pytest.raises(ConfigError, match=r"small\.toml: terrain\.map_error_field_scale = 8: .*at most"):
        tanjax.simulate_truth(dataclasses.replace(c, terrain=big))


def test_provenance_names_a_per_track_field(small_config, small_truth):
    from tanjax import provenance

    c = _per_track(small_config, map_error_sigma_m=3.0, map_error_field_scale=1)
    per_track = terrain.navigation_map(small_truth.ground, c.terrain)
    a = provenance.describe(per_track)
    assert a["map_error_sha256"] == provenance.sha256(per_track.error)
    assert a["map_heights_sha256"] == provenance.sha256(small_truth.ground.heights)  # the ground's own
    assert f"map error sha256 {a['map_error_sha256'][:16]}" in provenance.line("f.h5", a)
    shared = terrain.navigation_map(small_truth.ground, dataclasses.replace(c.terrain, map_error_per_track=False))
    assert "map_error_sha256" not in provenance.describe(shared)
    assert "map error" not in provenance.line("f.h5", provenance.describe(shared))
