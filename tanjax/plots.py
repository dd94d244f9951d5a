"""Figures (matplotlib, no pyplot: Agg-backed Figures that show inline in notebooks and
save headless; a function given an Axes draws into it).

Scenario figures: the route over the hillshaded map with its numbered waypoints, the pitch
angle over time (paper Fig. 8) and the terrain profile under the track (paper Fig. 7).
Results figures: the map view of a run (estimated tracks, diverged ones highlighted, and
every TERCOM fix attempt coloured by its outcome, with a zoom where the tracks spread
most), the CEP histogram (Fig. 4) and the error envelopes (Figs. 5, 6, 9, 10).
"""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from tanjax import earth, metrics, tan, terrain
from tanjax.scenario import ScenarioConfig, Truth, waypoints_geodetic


def _axes(ax, figsize=(7.0, 4.0)):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def _nice_length(x):
    """The largest 1, 2 or 5 x 10^k not above x (> 0)."""
    k = 10.0 ** np.floor(np.log10(x))
    return max(m * k for m in (1, 2, 5) if m * k <= x)


def _scale_bar(ax, lat_deg):
    """A north-up scale bar in the lower left, about a fifth of the axes' width."""
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    deg_per_m = np.rad2deg(1.0 / (float(earth.radii(np.deg2rad(lat_deg))[1]) * np.cos(np.deg2rad(lat_deg))))
    x0, x1 = ax.get_xlim()
    length_m = _nice_length(0.2 * (x1 - x0) / deg_per_m)
    label = f"{length_m / 1000:g} km" if length_m >= 1000 else f"{length_m:g} m"
    bar = AnchoredSizeBar(
        ax.transData, length_m * deg_per_m, label, "lower left", pad=0.4, frameon=True, size_vertical=0
    )
    bar.patch.set_alpha(0.7)
    ax.add_artist(bar)


