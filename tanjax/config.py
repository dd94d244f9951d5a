"""TOML configs -> frozen dataclasses, validated key by key.

Each section is a frozen dataclass that lives next to its model (`TerrainConfig` in
`tanjax.terrain`, `ImuConfig` in `tanjax.sensors`, ...). Validation is generic: a TOML key
must be a field of its section; its type must match the field's annotation (an int is
accepted for a float, a list for a tuple); a number must be finite; field metadata gives
`min` (inclusive) or `above` (exclusive), `max` and `choices`, and every numeric field has
a lower and an upper bound (`numeric_fields`, checked by the tests). Then the cross-key
constraints (`check`): the run holds an output epoch, the statistics window holds one,
and the filter's noise model can be built from the sensor models (`filter.noise_model`,
which needs positive measurement sigmas and time constants). Every problem is one `ConfigError`
line naming the file, the key and the value.
"""

import dataclasses
import math
import tomllib
import types
import typing
from pathlib import Path

from tanjax._errors import InputError
from tanjax.filter import FilterConfig, noise_model
from tanjax.scenario import ScenarioConfig
from tanjax.sensors import BaroConfig, GpsConfig, ImuConfig, OdometerConfig
from tanjax.tan import PmfConfig, SitanConfig, TanConfig, TercomConfig
from tanjax.terrain import TerrainConfig


class ConfigError(InputError):
    """A bad config: the message is one line naming the file, the key and the value."""


Window = tuple[float, float]
FOREVER_S = 1e9  # the end of an open aiding window ("[[0, 1e9]]": the whole run)
MAX_SEED = 2**32 - 1


@dataclasses.dataclass(frozen=True)
class AidingConfig:
    """When each aid runs: lists of [start_s, end_s] windows (closed); empty = never."""

    odometer: tuple[Window, ...] = dataclasses.field(default=(), metadata={"min": 0.0, "max": FOREVER_S})
    baro: tuple[Window, ...] = dataclasses.field(default=((0.0, FOREVER_S),), metadata={"min": 0.0, "max": FOREVER_S})
    gps: tuple[Window, ...] = dataclasses.field(default=(), metadata={"min": 0.0, "max": FOREVER_S})
    tercom: tuple[Window, ...] = dataclasses.field(default=(), metadata={"min": 0.0, "max": FOREVER_S})
    nonholonomic: tuple[Window, ...] = dataclasses.field(default=(), metadata={"min": 0.0, "max": FOREVER_S})

    def __post_init__(self):
        for f in dataclasses.fields(self):
            for t0, t1 in getattr(self, f.name):
                if t0 > t1:
                    raise ValueError(
                        f"aiding.{f.name} = {_dump_value(getattr(self, f.name))}: "
                        f"a window [{t0:g}, {t1:g}] ends before it starts"
                    )


@dataclasses.dataclass(frozen=True)
class MonteCarloConfig:
    """Track count, root seed, tracks per device per compiled chunk, and whether compiled
    programs are kept on disk for the next process (`tanjax/_cache.py`)."""

    n_tracks: int = dataclasses.field(default=100, metadata={"min": 1, "max": 10_000_000})
    seed: int = dataclasses.field(default=0, metadata={"min": 0, "max": MAX_SEED})
    # 250 tracks per device: at 10,000 tracks (benchmarks/engine.py --quick) 92-100 ns per
    # track-step against 119 at 500 and 130 at 1,000 (the state of 250 tracks stays in cache)
    chunk_size: int = dataclasses.field(default=250, metadata={"min": 1, "max": 1_000_000})
    compile_cache: bool = True


@dataclasses.dataclass(frozen=True)
class OutputConfig:
    """Output rate, results path and the statistics of the summary.

    `stats_window_s` is the time window of the mean / RMS errors (empty: the TERCOM aiding
    window, else the whole run); a track has diverged when any N/E/D error exceeds
    `divergence_m` at any output epoch of the last `convergence_window_s` seconds.
    """

    rate_hz: float = dataclasses.field(default=1.0, metadata={"min": 1e-3, "max": 100.0})
    path: str = "results/run.h5"
    stats_window_s: tuple[float, ...] = dataclasses.field(default=(), metadata={"min": 0.0, "max": FOREVER_S})
    divergence_m: float = dataclasses.field(default=300.0, metadata={"min": 0.0, "max": 1e7})
    convergence_window_s: float = dataclasses.field(default=0.0, metadata={"min": 0.0, "max": FOREVER_S})

    def __post_init__(self):
        w = self.stats_window_s
        if w and (len(w) != 2 or w[0] > w[1]):
            raise ValueError(f"output.stats_window_s = {_dump_value(w)}: expected [] or [start_s, end_s], start <= end")


