"""Generated over the whole config schema: for every numeric key of every section, the
values 0, -1, NaN, +inf, -inf and 10x its maximum, each through `tanjax run` in-process on a
2-track, 10 s run: it either runs (a readable results file) or exits 2 with one line naming
the config and nothing written. Then damaged files of every format (config, sweep, maps
.h5 / .tif / .dt2, truth, results, part files), each truncated and corrupt: one line,
exit status 2, nothing written.

Rejected values stop in validation, before any engine work. An accepted value whose
programs have the base config's compiled shape (schedule, TERCOM parameters, input
shapes) runs the whole `tanjax run`, sharing the one compile (`engine.programs` is cached);
the few that change the static shape (TERCOM parameters are static) are built and their
block program traced and lowered, not compiled, which keeps the suite to one compile.
"""

import math
import re

import jax
import numpy as np
import pytest
import rasterio
from rasterio.transform import Affine

from tanjax import cli, config, engine, io, simulate_truth, terrain

TEN_S = """
[terrain]
source = "fractal"
size_km = 6.0
cell_m = 30.0
sigma_t_m = 60.0
correlation_length_m = 800.0
seed = 3

[scenario]
waypoint_frame = "north_east_m"
waypoints = [[0.0, -1000.0], [0.0, 1000.0]]
loop = false
duration_s = 10.0
imu_rate_hz = 20.0
tercom_margin_m = 300.0

[tercom]
profile_length = 5
fix_interval_samples = 5
window_cells = 6
exclusion_cells = 2

[aiding]
baro = [[0.0, 10.0]]
odometer = [[0.0, 10.0]]
nonholonomic = [[0.0, 10.0]]
gps = [[0.0, 5.0]]
tercom = [[5.0, 10.0]]

[monte_carlo]
n_tracks = 2
seed = 4
"""

BAD_VALUES = (0, -1, math.nan, math.inf, -math.inf, "10x max")
# A list key's value with the bad number as its first element (the rest of its base value).
LIST_BASES = {
    "scenario.waypoints": lambda v: [[v, -1000.0], [0.0, 1000.0]],
    "scenario.waypoint_origin_deg": lambda v: [v, -84.25],
    "output.stats_window_s": lambda v: [v, 10.0],
}
WINDOW = lambda v: [[v, 10.0]]  # aiding.* windows


def _toml(v):
    if isinstance(v, list):
        return "[" + ", ".join(_toml(x) for x in v) + "]"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(v)


def _cases():
    cases = []
    for section, f, leaf in config.numeric_fields():
        key = f"{section}.{f.name}"
        for bad in BAD_VALUES:
            v = 10 * f.metadata["max"] if bad == "10x max" else bad
            v = float(v) if leaf is float else v  # an int key keeps NaN / inf as floats: rejected as not an integer
            if section == "aiding":
                v = WINDOW(v)
            elif key in LIST_BASES:
                v = LIST_BASES[key](v)
            cases.append((key, _toml(v)))
    return cases


CASES = _cases()


@pytest.fixture(scope="module")
def ten_s(tmp_path_factory):
    p = tmp_path_factory.mktemp("schema") / "ten_s.toml"
    p.write_text(TEN_S)
    return p


def _one_line_exit_2(argv, out_dir, capsys, *names):
    """Run argv; assert exit 2, one `tanjax: error:` line naming each of `names`, and an
    empty out_dir. Returns the line."""
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tanjax: error: "), captured.err
    for name in names:
        assert str(name) in lines[0], (name, lines[0])
    assert list(out_dir.iterdir()) == []
    return lines[0]


def test_every_numeric_key_is_bounded():
    """The schema the generated cases rely on: every numeric key has a lower and an upper bound."""
    unbounded = [
        f"{s}.{f.name}"
        for s, f, _ in config.numeric_fields()
        if not ({"min", "above"} & set(f.metadata) and "max" in f.metadata)
    ]
    assert unbounded == []
    assert len(CASES) == 6 * len(config.numeric_fields())


def _prepared(path, overrides=()):
    """What `tanjax run` builds before its engine runs: (config, world, programs key), or
    None for a config it refuses."""
    try:
        c = config.load_config(path, overrides)
        world = simulate_truth(c)
        schedule = engine.make_schedule(c, world.truth, world.terrain_map)
    except config.InputError:
        return None
    params = engine.build_params(c, world.terrain_map)
    shapes = jax.tree.map(np.shape, (engine.shared_inputs(c, world.truth, schedule), params))
    key = (schedule, engine.method_params(c), jax.tree.structure(shapes), jax.tree.leaves(shapes))
    return c, world, key


@pytest.fixture(scope="module")
def base_shape(ten_s):
    return _prepared(ten_s)[2]


@pytest.mark.parametrize("key, value", CASES, ids=[f"{k}={v}" for k, v in CASES])
def test_every_numeric_key_runs_or_is_one_line(ten_s, base_shape, tmp_path, capsys, key, value):
    out = tmp_path / "out"
    out.mkdir()
    prepared = _prepared(ten_s, [f"{key}={value}"])
    if prepared is not None and prepared[2] != base_shape:  # another static shape: trace and lower, no compile
        c, world, _ = prepared
        progs, shared, params = engine.compile_tracks(c, world)
        keys = engine.track_keys(c.monte_carlo.seed, 0, 2)
        state = jax.eval_shape(progs.init, keys, shared, params)
        assert progs.block.lower(state, keys, 0, shared, params) is not None
        return
    argv = ["run", str(ten_s), "--out", str(out / "r.h5"), "--quiet", "--set", f"{key}={value}"]
    status = cli.main(argv)
    captured = capsys.readouterr()
    assert (status == 0) == (prepared is not None)
    assert status in (0, 2), captured.err
    if status == 2:
        lines = captured.err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith(f"tanjax: error: {ten_s}: "), captured.err
        assert re.search(r"\b[a-z_]+\.[a-z_0-9*]+\b", lines[0].split(": ", 2)[2]), lines[0]  # names a key
        assert list(out.iterdir()) == []
    else:
        r = io.read_results(out / "r.h5")
        assert r.pos_err.shape == (2, 10, 3) and r.summary.n_tracks == 2


