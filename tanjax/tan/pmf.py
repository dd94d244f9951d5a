"""Point-mass filter (PMF) for terrain-aided navigation: the horizontal position on a grid.

Bergman, Ljung & Gustafsson (1997, 1999); the grid handling follows the Lagrangian
grid-based filters of Matousek, Dunik et al. One track per call (the engine vmaps); every
size is static (`PmfParams`), so the functions jit and vmap.

State. An n x n grid of candidate positions, rows north and columns east, at the offsets
o = (i - n//2) s (m) from a centre (lat, lon) that moves with the INS (`pmf_predict` takes
the strapdown displacement); p [n, n] is the probability mass of each point (sum 1). Per
point the barometer bias b (the measured terrain height minus the map height) is Gaussian,
N(mu_b, v_b), given the position: it is marginalised analytically (a Rao-Blackwellised
grid), so a constant bias shifts no position. `prior_mean`, `prior_cov` are the grid's own
Gaussian prior without terrain (the filter's covariance at the last hand-over, plus every
blur since), for the information gain of `pmf_fix`.

Prediction (`pmf_predict`): p is convolved with the growth Q of the position error over
the interval (the increase of the 17-state filter's position covariance, clipped to PSD).
The kernel is the discrete Gaussian of Lindeberg, T(k, t) = e^-t I_k(t), whose variance is
exactly t cells^2 however small t is (a sampled continuous Gaussian loses most of a
sub-cell variance), with transfer function exp(t (cos w - 1)). A correlated Q in cells,
[[a, b], [b, c]], is the sum of a north blur a - |b'|, an east blur c - |b'| and a blur
|b'| along the diagonal (1, sign b), b' = sign(b) min(|b|, a, c); the excess |b| - |b'|
(only when |b| > min(a, c)) is added to both axes, so the blur used, Q_used, is
Q + (|b| - |b'|) [[1, -s], [-s, 1]] >= Q: conservative, and `prior_cov` adds Q_used.
Two implementations, chosen by `blur` (measured in benchmarks/pmf_throughput.py):
"direct" (three 1-D passes of 2r+1 taps over shifted slices, the kernel truncated at
r = `kernel_radius` cells and renormalised) and "fft" (a linear convolution through a
zero-padded 2n x 2n real FFT with the exact transfer function). The bias moments travel
with the mass: p mu_b and p (v_b + mu_b^2) are blurred with p (moment matching), and v_b
grows by the bias process noise. Mass blurred off the grid is put back as a uniform floor
and counted in `lost_mass`.

Measurement (`pmf_update`): a terrain sample h (baro height, lag removed, minus the sensor
height, as for TERCOM) against the map at every grid point; with d = h - h_map(x),
S = v_b + sigma^2, sigma^2 = baro noise^2 + the map error's white sigma^2 + sigma_sf^2 var(h_map)
(the barometer's scale factor, which the grid does not estimate: its error sf h follows the
height, and the bias takes up only its mean; var over the map's heights, the ground's own
where the map error is drawn per track: the factor scales the true height) + sigma_a^2
min(1, (2 s / d)^2) (the allowance `map_height_sigma_m` for what the grid does not resolve:
in full where the spacing s is at least half the map's post spacing d on either axis (s / d
the larger of the axes' ratios), for then the grid's central differences span posts and the
cell spread below misses the map's height between them; falling as (2 s / d)^2 on a finer grid)
(+ the height's spread over the point's cell, (dh_N^2 + dh_E^2) / 12 with dh the change
over one spacing, with `cell_variance`: a point stands for its whole cell, and a coarse grid
over steep terrain misses the truth's height by up to |grad h| s / 2):

    p(x) <- p(x) N(d; mu_b, S),  mu_b <- mu_b + v_b / S (d - mu_b),  v_b <- v_b sigma^2 / S,

exact Kalman in b for each x. Grid points off the map get zero mass (the vehicle is on it).

Initialisation (`pmf_init`): N(0, P) sampled at the points of a grid spanning
+-clip(k sigma, floor, cap); what a capped span leaves outside becomes the uniform floor,
and `prior_cov` is the covariance that the grid actually holds.

Regrid (`pmf_regrid`), at the last sample before each hand-over and every
`regrid_interval_samples` before it: the grid is recentred on the posterior mean and spans
+-clip(k sigma, floor, cap) per axis (sigma from the posterior covariance); the spacing is
kept while within a factor `resize_ratio` of that span's (the centre then moves by whole
cells, and the copy is exact); otherwise, per axis, the density is interpolated linearly
when the grid gets finer and the masses are splatted linearly when it gets coarser (a
narrow mode keeps its mass and mean). Mass outside the new grid and a fraction
`reseed_fraction` of the whole are spread uniformly, so a mode that the grid lost (a
false lock) can be found again.

Hand-over (`pmf_fix`): the information that the terrain added, in information form,

    R^-1 = P_post^-1 - P_prior^-1,   z = R (P_post^-1 m_post - P_prior^-1 m_prior),

a N/E position fix that the filter fuses with its own prior without counting that prior
twice. It is handed over only when the posterior is unimodal by the stated test: the total
variation distance between p and its Gaussian approximation N(m_post, P_post + diag(s^2) / 12)
sampled on the grid is at most `unimodal_tv` (two separated modes of masses w, 1 - w are >= about
min(w, 1 - w) away from any one Gaussian), and when R^-1 is positive definite with its
least eigenvalue above 1 / max_fix_sigma_m^2. After a hand-over the caller re-initialises
the grid from the filter's posterior (`pmf_init`, keeping the bias posterior).
"""

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from tanjax import earth, terrain
from tanjax._linalg import eig_min2, inv2

