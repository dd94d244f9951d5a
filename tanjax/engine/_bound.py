"""The posterior Cramér–Rao bound (PCRB) of the navigation errors along the truth.

Tichavský, Muravchik & Nehorai (1998): for x_k+1 = Phi_k x_k + w_k, w_k ~ N(0, Q_k), and
measurements z_k = h_k(x_k) + v_k, v_k ~ N(0, R_k), the information matrix obeys

    J_k+1 = (Q_k + Phi_k J_k^-1 Phi_k^T)^-1 + E[H_k^T R_k^-1 H_k],   H_k = dh_k/dx at the true x,

and any estimator's error covariance is >= J^-1. Here x is the filter's error state, with
the filter's own model: Phi and Q of `filter.predict` and the H and R of its aids
(`filter.<aid>_model`), every one evaluated at the truth. A terrain sample is the land
vehicle's zero clearance: its height minus the sensor height is the ground's under it,
h - s = h_ground(N, E) + e, so the sample ties the height error to the position error
through the slope: H = (dh/dN, dh/dE, 1) on the N/E/D position error (the bicubic gradient
of the ground the truth drives on), R = the barometer's white noise^2 (the resolution of a
height) + the mean square of the map's error at the route's samples, the ground minus the
navigation map, both bicubic: what no navigator can know (zero on a perfect map; with a map
error, its height error, taken as white; drawn per track, its expectation over the draws).
The bound is any estimator's: a navigator that samples the map bilinearly (TERCOM) adds its
own representation error, a modelling choice, so it is not in R (with it the bound was above
the point-mass filter's RMSE, which samples the bicubic surface: 0.91 N on a rough map).
The expectation over the Monte Carlo truths is a single term: every track of a run drives
the one truth trajectory, and H depends on the truth alone, so the bound is one recursion
per run, run here in covariance form P = J^-1 with the filter's own sequential Joseph update
(`filter.error_update`) at a zero residual: the optimal gain for every state, nothing gated.
"""

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tanjax import earth, ins, sensors, terrain
from tanjax import filter as filt
from tanjax.engine._schedule import EpochInputs, EpochShape, Schedule, Shared
from tanjax.engine._step import Params


class BoundRecord(NamedTuple):
    """The PCRB as 1-sigma values, sqrt(diag J^-1), at the output epochs [K, 3]."""

    pos_sigma: np.ndarray  # N/E/D (m)
    vel_sigma: np.ndarray  # (m/s)
    att_sigma: np.ndarray  # (rad)


def _condition(est: filt.Estimate, lin: filt.Linearized, enabled, params: Params):
    """The optimal covariance update of one linearised measurement (zero residual, no gain mask)."""
    lin = lin._replace(residual=jnp.zeros_like(lin.residual), gain_mask=None)
    est, _ = filt.error_update(est, lin, enabled, params.filter)
    return est


SHIFT_LATTICE = 32  # a map error drawn per track: its expectation over 32 x 32 shifts