# --- damaged files ----------------------------------------------------------------------


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _corrupt(path):
    """Keep the first 8 bytes (a format's signature), overwrite the rest with noise."""
    data = bytearray(path.read_bytes())
    data[8:] = np.random.default_rng(0).integers(0, 256, len(data) - 8, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))


DAMAGE = {"truncated": _truncate, "corrupt": _corrupt}


def _map_file(path):
    """A small valid map file of the suffix's format (HDF5, GeoTIFF or DTED level 2)."""
    if path.suffix == ".h5":
        terrain.save_map(terrain.load_terrain(terrain.TerrainConfig(source="fractal", size_km=3.0)), path)
        return
    rows = 121 if path.suffix == ".dt2" else 50  # DTED: a 1 x 1 deg tile of 30" posts (level 0 spacing, kept small)
    d = 1 / 120 if path.suffix == ".dt2" else 1 / 1200
    heights = np.arange(rows * rows, dtype=np.int16).reshape(rows, rows) % 500
    driver = {".tif": "GTiff", ".dt2": "DTED"}[path.suffix]
    transform = Affine(d, 0, -84.0 - d / 2, 0, -d, 37.0 + d / 2)
    with rasterio.open(
        path, "w", driver=driver, width=rows, height=rows, count=1, dtype="int16", crs="EPSG:4326", transform=transform
    ) as ds:
        ds.write(heights, 1)


@pytest.mark.parametrize("damage", DAMAGE)
@pytest.mark.parametrize("suffix", [".h5", ".tif", ".dt2"])
def test_damaged_maps_are_one_line(tmp_path, capsys, suffix, damage):
    m = tmp_path / f"map{suffix}"
    _map_file(m)
    assert cli.main(["terrain", "info", str(m)]) == 0  # the undamaged file loads
    capsys.readouterr()
    DAMAGE[damage](m)
    out = tmp_path / "out"
    out.mkdir()
    _one_line_exit_2(["terrain", "info", str(m)], out, capsys, m)
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[terrain]\nsource = "file"\npath = "{m.name}"\n')
    _one_line_exit_2(["run", str(cfg), "--out", str(out / "r.h5"), "--quiet"], out, capsys, cfg, m)


@pytest.mark.parametrize("damage", DAMAGE)
def test_damaged_config_and_sweep_files_are_one_line(ten_s, tmp_path, capsys, damage):
    out = tmp_path / "out"
    out.mkdir()
    cfg = tmp_path / "c.toml"
    cfg.write_bytes(ten_s.read_bytes())
    sweep = tmp_path / "s.toml"
    sweep.write_text('base = "c.toml"\n[axes]\n"terrain.sigma_t_m" = [40.0, 60.0]\n')
    DAMAGE[damage](sweep)
    _one_line_exit_2(["sweep", str(sweep), "--out", str(out / "sweep")], out, capsys, sweep)
    DAMAGE[damage](cfg)
    _one_line_exit_2(["run", str(cfg), "--out", str(out / "r.h5"), "--quiet"], out, capsys, cfg)
    _one_line_exit_2(["scenario", str(cfg), "--out", str(out / "t.h5")], out, capsys, cfg)


@pytest.fixture(scope="module")
def written(ten_s, tmp_path_factory):
    """A results file and a truth file of the 10 s config."""
    d = tmp_path_factory.mktemp("written")
    assert cli.main(["run", str(ten_s), "--out", str(d / "r.h5"), "--quiet"]) == 0
    assert cli.main(["scenario", str(ten_s), "--out", str(d / "t.h5")]) == 0
    return d / "r.h5", d / "t.h5"


@pytest.mark.parametrize("damage", DAMAGE)
def test_damaged_results_truth_and_part_files_are_one_line(ten_s, written, tmp_path, capsys, damage):
    results, truth = (tmp_path / p.name for p in written)
    for src, dst in zip(written, (results, truth)):
        dst.write_bytes(src.read_bytes())
        DAMAGE[damage](dst)
    out = tmp_path / "out"
    out.mkdir()
    _one_line_exit_2(["report", str(results)], out, capsys, results)
    _one_line_exit_2(["report", str(results), "--figures", str(out / "figs")], out, capsys, results)
    with pytest.raises(io.FileFormatError, match=re.escape(str(truth))) as e:
        io.read_truth(truth)
    assert "\n" not in str(e.value)
    index = tmp_path / "sweep" / "index.csv"
    index.parent.mkdir()
    index.write_bytes(b"point,n_tracks,file\n" + bytes(range(128, 256)))
    _one_line_exit_2(["report", "--sweep", str(index.parent)], out, capsys, index)
    # a damaged part file under the results name: --resume refuses it in one line
    part = out / ".r.h5.part"
    part.write_bytes(results.read_bytes())
    assert cli.main(["run", str(ten_s), "--out", str(out / "r.h5"), "--quiet", "--resume"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and str(part) in lines[0]
    assert sorted(p.name for p in out.iterdir()) == [part.name]  # left as it was, nothing else written
