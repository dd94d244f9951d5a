"""Config loading: every key validated, one clear line naming the file, key and value."""

import pytest

from tanjax.config import ConfigError, apply_overrides, dumps, from_dict, load_config


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_defaults_and_types(tmp_path):
    cfg = load_config(write(tmp_path, "[imu]\ngrade = 'paper_high'\n[filter]\nrate_hz = 2\n"))
    assert cfg.imu.grade == "paper_high"
    assert cfg.filter.rate_hz == 2.0 and isinstance(cfg.filter.rate_hz, float)  # int accepted as float
    assert cfg.monte_carlo.n_tracks == 100
    assert cfg.base_dir == str(tmp_path)


@pytest.mark.parametrize(
    "text, fragment",
    [
        ("[imu]\ngrde = 'x'\n", "imu.grde: unknown key"),
        ("[imu]\ngrade = 'foo'\n", "imu.grade = 'foo': expected one of"),
        ("[filter]\nrate_hz = 'fast'\n", "filter.rate_hz = 'fast': expected a number"),
        ("[monte_carlo]\nn_tracks = 0\n", "monte_carlo.n_tracks = 0: must be >= 1"),
        ("[monte_carlo]\nn_tracks = 2.5\n", "monte_carlo.n_tracks = 2.5: expected an integer"),
        ("[aiding]\ntercom = [[0, 'x']]\n", "aiding.tercom"),
        ("[bogus]\nx = 1\n", "[bogus]: unknown section"),
        ("[imu\n", "invalid TOML"),
    ],
)
def test_bad_input_names_file_and_key(tmp_path, text, fragment):
    p = write(tmp_path, text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and fragment in msg and "\n" not in msg


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "none.toml")


def test_overrides_parse_toml_values(tmp_path):
    p = write(tmp_path, "[imu]\ngrade = 'paper_low'\n")
    cfg = load_config(p, overrides=["imu.grade=tactical", "monte_carlo.n_tracks=7", "aiding.odometer=[[0, 10]]"])
    assert cfg.imu.grade == "tactical"  # a bare word is a string
    assert cfg.monte_carlo.n_tracks == 7
    assert cfg.aiding.odometer == ((0.0, 10.0),)
    with pytest.raises(ConfigError, match="expected section.key=value"):
        load_config(p, overrides=["n_tracks=3"])
    with pytest.raises(ConfigError, match="unknown section 'nope'"):
        load_config(p, overrides=["nope.x=1"])


def test_text_round_trips(tmp_path):
    """The stored config text (written into results files) rebuilds the same Config."""
    import tomllib

    cfg = load_config(
        write(tmp_path, "[scenario]\nduration_s = 60.0\n[aiding]\ntercom = [[10.0, 60.0]]\n"),
        overrides=["imu.grade=paper_high"],
    )
    again = from_dict(tomllib.loads(cfg.text))
    for name in ("scenario", "imu", "aiding", "tercom", "filter"):
        assert getattr(again, name) == getattr(cfg, name)
    assert dumps(apply_overrides({}, ["output.path=x.h5"])) == '[output]\npath = "x.h5"\n'