def terrain_variance(shared: Shared, params: Params, ground):
    """R of a terrain sample: the barometer's white noise^2 plus the mean square of the map's
    error at the route's terrain samples, the true ground minus the navigation map, both
    sampled bicubically (zero on a perfect map). A map error drawn per track enters as its
    expectation over the draws: the mean over a SHIFT_LATTICE^2 lattice of shifts, evenly
    spaced over the field's period (`terrain.with_error_shift`)."""
    truth, on = shared.epochs.truth, shared.epochs.aids.terrain_sample
    h_true, _ = terrain.height_bicubic(ground, truth.lat, truth.lon)

    def mean_square(nav_map):
        h_map, _ = terrain.height_bicubic(nav_map, truth.lat, truth.lon)
        return jnp.sum(jnp.where(on, (h_true - h_map) ** 2, 0.0)) / jnp.maximum(jnp.sum(on), 1)

    nav_map = params.terrain
    if nav_map.error is None:
        map_error = mean_square(nav_map)
    else:
        k = jnp.arange(SHIFT_LATTICE)
        rows, cols = nav_map.error.shape
        shifts = jnp.stack(jnp.meshgrid(k * rows // SHIFT_LATTICE, k * cols // SHIFT_LATTICE), -1).reshape(-1, 2)
        squares = jax.lax.map(lambda s: mean_square(nav_map._replace(error_shift=s.astype(jnp.int32))), shifts)
        map_error = jnp.mean(squares)
    return params.baro.noise_sigma**2 + map_error


def bound_epoch(est: filt.Estimate, inputs: EpochInputs, params: Params, shape: EpochShape, ground, terrain_var):
    """One filter epoch of the bound: the filter's prediction and aids, linearised at the
    truth, and the terrain sample's zero-clearance information. `est` carries P; its nav is
    the truth."""
    truth, aids = inputs.truth, inputs.aids
    nav = ins.NavState(truth.lat, truth.lon, truth.h, truth.v_ned, truth.C_bn)
    f_mean, w_mean = jnp.mean(inputs.imu[:, :3], axis=0), jnp.mean(inputs.imu[:, 3:], axis=0)
    est = filt.predict(est._replace(nav=nav), f_mean, w_mean, shape.dt_epoch, params.filter)
    fp = params.filter
    est = _condition(est, filt.baro_model(est, truth.h, fp), aids.baro, params)
    est = _condition(est, filt.odometer_model(est, 0.0, fp), aids.odometer, params)
    est = _condition(est, filt.nonholonomic_model(est, fp), aids.nonholonomic, params)
    if shape.gps:
        n_sat = params.gps.constellation.n_satellites
        quiet = sensors.GpsState(clock=jnp.zeros(2), range_error=jnp.zeros(n_sat))
        r_user = earth.geodetic_to_ecef(truth.lat, truth.lon, truth.h)
        z = jnp.zeros(sensors.gps_noise_dim(n_sat))
        _, meas = sensors.gps_measure(quiet, params.gps, z, r_user, inputs.t, shape.dt_epoch)
        est = _condition(est, filt.pseudorange_model(est, meas, fp), aids.gps, params)
    if shape.terrain:
        g, _ = terrain.gradient_bicubic(ground, truth.lat, truth.lon)
        H = jnp.zeros((1, est.P.shape[0])).at[0, :2].set(g).at[0, 2].set(1.0)
        lin = filt.Linearized(jnp.zeros(1), H, jnp.reshape(terrain_var, (1,)), jnp.ones(1, bool))
        est = _condition(est, lin, aids.terrain_sample, params)
    return est


@partial(jax.jit, static_argnames="schedule")
def _bound(shared: Shared, params: Params, schedule: Schedule, ground):
    shape = schedule.epoch
    terrain_var = terrain_variance(shared, params, ground) if shape.terrain else jnp.zeros(())
    by_output = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), shared.epochs)  # [B O, E, ...]
    prior = params.filter._replace(draw_initial_errors=jnp.asarray(False))  # the truth, with P0
    est = filt.init_estimate(jax.random.PRNGKey(0), shared.nav0, prior)
    step = lambda e, inputs: (bound_epoch(e, inputs, params, shape, ground, terrain_var), None)

    def _output(e, inputs):
        e, _ = jax.lax.scan(step, e, inputs)
        return e, jnp.sqrt(jnp.diagonal(e.P)[:9])

    _, sigma = jax.lax.scan(_output, est, by_output)
    return sigma


def posterior_bound(shared: Shared, params: Params, schedule: Schedule, ground) -> BoundRecord:
    """The PCRB of a run at its output epochs (host arrays [K, 3]); `ground` is the surface
    the truth drives on (`World.ground`), `params.terrain` the navigation map."""
    sigma = np.asarray(_bound(shared, params, schedule, ground))[: schedule.n_outputs]
    return BoundRecord(pos_sigma=sigma[:, 0:3], vel_sigma=sigma[:, 3:6], att_sigma=sigma[:, 6:9])
