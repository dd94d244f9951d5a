"""TERCOM for land vehicles: zero-clearance terrain profiles correlated with the map.

A land vehicle is on the ground, so the radar-altimeter clearance of airborne TERCOM is
trivially zero and barometric altitude minus the sensor height measures the terrain
height under the vehicle (paper, section 5). For the correct whole-cell shift (i, j) of
the INS-indicated track,

    h_map(lat_k + i dlat, lon_k + j dlon) = h_meas_k,   k = 1 .. N,

and TERCOM scores every shift of a search window with a metric of d_k = h_meas_k - h_map_k:

    mad = mean |d_k|,   msd = mean d_k^2,   *_demeaned: d_k - mean(d) in place of d_k
    (the demeaned forms are blind to a constant barometer bias; the plain ones need a
    calibrated barometer: they turn a bias into a shift along the terrain gradient).

One track per call (the engine vmaps). Pipeline of `tercom_fix`:

1. Window gather. A whole-cell shift keeps a point's bilinear fractions, so each point's
   [2W+2, 2W+2] map patch is sliced once (`terrain.windows`: the map zero-padded once,
   a per-track map error added) and combined with its four fixed weights into the
   [2W+1, 2W+1] shifted heights, accumulated over the points by a scan. A cell is a candidate when the whole shifted
   profile lies on the map and, with `window_from_sigma`, when its N/E offset v lies in
   the k-sigma ellipse v^T P^-1 v <= k^2 of the filter's position covariance P or within
   min_window_cells of the INS position (a converged filter still searches its neighbours).
   Where that region lies within narrow_window_cells, a cell to spare, for every track the
   engine runs together (`narrow`), only that window is correlated (`_search`: the same fix
   bit for bit, at a fraction of the cost).
1b. Drift search (`drift_search_cells` D > 0, given the filter's velocity covariance): a
   profile laid while the INS velocity was off by dv is sheared, point k by Delta_k dt dv;
   beyond a few cells the whole-cell match of the profile as laid is lost, and a false one
   wins (Table 2 without the odometer, 100 tracks: the 35 accepted fixes more than 90 m off
   were laid with 4.5-16 cells of shear, median 8.3, on the worse axis). The profile is cut
   into `drift_segments` segments of L points, segment j (0 the newest) placed at s + j q
   for every hypothesis q in [-D, D]^2 (cells per segment) whose offset lies in the
   window_sigma_k ellipse of (L dt)^2 P_vv (`_drift_hypotheses`); each segment's sums of d
   and d^2 over its own window W + j D are added per hypothesis (`drift_surface`: msd
   metrics only) and each shift keeps its best hypothesis.
2. Acceptance. best = the least metric; second = the least *local minimum* (<= its eight
   neighbours) outside the Chebyshev exclusion neighbourhood of the best, so the main lobe
   is never its own competitor; unique: (best + e) / (second + e) < uniqueness_ratio, with
   e = 1 mm (mad) or 1 mm^2 (msd), so two perfect matches tie at 1 and no competitor
   gives 0; and unambiguous: the 8 least local minima beyond that neighbourhood (the
   rivals) hold at most `ambiguity_mass` of the likelihood they share with the best, each
   laid with its drift hypothesis and weighed by its residuals' AR(1)-whitened energy
   under step 4's lag-1 correlation (`_ambiguity`; Table 2 without the odometer, 100
   tracks: mean (e/sigma)^2 N 11.35 without the test, a false fix in one track, 0.76 with).
   Also: the profile is full; the INS-indicated profile is on the map; the best is not on
   the edge of the searched region (its 3x3 are candidates: the minimum is
   bracketed); roughness sigma_T (sample std of h_meas) >= min_roughness_m.
3. Sub-cell refinement: Gauss-Newton on the continuous least-squares criterion of the
   map's bicubic surface, the one the simulated ground is (`refine_surface`; or of the
   bilinear map the search scores), demeaned when the metric is, from the best whole-cell
   shift s0 (and the drift d0 = -q / L of its hypothesis, s0 moved to match the segments'
   centres), over the shift s and, with `fit_drift`, the profile's drift d (point k,
   Delta_k samples before the last, sits at x_k + s - Delta_k d: the INS velocity error
   over the profile, which was laid at INS positions whose error changed along it),

       r_k = h_meas_k - h_map(x_k + s - Delta_k d),  g_k = grad h_map(...)  (m/m, N/E),
       G = [g_k],  D = [-Delta_k g_k],   (s, d) <- the least squares of r + D d on (G, D)
       with the prior d ~ N(0, dt^2 P_vv) of the filter's velocity error (weighted by
       sigma_r^2), |s - s0| <= 4 cells (8 from a drift hypothesis q != 0), |d - d0| (N - 1)
       <= 3 cells per axis, 8 steps,

   (r, G, D centred when demeaned). Along a weakly determined direction (Terrain 1's N,
   across the belt crest the profile runs on) the criterion is a long valley; the whole-cell
   search with drift hypotheses can start 3.5 cells along it from the minimum, and a reach
   of 1 (2) cells with 3 steps stopped Gauss-Newton ~1.5 cells short, a fix whose curvature R
   said a few metres (idealised Terrain 1 profiles: N error std 19.7 m against R's 1.5 m
   median with 1 cm noise; 1.0 m now). A parabola through the 3-point metric is biased on a
   bilinear map: the metric is a different quadratic on each side of an exact match, so
   the vertex moves off it; Gauss-Newton has zero residual there and stays.
4. Fix noise, with K [2, N] the shift's gain on the residuals (the drift eliminated by its
   Schur complement, `_normal`; K = (G^T G)^-1 G^T for the shift alone):

       R = sigma_r^2 K A K^T + [quantisation diag(dN^2, dE^2)/12 if not subcell]
           + fix_sigma_floor_m^2 I + C_J,   sigma_r^2 = sum r^2 / (N - 2 - 2 fit_drift - demeaned)

   at the final estimate, A_kl = rho^|k-l| with rho the residuals' lag-1 correlation
   (`residual_correlation`, clipped to [0, 0.95]; A = I without): a misregistered profile
   (what the drift fit leaves: curvature of the INS error, heading) leaves smooth
   residuals, whose sum over the profile the white form understates; C_J
   (`likelihood_spread`, msd metrics) the second moment about the best of the profile's
   likelihood over every searched whole-cell shift but the best's own,
   exp(-n_eff (J - J_best) / (2 sigma_r^2)), n_eff = N (1 - rho) / (1 + rho), sigma_r^2 the
   refined fix's residual variance (`_likelihood_spread`): ~0 for a unique minimum (its
   neighbours' J exceeds J_best by their misregistration, far more than sigma_r^2), the
   basin's width for a shallow one wider than the lobe, whose curvature at the sub-cell
   minimum alone says metres (the neighbours count: a valley flatter than its curvature, as
   along Terrain 1's ridges, holds its likelihood there); the gate (step 5) takes R
   without it, the main lobe's: a little likelihood far off would open it to any fix
   (on by default: its measured effect is in the option's doc); dN, dE = the cell
   size in metres at the last point; with a
   correlated map error (`map_error`, the terrain config's) plus its effect through the
   gradients, K C K^T (`_map_error_covariance`); R_single is this
   one fix's noise, and R = R_single x profile_length / fix_interval_samples with
   `overlap_inflation`, so fixes that share samples count them once. A singular
   curvature rejects the fix: the least eigenvalue of the shift's information (centred,
   the drift marginalised) must exceed 1e-6 sum |g|^2 (uncentred), so flat ground, a
   plane (the centred gradients of a plane are rounding) and one-dimensional ridges give
   no fix.
4b. The misregistration left in the shift: a velocity error dv and an acceleration error a
   put point k at dp_N - tau_k dv + tau_k^2 a / 2 (tau_k = Delta_k dt), so the shift
   measures dp_N - L dv + L2 a, L = dt K (Delta g), L2 = dt^2 K (Delta^2 g) / 2 (g
   uncentred: the information-weighted moments of the profile's age); the fix carries
   H_vel = -L and H_acc = L2 (the engine maps a onto the tilt and accelerometer-bias
   states, `filter.horizontal_acceleration_jacobian`), and the gate uses the covariance of
   dp_N - L dv. The drift fit absorbs dv (without its prior K (Delta g) = 0 exactly).
4c. The barometer's scale-factor error ds (estimate minus truth) leaves -ds A_k in the
   samples (A_k the altitude, centred when the metric is demeaned), so the shift measures
   dp_N + k ds, k = K A: the fix carries H_scale = k (the engine puts it on the filter's
   scale-factor state, or its sigma into R in the 17-state form) and the gate adds
   scale_var k k^T. On Terrain 1 the filter's scale-factor sigma is ~0.1-0.15 % by the
   fixes, |k| ~ 1 km per unit scale across the ridges: a 1-1.5 m term.
5. Chi-square gate, done here: nu = fix - INS (N/E m), S = P + R (without C_J), accepted only if
   nu^T S^-1 nu <= chi2_2(chi2_gate_prob) = -2 ln(1 - p). nu and S are returned so the
   filter may gate again with its own covariance.

A rejected fix is inert: lat, lon = the INS last point (zero innovation), R = 1e12 m^2 I,
h = the last measured height, all finite: the filter masks its update with `accepted`
(`height_accepted` for the height), and even an unmasked update would be negligible.
The optional height fix is the map's height moments at the fix position over the fix's own
error R (`terrain.height_moments`: mean h, regression slope g, plane-fit residual var_w), with
var_h = g^T R g + var_w + var_i (+ the map error's variance), var_i the
bilinear map against the bicubic ground (`interp_var`, the engine's `terrain.interpolation_var`),
and cov(N/E, D) = -R g in `R_ned` (D = -h); the map gives the terrain height: the engine adds the
sensor height above the ground.
"""

