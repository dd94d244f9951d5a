"""Sweeps: grid / zip expansion and its errors, point-batched runs against single runs,
resume after an interruption, the refusal to overwrite, the report and the notebook.

Every run here has one compiled shape (4 tracks, 180 s at 20 Hz on a 9 km fractal map,
TERCOM on), so the module compiles the single-run program once and the point-batched
program once; the sweep and the resumed sweep run their points in batches of chunk_size 4 x
devices / 4 tracks per call (one point on the suite's one device, tests/conftest.py; on two
devices two, the resumed sweep's 3 pending points then two batches of two, the last padded),
all with the same compile.
"""

import os
import re
import shutil
from pathlib import Path

import h5py
import jax
import nbclient
import nbformat
import numpy as np
import pytest

import tanjax
from tanjax import cli, engine, io, provenance, sweep, terrain
from tanjax.config import ConfigError, load_config

ROOT = Path(__file__).resolve().parents[1]

BASE = """
[terrain]
source = "fractal"
sigma_t_m = 40.0
correlation_length_m = 400.0
size_km = 9.0
cell_m = 30.0
seed = 1

[scenario]
waypoint_frame = "north_east_m"
waypoints = [[-1500.0, -1500.0], [-1500.0, 1500.0], [1500.0, 1500.0], [1500.0, -1500.0]]
duration_s = 180.0
imu_rate_hz = 20.0

[tercom]
profile_length = 64
fix_interval_samples = 32
window_from_sigma = false

[aiding]
odometer = [[0.0, 180.0]]
baro = [[0.0, 180.0]]
tercom = [[0.0, 180.0]]

[monte_carlo]
n_tracks = 4
chunk_size = 4
"""

SWEEP_22 = """
base = "base.toml"
mode = "grid"

[axes]
"imu.grade" = ["paper_low", "paper_high"]

[axes.terrain]
sigma_t_m = [30.0, 60.0]
"""

SERIES = ("pos_err", "vel_err", "att_err", "pos_sigma", "vel_sigma", "att_sigma")


def write(directory, name, text):
    path = Path(directory) / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sweep_configs")
    write(d, "base.toml", BASE)
    write(d, "grid.toml", SWEEP_22)
    return d


@pytest.fixture(scope="module")
def swept(base_dir, tmp_path_factory):
    """The 2 x 2 sweep, run once to completion."""
    out = tmp_path_factory.mktemp("sweep") / "out"
    assert sweep.run_sweep(base_dir / "grid.toml", out) == 0
    return out


@pytest.fixture(scope="module")
def singles(base_dir):
    """The four points as single engine.run calls (point order: grade slowest)."""
    runs = []
    for grade in ("paper_low", "paper_high"):
        for sigma in (30.0, 60.0):
            c = load_config(base_dir / "base.toml", [f'imu.grade="{grade}"', f"terrain.sigma_t_m={sigma}"])
            runs.append(tanjax.run(c))
    return runs


# --- expansion -----------------------------------------------------------------------