SECTIONS = {
    "terrain": TerrainConfig,
    "scenario": ScenarioConfig,
    "imu": ImuConfig,
    "baro": BaroConfig,
    "odometer": OdometerConfig,
    "gps": GpsConfig,
    "filter": FilterConfig,
    "tercom": TercomConfig,
    "tan": TanConfig,
    "pmf": PmfConfig,
    "sitan": SitanConfig,
    "aiding": AidingConfig,
    "monte_carlo": MonteCarloConfig,
    "output": OutputConfig,
}


@dataclasses.dataclass(frozen=True)
class Config:
    """A whole validated config; `text` is the TOML it came from (with overrides applied)."""

    terrain: TerrainConfig
    scenario: ScenarioConfig
    imu: ImuConfig
    baro: BaroConfig
    odometer: OdometerConfig
    gps: GpsConfig
    filter: FilterConfig
    tercom: TercomConfig
    tan: TanConfig
    pmf: PmfConfig
    sitan: SitanConfig
    aiding: AidingConfig
    monte_carlo: MonteCarloConfig
    output: OutputConfig
    source: str = "<config>"
    base_dir: str = "."
    text: str = ""

    def replace(self, **sections):
        return dataclasses.replace(self, **sections)


def _describe(tp):
    return getattr(tp, "__name__", str(tp))


def _coerce(value, tp, where):
    """Check `value` against annotation `tp`; return it in the dataclass's type."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        errors = []
        for a in args:
            try:
                return _coerce(value, a, where)
            except ConfigError as e:
                errors.append(e)
        raise errors[0]
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} = {value!r}: expected a list")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], where) for v in value)
        if len(args) != len(value):
            raise ConfigError(f"{where} = {value!r}: expected a list of {len(args)} values")
        return tuple(_coerce(v, a, where) for v, a in zip(value, args))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} = {value!r}: expected a number")
        if not math.isfinite(value):
            raise ConfigError(f"{where} = {value!r}: must be a finite number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r}: expected an integer")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r}: expected true or false")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r}: expected a string")
        return value
    raise ConfigError(f"{where} = {value!r}: unsupported type {_describe(tp)}")


def _check_range(value, meta, where):
    """Apply min / max / choices metadata to a scalar or, elementwise, to nested lists."""
    if isinstance(value, tuple):
        for v in value:
            _check_range(v, meta, where)
        return
    if value is None or isinstance(value, bool):
        return
    if "choices" in meta and value not in meta["choices"]:
        choices = ", ".join(repr(c) for c in meta["choices"])
        raise ConfigError(f"{where} = {value!r}: expected one of {choices}")
    if isinstance(value, (int, float)):
        if "min" in meta and value < meta["min"]:
            raise ConfigError(f"{where} = {value!r}: must be >= {meta['min']}")
        if "above" in meta and not value > meta["above"]:
            raise ConfigError(f"{where} = {value!r}: must be > {meta['above']}")
        if "max" in meta and value > meta["max"]:
            raise ConfigError(f"{where} = {value!r}: must be <= {meta['max']}")


def numeric_fields():
    """(section, field, element type) of every numeric key of every section, lists of
    numbers included: the schema the bounds and the generated tests cover."""
    out = []
    for section, cls in SECTIONS.items():
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            leaf = _leaf(hints[f.name])
            if leaf in (int, float):
                out.append((section, f, leaf))
    return out


def _leaf(tp):
    """The scalar type inside an annotation (float | None, tuple[float, ...], tuple[Window, ...])."""
    args = [a for a in typing.get_args(tp) if a is not type(None) and a is not Ellipsis]
    return _leaf(args[0]) if args else tp


def check_value(section, key, value, where):
    """Validate one value of `section.key` as a config key would be (a command-line flag
    that stands for a key uses this); returns it coerced."""
    cls = SECTIONS[section]
    v = _coerce(value, typing.get_type_hints(cls)[key], where)
    _check_range(v, cls.__dataclass_fields__[key].metadata, where)
    return v


def build_section(cls, table, where):
    """Validate one TOML table against a section dataclass."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values = {}
    for key, value in table.items():
        key_where = f"{where}.{key}"
        if key not in fields:
            raise ConfigError(f"{key_where}: unknown key (known: {', '.join(fields)})")
        v = _coerce(value, hints[key], key_where)
        _check_range(v, fields[key].metadata, key_where)
        values[key] = v
    try:
        return cls(**values)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None


