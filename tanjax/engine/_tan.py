"""Terrain-aiding methods behind one interface: TERCOM, the point-mass filter and SITAN.

A method is chosen by the type of its static parameters (`method`: `tan.TercomParams`,
`tan.PmfParams` or `tan.SitanParams`, from `[tan] method`), which also select the compiled
program. Each has three pure per-track functions, registered in `METHODS`:

    init(method, est) -> state                   its state at t = 0 (TrackState.tan)
    sample(method, state, s: Sample, params) -> (state, est)
                                                 every filter epoch (s.on: a terrain sample)
    fix(method, state, est, truth, enabled, params, sample_dt, all_tracks)
        -> (state, est, FixRecord)               at the end of every block (sample_dt:
                                                 the time between terrain samples;
                                                 all_tracks(flag): whether a per-track
                                                 bool holds for every track run together,
                                                 for a branch the whole batch takes)

so adding a method is one more entry here, its config section and its module in tanjax/tan.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from tanjax import earth, tan, terrain
from tanjax import filter as filt
from tanjax._linalg import normalised2
from tanjax.engine._schedule import TruthSample

N_CHECKS = len(tan.TercomChecks._fields)


class Sample(NamedTuple):
    """What a method sees at a filter epoch."""

    start: filt.Estimate  # at the epoch's start
    predicted: filt.Estimate  # after the strapdown and the covariance prediction
    estimate: filt.Estimate  # after the other aids
    ground: jax.Array  # the terrain height under the vehicle (m): `reading`, less its error, less sensor height
    reading: jax.Array  # the barometer's reading, its lag removed (m)
    on: jax.Array  # bool: a terrain sample is taken at this epoch
    left: jax.Array  # int: the samples after it until the block's end (0: the last before the fix)
    dt: float  # the epoch (s)


class FixRecord(NamedTuple):
    """One terrain fix attempt of one track."""

    accepted: jax.Array  # bool: used by the filter
    error: jax.Array  # [2] fix minus truth, N/E (m); NaN where no fix was used
    checks: jax.Array  # [7] acceptance checks (tan.TercomChecks order; each method says what it puts there)
    nis: jax.Array  # e^T R^-1 e of a used fix against its own model (TERCOM: tan.fix_nis; the PMF and
    # SITAN: of their information gain, chi2 with 2 dof where posterior and prior are honest); NaN otherwise
    reacquired: jax.Array  # bool: the integrity monitor re-opened the search
    tan: jax.Array  # [6] the PMF's posterior before the hand-over (io.TAN_POSTERIOR): its mean minus
    # the truth N/E (m), its sigma N/E (m), its N/E correlation, its multimodality (TV distance); NaN otherwise


_NO_POSTERIOR = (jnp.nan,) * 6


def no_fix() -> FixRecord:
    """The record of a block without a fix attempt."""
    no = jnp.zeros((), bool)
    nan = jnp.full((), jnp.nan)
    return FixRecord(no, jnp.full(2, jnp.nan), jnp.zeros(N_CHECKS, bool), nan, no, jnp.array(_NO_POSTERIOR))


def _where(on, new, old):
    return jax.tree.map(lambda a, b: jnp.where(on, a, b), new, old)


def _fix_error(truth: TruthSample, lat, lon):
    return earth.geodetic_to_ned_offset(truth.lat, truth.lon, truth.h, lat, lon, truth.h)[:2]


# --- TERCOM ------------------------------------------------------------------------------


def _tercom_init(method, est):
    return tan.profile_init(method)


def _correct_profile(profile, nav, prior):
    """The stored profile moved as the filter moved the INS from `prior` to `nav`: by the
    position correction, and back along the velocity correction by each point's age."""
    dv = nav.v_ned - prior.v_ned
    dlat_dt, dlon_dt = earth.ne_to_lat_lon(nav.lat, nav.h, dv[0], dv[1])
    return tan.profile_shift(profile, nav.lat - prior.lat, nav.lon - prior.lon, dlat_dt, dlon_dt)


