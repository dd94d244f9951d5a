"""TERCOM: the correlation surface against a NumPy reference, exact fixes, bias invariance,
rejections (flat, plane, periodic, off the map, outside the search ellipse), the
chi-square gate, sub-cell refinement, and the fix noise R against Monte Carlo.

Every fix runs through one jitted vmap of a fixed batch size per parameter set, on maps of
one shape, so the file compiles a handful of programs. Terrain is made here: a seeded
Gaussian-filtered random field (rough), a flat and a tilted plane, an egg-crate (periodic
in both axes) and an analytic sum of cosines (smooth).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from tanjax import earth, terrain
from tanjax.tan import (
    TercomConfig,
    TercomParams,
    correlation_surface,
    drift_surface,
    profile_age,
    profile_init,
    profile_push,
    profile_shift,
    tercom_fix,
)

CELL_M = 30.0
SHAPE = (128, 128)
N, W = 48, 12
BATCH = 16
LAT0, LON0 = np.deg2rad(39.9), np.deg2rad(32.8)
# The tests' ground is the map's bilinear surface (`truth_heights`), the one the whole-cell
# search scores exactly, and the refinement works on it too (named here: ground and fix on
# one surface; test_bicubic_refinement_... covers the default, the bicubic ground)
PARAMS = TercomConfig(profile_length=N, window_cells=W, fix_sigma_floor_m=0.0, refine_surface="bilinear").params()
# whole-cell shifts, a fixed window, a floor: the gate and quantisation-noise tests
WHOLE = PARAMS._replace(subcell=False, window_from_sigma=False, fix_sigma_floor_m=5.0)
P_WIDE = np.eye(2) * 300.0**2  # 3 sigma = 30 cells > W: the whole window is searched

_fix_batch = jax.jit(jax.vmap(tercom_fix, in_axes=(None, 0, None, 0)), static_argnums=2)
_push = jax.jit(jax.vmap(profile_push))


def smooth_field(seed, corr_cells=3.0, std_m=40.0):
    """Seeded Gaussian random field: white noise low-passed with exp(-2 (pi corr k)^2)."""
    z = np.random.default_rng(seed).standard_normal(SHAPE)
    ky, kx = np.fft.fftfreq(SHAPE[0])[:, None], np.fft.fftfreq(SHAPE[1])[None, :]
    h = np.fft.ifft2(np.fft.fft2(z) * np.exp(-2 * (np.pi * corr_cells) ** 2 * (kx**2 + ky**2))).real
    return 500.0 + std_m * h / h.std()


def make_map(h):
    return terrain.metric_map(h, LAT0, LON0, CELL_M, CELL_M)


ROUGH = make_map(smooth_field(0))


def track(row0=40.3, col0=45.6):
    """Fractional grid (row, col) of a curving N-point truth track, about 0.75-1 cell apart."""
    k = np.arange(N)
    return row0 + 0.7 * k + 4 * np.sin(k / 9), col0 + 0.75 * k + 3 * np.cos(k / 7)


def geo(m, row, col):
    return float(m.lat0) + np.asarray(row) * float(m.dlat), float(m.lon0) + np.asarray(col) * float(m.dlon)


def truth_heights(m, row, col):
    return np.asarray(terrain.height(m, *geo(m, row, col))[0])


def profiles(m, row, col, offsets, h_meas, params=PARAMS):
    """Batched profiles: INS track = truth - offset (cells), pushed through the ring buffer
    after 10 junk samples, so the buffer has wrapped and the fix must undo the rotation."""
    offsets = np.asarray(offsets, float)
    b = len(offsets)
    lat, lon = geo(m, row[None] - offsets[:, :1], col[None] - offsets[:, 1:])
    h_meas = np.broadcast_to(h_meas, lat.shape)
    prof = jax.vmap(lambda _: profile_init(params))(jnp.arange(b))
    for i in range(10):
        prof = _push(prof, jnp.full(b, 9.0), jnp.full(b, -9.0), jnp.full(b, 1e6 + i))
    for i in range(params.profile_length):
        prof = _push(prof, jnp.asarray(lat[:, i]), jnp.asarray(lon[:, i]), jnp.asarray(h_meas[:, i]))
    return prof


def fix(m, prof, params=PARAMS, P=P_WIDE):
    """tercom_fix over a batch (padded to BATCH with the last track: one compile)."""
    b = prof.count.shape[0]
    P = np.broadcast_to(P, (b, 2, 2))
    pad = lambda x: jnp.concatenate([jnp.asarray(x), jnp.repeat(jnp.asarray(x)[-1:], BATCH - b, 0)])
    out = _fix_batch(m, jax.tree.map(pad, prof), params, pad(P))
    return jax.tree.map(lambda x: np.asarray(x)[:b], out)


def cell_ne(m, lat, lon, h):
    """Metres per cell (N, E) at a point, as the filter converts positions."""
    return np.asarray(earth.geodetic_to_ned_offset(lat, lon, h, lat + m.dlat, lon + m.dlon, h))[:2]


def assert_inert(fx, prof):
    """A rejected fix: zero innovation at the INS last point, huge finite R, all finite."""
    last = (np.asarray(prof.count) - 1) % N
    idx = np.arange(len(last))
    assert not fx.accepted.any() and not fx.height_accepted.any()
    np.testing.assert_array_equal(fx.lat, np.asarray(prof.lat)[idx, last])
    np.testing.assert_array_equal(fx.lon, np.asarray(prof.lon)[idx, last])
    np.testing.assert_array_equal(fx.innovation, 0.0)
    np.testing.assert_array_equal(fx.R, np.broadcast_to(1e12 * np.eye(2), fx.R.shape))
    for x in (fx.lat, fx.lon, fx.h, fx.R, fx.R_ned, fx.S):
        assert np.all(np.isfinite(x))


def test_profile_ring_buffer():
    prof = profile_init(PARAMS)
    for i in range(N + 5):
        prof = profile_push(prof, 0.1 * i, -0.1 * i, 2.0 * i)
    assert int(prof.count) == N + 5
    order = (N + 5 + np.arange(N)) % N  # oldest first
    np.testing.assert_allclose(np.asarray(prof.h_meas)[order], 2.0 * np.arange(5, N + 5))
    shifted = profile_shift(prof, 1e-6, -2e-6)
    np.testing.assert_allclose(shifted.lat - prof.lat, 1e-6, rtol=1e-9)
    np.testing.assert_allclose(shifted.lon - prof.lon, -2e-6, rtol=1e-9)
    np.testing.assert_array_equal(shifted.h_meas, prof.h_meas)


def test_a_correction_moves_each_point_back_along_the_velocity_correction():
    """A profile laid by an INS whose position error grew at a constant velocity error,
    e(t_k) = e_now - tau_k dv (tau_k the point's age), corrected by that error exactly (the
    position by -e_now, the velocity by -dv: `engine._tan._correct_profile`) lies on the truth.
    Before, every point moved by the position correction alone, which leaves the old points
    tau_k |dv| off (here up to 63 s x 0.8 m/s = 50 m)."""
    from types import SimpleNamespace

    from tanjax.engine._tan import _correct_profile

    lat0, lon0, h, dt = 0.6, -1.7, 300.0, 1.0
    r_m, r_n = earth.radii(lat0)
    to_rad = np.array([1.0 / (r_m + h), 1.0 / ((r_n + h) * math.cos(lat0))])  # rad per metre N/E
    age = (N - 1 - np.arange(N)) * dt
    truth = np.stack([lat0 - age * 20.0 * to_rad[0], lon0 + age * 5.0 * to_rad[1]], -1)  # driving N/E
    e_now, dv = np.array([40.0, -25.0]), np.array([0.8, -0.5])  # m, m/s
    laid = truth + (e_now[None] - age[:, None] * dv[None]) * to_rad
    prof = profile_init(PARAMS)
    for k in range(N):  # as the engine does: every point dt older, then the new one
        prof = profile_push(profile_age(prof, dt), *laid[k], 0.0)
    np.testing.assert_allclose(prof.age, age)
    v_true = np.array([-20.0, 5.0, 0.0])
    prior = SimpleNamespace(lat=laid[-1, 0], lon=laid[-1, 1], h=h, v_ned=jnp.asarray(v_true + np.r_[dv, 0.0]))
    corrected = SimpleNamespace(lat=truth[-1, 0], lon=truth[-1, 1], h=h, v_ned=jnp.asarray(v_true))
    moved = _correct_profile(prof, corrected, prior)
    # the radii are those at the last point: over the profile's 1.3 km they change by 2e-7 of
    # themselves, so the 50 m corrections land within 1e-5 m (1e-12 rad); 1e-10 rad ~ 0.6 mm
    np.testing.assert_allclose(np.stack([moved.lat, moved.lon], -1), truth, rtol=0, atol=1e-10)
    position_only = profile_shift(prof, corrected.lat - prior.lat, corrected.lon - prior.lon)
    off = (np.stack([position_only.lat, position_only.lon], -1) - truth) / to_rad
    np.testing.assert_allclose(off, -age[:, None] * dv[None], atol=1e-3)  # what it used to leave


def _numpy_surface(H, row, col, h_meas, w):
    """Brute force: bilinear map heights of every shifted profile, the four metrics."""
    rows, cols = H.shape
    J = {k: np.full((2 * w + 1, 2 * w + 1), np.nan) for k in ("mad", "msd", "mad_demeaned", "msd_demeaned")}
    on = np.zeros((2 * w + 1, 2 * w + 1), bool)
    for i in range(-w, w + 1):
        for j in range(-w, w + 1):
            r, c = row + i, col + j
            on[i + w, j + w] = np.all((r >= 0) & (r <= rows - 1) & (c >= 0) & (c <= cols - 1))
            r0 = np.clip(np.floor(r), 0, rows - 2).astype(int)
            c0 = np.clip(np.floor(c), 0, cols - 2).astype(int)
            a, b = r - r0, c - c0
            hm = (
                (1 - a) * (1 - b) * H[r0, c0]
                + (1 - a) * b * H[r0, c0 + 1]
                + a * (1 - b) * H[r0 + 1, c0]
                + a * b * H[r0 + 1, c0 + 1]
            )
            d = h_meas - hm
            dc = d - d.mean()
            misfits = {"mad": np.abs(d), "msd": d * d, "mad_demeaned": np.abs(dc), "msd_demeaned": dc * dc}
            for k, v in misfits.items():
                J[k][i + w, j + w] = v.mean()
    return J, on


def test_correlation_surface_matches_numpy_reference():
    # a track 2-3 cells from the south and west edges: the window's far shifts leave the map
    w = 5
    row, col = track(row0=2.6, col0=3.2)
    H = np.asarray(ROUGH.heights)
    h_meas = truth_heights(ROUGH, row + 1.4, col - 0.7) + np.random.default_rng(1).normal(0, 2, N)
    ref, on_ref = _numpy_surface(H, row, col, h_meas, w)
    lat, lon = geo(ROUGH, row, col)
    surfaces = jax.jit(lambda m, a, b, h: {k: correlation_surface(m, a, b, h, w, k) for k in ref})(
        ROUGH, lat, lon, h_meas
    )
    assert 0 < on_ref.sum() < on_ref.size
    for k, (J, on) in surfaces.items():
        np.testing.assert_array_equal(np.asarray(on), on_ref)
        # same bilinear heights (about 500 m) in another association order: rounding only
        np.testing.assert_allclose(np.asarray(J)[on_ref], ref[k][on_ref], rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("segments", [4, 5])
def test_drift_surface_matches_numpy_reference(segments):
    """The drift search: for each hypothesis q the profile's segment j (0 the newest, ceil(N /
    segments) points each: 12 x 4, or 10 x 4 and the oldest 8) shifted by j q more, brute
    force (`_numpy_surface` of the shifted track); the surface is the least metric over the
    admitted hypotheses, with that hypothesis."""
    w, dc = 5, 1
    row, col = track(row0=2.6, col0=3.2)
    H = np.asarray(ROUGH.heights)
    h_meas = truth_heights(ROUGH, row + 1.4, col - 0.7) + np.random.default_rng(1).normal(0, 2, N)
    lat, lon = geo(ROUGH, row, col)
    segment = (N - 1 - np.arange(N)) // -(-N // segments)
    allowed = np.ones((2 * dc + 1, 2 * dc + 1), bool)
    allowed[0, 2] = False  # q = (-1, +1) not admitted
    run = jax.jit(drift_surface, static_argnums=(4, 5, 6, 7))
    for metric in ("msd_demeaned", "msd"):
        J, on, q = map(np.asarray, run(ROUGH, lat, lon, h_meas, w, metric, dc, segments, jnp.asarray(allowed)))
        hyps = [(a, b) for a in range(-dc, dc + 1) for b in range(-dc, dc + 1) if allowed[a + dc, b + dc]]
        surfaces = []
        for a, b in hyps:
            ref, on_ref = _numpy_surface(H, row + segment * a, col + segment * b, h_meas, w)
            surfaces.append(np.where(on_ref, ref[metric], np.inf))
        assert not np.isfinite(surfaces[hyps.index((0, 0))]).all()  # as laid, the far shifts leave the map
        ref = np.min(surfaces, axis=0)
        on_ref = np.isfinite(ref)
        np.testing.assert_array_equal(on, on_ref)
        # sums of d and d^2 (|d| <~ 100 m) then B/n - (A/n)^2: rounding of ~1e-10 m^2
        np.testing.assert_allclose(J[on_ref], ref[on_ref], rtol=1e-9, atol=1e-8)
        np.testing.assert_array_equal(q[on_ref], np.asarray(hyps)[np.argmin(surfaces, axis=0)][on_ref])


def test_drift_search_recovers_a_sheared_profile():
    """A profile laid by an INS 3.2 / -1.6 m/s off in velocity is sheared by 5 / 2.5 cells
    over its 47 s, beyond the Gauss-Newton drift cap (3 cells): the profile as laid
    (drift_search_cells = 0) finds no match within 5 m of the truth; with the drift search
    (segment offsets j q, |q| <= 1 cell, admitted by the 2 m/s velocity sigma) the fix is the
    last point's error to 0.1 m (the drift fit absorbs dv, as in the misregistration test)."""
    from tanjax.tan import Profile

    row, col = track()
    dt = 1.0
    dp, dv = np.array([60.0, -45.0]), np.array([3.2, -1.6])
    age = (N - 1 - np.arange(N))[:, None] * dt
    err = dp[None] - age * dv[None]  # INS minus truth at each point (m)
    lat, lon = geo(ROUGH, row + err[:, 0] / CELL_M, col + err[:, 1] / CELL_M)
    h = truth_heights(ROUGH, row, col)
    prof = Profile(*map(jnp.asarray, (lat, lon, h, age[:, 0])), jnp.asarray(N, jnp.int32), jnp.asarray(0))
    P_pv = jnp.asarray(np.diag([300.0**2, 300.0**2, 2.0**2, 2.0**2]))
    run = jax.jit(tercom_fix, static_argnums=2)
    for cells in (0, 1):
        fix = run(ROUGH, prof, PARAMS._replace(drift_search_cells=cells), P_pv[:2, :2], P_pv, dt)
        residual = np.asarray(earth.geodetic_to_ned_offset(fix.lat, fix.lon, 0.0, lat[-1], lon[-1], 0.0))[:2]
        if cells:
            assert bool(fix.accepted)
            assert np.linalg.norm(residual - dp) < 0.1, residual - dp
        else:
            assert not bool(fix.accepted) or np.linalg.norm(residual - dp) > 5.0, residual - dp