def _parse_value(text):
    """A --set value: TOML syntax when it parses (numbers, booleans, lists), else a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(data, overrides, source="--set"):
    """Apply `section.key=value` overrides to a parsed TOML dict (a new dict)."""
    data = {k: dict(v) if isinstance(v, dict) else v for k, v in data.items()}
    for item in overrides:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"{source} {item!r}: expected section.key=value")
        dotted, text = item.split("=", 1)
        section, key = dotted.strip().split(".", 1)
        if section not in SECTIONS:
            raise ConfigError(f"{source} {dotted}: unknown section {section!r}")
        data.setdefault(section, {})[key.strip()] = _parse_value(text.strip())
    return data


def _dump_value(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_dump_value(x) for x in v) + "]"
    return repr(v)


def dumps(data):
    """Minimal TOML writer for the dict shapes configs use (tables of scalars and lists)."""
    lines = []
    for section, table in data.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {_dump_value(v)}" for k, v in table.items() if v is not None]
        lines.append("")
    return "\n".join(lines)


def from_dict(data, source="<config>", base_dir="."):
    """Validate a parsed TOML dict into a Config (key by key, then `check`)."""
    for section in data:
        if section not in SECTIONS:
            raise ConfigError(f"{source}: [{section}]: unknown section (known: {', '.join(SECTIONS)})")
    sections = {name: build_section(cls, data.get(name, {}), f"{source}: {name}") for name, cls in SECTIONS.items()}
    config = Config(**sections, source=str(source), base_dir=str(base_dir), text=dumps(data))
    check(config)
    return config


def _epochs_in(window, dt, n):
    """Whether the closed window holds one of the times dt, 2 dt, .., n dt."""
    eps = 1e-9
    first = max(1, math.ceil(window[0] / dt - eps))
    last = min(n, math.floor(window[1] / dt + eps))
    return first <= last


def check(c: Config):
    """The cross-key constraints that need no map (the schedule checks the rest: rates that
    divide, a run of at least one TERCOM fix interval when TERCOM aids):

    - the run is at least one output epoch long;
    - the statistics window (output.stats_window_s, else the TERCOM aiding span) holds an
      output epoch of the run;
    - the filter's noise model builds from the sensor models (`filter.noise_model`: positive
      measurement sigmas, positive bias and clock time constants where used).

    All in Python: a config is checked without starting JAX (so before
    `jax.distributed.initialize`).
    """
    src, d, rate = c.source, c.scenario.duration_s, c.output.rate_hz
    dt_out = 1.0 / rate
    n_out = math.floor(d / dt_out + 1e-9)
    if n_out < 1:
        raise ConfigError(
            f"{src}: scenario.duration_s = {d:g}: shorter than one output epoch "
            f"({dt_out:g} s at output.rate_hz = {rate:g})"
        )
    if c.output.stats_window_s:
        key, value, window = "output.stats_window_s", c.output.stats_window_s, c.output.stats_window_s
        what = "the statistics window"
    elif c.aiding.tercom:
        key, value = "aiding.tercom", c.aiding.tercom
        window = (min(w[0] for w in value), max(w[1] for w in value))
        what = "the statistics window (the TERCOM span; output.stats_window_s unset)"
    if (c.output.stats_window_s or c.aiding.tercom) and not _epochs_in(window, dt_out, n_out):
        raise ConfigError(
            f"{src}: {key} = {_dump_value(value)}: {what} holds no output epoch of the {d:g} s run "
            f"(one every {dt_out:g} s)"
        )
    try:
        noise_model(c.filter, c.imu.params(), c.baro.params(), c.odometer.params(), c.gps.params())
    except ValueError as e:
        raise ConfigError(f"{src}: {e}") from None


def _keyed_lines(text):
    """Config TOML text as "section.key = value" lines."""
    section, lines = "", []
    for line in text.splitlines():
        if line.startswith("["):
            section = line.strip("[]")
        elif line.strip():
            lines.append(f"{section}.{line}")
    return lines


def difference(stored, new, label="this run"):
    """What differs between two configs' TOML texts, as "stored: ...; <label>: ..."."""
    a, b = _keyed_lines(stored), _keyed_lines(new)
    only = lambda x, y: "; ".join(line for line in x if line not in y) or "-"
    return f"stored: {only(a, b)}; {label}: {only(b, a)}"


def read_toml(path):
    """A TOML file as a dict; an unreadable, non-UTF-8 or invalid one is a ConfigError."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a text (UTF-8) file (byte {e.start})") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: invalid TOML: {e}") from None


def load_config(path, overrides=()):
    """Read, override and validate a TOML config file."""
    path = Path(path)
    data = read_toml(path)
    data = apply_overrides(data, overrides, source=f"{path}: --set")
    return from_dict(data, source=str(path), base_dir=str(path.parent))