import functools
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from tanjax import earth, terrain
from tanjax._linalg import eig_min2, inv2, normalised2

METRICS = ("mad", "msd", "mad_demeaned", "msd_demeaned")
SURFACES = ("bilinear", "bicubic")
# Gauss-Newton's steps and trust region (step 3): across Terrain 1's belt crest (N information
# from a 5 % texture alone) the criterion is a long valley, and the best's drift hypothesis can
# start 3.5 cells along it from the minimum; 8 steps from there (3 left the fix ~1.5 cells off
# on idealised profiles), and a reach that never binds there (4 cells: Terrain 1 low's Table 2
# rows, 3 seeds, are the same with 8 or none)
_GAUSS_NEWTON_STEPS = 8
_REFINE_REACH_CELLS = 4.0
_METRIC_RESOLUTION_M = 1e-3  # metric differences below 1 mm are rounding: two exact matches tie
_REJECTED_VAR_M2 = 1e12  # R of a rejected fix: even an unmasked update would be negligible
_MIN_CURVATURE = 1e-6  # least eigenvalue of sum g g^T against sum |g|^2: a plane's is rounding
_MAX_SHEAR_CELLS = 3.0  # fit_drift: the drift moves the oldest point by at most this (cells per axis)
_RIVALS = 8  # the local minima beyond the best's neighbourhood whose likelihood the ambiguity weighs
_MAX_RHO = 0.95  # the residuals' lag-1 correlation is clipped to [0, this] (rho^|k-l| stays well conditioned)
_UNROLL = 8  # scan unroll of the window correlation (measured best of 1, 4, 8, 16 on CPU)


