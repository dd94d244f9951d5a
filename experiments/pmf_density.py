"""Figure: the point-mass filter's density on the map at chosen block ends of one track
(hillshade, the density, truth, INS, and the density's modes).

    python experiments/pmf_density.py [CONFIG] [--blocks 1,4,8] [--track 0] [--out results/pmf_density.png]

Runs the config's first two tracks with tan.method = "pmf" block by block through the
engine's programs and draws track `--track`'s grid after each chosen block (after a
hand-over the grid has restarted from the filter's posterior: the title says so).
Default config: configs/table2/terrain1_low_imu.toml.
"""

import argparse
from pathlib import Path

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LightSource  # noqa: E402

import tanjax  # noqa: E402
from tanjax import earth, engine  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def modes(p, floor=0.02):
    """Grid indices of local maxima (>= their 8 neighbours) holding >= floor of the peak."""
    q = np.pad(p, 1, constant_values=-np.inf)
    n = p.shape[0]
    is_max = p >= floor * p.max()
    for a in range(3):
        for b in range(3):
            if (a, b) != (1, 1):
                is_max &= p >= q[a : a + n, b : b + n]
    return np.argwhere(is_max)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config", nargs="?", default=str(ROOT / "configs" / "table2" / "terrain1_low_imu.toml"))
    ap.add_argument("--blocks", default="1,4,8")
    ap.add_argument("--track", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "results" / "pmf_density.png"))
    a = ap.parse_args()
    cfg = tanjax.load_config(a.config, ["tan.method=pmf"])
    world = engine.simulate_truth(cfg)
    progs, shared, params = engine.compile_tracks(cfg, world)
    keys = engine.track_keys(cfg.monte_carlo.seed, 0, 2)
    state = progs.init(keys, shared, params)
    wanted = [int(b) for b in a.blocks.split(",")]
    m = world.terrain_map
    H = np.asarray(m.heights)
    fig, axes = plt.subplots(1, len(wanted), figsize=(5 * len(wanted), 5))
    axes = np.atleast_1d(axes)
    panel = 0
    for b in range(max(wanted) + 1):
        state, out = progs.block(state, keys, b, shared, params)
        if b not in wanted:
            continue
        # the grid after the block: the posterior when no fix was handed over, else the
        # filter's posterior that restarted it (the title says which)
        used = bool(np.asarray(out.fix.accepted)[a.track])
        g = jax.tree.map(lambda x: np.asarray(x)[a.track], state.pmf.grid)
        n = g.p.shape[0]
        k = np.arange(n) - n // 2
        r_m, r_n = (float(x) for x in earth.radii(g.lat))
        lat = g.lat + k * g.spacing[0] / r_m
        lon = g.lon + k * g.spacing[1] / (r_n * np.cos(g.lat))
        rows, cols = (lat - float(m.lat0)) / float(m.dlat), (lon - float(m.lon0)) / float(m.dlon)
        r0, r1 = int(max(rows.min() - 5, 0)), int(min(rows.max() + 5, H.shape[0] - 1))
        c0, c1 = int(max(cols.min() - 5, 0)), int(min(cols.max() + 5, H.shape[1] - 1))
        ax = axes[panel]
        panel += 1
        shade = LightSource(azdeg=315, altdeg=45).hillshade(H[r0 : r1 + 1, c0 : c1 + 1], vert_exag=3)
        ax.imshow(shade, cmap="gray", origin="lower", extent=(c0, c1, r0, r1))
        ax.pcolormesh(cols, rows, np.ma.masked_less(g.p, 1e-6 * g.p.max()), cmap="magma", alpha=0.6, shading="nearest")
        t = jax.tree.map(lambda x, b=b: np.asarray(x)[b, -1, -1], shared.epochs.truth)
        nav = jax.tree.map(lambda x: np.asarray(x)[a.track], state.estimate.nav)
        ax.plot(
            (t.lon - float(m.lon0)) / float(m.dlon), (t.lat - float(m.lat0)) / float(m.dlat), "c*", ms=14, label="truth"
        )
        ax.plot(
            (nav.lon - float(m.lon0)) / float(m.dlon),
            (nav.lat - float(m.lat0)) / float(m.dlat),
            "w^",
            ms=9,
            label="INS",
        )
        for i, j in modes(g.p):
            ax.plot(cols[j], rows[i], "go", mfc="none", ms=10)
        tv = np.asarray(out.fix.tan)[a.track, 5]
        ax.set_title(f"block {b} (t = {engine.fix_times(progs.schedule)[b]:.0f} s): TV {tv:.2f}, handed over {used}")
        ax.set_xlabel("map column (east)")
        ax.set_ylabel("map row (north)")
        ax.legend(loc="upper right", fontsize=8)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(a.out, dpi=110)
    print(a.out)


if __name__ == "__main__":
    main()