def test_a_narrow_search_is_the_whole_windows_fix_bit_for_bit():
    """With `narrow`, a fix whose search region (the window_sigma_k ellipse of P and
    min_window_cells, a cell to spare) fits narrow_window_cells correlates over that window
    alone and is the whole window's fix bit for bit, every field: a batch of tracks at offsets
    of 0.2-6 cells with position sigmas of 0.3-3 cells, some fitting and some not, the drift
    searched, forced narrow where it fits against forced whole; the tracks that fit are
    accepted. And where `_narrow_fits` says so, every cell of the region lies within
    narrow_window_cells - 1 (brute force over the window, 400 random covariances)."""
    from tanjax.tan.tercom import _in_ellipse, _narrow_fits

    row, col = track()
    h = truth_heights(ROUGH, row, col) + np.random.default_rng(4).normal(0.0, 1.0, N)
    offsets = [(0.2, -0.4), (1.3, 0.7), (-2.6, 1.9), (3.4, -2.2), (-1.1, -5.8), (5.9, 4.3)]
    sigma_cells = np.array([[0.3, 0.4], [0.8, 1.1], [1.0, 1.5], [1.6, 1.2], [2.2, 2.8], [3.0, 3.0]])
    prof = profiles(ROUGH, row, col, offsets, h)
    P = jax.vmap(jnp.diag)(jnp.asarray((sigma_cells * CELL_M) ** 2))
    P_pv = jax.vmap(lambda p: jax.scipy.linalg.block_diag(p, jnp.eye(2) * 0.5**2))(P)
    run = jax.jit(
        jax.vmap(
            lambda pr, P, P_pv, on: tercom_fix(ROUGH, pr, PARAMS, P, P_pv, 1.0, 0.0, narrow=lambda fits: fits & on)
        )
    )
    narrowed, whole = run(prof, P, P_pv, jnp.ones(6, bool)), run(prof, P, P_pv, jnp.zeros(6, bool))
    cell = jnp.asarray([CELL_M, CELL_M])
    fits = np.asarray(jax.vmap(lambda P: _narrow_fits(P, cell, PARAMS))(P))
    for name, a, b in zip(whole._fields, jax.tree.leaves(whole), jax.tree.leaves(narrowed)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    assert 0 < fits.sum() < len(fits), fits  # both branches taken
    assert np.asarray(narrowed.accepted)[fits].all()

    rng = np.random.default_rng(9)
    shifts = jnp.arange(-W, W + 1, dtype=jnp.float64)
    ring = np.maximum(*np.abs(np.meshgrid(shifts, shifts, indexing="ij"))) >= PARAMS.narrow_window_cells
    near = np.maximum(*np.abs(np.meshgrid(shifts, shifts, indexing="ij"))) <= PARAMS.min_window_cells
    counted = 0
    for _ in range(400):
        A = rng.normal(0.0, rng.uniform(10.0, 80.0), (2, 2))
        C = jnp.asarray(A @ A.T + np.eye(2))
        if _narrow_fits(C, cell, PARAMS):
            region = np.asarray(_in_ellipse(C, shifts, cell, PARAMS.window_sigma_k)) | near
            assert not (region & ring).any()
            counted += 1
    assert counted > 40, counted  # the brute force checked a fair share of fitting covariances
    # a narrow window no region fits (min_window_cells + 1 at least) is not compiled at all
    assert TercomConfig(window_cells=W, narrow_window_cells=PARAMS.min_window_cells).params().narrow_window_cells == 0


OFFSETS = [(7, -4), (-9, 3), (0, 0), (11, -11), (-5, 10)]


# Past the surface (checked for all four metrics above), a fix depends on the metric only
# through its demeaning (Gauss-Newton, bias) and its family (the ratio's resolution): these
# three cover every path, one compile each.
@pytest.mark.parametrize("metric", ["msd_demeaned", "mad_demeaned", "msd"])
def test_recovers_integer_offset_exactly_and_ignores_baro_bias(metric):
    params = PARAMS._replace(metric=metric)
    row, col = track()
    h = truth_heights(ROUGH, row, col)
    offs = OFFSETS * 2
    h_meas = np.concatenate([np.broadcast_to(h, (5, N)), np.broadcast_to(h + 50.0, (5, N))])
    prof = profiles(ROUGH, row, col, offs, h_meas)
    fx = fix(ROUGH, prof, params)
    plain, biased = slice(0, 5), slice(5, 10)
    if not metric.endswith("_demeaned"):
        # the plain metric absorbs the bias into a shift along the terrain gradient
        assert fx.accepted[plain].all()
        np.testing.assert_allclose(fx.shift[plain], np.asarray(OFFSETS, float), atol=1e-6)
        assert np.abs(fx.shift[biased] - np.asarray(OFFSETS)).max() > 0.5
        return
    assert fx.accepted.all()
    # zero-residual Gauss-Newton from the exact whole cell stays there to rounding (1e-10 seen)
    np.testing.assert_allclose(fx.shift, np.asarray(offs, float), atol=1e-6)
    lat_t, lon_t = geo(ROUGH, row[-1], col[-1])
    c = cell_ne(ROUGH, lat_t, lon_t, h[-1])
    np.testing.assert_allclose((fx.lat - lat_t) * c[0] / float(ROUGH.dlat), 0.0, atol=1e-3)  # m
    np.testing.assert_allclose((fx.lon - lon_t) * c[1] / float(ROUGH.dlon), 0.0, atol=1e-3)
    # height fix: the map (= true terrain) height at the true last point
    np.testing.assert_allclose(fx.h, h[-1], atol=1e-6)
    assert fx.height_accepted.all()
    # noiseless and floor 0: R ~ 0; the demeaned surface does not see the bias at all
    assert np.abs(fx.R).max() < 1e-6
    np.testing.assert_allclose(fx.second[biased], fx.second[plain], rtol=1e-9)
    assert fx.best.max() < 1e-6 * fx.second.min()


def test_flat_and_plane_terrain_give_no_fix():
    row, col = track()
    noise = np.random.default_rng(2).normal(0.0, 1.0, N)
    rr, cc = np.meshgrid(np.arange(SHAPE[0]), np.arange(SHAPE[1]), indexing="ij")
    flat = make_map(np.full(SHAPE, 600.0))
    plane = make_map(600.0 + 0.02 * CELL_M * rr + 0.01 * CELL_M * cc)
    for m, rough in ((flat, False), (plane, True)):
        h = truth_heights(m, row, col)
        prof = profiles(m, row, col, [(3, -2), (3, -2)], np.stack([h, h + noise]))
        fx = fix(m, prof)
        assert_inert(fx, prof)
        assert not fx.checks.unique.any()  # every shift fits equally well: ratio 1
        np.testing.assert_allclose(fx.ratio, 1.0, atol=1e-3)
        # flat: no roughness; the plane is rough enough (sigma_T ~ 7 m) but its curvature
        # is singular: shifts along the contours are unobservable
        assert (fx.checks.rough == rough).all()
        if rough:
            assert not fx.checks.conditioned[0]


def test_periodic_terrain_rejected_by_uniqueness():
    # egg-crate with an 8-cell period: shifts by (8, 0), (0, 8), (4, 4) ... reproduce the map
    rr, cc = np.meshgrid(np.arange(SHAPE[0]), np.arange(SHAPE[1]), indexing="ij")
    ridges = make_map(600.0 + 40.0 * np.sin(2 * np.pi * rr / 8) * np.sin(2 * np.pi * cc / 8))
    row, col = track()
    h = truth_heights(ridges, row, col)
    noise = np.random.default_rng(3).normal(0.0, 1.0, N)
    offs = [(7, -4), (-3, 2), (7, -4), (-3, 2)]
    prof = profiles(ridges, row, col, offs, np.stack([h, h, h + noise, h + noise]))
    fx = fix(ridges, prof)
    assert_inert(fx, prof)
    c = fx.checks
    assert not c.unique.any()
    np.testing.assert_allclose(fx.ratio, 1.0, atol=1e-6)  # exact replicas tie, noise or not
    # everything else passes: it is the uniqueness test that refuses the ambiguous fix
    # (the best of exact ties may happen to fall on the window edge: not bracketed)
    for ok in (c.full, c.on_map, c.rough, c.conditioned, c.in_gate):
        assert ok.all()
    assert c.interior.sum() >= 3


def _egg_crate(texture_m=0.0):
    """Egg-crate heights of an 8-cell period (shifts by (8, 0), (0, 8), (4, 4) reproduce it)
    plus texture_m of a seeded 1-cell-correlated field."""
    rr, cc = np.meshgrid(np.arange(SHAPE[0]), np.arange(SHAPE[1]), indexing="ij")
    texture = texture_m * (smooth_field(7, corr_cells=1.0, std_m=1.0) - 500.0)
    return make_map(600.0 + 40.0 * np.sin(2 * np.pi * rr / 8) * np.sin(2 * np.pi * cc / 8) + texture)


def test_ambiguity_of_exact_replicas():
    # On the egg-crate every replica shift of the truth fits exactly as well as the best (the
    # same residuals, noise or not), so each of the _RIVALS least far local minima weighs 1
    # and the rivals' fraction is R / (R + 1), R = min(_RIVALS, K - 1), K the replicas among
    # the candidates: the window's shifts d (|d| <= W per axis, P_WIDE) with d - offset = (8
    # i, 8 j) or (8 i + 4, 8 j + 4), counted here in NumPy.
    from tanjax.tan.tercom import _RIVALS

    ridges = _egg_crate()
    row, col = track()
    h = truth_heights(ridges, row, col)
    noise = np.random.default_rng(3).normal(0.0, 1.0, N)
    offs = [(7, -4), (-3, 2), (7, -4), (-3, 2)]
    fx = fix(ridges, profiles(ridges, row, col, offs, np.stack([h, h, h + noise, h + noise])))
    d = np.arange(-W, W + 1)
    for k, (i, j) in enumerate(offs):
        di, dj = (d - i) % 8, (d - j) % 8
        K = (((di[:, None] == 0) & (dj[None, :] == 0)) | ((di[:, None] == 4) & (dj[None, :] == 4))).sum()
        R = min(_RIVALS, K - 1)
        np.testing.assert_allclose(fx.ambiguity[k], R / (R + 1), atol=1e-9)
    assert not fx.checks.unique.any()


def test_ambiguity_is_the_ar1_likelihood_of_the_rivals():
    # Against NumPy's AR(1) Gaussian likelihood with the full correlation matrix A_kl =
    # rho^|k-l|: a rival's weight is exp(-(d_r^T A^-1 d_r - d_b^T A^-1 d_b) / (2 sigma^2)),
    # sigma^2 the best's mean square, and the ambiguity sum w / (1 + sum w); the rivals not
    # marked count nothing. Round-off only (the whitened energy is d^T A^-1 d (1 - rho^2)).
    from tanjax.tan.tercom import _ambiguity

    rng = np.random.default_rng(11)
    k = np.arange(N)
    for rho in (0.0, 0.6, 0.95):
        d_best = rng.normal(0.0, 1.0, N)
        d_rivals = d_best + rng.normal(0.0, 0.3, (5, N)) * np.linspace(0.5, 1.5, 5)[:, None]
        marked = np.array([True, True, False, True, True])
        A_inv = np.linalg.inv(rho ** np.abs(k[:, None] - k[None, :]))
        var = np.mean(d_best**2)
        quad = np.einsum("mk,kl,ml->m", d_rivals, A_inv, d_rivals) - d_best @ A_inv @ d_best
        w = np.exp(-quad / (2 * var)) * marked
        got = _ambiguity(jnp.asarray(d_best), jnp.asarray(d_rivals), jnp.asarray(marked), rho)
        np.testing.assert_allclose(float(got), w.sum() / (1 + w.sum()), rtol=1e-9)


def test_smooth_residuals_do_not_hide_a_rough_rival():
    # The egg-crate with 1 m of 1-cell-correlated texture: a replica differs from the truth by
    # the texture, rough along the profile. Under white noise its N = 48 samples make it
    # exp(-48 / 2) unlikely; under AR(1) noise of the same variance and rho = 0.95 the
    # whitening keeps the texture's differences (an effective-sample count n (1 - rho) / (1 +
    # rho) ~ 1.2 would not: it refused 11 of these 32), so with either noise no fix whose
    # ratio passes is refused as ambiguous, and every accepted fix is the truth's shift.
    m = _egg_crate(texture_m=1.0)
    row, col = track()
    h = truth_heights(m, row, col)
    rng = np.random.default_rng(4)
    white = rng.normal(0.0, 1.0, (2 * BATCH, N))
    rho, innovations = 0.95, rng.normal(0.0, 1.0, (2 * BATCH, N))
    smooth = np.zeros_like(innovations)
    smooth[:, 0] = innovations[:, 0]
    for k in range(1, N):
        smooth[:, k] = rho * smooth[:, k - 1] + np.sqrt(1 - rho**2) * innovations[:, k]
    for noise in (white, smooth):
        fixes = [fix(m, profiles(m, row, col, [(3, -2)] * BATCH, h + noise[i : i + BATCH])) for i in (0, BATCH)]
        ratio = np.concatenate([f.ratio for f in fixes])
        ambiguity = np.concatenate([f.ambiguity for f in fixes])
        accepted = np.concatenate([f.accepted for f in fixes])
        shift = np.concatenate([f.shift for f in fixes])
        passes_ratio = ratio < PARAMS.uniqueness_ratio
        assert passes_ratio.sum() >= 2 * BATCH - 1  # 31 and 32 of 32 seen
        assert not (passes_ratio & (ambiguity > PARAMS.ambiguity_mass)).any()
        assert np.abs(shift[accepted] - np.array([3.0, -2.0])).max() < 0.5


def test_off_map_profiles_rejected_not_crashed():
    rows, cols = SHAPE
    # (a) the INS track runs off the east edge, (b) it is 1000 cells away, (c) on the map,
    # 6.5 cells from the north edge: shifts beyond +6 are masked, the true one is found
    row, col = track()
    row_c = row + (rows - 1 - 9.5 - row.max())
    h = truth_heights(ROUGH, row, col)
    h_c = truth_heights(ROUGH, row_c, col)
    prof_a = profiles(ROUGH, row, col + (cols - 1 + 8 - col.max()), [(0, 0)], h)
    prof_b = profiles(ROUGH, row + 1000, col, [(0, 0)], h)
    prof_c = profiles(ROUGH, row_c, col, [(-3, 4)], h_c)
    prof = jax.tree.map(lambda *x: jnp.concatenate(x), prof_a, prof_b, prof_c)
    fx = fix(ROUGH, prof)
    rejected = jax.tree.map(lambda x: x[:2], fx)
    assert_inert(rejected, jax.tree.map(lambda x: x[:2], prof))
    assert not fx.checks.on_map[:2].any()
    assert fx.n_candidates[1] == 0
    # (c): candidates = shifts keeping all points on the map (INS track = truth - offset)
    ins_row, ins_col = row_c + 3, col - 4
    s = np.arange(-W, W + 1)
    ok_r = np.array([np.all((ins_row + i >= 0) & (ins_row + i <= rows - 1)) for i in s])
    ok_c = np.array([np.all((ins_col + j >= 0) & (ins_col + j <= cols - 1)) for j in s])
    assert fx.n_candidates[2] == ok_r.sum() * ok_c.sum() < (2 * W + 1) ** 2
    assert fx.accepted[2]
    np.testing.assert_allclose(fx.shift[2], [-3, 4], atol=1e-6)
    # (d) a profile that is not yet full
    part = profile_init(PARAMS)
    lat, lon = geo(ROUGH, row, col)
    for i in range(N - 1):
        part = profile_push(part, lat[i], lon[i], h[i])
    fx_d = fix(ROUGH, jax.tree.map(lambda x: x[None], part))
    assert not fx_d.checks.full[0] and not fx_d.accepted[0]


def test_vmap_equals_per_track_and_sigma_forms():
    rng = np.random.default_rng(4)
    row, col = track()
    h = truth_heights(ROUGH, row, col)
    offs = [(7, -4), (-9, 3), (2.4, 5.7), (0, 0), (-6, 6), (3, 1)]
    h_meas = np.stack([h, h + 50, h + rng.normal(0, 2, N), h, h, h])
    prof = profiles(ROUGH, row, col, offs, h_meas)
    prof = prof._replace(lon=prof.lon.at[3].add(200 * float(ROUGH.dlon)))  # off the map
    sig = np.array([300, 300, 200, 300, 60, 40.0])[:, None] * np.array([1.0, 0.8])
    P = np.stack([np.diag(s**2) for s in sig])
    batched = fix(ROUGH, prof, P=P)
    single = jax.jit(tercom_fix, static_argnums=2)
    accepted = []
    for t in range(len(offs)):
        one = single(ROUGH, jax.tree.map(lambda x, t=t: x[t], prof), PARAMS, jnp.asarray(sig[t]))  # [2] form
        for a, b in zip(jax.tree.leaves(one), jax.tree.leaves(jax.tree.map(lambda x, t=t: x[t], batched))):
            a = np.asarray(a)
            if a.dtype.kind == "f":  # batching may only reorder float arithmetic: rounding
                np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-9)
            else:
                np.testing.assert_array_equal(a, b)
        accepted.append(bool(one.accepted))
    assert accepted[:3] == [True] * 3 and not accepted[3]  # the batch mixes both outcomes


