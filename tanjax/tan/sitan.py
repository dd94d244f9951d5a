"""SITAN (Hostetler & Andreas, IEEE TAC 28(3), 1983): Kalman updates of the navigation filter
with every terrain sample, the map linearised stochastically, and a bank of parallel
filters for acquisition. One track per call (the engine vmaps); sizes are static
(`SitanParams`).

Stochastic linearisation (`plane_fit`). Over the filter's horizontal position uncertainty
the map is replaced by its weighted least-squares plane: the map heights at the points
p^ + L u_ij, u_ij on an m x m grid over [-k, k]^2 and L the Cholesky factor of the N/E
position covariance (widened to at least `min_span_m` per axis: a converged filter still
sees the slope of its cells), weighted by the prior density w_ij ∝ exp(-|u_ij|^2 / 2), fit

    h(p) ≈ a + g^T (p - p^),     sigma_fit^2 = sum w r^2 / sum w   (the fit's residual r),

a the mean height and g the mean slope over the uncertainty; sigma_fit^2 is the
linearisation error. Unlike the point gradient, the plane does not chase the slope of a
single cell, and its error is counted: once per span along the track, not once per sample.
Successive samples, a step Delta apart, see the same misfit of one plane until the track has
crossed the plane's span 2 k sqrt(t^T L L^T t) along its direction t, so each sample's R
takes sigma_fit^2 n_c, n_c = max(1, span / |Delta|): the n_c samples of a span carry the
information of one (the effective sample count of correlated errors taken as white).

Tracking (`tracking_measurement`). A land vehicle has zero terrain clearance: the INS height
minus the sensor height, z = h^ - s, is the ground height under it, and the terrain sample
is the scalar measurement

    residual = a - z = g^T dp_NE + dp_D + v,   R = n_c sigma_fit^2 + sigma_interp^2 + sigma_map^2,

H = (g_N, g_E, 1) on the filter's position error (estimate minus truth; dp_D = h - h^), so
the barometer's errors, white noise included, reach it only through the filter's height, as
the filter models them (its height error is a state: the barometer's white noise in R as
well counted it twice, and left the tracking filter's innovations at a third of their
variance on Terrain 2). sigma_interp^2 is the map's own representation error: its bilinear
surface against the bicubic one through the same posts (`terrain.interpolation_var`, per map,
0.006-0.09 m^2 on the Table 2 maps), the surface the simulated ground is. It is applied only
when the plane carries information, g^T P_NE g > min_information R: on flat ground never.

The gain and the covariance take the misfit at two scales. A converged filter's plane is fitted
over the widened span (`min_span_m`), whose misfit overstates the linearisation error at the
filter's own spread; taken in R as it is, it left the filter cautious on the paper's terrains
(mean (e/sigma)^2 0.33-0.48 in N or E), and taken smaller in the gain, tracking chased the noise
(errors 2-10 times larger, overconfident). So the gain keeps R, and the Joseph form, valid for any
gain, gives the covariance with R_true = sigma_map^2 + n_c sigma_fit^2 s + sigma_interp^2,
s = sqrt(tr P_NE / tr P_w) <= 1 the filter's spread against the widened one (`Linearized.R_true`).
The linearisation error of a surface of kinks or curvature falls faster than s (as s^3 or s^4 in
variance); the linear factor is the cautious end, measured: s^2 left the odometer's row at 1.81
/ 2.10 (README).

Acquisition (`bank_*`). M = b^2 reduced-order filters are seeded on a b x b grid over the
+-bank_sigma_k ellipse of the filter's N/E position covariance P, each with the covariance
(bank_sigma_k / (b - 1))^2 P of its share of it. A member's state is its N/E correction of
the INS position and its correction dh of the filter's height, seeded at zero with the
filter's height variance: the height error (the barometer's bias, mostly) is one offset
shared by every sample of the acquisition, and a member that took it as white noise per
sample would look for terrain that is that offset higher or lower (on Terrain 2 with the
low-grade IMU, a 2-3 sigma bias drew every member's NIS to 3-9 and collapsed the bank
onto false positions). Each member runs the tracking update about its own position, with
H = (g_N, g_E, -1) on its (N, E, h) error, and accumulates the log-likelihood of its
innovations, log w += log N(nu; 0, S). The bank collapses when the best member, together with the
members that converged onto its position (within the 99 % gate), holds `collapse_weight` of
the normalised weight; the winner's terrain information is handed to the filter as a N/E fix in
information form, R^-1 = P_post^-1 - P_seed^-1, z = R (P_post^-1 m_post - P_seed^-1 m_seed)
(its seed is its prior: the filter's own prior is not counted twice), of its N/E marginal
(its height correction is not handed over). While members tie, as on terrain that repeats
itself, nothing is handed over.

Lock monitor (`lock_update`). The mean normalised innovation squared nu^2 / S of the last
`lock_window` tracking updates; above `lock_nis_max` the track has lost lock: the filter's
position is then not what its covariance says, so the caller re-opens the search, adding
`reopen_sigma_m`^2 to the filter's N/E position variances and (reopen_sigma_m / T)^2 to its
N/E velocity variances (T the window's span: a false lock that went unseen for T has dragged
the velocity with it), and re-seeds the bank from that.
"""