def test_grid_expansion_order_nested_keys_and_set(base_dir, tmp_path):
    write(tmp_path, "base.toml", BASE)
    path = write(
        tmp_path,
        "g.toml",
        """
        base = "base.toml"
        [axes]
        "imu.grade" = ["paper_low", "paper_high", "tactical"]
        [axes.terrain]
        sigma_t_m = [20, 40]
        [set]
        "output.divergence_m" = 250.0
        filter.rate_hz = 2.0
    """,
    )
    points = sweep.expand(sweep.load_sweep(path))
    assert [p.id for p in points] == [f"p{i:03d}" for i in range(6)]
    grades = [p.values["imu.grade"] for p in points]
    assert grades == ["paper_low"] * 2 + ["paper_high"] * 2 + ["tactical"] * 2  # first axis slowest
    assert [p.values["terrain.sigma_t_m"] for p in points] == [20, 40] * 3
    for p in points:
        c = p.config
        assert (c.imu.grade, c.terrain.sigma_t_m) == (p.values["imu.grade"], p.values["terrain.sigma_t_m"])
        assert c.output.divergence_m == 250.0 and c.filter.rate_hz == 2.0
        assert isinstance(c.terrain.sigma_t_m, float)  # validated like a config: int -> float
        # the same config (and stored text) as a single run with the equivalent --set
        single = load_config(
            tmp_path / "base.toml",
            [
                "output.divergence_m=250.0",
                "filter.rate_hz=2.0",
                f'imu.grade="{c.imu.grade}"',
                f"terrain.sigma_t_m={p.values['terrain.sigma_t_m']}",
            ],
        )
        assert c.text == single.text and c.imu == single.imu and c.terrain == single.terrain
        assert Path(c.base_dir) == tmp_path  # relative paths in the base resolve from the base
    # extra overrides (as --set) reach every point; an axis cannot be overridden
    more = sweep.expand(sweep.load_sweep(path), ["monte_carlo.n_tracks=8", "output.divergence_m=100.0"])
    assert {(p.config.monte_carlo.n_tracks, p.config.output.divergence_m) for p in more} == {(8, 100.0)}
    with pytest.raises(ConfigError, match=re.escape(f"{path}: --set 'imu.grade=\"navigation\"': imu.grade is an axis")):
        sweep.expand(sweep.load_sweep(path), ['imu.grade="navigation"'])


def test_zip_expansion_pairs_the_values(tmp_path):
    write(tmp_path, "base.toml", BASE)
    path = write(
        tmp_path,
        "z.toml",
        """
        base = "base.toml"
        mode = "zip"
        [axes]
        "imu.grade" = ["paper_low", "paper_high", "tactical"]
        "terrain.sigma_t_m" = [10.0, 20.0, 40.0]
        "terrain.seed" = [1, 2, 3]
    """,
    )
    points = sweep.expand(sweep.load_sweep(path))
    assert [(p.config.imu.grade, p.config.terrain.sigma_t_m, p.config.terrain.seed) for p in points] == [
        ("paper_low", 10.0, 1),
        ("paper_high", 20.0, 2),
        ("tactical", 40.0, 3),
    ]


@pytest.mark.parametrize(
    "body, needle",
    [
        (
            'mode = "zip"\n[axes]\n"imu.grade" = ["paper_low", "tactical"]\n"terrain.seed" = [1, 2, 3]',
            "mode = 'zip': the axes have different lengths (imu.grade: 2, terrain.seed: 3)",
        ),
        ('[axes]\n"imu.gradee" = ["paper_low"]', "axes.imu.gradee: unknown key"),
        ('[axes]\n"engine.rate" = [1]', "axes.engine.rate: unknown section 'engine'"),
        ('[axes.imu]\ngrade = ["paper_low", "bogus"]', "point p001: imu.grade = 'bogus': expected one of"),
        ('[axes]\n"terrain.sigma_t_m" = [10.0, -5.0]', "point p001: terrain.sigma_t_m = -5.0: must be >= 0.0"),
        ('[axes]\n"terrain.seed" = [1, "two"]', "point p001: terrain.seed = 'two': expected an integer"),
        ('[axes]\n"terrain.seed" = 3', "axes.terrain.seed = 3: expected a non-empty list"),
        ('[axes]\n"terrain.seed" = [1, 1]', "axes.terrain.seed = [1, 1]: repeats the value 1"),
        ('mode = "cross"\n[axes]\n"terrain.seed" = [1]', "mode = 'cross': expected one of 'grid', 'zip'"),
        ('[axes]\n"terrain.seed" = [1]\n[set]\n"terrain.seed" = 2', "set.terrain.seed: also an axis"),
        (
            '[axes]\n"terrain.seed" = [1]\n[axes.terrain]\nhurst = [0.5]\n[set]\n"terrain.hurst" = 0.6',
            "set.terrain.hurst: also an axis",
        ),
        ('[axes]\n"imu.grade" = ["tactical"]\n[axes.imu]\ngrade = ["paper_low"]', "axes.imu.grade: given twice"),
        ('[axis]\n"terrain.seed" = [1]', "axis: unknown key (known: base, mode, axes, set)"),
        ("[axes]", "[axes]: empty"),
    ],
)
def test_bad_sweep_is_one_clear_line_and_writes_nothing(tmp_path, body, needle):
    write(tmp_path, "base.toml", BASE)
    path = write(tmp_path, "bad.toml", 'base = "base.toml"\n' + body)
    with pytest.raises(ConfigError) as e:
        sweep.expand(sweep.load_sweep(path))
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and needle in msg and "\n" not in msg, msg
    out = tmp_path / "out"
    assert cli.main(["sweep", str(path), "--out", str(out), "--quiet"]) == cli.EXIT_BAD_INPUT
    assert not out.exists()


