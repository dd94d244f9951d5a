"""Parameter sweeps: a base config, axes of config keys, one results file per point.

A sweep file (TOML)::

    base = "../quickstart.toml"               # relative to the sweep file
    mode = "grid"                             # every combination; "zip": the i-th values together
    [axes]
    "imu.grade" = ["paper_low", "tactical"]   # or: [axes.imu] grade = [...]
    "terrain.sigma_t_m" = [10, 20, 40]
    [set]                                     # applied to every point
    "terrain.source" = "fractal"

A point's config is the base with [set] and then its axis values applied as `--set`
overrides, validated like any config. Points whose programs have one compiled shape
(same schedule, TERCOM parameters and array shapes) form a group; a group runs in batches
of points through `engine.programs(..., points=True)`, one compile for all of them, with the
point-stacked `Shared` / `Params` as traced inputs and at most
`monte_carlo.chunk_size x devices` tracks (points x tracks) in flight. Every point runs
the same track keys as a single `engine.run` (common random numbers), chunked and spread
over the devices the same way (`engine.chunks`), so its results are those of the single
run (to round-off: the points-batched program is compiled separately).

The sweep directory:

    DIR/points/<id>.h5   one "tanjax.results" file per point, written atomically
    DIR/index.csv        one row per finished point (rewritten atomically after each one):
                         axis values, summary statistics, the terrain's measured roughness

A rerun of the same sweep skips the points whose file exists with the same config, seed
and track count, and refuses (ConfigError) a file whose stored run differs: a finished
point is never rewritten.

Roughness (sigma_T, sigma_Z, sigma_Z over the area) is measured on the point's map along
the standard profile of `tanjax.terrain.roughness` (the west -> east line through the map
centre), not along the vehicle's ground track: the terrain package has no ground-track
measure, and the standard profile is the same for every point on one map.
"""

from tanjax.sweep._file import MODES, Point, Sweep, expand, load_sweep
from tanjax.sweep._index import (
    INDEX,
    METRICS,
    POINTS_DIR,
    ROUGHNESS,
    index_table,
    read_index,
    report,
    save_figures,
    sweep_figures,
)
from tanjax.sweep._run import run_sweep

__all__ = [
    "INDEX",
    "METRICS",
    "MODES",
    "POINTS_DIR",
    "ROUGHNESS",
    "Point",
    "Sweep",
    "expand",
    "index_table",
    "load_sweep",
    "read_index",
    "report",
    "run_sweep",
    "save_figures",
    "sweep_figures",
]