def _tercom_sample(method, profile, s: Sample, params):
    """Keep the stored profile consistent with the corrected INS (the epoch's aids moved it
    from the predicted one), then push the terrain sample under the vehicle as the
    barometer's lag-free reading: each fix maps the stored readings to terrain heights with
    the filter's barometer estimate at the fix (`_laid_heights`), so a correction of the bias
    or scale factor between two samples leaves no step in the profile."""
    est = s.estimate
    profile = _correct_profile(tan.profile_age(profile, s.dt), est.nav, s.predicted.nav)
    pushed = tan.profile_push(profile, est.nav.lat, est.nav.lon, s.reading)
    return _where(s.on, pushed, profile), est


# position and velocity N/E: the fix's misregistration (NumPy: importing tanjax starts no backend)
_POS_VEL_NE = np.array([0, 1, 3, 4])


def _laid_heights(profile, est, params):
    """The stored profile (barometer readings, `_tercom_sample`) as terrain heights under the
    filter's current barometer bias and scale factor: h_k = (r_k - b^) / (1 + s^) - sensor
    height. The heights the samples had when laid carried the estimate of their own time,
    which steps at every update that corrects it: on the sweep's sigma_T 10 m map (navigation
    grade, the barometer's bias alone, 400 tracks) that gave the accepted fixes a mean E error
    of -0.97 +- 0.20 m, this -0.00 +- 0.18 m."""
    gain = 1.0 + est.baro.scale
    # the sensor height in the offset and the division last: (r - b) / g - s rounded differently
    # in programs of different batch sizes (not bit for bit across chunk sizes: tests/test_engine.py)
    heights = (profile.h_meas - (est.baro.bias + params.sensor_height_m * gain)) / gain
    return profile._replace(h_meas=heights)


def _map_height(est, method, params, enabled):
    """The altitude from the map under the INS position where no height fix was taken: the
    map's height moments over the filter's N/E covariance widened to `map_height_region_sigmas`
    k (k^2 P), R their remainder plus `map_height_var` (the allowance `map_height_sigma_m`: the
    regression is over a region widened for a filter that may be sigmas off, not its error)."""
    nav = est.nav
    region = method.map_height_region_sigmas**2 * est.P[:2, :2]
    moments = terrain.height_moments(params.terrain, nav.lat, nav.lon, nav.h, region)
    var = moments.residual_var + method.map_height_var
    h_map = moments.mean + params.sensor_height_m
    return filt.update_map_height(est, h_map, moments.slope, var, params.filter, enabled & moments.on_map)[0]


def _tercom_fix(method, profile, est, truth, enabled, params, sample_dt, all_tracks):
    """The TERCOM fix of the profile, N/E or (height_fix) N/E/D, with its sensitivity to the
    velocity error over the profile and to the barometer's scale factor; then the integrity
    monitor, which re-opens the search (widens the filter's N/E position covariance by nu
    nu^T and its velocity covariance by nu nu^T / T^2, T the profile's span) after a run of
    fixes refused by the gate or on the window's edge. Where no height fix was taken
    (`map_height_update`), the altitude from the map under the INS (`_map_height`)."""
    ne = _POS_VEL_NE
    # the barometer's scale factor: the filter's state 18 (its variance zero without
    # baro_bias_state) or, in the 17-state form, white noise of baro_scale_sigma
    white_scale = params.filter.baro_scale_sigma**2
    scale_var = est.P[filt.BARO_SCALE, filt.BARO_SCALE][0, 0] + white_scale
    laid = _laid_heights(profile, est, params)
    fix = tan.tercom_fix(
        params.terrain,
        laid,
        method,
        est.P[:2, :2],
        est.P[ne][:, ne],
        sample_dt,
        scale_var,
        narrow=all_tracks,
        interp_var=params.terrain_interp_var,
    )
    nav_prior = est.nav
    H_err = fix.H_acc @ filt.horizontal_acceleration_jacobian(est.nav)  # the acceleration misregistration
    H_err = H_err.at[:, filt.BARO_SCALE].add(fix.H_scale[:, None])
    R_scale = white_scale * jnp.outer(fix.H_scale, fix.H_scale)
    if method.height_fix:  # N/E/D fix: the vertical channel from the map
        fix_used = filt.PositionFix(
            fix.lat, fix.lon, fix.R_ned + R_scale, fix.h + params.sensor_height_m, fix.H_vel, H_err
        )
        offered = fix.accepted & fix.height_accepted
    else:
        fix_used = filt.PositionFix(fix.lat, fix.lon, fix.R + R_scale[:2, :2], None, fix.H_vel[:2], H_err[:2])
        offered = fix.accepted
    est, info = filt.update_position_fix(est, fix_used, params.filter, enabled & offered)
    if method.map_height_update:
        est = _map_height(est, method, params, enabled & ~(info.accepted & offered & method.height_fix))
    profile = _correct_profile(profile, est.nav, nav_prior)
    profile, reopen = tan.monitor(profile, fix, method, enabled)
    nu_nu = jnp.outer(fix.offset, fix.offset)
    span_s = method.profile_length * sample_dt  # a velocity error nu / span_s moves the match by nu in one profile
    est = filt.widen_position(est, nu_nu, nu_nu / span_s**2, reopen)
    used = info.accepted & enabled & fix.accepted
    error = _fix_error(truth, fix.lat, fix.lon)
    nis = tan.fix_nis(fix, error, nav_prior.v_ned[:2] - truth.v_ned[:2])
    record = FixRecord(
        accepted=used,
        error=jnp.where(used, error, jnp.nan),
        checks=jnp.stack(fix.checks) & enabled,
        nis=jnp.where(used, nis, jnp.nan),
        reacquired=reopen & enabled,
        tan=jnp.array(_NO_POSTERIOR),
    )
    return profile, est, record