def test_missing_base_names_the_sweep_file(tmp_path):
    path = write(tmp_path, "s.toml", 'base = "nope.toml"\n[axes]\n"terrain.seed" = [1]')
    with pytest.raises(ConfigError, match="^" + re.escape(f"{path}: base = 'nope.toml': no such file")):
        sweep.load_sweep(path)


# --- running -------------------------------------------------------------------------


def test_sweep_points_equal_single_runs(swept, singles):
    """Each point's file holds the single run's tracks: the same keys (common random
    numbers) through the point-batched program.

    Not bitwise: the point-batched program is a separate XLA compilation whose fusions and
    batched 17x17 products round differently in the last bits (we measured <= 4e-13 m on
    errors of ~50 m, ~20 ulp), and the closed filter loop carries that round-off along; a
    TERCOM fix's Gauss-Newton solve amplifies its profile heights' last-bit differences by its
    condition (~1e4: 3e-13 -> 1.1e-9 m at one fix, since the heights are mapped at the fix with
    the filter's barometer estimate), and the updates after it carry the covariance's relative
    1e-11 differences into the estimate. Measured over the four points (the largest
    difference of any series): 1.4e-9 m (pos_err, the sigma_T 30 m map with the high-grade
    IMU), 1.1e-9 m for a fix's error, at most 2.3e-9 m at earlier commits. atol 1e-8 m is 4
    times the largest of these and far below any modelling change (mm); the discrete outcomes
    (accepted TERCOM fixes, convergence) must agree exactly.
    """
    axes, rows = sweep.read_index(swept)
    assert axes == ["imu.grade", "terrain.sigma_t_m"] and [r["point"] for r in rows] == ["p000", "p001", "p002", "p003"]
    accepted = 0
    for single, row in zip(singles, rows):
        res = io.read_results(swept / row["file"])
        assert res.config_text == single.config.text and res.seed == single.seed
        for name in SERIES:
            np.testing.assert_allclose(getattr(res, name), getattr(single.output, name), rtol=1e-9, atol=1e-8)
        np.testing.assert_array_equal(res.fix_accepted, single.output.fix_accepted)
        np.testing.assert_allclose(res.fix_err, single.output.fix_err, rtol=1e-9, atol=1e-8)  # NaN where no fix
        np.testing.assert_array_equal(res.converged, single.stats.converged)
        accepted += int(res.fix_accepted.sum())
        s = single.summary
        assert (row["n_tracks"], row["n_converged"]) == (s.n_tracks, s.n_converged)
        np.testing.assert_allclose(
            [row["mean_north_m"], row["mean_east_m"], row["mean_down_m"], row["cep50_m"], row["cep90_m"]],
            [*s.mean_abs_error_ned_m, s.cep50_m, s.cep90_m],
            rtol=1e-9,
        )
        w = (single.time_s >= s.window_s[0]) & (single.time_s <= s.window_s[1])
        e = single.output.pos_err[single.stats.converged][:, w]
        np.testing.assert_allclose(row["mean_horizontal_m"], np.hypot(e[..., 0], e[..., 1]).mean(), rtol=1e-9)
        # the index's rms is the point's own summary (exactly, to its printed digits), and
        # that summary is the single run's to the series' round-off (rtol 1e-9, as above)
        np.testing.assert_allclose(row["rms_horizontal_m"], np.hypot(*res.summary.rms_error_ned_m[:2]), rtol=1e-12)
        np.testing.assert_allclose(res.summary.rms_error_ned_m, s.rms_error_ned_m, rtol=1e-9)
        m = terrain.load_terrain(single.config.terrain)
        stored = io.read_provenance(swept / row["file"])
        assert stored["map_heights_sha256"] == provenance.sha256(m.heights) and len(stored["truth_sha256"]) == 64
        r = terrain.roughness(m)
        assert (row["sigma_t_m"], row["sigma_z_m"], row["sigma_z_area_m"]) == (
            r.sigma_t_m,
            r.sigma_z_m,
            r.sigma_z_area_m,
        )
    assert accepted > 0  # TERCOM fixes happen, so each point's (stacked) map is used
    # the rougher map measures rougher, and IMU grade does not change the terrain
    assert rows[1]["sigma_t_m"] > rows[0]["sigma_t_m"] and rows[2]["sigma_z_m"] == rows[0]["sigma_z_m"]


