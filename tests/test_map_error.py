"""The navigation map's error (`terrain.map_error`, `terrain.navigation_map`): its white and
correlated parts have the configured sigma and correlation, a perfect map is the ground
itself, and the engine drives the truth on the ground while the navigator gets the map."""

import dataclasses

import numpy as np

import tanjax
from tanjax import scenario, terrain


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
