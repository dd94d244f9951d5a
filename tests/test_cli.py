"""The command line as a user meets it: a run to a results file, the report, and bad
input as one line on stderr, exit status 2, nothing written."""

import functools
import importlib.util
import shutil
from pathlib import Path

import pytest

import tanjax
from tanjax import cli, io

ROOT = Path(__file__).resolve().parents[1]


def test_run_writes_a_results_file(results_file, capsys):
    back = io.read_results(results_file)
    assert back.pos_err.shape == (6, 96, 3)
    assert back.summary.n_tracks == 6


@pytest.mark.parametrize(
    "extra, on",
    [([], True), (["--no-compile-cache"], False), (["--set", "monte_carlo.compile_cache=false"], False)],
)
def test_run_verbose_names_the_compilation_cache_and_the_flag_or_the_config_switch_it_off(
    small_config_path, results_file, cache_environment, tmp_path, capsys, extra, on
):
    """With the default setting (tests/conftest.py's cache_environment): -v names the cache
    directory in use, or says it is off. The small config's programs are compiled in this
    process already (results_file), so these runs compile nothing."""
    out = tmp_path / "run.h5"
    assert cli.main(["run", str(small_config_path), "--out", str(out), "--quiet", "-v", *extra]) == 0
    where = tmp_path / "xdg" / "tanjax" / "jax"
    assert f"compilation cache: {where if on else 'off'}" in capsys.readouterr().err.splitlines()
    assert tanjax.compile_cache_dir() == (where if on else None)