def _draw_route(ax, truth: Truth, waypoints=None, arrows=0):
    """The truth route (black on a white halo), its start and end, numbered waypoints and
    `arrows` direction arrows along it."""
    lat, lon = np.rad2deg(np.asarray(truth.lat)), np.rad2deg(np.asarray(truth.lon))
    ax.plot(lon, lat, color="white", lw=3.0, alpha=0.8, zorder=3)
    ax.plot(lon, lat, color="black", lw=1.2, zorder=3, label="truth route")
    ax.plot(lon[0], lat[0], "^", color="white", mec="black", ms=8, zorder=5, label="start")
    for i in np.linspace(0, lat.size - 1, arrows + 2)[1:-1].astype(int):
        j = min(i + max(1, lat.size // 200), lat.size - 1)
        ax.annotate(
            "",
            (lon[j], lat[j]),
            (lon[i], lat[i]),
            zorder=4,
            arrowprops={"arrowstyle": "-|>", "color": "black", "lw": 1.2},
        )
    if waypoints is not None:
        wlat, wlon = (np.rad2deg(np.asarray(a)) for a in waypoints)
        ax.plot(wlon, wlat, "o", color="yellow", mec="black", ms=6, zorder=5, label="waypoints")
        for i, (y, x) in enumerate(zip(wlat, wlon)):
            ax.annotate(str(i), (x, y), xytext=(4, 4), textcoords="offset points", fontsize=8, zorder=6)


def _limits(ax, lat_deg, lon_deg, terrain_map, margin=0.15, min_half_m=1000.0, min_aspect=0.5):
    """Axes limits around the points (NaN ignored): padded by `margin` of their extent, at
    least `min_half_m` half-size, the short side at least `min_aspect` of the long one (in
    metres), and kept on the map (shifted onto it where the window fits)."""
    s, n, w, e = terrain.bounds_deg(terrain_map)
    r_m, r_n = (float(r) for r in earth.radii(np.deg2rad(0.5 * (s + n))))
    m_per_deg = np.deg2rad([r_m, r_n * np.cos(np.deg2rad(0.5 * (s + n)))])
    lo = np.array([np.nanmin(lat_deg), np.nanmin(lon_deg)])
    hi = np.array([np.nanmax(lat_deg), np.nanmax(lon_deg)])
    half_m = np.maximum((0.5 + margin) * (hi - lo) * m_per_deg, min_half_m)
    half_m = np.maximum(half_m, min_aspect * half_m.max())
    centre, half = 0.5 * (lo + hi), half_m / m_per_deg
    edges_lo, edges_hi = np.array([s, w]), np.array([n, e])
    centre = np.clip(
        centre,
        np.minimum(edges_lo + half, 0.5 * (edges_lo + edges_hi)),
        np.maximum(edges_hi - half, 0.5 * (edges_lo + edges_hi)),
    )
    lim_lo, lim_hi = np.maximum(centre - half, edges_lo), np.minimum(centre + half, edges_hi)
    ax.set_ylim(lim_lo[0], lim_hi[0])
    ax.set_xlim(lim_lo[1], lim_hi[1])


def plot_route(truth: Truth, terrain_map: terrain.TerrainMap, waypoints=None, title="route"):
    """The truth route over the hillshaded map: start, direction arrows and numbered
    waypoints (`waypoints` = (lat, lon) radian arrays), a scale bar and the height scale."""
    from matplotlib.cm import ScalarMappable

    fig = Figure(figsize=(8.0, 6.5), layout="constrained")
    ax = fig.add_subplot()
    norm = terrain.draw_hillshade(ax, terrain_map)
    _draw_route(ax, truth, waypoints, arrows=8)
    lat, lon = np.rad2deg(np.asarray(truth.lat)), np.rad2deg(np.asarray(truth.lon))
    _limits(ax, lat, lon, terrain_map)
    _scale_bar(ax, float(np.mean(lat)))
    ax.legend(loc="upper right", fontsize="small")
    ax.set_title(title)
    fig.colorbar(ScalarMappable(norm, "gist_earth"), ax=ax, shrink=0.8, label="height (m)")
    return fig


def plot_pitch(truth: Truth, max_pitch_deg=None, ax=None):
    """Pitch angle over time (paper Fig. 8), with the +-limit lines when given."""
    fig, ax = _axes(ax)
    ax.plot(np.asarray(truth.time_s), np.degrees(np.asarray(truth.euler)[:, 1]), lw=0.8)
    if max_pitch_deg is not None:
        for sign in (-1, 1):
            ax.axhline(sign * max_pitch_deg, color="crimson", ls="--", lw=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("pitch (deg)")
    ax.set_title("vehicle pitch angle")
    ax.grid(alpha=0.3)
    return fig


def plot_terrain_profile(truth: Truth, terrain_map: terrain.TerrainMap, sensor_height_m, ax=None):
    """Terrain height under the track over time (paper Fig. 7): the ground the vehicle
    drives on (h - sensor height) and the map's bilinear height there."""
    fig, ax = _axes(ax)
    t = np.asarray(truth.time_s)
    ax.plot(t, np.asarray(truth.h) - sensor_height_m, lw=1.0, label="ground under the vehicle")
    map_h, _ = terrain.height(terrain_map, truth.lat, truth.lon)
    ax.plot(t, np.asarray(map_h), lw=0.8, ls="--", label="map (bilinear)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("terrain height (m)")
    ax.set_title("terrain height profile")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    return fig


def scenario_figures(truth: Truth, terrain_map: terrain.TerrainMap, cfg: ScenarioConfig, out_dir, fmt="png"):
    """Save the route (trajectory), pitch and terrain_profile figures into `out_dir`; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in (
        ("trajectory", plot_route(truth, terrain_map, waypoints_geodetic(cfg, terrain_map))),
        ("pitch", plot_pitch(truth, cfg.max_pitch_deg)),
        ("terrain_profile", plot_terrain_profile(truth, terrain_map, cfg.sensor_height_m)),
    ):
        paths.append(out / f"{name}.{fmt}")
        fig.savefig(paths[-1], dpi=120)
    return paths


# --- results figures -------------------------------------------------------------------


def plot_cep_histogram(res, ax=None, bins=20):
    """Histogram of the final horizontal (CEP) errors of all tracks (paper Fig. 4)."""
    fig, ax = _axes(ax)
    radial = np.hypot(res.pos_err[:, -1, 0], res.pos_err[:, -1, 1])
    ax.hist(radial, bins=bins, color="steelblue", edgecolor="white")
    for q, ls in ((0.5, "-"), (0.9, "--")):
        ax.axvline(
            np.quantile(radial, q), color="k", ls=ls, lw=0.9, label=f"CEP{int(q * 100)} {np.quantile(radial, q):.0f} m"
        )
    ax.set_xlabel("final horizontal error (m)")
    ax.set_ylabel("tracks")
    ax.set_title(f"final CEP error, {radial.size} tracks")
    ax.legend(fontsize="small")
    return fig


def plot_error_envelope(res, axis=0, ax=None, converged_only=True):
    """One position-error axis (0 north, 1 east, 2 down) against time for every track, with
    the filter's mean 3-sigma envelope (paper Figs. 5, 6, 9, 10) and 3 x the posterior
    Cramér–Rao bound."""
    fig, ax = _axes(ax)
    name = ("north", "east", "down")[axis]
    keep = res.converged if converged_only and res.converged.any() else np.ones_like(res.converged)
    err = res.pos_err[keep, :, axis]
    three_sigma = 3.0 * res.pos_sigma[keep, :, axis].mean(axis=0)
    ax.plot(res.time_s, err.T, lw=0.4, alpha=0.5, color="steelblue")
    ax.plot(res.time_s, three_sigma, color="crimson", lw=1.2, label="filter 3-sigma (mean)")
    ax.plot(res.time_s, -three_sigma, color="crimson", lw=1.2)
    if res.bound is not None:
        bound = 3.0 * res.bound.pos_sigma[:, axis]
        ax.plot(res.time_s, bound, color="black", lw=1.0, ls="--", label="3 x PCRB (any estimator)")
        ax.plot(res.time_s, -bound, color="black", lw=1.0, ls="--")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{name} error (m)")
    which = "converged tracks" if converged_only else "all tracks"
    ax.set_title(f"{name} position error, {err.shape[0]} {which}")
    ax.legend(fontsize="small", loc="upper right")
    ax.grid(alpha=0.3)
    return fig


def plot_horizontal_comparison(runs, ax=None):
    """Horizontal position error against time of several runs, `runs` = [(label, results
    file)]: the rms over all tracks (diverged ones included) and the median, with the
    horizontal PCRB of each run (dashed) where it has one."""
    fig, ax = _axes(ax, figsize=(8.0, 4.5))
    for k, (label, res) in enumerate(runs):
        horizontal = np.hypot(res.pos_err[..., 0], res.pos_err[..., 1])
        color = f"C{k}"
        ax.plot(res.time_s, np.sqrt(np.mean(horizontal**2, axis=0)), color=color, lw=1.4, label=f"{label}: rms")
        ax.plot(res.time_s, np.median(horizontal, axis=0), color=color, lw=0.9, ls=":", label=f"{label}: median")
        if res.bound is not None:
            pcrb = np.hypot(res.bound.pos_sigma[:, 0], res.bound.pos_sigma[:, 1])
            ax.plot(res.time_s, pcrb, color=color, lw=0.9, ls="--", label=f"{label}: PCRB")
    ax.set_yscale("log")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("horizontal position error (m)")
    ax.set_title(f"horizontal error, {runs[0][1].pos_err.shape[0]} tracks per run")
    ax.legend(fontsize="small")
    ax.grid(alpha=0.3, which="both")
    return fig


# TERCOM fix outcomes: accepted, rejected by the first failed check (tan.TercomChecks
# order), or passed every check and refused by the filter's innovation gate.
FIX_OUTCOMES = ("accepted", *(f"rejected: {c}" for c in tan.TercomChecks._fields), "rejected: filter gate")
# marker, colour and what the check means, per outcome
_OUTCOME_STYLE = (
    ("o", "limegreen", "used by the filter"),
    ("x", "tab:cyan", "profile not yet full"),
    ("x", "black", "search area off the map"),
    ("x", "tab:purple", "best match on the search edge"),
    ("x", "darkorange", "second-best match too close"),
    ("x", "saddlebrown", "profile too smooth"),
    ("x", "deeppink", "ill-conditioned correlation peak"),
    ("x", "red", "too far from the estimate (TERCOM gate)"),
    ("x", "magenta", "refused by the filter's innovation gate"),
)


def fix_outcomes(res, config):
    """Outcome of every fix [N, B] as an index into FIX_OUTCOMES, -1 where no fix was
    attempted (outside config.aiding.tercom or past the run's end)."""
    t = res.fix_time_s
    windows = [metrics.window_mask(t, w) for w in config.aiding.tercom]
    attempted = np.any(windows, axis=0) & (t <= res.time_s[-1]) if windows else np.zeros(t.shape, bool)
    checks = np.asarray(res.fix_checks, bool)
    first_failed = 1 + np.argmin(checks, axis=-1)
    code = np.where(res.fix_accepted, 0, np.where(checks.all(axis=-1), len(FIX_OUTCOMES) - 1, first_failed))
    return np.where(attempted, code, -1)


def _geodetic_deg(lat, lon, h, d_ne):
    """(lat, lon) in degrees of the points offset d_ne [..., 2] (m, north / east) from (lat, lon, h)."""
    d = np.concatenate([d_ne, np.zeros(d_ne.shape[:-1] + (1,))], axis=-1)
    la, lo, _ = earth.ned_offset_to_geodetic(lat, lon, h, d)
    return np.rad2deg(np.asarray(la)), np.rad2deg(np.asarray(lo))


def _fix_positions(res, outcome, lat_t, lon_t, h_t, est_lat, est_lon):
    """(lat, lon) in degrees [n, B] of the fixes of the n shown tracks: accepted ones where
    TERCOM put the vehicle, the others at the estimate (before the fix) they would have corrected."""
    n = est_lat.shape[0]
    k = np.clip(np.searchsorted(res.time_s, res.fix_time_s - 1e-9), 0, res.time_s.size - 1)  # block ends
    fix_lat, fix_lon = _geodetic_deg(lat_t[k], lon_t[k], h_t[k], np.nan_to_num(res.fix_err[:n]))
    at_est = outcome[:n] != 0
    return np.where(at_est, est_lat[:, k], fix_lat), np.where(at_est, est_lon[:, k], fix_lon)


def _draw_zoom(zoom, ax, res, est_lat, est_lon, lat_t, lon_t, terrain_map, keep):
    """Zoom `zoom` onto the epoch where the kept tracks' estimates spread most (rms distance
    from their mean), mark those estimates and the truth, and frame it in `ax`."""
    c = np.cos(np.deg2rad(np.mean(est_lat)))
    k = int(np.argmax(np.sqrt(np.var(est_lat[keep], axis=0) + np.var(est_lon[keep] * c, axis=0))))
    lat_k, lon_k = np.rad2deg(lat_t[k]), np.rad2deg(lon_t[k])
    spacing = float(np.max(np.asarray(terrain_map.spacing_m)))
    _limits(zoom, np.r_[est_lat[keep, k], lat_k], np.r_[est_lon[keep, k], lon_k], terrain_map, 0.4, 8 * spacing, 1.0)
    zoom.plot(est_lon[keep, k], est_lat[keep, k], ".", color="white", mec="tab:blue", ms=7, zorder=5)
    zoom.plot(lon_k, lat_k, "*", color="yellow", mec="black", ms=13, zorder=6)
    zoom.set_title(f"zoom: the estimates at t = {res.time_s[k]:.0f} s (dots) and the truth (star)", fontsize="medium")
    zoom.set(xticks=[], yticks=[], xlabel="", ylabel="")
    (x0, x1), (y0, y1), (zx0, zx1), (zy0, zy1) = ax.get_xlim(), ax.get_ylim(), zoom.get_xlim(), zoom.get_ylim()
    ax.set_xlim(min(x0, zx0), max(x1, zx1))  # the zoomed window inside the main view
    ax.set_ylim(min(y0, zy0), max(y1, zy1))
    ax.indicate_inset_zoom(zoom, edgecolor="black", alpha=0.9)


def _map_legend(fig, outcome, diverged):
    """The legend below the map: route, tracks, and the fix outcomes that occur, counted over all tracks."""
    from matplotlib.lines import Line2D

    counts = np.bincount(outcome[outcome >= 0].ravel(), minlength=len(FIX_OUTCOMES))
    handles = [
        Line2D([], [], color="black", lw=1.2, label="truth route"),
        Line2D([], [], color="tab:blue", lw=1.0, label=f"estimate, converged ({int((~diverged).sum())} shown)"),
        Line2D([], [], color="red", lw=1.0, label=f"estimate, diverged ({int(diverged.sum())} shown)"),
    ]
    handles += [
        Line2D(
            [], [], marker=mk, color=c, ls="none", ms=5, mew=1.3, label=f"fix {FIX_OUTCOMES[i]}: {why} ({counts[i]})"
        )
        for i, (mk, c, why) in enumerate(_OUTCOME_STYLE)
        if counts[i]
    ]
    fig.legend(handles=handles, loc="outside lower center", ncols=3, fontsize="small", frameon=False)


def plot_map(res, config=None, truth=None, terrain_map=None, n_tracks=20, title=None):
    """The map view of a run: hillshade, the truth route with its waypoints, the estimated
    positions of the first `n_tracks` tracks (diverged ones in red), their TERCOM fix
    attempts coloured by outcome (FIX_OUTCOMES; accepted fixes where TERCOM put them,
    rejected ones at the estimate they would have corrected), and beside it a zoom where
    the estimates of the converged shown tracks spread most (all shown ones if none
    converged). The legend counts the outcomes over all tracks.

    `config`, `truth`, `terrain_map` default to the stored config and its rebuilt truth.
    """
    from tanjax.engine import simulate_truth

    config = config or res.config()
    if truth is None or terrain_map is None:
        world = simulate_truth(config)
        truth, terrain_map = world.truth, world.terrain_map
    idx = np.rint(res.time_s / float(truth.dt)).astype(int)  # truth samples at the output epochs
    lat_t, lon_t, h_t = (np.asarray(a)[idx] for a in (truth.lat, truth.lon, truth.h))
    n = min(n_tracks, res.pos_err.shape[0])
    est_lat, est_lon = _geodetic_deg(lat_t, lon_t, h_t, res.pos_err[:n, :, :2])
    diverged = ~np.asarray(res.converged[:n], bool)
    outcome = fix_outcomes(res, config)
    fix_lat, fix_lon = _fix_positions(res, outcome, lat_t, lon_t, h_t, est_lat, est_lon)

    fig = Figure(figsize=(13.0, 6.2), layout="constrained")
    ax, zoom = fig.subplots(1, 2, width_ratios=(1.45, 1.0))
    for a in (ax, zoom):
        terrain.draw_hillshade(a, terrain_map, cmap="gray", alpha=0.7)
        for i in np.argsort(diverged, kind="stable"):  # diverged tracks on top
            color, lw = ("red", 1.0) if diverged[i] else ("tab:blue", 0.7)
            a.plot(est_lon[i], est_lat[i], color=color, lw=lw, alpha=0.75, zorder=2, gid=f"track {i}")
        _draw_route(a, truth, waypoints_geodetic(config.scenario, terrain_map), arrows=6 if a is ax else 0)
        for code in (*range(1, len(FIX_OUTCOMES)), 0):  # accepted fixes on top
            marker, color, _ = _OUTCOME_STYLE[code]
            m = outcome[:n] == code
            a.plot(fix_lon[m], fix_lat[m], marker, color=color, ms=4.5, mew=1.3, ls="none", zorder=4, gid=f"fix {code}")
    lat_deg = np.r_[np.rad2deg(np.asarray(truth.lat)), est_lat.ravel()]
    lon_deg = np.r_[np.rad2deg(np.asarray(truth.lon)), est_lon.ravel()]
    _limits(ax, lat_deg, lon_deg, terrain_map, margin=0.05)
    _draw_zoom(
        zoom, ax, res, est_lat, est_lon, lat_t, lon_t, terrain_map, ~diverged if (~diverged).any() else np.ones(n, bool)
    )
    for a in (ax, zoom):
        _scale_bar(a, float(np.mean(a.get_ylim())))
    _map_legend(fig, outcome, diverged)
    n_all, n_div = res.pos_err.shape[0], int((~np.asarray(res.converged, bool)).sum())
    default = f"{n} of {n_all} tracks shown, {n_div} of {n_all} diverged; fix attempts of all tracks counted"
    ax.set_title(title or default, fontsize="medium")
    return fig


def results_figures(res, out_dir, stem, fmt="png"):
    """The report figures of one results file: CEP histogram, N/E/D error envelopes, the map
    view, and the scenario's pitch and terrain profile (the truth is rebuilt from the stored
    config)."""
    from tanjax.engine import simulate_truth

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs = [("cep_histogram", plot_cep_histogram(res))]
    figs += [(f"{n}_error", plot_error_envelope(res, i)) for i, n in enumerate(("north", "east", "down"))]
    cfg = res.config()
    world = simulate_truth(cfg)
    truth, terrain_map, ground = world.truth, world.terrain_map, world.ground
    figs += [
        ("map", plot_map(res, cfg, truth, terrain_map)),
        ("pitch", plot_pitch(truth, cfg.scenario.max_pitch_deg)),
        ("terrain_profile", plot_terrain_profile(truth, ground, cfg.scenario.sensor_height_m)),
    ]
    paths = []
    for name, fig in figs:
        paths.append(out / f"{stem}_{name}.{fmt}")
        fig.savefig(paths[-1], dpi=120)
    return paths