@dataclass(frozen=True)
class TercomConfig:
    """The `[tercom]` section."""

    profile_length: int = field(default=64, metadata={"min": 4, "max": 1024, "doc": "profile samples N"})
    sample_spacing_cells: float = field(
        default=1.0,
        metadata={"min": 0.1, "max": 10.0, "doc": "along-track distance between profile samples, in map cells"},
    )
    fix_interval_samples: int = field(
        default=64,
        metadata={
            "min": 1,
            "max": 1024,
            "doc": "samples pushed between fix attempts; the overlap "
            "of successive profiles is profile_length - fix_interval_samples",
        },
    )
    window_cells: int = field(
        default=20, metadata={"min": 2, "max": 200, "doc": "search window half-width (static cap), cells"}
    )
    window_from_sigma: bool = field(
        default=True, metadata={"doc": "search only the window_sigma_k ellipse of the filter covariance"}
    )
    window_sigma_k: float = field(default=3.0, metadata={"min": 0.5, "max": 10.0, "doc": "search ellipse size, sigmas"})
    min_window_cells: int = field(
        default=4,
        metadata={
            "min": 1,
            "max": 200,
            "doc": "the search always covers +-this many cells about the INS "
            "position, however small the filter's sigma (map and baro errors move the "
            "minimum by a cell or two, and the best must be bracketed)",
        },
    )
    narrow_window_cells: int = field(
        default=8,
        metadata={
            "min": 0,
            "max": 200,
            "doc": "correlate over +-this many cells instead of window_cells where the search region "
            "(the window_sigma_k ellipse and min_window_cells) lies within it, a cell to spare, for "
            "every track the engine runs together; the cells beyond are no candidates, so the fix is "
            "the same bit for bit, at a fraction of the cost of a converged filter's fix "
            "(0, min_window_cells or fewer, or window_cells or more: always the whole window)",
        },
    )
    metric: str = field(default="msd_demeaned", metadata={"choices": METRICS, "doc": "correlation metric"})
    uniqueness_ratio: float = field(
        default=0.8, metadata={"min": 0.0, "max": 1.0, "doc": "accept if best / second-best local minimum < this"}
    )
    exclusion_cells: int = field(
        default=2, metadata={"min": 1, "max": 200, "doc": "Chebyshev radius around the best with no competitor"}
    )
    ambiguity_mass: float = field(
        default=0.05,
        metadata={
            "min": 0.0,
            "max": 1.0,
            "doc": "accept if the 8 least local minima beyond the best's exclusion neighbourhood hold at most "
            "this fraction of the likelihood they share with the best, under the residuals' AR(1) correlation "
            "(1: no test; see _ambiguity)",
        },
    )
    min_roughness_m: float = field(
        default=5.0, metadata={"min": 0.0, "max": 1e3, "doc": "minimum std of the measured profile (sigma_T)"}
    )
    subcell: bool = field(default=True, metadata={"doc": "Gauss-Newton sub-cell refinement"})
    fix_sigma_floor_m: float = field(
        default=1.5,
        metadata={
            "min": 0.0,
            "max": 1e4,
            "doc": "1-sigma added in quadrature to the fix noise, N and E: the fix error the "
            "curvature form does not explain (measured with experiments/consistency.py, 100 "
            "tracks, the drift fitted: at 1 / 1.5 / 2 m the accepted fixes' mean NIS is 4.4 / "
            "2.9 / 2.0 with the odometer, and the filter's (e/sigma)^2 N/E is 0.91/1.09, "
            "0.79/0.99, 0.71/0.90 there and 0.87/0.67, 0.81/0.57, 0.77/0.50 on Terrain 2 with "
            "the high-grade IMU)",
        },
    )
    fit_drift: bool = field(
        default=True,
        metadata={
            "doc": "refine the shift jointly with a drift of the profile (the INS velocity "
            "error over it: positions p_k + s - Delta_k d) and take R from the marginal of s; "
            "off: the shift alone, the drift carried as the fix's velocity sensitivity H_vel"
        },
    )
    drift_search_cells: int = field(
        default=1,
        metadata={
            "min": 0,
            "max": 20,
            "doc": "search the profile's drift too: the older segments shifted by j q cells (segment j, "
            "|q| <= this per axis), within the window_sigma_k ellipse of the filter's velocity covariance; "
            "0: the profile as laid (a drift beyond the Gauss-Newton cap of 3 cells then misplaces the match); "
            "msd metrics only (the mad metrics search the profile as laid)",
        },
    )
    drift_segments: int = field(
        default=4,
        metadata={
            "min": 2,
            "max": 64,
            "doc": "segments of the drift search, ceil(profile_length / this) samples each (the oldest shorter)",
        },
    )
    residual_correlation: bool = field(
        default=True,
        metadata={
            "doc": "R from the residuals' lag-1 correlation rho along the profile (AR(1): sigma_r^2 K A K^T, "
            "A_kl = rho^|k-l|), not white (sigma_r^2 K K^T): a misregistered profile leaves smooth residuals"
        },
    )
    likelihood_spread: bool = field(
        default=True,
        metadata={
            "doc": "R adds the second moment of the profile's likelihood over every whole-cell shift but the "
            "best's (msd metrics; the gate keeps the lobe's R): a shallow basin whose curvature says metres but "
            "whose likelihood spans hundreds. Table 2 at 1,000 tracks (the README): Terrain 1 low IMU 844 "
            "converged at (e/sigma)^2 N 4.12 (off: 800 at 6.47), Terrain 1 high 1.25 (1.40), without the "
            "odometer 2.01 / 3.42 (2.42 / 3.33), the other rows the same within their noise. Counted beyond "
            "the exclusion neighbourhood only, with J_best as the variance (the release before), Terrain 1 "
            "low / high at 100 tracks (seeds 3 / 11) had N 2.23 / 1.34 (1.93 / 1.21); over every cell but the "
            "best's and the refined fix's residual variance 1.57 / 0.93 (1.61 / 0.85), the other rows within "
            "0.06; the neighbours beyond the best's 8 alone: 2.29 / 1.24 (2.11 / 1.09)"
        },
    )
    refine_surface: str = field(
        default="bicubic",
        metadata={
            "choices": SURFACES,
            "doc": "the map surface of the sub-cell refinement and the rivals' residuals (the whole-cell search "
            "is bilinear): bicubic is the Catmull-Rom surface the simulated ground is, so on a perfect map the "
            "refined fix has no representation error. The accepted fixes' mean error N / E (400 tracks, "
            "standard errors over the tracks; the sweep's maps, no odometer): on the roughest (sigma_T 100 m, "
            "navigation grade, ~4,390 fixes) +0.02 +- 0.02 / -0.01 +- 0.02 m bicubic, -0.26 +- 0.02 / "
            "-0.04 +- 0.02 m bilinear; on the smoothest that gives fixes (sigma_T 10 m, ~1,200) -0.31 +- 0.27 / "
            "-0.02 +- 0.24 m bicubic, -0.65 +- 0.28 / +0.01 +- 0.26 m bilinear. Terrain 1 with the low-grade "
            "IMU (100 tracks, seeds 3 / 11 / 12), mean (e/sigma)^2 N: 1.34 / 1.74 / 1.55 bicubic, 1.31 / "
            "1.06 / 1.13 bilinear (the residuals' representation error widens R a little)",
        },
    )
    overlap_inflation: bool = field(
        default=True,
        metadata={
            "doc": "R times profile_length / fix_interval_samples (when above 1): successive "
            "fixes that reuse samples count each sample's information once"
        },
    )
    reacquire_after: int = field(
        default=3,
        metadata={
            "min": 0,
            "max": 1000,
            "doc": "integrity monitor: after this many successive fixes that pass every check "
            "but the gate or find their best match on the search window's edge, the search "
            "re-opens (the filter's N/E position covariance widened by the best match's offset nu nu^T, "
            "which widens the window, and its velocity covariance by nu nu^T / T^2, T the profile's span); "
            "0: never",
        },
    )
    chi2_gate_prob: float = field(
        default=0.99, metadata={"min": 0.5, "max": 1.0, "doc": "chi-square gate probability (1: no gate)"}
    )
    height_fix: bool = field(default=True, metadata={"doc": "also fix height from the map at the fix"})
    map_height_update: bool = field(
        default=True,
        metadata={
            "doc": "at an attempt without a height fix, update the height from the map under the INS "
            "position, regressed over the filter's N/E covariance widened to map_height_region_sigmas "
            "(terrain.height_moments): on the sweep's sigma_T 3 m maps, too smooth for a fix, the "
            "high-grade IMU's mean |D| 2.5 -> 0.4 m and 38 -> 100 of 100 tracks converged"
        },
    )
    map_height_region_sigmas: float = field(
        default=2.0,
        metadata={
            "min": 1.0,
            "max": 10.0,
            "doc": "the map-height update regresses the map height over the filter's N/E covariance "
            "widened to this many sigmas: before its first fixes a filter can be a few sigma off, and "
            "a regression about the wrong place reads a slope that is not there (at 1 sigma 3 of "
            "1,000 tracks of the quick benchmark lost; at 2 none, Terrain 1 low 99 of 100 converged)",
        },
    )
    map_height_sigma_m: float = field(
        default=0.5,
        metadata={
            "min": 0.0,
            "max": 1e3,
            "doc": "1-sigma added to the map-height update's regression residual (with the map error "
            "model's variance): the regression is over the filter's covariance widened to "
            "map_height_region_sigmas, for a filter that may be sigmas off, so its residual is not the "
            "update's error; at 3 m the down sigma was twice the error (D 0.3-0.4); at 1 m Table 2's D "
            "0.39-0.58; with the interpolation variance in its place on a sigma_T 3 m map (tests) D 0.36. "
            "The height fix takes none: it is linearised over the fix's own R (terrain.height_moments) "
            "with the map's bilinear-against-bicubic variance (terrain.interpolation_var); with this "
            "allowance there instead Table 2's D was 0.43-0.77 (README)",
        },
    )

    def __post_init__(self):
        if self.exclusion_cells >= self.window_cells:
            raise ValueError("tercom.exclusion_cells must be smaller than tercom.window_cells")
        if self.min_window_cells > self.window_cells:
            raise ValueError("tercom.min_window_cells must not exceed tercom.window_cells")
        if self.metric not in METRICS:
            raise ValueError(f"tercom.metric must be one of {METRICS}")

    def params(self, map_error=terrain.PERFECT_MAP) -> "TercomParams":
        """Static parameters; `map_error` is the navigation map's error model (the terrain
        config's `map_error_*`)."""
        p = self.chi2_gate_prob
        return TercomParams(
            profile_length=self.profile_length,
            sample_spacing_cells=float(self.sample_spacing_cells),
            fix_interval_samples=self.fix_interval_samples,
            window_cells=self.window_cells,
            window_from_sigma=bool(self.window_from_sigma),
            window_sigma_k=float(self.window_sigma_k),
            min_window_cells=self.min_window_cells,
            # a narrow window no search region fits (min_window_cells + 1 at least) would compile in vain
            narrow_window_cells=self.narrow_window_cells
            if self.min_window_cells < self.narrow_window_cells < self.window_cells
            else 0,
            metric=self.metric,
            uniqueness_ratio=float(self.uniqueness_ratio),
            exclusion_cells=self.exclusion_cells,
            ambiguity_mass=float(self.ambiguity_mass),
            min_roughness_m=float(self.min_roughness_m),
            subcell=bool(self.subcell),
            fix_sigma_floor_m=float(self.fix_sigma_floor_m),
            fit_drift=bool(self.fit_drift),
            drift_search_cells=self.drift_search_cells,
            drift_segments=self.drift_segments,
            residual_correlation=bool(self.residual_correlation),
            likelihood_spread=bool(self.likelihood_spread),
            refine_bicubic=self.refine_surface == "bicubic",
            overlap_inflation=bool(self.overlap_inflation),
            reacquire_after=int(self.reacquire_after),
            chi2_gate=math.inf if p >= 1.0 else -2.0 * math.log1p(-p),
            height_fix=bool(self.height_fix),
            map_height_update=bool(self.map_height_update),
            map_height_region_sigmas=float(self.map_height_region_sigmas),
            map_height_sigma_m=float(self.map_height_sigma_m),
            map_error=map_error,
        )


class TercomParams(NamedTuple):
    """Static (hashable) TERCOM parameters, from `TercomConfig.params()` (the one home of the
    defaults); chi2_gate is the 2-dof chi-square threshold, not the probability."""

    profile_length: int
    sample_spacing_cells: float
    fix_interval_samples: int
    window_cells: int
    window_from_sigma: bool
    window_sigma_k: float
    min_window_cells: int
    narrow_window_cells: int  # 0: always the whole window
    metric: str
    uniqueness_ratio: float
    exclusion_cells: int
    ambiguity_mass: float
    min_roughness_m: float
    subcell: bool
    fix_sigma_floor_m: float
    fit_drift: bool
    drift_search_cells: int
    drift_segments: int
    residual_correlation: bool
    likelihood_spread: bool
    refine_bicubic: bool
    overlap_inflation: bool
    reacquire_after: int
    chi2_gate: float
    height_fix: bool
    map_height_update: bool
    map_height_region_sigmas: float
    map_height_sigma_m: float
    map_error: terrain.MapErrorModel

    @property
    def map_height_var(self) -> float:
        """The map-height update's variance beyond its regression (m^2): the allowance
        map_height_sigma_m^2 plus the map error model's variance."""
        return self.map_height_sigma_m**2 + self.map_error.variance_m2