def test_report_table_csv_and_figures(results_file, tmp_path, capsys):
    assert cli.main(["report", str(results_file), "--csv"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("run,tracks,converged,north_mean_m")
    assert lines[1].split(",")[1] == "6"
    assert cli.main(["report", str(results_file), "--figures", str(tmp_path / "figs")]) == 0
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert names == sorted(
        f"small_{n}.png"
        for n in ("cep_histogram", "north_error", "east_error", "down_error", "map", "pitch", "terrain_profile")
    )


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (["--set", "imu.grade=foo"], "imu.grade = 'foo'"),
        (["--set", "scenario.waypoints=[[0.0, -9000.0], [0.0, 9000.0]]"], "scenario.waypoints[0]"),
        (["--set", "filter.rate_hz=3"], "filter.rate_hz = 3"),
        (["--set", "monte_carlo.n_tracks=-1"], "monte_carlo.n_tracks = -1"),
    ],
)
def test_bad_input_is_one_line_exit_2_nothing_written(small_config_path, tmp_path, capsys, extra, fragment):
    out = tmp_path / "r.h5"
    assert cli.main(["run", str(small_config_path), "--out", str(out), "--quiet", *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and fragment in err and str(small_config_path) in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (["--coordinator", "localhost:1"], "--coordinator, --num-processes and --process-id go together"),
        (
            ["--coordinator", "localhost:1", "--num-processes", "2", "--process-id", "2"],
            "--process-id 2: must be in 0 .. 1",
        ),
    ],
)
def test_bad_multiprocess_flags_exit_2_before_anything_starts(small_config_path, tmp_path, capsys, extra, fragment):
    assert cli.main(["run", str(small_config_path), "--out", str(tmp_path / "r.h5"), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and fragment in err
    assert list(tmp_path.iterdir()) == []


def test_missing_and_foreign_files(tmp_path, capsys):
    assert cli.main(["run", str(tmp_path / "none.toml")]) == 2
    assert "none.toml: cannot read" in capsys.readouterr().err
    bogus = tmp_path / "x.h5"
    bogus.write_text("not hdf5")
    assert cli.main(["report", str(bogus)]) == 2
    assert "x.h5" in capsys.readouterr().err


def test_scenario_and_terrain_commands(small_config_path, tmp_path, capsys):
    truth = tmp_path / "truth.h5"
    assert cli.main(["scenario", str(small_config_path), "--out", str(truth)]) == 0
    assert io.read_truth(truth).f_b.shape == (96 * 50, 3)
    figs = tmp_path / "route"
    assert cli.main(["scenario", str(small_config_path), "--figures", str(figs)]) == 0  # no truth file needed
    assert sorted(p.name for p in figs.iterdir()) == ["pitch.png", "terrain_profile.png", "trajectory.png"]
    assert cli.main(["scenario", str(small_config_path)]) == 2
    assert "give --out TRUTH.h5 and/or --figures DIR" in capsys.readouterr().err
    assert cli.main(["scenario", str(small_config_path), "--figures", str(truth)]) == 2  # a file, not a directory
    assert f"--figures {truth}: is not a directory" in capsys.readouterr().err
    assert cli.main(["terrain", "info", "jacksboro"]) == 0
    info = capsys.readouterr().out
    assert "344 rows (north) x 403 columns (east)" in info and "sigma_T" in info
    png = tmp_path / "map.png"
    assert cli.main(["terrain", "plot", "jacksboro", "--out", str(png)]) == 0 and png.stat().st_size > 1000


QUICKSTART = ROOT / "configs" / "quickstart.toml"


@pytest.mark.parametrize(
    "extra, line",
    [
        (["--tracks", "0"], "--tracks (monte_carlo.n_tracks) = 0: must be >= 1"),
        (["--tracks", "-3"], "--tracks (monte_carlo.n_tracks) = -3: must be >= 1"),
        (["--seed", "-1"], "--seed (monte_carlo.seed) = -1: must be >= 0"),
        (["--set", "gps.clock_drift_tau_s=0"], f"{QUICKSTART}: gps.clock_drift_tau_s = 0.0: must be > 0.0"),
        (
            ["--set", "odometer.noise_sigma_m_per_s=0"],
            f"{QUICKSTART}: filter.odometer_sigma_mps = 0: the sensor model has no noise "
            "(odometer.noise_sigma_m_per_s = 0), so the filter needs filter.odometer_sigma_mps > 0",
        ),
        (
            ["--set", "output.stats_window_s=[900,1000]"],
            f"{QUICKSTART}: output.stats_window_s = [900.0, 1000.0]: the statistics window holds no output "
            "epoch of the 650 s run (one every 1 s)",
        ),
        (
            ["--set", "scenario.duration_s=0.5"],
            f"{QUICKSTART}: scenario.duration_s = 0.5: shorter than one output epoch (1 s at output.rate_hz = 1)",
        ),
        (["--set", "scenario.speed_mps=nan"], f"{QUICKSTART}: scenario.speed_mps = nan: must be a finite number"),
    ],
)
def test_the_issue_18_cases_are_one_line_before_any_work(tmp_path, capsys, extra, line):
    """The cases of issue 18 that ended in tracebacks: one line, exit 2, nothing written."""
    out = tmp_path / "out" / "r.h5"
    assert cli.main(["run", str(QUICKSTART), "--out", str(out), "--quiet", *extra]) == 2
    assert capsys.readouterr().err == f"tanjax: error: {line}\n"
    assert list(tmp_path.iterdir()) == []


def test_a_run_shorter_than_one_fix_interval_is_one_line(small_config_path, tmp_path, capsys):
    out = tmp_path / "r.h5"
    argv = ["run", str(small_config_path), "--out", str(out), "--set", "scenario.duration_s=10", "--quiet"]
    assert cli.main(argv + ["--set", "aiding.tercom=[[0, 10]]", "--set", "output.stats_window_s=[0, 10]"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(
        "scenario.duration_s = 10: shorter than one TERCOM fix interval (16 s: tercom.fix_interval_samples = 16)"
    )
    assert list(tmp_path.iterdir()) == []


def _script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_experiment_scripts_refuse_bad_input_in_one_line_and_write_nothing(tmp_path, capsys):
    """experiments/table2.py and consistency.py read every config before their first run: a bad
    case name or a bad second config is one `SCRIPT: error:` line, exit status 2, no results."""
    table2, consistency = _script("table2"), _script("consistency")
    configs = tmp_path / "configs"
    configs.mkdir()
    shutil.copy(ROOT / "configs" / "table2" / "with_odometer.toml", configs)
    (configs / "without_odometer.toml").write_text("[tercom]\nprofile_length = -3\n")
    out = tmp_path / "out"
    runs = [
        (table2.main, "table2.py", ["--cases", "nope", "--out", str(out)], "'nope'"),
        (
            table2.main,
            "table2.py",
            [
                "--configs",
                str(configs),
                "--cases",
                "with_odometer,without_odometer",
                "--tracks",
                "2",
                "--out",
                str(out),
            ],
            "profile_length",
        ),
        (
            consistency.main,
            "consistency.py",
            [str(configs / "with_odometer.toml"), str(tmp_path / "no.toml")],
            "no.toml",
        ),
    ]
    for main, prog, argv, needle in runs:
        assert cli.exit_status(functools.partial(main, argv), prog) == cli.EXIT_BAD_INPUT
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"{prog}: error: ") and needle in err[0], err
        assert not out.exists()