# --- the point-mass filter ---------------------------------------------------------------


class PmfTrack(NamedTuple):
    """One track's point-mass filter: the grid, and what has accumulated since its last
    sample: the INS's strapdown displacement (rad), the growth of the filter's position
    covariance by its predictions (m^2), the time (s); active once the grid was set up."""

    grid: tan.PmfState
    dlat: jax.Array
    dlon: jax.Array
    q: jax.Array  # [2, 2]
    dt: jax.Array
    active: jax.Array


def _pmf_init(method, est, grid=None) -> PmfTrack:
    """A point-mass filter set up from the filter's estimate (its position covariance), the
    baro bias posterior of `grid` kept when given; nothing accumulated."""
    bias = {} if grid is None else dict(zip(("bias_mean", "bias_var"), tan.pmf_moments(grid)[3:]))
    start = tan.pmf_init(est.nav.lat, est.nav.lon, est.P[:2, :2], method, **bias)
    zero = jnp.zeros(())
    return PmfTrack(start, zero, zero, jnp.zeros((2, 2)), zero, jnp.zeros((), bool))


def _pmf_sample(method, pmf: PmfTrack, s: Sample, params):
    """Accumulate the epoch's strapdown displacement (start -> predicted INS, the aids'
    corrections excluded: the grid holds absolute positions) and the growth of the filter's
    position covariance by its prediction; at a sample epoch, predict the grid with them and
    update it with the terrain sample (the first sample sets it up from the filter instead of
    predicting), and regrid it at the block's last sample and every `regrid_interval`-th
    before it. The sample and regrid tests are shared by all tracks: real branches."""
    pmf = pmf._replace(
        dlat=pmf.dlat + s.predicted.nav.lat - s.start.nav.lat,
        dlon=pmf.dlon + s.predicted.nav.lon - s.start.nav.lon,
        q=pmf.q + s.predicted.P[:2, :2] - s.start.P[:2, :2],
        dt=pmf.dt + s.dt,
    )
    regrids = s.left % method.regrid_interval == 0

    def _sample(pmf):
        moved = tan.pmf_predict(pmf.grid, pmf.dlat, pmf.dlon, pmf.q, pmf.dt, method)
        grid = _where(pmf.active, moved, _pmf_init(method, s.estimate).grid)
        grid = tan.pmf_update(grid, params.terrain, s.ground, method, params.terrain_height_var)
        grid = jax.lax.cond(regrids, lambda g: tan.pmf_regrid(g, method), lambda g: g, grid)
        zero = jnp.zeros(())
        return PmfTrack(grid, zero, zero, jnp.zeros((2, 2)), zero, jnp.ones((), bool))

    return jax.lax.cond(s.on, _sample, lambda pmf: pmf, pmf), s.estimate