def _snapshot(directory):
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted((directory / "points").iterdir())}


def test_interrupted_sweep_resumes_without_touching_finished_points(base_dir, swept, tmp_path, monkeypatch):
    out = tmp_path / "out"
    real_finish = io.ResultsWriter.finish
    calls = []

    def finish_then_interrupt(self, results):
        calls.append(self.path.name)
        if len(calls) == 2:  # Ctrl-C while the second point's file is being completed
            raise KeyboardInterrupt
        real_finish(self, results)

    monkeypatch.setattr(io.ResultsWriter, "finish", finish_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(base_dir / "grid.toml", out)
    monkeypatch.setattr(io.ResultsWriter, "finish", real_finish)
    assert sorted(os.listdir(out / "points")) == ["p000.h5"]  # no partial files left
    assert [r["point"] for r in sweep.read_index(out)[1]] == ["p000"]
    before = _snapshot(out)

    assert sweep.run_sweep(base_dir / "grid.toml", out) == 0
    after = _snapshot(out)
    assert after["p000.h5"] == before["p000.h5"]  # same mtime, same bytes
    assert sorted(after) == ["p000.h5", "p001.h5", "p002.h5", "p003.h5"]
    for name in after:  # the same program on the same keys: bitwise the uninterrupted sweep
        a, b = io.read_results(out / "points" / name), io.read_results(swept / "points" / name)
        for field in SERIES:
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    assert (out / "index.csv").read_text() == (swept / "index.csv").read_text()

    assert sweep.run_sweep(base_dir / "grid.toml", out) == 0  # all finished: nothing runs
    assert _snapshot(out) == after
    # one compile served the sweep, the interrupted run and its resumption
    schedule = engine.make_schedule(*_first_point_inputs(base_dir))
    method = engine.method_params(load_config(base_dir / "base.toml"))
    assert engine.programs(schedule, method, points=True).block._cache_size() == len(jax.devices())  # one per device


def _first_point_inputs(base_dir):
    c = load_config(base_dir / "base.toml", ["terrain.sigma_t_m=30.0"])
    world = tanjax.simulate_truth(c)
    return c, world.truth, world.terrain_map


def test_finished_point_of_another_run_is_refused(base_dir, swept, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(swept, out)
    before = _snapshot(out)
    changed = write(base_dir, "changed.toml", SWEEP_22 + '\n[set]\n"output.divergence_m" = 250.0\n')
    with pytest.raises(ConfigError) as e:
        sweep.run_sweep(changed, out)
    msg = str(e.value)
    assert msg.startswith(f"{out / 'points' / 'p000.h5'}: finished point p000 was run with a different config")
    assert "stored: -; this sweep: output.divergence_m = 250.0" in msg and "never overwritten" in msg
    assert cli.main(["sweep", str(changed), "--out", str(out), "--quiet"]) == cli.EXIT_BAD_INPUT
    assert _snapshot(out) == before
    with h5py.File(out / "points" / "p000.h5", "r") as f:
        assert "divergence_m" not in f.attrs["config"]


# --- reporting -----------------------------------------------------------------------


def test_report_prints_the_index_and_draws_the_figures(swept, tmp_path, capsys):
    figs = tmp_path / "figs"
    assert cli.main(["report", "--sweep", str(swept), "--figures", str(figs)]) == 0
    out = capsys.readouterr().out
    table = [line for line in out.splitlines() if line.startswith("|")]
    assert len(table) == 2 + 4 and "imu.grade" in table[0] and "sigma_Z area (m)" in table[0]
    assert [c.strip() for c in table[2].split("|")[1:5]] == ["p000", "paper_low", "30.0", "4"]
    names = sorted(p.name for p in figs.iterdir())
    assert names == ["imu_grade.png", "terrain_sigma_t_m.png", "terrain_sigma_t_m_roughness.png"]
    assert all((figs / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for n in names)

    axes, rows = sweep.read_index(swept)
    drawn = sweep.sweep_figures(axes, rows)
    # against the grade: one line per sigma_t value, y = that value's points in grade order
    rate, horiz = drawn["imu_grade"].axes[:2]
    for line, sigma in zip(horiz.get_lines(), (30.0, 60.0)):
        assert line.get_label() == f"terrain.sigma_t_m = {sigma}"
        expect = [r["mean_horizontal_m"] for r in rows if r["terrain.sigma_t_m"] == sigma]
        np.testing.assert_array_equal(line.get_ydata(), expect)
        np.testing.assert_array_equal(line.get_xdata(), [0, 1])  # categorical positions
    assert [t.get_text() for t in horiz.get_xticklabels()] == ["paper_low", "paper_high"]
    np.testing.assert_array_equal(
        rate.get_lines()[0].get_ydata(), [rows[0]["convergence_rate"], rows[2]["convergence_rate"]]
    )
    # against measured roughness: x = each point's sigma_T, sigma_Z, sigma_Z area, lines per grade
    rough = drawn["terrain_sigma_t_m_roughness"].axes
    assert len(rough) == 9  # convergence, mean horizontal error, RMSE and PCRB; x three ways
    for ax, key in zip(rough[:3], sweep.ROUGHNESS):
        line = ax.get_lines()[1]
        assert line.get_label() == "imu.grade = paper_high"
        np.testing.assert_array_equal(line.get_xdata(), sorted(r[key] for r in rows[2:]))
    # the bottom row: each grade's horizontal RMSE and, dashed in the same colour, its PCRB
    lines = rough[6].get_lines()  # the RMSE of each grade, then the PCRB of each
    rmse, pcrb = lines[1], lines[3]
    assert (rmse.get_label(), pcrb.get_label()) == ("imu.grade = paper_high RMSE", "imu.grade = paper_high PCRB")
    assert pcrb.get_linestyle() == "--" and pcrb.get_color() == rmse.get_color()
    by_x = sorted(rows[2:], key=lambda r: r["sigma_t_m"])
    np.testing.assert_array_equal(rmse.get_ydata(), [r["rms_horizontal_m"] for r in by_x])
    np.testing.assert_array_equal(pcrb.get_ydata(), [r["pcrb_horizontal_m"] for r in by_x])
    assert all(0 < r["pcrb_horizontal_m"] < r["rms_horizontal_m"] for r in rows)  # the bound is below


def test_notebook_runs_on_a_sweep_directory(swept, monkeypatch):
    nb = nbformat.read(ROOT / "notebooks" / "sweeps.ipynb", as_version=4)
    monkeypatch.setenv("TANJAX_SWEEP_DIR", str(swept))  # the kernel inherits the environment
    nbclient.NotebookClient(
        nb, timeout=120, kernel_name="python3", resources={"metadata": {"path": str(ROOT / "notebooks")}}
    ).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    markdown = [o["data"]["text/markdown"] for o in outputs if "text/markdown" in o.get("data", {})]
    assert len(markdown) == 1 and markdown[0].count("\n| p00") == 4
    assert sum("image/png" in o.get("data", {}) for o in outputs) == 3 + 1  # sweep figures + best point
