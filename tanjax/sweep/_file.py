"""Sweep files: parsing, validation and the expansion into points (see the package docstring)."""

import itertools
import json
from pathlib import Path
from typing import NamedTuple

from tanjax.config import SECTIONS, Config, ConfigError, apply_overrides, from_dict, load_config, read_toml

MODES = ("grid", "zip")
_TOP_KEYS = ("base", "mode", "axes", "set")


class Sweep(NamedTuple):
    """A validated sweep file: axes and [set] as dotted config keys, in file order."""

    path: Path
    base: Path
    mode: str
    axes: dict  # "section.key" -> tuple of values
    set: dict  # "section.key" -> value


class Point(NamedTuple):
    """One point of a sweep: its id, its axis values and its validated config."""

    id: str
    values: dict  # "section.key" -> value
    config: Config


def _flatten(table, prefix=""):
    """Nested TOML tables -> [("section.key", value)]: `"imu.grade" = ...` and
    `[axes.imu] grade = ...` give the same key."""
    items = []
    for k, v in table.items():
        dotted = f"{prefix}{k}"
        items += _flatten(v, dotted + ".") if isinstance(v, dict) else [(dotted, v)]
    return items


def _keys(path, name, table):
    """Flatten and check the dotted keys of [axes] / [set] against the config sections."""
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: {name}: expected a table")
    out = {}
    for dotted, value in _flatten(table):
        where = f"{path}: {name}.{dotted}"
        section, _, key = dotted.partition(".")
        if section not in SECTIONS:
            raise ConfigError(f"{where}: unknown section {section!r} (known: {', '.join(SECTIONS)})")
        fields = SECTIONS[section].__dataclass_fields__
        if key not in fields:
            raise ConfigError(f"{where}: unknown key (known: {', '.join(fields)})")
        if dotted in out:
            raise ConfigError(f"{where}: given twice")
        out[dotted] = value
    return out


def load_sweep(path) -> Sweep:
    """Read and check a sweep file (its points are validated by `expand`)."""
    path = Path(path)
    data = read_toml(path)
    for k in data:
        if k not in _TOP_KEYS:
            raise ConfigError(f"{path}: {k}: unknown key (known: {', '.join(_TOP_KEYS)})")
    base = data.get("base")
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base = {base!r}: expected the path of the base config")
    base_path = path.parent / base
    if not base_path.is_file():
        raise ConfigError(f"{path}: base = {base!r}: no such file ({base_path})")
    mode = data.get("mode", "grid")
    if mode not in MODES:
        raise ConfigError(f"{path}: mode = {mode!r}: expected one of {', '.join(repr(m) for m in MODES)}")
    if "axes" not in data:
        raise ConfigError(f"{path}: [axes]: missing (config keys with lists of values)")
    axes = _keys(path, "axes", data["axes"])
    if not axes:
        raise ConfigError(f"{path}: [axes]: empty")
    for k, values in axes.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{path}: axes.{k} = {values!r}: expected a non-empty list of values")
        for i, v in enumerate(values):
            if v in values[:i]:
                raise ConfigError(f"{path}: axes.{k} = {values!r}: repeats the value {v!r}")
    if mode == "zip" and len({len(v) for v in axes.values()}) > 1:
        lengths = ", ".join(f"{k}: {len(v)}" for k, v in axes.items())
        raise ConfigError(f"{path}: mode = 'zip': the axes have different lengths ({lengths})")
    fixed = _keys(path, "set", data.get("set", {}))
    for k in fixed:
        if k in axes:
            raise ConfigError(f"{path}: set.{k}: also an axis")
    return Sweep(path, base_path, mode, {k: tuple(v) for k, v in axes.items()}, fixed)


def _override(path, dotted, value):
    """A `section.key=value` override whose value parses back to `value` (JSON literals of
    strings, numbers, booleans and lists are TOML)."""
    try:
        return f"{dotted}={json.dumps(value)}"
    except TypeError:
        raise ConfigError(f"{path}: {dotted} = {value!r}: expected a string, number, boolean or list") from None


def expand(sweep: Sweep, overrides=()) -> list[Point]:
    """The sweep's points in order (grid: the first axis varies slowest), each config
    validated; a bad value is one ConfigError line naming the sweep file, point, key and value.

    `overrides` ("section.key=value", as `--set`) apply to every point after [set]; they
    may not name an axis.
    """
    for item in overrides:
        dotted = item.split("=", 1)[0].strip()
        if dotted in sweep.axes:
            raise ConfigError(f"{sweep.path}: --set {item!r}: {dotted} is an axis of the sweep")
    load_config(sweep.base)  # the base on its own: its errors name the base file
    data = read_toml(sweep.base)
    columns = sweep.axes.values()
    combos = list(itertools.product(*columns) if sweep.mode == "grid" else zip(*columns))
    width = max(3, len(str(len(combos) - 1)))
    points = []
    for i, combo in enumerate(combos):
        pid = f"p{i:0{width}d}"
        values = dict(zip(sweep.axes, combo))
        fixed = [_override(sweep.path, k, v) for k, v in sweep.set.items()]
        axis = [_override(sweep.path, k, v) for k, v in values.items()]
        source = f"{sweep.path}: point {pid}"
        d = apply_overrides(data, [*fixed, *overrides, *axis], source=source)
        points.append(Point(pid, values, from_dict(d, source=source, base_dir=sweep.base.parent)))
    return points