BLURS = ("direct", "fft")
INTERPOLATIONS = ("bilinear", "bicubic")
_REJECTED_VAR_M2 = 1e12  # R of a fix not handed over: even an unmasked update is negligible
_TRAPEZOID_MIN = 64  # points of the periodic trapezoid sum for e^-t I_k(t) (spectral accuracy)
_ROUNDOFF = 1e-12  # a mass deficit below this after a blur is round-off, not mass blurred off the grid
_ROUNDOFF_TAP = 1e-15  # the trapezoid sum of a kernel tap is good to ~1e-17 absolute
_TINY = 1e-300  # guards the division of blurred moments by a mass that underflowed


@dataclass(frozen=True)
class PmfConfig:
    """The `[pmf]` section."""

    grid_points: int = field(
        default=128,
        metadata={
            "min": 8,
            "max": 512,
            "doc": "grid points n per axis; the spacing must resolve the map's posts over the span: without the "
            "odometer the prior sigma reaches ~300 m (+-1.5 km at 5 sigma), where 64 points (47 m, coarser than "
            "the 30 m posts) left 8 of 100 tracks of Table 2's row without a fix (posteriors not unimodal, or "
            "locked km off and gated out), diverged (96 points: 2, E (e/sigma)^2 2.66; 128: none, 0.66 / 0.61; "
            "990 of 1,000; at seeds 11 / 12 98 / 99 of 100: past a prior sigma of ~380 m 128 points space wider "
            "than the posts again)",
        },
    )
    span_sigma_k: float = field(
        default=5.0, metadata={"min": 1.0, "max": 20.0, "doc": "the grid spans +-k sigma of the position covariance"}
    )
    span_floor_m: float = field(
        default=120.0,
        metadata={
            "min": 1.0,
            "max": 1e5,
            "doc": "least half-span (m): a converged filter still searches its neighbourhood",
        },
    )
    span_cap_m: float = field(default=5000.0, metadata={"min": 1.0, "max": 1e6, "doc": "greatest half-span (m)"})
    resize_ratio: float = field(
        default=1.5, metadata={"min": 1.0, "max": 10.0, "doc": "keep the spacing while within this factor"}
    )
    regrid_interval_samples: int = field(
        default=1,
        metadata={
            "min": 1,
            "max": 1024,
            "doc": "regrid at the last sample before each hand-over and every this many samples before it (the "
            "grid is predicted and updated at every sample). Table 2, 100 tracks, every 8: the rows as at every "
            "sample but without the odometer (100 converged, N / E mean 72.8 / 70.9 m against 63.6 / 64.1), at "
            "0.67x the cost; once per 32-sample block: without the odometer 94 converged at mean (e/sigma)^2 "
            "37.7 / 48.8 (benchmarks/README.md)",
        },
    )
    reseed_fraction: float = field(
        default=1e-4, metadata={"min": 0.0, "max": 0.5, "doc": "mass spread uniformly at each regrid"}
    )
    blur: str = field(default="direct", metadata={"choices": BLURS, "doc": "prediction convolution"})
    kernel_radius: int = field(default=4, metadata={"min": 1, "max": 64, "doc": "direct blur half-width, cells"})
    interpolation: str = field(
        default="bicubic",
        metadata={
            "choices": INTERPOLATIONS,
            "doc": "map sampling; bicubic is the surface the engine's truth follows (bilinear differs from it "
            "by up to 1.3 m on the small test map: engine east NEES 2.03 against 1.58, 200 tracks)",
        },
    )
    map_height_sigma_m: float = field(
        default=1.0,
        metadata={
            "min": 0.0,
            "max": 1000.0,
            "doc": "1-sigma of a sample's error that the grid does not resolve, beyond the modelled ones (baro "
            "noise, scale factor, cell spread, the map error model): in full where the grid's spacing s is at "
            "least half the map's posts d, times min(1, (2 s / d)^2) on a finer grid (module doc). Without the "
            "odometer the coarse grids need it: at 0 m (everywhere) 98 of 100 converged there at 0.85 / 3.15 mean "
            "(e/sigma)^2 N / E (two tracks took one fix each ~490 m off on 31 m cells), scaled by (s / d)^2 "
            "(with a 40 m floor) 97 at 1.50 / 10.73 (false fixes on ~20 m cells); in full at every spacing, the "
            "Terrain 2 rows were cautious (0.35-0.39)",
        },
    )
    cell_variance: bool = field(
        default=True,
        metadata={
            "doc": "add each point's height spread over its cell, (dh_N^2 + dh_E^2) / 12 from the grid's own "
            "central differences, to its sample variance (a point stands for its whole cell)"
        },
    )
    bias_sigma_m: float = field(
        default=30.0, metadata={"min": 0.0, "max": 1000.0, "doc": "prior 1-sigma of the baro bias (terrain minus map)"}
    )
    unimodal_tv: float = field(
        default=0.2,
        metadata={"min": 0.0, "max": 1.0, "doc": "hand over only if TV(p, its Gaussian) <= this"},
    )
    max_fix_sigma_m: float = field(
        default=1000.0,
        metadata={"min": 1e-3, "max": 1e5, "doc": "hand over only if every gain direction has sigma < this"},
    )

    def __post_init__(self):
        if self.span_floor_m > self.span_cap_m:
            raise ValueError(f"pmf.span_floor_m = {self.span_floor_m:g}: must not exceed pmf.span_cap_m")
        if self.blur not in BLURS:
            raise ValueError(f"pmf.blur = {self.blur!r}: expected one of {BLURS}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(f"pmf.interpolation = {self.interpolation!r}: expected one of {INTERPOLATIONS}")

    def params(self, baro=None, map_error=terrain.PERFECT_MAP, speed_mps=0.0) -> "PmfParams":
        """Static parameters; `baro` (sensors.BaroParams) gives the white noise, the scale
        factor and the atmospheric Gauss-Markov drift of the bias (none without it). The map error
        (`map_error`): its white part adds to each sample's variance; its correlated part
        is, along the path, a Gauss-Markov process of variance sigma_c^2 and correlation
        length L, which the marginalised bias carries: sigma_c^2 added to the bias
        variance, and its drift 2 sigma_c^2 v / L (m^2/s at the speed v) to the bias's
        random walk."""
        noise = 0.0 if baro is None else baro.noise_sigma
        q = 0.0 if baro is None or baro.atmospheric_tau <= 0 else 2.0 * baro.atmospheric_sigma**2 / baro.atmospheric_tau
        c2 = map_error.correlated_sigma_m**2
        q += 2.0 * c2 * speed_mps / map_error.correlation_m
        return PmfParams(
            n=self.grid_points,
            span_sigma_k=float(self.span_sigma_k),
            span_floor_m=float(self.span_floor_m),
            span_cap_m=float(self.span_cap_m),
            resize_ratio=float(self.resize_ratio),
            reseed_fraction=float(self.reseed_fraction),
            regrid_interval=int(self.regrid_interval_samples),
            blur=self.blur,
            kernel_radius=self.kernel_radius,
            interpolation=self.interpolation,
            meas_var_m2=float(noise**2 + map_error.white_sigma_m**2),
            allowance_var_m2=float(self.map_height_sigma_m**2),
            cell_variance=bool(self.cell_variance),
            scale_var=0.0 if baro is None else float(baro.scale_factor_sigma) ** 2,
            bias_var_m2=float(self.bias_sigma_m**2 + c2),
            bias_q_m2_per_s=float(q),
            unimodal_tv=float(self.unimodal_tv),
            min_gain_info=1.0 / float(self.max_fix_sigma_m) ** 2,
        )


class PmfParams(NamedTuple):
    """Static (hashable) PMF parameters, from `PmfConfig.params()`: meas_var_m2 is the
    variance of one terrain sample about the biased map, allowance_var_m2 the allowance for
    what the grid does not resolve (times min(1, (2 s / d)^2)), scale_var the barometer's scale
    factor variance (-, times the map's height variance at the update), cell_variance whether
    each point's height spread over its cell adds to it, bias_q_m2_per_s the bias's random
    walk rate, min_gain_info the least eigenvalue of R^-1 (m^-2) for a hand-over."""

    n: int
    span_sigma_k: float
    span_floor_m: float
    span_cap_m: float
    resize_ratio: float
    reseed_fraction: float
    regrid_interval: int
    blur: str
    kernel_radius: int
    interpolation: str
    meas_var_m2: float
    allowance_var_m2: float
    cell_variance: bool
    scale_var: float
    bias_var_m2: float
    bias_q_m2_per_s: float
    unimodal_tv: float
    min_gain_info: float


class PmfState(NamedTuple):
    """One track's grid: centre lat, lon (rad); spacing [2] (m, N/E); p [n, n] mass per point
    (rows north); bias_mean, bias_var [n, n] (m, m^2); prior_mean [2] (m, from the centre),
    prior_cov [2, 2] (m^2); lost_mass (mass put back as the uniform floor, cumulative)."""

    lat: jax.Array
    lon: jax.Array
    spacing: jax.Array
    p: jax.Array
    bias_mean: jax.Array
    bias_var: jax.Array
    prior_mean: jax.Array
    prior_cov: jax.Array
    lost_mass: jax.Array


class PmfMoments(NamedTuple):
    """Posterior moments: mean [2] (m, N/E from the centre), cov [2, 2] (m^2), tv (total
    variation distance from N(mean, cov) on the grid: 0 Gaussian, up to 1), bias_mean,
    bias_var (m, m^2, of the baro bias, marginal)."""

    mean: jax.Array
    cov: jax.Array
    tv: jax.Array
    bias_mean: jax.Array
    bias_var: jax.Array


class PmfFix(NamedTuple):
    """The information gain as a N/E position fix: lat, lon (rad), R [2, 2] (m^2); accepted =
    unimodal & gain_pd; tv, gain_eig (least eigenvalue of R^-1, m^-2); mean, cov: the
    posterior (m from the INS position given to `pmf_fix`, m^2)."""

    lat: jax.Array
    lon: jax.Array
    R: jax.Array
    accepted: jax.Array
    unimodal: jax.Array
    gain_pd: jax.Array
    tv: jax.Array
    gain_eig: jax.Array
    mean: jax.Array
    cov: jax.Array


def _offsets(n, spacing):
    """Offsets (m) of the grid points from the centre, north [n] and east [n]."""
    k = jnp.arange(n) - n // 2
    return k * spacing[0], k * spacing[1]


def _to_geodetic(lat, lon, d_n, d_e):
    """(lat, lon) + a north/east offset (m), first order with the radii at lat (on the ground)."""
    r_m, r_n = earth.radii(lat)
    return lat + d_n / r_m, lon + d_e / (r_n * jnp.cos(lat))


def _psd2(Q):
    """Symmetric part of a 2x2 matrix with negative eigenvalues set to zero."""
    Q = 0.5 * (Q + Q.T)
    w, V = jnp.linalg.eigh(Q)
    return (V * jnp.maximum(w, 0.0)) @ V.T


def _quantisation(spacing):
    """diag(s^2) / 12: the covariance of a point mass spread uniformly over its cell; added to
    the inverted covariances, so a posterior on one point stays finite."""
    return jnp.diag(spacing**2) / 12.0


def _half_span(cov, params):
    """Desired half-span per axis (m): clip(k sigma, floor, cap)."""
    sigma = jnp.sqrt(jnp.maximum(jnp.diagonal(cov), 0.0))
    return jnp.clip(params.span_sigma_k * sigma, params.span_floor_m, params.span_cap_m)


def _spacing_for(cov, params):
    return _half_span(cov, params) / max(params.n // 2, 1)


def _blur_split(Q, spacing):
    """Q (m^2) -> (north, east, diagonal variances in cells^2, diagonal sign, Q_used in m^2)."""
    Q = _psd2(Q)
    a, c = Q[0, 0] / spacing[0] ** 2, Q[1, 1] / spacing[1] ** 2
    b = Q[0, 1] / (spacing[0] * spacing[1])
    s = jnp.where(b < 0, -1, 1)
    bd = jnp.minimum(jnp.abs(b), jnp.minimum(a, c))
    excess = jnp.abs(b) - bd
    t_n, t_e = a - bd + excess, c - bd + excess
    scale = jnp.outer(spacing, spacing)
    used = jnp.array([[t_n + bd, s * bd], [s * bd, t_e + bd]]) * scale
    return t_n, t_e, bd, s, used


def _discrete_gaussian(t, r):
    """e^-t I_k(t), k = -r .. r: the discrete Gaussian of variance t (cells^2), by the
    trapezoid rule on its Fourier integral (periodic: exact up to the aliasing T(k + M))."""
    m = max(_TRAPEZOID_MIN, 8 * r)
    theta = 2 * math.pi * jnp.arange(m) / m
    k = jnp.arange(-r, r + 1)
    w = jnp.mean(jnp.exp(t * (jnp.cos(theta) - 1.0))[None, :] * jnp.cos(k[:, None] * theta[None, :]), axis=1)
    return jnp.where(w > _ROUNDOFF_TAP, w, 0.0)  # below the sum's round-off (t = 0: exactly the identity)


def _conv_direct(x, t_n, t_e, t_d, s, r):
    """Three 1-D passes (north, east, diagonal (1, s)) of the truncated discrete Gaussian over
    the channels x [c, n, n], zero outside the grid. Each pass runs as a loop over the
    channels (`lax.map`): fused into one another, XLA's CPU compiler recomputes a pass for
    every tap of the next. The diagonal (1, -1) is the diagonal (1, 1) of the grid mirrored
    east-west (static slices; a traced shift would be a gather)."""
    n = x.shape[-1]
    taps = [_discrete_gaussian(t, r) for t in (t_n, t_e, t_d)]
    taps = [w / jnp.sum(w) for w in taps]  # the truncation at r keeps the mass
    mirror = lambda c: jnp.where(s > 0, c, c[:, ::-1])

    def north(c):
        cp = jnp.pad(c, [(r, r), (0, 0)])
        return sum(taps[0][k] * cp[2 * r - k : 2 * r - k + n] for k in range(2 * r + 1))

    def east(c):
        cp = jnp.pad(c, [(0, 0), (r, r)])
        return sum(taps[1][k] * cp[:, 2 * r - k : 2 * r - k + n] for k in range(2 * r + 1))

    def diagonal(c):
        cp = jnp.pad(mirror(c), [(r, r), (r, r)])
        shifted = lambda k: cp[2 * r - k : 2 * r - k + n, 2 * r - k : 2 * r - k + n]
        return mirror(sum(taps[2][k] * shifted(k) for k in range(2 * r + 1)))

    for one_pass in (north, east, diagonal):
        x = lax.map(one_pass, x)
    return x


def _conv_fft(x, t_n, t_e, t_d, s):
    """Linear convolution with the exact discrete Gaussian through a 2n x 2n real FFT (mass
    wraps round only after travelling n cells)."""
    n = x.shape[-1]
    L = 2 * n
    w_n = 2 * math.pi * jnp.fft.fftfreq(L)[:, None]
    w_e = 2 * math.pi * jnp.fft.rfftfreq(L)[None, :]
    H = jnp.exp(t_n * (jnp.cos(w_n) - 1.0) + t_e * (jnp.cos(w_e) - 1.0) + t_d * (jnp.cos(w_n + s * w_e) - 1.0))
    X = jnp.fft.rfft2(x, s=(L, L))
    return jnp.fft.irfft2(X * H, s=(L, L))[..., :n, :n]


def _blur(x, Q, spacing, params):
    """x [..., n, n] convolved with the position-error growth Q (m^2); returns (x, Q_used)."""
    t_n, t_e, t_d, s, used = _blur_split(Q, spacing)
    if params.blur == "fft":
        return _conv_fft(x, t_n, t_e, t_d, s), used
    return _conv_direct(x, t_n, t_e, t_d, s, params.kernel_radius), used


def _bias_marginal(p, mu, var):
    """Marginal mean and variance of the bias (mixture over the grid; massless points,
    whose moments are not kept up, do not count)."""
    live = p > 0
    m = jnp.sum(jnp.where(live, p * mu, 0.0))
    return m, jnp.sum(jnp.where(live, p * (var + (mu - m) ** 2), 0.0))


def _with_floor(p, mu, var, weight):
    """Mix `weight` of uniform mass into p [n, n] (sum(p) + weight = 1 afterwards), its bias
    the marginal bias of p (so the floor carries no position information)."""
    mass = jnp.sum(p)
    m, v = _bias_marginal(p / jnp.maximum(mass, _TINY), mu, var)
    u = weight / p.size
    p_new = p + u
    live = p_new > 0
    safe = jnp.where(live, p_new, 1.0)
    mu_new = jnp.where(live, (p * mu + u * m) / safe, m)
    second = jnp.where(live, (p * (var + mu * mu) + u * (v + m * m)) / safe, v + m * m)
    return p_new, mu_new, jnp.maximum(second - mu_new * mu_new, 0.0)


def pmf_moments(state: PmfState) -> PmfMoments:
    """Mean, covariance, the total variation distance from a Gaussian, and the bias."""
    o_n, o_e = _offsets(state.p.shape[0], state.spacing)
    p = state.p
    m = jnp.stack([jnp.sum(p.sum(1) * o_n), jnp.sum(p.sum(0) * o_e)])
    d_n, d_e = o_n[:, None] - m[0], o_e[None, :] - m[1]
    cov = jnp.array(
        [
            [jnp.sum(p * d_n * d_n), jnp.sum(p * d_n * d_e)],
            [jnp.sum(p * d_n * d_e), jnp.sum(p * d_e * d_e)],
        ]
    )
    ci = inv2(cov + _quantisation(state.spacing))[0]
    q = ci[0, 0] * d_n * d_n + 2 * ci[0, 1] * d_n * d_e + ci[1, 1] * d_e * d_e
    g = jnp.exp(-0.5 * (q - jnp.min(q)))
    tv = 0.5 * jnp.sum(jnp.abs(p - g / jnp.sum(g)))
    bm, bv = _bias_marginal(p, state.bias_mean, state.bias_var)
    return PmfMoments(m, cov, tv, bm, bv)


def pmf_init(lat, lon, P, params: PmfParams, bias_mean=0.0, bias_var=None) -> PmfState:
    """A grid centred on (lat, lon) holding N(0, P) (P [2, 2], m^2) sampled at its points,
    spanning +-clip(k sigma, floor, cap); the mass beyond a capped span is the uniform floor;
    the bias N(bias_mean, bias_var) everywhere (default the prior of `params`). prior_cov is
    the covariance that the grid holds."""
    n = params.n
    P = 0.5 * (jnp.asarray(P, float) + jnp.asarray(P, float).T)
    spacing = _spacing_for(P, params)
    o_n, o_e = _offsets(n, spacing)
    Pi = inv2(P + jnp.diag(spacing**2) * 1e-6)[0]  # a point-like P still gives a finite inverse
    q = Pi[0, 0] * o_n[:, None] ** 2 + 2 * Pi[0, 1] * o_n[:, None] * o_e[None, :] + Pi[1, 1] * o_e[None, :] ** 2
    g = jnp.exp(-0.5 * q)
    area = spacing[0] * spacing[1] / (2 * math.pi * jnp.sqrt(jnp.linalg.det(P + jnp.diag(spacing**2) * 1e-6)))
    inside = jnp.minimum(jnp.sum(g) * area, 1.0)  # Riemann sum of the density over the grid
    bv = params.bias_var_m2 if bias_var is None else bias_var
    mu = jnp.full((n, n), jnp.asarray(bias_mean, float))
    var = jnp.full((n, n), jnp.asarray(bv, float))
    p, mu, var = _with_floor(g * inside / jnp.sum(g), mu, var, 1.0 - inside)
    state = PmfState(
        jnp.asarray(lat, float),
        jnp.asarray(lon, float),
        spacing,
        p / jnp.sum(p),
        mu,
        var,
        jnp.zeros(2),
        P,
        1.0 - inside,
    )
    mom = pmf_moments(state)
    return state._replace(prior_mean=mom.mean, prior_cov=mom.cov)


def pmf_predict(state: PmfState, dlat, dlon, Q, dt, params: PmfParams) -> PmfState:
    """Move the grid by the INS displacement (dlat, dlon rad) and blur it by the growth Q
    [2, 2] (m^2) of the position error over the interval dt (s); the bias random walk."""
    p, mu, var = state.p, state.bias_mean, state.bias_var
    x, used = _blur(jnp.stack([p, p * mu, p * (var + mu * mu)]), Q, state.spacing, params)
    p_b = jnp.maximum(x[0], 0.0)  # FFT round-off can leave -1e-17
    mu_b = jnp.where(p_b > _TINY, x[1] / jnp.maximum(p_b, _TINY), mu)
    var_b = jnp.where(p_b > _TINY, jnp.maximum(x[2] / jnp.maximum(p_b, _TINY) - mu_b * mu_b, 0.0), var)
    lost = 1.0 - jnp.sum(p_b)
    lost = jnp.where(lost > _ROUNDOFF, lost, 0.0)  # the rest is the normalisation's round-off
    p_b, mu_b, var_b = _with_floor(p_b, mu_b, var_b + params.bias_q_m2_per_s * dt, lost)
    return state._replace(
        lat=state.lat + dlat,
        lon=state.lon + dlon,
        p=p_b / jnp.sum(p_b),
        bias_mean=mu_b,
        bias_var=var_b,
        prior_cov=state.prior_cov + used,
        lost_mass=state.lost_mass + lost,
    )


def grid_heights(state: PmfState, terrain_map: terrain.TerrainMap, params: PmfParams):
    """Map heights at every grid point [n, n] and their on-map flags, a row (one latitude) at
    a time: a loop's output is an array in memory, while the map's gathers fused into their
    consumers' shifted slices (`_cell_variance`) ran 8-10 times slower on XLA's CPU backend
    (benchmarks/README.md)."""
    o_n, o_e = _offsets(params.n, state.spacing)
    lat, lon = _to_geodetic(state.lat, state.lon, o_n, o_e)
    sample = terrain.height_bicubic if params.interpolation == "bicubic" else terrain.height
    return lax.map(lambda row_lat: sample(terrain_map, jnp.broadcast_to(row_lat, lon.shape), lon), lat)


def _cell_variance(h, on_map):
    """The spread of the map height over each point's cell [n, n] (m^2): with dh the height
    change over one spacing (half the central difference of the grid's own heights; zero
    where a neighbour is off the map or beyond the grid), a height linear over the cell has
    variance dh^2 / 12 per axis."""
    z = jnp.pad(jnp.where(on_map, h, 0.0), 1)
    ok = jnp.pad(on_map, 1)

    def half_difference(lo, hi):
        return jnp.where(ok[lo] & ok[hi], 0.5 * (z[hi] - z[lo]), 0.0)

    mid = slice(1, -1)
    d_n = half_difference((slice(None, -2), mid), (slice(2, None), mid))
    d_e = half_difference((mid, slice(None, -2)), (mid, slice(2, None)))
    return (d_n * d_n + d_e * d_e) / 12.0


def _unresolved(spacing, post_spacing):
    """min(1, (2 s / d)^2), s / d the larger of the axes' grid spacing over the map's post
    spacing: the share of the allowance that the grid does not resolve (module doc)."""
    return jnp.minimum(1.0, (2.0 * jnp.max(spacing / jnp.asarray(post_spacing))) ** 2)


def pmf_update(
    state: PmfState, terrain_map: terrain.TerrainMap, h_meas, params: PmfParams, height_var, enabled=True
) -> PmfState:
    """Bayes update with one terrain sample h_meas (m) at the grid's current position, the
    bias marginalised per point; height_var (m^2) the variance of the map's heights, over
    which the scale factor's error spreads. Skipped (state unchanged) when not enabled or
    when no grid point with mass lies on the map."""
    h_map, on_map = grid_heights(state, terrain_map, params)
    d = h_meas - jnp.where(on_map, h_map, 0.0)
    r = params.meas_var_m2 + params.scale_var * height_var  # the scale factor over the heights
    r = r + (_cell_variance(h_map, on_map) if params.cell_variance else 0.0)
    r = r + params.allowance_var_m2 * _unresolved(state.spacing, terrain_map.spacing_m)
    S = state.bias_var + r
    nu = d - state.bias_mean
    logw = jnp.where(on_map & (state.p > 0), jnp.log(state.p) - 0.5 * nu * nu / S - 0.5 * jnp.log(S), -jnp.inf)
    w = jnp.exp(logw - jnp.max(logw))
    total = jnp.sum(w)
    ok = jnp.asarray(enabled, bool) & (total > 0) & jnp.isfinite(total)
    gain = state.bias_var / S
    updated = state._replace(
        p=w / jnp.where(ok, total, 1.0),
        bias_mean=state.bias_mean + gain * nu,
        bias_var=state.bias_var * r / S,
    )
    return jax.tree.map(lambda new, old: jnp.where(ok, new, old), updated, state)


def _hat(u, n):
    """Lower index, weights of it and of the next, each zero when off [0, n-1]."""
    k0 = jnp.floor(u)
    f = u - k0
    k0 = k0.astype(jnp.int32)
    ok0, ok1 = (k0 >= 0) & (k0 <= n - 1), (k0 >= -1) & (k0 <= n - 2)
    return k0, jnp.where(ok0, 1.0 - f, 0.0), jnp.where(ok1, f, 0.0)


def _resample_matrix(n, shift, s_old, s_new):
    """The resampling of masses on points (k - n//2) s_old to points shift + (i - n//2) s_new
    along one axis, as a matrix W [n, n] (new from old): linear interpolation of the density
    when refining, linear splatting of the masses when coarsening (which keeps every narrow
    mode's mass and mean). A dense matrix product: the gathers and scatters of the same
    weights cost twice as much on XLA's CPU backend."""
    c = n // 2
    k = jnp.arange(n) - c
    at = lambda i: jnp.arange(n)[None, :] == jnp.clip(i, 0, n - 1)[:, None]  # one-hot rows
    k0, w0, w1 = _hat((shift + k * s_new) / s_old + c, n)  # new points in old indices
    interp = (w0[:, None] * at(k0) + w1[:, None] * at(k0 + 1)) * (s_new / s_old)
    k0, w0, w1 = _hat((k * s_old - shift) / s_new + c, n)  # old points in new indices
    splat = (w0[:, None] * at(k0) + w1[:, None] * at(k0 + 1)).T
    return jnp.where(s_new > s_old, splat, interp)


def pmf_regrid(state: PmfState, params: PmfParams) -> PmfState:
    """Recentre on the posterior mean and resize to +-clip(k sigma, floor, cap) (see the
    module doc); mass outside the new grid, plus the reseed fraction, spread uniformly."""
    mom = pmf_moments(state)
    want = _spacing_for(mom.cov, params)
    keep = (want <= state.spacing * params.resize_ratio) & (want * params.resize_ratio >= state.spacing)
    spacing = jnp.where(keep, state.spacing, want)
    shift = jnp.where(keep, jnp.round(mom.mean / state.spacing) * state.spacing, mom.mean)
    p, mu, var = state.p, state.bias_mean, state.bias_var
    x = jnp.stack([p, p * mu, p * (var + mu * mu)])
    n = params.n
    x = jnp.einsum("ik,ckj->cij", _resample_matrix(n, shift[0], state.spacing[0], spacing[0]), x)
    x = jnp.einsum("jk,cik->cij", _resample_matrix(n, shift[1], state.spacing[1], spacing[1]), x)
    p_new = jnp.maximum(x[0], 0.0)
    mass = jnp.sum(p_new)
    inside = jnp.minimum(mass, 1.0)
    p_new = p_new * inside / jnp.maximum(mass, _TINY)  # interpolation keeps the mass inside
    mu_new = jnp.where(p_new > _TINY, x[1] / jnp.maximum(x[0], _TINY), mom.bias_mean)
    var_new = jnp.where(p_new > _TINY, jnp.maximum(x[2] / jnp.maximum(x[0], _TINY) - mu_new**2, 0.0), mom.bias_var)
    lost = 1.0 - inside
    eps = params.reseed_fraction
    p_new, mu_new, var_new = _with_floor((1.0 - eps) * p_new, mu_new, var_new, (1.0 - eps) * lost + eps)
    lat, lon = _to_geodetic(state.lat, state.lon, shift[0], shift[1])
    return state._replace(
        lat=lat,
        lon=lon,
        spacing=spacing,
        p=p_new / jnp.sum(p_new),
        bias_mean=mu_new,
        bias_var=var_new,
        prior_mean=state.prior_mean - shift,
        lost_mass=state.lost_mass + lost,
    )


def pmf_fix(state: PmfState, ins_lat, ins_lon, params: PmfParams) -> PmfFix:
    """The terrain's information gain as a position fix of the INS position (ins_lat, ins_lon);
    inert (the INS position, R = 1e12 m^2 I) unless unimodal and positive definite."""
    mom = pmf_moments(state)
    quant = _quantisation(state.spacing)
    info_post, info_prior = inv2(mom.cov + quant)[0], inv2(state.prior_cov + quant)[0]
    gain = info_post - info_prior
    gain = 0.5 * (gain + gain.T)
    lam = eig_min2(gain)
    gain_pd = (lam > params.min_gain_info) & jnp.all(jnp.isfinite(gain))
    unimodal = mom.tv <= params.unimodal_tv
    accepted = unimodal & gain_pd
    R = inv2(jnp.where(gain_pd, gain, jnp.eye(2)))[0]
    z = R @ (info_post @ mom.mean - info_prior @ state.prior_mean)
    lat, lon = _to_geodetic(state.lat, state.lon, z[0], z[1])
    r_m, r_n = earth.radii(ins_lat)
    ins_off = jnp.stack([(ins_lat - state.lat) * r_m, (ins_lon - state.lon) * r_n * jnp.cos(ins_lat)])
    return PmfFix(
        lat=jnp.where(accepted, lat, ins_lat),
        lon=jnp.where(accepted, lon, ins_lon),
        R=jnp.where(accepted, R, _REJECTED_VAR_M2 * jnp.eye(2)),
        accepted=accepted,
        unimodal=unimodal,
        gain_pd=gain_pd,
        tv=mom.tv,
        gain_eig=lam,
        mean=mom.mean - ins_off,
        cov=mom.cov,
    )