from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp

from tanjax import earth, terrain
from tanjax._linalg import cholesky2, inv2, positive_definite2, solve3
from tanjax.filter import Linearized


@dataclass(frozen=True)
class SitanConfig:
    """The `[sitan]` section: the stochastic linearisation, the bank and the lock monitor."""

    plane_points: int = field(default=5, metadata={"min": 3, "max": 15, "doc": "plane-fit points per axis"})
    plane_sigma_k: float = field(
        default=2.0, metadata={"min": 0.5, "max": 5.0, "doc": "the plane spans +-k sigma of the position covariance"}
    )
    min_span_m: float = field(
        default=30.0, metadata={"min": 1.0, "max": 1e4, "doc": "least half-span of the plane fit per axis (a map cell)"}
    )
    map_height_sigma_m: float = field(default=0.0, metadata={"min": 0.0, "max": 1000.0, "doc": "map height 1-sigma"})
    min_information: float = field(
        default=0.05, metadata={"min": 0.0, "max": 100.0, "doc": "apply an update when g^T P g >= this x R"}
    )
    bank_side: int = field(default=6, metadata={"min": 2, "max": 16, "doc": "bank of bank_side^2 members"})
    bank_sigma_k: float = field(
        default=3.0, metadata={"min": 0.5, "max": 6.0, "doc": "the bank covers +-k sigma of the position covariance"}
    )
    collapse_weight: float = field(
        default=0.99, metadata={"min": 0.5, "max": 1.0, "doc": "normalised weight at which the bank collapses"}
    )
    lock_window: int = field(default=20, metadata={"min": 2, "max": 1000, "doc": "tracking updates in the NIS window"})
    lock_nis_max: float = field(
        default=3.0, metadata={"min": 1.0, "max": 100.0, "doc": "mean NIS above which the lock is lost"}
    )
    reopen_sigma_m: float = field(
        default=100.0,
        metadata={"min": 0.0, "max": 1e5, "doc": "after a lost lock, added to the position sigma before re-seeding"},
    )

    def params(self, map_error=terrain.PERFECT_MAP) -> "SitanParams":
        """Static parameters: each sample's R holds this section's map_height_sigma_m and the
        configured map error's variance at a point (white and correlated: taken as white,
        which over samples closer than its correlation length is optimistic). Not the
        barometer's white noise: the sample is the filter's height, whose error is its state."""
        return SitanParams(
            plane_points=int(self.plane_points),
            plane_sigma_k=float(self.plane_sigma_k),
            min_span_m=float(self.min_span_m),
            measurement_var=float(self.map_height_sigma_m**2 + map_error.variance_m2),
            min_information=float(self.min_information),
            bank_side=int(self.bank_side),
            bank_sigma_k=float(self.bank_sigma_k),
            collapse_weight=float(self.collapse_weight),
            lock_window=int(self.lock_window),
            lock_nis_max=float(self.lock_nis_max),
            reopen_sigma_m=float(self.reopen_sigma_m),
        )