def test_search_ellipse_and_chi2_gate():
    row, col = track()
    h = truth_heights(ROUGH, row, col)
    # (1) the k-sigma ellipse of a correlated covariance; the true cell outside it is not
    #     searched, so the best lies on the ellipse edge and the fix is not bracketed
    sn, se, rho = 150.0, 90.0, 0.6
    P = np.array([[sn**2, rho * sn * se], [rho * sn * se, se**2]])
    offs = [(2, -1), (7, 7), (-6, 6), (0, 9), (5, -9)]
    fx = fix(ROUGH, profiles(ROUGH, row, col, offs, h), P=P)
    c = cell_ne(ROUGH, *geo(ROUGH, row[-1] - 2, col[-1] + 1), h[-1])
    s = np.arange(-W, W + 1)
    v = np.stack(np.meshgrid(s * c[0], s * c[1], indexing="ij"), -1)
    q = np.einsum("...i,ij,...j->...", v, np.linalg.inv(P), v)
    near = np.maximum(*np.meshgrid(abs(s), abs(s), indexing="ij")) <= PARAMS.min_window_cells
    assert fx.n_candidates[0] == np.sum((q <= 9.0) | near)
    inside = [np.einsum("i,ij,j", np.multiply(o, c), np.linalg.inv(P), np.multiply(o, c)) <= 9 for o in offs]
    assert inside == [True, True, False, False, False]
    assert fx.accepted[:2].all()
    np.testing.assert_allclose(fx.shift[:2], np.asarray(offs[:2], float), atol=1e-6)
    assert not fx.accepted[2:].any() and not fx.checks.interior[2:].any()
    # (2) the gate, on whole cells in a fixed window: R = quantisation + floor (noiseless)
    gate = TercomConfig(chi2_gate_prob=0.99).params().chi2_gate
    assert gate == pytest.approx(stats.chi2.ppf(0.99, 2), rel=1e-12)
    assert TercomConfig(chi2_gate_prob=1.0).params().chi2_gate == math.inf
    prof = profiles(ROUGH, row, col, [(7, -4), (7, -4)], h)
    sigmas = np.array([60.0, 150.0])
    fx = fix(ROUGH, prof, WHOLE, P=np.stack([np.eye(2) * s**2 for s in sigmas]))
    c = cell_ne(ROUGH, *geo(ROUGH, row[-1] - 7, col[-1] + 4), h[-1])  # at the INS last point
    nu = np.array([7, -4]) * c
    R = np.diag(c**2 / 12) + 25.0 * np.eye(2)
    chi2 = [nu @ np.linalg.solve(np.eye(2) * s**2 + R, nu) for s in sigmas]
    np.testing.assert_allclose(fx.chi2, chi2, rtol=1e-9)
    assert chi2[0] > WHOLE.chi2_gate > chi2[1]
    assert not fx.checks.in_gate[0] and not fx.accepted[0]
    for ok in fx.checks[:-1]:  # every other test passes
        assert ok[0]
    assert fx.accepted[1]
    np.testing.assert_allclose(fx.R[1], R, rtol=1e-9, atol=1e-9)  # + sigma_r^2 A^-1 ~ 1e-21
    np.testing.assert_allclose(fx.innovation[1], nu, rtol=1e-9)
    # the height fix at the fix position with its covariance: D = -h, e_h = g . e_ne + w + e_map,
    # the map's moments over the fix's own R (terrain.height_moments: tested against a plane and
    # a bowl in test_terrain_map.py) with their regression slope g and plane-fit residual w
    mom = terrain.height_moments(ROUGH, fx.lat[1], fx.lon[1], h[-1], R)
    g = np.asarray(mom.slope)
    np.testing.assert_allclose(fx.h[1], float(mom.mean), atol=1e-9)
    np.testing.assert_allclose(fx.R_ned[1][:2, 2], -R @ g, rtol=1e-9)
    var_h = g @ R @ g + float(mom.residual_var)  # a perfect map; the allowance is the map-height update's
    np.testing.assert_allclose(fx.R_ned[1][2, 2], var_h, rtol=1e-9)
    assert float(mom.residual_var) > 0.0  # ROUGH is no plane over R's 10 m
    # the map's interpolation variance adds to the height's variance alone
    one = jax.tree.map(lambda x: x[1], prof)
    fx_i = jax.jit(tercom_fix, static_argnums=2)(ROUGH, one, WHOLE, jnp.eye(2) * sigmas[1] ** 2, interp_var=0.04)
    np.testing.assert_allclose(fx_i.R_ned[2, 2], var_h + 0.04, rtol=1e-9)
    np.testing.assert_allclose(fx_i.R_ned[:2], fx.R_ned[1][:2], rtol=1e-9, atol=1e-9)