def _pmf_fix(method, pmf: PmfTrack, est, truth, enabled, params, sample_dt, all_tracks):
    """The point-mass filter's information gain as a N/E fix; once the filter takes it, the
    grid restarts from the filter's posterior (so no information is handed twice), keeping
    the baro bias. The checks in TERCOM's slots: full = set up, unique = unimodal,
    conditioned = positive definite gain, in_gate = taken by the filter's gate; the rest True.
    The record's `tan` holds the posterior before the hand-over."""
    fix = tan.pmf_fix(pmf.grid, est.nav.lat, est.nav.lon, method)
    pmf_prior_nav = est.nav  # the INS the posterior's mean is relative to
    offered = enabled & pmf.active & fix.accepted
    est, info = filt.update_position_fix(est, filt.PositionFix(fix.lat, fix.lon, fix.R), params.filter, offered)
    used = info.accepted & offered
    restart = _pmf_init(method, est, pmf.grid)._replace(active=jnp.ones((), bool))
    yes = jnp.ones((), bool)
    checks = jnp.stack([pmf.active, yes, yes, fix.unimodal, yes, fix.gain_pd, used]) & enabled
    fix_error = _fix_error(truth, fix.lat, fix.lon)
    error = jnp.where(used, fix_error, jnp.nan)
    ins_error = _fix_error(truth, pmf_prior_nav.lat, pmf_prior_nav.lon)
    sigma = jnp.sqrt(jnp.diagonal(fix.cov))
    posterior = jnp.concatenate(
        [fix.mean + ins_error, sigma, (fix.cov[0, 1] / (sigma[0] * sigma[1]))[None], fix.tv[None]]
    )
    posterior = jnp.where(enabled & pmf.active, posterior, jnp.nan)
    nis = jnp.where(used, normalised2(fix_error, fix.R), jnp.nan)
    record = FixRecord(used, error, checks, nis, jnp.zeros((), bool), posterior)
    return _where(used, restart, pmf), est, record


# --- SITAN -------------------------------------------------------------------------------


class SitanTrack(NamedTuple):
    """One track's SITAN: the acquisition bank, the lock monitor, whether it tracks (after a
    collapse) or acquires, and, since the last sample, the growth of the filter's position
    covariance by its predictions (m^2, the bank's process noise) and the INS's N/E
    displacement (m, the step between samples)."""

    bank: tan.sitan.Bank
    lock: tan.sitan.LockMonitor
    tracking: jax.Array  # bool
    q: jax.Array  # [2, 2]
    step: jax.Array  # [2]


def _sitan_init(method, est) -> SitanTrack:
    return SitanTrack(
        bank=tan.sitan.bank_init(est.P[:2, :2], est.P[2, 2], method),
        lock=tan.sitan.lock_init(method),
        tracking=jnp.zeros((), bool),
        q=jnp.zeros((2, 2)),
        step=jnp.zeros(2),
    )


def _ne_moved(after, before):
    """The N/E displacement (m) of the INS from `before` to `after`."""
    a, b = after.nav, before.nav
    return earth.geodetic_to_ned_offset(b.lat, b.lon, b.h, a.lat, a.lon, b.h)[:2]