class SitanParams(NamedTuple):
    """Static SI parameters (hashable: they select the compiled program)."""

    plane_points: int
    plane_sigma_k: float
    min_span_m: float
    measurement_var: float  # map height^2 + map error (m^2)
    min_information: float
    bank_side: int
    bank_sigma_k: float
    collapse_weight: float
    lock_window: int
    lock_nis_max: float
    reopen_sigma_m: float


class Plane(NamedTuple):
    """The map's least-squares plane over a position uncertainty."""

    height: jax.Array  # a (m), at the centre of the fit
    slope: jax.Array  # g [2] = (dh/dN, dh/dE) (m/m)
    residual_var: jax.Array  # n_c sigma_fit^2 + sigma_interp^2 (m^2)
    local_var: jax.Array  # n_c sigma_fit^2 sqrt(tr P / tr P_w) + sigma_interp^2 (m^2): at the filter's own spread


class Bank(NamedTuple):
    """M reduced-order filters of the N/E position and the filter's height error: member i
    believes the true position is the INS position moved by `correction[i, :2]` (m, N/E) and
    the true height the filter's height plus `correction[i, 2]` (m), with covariance `P[i]`."""

    correction: jax.Array  # [M, 3]
    P: jax.Array  # [M, 3, 3]
    seed_correction: jax.Array  # [M, 3] each member's prior (its seed)
    seed_P: jax.Array  # [M, 3, 3]
    log_weight: jax.Array  # [M] accumulated innovation log-likelihood


class LockMonitor(NamedTuple):
    """The normalised innovations squared of the last `lock_window` tracking updates."""

    nis: jax.Array  # [W] ring buffer
    count: jax.Array  # () updates seen (int)


def _widened_cholesky(P_ne, min_span_m, k):
    """Cholesky factor of the N/E covariance, each axis widened so that k sigma >= min_span_m."""
    floor = (min_span_m / k) ** 2
    return cholesky2(P_ne + jnp.diag(jnp.maximum(floor - jnp.diag(P_ne), 0.0)))


def samples_per_span(L, step, k):
    """n_c = max(1, 2 k sqrt(t^T L L^T t) / |step|): the samples, `step` (m, N/E) apart, that
    share one plane fit's misfit (its span along the track direction t; L its Cholesky factor)."""
    length = jnp.maximum(jnp.linalg.norm(step), 1e-3)  # a standing vehicle: every sample the same
    span = 2 * k * jnp.linalg.norm(L.T @ (step / length))
    return jnp.maximum(1.0, span / length)


def plane_fit(terrain_map: terrain.TerrainMap, lat, lon, P_ne, params: SitanParams, step=None, interp_var=0.0) -> Plane:
    """The weighted least-squares plane of the map over N(position, P_ne) (see the module doc);
    with `step`, the N/E displacement between samples (m), its misfit is counted once per span
    (`samples_per_span`); interp_var (m^2) is added to it: the map's bilinear surface against
    the ground's (`terrain.interpolation_var`)."""
    m, k = params.plane_points, params.plane_sigma_k
    u = jnp.linspace(-k, k, m)
    U = jnp.stack(jnp.meshgrid(u, u, indexing="ij"), axis=-1).reshape(-1, 2)  # [m^2, 2]
    L = _widened_cholesky(P_ne, params.min_span_m, k)
    d = U @ L.T  # N/E offsets (m)
    lat_p, lon_p, _ = earth.ned_offset_to_geodetic(lat, lon, 0.0, jnp.concatenate([d, jnp.zeros((m * m, 1))], 1))
    h, _ = terrain.height(terrain_map, lat_p, lon_p)
    w = jnp.exp(-0.5 * jnp.sum(U**2, axis=1))
    w = w / jnp.sum(w)
    A = jnp.concatenate([jnp.ones((m * m, 1)), d], axis=1)  # h - h0 ≈ (a - h0) + g^T d
    Aw = A * w[:, None]
    h0 = jnp.mean(h)  # centred: level ground gives a slope of exactly zero
    coef = solve3(A.T @ Aw, Aw.T @ (h - h0))
    r = h - h0 - A @ coef
    n_c = 1.0 if step is None else samples_per_span(L, step, k)
    misfit = n_c * jnp.sum(w * r**2)
    spread = jnp.sqrt(jnp.minimum(1.0, jnp.trace(P_ne) / jnp.sum(L**2)))  # sigma / widened sigma
    return Plane(
        height=h0 + coef[0],
        slope=coef[1:],
        residual_var=misfit + interp_var,
        local_var=spread * misfit + interp_var,
    )