def _cosines():
    """An analytic smooth surface: sum of A cos(a r + b c + phi), r, c in cells."""
    terms = [
        (40.0, 2 * np.pi / 23, 0.1, 0.3),
        (30.0, 0.05, 2 * np.pi / 21, 1.0),
        (25.0, 0.2, -0.22, 2.0),
        (20.0, -0.15, 0.25, 0.5),
    ]
    f = lambda r, c: 600.0 + sum(A * np.cos(a * r + b * c + p) for A, a, b, p in terms)
    grad = lambda r, c: np.stack(
        [
            sum(-A * a * np.sin(a * r + b * c + p) for A, a, b, p in terms),
            sum(-A * b * np.sin(a * r + b * c + p) for A, a, b, p in terms),
        ],
        -1,
    )
    curvature = sum(abs(A) * (a * a + b * b) for A, a, b, p in terms)  # >= max|f_rr| + max|f_cc|
    return f, grad, curvature


def test_subcell_refinement_recovers_fractional_offsets():
    row, col = track()
    offs = np.array([(3.3, -2.6), (0.5, 0.5), (-4.45, 1.2), (2.25, -7.75)])
    # (a) profile heights from the bilinear map itself: the continuous least-squares
    #     criterion has an exact zero at the true offset, Gauss-Newton converges onto it
    #     (1e-10 cells seen); whole cells are off by the rounding of the offset
    h = truth_heights(ROUGH, row, col)
    prof = profiles(ROUGH, row, col, offs, h)
    sub, whole = fix(ROUGH, prof), fix(ROUGH, prof, WHOLE)
    assert sub.accepted.all() and whole.accepted.all()
    np.testing.assert_allclose(sub.shift, offs, atol=1e-6)
    np.testing.assert_array_equal(whole.shift, np.round(whole.shift))
    assert 0.3 < np.abs(whole.shift - offs).max() <= 0.5 + 1e-9
    # (b) an analytic smooth surface, the map its samples at the cell centres: the map's
    #     bilinear error is |e| <= (max|f_rr| + max|f_cc|) / 8 (cells), and to first order
    #     the least-squares shift error is L e, L = (G^T G)^-1 G^T with G the centred
    #     gradient (m/cell), so |err_i| <= e_max sum_k |L_ik|
    f, grad, curvature = _cosines()
    rr, cc = np.meshgrid(np.arange(SHAPE[0], dtype=float), np.arange(SHAPE[1], dtype=float), indexing="ij")
    smooth = make_map(f(rr, cc))
    fx = fix(smooth, profiles(smooth, row, col, offs, f(row, col)))
    G = grad(row, col)
    G = G - G.mean(0)
    bound = curvature / 8 * np.abs(np.linalg.solve(G.T @ G, G.T)).sum(1)
    assert fx.accepted.all()
    err = np.abs(fx.shift - offs)
    assert (err <= bound).all(), (err, bound)
    assert bound.max() < 0.2  # a meaningful bound: well inside the whole-cell error (<= 0.5)