def _sitan_sample(method, st: SitanTrack, s: Sample, params):
    """Every epoch: the bank's hypotheses are absolute positions, so the aids' correction of
    the INS is taken out of their corrections and their seeds' (`bank_shift`), and the
    prediction's covariance growth is accumulated. At a sample epoch, acquiring: every bank
    member's update; tracking: the filter's own update with the terrain sample (zero
    clearance: the INS height minus the sensor height is the ground's) about the stochastic
    plane, where it is informative, and its NIS for the lock monitor."""
    est = s.estimate
    z = est.nav.h - params.sensor_height_m  # zero clearance: the INS's ground height
    st = st._replace(
        bank=tan.sitan.bank_shift(st.bank, _ne_moved(est, s.predicted)),
        q=st.q + s.predicted.P[:2, :2] - s.start.P[:2, :2],
        step=st.step + est.nav.v_ned[:2] * s.dt,
    )
    done = dict(q=jnp.zeros((2, 2)), step=jnp.zeros(2))

    def _acquire(st):
        bank = tan.sitan.bank_predict(st.bank, st.q)
        bank = tan.sitan.bank_update(
            bank, params.terrain, est.nav.lat, est.nav.lon, z, st.step, params.terrain_interp_var, method
        )
        return st._replace(bank=bank, **done), est

    def _track(st):
        plane = tan.sitan.plane_fit(
            params.terrain, est.nav.lat, est.nav.lon, est.P[:2, :2], method, st.step, params.terrain_interp_var
        )
        lin = tan.sitan.tracking_measurement(plane, z, est.P.shape[0], method)
        apply = tan.sitan.informative(plane, est.P[:2, :2], method)
        tracked, info = filt.error_update(est, lin, apply, params.filter)
        nis = info.innovation[0] ** 2 / info.S[0, 0]
        lock = tan.sitan.lock_update(st.lock, nis, apply)
        return st._replace(lock=lock, **done), tracked

    def _sample(st):
        return jax.lax.cond(st.tracking, _track, _acquire, st)

    return jax.lax.cond(s.on, _sample, lambda st: (st, est), st)


def _sitan_fix(method, st: SitanTrack, est, truth, enabled, params, sample_dt, all_tracks):
    """At a block end: acquiring, the bank's collapse test, and on a collapse its information
    gain as a N/E fix, after which SITAN tracks; tracking, a lost lock (the windowed NIS)
    re-opens the search (reopen_sigma_m^2 added to the filter's N/E position variances, and
    (reopen_sigma_m / T)^2 to its velocity's, T the monitor's window) and re-seeds the bank
    from it. The checks in TERCOM's slots: full =
    acquiring, unique = collapsed, conditioned = positive definite gain, in_gate = taken by
    the filter's gate; on_map = the lock held; the rest True."""
    bank_fix = tan.sitan.bank_fix(st.bank, method)
    d_ned = jnp.concatenate([bank_fix.correction, jnp.zeros(1)])
    lat, lon, _ = earth.ned_offset_to_geodetic(est.nav.lat, est.nav.lon, est.nav.h, d_ned)
    acquiring = ~st.tracking
    offered = enabled & acquiring & bank_fix.collapsed
    est, info = filt.update_position_fix(est, filt.PositionFix(lat, lon, bank_fix.R), params.filter, offered)
    used = info.accepted & offered
    lost = enabled & st.tracking & tan.sitan.lock_lost(st.lock, method)
    reopen = method.reopen_sigma_m**2 * jnp.eye(2)
    window_s = method.lock_window * sample_dt
    est = filt.widen_position(est, reopen, reopen / window_s**2, lost)
    restart = _sitan_init(method, est)
    st = _where(used, restart._replace(tracking=jnp.ones((), bool)), st)
    st = _where(lost, restart, st)
    yes = jnp.ones((), bool)
    checks = jnp.stack([acquiring, ~lost, yes, bank_fix.collapsed, yes, bank_fix.collapsed, used]) & enabled
    fix_error = _fix_error(truth, lat, lon)
    error, nis = jnp.where(used, fix_error, jnp.nan), jnp.where(used, normalised2(fix_error, bank_fix.R), jnp.nan)
    return st, est, FixRecord(used, error, checks, nis, lost, jnp.array(_NO_POSTERIOR))


class Method(NamedTuple):
    init: object
    sample: object
    fix: object


METHODS = {
    tan.TercomParams: Method(_tercom_init, _tercom_sample, _tercom_fix),
    tan.PmfParams: Method(_pmf_init, _pmf_sample, _pmf_fix),
    tan.SitanParams: Method(_sitan_init, _sitan_sample, _sitan_fix),
}


def method_of(method) -> Method:
    """The functions of the method whose static parameters are `method`."""
    return METHODS[type(method)]
