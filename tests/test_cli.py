"""The command line as a user meets it: a run to a results file, the report, and bad
input as one line on stderr, exit status 2, nothing written."""

import pytest

from tanjax import cli, io


def test_run_writes_a_results_file(results_file, capsys):
    back = io.read_results(results_file)
    assert back.pos_err.shape == (6, 96, 3)
    assert back.summary.n_tracks == 6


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