def test_bicubic_refinement_recovers_offsets_on_the_bicubic_ground():
    """A profile laid on the map's bicubic surface (the ground the engine's truth drives on) at
    fractional offsets: with refine_surface = "bicubic" the least-squares criterion has its
    exact zero at the true offset (Gauss-Newton onto it: 5e-7 cells seen); the bilinear
    refinement fits the other surface, whose difference from this one moves every shift off
    by 0.026 cells (measured), a bias the same for every track laid here."""
    row, col = track()
    offs = np.array([(3.3, -2.6), (0.5, 0.5), (-4.45, 1.2), (2.25, -7.75)])
    h = np.asarray(terrain.height_bicubic(ROUGH, *geo(ROUGH, row, col))[0])
    prof = profiles(ROUGH, row, col, offs, h)
    bicubic = fix(ROUGH, prof, PARAMS._replace(refine_bicubic=True))
    bilinear = fix(ROUGH, prof, PARAMS._replace(refine_bicubic=False))
    assert bicubic.accepted.all() and bilinear.accepted.all()
    np.testing.assert_allclose(bicubic.shift, offs, atol=1e-6)
    assert (np.abs(bilinear.shift - offs).max(axis=1) > 0.01).all()


def test_refinement_reaches_the_minimum_along_a_weak_direction():
    """The paper's Terrain 1 along its standard profile (west-east on a belt crest, where the
    north information is a 5 % texture alone), 64-sample profiles, heights from the bicubic
    ground with 1 cm noise, INS offsets of ~48 m (1 sigma) and the drift search on: the
    least-squares criterion is a long valley in N, and the best's drift hypothesis can start
    Gauss-Newton 3.5 cells along it. Each accepted fix must be the criterion's minimum, so
    within its own R: an honest R leaves |e_N| > 4 sigma with probability 6e-5 per fix, so 1
    in 500 runs of these 32 fixes; a refinement stopped short of the minimum (the release
    before: a 1-cell reach, 3 steps) left 1 fix in 10 at 3.6-4.5 sigma and 43-49 m off (measured
    over 200; of these 32 one at 4.7 sigma, 50 m off; now 1.9 sigma, 2.5 m at most)."""
    ground = terrain.paper_terrain1()
    params = TercomConfig(fix_sigma_floor_m=0.0, refine_surface="bicubic").params()
    n = params.profile_length
    rng = np.random.default_rng(11)
    offsets = rng.normal(0.0, 48.0 / CELL_M, (32, 2))  # cells, truth minus INS
    row = np.full(n, 0.5 * (ground.heights.shape[0] - 1))  # the crest (the map's centre row)
    col = 0.5 * (ground.heights.shape[1] - 1) - 367.0 + np.arange(n)  # 30 m per sample, west to east
    h = np.asarray(terrain.height_bicubic(ground, *geo(ground, row, col))[0]) + rng.normal(0.0, 0.01, (32, n))
    P_pv = jnp.diag(jnp.array([48.0**2, 48.0**2, 1.0, 1.0]))  # (m, m/s)^2: the drift search on
    one = lambda prof: tercom_fix(ground, prof, params, P_pv[:2, :2], P_pv, 1.0)  # noqa: E731
    fx = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(profiles(ground, row, col, offsets, h, params)))
    e_n = (fx.shift[:, 0] - offsets[:, 0]) * CELL_M  # the fix's shift is the offset
    assert fx.accepted.sum() >= 20  # 26 of these 32 accepted, the rest refused (ambiguity, gate): not vacuous
    assert (np.abs(e_n) <= 4.0 * np.sqrt(fx.R_single[:, 0, 0]))[fx.accepted].all()