def tracking_measurement(plane: Plane, z, n_states, params: SitanParams) -> Linearized:
    """The terrain sample z = h^ - s (m) as the filter's scalar measurement about the plane:
    the gain with the widened plane's misfit in R, the covariance with the misfit at the
    filter's own spread (R_true; the module doc)."""
    H = jnp.zeros((1, n_states)).at[0, :2].set(plane.slope).at[0, 2].set(1.0)
    R = jnp.reshape(params.measurement_var + plane.residual_var, (1,))
    R_true = jnp.reshape(params.measurement_var + plane.local_var, (1,))
    residual = jnp.reshape(plane.height - z, (1,))
    return Linearized(residual=residual, H=H, R=R, valid=jnp.ones(1, bool), R_true=R_true)


def informative(plane: Plane, P_ne, params: SitanParams):
    """Whether the plane carries information: g^T P g > min_information R (on level ground
    never, even where R is zero: a perfect map's plane)."""
    R = params.measurement_var + plane.residual_var
    return plane.slope @ P_ne @ plane.slope > params.min_information * R


# --- the bank ------------------------------------------------------------------------


def bank_init(P_ne, height_var, params: SitanParams) -> Bank:
    """Members on a b x b grid over the +-bank_sigma_k ellipse of P_ne, each with its share
    (bank_sigma_k / (b - 1))^2 P_ne of the N/E covariance and the filter's height variance
    height_var (m^2) for its height correction, zero; equal weights."""
    b, k = params.bank_side, params.bank_sigma_k
    u = jnp.linspace(-k, k, b)
    U = jnp.stack(jnp.meshgrid(u, u, indexing="ij"), axis=-1).reshape(-1, 2)
    correction = jnp.concatenate([U @ cholesky2(P_ne).T, jnp.zeros((b * b, 1))], axis=1)
    P = jnp.zeros((3, 3)).at[:2, :2].set((k / (b - 1)) ** 2 * P_ne).at[2, 2].set(height_var)
    P = jnp.broadcast_to(P, (b * b, 3, 3))
    return Bank(correction, P, correction, P, jnp.zeros(b * b))


def bank_shift(bank: Bank, d_ne) -> Bank:
    """The INS moved by d_ne (m, N/E: another aid's correction of it): every member's and
    every seed's correction moves by -d_ne, so the members' absolute positions, and the
    hand-over's information gain, stay where they were."""
    move = lambda c: c.at[:, :2].add(-d_ne)  # noqa: E731
    return bank._replace(correction=move(bank.correction), seed_correction=move(bank.seed_correction))


def bank_predict(bank: Bank, Q_ne) -> Bank:
    """The growth Q_ne of the N/E position error over an interval, for every member (the seeds
    grow with them, so the hand-over's information gain stays that of the terrain). The height
    correction does not grow: it follows the filter's height, whose error is a slow bias."""
    Q = jnp.zeros((3, 3)).at[:2, :2].set(Q_ne)
    return bank._replace(P=bank.P + Q, seed_P=bank.seed_P + Q)