class Profile(NamedTuple):
    """Ring buffer of the last N samples: INS-indicated lat, lon (rad), measured terrain
    height (m; the engine stores the barometer's lag-free reading and hands `tercom_fix` the
    heights under its current estimate), age (s since the sample was laid); count = samples
    pushed so far (the next goes to count % N); misses = the run of fixes that passed every
    check but the gate (`monitor`)."""

    lat: jax.Array
    lon: jax.Array
    h_meas: jax.Array
    age: jax.Array
    count: jax.Array
    misses: jax.Array


class TercomChecks(NamedTuple):
    """The acceptance tests of one fix (all True for an accepted fix)."""

    full: jax.Array
    on_map: jax.Array
    interior: jax.Array
    unique: jax.Array
    rough: jax.Array
    conditioned: jax.Array
    in_gate: jax.Array


class TercomFix(NamedTuple):
    """A position fix of the last profile point.

    lat, lon (rad), h (m, map terrain height); R [2,2] N/E noise (m^2); R_ned [3,3] with the
    height fix (D = -h); accepted (N/E fix), height_accepted; innovation [2] = fix - INS
    (N/E m), S = P + R less its likelihood spread (the gate's; P of the shift when P_pv is
    given), H_vel [3, 2] the residual's sensitivity to the N/E velocity error (s; zero
    without P_pv), H_acc [3, 2] to the acceleration error (s^2), H_scale [3] to the
    barometer's scale-factor error (m per unit scale), R_single the fix's own noise (R before
    the overlap inflation), offset [2] = nu even when rejected, chi2 = nu^T S^-1 nu;
    diagnostics: best, second (metric values; m or m^2), ratio, ambiguity (the rivals'
    fraction of the likelihood), shift [2] (rows north,
    cols east, cells, refined), n_candidates, roughness (sigma_T, m), sigma_z (std of
    successive differences, m), checks.
    """

    lat: jax.Array
    lon: jax.Array
    h: jax.Array
    R: jax.Array
    R_ned: jax.Array
    accepted: jax.Array
    height_accepted: jax.Array
    innovation: jax.Array
    S: jax.Array
    H_vel: jax.Array
    H_acc: jax.Array
    H_scale: jax.Array
    R_single: jax.Array
    offset: jax.Array
    chi2: jax.Array
    best: jax.Array
    second: jax.Array
    ratio: jax.Array
    ambiguity: jax.Array
    shift: jax.Array
    n_candidates: jax.Array
    roughness: jax.Array
    sigma_z: jax.Array
    checks: TercomChecks