def test_fix_noise_matches_monte_carlo():
    # 400 profiles with 1 m white barometer noise: the fix error e must be distributed as
    # R says. NEES e^T R^-1 e is chi-square(2): mean 2, std of the mean 2/sqrt(400) = 0.1;
    # 4 standard errors are allowed. (floor 0: R is the pure curvature term.)
    row, col = track()
    h = truth_heights(ROUGH, row, col)
    off = (3.3, -2.6)
    rng = np.random.default_rng(5)
    lat_t, lon_t = geo(ROUGH, row[-1], col[-1])
    c = cell_ne(ROUGH, lat_t, lon_t, h[-1])
    nees, acc = [], []
    for _ in range(400 // BATCH):
        fx = fix(ROUGH, profiles(ROUGH, row, col, [off] * BATCH, h + rng.normal(0.0, 1.0, (BATCH, N))))
        e = (fx.shift - off) * c
        nees.append(np.einsum("ti,tij,tj->t", e, np.linalg.inv(fx.R), e))
        acc.append(fx.accepted)
    assert np.concatenate(acc).all()
    assert abs(np.concatenate(nees).mean() - 2.0) < 0.4


def test_correlated_residuals_inflate_the_fix_noise():
    """400 profiles with AR(1) barometer noise (rho 0.8, 1 m): the white R understates the
    fix error (measured NEES 14, against 2); R from the residuals' lag-1 correlation
    (`residual_correlation`, the default) takes it down by more than 4 standard errors of
    the difference (measured 5.8 +- 0.4 against 14.0 +- 0.8: still overconfident, the rho
    of the residuals left by the shift-and-drift fit is biased low, and the fit absorbs
    the noise's low frequencies from sigma_r^2 too)."""
    row, col = track()
    h = truth_heights(ROUGH, row, col)
    off, rho = (3.3, -2.6), 0.8
    lat_t, lon_t = geo(ROUGH, row[-1], col[-1])
    c = cell_ne(ROUGH, lat_t, lon_t, h[-1])
    rng = np.random.default_rng(7)
    profs = []
    for _ in range(400 // BATCH):
        z = rng.normal(0.0, 1.0, (BATCH, N))
        noise = np.zeros_like(z)
        noise[:, 0] = z[:, 0]
        for k in range(1, N):
            noise[:, k] = rho * noise[:, k - 1] + math.sqrt(1 - rho**2) * z[:, k]
        profs.append(profiles(ROUGH, row, col, [off] * BATCH, h + noise))
    mean_se = {}
    for correlated in (False, True):
        nees = []
        for prof in profs:
            fx = fix(ROUGH, prof, PARAMS._replace(residual_correlation=correlated))
            assert fx.accepted.all()
            e = (fx.shift - off) * c
            nees.append(np.einsum("ti,tij,tj->t", e, np.linalg.inv(fx.R), e))
        x = np.concatenate(nees)
        mean_se[correlated] = (x.mean(), x.std(ddof=1) / math.sqrt(x.size))
    (white, se_w), (corr, se_c) = mean_se[False], mean_se[True]
    assert white > 2.0 + 4 * se_w  # the white R is overconfident under correlated noise
    assert white - corr > 4 * math.hypot(se_w, se_c)


def test_config():
    params = TercomConfig().params()
    assert isinstance(params, TercomParams)
    hash(params)  # a jit static argument
    assert TercomConfig(profile_length=32, fix_interval_samples=16).params().fix_interval_samples == 16
    with pytest.raises(ValueError, match="exclusion_cells"):
        TercomConfig(window_cells=3, exclusion_cells=3)
    with pytest.raises(ValueError, match="metric"):
        TercomConfig(metric="ncc")
    with pytest.raises(ValueError, match="min_window_cells"):
        TercomConfig(window_cells=5, exclusion_cells=2, min_window_cells=6)


def _height_slope(fix):
    """The slope g of a fix's height, from its covariance with the N/E fix: R_ned[:2, 2] = -R g."""
    return -np.linalg.solve(np.asarray(fix.R, np.float64), np.asarray(fix.R_ned)[:2, 2])


@pytest.mark.parametrize("fit_drift", [False, True])
def test_fix_carries_its_misregistration(fit_drift):
    """A profile laid by an INS whose velocity is wrong by dv and whose acceleration is wrong
    by a: point k, tau_k = (N - 1 - k) dt before the last, is off by dp_N - tau_k dv +
    tau_k^2 a / 2. The residual INS minus fix is then dp_N + H_vel dv + H_acc a, H_vel = -L,
    H_acc = L2 (the information-weighted moments of the profile's age), to the map's
    nonlinearity over the shear (bilinear patches: at most 0.61 m measured, tolerance 1 m).
    Fitting the shift alone, ignoring dv or a would be off by |L dv| (15.3 m measured;
    asserted > 10 m) and |L2 a| (4.9 m; > 3 m); fitting the drift with it (`fit_drift`)
    absorbs the velocity error: the fix is the last point's error to 0.01 m (asserted < 0.1
    m) and only the curvature's 0.73 m remains, in H_acc."""
    from tanjax.tan import Profile

    row, col = track()
    dt = 1.0
    dp = np.array([40.0, -25.0])  # m, N/E error at the last point
    dv = np.array([0.6, -0.5])  # m/s
    acc = np.array([0.01, -0.008])  # m/s^2
    age = (N - 1 - np.arange(N))[:, None] * dt
    h = truth_heights(ROUGH, row, col)
    params = PARAMS._replace(fit_drift=fit_drift)
    P_pv = jnp.asarray(np.diag([300.0**2, 300.0**2, 1.0, 1.0]))
    run = jax.jit(tercom_fix, static_argnums=2)
    for v, a in ((dv, 0.0 * acc), (dv, acc)):
        err = dp[None] - age * v[None] + 0.5 * age**2 * a[None]  # INS minus truth at each point (m)
        lat, lon = geo(ROUGH, row + err[:, 0] / CELL_M, col + err[:, 1] / CELL_M)
        prof = Profile(*map(jnp.asarray, (lat, lon, h, age)), jnp.asarray(N, jnp.int32), jnp.asarray(0))
        fix = run(ROUGH, prof, params, P_pv[:2, :2], P_pv, dt)
        assert bool(fix.accepted)
        residual = np.asarray(earth.geodetic_to_ned_offset(fix.lat, fix.lon, 0.0, lat[-1], lon[-1], 0.0))[:2]
        H_vel, H_acc = np.asarray(fix.H_vel), np.asarray(fix.H_acc)
        model = dp + H_vel[:2] @ v + H_acc[:2] @ a
        assert np.linalg.norm(residual - model) < 1.0, (residual, model)
        if not fit_drift:
            assert np.linalg.norm(H_vel[:2] @ v) > 10.0
            assert np.linalg.norm(H_acc[:2] @ a) > 3.0 or not a.any()
        elif not a.any():
            assert np.linalg.norm(residual - dp) < 0.1, residual - dp
        # the D rows: the map height at a fix off by delta is g^T delta off, g the height fix's own
        # slope, read back from cov(N/E, D) = -R g (that g is the moments' regression slope over R:
        # test_search_ellipse_and_chi2_gate)
        g = _height_slope(fix)
        np.testing.assert_allclose(H_vel[2], -H_vel[:2].T @ g, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(H_acc[2], -H_acc[:2].T @ g, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("fit_drift", [False, True])
def test_fix_carries_its_scale_factor_sensitivity(fit_drift):
    """A barometer scale-factor error ds leaves -ds A_k in the terrain samples (A the
    altitude; the test's sensor height 0: the terrain height), so the residual INS minus fix
    moves by H_scale ds, H_scale = K A centred (with 0.5 m of white noise, the same draw at
    every ds). At ds = +-0.02 (twice the default sigma) the second-order terms (ds^2, the
    map's nonlinearity, the drift fit's noise weighting) were at most 0.042 m over three
    noise draws against moves of 0.36-0.75 m; tolerance 0.1 m, the move asserted > 0.3 m."""
    from tanjax.tan import Profile

    row, col = track()
    dt = 1.0
    dp = np.array([40.0, -25.0])
    age = (N - 1 - np.arange(N))[:, None] * dt
    h = truth_heights(ROUGH, row, col)
    noise = np.random.default_rng(8).normal(0.0, 0.5, N)
    P_pv = jnp.asarray(np.diag([300.0**2, 300.0**2, 1.0, 1.0]))
    run = jax.jit(tercom_fix, static_argnums=2)
    lat, lon = geo(ROUGH, row + dp[0] / CELL_M, col + dp[1] / CELL_M)
    params = PARAMS._replace(fit_drift=fit_drift)

    def residual(ds):
        prof = Profile(
            *map(jnp.asarray, (lat, lon, (1.0 - ds) * h + noise, age)), jnp.asarray(N, jnp.int32), jnp.asarray(0)
        )
        fx = run(ROUGH, prof, params, P_pv[:2, :2], P_pv, dt, 1e-4)
        assert bool(fx.accepted)
        return np.asarray(earth.geodetic_to_ned_offset(fx.lat, fx.lon, 0.0, lat[-1], lon[-1], 0.0))[:2], fx

    base, fx0 = residual(0.0)
    H_scale = np.asarray(fx0.H_scale)
    for ds in (-0.02, 0.02):
        moved, _ = residual(ds)
        assert np.linalg.norm(moved - base - H_scale[:2] * ds) < 0.1, (moved - base, H_scale[:2] * ds)
    assert np.linalg.norm(H_scale[:2] * 0.02) > 0.3
    g = _height_slope(fx0)  # as above
    np.testing.assert_allclose(H_scale[2], -H_scale[:2] @ g, rtol=1e-9, atol=1e-12)


def test_integrity_monitor_reopens_after_gate_only_failures():
    """`monitor` counts fixes that pass every check but the gate, and fixes whose best match
    is on the search window's edge; the third in a row (reacquire_after = 3) re-opens the
    search and restarts the count; an accepted fix, or one failing another check, does not
    count (accepted ends the run)."""
    from typing import NamedTuple

    from tanjax.tan import TercomChecks, monitor

    class Fix(NamedTuple):
        checks: TercomChecks
        accepted: jax.Array

    def fix(in_gate, unique=True, interior=True, rough=True):
        c = TercomChecks(*(jnp.asarray(x) for x in (True, True, interior, unique, rough, True, in_gate)))
        return Fix(c, jnp.asarray(in_gate and unique and interior and rough))

    params = PARAMS._replace(reacquire_after=3)
    prof = profile_init(params)
    seq = [
        fix(False),
        fix(False),
        fix(False, unique=False),
        fix(True, interior=False),  # best on the edge: counts whatever the gate said
        fix(False),
        fix(True),
        fix(False, interior=False, rough=False),  # a flat profile says nothing
        fix(False),
    ]
    reopened, misses = [], []
    for f in seq:
        prof, reopen = monitor(prof, f, params, jnp.asarray(True))
        reopened.append(bool(reopen))
        misses.append(int(prof.misses))
    assert reopened == [False, False, False, True, False, False, False, False]
    assert misses == [1, 2, 2, 0, 1, 0, 0, 1]
    never = PARAMS._replace(reacquire_after=0)
    prof = profile_init(never)
    for f in seq:
        prof, reopen = monitor(prof, f, never, jnp.asarray(True))
        assert not bool(reopen)


def test_fix_noise_includes_the_correlated_map_error():
    # The navigation map = the ground + an exponentially correlated error (5 m, L = 300 m, a
    # fresh draw per batch; the 3.8 km map holds many correlation lengths, so the drawn
    # field has the exp(-r / L) covariance the model assumes). With the map error in the
    # model, R_single = sigma_r^2 A^-1 + A^-1 G^T C G A^-1 must describe the fix errors:
    # e^T R^-1 e has mean 2. The map error dominates the 0.5 m white noise, so the 120 draws
    # are the independent samples: standard error of the mean 2 / sqrt(120) = 0.18, and 4 of
    # them are allowed. (Measured: 2.05 modelled; 22 with the map error left out of R.)
    row, col = track()
    h = truth_heights(ROUGH, row, col)
    off = (3.3, -2.6)
    lat_t, lon_t = geo(ROUGH, row[-1], col[-1])
    c = cell_ne(ROUGH, lat_t, lon_t, h[-1])
    params = PARAMS._replace(map_error=terrain.MapErrorModel(0.0, 5.0, 300.0))
    rng = np.random.default_rng(8)
    nees = []
    for draw in range(120):
        error = terrain.map_error(SHAPE, (CELL_M, CELL_M), 0.0, 5.0, 300.0, seed=draw)
        nav = ROUGH._replace(heights=ROUGH.heights + jnp.asarray(error))
        fx = fix(nav, profiles(nav, row, col, [off] * BATCH, h + rng.normal(0.0, 0.5, (BATCH, N))), params)
        assert fx.accepted.all()
        e = (fx.shift - off) * c
        nees.append(np.einsum("ti,tij,tj->t", e, np.linalg.inv(fx.R_single), e))
    assert abs(np.concatenate(nees).mean() - 2.0) < 0.72


def test_likelihood_spread_is_the_second_moment_of_the_likelihood_beyond_the_lobe():
    """`_likelihood_spread` against NumPy on a random surface with non-candidates (+inf):
    the weights exp(-n_eff (J - J_best) / (2 var)), n_eff = n (1 - rho) / (1 + rho), var J_best
    here (the fix takes its refined residuals' variance), normalised over all candidates, their
    second moment about the best over every cell, its neighbours too; and against theory: a
    surface flat in N over all M rows and sharp in E is the uniform distribution over the rows,
    so its moment in N is sum over i of (i cell_N)^2 / M (the neighbours' (cell_N)^2 2 / M
    among it) and none in E; a unique minimum has none. The sums of two regions (a central
    block, the ring around it: how the fix splits a narrow window from the rest) add up to the
    whole's."""
    from tanjax.tan.tercom import _likelihood_spread, _Moments, _spread_sums

    m, n, rho, cell = 2 * W + 1, 48, 0.3, np.array([30.0, 24.0])
    rng = np.random.default_rng(3)
    J = 4.0 + rng.gamma(1.0, 0.05, (m, m))
    J[rng.random((m, m)) < 0.2] = np.inf
    at = np.unravel_index(np.argmin(J), J.shape)
    best = J[at]
    rows, cols = np.meshgrid(np.arange(m), np.arange(m), indexing="ij")
    w = np.where(np.isfinite(J), np.exp(-(J - best) * n * (1 - rho) / (1 + rho) / (2 * best)), 0.0)
    d = np.stack([(rows - at[0]) * cell[0], (cols - at[1]) * cell[1]])
    expected = np.einsum("mn,imn,jmn->ij", w / w.sum(), d, d)

    def sums(J, best, at):
        return _spread_sums(jnp.asarray(J), best, jnp.asarray(at), n, rho, cell, best)

    def spread(J, best, at):
        return np.asarray(_likelihood_spread(sums(J, best, at)))

    np.testing.assert_allclose(spread(J, best, at), expected, rtol=1e-12)  # the same sums reordered
    u = W // 2  # the central block's first row and column
    inner = sums(J[u:-u, u:-u], best, np.subtract(at, u))
    ring = sums(np.where((np.maximum(abs(rows - W), abs(cols - W)) <= W - u), np.inf, J), best, at)
    both = _Moments(inner.mass + ring.mass, inner.second + ring.second)
    np.testing.assert_allclose(np.asarray(_likelihood_spread(both)), expected, rtol=1e-12)
    assert expected[0, 0] > 1.0  # the random surface spreads its likelihood over metres

    east = np.abs(cols - W).astype(float)
    flat_n = 1.0 + 1e3 * east  # sharp in E: exp(-1e3 n_eff / 2) beside the centre column
    i = np.arange(-W, W + 1)
    got = spread(flat_n, 1.0, (W, W))
    np.testing.assert_allclose(got[0, 0], np.sum((i * cell[0]) ** 2) / m, rtol=1e-12)
    assert abs(got[1, 1]) < 1e-12 and abs(got[0, 1]) < 1e-12
    # a valley flat over the best's neighbours alone: theirs is the whole moment
    valley = np.where(np.abs(rows - W) <= 1, flat_n, flat_n + 1e3)
    np.testing.assert_allclose(spread(valley, 1.0, (W, W))[0, 0], 2 * cell[0] ** 2 / 3, rtol=1e-12)
    sharp = 1.0 + 1e3 * (east + np.abs(rows - W))
    assert np.abs(spread(sharp, 1.0, (W, W))).max() < 1e-12


def test_least_entries_are_top_k_of_the_negated():
    """`_least` (the rivals' selection) is lax.top_k(-x, k) exactly: values and indices, equal
    values in index order, on a random window with ties and +inf (non-minima) cells, on one
    with fewer finite entries than k, and on all +inf; and it is NumPy's stable argsort."""
    from tanjax.tan.tercom import _least

    rng = np.random.default_rng(5)
    x = np.round(rng.random(41 * 41), 2)  # ~100 cells per value: ties everywhere
    x[rng.random(x.size) < 0.7] = np.inf
    few = np.full(41 * 41, np.inf)
    few[[900, 3, 77]] = [2.0, 1.0, 2.0]
    for case in (x, few, np.full(41 * 41, np.inf)):
        values, idx = jax.jit(_least, static_argnums=1)(jnp.asarray(case), 8)
        neg, ref = jax.lax.top_k(-jnp.asarray(case), 8)
        np.testing.assert_array_equal(np.asarray(idx), np.asarray(ref))
        np.testing.assert_array_equal(np.asarray(values), -np.asarray(neg))
        np.testing.assert_array_equal(np.asarray(idx), np.argsort(case, kind="stable")[:8])


def test_likelihood_spread_leaves_a_unique_match_and_the_gate_alone():
    """`likelihood_spread` in the fix, on the rough map (a unique minimum, nothing beyond its
    lobe: the exp(-50) floor of the far cells only): R as without it to round-off, and the
    gate's S = P + the lobe's R exactly. The spread of a shallow basin: the test above."""
    row, col = track()
    h = truth_heights(ROUGH, row, col)
    prof = profiles(ROUGH, row, col, [(3.3, -2.6)] * 4, h)
    base, spread = fix(ROUGH, prof, PARAMS._replace(likelihood_spread=False)), fix(ROUGH, prof)  # on by default
    assert base.accepted.all() and spread.accepted.all()
    np.testing.assert_allclose(spread.R, base.R, rtol=1e-9, atol=1e-9)
    np.testing.assert_array_equal(spread.S, base.S)
    np.testing.assert_array_equal(spread.shift, base.shift)