def _member_update(correction, P, terrain_map, lat, lon, z, step, interp_var, params):
    """One member's tracking update about its own position and height: (correction, P,
    log-likelihood). nu = a - (z + dh) = g^T e_NE - e_h, H = (g_N, g_E, -1) on its error e."""
    d = jnp.concatenate([correction[:2], jnp.zeros(1)])
    lat_i, lon_i, _ = earth.ned_offset_to_geodetic(lat, lon, 0.0, d)
    plane = plane_fit(terrain_map, lat_i, lon_i, P[:2, :2], params, step, interp_var)
    H = jnp.concatenate([plane.slope, -jnp.ones(1)])
    S = H @ P @ H + params.measurement_var + plane.residual_var
    nu = plane.height - z - correction[2]
    K = P @ H / S
    correction = correction - K * nu  # closed loop: remove the estimated error
    P = P - jnp.outer(K, H @ P)
    return correction, 0.5 * (P + P.T), -0.5 * (nu**2 / S + jnp.log(2 * jnp.pi * S))


def bank_update(
    bank: Bank, terrain_map: terrain.TerrainMap, lat, lon, z, step, interp_var, params: SitanParams, enabled=True
) -> Bank:
    """Every member's tracking update with the terrain sample z (the filter's height minus the
    sensor height, m) at the INS position (lat, lon); step (the N/E displacement since the
    last sample, m) and interp_var (m^2) as in `plane_fit`."""
    correction, P, loglik = jax.vmap(_member_update, (0, 0, None, None, None, None, None, None, None))(
        bank.correction, bank.P, terrain_map, lat, lon, z, step, interp_var, params
    )
    new = bank._replace(correction=correction, P=P, log_weight=bank.log_weight + loglik)
    return jax.tree.map(lambda a, b: jnp.where(enabled, a, b), new, bank)


def bank_weights(bank: Bank):
    """The members' normalised weights [M]."""
    return jax.nn.softmax(bank.log_weight)


class BankFix(NamedTuple):
    """The collapse of a bank: the winner's terrain information as a N/E fix of the INS."""

    collapsed: jax.Array  # () bool: one member's weight reached collapse_weight
    best: jax.Array  # () int: the winner
    correction: jax.Array  # [2] the fix: INS position + correction (m, N/E)
    R: jax.Array  # [2, 2]


_AGREE_CHI2 = 9.21  # chi2 with 2 degrees of freedom, 99 %: two members estimate one position


def bank_fix(bank: Bank, params: SitanParams) -> BankFix:
    """The collapse test and the winner's information gain (see the module doc). Members that
    converged onto the winner's position (their corrections within the 99 % gate of the sum
    of their covariances) count with it: the test is on that group's weight."""
    w = bank_weights(bank)
    best = jnp.argmax(w)
    c, P = bank.correction[:, :2], bank.P[:, :2, :2]  # the N/E marginals
    c0, P0 = bank.seed_correction[best, :2], bank.seed_P[best, :2, :2]
    d = c - c[best]
    gate = jnp.einsum("mi,mij,mj->m", d, inv2(P + P[best])[0], d)
    group = jnp.sum(jnp.where(gate <= _AGREE_CHI2, w, 0.0))
    inv_post, inv_seed = inv2(P[best])[0], inv2(P0)[0]
    info = inv_post - inv_seed
    R = inv2(info)[0]
    z = R @ (inv_post @ c[best] - inv_seed @ c0)
    positive = positive_definite2(info)
    return BankFix(collapsed=(group >= params.collapse_weight) & positive, best=best, correction=z, R=R)


# --- the lock monitor ------------------------------------------------------------------


def lock_init(params: SitanParams) -> LockMonitor:
    return LockMonitor(nis=jnp.zeros(params.lock_window), count=jnp.zeros((), jnp.int32))


def lock_update(monitor: LockMonitor, nis, applied) -> LockMonitor:
    """Record the NIS of a tracking update that was applied."""
    slot = monitor.count % monitor.nis.shape[0]
    new = LockMonitor(nis=monitor.nis.at[slot].set(nis), count=monitor.count + 1)
    return jax.tree.map(lambda a, b: jnp.where(applied, a, b), new, monitor)


def lock_lost(monitor: LockMonitor, params: SitanParams):
    """A full window whose mean NIS exceeds lock_nis_max: the tracking filter has lost lock."""
    return (monitor.count >= params.lock_window) & (jnp.mean(monitor.nis) > params.lock_nis_max)
