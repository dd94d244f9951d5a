"""Figures (matplotlib, no pyplot: Agg-backed Figures that show inline in notebooks and
save headless; a function given an Axes draws into it).

Scenario figures: the trajectory over the hillshaded map with its waypoints (drawn by
`tanjax.terrain.plot_terrain`), the pitch angle over time (paper Fig. 8) and the terrain
profile under the track (paper Fig. 7).
"""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from tanjax import terrain
from tanjax.scenario import ScenarioConfig, Truth, waypoints_geodetic


def _axes(ax, figsize=(7.0, 4.0)):
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def plot_trajectory(truth: Truth, terrain_map: terrain.TerrainMap, path, waypoints=None, title="trajectory"):
    """Save the truth track over the hillshaded map; `waypoints` = (lat, lon) radian arrays."""
    terrain.plot_terrain(terrain_map, path, track=(truth.lat, truth.lon), waypoints=waypoints, title=title)
    return Path(path)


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
    """Save trajectory, pitch and terrain_profile figures into `out_dir`; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [plot_trajectory(truth, terrain_map, out / f"trajectory.{fmt}", waypoints_geodetic(cfg, terrain_map))]
    for name, fig in (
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
    the filter's mean 3-sigma envelope (paper Figs. 5, 6, 9, 10)."""
    fig, ax = _axes(ax)
    name = ("north", "east", "down")[axis]
    keep = res.converged if converged_only and res.converged.any() else np.ones_like(res.converged)
    err = res.pos_err[keep, :, axis]
    three_sigma = 3.0 * res.pos_sigma[keep, :, axis].mean(axis=0)
    ax.plot(res.time_s, err.T, lw=0.4, alpha=0.5, color="steelblue")
    ax.plot(res.time_s, three_sigma, color="crimson", lw=1.2, label="filter 3-sigma (mean)")
    ax.plot(res.time_s, -three_sigma, color="crimson", lw=1.2)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(f"{name} error (m)")
    which = "converged tracks" if converged_only else "all tracks"
    ax.set_title(f"{name} position error, {err.shape[0]} {which}")
    ax.legend(fontsize="small", loc="upper right")
    ax.grid(alpha=0.3)
    return fig


def results_figures(res, out_dir, stem, fmt="png"):
    """The report figures of one results file: CEP histogram, N/E/D error envelopes, and the
    scenario's pitch and terrain profile (the truth is rebuilt from the stored config)."""
    import tomllib

    from tanjax import config as config_mod
    from tanjax.engine import simulate_truth

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figs = [("cep_histogram", plot_cep_histogram(res))]
    figs += [(f"{n}_error", plot_error_envelope(res, i)) for i, n in enumerate(("north", "east", "down"))]
    cfg = config_mod.from_dict(tomllib.loads(res.config_text), source=f"{stem} (stored config)")
    truth, terrain_map = simulate_truth(cfg)
    figs += [
        ("pitch", plot_pitch(truth, cfg.scenario.max_pitch_deg)),
        ("terrain_profile", plot_terrain_profile(truth, terrain_map, cfg.scenario.sensor_height_m)),
    ]
    paths = []
    for name, fig in figs:
        paths.append(out / f"{stem}_{name}.{fmt}")
        fig.savefig(paths[-1], dpi=120)
    return paths