def profile_init(params: TercomParams) -> Profile:
    """An empty profile of params.profile_length samples."""
    z = jnp.zeros(params.profile_length)
    return Profile(z, z, z, z, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def profile_push(profile: Profile, lat, lon, h_meas) -> Profile:
    """Append one sample (INS lat, lon; measured terrain height), overwriting the oldest."""
    i = profile.count % profile.lat.shape[0]
    return profile._replace(
        lat=profile.lat.at[i].set(lat),
        lon=profile.lon.at[i].set(lon),
        h_meas=profile.h_meas.at[i].set(h_meas),
        age=profile.age.at[i].set(0.0),
        count=profile.count + 1,
    )


def profile_age(profile: Profile, dt) -> Profile:
    """dt seconds later: every stored point is dt older."""
    return profile._replace(age=profile.age + dt)


def profile_shift(profile: Profile, dlat, dlon, dlat_dt=0.0, dlon_dt=0.0) -> Profile:
    """Move every stored point by a filter correction: position (dlat, dlon rad) and, with
    the rates (dlat_dt, dlon_dt rad/s) of its velocity correction, back along it: a point
    laid tau seconds ago moves by (dlat - tau dlat_dt, dlon - tau dlon_dt), the correction
    of the estimate at its time to first order (the position error there was the present
    one less tau times the velocity error)."""
    return profile._replace(
        lat=profile.lat + dlat - profile.age * dlat_dt, lon=profile.lon + dlon - profile.age * dlon_dt
    )


def _chronological(profile: Profile):
    """(lat, lon, h_meas) oldest first; exact once the buffer is full."""
    n = profile.lat.shape[0]
    idx = (profile.count + jnp.arange(n)) % n
    return profile.lat[idx], profile.lon[idx], profile.h_meas[idx]


def _axis_cells(coord, size, w):
    """Lower cell, fraction and candidate mask [2w+1] of one grid axis for all points.

    Shift s is a candidate when every point stays on the map, 0 <= coord + s <= size - 1
    (as `terrain.height` says); at the upper edge the missing corner has weight zero.
    """
    finite = jnp.all(jnp.isfinite(coord))
    r0f = jnp.floor(jnp.where(jnp.isfinite(coord), coord, 0.0))
    frac = coord - r0f
    r0 = jnp.clip(r0f, -w - 1, size + w).astype(jnp.int32)
    s = jnp.arange(-w, w + 1)
    ok = finite & (s >= -jnp.min(coord)) & (s <= size - 1 - jnp.max(coord))
    return r0, frac, ok


def correlation_surface(terrain_map: terrain.TerrainMap, lat, lon, h_meas, window_cells: int, metric: str):
    """Metric of every whole-cell shift (rows north, cols east) of a profile [N].

    Returns (J [2W+1, 2W+1], on_map [2W+1, 2W+1]); J[W + i, W + j] scores shift (i, j),
    on_map says the whole shifted profile lies on the map (J is meaningless elsewhere).
    A scan over the points accumulates one sum per pass (measured 3-6x faster on CPU than
    materialising the [N, 2W+1, 2W+1] heights or carrying two sums); demeaned metrics take
    a first pass for mean(d), which also keeps the centred sums free of cancellation.
    """
    mean_over_points, ok_r, ok_c = _shifted(terrain_map, lat, lon, h_meas, window_cells)
    mu = mean_over_points(lambda d: d) if metric.endswith("_demeaned") else 0.0
    misfit = (lambda d: jnp.abs(d - mu)) if metric.startswith("mad") else (lambda d: (d - mu) ** 2)
    J = mean_over_points(misfit)
    return J, ok_r[:, None] & ok_c[None, :] & jnp.isfinite(J)


def _shifted(terrain_map, lat, lon, h_meas, w):
    """(mean_over_points, ok_rows [2w+1], ok_cols [2w+1]): mean_over_points(f) is the mean
    over the points of f(d), d = h_meas - h_map [2w+1, 2w+1] at every whole-cell shift, one
    window slice per point with its fixed bilinear weights, accumulated by a scan; the whole
    profile lies on the map at shift (i, j) where ok_rows[i] & ok_cols[j] (one unroll for every
    window size: another rounds the sums differently)."""
    rows, cols = terrain_map.heights.shape
    row, col = terrain.grid_coords(terrain_map, lat, lon)
    r0, fr, ok_r = _axis_cells(row, rows, w)
    c0, fc, ok_c = _axis_cells(col, cols, w)
    window = terrain.windows(terrain_map, 2 * w + 2)  # r - w >= -2w - 1: never clamped
    points = (r0, c0, fr, fc, h_meas)

    def diff(point):
        r, c, a, b, h = point
        patch = window(r - w, c - w)
        h_c = patch[:, :-1] + b * (patch[:, 1:] - patch[:, :-1])
        return h - (h_c[:-1] + a * (h_c[1:] - h_c[:-1]))

    def mean_over_points(f):
        total, _ = lax.scan(
            lambda acc, pt: (acc + f(diff(pt)), None), jnp.zeros((2 * w + 1, 2 * w + 1)), points, unroll=_UNROLL
        )
        return total / h_meas.shape[0]

    return mean_over_points, ok_r, ok_c


def drift_surface(terrain_map, lat, lon, h_meas, window_cells, metric, drift_cells, segments, allowed):
    """The msd metric of every whole-cell shift s with the profile's drift searched too:
    the profile (oldest first) in `segments` segments of L = ceil(N / segments) points (the
    oldest shorter, and fewer segments where L divides N into fewer), segment j (0 the newest)
    at s + j q for a drift hypothesis q (cells per segment, |q| <= drift_cells per axis);
    each segment's sums of d and d^2 over its own window (w + j drift_cells) are added for
    every hypothesis that `allowed` [2D+1, 2D+1] admits, and the least metric over them kept.

    Returns (J, on_map, q) with J, on_map [2W+1, 2W+1] as `correlation_surface` and q
    [2W+1, 2W+1, 2] the best hypothesis of each shift.
    """
    w, dc, n = window_cells, drift_cells, h_meas.shape[0]
    size = -(-n // segments)  # ceil: the oldest segment may be shorter
    sums, oks = [], []
    for j in range(-(-n // size)):  # newest first
        seg = slice(max(n - (j + 1) * size, 0), n - j * size)
        mean_j, ok_r, ok_c = _shifted(terrain_map, lat[seg], lon[seg], h_meas[seg], w + j * dc)
        sums.append(jnp.stack([mean_j(lambda d: d), mean_j(lambda d: d * d)]) * (seg.stop - seg.start))
        oks.append((ok_r, ok_c))
    m = 2 * w + 1
    J_min, q_min = jnp.full((m, m), jnp.inf), jnp.zeros((m, m, 2), jnp.int32)
    for qn in range(-dc, dc + 1):  # static slices: 2-3x faster than a scan over dynamic ones (measured)
        for qe in range(-dc, dc + 1):
            at = [(j * (dc + qn), j * (dc + qe)) for j in range(len(sums))]
            total = sum(a[:, r : r + m, c : c + m] for a, (r, c) in zip(sums, at))
            rows = functools.reduce(jnp.logical_and, [ok[0][r : r + m] for ok, (r, _) in zip(oks, at)])
            cols = functools.reduce(jnp.logical_and, [ok[1][c : c + m] for ok, (_, c) in zip(oks, at)])
            J = total[1] / n - ((total[0] / n) ** 2 if metric.endswith("_demeaned") else 0.0)
            ok = rows[:, None] & cols[None, :] & allowed[qn + dc, qe + dc] & jnp.isfinite(J)
            better = ok & (J < J_min)
            J_min = jnp.where(better, J, J_min)
            q_min = jnp.where(better[..., None], jnp.array([qn, qe], jnp.int32), q_min)
    return J_min, jnp.isfinite(J_min), q_min


def _surface(terrain_map, lat, lon, h_meas, p, allowed, w):
    """(J, candidates, q) over +-w cells: `drift_surface` with the `allowed` hypotheses, or
    without (None) `correlation_surface`, the profile as laid (q = 0)."""
    if allowed is not None:
        dc, segments = p.drift_search_cells, p.drift_segments
        return drift_surface(terrain_map, lat, lon, h_meas, w, p.metric, dc, segments, allowed)
    J, cand = correlation_surface(terrain_map, lat, lon, h_meas, w, p.metric)
    return J, cand, jnp.zeros((2 * w + 1, 2 * w + 1, 2), jnp.int32)


def _narrow_fits(P, cell, p):
    """Whether the search region, the window_sigma_k ellipse of P (its half-extent on an axis
    k sigma) and min_window_cells, lies within narrow_window_cells with a cell to spare."""
    reach = p.window_sigma_k * jnp.sqrt(jnp.diagonal(P)) / jnp.abs(cell)
    return jnp.all(jnp.maximum(reach, p.min_window_cells) + 1.0 <= p.narrow_window_cells)


class _Search(NamedTuple):
    """Steps 1-2 on one correlation surface, cells (row, col) in the whole window's frame."""

    on_map: jax.Array  # the INS-indicated profile itself lies on the map
    n_candidates: jax.Array
    at: jax.Array  # [2] the best whole-cell shift (the least candidate)
    q: jax.Array  # [2] its drift hypothesis
    best: jax.Array
    second: jax.Array  # the least local minimum beyond the exclusion neighbourhood
    interior: jax.Array  # the best's 3 x 3 are candidates
    rivals: jax.Array  # [R] the R least such minima (+inf: none)
    rival_cells: jax.Array  # [R, 2]
    rival_q: jax.Array  # [R, 2]
    inner: jax.Array  # the candidates' metric (+inf elsewhere) over the narrow window (the whole without)
    ring: jax.Array | None  # ... beyond the narrow window (+inf within it; None without a narrow window)


def _search(J, cand, q, P, cell, p, w) -> _Search:
    """Candidates, the best, uniqueness and bracketing on a surface (J, cand, q) over +-v
    cells, reported in the +-w window's frame (v <= w: the narrow window, whose cells beyond
    are no candidates). What depends on the surface's size is computed so that it does not:
    the least over cells in row-major order, the likelihood's sums by region (narrow window,
    ring), so a narrow search gives the whole window's fix bit for bit."""
    v = (J.shape[0] - 1) // 2
    m, e = 2 * v + 1, w - v
    on_map = cand[v, v]
    if p.window_from_sigma:
        shifts = jnp.arange(-v, v + 1, dtype=jnp.float64)
        near = (jnp.abs(shifts)[:, None] <= p.min_window_cells) & (jnp.abs(shifts)[None, :] <= p.min_window_cells)
        cand = cand & (_in_ellipse(P, shifts, cell, p.window_sigma_k) | near)
    Jm = jnp.where(cand, J, jnp.inf)
    q = jnp.where(cand[..., None], q, 0)  # a non-candidate's hypothesis is none, whatever the window
    k = jnp.argmin(Jm)
    a, b = k // m, k % m
    best = Jm[a, b]
    ia, ib = jnp.arange(m)[:, None], jnp.arange(m)[None, :]
    far = jnp.maximum(jnp.abs(ia - a), jnp.abs(ib - b)) > p.exclusion_cells
    minima = jnp.where(_local_minima(Jm) & far, Jm, jnp.inf)
    bracketed = jnp.all(lax.dynamic_slice(cand, (a - 1, b - 1), (3, 3)))
    interior = (a >= 1) & (a <= m - 2) & (b >= 1) & (b <= m - 2) & bracketed
    rivals, idx = _least(minima.ravel(), min(_RIVALS, m * m))
    rival_cells = jnp.stack([idx // m, idx % m], -1)
    at = jnp.where(jnp.isfinite(best), jnp.stack([a, b]) + e, 0)  # no candidate: argmin's first cell, as in w's frame
    inner, ring = Jm, None
    if p.window_from_sigma and p.narrow_window_cells:
        u = w - p.narrow_window_cells  # the narrow window's first row and column in w's frame
        if e:
            ring = jnp.full((2 * w + 1, 2 * w + 1), jnp.inf)
        else:
            inner = lax.slice(Jm, (u, u), (m - u, m - u))
            ring = Jm.at[u : m - u, u : m - u].set(jnp.inf)
    return _Search(
        on_map=on_map,
        n_candidates=jnp.sum(cand),
        at=at,
        q=q[a, b],
        best=best,
        second=jnp.min(minima),
        interior=interior,
        rivals=rivals,
        rival_cells=rival_cells + e,
        rival_q=q[rival_cells[:, 0], rival_cells[:, 1]],
        inner=inner,
        ring=ring,
    )


def _branch(taken, if_taken, otherwise):
    """`lax.cond(taken, if_taken, otherwise)`; `otherwise()` alone where `taken` is a static
    False."""
    return otherwise() if taken is False else lax.cond(taken, if_taken, otherwise)


def _local_minima(J):
    """Cells not above any of their eight neighbours (outside the array counts as +inf)."""
    p = jnp.pad(J, 1, constant_values=jnp.inf)
    n = J.shape[0]
    is_min = jnp.isfinite(J)
    for a in range(3):
        for b in range(3):
            if (a, b) != (1, 1):
                is_min = is_min & (J <= p[a : a + n, b : b + n])
    return is_min


def _least(x, k: int):
    """(values, indices) of the k least entries of x [M], least first, equal values by index
    (what lax.top_k(-x, k) gives), by k passes of min and first match: XLA's CPU top_k sorts,
    ~280 us per track for the 8 least of a 41 x 41 window's 1,681 against ~18 so (500 tracks
    vmapped)."""
    taken = jnp.zeros(x.shape, bool)
    idx = []
    for _ in range(k):
        v = jnp.min(jnp.where(taken, jnp.inf, x))
        i = jnp.argmax((x == v) & ~taken)
        taken = taken.at[i].set(True)
        idx.append(i)
    idx = jnp.stack(idx)
    return x[idx], idx


def _covariance(sigma_ne_m):
    """[2] 1-sigma (m) or [2,2] covariance (m^2) -> [2,2] covariance."""
    s = jnp.asarray(sigma_ne_m)
    return jnp.diag(s * s) if s.ndim == 1 else s


def _map_along(terrain_map, lat, lon, shift, bicubic=False):
    """Map heights [N], gradients [N,2] (m/m, N/E) and on-map flags of the profile shifted by
    `shift` (cells, [2] for all points or [N, 2] per point), on the bilinear or the bicubic
    surface."""
    plat, plon = lat + shift[..., 0] * terrain_map.dlat, lon + shift[..., 1] * terrain_map.dlon
    height, gradient = (
        (terrain.height_bicubic, terrain.gradient_bicubic) if bicubic else (terrain.height, terrain.gradient)
    )
    h, ok = height(terrain_map, plat, plon)
    g, _ = gradient(terrain_map, plat, plon)
    return h, g, ok


class _Normal(NamedTuple):
    """The least-squares geometry of a profile at a shift (and drift): the shift's gain K [2, N]
    on the residuals (the shift estimate is K r, its covariance sigma_r^2 K K^T =
    sigma_r^2 A_s^-1), A_s^-1 [2, 2], A_s (the shift's information with any drift marginalised)
    and the drift's gain K_d [2, N] (zero without the drift)."""

    K: jax.Array
    A_s_inv: jax.Array
    A_s: jax.Array
    K_d: jax.Array


def _normal(G, D=None, D_info=0.0) -> _Normal:
    """Gauss-Newton geometry of the columns G [N, 2] (the shift), and D [N, 2] (the drift)
    when given, with prior information D_info [2, 2] on the drift, eliminated by its Schur
    complement: with A = G^T G, B = G^T D, C = D^T D + D_info, A_s = A - B C^-1 B^T,
    K = A_s^-1 (G^T - B C^-1 D^T), K_d = C^-1 (D^T - B^T K)."""
    A = G.T @ G
    if D is None:
        A_inv, _ = inv2(A)
        return _Normal(A_inv @ G.T, A_inv, A, jnp.zeros_like(G.T))
    B = G.T @ D
    C_inv, _ = inv2(D.T @ D + D_info)
    A_s = A - B @ C_inv @ B.T
    A_s_inv, _ = inv2(A_s)
    K = A_s_inv @ (G.T - B @ C_inv @ D.T)
    return _Normal(K, A_s_inv, A_s, C_inv @ (D.T - B.T @ K))


def _ar1_energy(d, rho):
    """The AR(1)-whitened energy of residuals d [..., N]: (1 - rho^2) d_0^2 + sum_k>0
    (d_k - rho d_k-1)^2, so -energy / (2 (1 - rho^2) sigma^2) is their log-likelihood for
    residuals of variance sigma^2 and lag-1 correlation rho (rho = 0: sum d^2)."""
    innovations = d[..., 1:] - rho * d[..., :-1]
    return (1.0 - rho * rho) * d[..., 0] ** 2 + jnp.sum(innovations * innovations, axis=-1)


def _ambiguity(d_best, d_rivals, rivals, rho):
    """The fraction of the profile's likelihood held by its rivals: the residuals d_best
    [N] at the best whole-cell shift and d_rivals [M, N] at the M least local minima beyond
    its exclusion neighbourhood (`rivals` [M] marks the real ones), under AR(1) residuals of
    the best's variance sigma^2 and lag-1 correlation rho: w_m = exp(-(E_m - E_best) / (2
    (1 - rho^2) sigma^2)), E the whitened energy (`_ar1_energy`), and the fraction sum w /
    (1 + sum w). Whitening keeps a rival's rough differences from the best (which smooth
    residuals do not hide) and counts its smooth ones as fewer samples.
    """
    n = d_best.shape[0]
    var = jnp.maximum(jnp.sum(d_best * d_best) / n, _METRIC_RESOLUTION_M**2) * (1.0 - rho * rho)
    gap = (_ar1_energy(d_rivals, rho) - _ar1_energy(d_best, rho)) / (2.0 * var)
    w = jnp.where(rivals, jnp.exp(-jnp.maximum(gap, -50.0)), 0.0)
    return jnp.sum(w) / (1.0 + jnp.sum(w))


class _Moments(NamedTuple):
    """Unnormalised moments of a likelihood over cells: its sum and sum w v v^T [2, 2] (m^2)."""

    mass: jax.Array
    second: jax.Array


def _spread_sums(J, best, at, n, rho, cell, var) -> _Moments:
    """The likelihood's moments about the best whole-cell shift `at` (row, col of J) over the
    cells of J: for an msd metric J (the mean square of the residuals, demeaned or not; +inf
    outside the candidates) the likelihood of shift s is exp(-n_eff (J(s) - J_best) /
    (2 sigma^2)), sigma^2 = `var` (the fix takes its refined residuals' variance), n_eff =
    n (1 - rho) / (1 + rho) the AR(1) residuals' effective sample count, v the cell's offset
    from the best. Regions of one surface add (`_likelihood_spread` normalises)."""
    var = jnp.maximum(var, _METRIC_RESOLUTION_M**2)
    n_eff = n * (1.0 - rho) / (1.0 + rho)
    log_w = -jnp.maximum(J - best, 0.0) * n_eff / (2.0 * var)
    w = jnp.where(jnp.isfinite(J), jnp.exp(jnp.maximum(log_w, -50.0)), 0.0)
    i = jnp.arange(J.shape[0], dtype=jnp.float64)
    dn, de = (i - at[0]) * cell[0], (i - at[1]) * cell[1]  # a cell's offset: rows north, columns east
    rows, cols = jnp.sum(w, axis=1), jnp.sum(w, axis=0)  # the moments separate: sum w dn^2 = sum_m dn_m^2 rows_m
    cross = dn @ w @ de
    return _Moments(jnp.sum(rows), jnp.array([[dn * dn @ rows, cross], [cross, de * de @ cols]]))


def _likelihood_spread(moments: _Moments):
    """The second moment (m^2, [2, 2]) about the best whole-cell shift of the profile's
    likelihood over every cell (`_spread_sums`), the best's neighbours too (the best itself, at
    no offset, adds nothing; the curvature's R describes the lobe at its sub-cell minimum): ~0
    for a unique minimum; a shallow basin wider than the lobe, its width."""
    C = moments.second / moments.mass
    return jnp.where(jnp.all(jnp.isfinite(C)), C, 0.0)


def _drift_hypotheses(P_vv, segment_s, cell, params):
    """The drift hypotheses [2D+1, 2D+1] that the filter's velocity covariance P_vv [2, 2]
    admits: a velocity error dv moves segment j by j L dt dv (segment_s = L dt), so q (cells
    per segment, times the cell size) must lie in the window_sigma_k ellipse of segment_s^2
    P_vv; the profile as laid (q = 0) always does."""
    dc = params.drift_search_cells
    qs = jnp.arange(-dc, dc + 1, dtype=jnp.float64)
    C = segment_s**2 * P_vv + jnp.diag(cell * cell) * 1e-6  # finite inverse for a zero P_vv
    return _in_ellipse(C, qs, cell, params.window_sigma_k).at[dc, dc].set(True)


def _hypothesis_start(q, shift, segment):
    """A drift hypothesis q (cells per segment of L = `segment` samples, segment j at shift
    + j q) at the whole-cell `shift` [2] as the linear drift through the segments' centres
    (Delta = j L + (L - 1) / 2 samples before the last): d0 = -q / L (cells per sample) and
    s0 = shift + d0 (L - 1) / 2, point k, Delta_k samples before the last, at s0 - Delta_k d0."""
    d0 = -q.astype(jnp.float64) / segment
    return shift + 0.5 * (segment - 1) * d0, d0


def _in_ellipse(C, cells, cell, k):
    """[M, M] whether the N/E offset v = (cells_i, cells_j) x cell (m) lies in the k-sigma
    ellipse v^T C^-1 v <= k^2 of the covariance C [2, 2] (m^2); cells [M] per axis."""
    C_inv, _ = inv2(C)
    vn, ve = cells[:, None] * cell[0], cells[None, :] * cell[1]
    return C_inv[0, 0] * vn * vn + 2 * C_inv[0, 1] * vn * ve + C_inv[1, 1] * ve * ve <= k**2


def _lag1(r):
    """The residuals' lag-1 correlation rho = sum r_k r_k+1 / sum r_k^2 along the profile,
    clipped to [0, _MAX_RHO]."""
    return jnp.clip(jnp.sum(r[1:] * r[:-1]) / jnp.maximum(jnp.sum(r * r), _METRIC_RESOLUTION_M**2), 0.0, _MAX_RHO)


def _ar1_correlation(rho, n):
    """A [n, n], A_kl = rho^|k - l| (rho = 0, white residuals, keeps K K^T)."""
    k = jnp.arange(n)
    return rho ** jnp.abs(k[:, None] - k[None, :])


def _map_error_covariance(terrain_map, lat, lon, K, cell, model):
    """The fix's covariance [2, 2] (m^2) from the map's correlated height error along the
    profile: the Gauss-Newton shift is K e for a height error e along the profile (K =
    A^-1 G^T for the shift alone, G the gradients, centred when the metric is demeaned), so a
    map error with cov(e_k, e_l) = sigma_c^2 exp(-|p_k - p_l| / L) moves it by K C K^T. The
    residuals see the white part already (sigma_r^2); this part is correlated along the
    profile, so the residuals understate it, and over a profile shorter than L it is mostly a
    tilt of the map."""
    q = jnp.stack([(lat - lat[-1]) / terrain_map.dlat * cell[0], (lon - lon[-1]) / terrain_map.dlon * cell[1]], -1)
    d2 = jnp.sum((q[:, None, :] - q[None, :, :]) ** 2, axis=-1)
    C = model.correlated_sigma_m**2 * jnp.exp(-jnp.sqrt(d2 + 1e-12) / model.correlation_m)
    return K @ C @ K.T


def tercom_fix(
    terrain_map: terrain.TerrainMap,
    profile: Profile,
    params: TercomParams,
    sigma_ne_m,
    P_pv=None,
    sample_dt=0.0,
    scale_var=0.0,
    narrow=None,
    interp_var=0.0,
) -> TercomFix:
    """Correlate the profile with the map and return a fix of its last point (see module doc).

    sigma_ne_m: the filter's N/E position uncertainty at the last point, [2] 1-sigma (m) or
    [2,2] covariance (m^2); it shapes the search window and the chi-square gate.
    P_pv: optionally the filter's covariance [4, 4] of (position N/E, velocity N/E) and
    sample_dt the time between profile samples (s): the fix then carries its sensitivity
    to the velocity error (`H_vel`, step 4b of the module doc) and gates with it.
    scale_var: the variance of the barometer's scale-factor error (-^2) left in the
    profile's heights; the fix carries its sensitivity to it (`H_scale`, step 4c) and gates
    with it.
    narrow: optionally a function of a bool (this fix's search region fits
    `narrow_window_cells`) that says whether to correlate over the narrow window; the engine
    passes whether it holds for every track of the vmapped chunk, so the chunk takes one
    branch. Either way the fix is the same (the cells beyond are no candidates).
    interp_var: the variance of the map's bilinear surface against the ground's bicubic one (m^2),
    in the height fix's noise (the engine passes `terrain.interpolation_var` of the ground).
    """
    p = params
    w, n = p.window_cells, p.profile_length
    demean = p.metric.endswith("_demeaned")
    lat, lon, h_meas = _chronological(profile)
    lat_n, lon_n, h_n = lat[-1], lon[-1], h_meas[-1]
    P = _covariance(sigma_ne_m)
    cell = earth.geodetic_to_ned_offset(lat_n, lon_n, h_n, lat_n + terrain_map.dlat, lon_n + terrain_map.dlon, h_n)[
        :2
    ]  # m per cell, N/E

    # 1-2. correlation surface, candidates, best, uniqueness, bracketing (`_search`), over the
    #      narrow window where `narrow` says so
    seg = -(-n // p.drift_segments)  # L, as drift_surface cuts the profile
    allowed = None
    if p.drift_search_cells and P_pv is not None and p.metric.startswith("msd"):
        allowed = _drift_hypotheses(P_pv[2:, 2:], seg * sample_dt, cell, p)
    surface = functools.partial(_surface, terrain_map, lat, lon, h_meas, p, allowed)
    search_over = lambda half_width: _search(*surface(half_width), P, cell, p, w)  # noqa: E731
    narrowed = False  # static False: the whole window, no branch
    if narrow is not None and p.window_from_sigma and p.narrow_window_cells:
        narrowed = narrow(_narrow_fits(P, cell, p))
    search = _branch(narrowed, lambda: search_over(p.narrow_window_cells), lambda: search_over(w))
    best, second = search.best, search.second
    eps = _METRIC_RESOLUTION_M if p.metric.startswith("mad") else _METRIC_RESOLUTION_M**2
    ratio = (best + eps) / (second + eps)
    roughness = jnp.std(h_meas, ddof=1)  # sigma_T and sigma_Z as in tanjax.terrain (NumPy there)
    sigma_z = jnp.std(jnp.diff(h_meas), ddof=1)

    # 3. sub-cell refinement (Gauss-Newton on the least-squares criterion over the shift s,
    #    and with fit_drift the drift d: point k, Delta_k samples before the last, is shifted
    #    by s - Delta_k d, d with the prior N(0, dt^2 P_vv) of the filter's velocity error when
    #    P_pv is given); each pass regresses r + D d on (G, D), so it solves for d itself, not
    #    its increment, and the prior pulls d, not the step, to zero; the last pass only
    #    evaluates, so r, the geometry and the map samples below belong to the final estimate
    #    Its start: the best's drift hypothesis as a linear drift (`_hypothesis_start`; whole
    #    cells per segment: a drifted start may be further off, so its reach doubles)
    s0, d0 = _hypothesis_start(search.q, (search.at - w).astype(jnp.float64), seg)
    reach = jnp.where(jnp.any(d0 != 0), 2.0, 1.0) * _REFINE_REACH_CELLS
    steps = _GAUSS_NEWTON_STEPS if p.subcell else 0
    delta = jnp.arange(n - 1, -1, -1, dtype=jnp.float64)
    centre = (lambda v: v - jnp.mean(v, axis=0)) if demean else (lambda v: v)
    drift_cap = _MAX_SHEAR_CELLS / max(n - 1, 1)  # cells per sample
    dof = n - 2 - 2 * int(p.fit_drift) - int(demean)
    drift_prior_info = jnp.zeros((2, 2))
    if P_pv is not None:  # (m per sample)^-2; none without a sample interval
        drift_prior_info, _ = inv2(sample_dt**2 * P_pv[2:, 2:])
        drift_prior_info = jnp.where(jnp.all(jnp.isfinite(drift_prior_info)), drift_prior_info, 0.0)

    def linearise(x):
        h, g, ok = _map_along(terrain_map, lat, lon, x[:2] - delta[:, None] * x[2:], p.refine_bicubic)
        r = centre(h_meas - h)
        if not p.fit_drift:
            return r, _normal(centre(g)), (h, g, ok)
        D = centre(-delta[:, None] * g)
        sigma2 = jnp.maximum(jnp.sum(r * r) / dof, _METRIC_RESOLUTION_M**2)
        return r + D @ (x[2:] * cell), _normal(centre(g), D, sigma2 * drift_prior_info), (h, g, ok)

    def gauss_newton(i, carry):
        x = carry[0]
        r, geo, along = linearise(x)
        shift = x[:2] + geo.K @ r / cell
        # the drift: refined about the searched one with fit_drift, else the searched one kept
        drift = jnp.clip(geo.K_d @ r / cell, d0 - drift_cap, d0 + drift_cap) if p.fit_drift else x[2:]
        x_next = jnp.concatenate([jnp.clip(shift, s0 - reach, s0 + reach), drift])
        return jnp.where((i < steps) & jnp.all(jnp.isfinite(x_next)), x_next, x), r, geo, along

    x0 = jnp.concatenate([s0, d0])
    blank = jnp.zeros(n), jnp.zeros((n, 2))
    geo0 = _Normal(jnp.zeros((2, n)), jnp.zeros((2, 2)), jnp.zeros((2, 2)), jnp.zeros((2, n)))
    x, _, geo, (h_along, g_along, ok_along) = lax.fori_loop(
        0, steps + 1, gauss_newton, (x0, blank[0], geo0, (*blank, jnp.zeros(n, bool)))
    )
    s = x[:2]
    r = centre(h_meas - h_along)

    # 4. fix noise from the curvature at the final estimate (the drift marginalised)
    lam_min = eig_min2(geo.A_s)
    sigma_r2 = jnp.sum(r * r) / dof
    floor2 = p.fix_sigma_floor_m**2
    rho = _lag1(r)
    R = sigma_r2 * (geo.K @ _ar1_correlation(rho if p.residual_correlation else 0.0, n) @ geo.K.T)
    R = R + floor2 * jnp.eye(2)
    if not p.subcell:
        R = R + jnp.diag(cell * cell) / 12.0
    if p.map_error.correlated_sigma_m > 0:
        R = R + _map_error_covariance(terrain_map, lat, lon, geo.K, cell, p.map_error)
    spread = jnp.zeros((2, 2))
    if p.likelihood_spread and p.metric.startswith("msd"):
        sums = functools.partial(_spread_sums, best=best, n=n, rho=rho, cell=cell, var=sigma_r2)
        moments = sums(search.inner, at=search.at - (w - (search.inner.shape[0] - 1) // 2))
        if search.ring is not None:  # nothing beyond the narrow window after a narrow search
            none = lambda: jax.tree.map(jnp.zeros_like, moments)  # noqa: E731
            ring = _branch(narrowed, none, lambda: sums(search.ring, at=search.at))
            moments = jax.tree.map(jnp.add, moments, ring)
        spread = _likelihood_spread(moments)
    R_single = R + spread  # one fix's own noise (its NIS); the filter's R counts reused samples once
    inflation = max(1.0, n / p.fix_interval_samples) if p.overlap_inflation else 1.0
    R, R_lobe = R_single * inflation, R * inflation  # the gate tests the main lobe's R
    conditioned = (lam_min > _MIN_CURVATURE * jnp.sum(g_along * g_along)) & jnp.all(jnp.isfinite(R))

    # 4b. the misregistration left in the shift (module doc): the moments L, L2 of the
    #     profile's age under the shift's gain; the drift fit leaves L ~ 0 (its prior aside)
    L = sample_dt * (geo.K @ (delta[:, None] * g_along))
    L = jnp.where(jnp.isfinite(L), L, 0.0)
    L2 = 0.5 * sample_dt**2 * (geo.K @ (delta[:, None] ** 2 * g_along))
    L2 = jnp.where(jnp.isfinite(L2), L2, 0.0)
    if P_pv is not None:
        M = jnp.concatenate([jnp.eye(2), -L], axis=1)
        P = M @ P_pv @ M.T
    # 4c. the barometer's scale-factor error ds leaves -ds A_k in the heights (A the sample
    #     altitudes, centred with the metric's demeaning), so the shift measures dp + k ds
    k_scale = geo.K @ centre(h_meas)
    k_scale = jnp.where(jnp.isfinite(k_scale), k_scale, 0.0)
    P = P + scale_var * jnp.outer(k_scale, k_scale)

    # step 2's ambiguity: the best's and the _RIVALS least far local minima's residuals, each
    #    shift with its drift hypothesis laid as Gauss-Newton's start is, under the final
    #    residuals' AR(1) correlation
    cells = jnp.concatenate([search.rival_cells, search.at[None]])
    hypotheses = jnp.concatenate([search.rival_q, search.q[None]])

    def laid(cell_ij, q):
        s_q, d_q = _hypothesis_start(q, (cell_ij - w).astype(jnp.float64), seg)
        h, _, _ = _map_along(terrain_map, lat, lon, s_q - delta[:, None] * d_q, p.refine_bicubic)
        return centre(h_meas - h)

    d_laid = jax.vmap(laid)(cells, hypotheses)
    ambiguity = _ambiguity(d_laid[-1], d_laid[:-1], jnp.isfinite(search.rivals), rho)

    # 5. chi-square gate
    nu = s * cell
    S_inv, _ = inv2(P + R_lobe)
    chi2 = nu @ S_inv @ nu
    in_gate = chi2 <= p.chi2_gate

    checks = TercomChecks(
        profile.count >= n,
        search.on_map,
        search.interior,
        (ratio < p.uniqueness_ratio) & (ambiguity <= p.ambiguity_mass),
        roughness >= p.min_roughness_m,
        conditioned,
        in_gate,
    )
    accepted = jnp.all(jnp.stack(checks))

    # the fix (and the map height there: the last shifted point), inert when rejected
    lat_f = jnp.where(accepted, lat_n + s[0] * terrain_map.dlat, lat_n)
    lon_f = jnp.where(accepted, lon_n + s[1] * terrain_map.dlon, lon_n)
    R = jnp.where(accepted, R, _REJECTED_VAR_M2 * jnp.eye(2))
    R_lobe = jnp.where(accepted, R_lobe, _REJECTED_VAR_M2 * jnp.eye(2))
    # the map height at the fix, linearised statistically over the fix's own error (moments)
    moments = terrain.height_moments(terrain_map, lat_f, lon_f, h_n, jnp.where(accepted, R, 0.0))
    height_accepted = accepted & ok_along[-1] & moments.on_map & p.height_fix
    g_f = jnp.where(height_accepted, moments.slope, 0.0)
    Rg = R @ g_f
    var_h = g_f @ Rg + moments.residual_var + p.map_error.variance_m2 + interp_var
    var_h = jnp.where(height_accepted, var_h, _REJECTED_VAR_M2)
    R_ned = jnp.block([[R, -Rg[:, None]], [-Rg[None, :], var_h[None, None]]])
    # residual (INS minus fix, NED) sensitivity to the N/E velocity error: -L for N/E; the
    # map height at a fix that is L dv off is g^T L dv off, so +g^T L for D (D = -h)
    L = jnp.where(accepted, L, 0.0)
    H_vel = jnp.concatenate([-L, (g_f @ L)[None]])
    L2 = jnp.where(accepted, L2, 0.0)
    H_acc = jnp.concatenate([L2, -(g_f @ L2)[None]])
    k_scale = jnp.where(accepted, k_scale, 0.0)
    H_scale = jnp.concatenate([k_scale, -(g_f @ k_scale)[None]])
    return TercomFix(
        lat=lat_f,
        lon=lon_f,
        h=jnp.where(height_accepted, moments.mean, h_n),
        R=R,
        R_ned=R_ned,
        accepted=accepted,
        height_accepted=height_accepted,
        innovation=jnp.where(accepted, nu, 0.0),
        S=P + R_lobe,
        H_vel=H_vel,
        H_acc=H_acc,
        H_scale=H_scale,
        R_single=jnp.where(accepted, R_single, _REJECTED_VAR_M2 * jnp.eye(2)),
        offset=nu,
        chi2=chi2,
        best=best,
        second=second,
        ratio=ratio,
        ambiguity=ambiguity,
        shift=s,
        n_candidates=search.n_candidates,
        roughness=roughness,
        sigma_z=sigma_z,
        checks=checks,
    )


def monitor(profile: Profile, fix: TercomFix, params: TercomParams, attempted):
    """Integrity monitor after a fix attempt: (profile, reopen).

    Two refusals of a full, rough profile on the map disagree with a filter that may have
    lost its lock: a fix that passes every check but the chi-square gate (unique,
    conditioned, bracketed), and a best match on the edge of the searched region (the
    match lies beyond the window the filter's covariance allows: on Terrain 1 with the
    low-grade IMU 304 of 463 refusals, on the diverged tracks). After `reacquire_after`
    such refusals in a row `reopen` says to widen the filter's N/E covariance (by nu nu^T,
    nu = `fix.offset`, the best match's offset), so the window and the gate reach the
    match, and its N/E velocity covariance by nu nu^T / T^2 (T the profile's span: the
    velocity error that lost the lock, which a position widening alone leaves
    overconfident; the engine does both). An accepted fix ends the run.
    """
    c = fix.checks
    informative = attempted & c.full & c.on_map & c.rough
    gate_only = c.interior & c.unique & c.conditioned & ~c.in_gate
    disagrees = informative & (gate_only | ~c.interior)
    misses = jnp.where(attempted & fix.accepted, 0, profile.misses + disagrees.astype(jnp.int32))
    reopen = (misses >= params.reacquire_after) & (params.reacquire_after > 0)
    return profile._replace(misses=jnp.where(reopen, 0, misses)), reopen


def fix_nis(fix: TercomFix, fix_error_ne, vel_error_ne):
    """Normalised error e^T R^-1 e of a fix against its own model: e = fix minus truth less
    the modelled misregistration H_vel dv, R = the fix's own noise `R_single` (2 dof: mean
    2 for honest noise). The acceleration term H_acc a is not taken out (the true tilt and
    accelerometer-bias errors are not passed), so where it matters the NIS reads high."""
    return normalised2(fix_error_ne + fix.H_vel[:2] @ vel_error_ne, fix.R_single)
